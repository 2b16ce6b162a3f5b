/*
 * status_shim.c - FMI 2.0 status-mapping wrapper around pythonfmu's binary.
 *
 * pythonfmu's stock library (built from cppfmu) can only return fmi2OK,
 * fmi2Discard or fmi2Fatal.  This shim becomes the FMU's binary
 * (binaries/linux64/<modelIdentifier>.so) and forwards every FMI 2.0 function
 * to the real library, which lives beside it as "pythonfmu_export.so".
 *
 * Per instance it records the worst status the slave logged during the
 * current call and returns max(real status, worst status), so a Python slave
 * that calls self.log(msg, Fmi2Status.error) makes that call return fmi2Error
 * (fmi2Pending from the real library passes through unchanged).
 *
 * Fast path (optional, see rpic_shim_attach): a slave may hand the shim, while it is being
 * constructed, the memory that holds its Real inputs and outputs and a Python callable for its
 * do_step. fmi2SetReal of inputs with finite values and fmi2GetReal of outputs are then served
 * from that memory without entering Python, and fmi2DoStep calls do_step directly:
 * pythonfmu's wrapper costs about 2 us per call (it builds Python lists, looks methods up by
 * name and drains the log queue every time), more than the master's own work per step.
 * Everything else - other variables, non-finite values, every other function - goes through
 * pythonfmu exactly as without the fast path.
 *
 * Build: cc -std=c99 -O2 -fPIC -shared -Wall -Wextra status_shim.c -o X.so -ldl
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* ---- FMI 2.0 types (as in fmi2TypesPlatform.h / fmi2FunctionTypes.h) ---- */

typedef void *fmi2Component;
typedef void *fmi2ComponentEnvironment;
typedef void *fmi2FMUstate;
typedef unsigned int fmi2ValueReference;
typedef double fmi2Real;
typedef int fmi2Integer;
typedef int fmi2Boolean;
typedef char fmi2Char;
typedef const fmi2Char *fmi2String;
typedef char fmi2Byte;

#define fmi2True 1
#define fmi2False 0

typedef enum {
    fmi2OK,
    fmi2Warning,
    fmi2Discard,
    fmi2Error,
    fmi2Fatal,
    fmi2Pending
} fmi2Status;

typedef enum { fmi2ModelExchange, fmi2CoSimulation } fmi2Type;

typedef enum {
    fmi2DoStepStatus,
    fmi2PendingStatus,
    fmi2LastSuccessfulTime,
    fmi2Terminated
} fmi2StatusKind;

typedef void (*fmi2CallbackLogger)(fmi2ComponentEnvironment, fmi2String,
                                   fmi2Status, fmi2String, fmi2String, ...);
typedef void *(*fmi2CallbackAllocateMemory)(size_t, size_t);
typedef void (*fmi2CallbackFreeMemory)(void *);
typedef void (*fmi2StepFinished)(fmi2ComponentEnvironment, fmi2Status);

typedef struct {
    const fmi2CallbackLogger logger;
    const fmi2CallbackAllocateMemory allocateMemory;
    const fmi2CallbackFreeMemory freeMemory;
    const fmi2StepFinished stepFinished;
    const fmi2ComponentEnvironment componentEnvironment;
} fmi2CallbackFunctions;

#define SHIM_EXPORT __attribute__((visibility("default")))
#define SHIM_REAL_NAME "pythonfmu_export.so"

/* ---- function pointer types of the real library ---- */

typedef fmi2Status (*SetDebugLogging_t)(fmi2Component, fmi2Boolean, size_t,
                                        const fmi2String[]);
typedef fmi2Component (*Instantiate_t)(fmi2String, fmi2Type, fmi2String,
                                       fmi2String,
                                       const fmi2CallbackFunctions *,
                                       fmi2Boolean, fmi2Boolean);
typedef void (*FreeInstance_t)(fmi2Component);
typedef fmi2Status (*SetupExperiment_t)(fmi2Component, fmi2Boolean, fmi2Real,
                                        fmi2Real, fmi2Boolean, fmi2Real);
typedef fmi2Status (*Simple_t)(fmi2Component);
typedef fmi2Status (*GetReal_t)(fmi2Component, const fmi2ValueReference[],
                                size_t, fmi2Real[]);
typedef fmi2Status (*GetInteger_t)(fmi2Component, const fmi2ValueReference[],
                                   size_t, fmi2Integer[]);
typedef fmi2Status (*GetBoolean_t)(fmi2Component, const fmi2ValueReference[],
                                   size_t, fmi2Boolean[]);
typedef fmi2Status (*GetString_t)(fmi2Component, const fmi2ValueReference[],
                                  size_t, fmi2String[]);
