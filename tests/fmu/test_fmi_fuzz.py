"""A fuzz test of the FMU binary (issue 8, item 3).

A hostile C host (compiled here from FUZZ_HOST_SOURCE) makes random sequences of fmi2 calls with
random arguments against each FMU, thousands per run: most of what a well-behaved master does,
mixed with misuse (wrong state, unknown and near-2^32 value references, wrong types, NULL arrays
and absurd lengths, non-finite and huge values, bad times and step sizes, unsupported
functions, odd resource locations, a wrong GUID, a NULL instance). An oracle of the FMI 2.0 rules
judges every answer. A run fails on any crash, on fmi2OK (or fmi2Warning, fmi2Discard) after a
violation, and on a non-OK status without a logged message. Every run is a child process; both
FMUs, with and without the fast path. Seeds that once found a failure stay as fixed cases.
"""
from __future__ import annotations

import random
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from fmpy import read_model_description

from c_hosts import compile_c_host

if not sys.platform.startswith("linux"):
    pytest.skip("the FMUs' binary is Linux only", allow_module_level=True)

# seed -> what it found (the run's call sequence is the host's: keep both together)
FOUND = {
    1: "fmi2SetReal with vr = NULL and nvr = the number of inputs crashed in the fast path's memcmp",
}
SEEDS = sorted(FOUND) + [2, 3]
CALLS = 3000
TYPES = {"Real": "R", "Integer": "I", "Boolean": "B", "String": "S", "Enumeration": "I"}
CAUSALITY = {"parameter": "p", "input": "i", "output": "o", "calculatedParameter": "c", "local": "l",
             "independent": "l"}
VARIABILITY = {"fixed": "f", "tunable": "t", "constant": "c", "discrete": "d", "continuous": "k", None: "k"}

