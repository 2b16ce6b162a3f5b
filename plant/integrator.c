/* plant/integrator.py's advance_folded in C: one call per communication step (issue 11's cost).

   The same operations in the same order as the Python functions each part is named after, so
   that the results are the same doubles bit for bit (a test holds the two equal on random
   states, torques, feeds, guards and steps, through contact onsets and releases). Python is
   the specification; this file is its transcription and nothing more: a change to one is a
   change to both. Compiled with -ffp-contract=off and -fno-builtin (no fused multiply-adds,
   sin and cos from libm as Python's math module calls them).

   rpic_advance(k, buf, flags):
     k    the 11 coefficients of PlantModel.coefficients;
     buf  in: y[6], tau1, tau2, kn1, kn2, a11..a22, b11..b22, accounted_power, beta_max, h,
          max_substep (22 doubles); out: y[0..5] after the step;
     flags  bit 0: contact at the start; bit 1: force feed; bit 2: motion feed; bit 3: guard.
   Returns the contact mode at the end (bit 0) plus twice the number of evaluations whose
   guard damping hit its cap (Guard.capped).
*/
#include <math.h>

#define MAX_SWITCHES_PER_SUBSTEP 8
#define ROOT_ITERATIONS 80

typedef struct {
    const double *k;
    double tau1, tau2;
    int feed, motion, guard;
    double kn1, kn2;
    const double *m; /* a11 a12 a21 a22 b11 b12 b21 b22 */
    double accounted, beta_max;
    long capped;
} Rhs;

/* integrator.derivatives */
static void derivatives(Rhs *r, const double *y, int contact, double *out)
{
    const double *k = r->k;
    double a = k[0], b = k[1], d = k[2], L1 = k[3], L2 = k[4], ke = k[5], de = k[6], px = k[7], py = k[8],
           nx = k[9], ny = k[10];
    double q1 = y[0], q2 = y[1], w1 = y[2], w2 = y[3];
    double tau1 = r->tau1, tau2 = r->tau2;
    double s1 = sin(q1), c1 = cos(q1);
    double s12 = sin(q1 + q2), c12 = cos(q1 + q2);
    double s2 = sin(q2), c2 = cos(q2);
    double j11 = -L1 * s1 - L2 * s12;
    double j12 = -L2 * s12;
    double j21 = L1 * c1 + L2 * c12;
    double j22 = L2 * c12;
    double fx, fy, pw;
    if (contact) {
        double vx = j11 * w1 + j12 * w2;
        double vy = j21 * w1 + j22 * w2;
        double fn = ke * ((px - L1 * c1 - L2 * c12) * nx + (py - L1 * s1 - L2 * s12) * ny) - de * (vx * nx + vy * ny);
        fx = nx * fn;
        fy = ny * fn;
        pw = -(vx * fx + vy * fy);
        if (r->feed) {
            tau1 = tau1 + r->kn1 * fn;
            tau2 = tau2 + r->kn2 * fn;
        }
    } else {
        fx = fy = pw = 0.0;
    }
    if (r->motion) {
        const double *m = r->m;
        tau1 += m[0] * q1 + m[1] * q2 + m[4] * w1 + m[5] * w2;
        tau2 += m[2] * q1 + m[3] * q2 + m[6] * w1 + m[7] * w2;
    }
    double power = tau1 * w1 + tau2 * w2;
    if (r->guard) {
        double excess = power - r->accounted;
        if (excess > 0.0) {
            double ww = w1 * w1 + w2 * w2;
            if (ww > 0.0) {
                double beta = excess / ww;
                if (beta > r->beta_max) {
                    beta = r->beta_max;
                    r->capped += 1;
                }
                tau1 = tau1 - beta * w1;
                tau2 = tau2 - beta * w2;
                power = tau1 * w1 + tau2 * w2;
            }
        }
    }
    double g1, g2;
    if (contact) {
        g1 = tau1 + j11 * fx + j21 * fy;
        g2 = tau2 + j12 * fx + j22 * fy;
    } else {
        g1 = tau1;
        g2 = tau2;
    }
    double h = -b * s2;
    double r1 = g1 - h * (w2 * w1 + (w1 + w2) * w2);
    double r2 = g2 + h * w1 * w1;
    double m11 = a + 2.0 * b * c2;
    double m12 = d + b * c2;
    double det = m11 * d - m12 * m12;
    out[0] = w1;
    out[1] = w2;
    out[2] = (d * r1 - m12 * r2) / det;
    out[3] = (m11 * r2 - m12 * r1) / det;
    out[4] = power;
    out[5] = pw;
}