typedef fmi2Status (*SetReal_t)(fmi2Component, const fmi2ValueReference[],
                                size_t, const fmi2Real[]);
typedef fmi2Status (*SetInteger_t)(fmi2Component, const fmi2ValueReference[],
                                   size_t, const fmi2Integer[]);
typedef fmi2Status (*SetBoolean_t)(fmi2Component, const fmi2ValueReference[],
                                   size_t, const fmi2Boolean[]);
typedef fmi2Status (*SetString_t)(fmi2Component, const fmi2ValueReference[],
                                  size_t, const fmi2String[]);
typedef fmi2Status (*GetFMUstate_t)(fmi2Component, fmi2FMUstate *);
typedef fmi2Status (*SetFMUstate_t)(fmi2Component, fmi2FMUstate);
typedef fmi2Status (*FreeFMUstate_t)(fmi2Component, fmi2FMUstate *);
typedef fmi2Status (*SerializedFMUstateSize_t)(fmi2Component, fmi2FMUstate,
                                               size_t *);
typedef fmi2Status (*SerializeFMUstate_t)(fmi2Component, fmi2FMUstate,
                                          fmi2Byte[], size_t);
typedef fmi2Status (*DeSerializeFMUstate_t)(fmi2Component, const fmi2Byte[],
                                            size_t, fmi2FMUstate *);
typedef fmi2Status (*GetDirectionalDerivative_t)(
    fmi2Component, const fmi2ValueReference[], size_t,
    const fmi2ValueReference[], size_t, const fmi2Real[], fmi2Real[]);
typedef fmi2Status (*SetRealInputDerivatives_t)(fmi2Component,
                                                const fmi2ValueReference[],
                                                size_t, const fmi2Integer[],
                                                const fmi2Real[]);
typedef fmi2Status (*GetRealOutputDerivatives_t)(fmi2Component,
                                                 const fmi2ValueReference[],
                                                 size_t, const fmi2Integer[],
                                                 fmi2Real[]);
typedef fmi2Status (*DoStep_t)(fmi2Component, fmi2Real, fmi2Real, fmi2Boolean);
typedef fmi2Status (*GetStatus_t)(fmi2Component, const fmi2StatusKind,
                                  fmi2Status *);
typedef fmi2Status (*GetRealStatus_t)(fmi2Component, const fmi2StatusKind,
                                      fmi2Real *);
typedef fmi2Status (*GetIntegerStatus_t)(fmi2Component, const fmi2StatusKind,
                                         fmi2Integer *);
typedef fmi2Status (*GetBooleanStatus_t)(fmi2Component, const fmi2StatusKind,
                                         fmi2Boolean *);
typedef fmi2Status (*GetStringStatus_t)(fmi2Component, const fmi2StatusKind,
                                        fmi2String *);

typedef struct {
    SetDebugLogging_t SetDebugLogging;
    Instantiate_t Instantiate;
    FreeInstance_t FreeInstance;
    SetupExperiment_t SetupExperiment;
    Simple_t EnterInitializationMode;
    Simple_t ExitInitializationMode;
    Simple_t Terminate;
    Simple_t Reset;
    GetReal_t GetReal;
    GetInteger_t GetInteger;
    GetBoolean_t GetBoolean;
    GetString_t GetString;
    SetReal_t SetReal;
    SetInteger_t SetInteger;
    SetBoolean_t SetBoolean;
    SetString_t SetString;
    GetFMUstate_t GetFMUstate;
    SetFMUstate_t SetFMUstate;
    FreeFMUstate_t FreeFMUstate;
    SerializedFMUstateSize_t SerializedFMUstateSize;
    SerializeFMUstate_t SerializeFMUstate;
    DeSerializeFMUstate_t DeSerializeFMUstate;
    GetDirectionalDerivative_t GetDirectionalDerivative;
    SetRealInputDerivatives_t SetRealInputDerivatives;
    GetRealOutputDerivatives_t GetRealOutputDerivatives;
    DoStep_t DoStep;
    Simple_t CancelStep;
    GetStatus_t GetStatus;
    GetRealStatus_t GetRealStatus;
    GetIntegerStatus_t GetIntegerStatus;
    GetBooleanStatus_t GetBooleanStatus;
    GetStringStatus_t GetStringStatus;
} RealApi;

/* ---- fast path: what a slave hands over in rpic_shim_attach (mirrored by fmus/rpic_fmi.py) ---- */

#define RPIC_FAST_VERSION 2

