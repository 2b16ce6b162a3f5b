"""A defensive FMI layer (issue 8, item 2): one test per misuse of issue 8's "Why" list.

Each case runs in a child process (a crash there is a failed test, not a dead test run) that
calls the FMU's binary directly through ctypes, with fmpy's printf-formatting logger proxy in
front of a Python logger, as a C host formats messages. Every misuse must be answered with
fmi2Error and a message naming the call and the argument; the process must live on and exit
cleanly, and the instance must still do what a correct host asks of it. Both FMUs, with and
without the fast path.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest
from fmpy import read_model_description

from fmpy_hosts import CHILD_PREAMBLE

if not sys.platform.startswith("linux"):
    pytest.skip("the FMUs' binary is Linux only", allow_module_level=True)

FMUS = ["ArmWall", "ImpedanceController", "PassivityLayer"]

HARNESS = CHILD_PREAMBLE + r'''
import ctypes, json, math, os, sys
from ctypes import byref, c_char_p, c_double, c_int, c_size_t, c_uint, c_void_p, POINTER
from fmpy import read_model_description
from fmpy_hosts import host_callbacks, instantiate

UNZIPPED = sys.argv[1]
md = read_model_description(os.path.join(UNZIPPED, "modelDescription.xml"))
VR = {v.name: v.valueReference for v in md.modelVariables}
VARS = {v.name: v for v in md.modelVariables}
LOG = []  # (status, message) of each message logged
CB = host_callbacks(lambda r: LOG.append((r[1], r[3])))

def new(name="misuse", location=None):
    """An instance through fmpy; `location` overrides the resource URI."""
    return instantiate(md, UNZIPPED, CB, name, location=location)

def raw(fmu, fn, *args):
    """The status of one fmi2 call, and the messages it logged."""
    del LOG[:]
    f = getattr(fmu.dll, fn)
    f.restype = c_int
    status = f(c_void_p(fmu.component), *args)
    return status, list(LOG)

def reals(values):
    return (c_double * max(1, len(values)))(*values)

def refs(values):
    return (c_uint * max(1, len(values)))(*values)

def init(fmu):
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()

RESULT = {}
'''


@pytest.fixture(scope="module")
def unzipped(fmu_dir, tmp_path_factory) -> dict[str, Path]:
    out = {}
    for name in FMUS:
        d = tmp_path_factory.mktemp(name)
        zipfile.ZipFile(fmu_dir / f"{name}.fmu").extractall(d)
        out[name] = d
    return out


def run_case(folder: Path, body: str, fast: bool = True, timeout: float = 120) -> dict:
    """Run the harness and `body` in a child Python; the dict it leaves in RESULT."""
    script = HARNESS + textwrap.dedent(body) + "\nprint('RESULT ' + json.dumps(RESULT))\n"
    env = dict(os.environ)
    env.pop("RPIC_FMU_FAST_PATH", None)
    if not fast:
        env["RPIC_FMU_FAST_PATH"] = "0"
    proc = subprocess.run([sys.executable, "-c", script, str(folder)], capture_output=True, text=True, env=env,
                          timeout=timeout)
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


both = pytest.mark.parametrize("fast", [True, False], ids=["fast", "no-fast-path"])
models = pytest.mark.parametrize("name", FMUS)


@both
@models
def test_unknown_reference_and_wrong_type_are_errors_every_time(unzipped, name, fast):
    """Once fmi2Fatal and, after a few calls, SIGSEGV (a Python exception in pythonfmu's wrapper
    released the slave twice). Now each is fmi2Error naming the call and the reference, 200
    times over, and the instance steps on as if nothing happened."""
    r = run_case(unzipped[name], """
        fmu = new()
        init(fmu)
        real = next(v for v in md.modelVariables if v.type == "Real" and v.causality == "output").valueReference
        out = real
        cases = []
        for k in range(200):
            n = len(md.modelVariables) + k
            cases.append(raw(fmu, "fmi2GetReal", refs([n]), c_size_t(1), reals([0.0])) + ("GetReal", n))
            cases.append(raw(fmu, "fmi2GetString", refs([real]), c_size_t(1), (c_char_p * 1)()) + ("GetString", real))
            cases.append(raw(fmu, "fmi2GetInteger", refs([real]), c_size_t(1), (c_int * 1)()) + ("GetInteger", real))
            cases.append(raw(fmu, "fmi2GetBoolean", refs([real]), c_size_t(1), (c_int * 1)()) + ("GetBoolean", real))
            cases.append(raw(fmu, "fmi2SetReal", refs([out]), c_size_t(1), reals([1.0])) + ("SetReal", out))
        RESULT["cases"] = cases[:5] + cases[-5:]
        RESULT["all_error"] = all(c[0] == 3 and len(c[1]) == 1 for c in cases)
        RESULT["step"] = raw(fmu, "fmi2DoStep", c_double(0.0), c_double(1e-3), c_int(1))
        fmu.terminate(); fmu.freeInstance()
    """, fast)
    assert r["all_error"], r["cases"]
    for status, log, fn, vr in r["cases"]:
        (level, text), = log
        assert level == 3 and text.startswith(f"fmi2{fn}: vr[0] = {vr} "), text
    assert r["cases"][1][1][0][1].endswith("is a Real, not a String")
    assert "is an output: not settable" in r["cases"][4][1][0][1]
    assert r["step"] == [0, []]


@both
@models
def test_reference_near_2_32_touches_nothing(unzipped, name, fast):
    """Read or wrote another variable with fmi2OK (a negative Python index)."""
    r = run_case(unzipped[name], """
        fmu = new()
        init(fmu)
        all_reals = [v.valueReference for v in md.modelVariables if v.type == "Real"]
        before = fmu.getReal(all_reals)
        statuses, texts = [], []
        for vr in [2**32 - 1, 2**32 - 2, 2**32 - 17, 2**31, 2**31 - 1]:
            for fn, arg in (("fmi2GetReal", reals([0.0])), ("fmi2SetReal", reals([123.0]))):
                s, log = raw(fmu, fn, refs([vr]), c_size_t(1), arg)
                statuses.append(s)
                texts += [t for _, t in log]
        RESULT.update(statuses=statuses, texts=texts, same=fmu.getReal(all_reals) == before)
        fmu.terminate(); fmu.freeInstance()
    """, fast)
    assert set(r["statuses"]) == {3} and r["same"]
    assert len(r["texts"]) == len(r["statuses"])
    assert "vr[0] = 4294967295 is not a value reference" in r["texts"][0]


@models
def test_odd_resource_locations(unzipped, name, tmp_path):
    """`%`, non-ASCII characters, the file:/x form, file://localhost, a plain path: they work.
    A missing resources folder, another host, a bad escape: NULL with a message. Segfaults before."""
    odd = tmp_path / "tmp ä%20ö 100%"
    shutil.copytree(unzipped[name], odd / "fmu")
    resources = odd / "fmu" / "resources"
    missing = tmp_path / "no resources"
    shutil.copytree(unzipped[name], missing)
    shutil.rmtree(missing / "resources")
    r = run_case(odd / "fmu", f"""
        from pathlib import Path
        import urllib.parse
        res = {str(resources)!r}
        quoted = urllib.parse.quote(res)
        good = [Path(res).as_uri(), "file:" + quoted, "file://localhost" + quoted + "/", res]
        bad = ["file://" + urllib.parse.quote({str(missing / "resources")!r}), "file://elsewhere" + quoted,
               "file://" + quoted + "%G0", "http://example.org" + quoted, "resources"]
        RESULT["good"], RESULT["bad"] = [], []
        for loc in good:
            del LOG[:]
            fmu = new(location=loc)
            ok = bool(fmu.component)
            if ok:
                init(fmu)
                fmu.doStep(0.0, 1e-3)
                fmu.terminate(); fmu.freeInstance()
            RESULT["good"].append((loc, ok, list(LOG)))
        for loc in bad:
            del LOG[:]
            fmu = new(location=loc)
            RESULT["bad"].append((loc, bool(fmu.component), list(LOG)))
    """)
    for loc, ok, log in r["good"]:
        assert ok, (loc, log)
    for loc, ok, log in r["bad"]:
        assert not ok and log and log[-1][1].startswith("fmi2Instantiate: "), (loc, log)
    assert "names no folder" in r["bad"][0][2][-1][1]


def test_messages_are_text_never_a_format(fmu_dir, tmp_path):
    """The shim passed the slave's message to vsnprintf as the format: `%s` in a message crashed
    the host. A slave that logs `%s %n %d 100%`, and an argument the shim quotes in its own
    message, arrive intact through a printf-formatting host logger."""
    from pythonfmu import FmuBuilder

    from fmus.shim import install_status_shim

    script = tmp_path / "percent.py"
    script.write_text(textwrap.dedent('''
        from pythonfmu import Fmi2Causality, Fmi2Slave, Real
        from pythonfmu.enums import Fmi2Status

        class Percent(Fmi2Slave):
            def __init__(self, **kwargs):
                super().__init__(**kwargs)
                self.y = 0.0
                self.register_variable(Real("y", causality=Fmi2Causality.output))

            def do_step(self, current_time, step_size):
                self.log("%s %n %d 100% done", Fmi2Status.warning)
                return True
    '''))
    fmu = FmuBuilder.build_FMU(script, dest=tmp_path / "out")
    install_status_shim(fmu)
    folder = tmp_path / "x"
    zipfile.ZipFile(fmu).extractall(folder)
    r = run_case(folder, """
        fmu = new()
        init(fmu)
        RESULT["step"] = raw(fmu, "fmi2DoStep", c_double(0.0), c_double(0.5), c_int(1))
        cats = (c_char_p * 1)(b"%s%s%s%n")
        RESULT["cats"] = raw(fmu, "fmi2SetDebugLogging", c_int(1), c_size_t(1), cats)
        fmu.terminate(); fmu.freeInstance()
    """)
    assert r["step"] == [1, [[1, "%s %n %d 100% done"]]]
    assert r["cats"][0] == 3 and "'%s%s%s%n' is not a log category" in r["cats"][1][0][1]


@both
@models
def test_huge_parameters_are_errors_not_exceptions(unzipped, name, fast):
    """Parameters of 1e200 raised OverflowError inside the slave: fmi2Fatal (and once a
    corrupted heap). Now: no fmi2Fatal, no crash; a failing call says why."""
    r = run_case(unzipped[name], """
        params = [v for v in md.modelVariables if v.causality == "parameter" and v.type == "Real"]
        ints = [v for v in md.modelVariables if v.causality == "parameter" and v.type == "Integer"]
        runs = []
        for value in (1e200, -1e200, 1e308):
            for chosen in [params] + [[p] for p in params]:
                fmu = new()
                calls = [raw(fmu, "fmi2SetReal", refs([p.valueReference for p in chosen]), c_size_t(len(chosen)),
                             reals([value] * len(chosen)))]
                calls.append(raw(fmu, "fmi2SetupExperiment", c_int(0), c_double(0), c_double(0), c_int(0),
                                 c_double(0)))
                calls.append(raw(fmu, "fmi2EnterInitializationMode"))
                calls.append(raw(fmu, "fmi2ExitInitializationMode"))
                for k in range(3):
                    calls.append(raw(fmu, "fmi2DoStep", c_double(k * 1e-3), c_double(1e-3), c_int(1)))
                outs = [v.valueReference for v in md.modelVariables if v.causality == "output"]
                calls.append(raw(fmu, "fmi2GetReal", refs(outs), c_size_t(len(outs)), reals([0.0] * len(outs))))
                fmu.freeInstance()
                runs.append(([p.name for p in chosen], value, calls))
        for v in ints:
            fmu = new()
            calls = [raw(fmu, "fmi2SetInteger", refs([v.valueReference]), c_size_t(1), (c_int * 1)(2**31 - 1))]
            calls.append(raw(fmu, "fmi2EnterInitializationMode"))
            calls.append(raw(fmu, "fmi2ExitInitializationMode"))
            fmu.freeInstance()
            runs.append(([v.name], 2**31 - 1, calls))
        RESULT["runs"] = runs
    """, fast, timeout=300)
    failed = 0
    for names, value, calls in r["runs"]:
        for status, log in calls:
            assert status != 4, (names, value, calls)
            assert status == 0 or log, (names, value, calls)
        failed += any(s == 3 for s, _ in calls)
    assert failed > 0  # not every huge value is acceptable
    everything = next(c for n, v, c in r["runs"] if v == 1e200)  # the first: every Real parameter at once
    assert any(s == 3 for s, _ in everything)
    # the parameter tables' ranges refuse a huge value by name, before any arithmetic overflows
    texts = [t for _, log in everything for _, t in log]
    assert any("must be in" in t and "got 1e+200" in t for t in texts), texts


@both
@models
def test_fixed_parameter_after_initialization_is_refused(unzipped, name, fast):
    """fmi2SetReal on a fixed parameter after initialization returned fmi2OK, and getReal then
    showed the new value while the model kept the old one."""
    r = run_case(unzipped[name], """
        fmu = new()
        init(fmu)
        p = next(v for v in md.modelVariables if v.causality == "parameter" and v.type == "Real")
        before = fmu.getReal([p.valueReference])[0]
        RESULT["set"] = raw(fmu, "fmi2SetReal", refs([p.valueReference]), c_size_t(1), reals([before * 2 + 1]))
        RESULT["same"] = fmu.getReal([p.valueReference])[0] == before
        ints = [v for v in md.modelVariables if v.causality == "parameter" and v.type == "Integer"]
        RESULT["int"] = [raw(fmu, "fmi2SetInteger", refs([v.valueReference]), c_size_t(1), (c_int * 1)(1))
                         for v in ints]
        RESULT["step"] = raw(fmu, "fmi2DoStep", c_double(0.0), c_double(1e-3), c_int(1))
        RESULT["name"] = p.name
        fmu.terminate(); fmu.freeInstance()
    """, fast)
    status, log = r["set"]
    assert status == 3 and r["same"] and r["step"] == [0, []]
    assert f"({r['name']}) is a fixed parameter" in log[0][1] and log[0][1].startswith("fmi2SetReal: ")
    for status, log in r["int"]:
        assert status == 3 and "is a fixed parameter" in log[0][1]


@both
@models
def test_do_step_outside_step_mode_is_refused(unzipped, name, fast):
    """fmi2DoStep before initialization or after termination returned fmi2OK."""
    r = run_case(unzipped[name], """
        fmu = new()
        step = lambda t: raw(fmu, "fmi2DoStep", c_double(t), c_double(1e-3), c_int(1))
        RESULT["instantiated"] = step(0.0)
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        RESULT["init"] = step(0.0)
        fmu.exitInitializationMode()
        RESULT["ok"] = step(0.0)
        RESULT["wrong_time"] = step(0.5)
        fmu.terminate()
        RESULT["terminated"] = step(1e-3)
        fmu.freeInstance()
    """, fast)
    assert r["ok"] == [0, []]
    for key, state in (("instantiated", "instantiated"), ("init", "initialization mode"), ("terminated", "terminated")):
        status, log = r[key]
        assert status == 3 and log[0][1].startswith(f"fmi2DoStep: not allowed in state {state}"), r[key]
    assert r["wrong_time"][0] == 3 and "currentCommunicationPoint = 0.5" in r["wrong_time"][1][0][1]


def test_the_table_is_the_model_description(unzipped):
    """The shim's variable table is generated from modelDescription.xml: every variable is
    accepted with its own type, and the type next to it is refused."""
    for name in FMUS:
        md = read_model_description(str(unzipped[name] / "modelDescription.xml"))
        assert md.coSimulation.canGetAndSetFMUstate is False
    r = run_case(unzipped["ImpedanceController"], """
        fmu = new()
        init(fmu)
        res = []
        for v in md.modelVariables:
            if v.type == "Real":
                res.append((v.name, raw(fmu, "fmi2GetReal", refs([v.valueReference]), c_size_t(1), reals([0]))[0],
                            raw(fmu, "fmi2GetInteger", refs([v.valueReference]), c_size_t(1), (c_int * 1)())[0]))
            else:
                res.append((v.name, raw(fmu, "fmi2GetReal", refs([v.valueReference]), c_size_t(1), reals([0]))[0],
                            raw(fmu, "fmi2GetInteger", refs([v.valueReference]), c_size_t(1), (c_int * 1)())[0]))
        RESULT["res"] = [(n, a, b, VARS[n].type) for n, a, b in res]
        fmu.terminate(); fmu.freeInstance()
    """)
    for n, get_real, get_int, kind in r["res"]:
        assert (get_real, get_int) == ((0, 3) if kind == "Real" else (3, 0)), n


@both
@models
def test_null_arrays_of_the_fast_paths_length(unzipped, name, fast):
    """Found by the fuzz test (seed 1): vr = NULL with nvr = the number of inputs crashed in
    the fast path's block compare. NULL arrays of every length the fast path serves, and absurd
    lengths, are fmi2Error with a message."""
    r = run_case(unzipped[name], """
        fmu = new()
        init(fmu)
        n_in = sum(v.causality == "input" for v in md.modelVariables)
        n_out = sum(v.causality == "output" and v.type == "Real" for v in md.modelVariables)
        res = []
        for fn, n in (("fmi2SetReal", n_in), ("fmi2GetReal", n_out)):
            res.append(raw(fmu, fn, None, c_size_t(n), reals([0.0] * n)))
            res.append(raw(fmu, fn, refs(list(range(n))), c_size_t(n), None))
            res.append(raw(fmu, fn, refs([0]), c_size_t(2**64 - 1), reals([0.0])))
        RESULT["res"] = res
        RESULT["step"] = raw(fmu, "fmi2DoStep", c_double(0.0), c_double(1e-3), c_int(1))
        fmu.terminate(); fmu.freeInstance()
    """, fast)
    for status, log in r["res"]:
        assert status == 3 and len(log) == 1, r["res"]
    assert "vr is NULL" in r["res"][0][1][0][1] and "value is NULL" in r["res"][1][1][0][1]
    assert "not a plausible array length" in r["res"][2][1][0][1]
    assert r["step"] == [0, []]


def test_resources_of_another_fmu_are_refused(unzipped):
    """ArmWall's binary pointed at ImpedanceController's resources (the right GUID, the wrong
    folder): NULL with a message, not a controller running behind the plant's variable table."""
    other = unzipped["ImpedanceController"] / "resources"
    r = run_case(unzipped["ArmWall"], f"""
        from pathlib import Path
        fmu = new(location=Path({str(other)!r}).as_uri())
        RESULT.update(made=bool(fmu.component), log=list(LOG))
    """)
    assert not r["made"] and "belongs to another FMU" in r["log"][-1][1]