FUZZ_HOST_SOURCE = r'''/* A hostile FMI 2.0 co-simulation host: random sequences of fmi2 calls with random arguments,
 * misuse included, checked against an oracle of the FMI 2.0 rules.
 *
 * usage: fuzz_host UNZIPPED_DIR MODEL_ID GUID VARS_FILE SEED NCALLS
 *   VARS_FILE: one line per variable: "vr type causality variability" (type R I B S;
 *   causality p i o c l; variability f t c d k (fixed tunable constant discrete continuous)).
 * Fails (exit 1, one line per failure on stdout) on an fmi2OK/fmi2Warning/fmi2Discard answer
 * to a violation, and on a non-OK status without a logged message. A crash is the caller's to
 * see. Exit 0: all calls answered as the rules say.
 */
#include <dlfcn.h>
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2FunctionTypes.h" /* the standard's types (fmus/shim.py FMI_HEADERS) */

static fmi2InstantiateTYPE *Instantiate;
static fmi2FreeInstanceTYPE *FreeInstance;
static fmi2SetDebugLoggingTYPE *SetDebugLogging;
static fmi2SetupExperimentTYPE *SetupExperiment;
static fmi2EnterInitializationModeTYPE *EnterInit;
static fmi2ExitInitializationModeTYPE *ExitInit;
static fmi2TerminateTYPE *Terminate;
static fmi2ResetTYPE *Reset;
static fmi2CancelStepTYPE *CancelStep;
static fmi2GetRealTYPE *GetReal;
static fmi2GetIntegerTYPE *GetInteger;
static fmi2GetBooleanTYPE *GetBoolean;
static fmi2GetStringTYPE *GetString;
static fmi2SetRealTYPE *SetReal;
static fmi2SetIntegerTYPE *SetInteger;
static fmi2SetBooleanTYPE *SetBoolean;
static fmi2SetStringTYPE *SetString;
static fmi2GetFMUstateTYPE *GetFMUstate;
static fmi2SetFMUstateTYPE *SetFMUstate;
static fmi2FreeFMUstateTYPE *FreeFMUstate;
static fmi2SerializedFMUstateSizeTYPE *SerializedSize;
static fmi2SerializeFMUstateTYPE *Serialize;
static fmi2DeSerializeFMUstateTYPE *DeSerialize;
static fmi2GetDirectionalDerivativeTYPE *GetDirDer;
static fmi2SetRealInputDerivativesTYPE *SetInDer;
static fmi2GetRealOutputDerivativesTYPE *GetOutDer;
static fmi2DoStepTYPE *DoStep;
static fmi2GetStatusTYPE *GetStatus;
static fmi2GetRealStatusTYPE *GetRealStatus;
static fmi2GetIntegerStatusTYPE *GetIntegerStatus;
static fmi2GetBooleanStatusTYPE *GetBooleanStatus;
static fmi2GetStringStatusTYPE *GetStringStatus;

typedef struct {
    unsigned vr;
    char type, caus, var;
} Var;
static Var vars[512];
static int nvars;
static unsigned max_vr;

enum { S_NONE = 0, S_INST = 1, S_INIT = 2, S_STEP = 4, S_FAILED = 8, S_TERM = 16, S_ERR = 32, S_FATAL = 64 };
static int state = S_NONE;
static fmi2Component comp;
static double t_now;
static int time_known, stop_def;
static double stop_time;
static int logging_on = 1;

static int n_msgs, failures;
static long steps_ok, errors_seen, violations;
static int visited;
static long call_no;
static const char *cur_fn = "";
static char last_msg[512];

static uint64_t rng;
static uint64_t next_u64(void)
{
    rng ^= rng << 13;
    rng ^= rng >> 7;
    rng ^= rng << 17;
    return rng;
}
static int rnd(int n) { return (int)(next_u64() % (uint64_t)n); }
static double unif(void) { return (double)(next_u64() >> 11) / 9007199254740992.0; }

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String cat,
                   fmi2String msg, ...)
{
    va_list ap;
    (void)env, (void)status;
    if (name == NULL || cat == NULL || msg == NULL) {
        printf("FAIL call %ld %s: logger called with a NULL string\n", call_no, cur_fn);
        failures++;
        return;
    }
    va_start(ap, msg);
    vsnprintf(last_msg, sizeof last_msg, msg, ap); /* as a C host does: the message is a format */
    va_end(ap);
    n_msgs++;
}

static fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};

enum { LEGIT, VIOLATION, MODEL_ERROR };

/* the oracle's verdict on one call's answer */
static void check(int kind, fmi2Status st, int component_known)
{
    const char *kinds[] = {"legit", "violation", "model error"};
    if ((kind == VIOLATION || kind == MODEL_ERROR) && st < fmi2Error) {
        printf("FAIL call %ld %s (%s): answered %d\n", call_no, cur_fn, kinds[kind], (int)st);
        failures++;
    }
    if (st != fmi2OK && component_known && logging_on && n_msgs == 0) {
        printf("FAIL call %ld %s (%s): status %d without a logged message\n", call_no, cur_fn, kinds[kind], (int)st);
        failures++;
    }
    if (kind == VIOLATION) violations++;
    if (st >= fmi2Error) errors_seen++;
    visited |= state;
    if (kind != VIOLATION && st >= fmi2Error && state != S_NONE) {
        state = st == fmi2Fatal ? S_FATAL : S_ERR;
    }
}

#define CALL(name) (cur_fn = (name), n_msgs = 0, ++call_no)

static const Var *find(unsigned vr)
{
    int i;
    for (i = 0; i < nvars; i++)
        if (vars[i].vr == vr) return &vars[i];
    return NULL;
}

static unsigned random_vr(char type)
{
    int k = rnd(10);
    if (k < 7) {
        /* a variable, mostly of the wanted type */
        int tries;
        for (tries = 0; tries < 20; tries++) {
            const Var *v = &vars[rnd(nvars)];
            if (v->type == type || rnd(4) == 0) return v->vr;
        }
        return vars[rnd(nvars)].vr;
    }
    switch (rnd(5)) {
    case 0: return max_vr + 1 + (unsigned)rnd(5);
    case 1: return 0xFFFFFFFFu;
    case 2: return 0x80000000u;
    case 3: return 0xFFFFFFFFu - (unsigned)rnd(40);
    default: return (unsigned)next_u64();
    }
}

static double random_real(void)
{
    static const double special[] = {0.0, 1.0, -1.0, 1e200, -1e200, 1e-300, 0.5, 2.0, 1e308};
    switch (rnd(12)) {
    case 0: return NAN;
    case 1: return INFINITY;
    case 2: return -INFINITY;
    case 3: case 4: case 5: return special[rnd(9)];
    default: return (unif() - 0.5) * 2.0;
    }
}

static int settable(const Var *v)
{
    if (v->caus == 'i') return state & (S_INST | S_INIT | S_STEP);
    if (v->caus == 'p' && v->var == 't') return state & (S_INST | S_INIT | S_STEP);
    if (v->caus == 'p' && v->var == 'f') return state & (S_INST | S_INIT);
    return 0;
}

#define GETTABLE (S_INIT | S_STEP | S_FAILED | S_TERM | S_ERR)
#define SETTABLE (S_INST | S_INIT | S_STEP)
#define ANY_BUT_FATAL (S_INST | S_INIT | S_STEP | S_FAILED | S_TERM | S_ERR)

static fmi2ValueReference vrs[8];
static char rtypes[] = "RIBS";

/* a random getter or setter; `normal`: a call the flow would make */
static void get_or_set(int set, char type, int normal)
{
    fmi2Real rv[8];
    fmi2Integer iv[8];
    fmi2Boolean bv[8];
    fmi2String sv[8];
    size_t nvr = (size_t)rnd(5), i;
    const fmi2ValueReference *vrp = vrs;
    void *valp;
    int kind = LEGIT, nonfinite = 0, arrays_bad = 0;
    fmi2Status st;
    for (i = 0; i < nvr; i++) {
        vrs[i] = normal ? 0 : random_vr(type);
        if (normal) {
            /* an input (set) or any variable (get) of the type */
            int tries;
            for (tries = 0; tries < 100; tries++) {
                const Var *v = &vars[rnd(nvars)];
                if (v->type == type && (!set || v->caus == 'i' || (v->caus == 'p' && (state & (S_INST | S_INIT))))) {
                    vrs[i] = v->vr;
                    break;
                }
            }
        }
        rv[i] = normal ? (unif() - 0.5) : random_real();
        iv[i] = normal ? rnd(2) : (int)next_u64();
        bv[i] = rnd(2);
        sv[i] = rnd(6) == 0 ? NULL : "x";
    }
    valp = type == 'R' ? (void *)rv : type == 'I' ? (void *)iv : type == 'B' ? (void *)bv : (void *)sv;
    if (!normal && rnd(8) == 0) {
        switch (rnd(4)) {
        case 0: vrp = NULL; if (nvr == 0) nvr = 1; arrays_bad = 1; break;
        case 1: valp = NULL; if (nvr == 0) nvr = 2; arrays_bad = 1; break;
        case 2: nvr = (size_t)-1; arrays_bad = 1; break;
        default: nvr = (size_t)1 << 40; arrays_bad = 1; break;
        }
    }
    if (!(state & (set ? SETTABLE : GETTABLE))) kind = VIOLATION;
    if (arrays_bad && nvr > 0) kind = VIOLATION;
    for (i = 0; kind == LEGIT && i < nvr; i++) {
        const Var *v = find(vrs[i]);
        if (v == NULL || v->type != type) kind = VIOLATION;
        else if (set && !settable(v)) kind = VIOLATION;
        else if (set && type == 'S' && sv[i] == NULL) kind = VIOLATION;
        else if (set && type == 'R' && !isfinite(rv[i])) nonfinite = 1;
    }
    if (kind == LEGIT && nonfinite) kind = MODEL_ERROR;
    if (set) {
        switch (type) {
        case 'R': CALL("fmi2SetReal"); st = SetReal(comp, vrp, nvr, valp); break;
        case 'I': CALL("fmi2SetInteger"); st = SetInteger(comp, vrp, nvr, valp); break;
        case 'B': CALL("fmi2SetBoolean"); st = SetBoolean(comp, vrp, nvr, valp); break;
        default: CALL("fmi2SetString"); st = SetString(comp, vrp, nvr, valp); break;
        }
    } else {
        switch (type) {
        case 'R': CALL("fmi2GetReal"); st = GetReal(comp, vrp, nvr, valp); break;
        case 'I': CALL("fmi2GetInteger"); st = GetInteger(comp, vrp, nvr, valp); break;
        case 'B': CALL("fmi2GetBoolean"); st = GetBoolean(comp, vrp, nvr, valp); break;
        default: CALL("fmi2GetString"); st = GetString(comp, vrp, nvr, valp); break;
        }
        if (st == fmi2OK && type == 'S') {
            for (i = 0; i < nvr; i++)
                if (((fmi2String *)valp)[i] == NULL) {
                    printf("FAIL call %ld fmi2GetString: NULL string with fmi2OK\n", call_no);
                    failures++;
                }
        }
    }
    check(kind, st, 1);
}

static const char *dir, *model_id, *guid;

static void percent_encode(const char *in, char *out, size_t n)
{
    size_t j = 0;
    for (; *in && j + 4 < n; in++) {
        unsigned char c = (unsigned char)*in;
        if (c == '/' || (rnd(2) && ((c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9'))))
            out[j++] = (char)c;
        else
            j += (size_t)snprintf(out + j, n - j, "%%%02X", c);
    }
    out[j] = '\0';
}

static void instantiate(int normal)
{
    char loc[8192], res[4096];
    const char *name = "fuzz", *g = guid;
    fmi2Type type = fmi2CoSimulation;
    int kind = LEGIT, nofunc = 0;
    const char *locp = loc;
    snprintf(res, sizeof res, "%s/resources", dir);
    switch (normal ? 0 : rnd(14)) {
    case 0: snprintf(loc, sizeof loc, "file://%s", res); break;
    case 1: snprintf(loc, sizeof loc, "file:%s", res); break;
    case 2: snprintf(loc, sizeof loc, "file://localhost%s/", res); break;
    case 3: { char enc[8000]; percent_encode(res, enc, sizeof enc); snprintf(loc, sizeof loc, "file://%s", enc); break; }
    case 4: snprintf(loc, sizeof loc, "file://%s/nonexistent", res); kind = VIOLATION; break;
    case 5: snprintf(loc, sizeof loc, "file://%s%%", res); kind = VIOLATION; break;
    case 6: snprintf(loc, sizeof loc, "file://%s%%G1", res); kind = VIOLATION; break;
    case 7: snprintf(loc, sizeof loc, "http://example.org%s", res); kind = VIOLATION; break;
    case 8: snprintf(loc, sizeof loc, "file://otherhost%s", res); kind = VIOLATION; break;
    case 9: locp = NULL; kind = VIOLATION; break;
    case 10: snprintf(loc, sizeof loc, "file://%s", res); g = "{not-the-guid}"; kind = VIOLATION; break;
    case 11: snprintf(loc, sizeof loc, "file://%s", res); name = rnd(2) ? NULL : ""; kind = VIOLATION; break;
    case 12: snprintf(loc, sizeof loc, "file://%s", res); type = fmi2ModelExchange; kind = VIOLATION; break;
    default: snprintf(loc, sizeof loc, "file://%s", res); nofunc = 1; kind = VIOLATION; break;
    }
    CALL("fmi2Instantiate");
    comp = Instantiate(name, type, g, locp, nofunc ? NULL : &cb, 0, 1);
    logging_on = 1;
    if (kind == VIOLATION && comp != NULL) {
        printf("FAIL call %ld fmi2Instantiate (violation): returned an instance\n", call_no);
        failures++;
    }
    if (comp == NULL && !nofunc && n_msgs == 0) {
        printf("FAIL call %ld fmi2Instantiate: NULL without a logged message\n", call_no);
        failures++;
    }
    if (kind == LEGIT && comp == NULL) {
        printf("FAIL call %ld fmi2Instantiate: a valid call returned NULL (%s)\n", call_no, last_msg);
        failures++;
    }
    if (comp != NULL) {
        FreeInstance(comp); /* keep at most one instance: re-instantiate the normal way */
        comp = NULL;
    }
    CALL("fmi2Instantiate");
    comp = Instantiate("fuzz", fmi2CoSimulation, guid, loc[0] && locp ? loc : "", &cb, 0, 1);
    if (comp == NULL) { /* the variant was bad: the plain URI */
        snprintf(loc, sizeof loc, "file://%s", res);
        comp = Instantiate("fuzz", fmi2CoSimulation, guid, loc, &cb, 0, 1);
    }
    if (comp == NULL) {
        printf("FAIL call %ld fmi2Instantiate: cannot instantiate (%s)\n", call_no, last_msg);
        exit(1);
    }
    state = S_INST;
    time_known = stop_def = 0;
}

static void do_step(int normal)
{
    double t = t_now, h = 1e-3;
    int kind = LEGIT;
    fmi2Status st;
    if (!normal) {
        switch (rnd(8)) {
        case 0: h = 0.0; break;
        case 1: h = -1e-3; break;
        case 2: h = NAN; break;
        case 3: t = t_now + 0.5; break;
        case 4: t = NAN; break;
        case 5: h = INFINITY; break;
        default: h = 1e-5 + unif() * 5e-3; break;
        }
    }
    if (!(state & S_STEP) || !(isfinite(h) && h > 0) || !isfinite(t)) kind = VIOLATION;
    else if (time_known && fabs(t - t_now) > 1e-9 * fmax(fabs(t_now), h)) kind = VIOLATION;
    else if (stop_def && t + h > stop_time + 1e-9 * fmax(fabs(stop_time), h)) kind = VIOLATION;
    CALL("fmi2DoStep");
    st = DoStep(comp, t, h, 1);
    check(kind, st, 1);
    if (kind == LEGIT && st <= fmi2Warning) {
        t_now = t + h;
        time_known = 1;
        steps_ok++;
    } else if (kind == LEGIT && st == fmi2Discard) {
        state = S_FAILED;
    }
}

static void simple(const char *fn, fmi2Status (*f)(fmi2Component), int allowed, int next)
{
    int kind = (state & allowed) ? LEGIT : VIOLATION;
    fmi2Status st;
    CALL(fn);
    st = f(comp);
    check(kind, st, 1);
    if (kind == LEGIT && st <= fmi2Warning) {
        state = next;
        if (next == S_INST) time_known = stop_def = 0, logging_on = logging_on;
    } else if (kind == LEGIT && f == Reset) {
        /* a reset that fails leaves an instance in the error state */
    }
}

static void setup(int normal)
{
    int told = rnd(2), stopd = normal ? rnd(2) : rnd(2);
    double tol = normal ? 1e-6 : random_real(), start = normal ? 0.0 : (rnd(3) ? 0.0 : random_real());
    double stop = normal ? 100.0 : random_real();
    int kind = LEGIT;
    fmi2Status st;
    if (!(state & S_INST) || !isfinite(start) || (told && !(isfinite(tol) && tol > 0)) ||
        (stopd && !(isfinite(stop) && stop >= start)))
        kind = VIOLATION;
    CALL("fmi2SetupExperiment");
    st = SetupExperiment(comp, told, tol, start, stopd, stop);
    check(kind, st, 1);
    if (kind == LEGIT && st <= fmi2Warning) {
        t_now = start;
        time_known = 1;
        stop_def = stopd;
        stop_time = stop;
    }
}

static void debug_logging(int normal)
{
    static const char *all[] = {"logStatusWarning", "logStatusDiscard", "logStatusError", "logStatusFatal", "logAll"};
    const char *cats[3];
    const char **cp = NULL;
    size_t n = 0;
    int kind = (state & ANY_BUT_FATAL) ? LEGIT : VIOLATION, on = 1;
    fmi2Status st;
    switch (normal ? 0 : rnd(6)) {
    case 0: break;
    case 1: cp = all; n = 5; break;
    case 2: n = 2; kind = VIOLATION; break;                     /* NULL array */
    case 3: cats[0] = "logAll"; cats[1] = "noSuchCategory"; cp = cats; n = 2; kind = VIOLATION; break;
    case 4: cats[0] = NULL; cp = cats; n = 1; kind = VIOLATION; break;
    default: on = 0; break;
    }
    CALL("fmi2SetDebugLogging");
    st = SetDebugLogging(comp, on, n, cp);
    check(kind, st, 1);
    if (kind == LEGIT && st == fmi2OK) logging_on = on;
    if (!logging_on && rnd(2)) { /* back on, so messages can be checked */
        CALL("fmi2SetDebugLogging");
        st = SetDebugLogging(comp, 1, 0, NULL);
        if (st == fmi2OK) logging_on = 1;
    }
}

static void unsupported(void)
{
    fmi2FMUstate fs = NULL;
    size_t size = 0;
    fmi2Byte buf[16];
    fmi2Real r[2] = {0, 0};
    fmi2Integer ord[2] = {1, 1};
    fmi2ValueReference v[2] = {vars[0].vr, vars[0].vr};
    fmi2Status st;
    switch (rnd(10)) {
    case 0: CALL("fmi2GetFMUstate"); st = GetFMUstate(comp, rnd(2) ? &fs : NULL); break;
    case 1: CALL("fmi2SetFMUstate"); st = SetFMUstate(comp, rnd(2) ? (void *)buf : NULL); break;
    case 2: CALL("fmi2FreeFMUstate"); fs = buf; st = FreeFMUstate(comp, rnd(2) ? &fs : NULL); break;
    case 3: CALL("fmi2SerializedFMUstateSize"); st = SerializedSize(comp, buf, rnd(2) ? &size : NULL); break;
    case 4: CALL("fmi2SerializeFMUstate"); st = Serialize(comp, buf, buf, sizeof buf); break;
    case 5: CALL("fmi2DeSerializeFMUstate"); st = DeSerialize(comp, buf, sizeof buf, &fs); break;
    case 6: CALL("fmi2GetDirectionalDerivative"); st = GetDirDer(comp, v, 1, v, 1, r, r); break;
    case 7: CALL("fmi2SetRealInputDerivatives"); st = SetInDer(comp, v, 2, ord, r); break;
    case 8: CALL("fmi2GetRealOutputDerivatives"); st = GetOutDer(comp, v, 2, ord, r); break;
    default: CALL("fmi2CancelStep"); st = CancelStep(comp); break;
    }
    check(VIOLATION, st, 1);
}

static void status_call(int normal)
{
    int k = normal ? rnd(4) : (rnd(5) ? rnd(4) : (rnd(2) ? -1 : 7 + rnd(100)));
    int which = rnd(5), null_value = !normal && rnd(6) == 0;
    fmi2Status sv;
    fmi2Real rv;
    fmi2Integer iv;
    fmi2Boolean bv;
    fmi2String strv;
    fmi2Status st;
    int kind = (state & (S_STEP | S_FAILED | S_TERM | S_ERR)) && k >= 0 && k <= 3 && !null_value ? LEGIT : VIOLATION;
    switch (which) {
    case 0: CALL("fmi2GetStatus"); st = GetStatus(comp, k, null_value ? NULL : &sv); break;
    case 1: CALL("fmi2GetRealStatus"); st = GetRealStatus(comp, k, null_value ? NULL : &rv); break;
    case 2: CALL("fmi2GetIntegerStatus"); st = GetIntegerStatus(comp, k, null_value ? NULL : &iv); break;
    case 3: CALL("fmi2GetBooleanStatus"); st = GetBooleanStatus(comp, k, null_value ? NULL : &bv); break;
    default: CALL("fmi2GetStringStatus"); st = GetStringStatus(comp, k, null_value ? NULL : &strv); break;
    }
    /* a status that does not exist for the function is fmi2Discard: not an error */
    if (kind == LEGIT && st == fmi2Discard) {
        check(LEGIT, st, 1);
        return;
    }
    check(kind, st, 1);
}

static void null_component(void)
{
    fmi2Real r = 0;
    fmi2ValueReference v = vars[0].vr;
    fmi2Status st;
    switch (rnd(6)) {
    case 0: CALL("fmi2DoStep(NULL)"); st = DoStep(NULL, 0.0, 1e-3, 1); break;
    case 1: CALL("fmi2GetReal(NULL)"); st = GetReal(NULL, &v, 1, &r); break;
    case 2: CALL("fmi2SetReal(NULL)"); st = SetReal(NULL, &v, 1, &r); break;
    case 3: CALL("fmi2EnterInitializationMode(NULL)"); st = EnterInit(NULL); break;
    case 4: CALL("fmi2Terminate(NULL)"); st = Terminate(NULL); break;
    default: CALL("fmi2SetDebugLogging(NULL)"); st = SetDebugLogging(NULL, 1, 0, NULL); break;
    }
    check(VIOLATION, st, 0);
    CALL("fmi2FreeInstance(NULL)");
    FreeInstance(NULL);
}

/* what a well-behaved master does next in this state */
static void normal_step(void)
{
    switch (state) {
    case S_INST:
        if (!time_known && rnd(3)) setup(1);
        else if (rnd(4) == 0) get_or_set(1, 'R', 1);
        else simple("fmi2EnterInitializationMode", EnterInit, S_INST, S_INIT);
        break;
    case S_INIT:
        if (rnd(3) == 0) get_or_set(rnd(2), 'R', 1);
        else simple("fmi2ExitInitializationMode", ExitInit, S_INIT, S_STEP);
        break;
    case S_STEP:
        if (rnd(40) == 0) simple("fmi2Terminate", Terminate, S_STEP | S_FAILED, S_TERM);
        else if (rnd(3) == 0) do_step(1);
        else get_or_set(rnd(2), 'R', 1);
        break;
    case S_FAILED:
        simple("fmi2Terminate", Terminate, S_STEP | S_FAILED, S_TERM);
        break;
    case S_TERM:
        if (rnd(2)) get_or_set(0, 'R', 1);
        else simple("fmi2Reset", Reset, ANY_BUT_FATAL, S_INST);
        break;
    case S_ERR:
        if (rnd(3) == 0) get_or_set(0, 'R', 1);
        else simple("fmi2Reset", Reset, ANY_BUT_FATAL, S_INST);
        break;
    default: /* fatal: start again */
        CALL("fmi2FreeInstance");
        FreeInstance(comp);
        comp = NULL;
        instantiate(1);
    }
}

static void random_call(void)
{
    switch (rnd(16)) {
    case 0: case 1: get_or_set(0, rtypes[rnd(4)], 0); break;
    case 2: case 3: get_or_set(1, rtypes[rnd(4)], 0); break;
    case 4: do_step(0); break;
    case 5: setup(0); break;
    case 6: simple("fmi2EnterInitializationMode", EnterInit, S_INST, S_INIT); break;
    case 7: simple("fmi2ExitInitializationMode", ExitInit, S_INIT, S_STEP); break;
    case 8: simple("fmi2Terminate", Terminate, S_STEP | S_FAILED, S_TERM); break;
    case 9: simple("fmi2Reset", Reset, ANY_BUT_FATAL, S_INST); break;
    case 10: debug_logging(0); break;
    case 11: unsupported(); break;
    case 12: status_call(0); break;
    case 13: null_component(); break;
    case 14:
        if (rnd(4) == 0) {
            CALL("fmi2FreeInstance");
            FreeInstance(comp);
            comp = NULL;
            instantiate(0);
        } else {
            get_or_set(0, 'R', 0);
        }
        break;
    default: do_step(1); break;
    }
}

#define SYM(var, name)                                              \
    do {                                                            \
        *(void **)&var = dlsym(lib, name);                          \
        if (var == NULL) {                                          \
            fprintf(stderr, "missing %s\n", name);                  \
            return 2;                                               \
        }                                                           \
    } while (0)

int main(int argc, char **argv)
{
    char path[4096];
    void *lib;
    FILE *f;
    long ncalls, i;
    if (argc != 7) {
        fprintf(stderr, "usage: %s DIR MODEL_ID GUID VARS SEED NCALLS\n", argv[0]);
        return 2;
    }
    dir = argv[1], model_id = argv[2], guid = argv[3];
    rng = strtoull(argv[5], NULL, 10) * 2654435761u + 88172645463325252ull;
    ncalls = atol(argv[6]);
    f = fopen(argv[4], "r");
    if (f == NULL) return 2;
    while (nvars < 512) {
        char t, c, v;
        unsigned vr;
        if (fscanf(f, "%u %c %c %c", &vr, &t, &c, &v) != 4) break;
        vars[nvars].vr = vr, vars[nvars].type = t, vars[nvars].caus = c, vars[nvars].var = v;
        if (vr > max_vr) max_vr = vr;
        nvars++;
    }
    fclose(f);
    snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", dir, model_id);
    lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (lib == NULL) {
        fprintf(stderr, "cannot load %s: %s\n", path, dlerror());
        return 2;
    }
    SYM(Instantiate, "fmi2Instantiate");
    SYM(FreeInstance, "fmi2FreeInstance");
    SYM(SetDebugLogging, "fmi2SetDebugLogging");
    SYM(SetupExperiment, "fmi2SetupExperiment");
    SYM(EnterInit, "fmi2EnterInitializationMode");
    SYM(ExitInit, "fmi2ExitInitializationMode");
    SYM(Terminate, "fmi2Terminate");
    SYM(Reset, "fmi2Reset");
    SYM(CancelStep, "fmi2CancelStep");
    SYM(GetReal, "fmi2GetReal");
    SYM(GetInteger, "fmi2GetInteger");
    SYM(GetBoolean, "fmi2GetBoolean");
    SYM(GetString, "fmi2GetString");
    SYM(SetReal, "fmi2SetReal");
    SYM(SetInteger, "fmi2SetInteger");
    SYM(SetBoolean, "fmi2SetBoolean");
    SYM(SetString, "fmi2SetString");
    SYM(GetFMUstate, "fmi2GetFMUstate");
    SYM(SetFMUstate, "fmi2SetFMUstate");
    SYM(FreeFMUstate, "fmi2FreeFMUstate");
    SYM(SerializedSize, "fmi2SerializedFMUstateSize");
    SYM(Serialize, "fmi2SerializeFMUstate");
    SYM(DeSerialize, "fmi2DeSerializeFMUstate");
    SYM(GetDirDer, "fmi2GetDirectionalDerivative");
    SYM(SetInDer, "fmi2SetRealInputDerivatives");
    SYM(GetOutDer, "fmi2GetRealOutputDerivatives");
    SYM(DoStep, "fmi2DoStep");
    SYM(GetStatus, "fmi2GetStatus");
    SYM(GetRealStatus, "fmi2GetRealStatus");
    SYM(GetIntegerStatus, "fmi2GetIntegerStatus");
    SYM(GetBooleanStatus, "fmi2GetBooleanStatus");
    SYM(GetStringStatus, "fmi2GetStringStatus");
    instantiate(1);
    for (i = 0; i < ncalls && failures < 20; i++) {
        if (unif() < 0.6) normal_step();
        else random_call();
        fflush(stdout);
    }
    CALL("fmi2FreeInstance");
    FreeInstance(comp);
    printf("%ld calls (%ld violations, %ld non-OK answers, %ld steps done, states seen 0x%x), %d failures\n",
           call_no, violations, errors_seen, steps_ok, visited, failures);
    return failures ? 1 : 0;
}
'''