typedef struct {
    int version;                      /* RPIC_FAST_VERSION */
    int n_in;                         /* Real inputs the shim may write */
    int n_out;                        /* Real outputs the shim may read */
    const fmi2ValueReference *in_vr;  /* their value references, in memory order */
    const fmi2ValueReference *out_vr;
    double *in;                       /* the slave's input values */
    double *out;                      /* the slave's output values */
    int *valid;                       /* nonzero while out[] belongs to the current inputs */
    void *do_step;                    /* PyObject *: the slave's bound do_step(t, h) -> bool */
    void *refresh;                    /* PyObject * or NULL: bound refresh(), recomputes out[] */
    void *log_queue;                  /* PyObject *: the slave's list of queued log messages */
} FastSpec;

/* The few Python C API functions the fast path calls, found in the running process. */
typedef struct {
    int (*GILState_Ensure)(void);
    void (*GILState_Release)(int);
    void *(*CallFunctionObjArgs)(void *, ...);
    void *(*FloatFromDouble)(double);
    int (*IsTrue)(void *);
    long (*ListSize)(void *);
    void (*DecRef)(void *);
    void (*ErrFetch)(void **, void **, void **);
    void *(*Repr)(void *);
    const char *(*AsUTF8)(void *);
    void (*ErrClear)(void);
} PyApi;

/* ---- per-instance state ---- */

typedef struct {
    fmi2CallbackLogger hostLogger;
    fmi2StepFinished hostStepFinished;
    fmi2ComponentEnvironment hostEnv;
    fmi2Boolean hostLoggingOn;
    /* Callbacks handed to the real library; must outlive the instance. */
    fmi2CallbackFunctions realCallbacks;
    fmi2Component real;
    fmi2Status worst; /* worst status logged during the current call */
    int fast_on;      /* fast holds a slave's memory that is alive */
    FastSpec fast;
    char name[128];
} ShimInstance;

static RealApi g_api;
static PyApi g_py;
/* The instance whose slave is being constructed on this thread (inside fmi2Instantiate or
   fmi2Reset): the one rpic_shim_attach attaches to. */
static __thread ShimInstance *t_constructing = NULL;
static void *g_handle = NULL;
static int g_anchor; /* address used by dladdr to find this library */

/* ---- helpers ---- */

static fmi2Status worse(fmi2Status a, fmi2Status b)
{
    if (a == fmi2Pending) {
        return a; /* passes through unchanged */
    }
    return (b > a && b != fmi2Pending) ? b : a;
}

static void shim_logger(fmi2ComponentEnvironment env, fmi2String instanceName,
                        fmi2Status status, fmi2String category,
                        fmi2String message, ...)
{
    ShimInstance *s = (ShimInstance *)env;
    char buf[4096];
    va_list ap;
    if (s == NULL) {
        return;
    }
    if (status != fmi2Pending && status > s->worst) {
        s->worst = status;
    }
    if (!s->hostLoggingOn || s->hostLogger == NULL) {
        return;
    }
    if (message == NULL) {
        buf[0] = '\0';
    } else {
        va_start(ap, message);
        vsnprintf(buf, sizeof buf, message, ap);
        va_end(ap);
    }
    /* Hand the host a format string with no arguments: the formatted text with every '%'
       doubled. Hosts that expand printf formats (as FMI asks) and hosts that print the
       string as it is both show the message. */
    {
        char esc[2 * sizeof buf];
        size_t i, j = 0;
        for (i = 0; buf[i] != '\0' && j + 2 < sizeof esc; ++i) {
            if (buf[i] == '%') {
                esc[j++] = '%';
            }
            esc[j++] = buf[i];
        }
        esc[j] = '\0';
        s->hostLogger(s->hostEnv, instanceName, status, category, esc);
    }
}

static void shim_step_finished(fmi2ComponentEnvironment env, fmi2Status status)
{
    ShimInstance *s = (ShimInstance *)env;
    if (s != NULL && s->hostStepFinished != NULL) {
        s->hostStepFinished(s->hostEnv, status);
    }
}

static void *resolve(void *handle, const char *name, int *missing)
{
    void *sym = dlsym(handle, name);
    if (sym == NULL) {
        ++*missing;
    }
    return sym;
}

