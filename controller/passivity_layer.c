/* controller/passivity_layer.py's law, as controller/layer_kernel.py's PythonKernel applies it
   to the slave's buffers, in C: one call per read and one per step (issue 11's cost).

   The same operations in the same order as the Python functions each part is named after, so
   that the results are the same doubles bit for bit (a test holds the two kernels equal on
   random inputs, stale and fresh, and steps). Python is the specification; this file is its
   transcription and nothing more: a change to one is a change to both. Compiled with
   -ffp-contract=off (no fused multiply-adds).

   u    the slave's five inputs: tau_in[2], qd[2], actuator_work;
   s    the state, laid out as layer_kernel.py's S_* indices say (below);
   out  the four outputs: tau[2], generated_energy, dissipated_energy;
   valid  valid[0]: 1 while out belongs to the current inputs.
*/

enum {
    S_W0, S_A, S_D, S_H_REF, S_A_PREV, S_D_PREV, /* LayerState */
    S_INERTIA_BOUND,                          /* LayerParams */
    S_STARTED,                                /* 1 once initialization ended: the state exists */
    S_COMPUTED,                               /* 1: outputs computed since the last step */
    S_HAVE_STEP_INPUTS,                       /* 1: S_U_AT_STEP holds the inputs of a step */
    S_U_AT_STEP,                              /* 5 doubles */
    S_SERVED_FROM = S_U_AT_STEP + 5,          /* 2 doubles: the tau_in of the outputs last computed */
    S_LAST_OUT = S_SERVED_FROM + 2,           /* 4 doubles: the last good outputs */
    S_CANDIDATE = S_LAST_OUT + 4,             /* 4 doubles: outputs that were not finite */
    S_CONFIGURED = S_CANDIDATE + 4,           /* 1 while the parameters are valid */
    S_SERVED_TORQUE,                          /* LayerParams.served_torque */
    S_SIZE
};
enum { LAST_READ, INPUTS_NOW, INPUTS_BEFORE }; /* served_torque's values */
#define SAME_STEP (1.0 - 1e-9) /* passivity_layer.SAME_STEP */

int rpic_layer_size(void) { return S_SIZE; }

/* passivity_layer.damping */
static double damping(double excess, double qd1, double qd2, double h_ref, double inertia_bound)
{
    if (!(excess > 0.0) || !(h_ref > 0.0))
        return 0.0;
    double cap = inertia_bound / h_ref;
    double denom = h_ref * (qd1 * qd1 + qd2 * qd2);
    if (denom == 0.0)
        return cap;
    double r = excess / denom;
    return cap < r ? cap : r; /* Python's min(r, cap): r unless cap is smaller */
}

/* PythonKernel.refresh: passivity_layer.outputs for the current inputs and state into out;
   returns 1, serving the last good outputs, when one of them is not finite. */
int rpic_layer_refresh(const double *u, double *s, double *out, int *valid)
{
    int started = s[S_STARTED] != 0.0;
    double W0 = started ? s[S_W0] : u[4];
    int stale = s[S_HAVE_STEP_INPUTS] != 0.0;
    for (int i = 0; stale && i < 5; i++)
        stale = u[i] == s[S_U_AT_STEP + i];
    double A, D;
    if (!started) {
        A = D = 0.0;
    } else if (stale) {
        A = s[S_A_PREV];
        D = s[S_D_PREV];
    } else {
        A = s[S_A];
        D = s[S_D];
    }
    double h_ref = started ? s[S_H_REF] : 0.0;
    double generated = (u[4] - W0) - A;
    double excess = generated - D;
    double beta = excess > 0.0 ? damping(excess, u[2], u[3], h_ref, s[S_INERTIA_BOUND]) : 0.0;
    double t1, t2;
    if (beta == 0.0) {
        t1 = u[0];
        t2 = u[1];
    } else {
        t1 = u[0] - beta * u[2];
        t2 = u[1] - beta * u[3];
    }
    double total = t1 + t2 + generated + D;
    int bad = total - total != 0.0;
    if (bad) {
        s[S_CANDIDATE] = t1;
        s[S_CANDIDATE + 1] = t2;
        s[S_CANDIDATE + 2] = generated;
        s[S_CANDIDATE + 3] = D;
    } else {
        s[S_LAST_OUT] = t1;
        s[S_LAST_OUT + 1] = t2;
        s[S_LAST_OUT + 2] = generated;
        s[S_LAST_OUT + 3] = D;
        s[S_SERVED_FROM] = u[0];
        s[S_SERVED_FROM + 1] = u[1];
        s[S_COMPUTED] = 1.0;
    }
    for (int i = 0; i < 4; i++)
        out[i] = s[S_LAST_OUT + i];
    valid[0] = 1;
    return bad;
}

/* PythonKernel.step: the outputs served_torque says the plant holds (computed here unless a
   master read them: LAST_READ), then passivity_layer.advance with that torque; returns 1 (and
   does not step) when those outputs are not finite. */
int rpic_layer_step(const double *u, double *s, double *out, int *valid, double h)
{
    double mode = s[S_SERVED_TORQUE];
    if (mode == INPUTS_BEFORE) {
        /* the read a Jacobi master made, before it set these inputs: those the last step kept
           (refresh only reads them, and writes other parts of s) */
        if (rpic_layer_refresh(s + S_U_AT_STEP, s, out, valid))
            return 1;
    } else if ((mode == INPUTS_NOW || (s[S_COMPUTED] == 0.0 && !valid[0])) && rpic_layer_refresh(u, s, out, valid)) {
        return 1;
    }
    if (s[S_STARTED] == 0.0) { /* the state of initialization: W0 the actuator_work held now */
        s[S_W0] = u[4];
        s[S_A] = s[S_D] = s[S_H_REF] = s[S_A_PREV] = s[S_D_PREV] = 0.0;
        s[S_STARTED] = 1.0;
    }
    double tau1 = s[S_LAST_OUT], tau2 = s[S_LAST_OUT + 1];
    double tin1 = s[S_SERVED_FROM], tin2 = s[S_SERVED_FROM + 1];
    double A = s[S_A], D = s[S_D];
    s[S_A] = A + (tau1 * u[2] + tau2 * u[3]) * h;
    s[S_D] = D + ((tin1 - tau1) * u[2] + (tin2 - tau2) * u[3]) * h;
    if (h >= s[S_H_REF] * SAME_STEP) /* else a short step: the damper keeps its step */
        s[S_H_REF] = h;
    s[S_A_PREV] = A;
    s[S_D_PREV] = D;
    for (int i = 0; i < 5; i++)
        s[S_U_AT_STEP + i] = u[i];
    s[S_HAVE_STEP_INPUTS] = 1.0;
    s[S_COMPUTED] = 0.0;
    valid[0] = 0;
    return 0;
}

/* The status shim's native fast path (FastSpec in fmus/status_shim.c): refresh and step on the
   buffers ctx points to, without Python; nonzero (the shim then calls the slave's Python method,
   which reports it) when the parameters are not valid or the outputs not finite. */
typedef struct {
    const double *u;
    double *s;
    double *out;
    int *valid;
} Buffers;

int rpic_layer_native_refresh(void *ctx)
{
    Buffers *b = ctx;
    return b->s[S_CONFIGURED] == 0.0 ? 2 : rpic_layer_refresh(b->u, b->s, b->out, b->valid);
}

int rpic_layer_native_step(void *ctx, double h)
{
    Buffers *b = ctx;
    return b->s[S_CONFIGURED] == 0.0 ? 2 : rpic_layer_step(b->u, b->s, b->out, b->valid, h);
}
