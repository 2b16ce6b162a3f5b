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
 * Build: cc -I FMI_HEADERS -o dropin_fmi2_host dropin_fmi2_host.c -ldl (FMI_HEADERS: fmus/shim.py, the
 * FMI 2.0 headers fmpy ships; tests/c_hosts.py builds it)
 */
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2FunctionTypes.h" /* the standard's types: build with -I FMI_HEADERS (fmus/shim.py) */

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

    fmi2InstantiateTYPE *instantiate = (fmi2InstantiateTYPE *)sym(lib, "fmi2Instantiate");
    fmi2SetupExperimentTYPE *setup = (fmi2SetupExperimentTYPE *)sym(lib, "fmi2SetupExperiment");
    fmi2EnterInitializationModeTYPE *enter = (fmi2EnterInitializationModeTYPE *)sym(lib, "fmi2EnterInitializationMode");
    fmi2ExitInitializationModeTYPE *exit_init = (fmi2ExitInitializationModeTYPE *)sym(lib, "fmi2ExitInitializationMode");
    fmi2TerminateTYPE *terminate = (fmi2TerminateTYPE *)sym(lib, "fmi2Terminate");
    fmi2SetRealTYPE *set_real = (fmi2SetRealTYPE *)sym(lib, "fmi2SetReal");
    fmi2GetRealTYPE *get_real = (fmi2GetRealTYPE *)sym(lib, "fmi2GetReal");
    fmi2DoStepTYPE *do_step = (fmi2DoStepTYPE *)sym(lib, "fmi2DoStep");
    fmi2FreeInstanceTYPE *free_instance = (fmi2FreeInstanceTYPE *)sym(lib, "fmi2FreeInstance");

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