#define RESOLVE(field)                                                   \
    do {                                                                 \
        void *sym_ = resolve(h, "fmi2" #field, &missing);                \
        memcpy(&api.field, &sym_, sizeof api.field);                     \
    } while (0)

/* Loads the real library once; returns NULL on success or an error text. */
static const char *load_real(char *err, size_t errlen)
{
    Dl_info info;
    char path[4096];
    const char *slash;
    size_t dirlen;
    void *h;
    RealApi api;
    int missing = 0;

    if (__atomic_load_n(&g_handle, __ATOMIC_ACQUIRE) != NULL) {
        return NULL;
    }
    if (dladdr((void *)&g_anchor, &info) == 0 || info.dli_fname == NULL) {
        snprintf(err, errlen, "status shim: dladdr failed to locate itself");
        return err;
    }
    slash = strrchr(info.dli_fname, '/');
    dirlen = slash ? (size_t)(slash - info.dli_fname) : 0;
    if (slash == NULL) {
        snprintf(path, sizeof path, "./%s", SHIM_REAL_NAME);
    } else if (dirlen + 1 + sizeof SHIM_REAL_NAME > sizeof path) {
        snprintf(err, errlen, "status shim: path too long: %s",
                 info.dli_fname);
        return err;
    } else {
        snprintf(path, sizeof path, "%.*s/%s", (int)dirlen, info.dli_fname,
                 SHIM_REAL_NAME);
    }
    h = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (h == NULL) {
        const char *why = dlerror();
        snprintf(err, errlen, "status shim: cannot open %s: %s", path,
                 why ? why : "unknown error");
        return err;
    }
    memset(&api, 0, sizeof api);
    RESOLVE(SetDebugLogging);
    RESOLVE(Instantiate);
    RESOLVE(FreeInstance);
    RESOLVE(SetupExperiment);
    RESOLVE(EnterInitializationMode);
    RESOLVE(ExitInitializationMode);
    RESOLVE(Terminate);
    RESOLVE(Reset);
    RESOLVE(GetReal);
    RESOLVE(GetInteger);
    RESOLVE(GetBoolean);
    RESOLVE(GetString);
    RESOLVE(SetReal);
    RESOLVE(SetInteger);
    RESOLVE(SetBoolean);
    RESOLVE(SetString);
    RESOLVE(GetFMUstate);
    RESOLVE(SetFMUstate);
    RESOLVE(FreeFMUstate);
    RESOLVE(SerializedFMUstateSize);
    RESOLVE(SerializeFMUstate);
    RESOLVE(DeSerializeFMUstate);
    RESOLVE(GetDirectionalDerivative);
    RESOLVE(SetRealInputDerivatives);
    RESOLVE(GetRealOutputDerivatives);
    RESOLVE(DoStep);
    RESOLVE(CancelStep);
    RESOLVE(GetStatus);
    RESOLVE(GetRealStatus);
    RESOLVE(GetIntegerStatus);
    RESOLVE(GetBooleanStatus);
    RESOLVE(GetStringStatus);
    if (api.Instantiate == NULL || api.FreeInstance == NULL) {
        snprintf(err, errlen,
                 "status shim: %s lacks fmi2Instantiate/fmi2FreeInstance",
                 path);
        dlclose(h);
        return err;
    }
    (void)missing; /* missing optional functions return fmi2Error */
    g_api = api;
    __atomic_store_n(&g_handle, h, __ATOMIC_RELEASE);
    return NULL;
}

/* When the host unloads this library (fmpy does after fmi2FreeInstance), unload pythonfmu's
   with it, as the host would have done without the shim: its static state (the embedded
   Python's keeper thread) then goes while the host's interpreter is alive, not at exit. */
__attribute__((destructor)) static void unload_real(void)
{
    void *h = __atomic_exchange_n(&g_handle, NULL, __ATOMIC_ACQ_REL);
    if (h != NULL) {
        memset(&g_api, 0, sizeof g_api);
        dlclose(h);
    }
}

/* Every exported function starts so: the instance as `s` (fmi2Error without one, or when
   pythonfmu's library lacks the function), `worst` reset for this call. */
#define GUARD(fn)                                                        \
    ShimInstance *s = (ShimInstance *)c;                                 \
    fmi2Status st;                                                       \
    if (s == NULL) {                                                     \
        return fmi2Error;                                                \
    }                                                                    \
    if (g_api.fn == NULL) {                                              \
        missing_function(s, "fmi2" #fn);                                 \
        return fmi2Error;                                                \
    }                                                                    \
    s->worst = fmi2OK

/* Forwarding boilerplate: guard, call, merge status. */
#define FORWARD(fn, ...)                                                 \
    GUARD(fn);                                                           \
    st = g_api.fn(s->real, __VA_ARGS__);                                 \
    return worse(st, s->worst)

#define FORWARD0(fn)                                                     \
    GUARD(fn);                                                           \
    st = g_api.fn(s->real);                                              \
    return worse(st, s->worst)

static void missing_function(ShimInstance *s, const char *fn)
{
    if (s->hostLogger != NULL && s->hostLoggingOn) {
        s->hostLogger(s->hostEnv, s->name, fmi2Error, "logStatusError",
                      "status shim: %s is not provided by the wrapped "
                      "pythonfmu library", fn);
    }
}

/* ---- fast path ---- */

static void *python_symbol(const char *name)
{
    void *sym = dlsym(RTLD_DEFAULT, name);
    if (sym == NULL && g_handle != NULL) {
        sym = dlsym(g_handle, name); /* libpython among pythonfmu's own dependencies */
    }
    return sym;
}

#define PY_RESOLVE(field, name)                                          \
    do {                                                                 \
        void *sym_ = python_symbol(name);                                \
        if (sym_ == NULL) {                                              \
            return -1;                                                   \
        }                                                                \
        memcpy(&api.field, &sym_, sizeof api.field);                     \
    } while (0)

/* Finds the Python C API functions once; 0 on success. Called with the GIL held, which
   serializes it. */
static int resolve_python(void)
{
    PyApi api;
    if (g_py.CallFunctionObjArgs != NULL) {
        return 0;
    }
    PY_RESOLVE(GILState_Ensure, "PyGILState_Ensure");
    PY_RESOLVE(GILState_Release, "PyGILState_Release");
    PY_RESOLVE(CallFunctionObjArgs, "PyObject_CallFunctionObjArgs");
    PY_RESOLVE(FloatFromDouble, "PyFloat_FromDouble");
    PY_RESOLVE(IsTrue, "PyObject_IsTrue");
    PY_RESOLVE(ListSize, "PyList_Size");
    PY_RESOLVE(DecRef, "Py_DecRef");
    PY_RESOLVE(ErrFetch, "PyErr_Fetch");
    PY_RESOLVE(Repr, "PyObject_Repr");
    PY_RESOLVE(AsUTF8, "PyUnicode_AsUTF8");
    PY_RESOLVE(ErrClear, "PyErr_Clear");
    g_py = api;
    return 0;
}

/* Called by a slave (through ctypes, with the GIL held) from its constructor. The memory and
   objects must stay valid until the instance is freed or reset; the shim stops using them
   before either. Returns 0 when the fast path is on, a negative number when it is not (the
   slave then works through pythonfmu alone). */
SHIM_EXPORT int rpic_shim_attach(const FastSpec *spec)
{
    ShimInstance *s = t_constructing;
    if (s == NULL || spec == NULL || spec->version != RPIC_FAST_VERSION) {
        return -1;
    }
    if (spec->n_in < 0 || spec->n_out < 0 || (spec->n_in > 0 && (spec->in == NULL || spec->in_vr == NULL)) ||
        (spec->n_out > 0 && (spec->out == NULL || spec->out_vr == NULL)) || spec->valid == NULL ||
        spec->do_step == NULL || spec->log_queue == NULL) {
        return -2;
    }
    if (resolve_python() != 0) {
        return -3;
    }
    s->fast = *spec;
    s->fast_on = 1;
    return 0;
}

/* Index of vr in refs[0..n), or -1. */
static int find_vr(const fmi2ValueReference *refs, int n, fmi2ValueReference vr)
{
    int j;
    for (j = 0; j < n; ++j) {
        if (refs[j] == vr) {
            return j;
        }
    }
    return -1;
}

/* Messages the slave queued during a fast call reach the host (and s->worst) through a
   zero-length fmi2GetReal of pythonfmu, whose every call ends by draining the queue. */
static void drain_log(ShimInstance *s)
{
    if (g_api.GetReal != NULL) {
        (void)g_api.GetReal(s->real, NULL, 0, NULL);
    }
}

/* Logs the pending Python exception as fmi2Fatal (as pythonfmu does) and clears it: a C host
   must never be left an exception. GIL held. */
static void report_exception(ShimInstance *s, const char *what)
{
    void *type = NULL, *value = NULL, *tb = NULL, *text;
    const char *utf8 = NULL;
    g_py.ErrFetch(&type, &value, &tb);
    text = g_py.Repr(value != NULL ? value : type);
    if (text != NULL) {
        utf8 = g_py.AsUTF8(text);
    }
    shim_logger((fmi2ComponentEnvironment)s, s->name, fmi2Fatal, "logStatusFatal",
                "%s raised %s", what, utf8 != NULL ? utf8 : "an exception");
    if (text != NULL) {
        g_py.DecRef(text);
    }
    g_py.ErrClear(); /* whatever Repr or AsUTF8 may have raised */
    if (type != NULL) {
        g_py.DecRef(type);
    }
    if (value != NULL) {
        g_py.DecRef(value);
    }
    if (tb != NULL) {
        g_py.DecRef(tb);
    }
}

/* do_step(t, h) (step != 0) or refresh() of the slave, as pythonfmu would call it: fmi2OK,
   fmi2Discard when do_step returned False, fmi2Fatal when it raised; then whatever the slave
   logged (drained only when it logged something) can make it worse. */
static fmi2Status call_slave(ShimInstance *s, void *callable, int step, double t, double h, const char *what)
{
    fmi2Status st = fmi2OK;
    long queued;
    int gil = g_py.GILState_Ensure();
    void *res;
    if (step) {
        void *a = g_py.FloatFromDouble(t);
        void *b = g_py.FloatFromDouble(h);
        res = (a != NULL && b != NULL) ? g_py.CallFunctionObjArgs(callable, a, b, NULL) : NULL;
        if (a != NULL) {
            g_py.DecRef(a);
        }
        if (b != NULL) {
            g_py.DecRef(b);
        }
    } else {
        res = g_py.CallFunctionObjArgs(callable, NULL);
    }
    if (res == NULL) {
        report_exception(s, what);
        st = fmi2Fatal;
    } else {
        if (step) {
            int truth = g_py.IsTrue(res);
            if (truth < 0) {
                report_exception(s, what);
                st = fmi2Fatal;
            } else if (truth == 0) {
                st = fmi2Discard;
            }
        }
        g_py.DecRef(res);
    }
    queued = g_py.ListSize(s->fast.log_queue);
    g_py.GILState_Release(gil);
    if (queued > 0) {
        drain_log(s);
    }
    if (st == fmi2Discard && s->worst >= fmi2Error) {
        return s->worst; /* do_step returned False after logging an error */
    }
    return worse(st, s->worst);
}

/* fmi2GetReal from the slave's memory; 1 if served, 0 if pythonfmu must serve it. */
static int fast_get(ShimInstance *s, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[],
                    fmi2Status *st)
{
    const FastSpec *f = &s->fast;
    size_t i;
    int whole = nvr == (size_t)f->n_out && memcmp(vr, f->out_vr, nvr * sizeof *vr) == 0;
    if (nvr == 0) {
        *st = fmi2OK;
        return 1;
    }
    if (!whole) {
        for (i = 0; i < nvr; ++i) {
            if (find_vr(f->out_vr, f->n_out, vr[i]) < 0) {
                return 0;
            }
        }
    }
    *st = fmi2OK;
    if (!*f->valid && f->refresh != NULL) {
        *st = call_slave(s, f->refresh, 0, 0.0, 0.0, "fmi2GetReal");
        if (*st == fmi2Fatal) {
            return 1;
        }
    }
    if (whole) {
        memcpy(value, f->out, nvr * sizeof *value);
    } else {
        for (i = 0; i < nvr; ++i) {
            value[i] = f->out[find_vr(f->out_vr, f->n_out, vr[i])];
        }
    }
    return 1;
}

/* fmi2SetReal into the slave's memory; 1 if done, 0 if pythonfmu must do it (a value that is
   not an input the slave handed over, or not finite: the slave itself names and refuses it). */
static int fast_set(ShimInstance *s, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[])
{
    const FastSpec *f = &s->fast;
    size_t i;
    int whole = nvr == (size_t)f->n_in && memcmp(vr, f->in_vr, nvr * sizeof *vr) == 0;
    for (i = 0; i < nvr; ++i) {
        if (!(value[i] - value[i] == 0.0)) { /* NaN or infinite */
            return 0;
        }
        if (!whole && find_vr(f->in_vr, f->n_in, vr[i]) < 0) {
            return 0;
        }
    }
    if (whole) {
        memcpy(f->in, value, nvr * sizeof *value);
    } else {
        for (i = 0; i < nvr; ++i) {
            f->in[find_vr(f->in_vr, f->n_in, vr[i])] = value[i];
        }
    }
    if (nvr > 0) {
        *f->valid = 0;
    }
    return 1;
}

/* ---- exported FMI 2.0 API ---- */

SHIM_EXPORT const char *fmi2GetTypesPlatform(void) { return "default"; }

SHIM_EXPORT const char *fmi2GetVersion(void) { return "2.0"; }

SHIM_EXPORT fmi2Component fmi2Instantiate(
    fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
    fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
    fmi2Boolean visible, fmi2Boolean loggingOn)
{
    char err[4600];
    ShimInstance *s;

    if (load_real(err, sizeof err) != NULL) {
        if (functions != NULL && functions->logger != NULL) {
            functions->logger(functions->componentEnvironment, instanceName,
                              fmi2Error, "logStatusError", "%s", err);
        }
        return NULL;
    }
    s = (ShimInstance *)calloc(1, sizeof *s);
    if (s == NULL) {
        if (functions != NULL && functions->logger != NULL) {
            functions->logger(functions->componentEnvironment, instanceName,
                              fmi2Error, "logStatusError", "%s",
                              "status shim: out of memory");
        }
        return NULL;
    }
    if (functions != NULL) {
        s->hostLogger = functions->logger;
        s->hostStepFinished = functions->stepFinished;
        s->hostEnv = functions->componentEnvironment;
    }
    s->hostLoggingOn = loggingOn;
    s->worst = fmi2OK;
    snprintf(s->name, sizeof s->name, "%s", instanceName ? instanceName : "");
    {
        /* The struct has const members: build it, then copy it in place.
         * The real library gets our logger/stepFinished and our instance as
         * componentEnvironment; memory callbacks are the host's. */
        fmi2CallbackFunctions tmp = {
            shim_logger, functions ? functions->allocateMemory : NULL,
            functions ? functions->freeMemory : NULL, shim_step_finished,
            (fmi2ComponentEnvironment)s};
        memcpy(&s->realCallbacks, &tmp, sizeof tmp);
    }
    t_constructing = s;
    s->real = g_api.Instantiate(instanceName, fmuType, fmuGUID,
                                fmuResourceLocation, &s->realCallbacks,
                                visible, fmi2True);
    t_constructing = NULL;
    if (s->real == NULL) {
        free(s);
        return NULL;
    }
    return (fmi2Component)s;
}

SHIM_EXPORT void fmi2FreeInstance(fmi2Component c)
{
    ShimInstance *s = (ShimInstance *)c;
    if (s == NULL) {
        return;
    }
    s->fast_on = 0; /* the slave's memory goes with it */
    if (g_api.FreeInstance != NULL && s->real != NULL) {
        g_api.FreeInstance(s->real);
    }
    free(s);
}

SHIM_EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component c,
                                           fmi2Boolean loggingOn,
                                           size_t nCategories,
                                           const fmi2String categories[])
{
    ShimInstance *s = (ShimInstance *)c;
    if (s != NULL) {
        s->hostLoggingOn = loggingOn;
    }
    {
        FORWARD(SetDebugLogging, fmi2True, nCategories, categories);
    }
}

SHIM_EXPORT fmi2Status fmi2SetupExperiment(fmi2Component c,
                                           fmi2Boolean toleranceDefined,
                                           fmi2Real tolerance,
                                           fmi2Real startTime,
                                           fmi2Boolean stopTimeDefined,
                                           fmi2Real stopTime)
{
    FORWARD(SetupExperiment, toleranceDefined, tolerance, startTime,
            stopTimeDefined, stopTime);
}

SHIM_EXPORT fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    FORWARD0(EnterInitializationMode);
}

