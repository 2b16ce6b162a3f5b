/* A minimal non-Python FMI 2.0 co-simulation host, as a C or C++ tool would be.
 *
 * usage: dropin_fmi2_host UNZIPPED_FMU_DIR MODEL_IDENTIFIER GUID STEP N_IN N_OUT VR...
 *   VR...: N_IN input value references, then N_OUT output value references.
 * stdin: one line of N_IN input values per communication step.
 * stdout: one line per communication point (t0 included): t, then the N_OUT outputs, %.17g.
 *
 * Before any step the inputs are set during initialization from the first stdin line, as a
 * master does; at t_k = k * STEP it sets the inputs of line k, calls fmi2DoStep(t_k, STEP) and
 * prints the outputs at t_k+1. If the environment variable RPIC_HOST_LIBPYTHON names a file,
 * it is dlopen'ed with RTLD_GLOBAL first (the alternative to LD_PRELOAD).
 * Build: cc -o dropin_fmi2_host dropin_fmi2_host.c -ldl
 */
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

typedef void *fmi2Component;
typedef void *fmi2ComponentEnvironment;
typedef unsigned int fmi2ValueReference;
typedef double fmi2Real;
typedef int fmi2Boolean;
typedef const char *fmi2String;
typedef enum { fmi2OK, fmi2Warning, fmi2Discard, fmi2Error, fmi2Fatal, fmi2Pending } fmi2Status;
typedef enum { fmi2ModelExchange, fmi2CoSimulation } fmi2Type;
typedef struct {
    void (*logger)(fmi2ComponentEnvironment, fmi2String, fmi2Status, fmi2String, fmi2String, ...);
    void *(*allocateMemory)(size_t, size_t);
    void (*freeMemory)(void *);
    void (*stepFinished)(fmi2ComponentEnvironment, fmi2Status);
    fmi2ComponentEnvironment componentEnvironment;
} fmi2CallbackFunctions;

typedef fmi2Component (*Instantiate)(fmi2String, fmi2Type, fmi2String, fmi2String,
                                     const fmi2CallbackFunctions *, fmi2Boolean, fmi2Boolean);
typedef fmi2Status (*SetupExperiment)(fmi2Component, fmi2Boolean, fmi2Real, fmi2Real, fmi2Boolean, fmi2Real);
typedef fmi2Status (*Simple)(fmi2Component);
typedef fmi2Status (*RealIO)(fmi2Component, const fmi2ValueReference *, size_t, fmi2Real *);
typedef fmi2Status (*DoStep)(fmi2Component, fmi2Real, fmi2Real, fmi2Boolean);
typedef void (*FreeInstance)(fmi2Component);

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String cat,
                   fmi2String msg, ...) {
    va_list ap;
    (void)env;
    fprintf(stderr, "[%s %d %s] ", name, (int)status, cat);
    va_start(ap, msg);
    vfprintf(stderr, msg, ap);
    va_end(ap);
    fputc('\n', stderr);
}

static void *sym(void *lib, const char *name) {
    void *f = dlsym(lib, name);
    if (!f) {
        fprintf(stderr, "missing symbol %s: %s\n", name, dlerror());
        exit(3);
    }
    return f;
}

#define CHECK(call)                                                          \
    do {                                                                     \
        fmi2Status s_ = (call);                                              \
        if (s_ > fmi2Warning) {                                              \
            fprintf(stderr, "%s failed with status %d\n", #call, (int)s_);  \
            return 4;                                                        \
        }                                                                    \
    } while (0)

static int read_inputs(fmi2Real *u, int n) {
    for (int i = 0; i < n; i++)
        if (scanf("%lf", &u[i]) != 1) return 0;
    return 1;
}

int main(int argc, char **argv) {
    if (argc < 7) {
        fprintf(stderr, "usage: %s DIR MODEL_ID GUID STEP N_IN N_OUT VR...\n", argv[0]);
        return 2;
    }
    const char *dir = argv[1], *id = argv[2], *guid = argv[3];
    double h = atof(argv[4]);
    int n_in = atoi(argv[5]), n_out = atoi(argv[6]);
    if (argc != 7 + n_in + n_out) {
        fprintf(stderr, "expected %d value references\n", n_in + n_out);
        return 2;
    }
    fmi2ValueReference vr_in[64], vr_out[64];
    for (int i = 0; i < n_in; i++) vr_in[i] = (fmi2ValueReference)atoi(argv[7 + i]);
    for (int i = 0; i < n_out; i++) vr_out[i] = (fmi2ValueReference)atoi(argv[7 + n_in + i]);

    const char *libpython = getenv("RPIC_HOST_LIBPYTHON");
    if (libpython && *libpython && !dlopen(libpython, RTLD_NOW | RTLD_GLOBAL)) {
        fprintf(stderr, "cannot load %s: %s\n", libpython, dlerror());
        return 3;
    }
    char path[4096], uri[4096];
    snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", dir, id);
    void *lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!lib) {
        fprintf(stderr, "cannot load %s: %s\n", path, dlerror());
        return 3;
    }
    snprintf(uri, sizeof uri, "file://%s/resources", dir);

    Instantiate instantiate = (Instantiate)sym(lib, "fmi2Instantiate");
    SetupExperiment setup = (SetupExperiment)sym(lib, "fmi2SetupExperiment");
    Simple enter = (Simple)sym(lib, "fmi2EnterInitializationMode");
    Simple exit_init = (Simple)sym(lib, "fmi2ExitInitializationMode");
    Simple terminate = (Simple)sym(lib, "fmi2Terminate");
    RealIO set_real = (RealIO)sym(lib, "fmi2SetReal");
    RealIO get_real = (RealIO)sym(lib, "fmi2GetReal");
    DoStep do_step = (DoStep)sym(lib, "fmi2DoStep");
    FreeInstance free_instance = (FreeInstance)sym(lib, "fmi2FreeInstance");

    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2Component c = instantiate("host", fmi2CoSimulation, guid, uri, &cb, 0, 1);
    if (!c) {
        fprintf(stderr, "fmi2Instantiate returned NULL\n");
        return 4;
    }
    fmi2Real u[64], y[64];
    CHECK(setup(c, 0, 0.0, 0.0, 0, 0.0));
    CHECK(enter(c));
    int have = read_inputs(u, n_in);
    if (have) CHECK(set_real(c, vr_in, n_in, u));
    CHECK(exit_init(c));
    CHECK(get_real(c, vr_out, n_out, y));
    printf("%.17g", 0.0);
    for (int i = 0; i < n_out; i++) printf(" %.17g", y[i]);
    printf("\n");
    for (long k = 0; have; k++) {
        double t = k * h;
        CHECK(set_real(c, vr_in, n_in, u));
        CHECK(do_step(c, t, h, 1));
        CHECK(get_real(c, vr_out, n_out, y));
        printf("%.17g", (k + 1) * h);
        for (int i = 0; i < n_out; i++) printf(" %.17g", y[i]);
        printf("\n");
        have = read_inputs(u, n_in);
    }
    CHECK(terminate(c));
    free_instance(c);
    return 0;
}
