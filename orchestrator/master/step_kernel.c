/*
 * step_kernel.c - the master's hot loop in C: one communication step's FMI calls and copies.
 *
 * The algorithm decides the order of get, set and step (orchestrator/master/algorithms.py); the
 * execution turns that plan into an array of Op (orchestrator/master/program.py) and calls
 * rpic_run_ops once per communication step instead of making six ctypes calls and a dozen
 * Python calls. The FMI functions are the ones fmpy resolved when it loaded each FMU.
 *
 * Build: cc -std=c99 -O2 -fPIC -shared step_kernel.c -o X.so
 */
#include <stddef.h>
#include <string.h>

typedef int (*ValuesFn)(void *, const unsigned int *, size_t, double *);
typedef int (*StepFn)(void *, double, double, int);

enum { OP_GET = 0, OP_SET = 1, OP_STEP = 2, OP_COPY = 3 };

/* Mirrored by orchestrator/master/program.py (_Op). */
typedef struct {
    int kind;
    void *fn;                 /* fmi2GetReal, fmi2SetReal or fmi2DoStep */
    void *component;
    const unsigned int *vr;   /* get/set: value references */
    size_t n;                 /* get/set: how many; copy: bytes */
    double *values;           /* get/set: the simulator's buffer; copy: destination */
    const double *src;        /* copy: source */
} Op;

/* Runs ops[0..n_ops) at communication point t with step h. Returns -1 when every call returned
   fmi2OK or fmi2Warning, else the index of the op that did not (its status in *status): the
   ops after it are not run. */
__attribute__((visibility("default"))) int rpic_run_ops(const Op *ops, int n_ops, double t, double h,
                                                        int *status)
{
    int i;
    for (i = 0; i < n_ops; ++i) {
        const Op *o = &ops[i];
        int st;
        switch (o->kind) {
        case OP_GET:
        case OP_SET:
            st = ((ValuesFn)o->fn)(o->component, o->vr, o->n, o->values);
            break;
        case OP_STEP:
            st = ((StepFn)o->fn)(o->component, t, h, 1);
            break;
        default:
            memcpy(o->values, o->src, o->n);
            st = 0;
            break;
        }
        if (st > 1) {
            *status = st;
            return i;
        }
    }
    return -1;
}