SHIM_EXPORT fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    FORWARD0(ExitInitializationMode);
}

SHIM_EXPORT fmi2Status fmi2Terminate(fmi2Component c) { FORWARD0(Terminate); }

SHIM_EXPORT fmi2Status fmi2Reset(fmi2Component c)
{
    /* pythonfmu builds a new slave: the old one's memory goes, the new one may attach */
    GUARD(Reset);
    s->fast_on = 0;
    t_constructing = s;
    st = g_api.Reset(s->real);
    t_constructing = NULL;
    return worse(st, s->worst);
}

SHIM_EXPORT fmi2Status fmi2GetReal(fmi2Component c,
                                   const fmi2ValueReference vr[], size_t nvr,
                                   fmi2Real value[])
{
    ShimInstance *s = (ShimInstance *)c;
    fmi2Status st;
    if (s != NULL && s->fast_on) {
        s->worst = fmi2OK;
        if (fast_get(s, vr, nvr, value, &st)) {
            return st;
        }
    }
    {
        FORWARD(GetReal, vr, nvr, value);
    }
}

SHIM_EXPORT fmi2Status fmi2GetInteger(fmi2Component c,
                                      const fmi2ValueReference vr[],
                                      size_t nvr, fmi2Integer value[])
{
    FORWARD(GetInteger, vr, nvr, value);
}

