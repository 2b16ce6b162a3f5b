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
    char name[128];
} ShimInstance;

static RealApi g_api;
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

/* Forwarding boilerplate: reset `worst`, call, merge status. */
#define FORWARD(fn, ...)                                                 \
    ShimInstance *s = (ShimInstance *)c;                                 \
    fmi2Status st;                                                       \
    if (s == NULL) {                                                     \
        return fmi2Error;                                                \
    }                                                                    \
    if (g_api.fn == NULL) {                                              \
        missing_function(s, "fmi2" #fn);                                 \
        return fmi2Error;                                                \
    }                                                                    \
    s->worst = fmi2OK;                                                   \
    st = g_api.fn(s->real, __VA_ARGS__);                                 \
    return worse(st, s->worst)

#define FORWARD0(fn)                                                     \
    ShimInstance *s = (ShimInstance *)c;                                 \
    fmi2Status st;                                                       \
    if (s == NULL) {                                                     \
        return fmi2Error;                                                \
    }                                                                    \
    if (g_api.fn == NULL) {                                              \
        missing_function(s, "fmi2" #fn);                                 \
        return fmi2Error;                                                \
    }                                                                    \
    s->worst = fmi2OK;                                                   \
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
    s->real = g_api.Instantiate(instanceName, fmuType, fmuGUID,
                                fmuResourceLocation, &s->realCallbacks,
                                visible, fmi2True);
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

SHIM_EXPORT fmi2Status fmi2Reset(fmi2Component c) { FORWARD0(Reset); }

SHIM_EXPORT fmi2Status fmi2GetReal(fmi2Component c,
                                   const fmi2ValueReference vr[], size_t nvr,
                                   fmi2Real value[])
{
    FORWARD(GetReal, vr, nvr, value);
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
    FORWARD(SetReal, vr, nvr, value);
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
    ShimInstance *s = (ShimInstance *)c;
    fmi2Status st;
    if (s == NULL) {
        return fmi2Error;
    }
    if (g_api.DoStep == NULL) {
        missing_function(s, "fmi2DoStep");
        return fmi2Error;
    }
    s->worst = fmi2OK;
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