/* integrator.rk4_step */
static void rk4_step(Rhs *r, const double *y, double dt, int contact, double *out)
{
    double k1[6], k2[6], k3[6], k4[6], ys[6];
    double hd = 0.5 * dt;
    int i;
    derivatives(r, y, contact, k1);
    for (i = 0; i < 4; i++) ys[i] = y[i] + hd * k1[i];
    ys[4] = ys[5] = 0.0;
    derivatives(r, ys, contact, k2);
    for (i = 0; i < 4; i++) ys[i] = y[i] + hd * k2[i];
    derivatives(r, ys, contact, k3);
    for (i = 0; i < 4; i++) ys[i] = y[i] + dt * k3[i];
    derivatives(r, ys, contact, k4);
    double s = dt / 6.0;
    for (i = 0; i < 6; i++) out[i] = y[i] + s * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]);
}

/* integrator.switching (Python's min(a, b) is a unless b < a) */
static double switching(const double *k, const double *y)
{
    double L1 = k[3], L2 = k[4], ke = k[5], de = k[6], px = k[7], py = k[8], nx = k[9], ny = k[10];
    double q1 = y[0], q12 = y[0] + y[1], w1 = y[2], w2 = y[3];
    double s1 = sin(q1), c1 = cos(q1), s12 = sin(q12), c12 = cos(q12);
    double vx = (-L1 * s1 - L2 * s12) * w1 - L2 * s12 * w2;
    double vy = (L1 * c1 + L2 * c12) * w1 + L2 * c12 * w2;
    double d = (px - L1 * c1 - L2 * c12) * nx + (py - L1 * s1 - L2 * s12) * ny;
    double e = ke * d - de * (vx * nx + vy * ny);
    return e < d ? e : d;
}

/* integrator._locate_switch */
static double locate_switch(Rhs *r, const double *y, double dt, int contact, double phi_a, double phi_b)
{
    double ta = 0.0, tb = dt, ys[6];
    int side = 0, it;
    for (it = 0; it < ROOT_ITERATIONS; it++) {
        if (tb - ta <= 1e-15 + 1e-13 * dt) break;
        double t = tb - phi_b * (tb - ta) / (phi_b - phi_a);
        if (!(ta < t && t < tb)) t = 0.5 * (ta + tb);
        rk4_step(r, y, t, contact, ys);
        double phi = switching(r->k, ys);
        if ((phi > 0.0) == (phi_b > 0.0)) {
            tb = t;
            phi_b = phi;
            if (side == -1) phi_a *= 0.5;
            side = -1;
        } else {
            ta = t;
            phi_a = phi;
            if (side == 1) phi_b *= 0.5;
            side = 1;
        }
    }
    return tb;
}

/* integrator.advance_folded */
long rpic_advance(const double *k, double *buf, int flags)
{
    Rhs r = {k, buf[6], buf[7], (flags >> 1) & 1, (flags >> 2) & 1, (flags >> 3) & 1, buf[8], buf[9], buf + 10,
             buf[18], buf[19], 0};
    double h = buf[20], max_substep = buf[21];
    int contact = flags & 1;
    double y[6], y1[6];
    int i, j, sw;
    for (i = 0; i < 6; i++) y[i] = buf[i];
    /* substeps(): max(1, ceil(h / max_substep - 1e-9)) */
    double nf = ceil(h / max_substep - 1e-9);
    long n = nf > 1.0 ? (long)nf : 1;
    double dt = h / (double)n;
    for (i = 0; i < n; i++) {
        double rem = dt;
        for (sw = 0; sw < MAX_SWITCHES_PER_SUBSTEP; sw++) {
            rk4_step(&r, y, rem, contact, y1);
            double phi1 = switching(k, y1);
            if ((phi1 > 0.0) == contact) {
                for (j = 0; j < 6; j++) y[j] = y1[j];
                break;
            }
            double phi0 = switching(k, y);
            if ((phi0 > 0.0) == (phi1 > 0.0)) { /* no bracket: the switch is at the substep's start */
                for (j = 0; j < 6; j++) y[j] = y1[j];
                contact = phi1 > 0.0;
                break;
            }
            double t = locate_switch(&r, y, rem, contact, phi0, phi1);
            rk4_step(&r, y, t, contact, y1);
            for (j = 0; j < 6; j++) y[j] = y1[j];
            contact = !contact;
            rem -= t;
            if (rem <= 1e-15) break;
        }
        if (sw == MAX_SWITCHES_PER_SUBSTEP) { /* Python's for-else: no break */
            rk4_step(&r, y, rem, contact, y1);
            for (j = 0; j < 6; j++) y[j] = y1[j];
        }
    }
    for (i = 0; i < 6; i++) buf[i] = y[i];
    return (long)contact + 2 * r.capped;
}