SHIM_EXPORT fmi2Status fmi2GetBoolean(fmi2Component c,
                                      const fmi2ValueReference vr[],
                                      size_t nvr, fmi2Boolean value[])
{
    FORWARD(GetBoolean, vr, nvr, value);
}

SHIM_EXPORT fmi2Status fmi2GetString(fmi2Component c,
                                     const fmi2ValueReference vr[],
                                     size_t nvr, fmi2String value[])
{
    FORWARD(GetString, vr, nvr, value);
}

SHIM_EXPORT fmi2Status fmi2SetReal(fmi2Component c,
                                   const fmi2ValueReference vr[], size_t nvr,
                                   const fmi2Real value[])
{
    ShimInstance *s = (ShimInstance *)c;
    if (s != NULL && s->fast_on && fast_set(s, vr, nvr, value)) {
        return fmi2OK;
    }
    {
        FORWARD(SetReal, vr, nvr, value);
    }
}

SHIM_EXPORT fmi2Status fmi2SetInteger(fmi2Component c,
                                      const fmi2ValueReference vr[],
                                      size_t nvr, const fmi2Integer value[])
{
    FORWARD(SetInteger, vr, nvr, value);
}

SHIM_EXPORT fmi2Status fmi2SetBoolean(fmi2Component c,
                                      const fmi2ValueReference vr[],
                                      size_t nvr, const fmi2Boolean value[])
{
    FORWARD(SetBoolean, vr, nvr, value);
}