@pytest.fixture(scope="module")
def fuzz_host(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("fuzz_host")
    (folder / "fuzz_host.c").write_text(FUZZ_HOST_SOURCE)
    return compile_c_host(folder / "fuzz_host.c", folder / "fuzz_host")


@pytest.fixture(scope="module")
def unzipped(fmu_dir, tmp_path_factory) -> dict[str, tuple[Path, str, Path]]:
    """name -> (unzipped folder, GUID, the variable list the host reads)."""
    out = {}
    for name in ("ArmWall", "ImpedanceController", "PassivityLayer"):
        folder = tmp_path_factory.mktemp(name)
        zipfile.ZipFile(fmu_dir / f"{name}.fmu").extractall(folder)
        md = read_model_description(str(folder / "modelDescription.xml"))
        table = folder / "vars.txt"
        table.write_text("".join(f"{v.valueReference} {TYPES[v.type]} {CAUSALITY[v.causality]} "
                                 f"{VARIABILITY[v.variability]}\n" for v in md.modelVariables))
        out[name] = (folder, md.guid, table)
    return out


def fuzz(host: Path, target: tuple[Path, str, Path], name: str, seed: int, calls: int, fast: bool) -> None:
    folder, guid, table = target
    env = {"PATH": "/usr/bin:/bin"}  # a host with nothing set up
    if not fast:
        env["RPIC_FMU_FAST_PATH"] = "0"
    proc = subprocess.run([str(host), str(folder), name, guid, str(table), str(seed), str(calls)],
                          capture_output=True, text=True, env=env, timeout=600)
    where = f"{name}, seed {seed}, {calls} calls, fast path {'on' if fast else 'off'}"
    assert proc.returncode >= 0, f"{where}: killed by signal {-proc.returncode}\n{proc.stdout[-3000:]}"
    assert proc.returncode == 0, f"{where}:\n{proc.stdout[-3000:]}\n{proc.stderr[-2000:]}"
    summary = proc.stdout.splitlines()[-1]
    assert "0 failures" in summary and "steps done" in summary, summary


both = pytest.mark.parametrize("fast", [True, False], ids=["fast", "no-fast-path"])
models = pytest.mark.parametrize("name", ["ArmWall", "ImpedanceController", "PassivityLayer"])


@both
@models
@pytest.mark.parametrize("seed", SEEDS)
def test_fuzz_fixed_seeds(fuzz_host, unzipped, name, seed, fast):
    fuzz(fuzz_host, unzipped[name], name, seed, CALLS, fast)


@both
@models
def test_fuzz_a_fresh_seed(fuzz_host, unzipped, name, fast):
    """A new sequence each run (the seed is in the failure message: add it to FOUND)."""
    fuzz(fuzz_host, unzipped[name], name, random.randrange(10, 2**31), CALLS, fast)


@pytest.mark.slow
@both
@models
def test_fuzz_long(fuzz_host, unzipped, name, fast):
    for seed in random.sample(range(10, 2**31), 8):
        fuzz(fuzz_host, unzipped[name], name, seed, 20000, fast)