SHIM_EXPORT fmi2Status fmi2SetString(fmi2Component c,
                                     const fmi2ValueReference vr[],
                                     size_t nvr, const fmi2String value[])
{
    FORWARD(SetString, vr, nvr, value);
}

SHIM_EXPORT fmi2Status fmi2GetFMUstate(fmi2Component c,
                                       fmi2FMUstate *FMUstate)
{
    FORWARD(GetFMUstate, FMUstate);
}

SHIM_EXPORT fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate)
{
    FORWARD(SetFMUstate, FMUstate);
}

SHIM_EXPORT fmi2Status fmi2FreeFMUstate(fmi2Component c,
                                        fmi2FMUstate *FMUstate)
{
    FORWARD(FreeFMUstate, FMUstate);
}

SHIM_EXPORT fmi2Status fmi2SerializedFMUstateSize(fmi2Component c,
                                                  fmi2FMUstate FMUstate,
                                                  size_t *size)
{
    FORWARD(SerializedFMUstateSize, FMUstate, size);
}

SHIM_EXPORT fmi2Status fmi2SerializeFMUstate(fmi2Component c,
                                             fmi2FMUstate FMUstate,
                                             fmi2Byte serializedState[],
                                             size_t size)
{
    FORWARD(SerializeFMUstate, FMUstate, serializedState, size);
}

SHIM_EXPORT fmi2Status fmi2DeSerializeFMUstate(fmi2Component c,
                                               const fmi2Byte serializedState[],
                                               size_t size,
                                               fmi2FMUstate *FMUstate)
{
    FORWARD(DeSerializeFMUstate, serializedState, size, FMUstate);
}

SHIM_EXPORT fmi2Status fmi2GetDirectionalDerivative(
    fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
    const fmi2ValueReference vKnown_ref[], size_t nKnown,
    const fmi2Real dvKnown[], fmi2Real dvUnknown[])
{
    FORWARD(GetDirectionalDerivative, vUnknown_ref, nUnknown, vKnown_ref,
            nKnown, dvKnown, dvUnknown);
}

SHIM_EXPORT fmi2Status fmi2SetRealInputDerivatives(
    fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
    const fmi2Integer order[], const fmi2Real value[])
{
    FORWARD(SetRealInputDerivatives, vr, nvr, order, value);
}

SHIM_EXPORT fmi2Status fmi2GetRealOutputDerivatives(
    fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
    const fmi2Integer order[], fmi2Real value[])
{
    FORWARD(GetRealOutputDerivatives, vr, nvr, order, value);
}

SHIM_EXPORT fmi2Status fmi2DoStep(fmi2Component c,
                                  fmi2Real currentCommunicationPoint,
                                  fmi2Real communicationStepSize,
                                  fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    GUARD(DoStep);
    if (s->fast_on) {
        return call_slave(s, s->fast.do_step, 1, currentCommunicationPoint, communicationStepSize, "fmi2DoStep");
    }
    st = g_api.DoStep(s->real, currentCommunicationPoint,
                      communicationStepSize, noSetFMUStatePriorToCurrentPoint);
    if (st == fmi2Discard && s->worst >= fmi2Error) {
        /* do_step returned False after logging an error. */
        return s->worst == fmi2Fatal ? fmi2Fatal : fmi2Error;
    }
    return worse(st, s->worst);
}

SHIM_EXPORT fmi2Status fmi2CancelStep(fmi2Component c) { FORWARD0(CancelStep); }

SHIM_EXPORT fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k,
                                     fmi2Status *value)
{
    FORWARD(GetStatus, k, value);
}

SHIM_EXPORT fmi2Status fmi2GetRealStatus(fmi2Component c,
                                         const fmi2StatusKind k,
                                         fmi2Real *value)
{
    FORWARD(GetRealStatus, k, value);
}

SHIM_EXPORT fmi2Status fmi2GetIntegerStatus(fmi2Component c,
                                            const fmi2StatusKind k,
                                            fmi2Integer *value)
{
    FORWARD(GetIntegerStatus, k, value);
}

SHIM_EXPORT fmi2Status fmi2GetBooleanStatus(fmi2Component c,
                                            const fmi2StatusKind k,
                                            fmi2Boolean *value)
{
    FORWARD(GetBooleanStatus, k, value);
}

SHIM_EXPORT fmi2Status fmi2GetStringStatus(fmi2Component c,
                                           const fmi2StatusKind k,
                                           fmi2String *value)
{
    FORWARD(GetStringStatus, k, value);
}
