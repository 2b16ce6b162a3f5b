"""Tests for the FMI status shim (fmus/status_shim.c, fmus/shim.py).

A tiny pythonfmu probe slave is built twice: once stock and once with the
shim installed; both are loaded with fmpy in this process.
"""

from __future__ import annotations

import math
import shutil
import sys
import sysconfig
import textwrap
import zipfile
from pathlib import Path
from typing import Callable, Iterator

import pytest

if not sys.platform.startswith("linux"):
    pytest.skip("status shim is Linux only", allow_module_level=True)
_cc = sysconfig.get_config_var("CC")
if not ((_cc and shutil.which(str(_cc).split()[0])) or shutil.which("cc") or shutil.which("gcc")):
    pytest.skip("no C compiler available to build the status shim", allow_module_level=True)

from fmpy import extract, read_model_description  # noqa: E402
from fmpy.fmi1 import FMICallException  # noqa: E402
from fmpy_hosts import LogRecord, host_callbacks, instantiate  # noqa: E402
from pythonfmu import FmuBuilder  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from fmus.shim import REAL_LIBRARY_NAME, compile_status_shim, install_status_shim  # noqa: E402

PROBE_SOURCE = textwrap.dedent(
    '''
    import math

    from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real
    from pythonfmu.enums import Fmi2Status


    class Probe(Fmi2Slave):
        """y = gain * u + t_end after each step; logs errors instead of raising."""

        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.u = 0.0
            self.y = 0.0
            self.gain = 2.0
            self.fail_step = 0.0
            self.register_variable(Real("u", causality=Fmi2Causality.input,
                                        getter=lambda: self.u, setter=self._set_u))
            self.register_variable(Real("y", causality=Fmi2Causality.output))
            self.register_variable(Real("gain", causality=Fmi2Causality.parameter,
                                        variability=Fmi2Variability.tunable))
            self.register_variable(Real("fail_step", causality=Fmi2Causality.input))

        def _set_u(self, value):
            if math.isnan(value):
                self.log("input u is NaN", Fmi2Status.error)
                return
            if math.isinf(value):
                self.log("input u is infinite", Fmi2Status.warning)
            self.u = value

        def exit_initialization_mode(self):
            if not self.gain > 0.0:
                self.log(f"parameter gain must be > 0, got {self.gain}", Fmi2Status.error)

        def do_step(self, current_time, step_size):
            if self.fail_step != 0.0:
                self.log("do_step failed on purpose", Fmi2Status.error)
                return False
            self.y = self.gain * self.u + current_time + step_size
            return True
    '''
)

VR = {"u": 0, "y": 1, "gain": 2, "fail_step": 3}

@pytest.fixture(scope="module")
def fmus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Build the probe FMU; return unzip dirs of the stock and the shimmed copy."""
    root = tmp_path_factory.mktemp("status_shim")
    script = root / "src" / "probe.py"
    script.parent.mkdir()
    script.write_text(PROBE_SOURCE)
    stock_fmu = FmuBuilder.build_FMU(script, dest=root / "stock")
    shim_fmu = root / "shim" / stock_fmu.name
    shim_fmu.parent.mkdir()
    shutil.copy2(stock_fmu, shim_fmu)
    shim_so = compile_status_shim(root / "build")
    assert shim_so is not None, "compilation failed although a compiler exists"
    install_status_shim(shim_fmu, shim_so)
    return {
        "stock": Path(extract(str(stock_fmu), unzipdir=str(root / "stock_x"))),
        "shim": Path(extract(str(shim_fmu), unzipdir=str(root / "shim_x"))),
        "stock_fmu": stock_fmu,
        "shim_fmu": shim_fmu,
    }


class Probe:
    """A loaded FMU instance plus the log messages its logger received."""

    def __init__(self, unzipdir: Path, name: str, logging_on: bool = True,
                 log: list[LogRecord] | None = None) -> None:
        md = read_model_description(str(unzipdir))
        self.log: list[LogRecord] = [] if log is None else log
        self.fmu = instantiate(md, unzipdir, host_callbacks(self.log.append), name, logging_on)
        self.fmu.setupExperiment(startTime=0.0)

    def init(self) -> None:
        self.fmu.enterInitializationMode()
        self.fmu.exitInitializationMode()

    def close(self) -> None:
        self.fmu.terminate()
        self.fmu.freeInstance()


@pytest.fixture
def make_probe(fmus: dict[str, Path]) -> Iterator[Callable[..., Probe]]:
    made: list[Probe] = []

    def factory(kind: str = "shim", name: str = "probe", logging_on: bool = True) -> Probe:
        p = Probe(fmus[kind], name, logging_on)
        made.append(p)
        return p

    yield factory
    for p in made:
        try:
            p.close()
        except Exception:
            p.fmu.freeInstance()


def call_status(fn: Callable[[], object]) -> int:
    """Run an fmpy call and return the FMI status it produced."""
    try:
        fn()
    except FMICallException as exc:
        assert f"status {exc.status}" in str(exc)
        return int(exc.status)
    return 0


def test_zip_layout(fmus: dict[str, Path]) -> None:
    with zipfile.ZipFile(fmus["stock_fmu"]) as a, zipfile.ZipFile(fmus["shim_fmu"]) as b:
        stock = {i.filename: a.read(i) for i in a.infolist()}
        shim = {i.filename: b.read(i) for i in b.infolist()}
    binary = "binaries/linux64/Probe.so"
    real = f"binaries/linux64/{REAL_LIBRARY_NAME}"
    assert shim[real] == stock[binary]
    assert shim[binary] != stock[binary]
    assert set(shim) == set(stock) | {real}
    for name, data in stock.items():
        if name != binary:
            assert shim[name] == data, name


def test_normal_operation(make_probe: Callable[..., Probe]) -> None:
    p = make_probe()
    p.init()
    p.fmu.setReal([VR["u"]], [1.5])
    assert p.fmu.getReal([VR["u"]]) == [1.5]
    p.fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.25)
    assert p.fmu.getReal([VR["y"]]) == [pytest.approx(2.0 * 1.5 + 0.25)]
    assert [r for r in p.log if r[1] >= 3] == []


@pytest.mark.parametrize("kind, expected", [("stock", 0), ("shim", 3)])
def test_nan_input_returns_error(make_probe: Callable[..., Probe], kind: str,
                                 expected: int) -> None:
    p = make_probe(kind)
    p.init()
    p.fmu.setReal([VR["u"]], [4.0])
    assert call_status(lambda: p.fmu.setReal([VR["u"]], [math.nan])) == expected
    assert (p.fmu.instanceName, 3, "logStatusError", "input u is NaN") in p.log
    # The value was rejected and the next call is clean again.
    assert call_status(lambda: p.fmu.getReal([VR["u"]])) == 0
    assert p.fmu.getReal([VR["u"]]) == [4.0]


@pytest.mark.parametrize("kind, expected", [("stock", 2), ("shim", 3)])
def test_failing_step_returns_error(make_probe: Callable[..., Probe], kind: str,
                                    expected: int) -> None:
    p = make_probe(kind)
    p.init()
    p.fmu.setReal([VR["fail_step"]], [1.0])
    status = call_status(lambda: p.fmu.doStep(currentCommunicationPoint=0.0,
                                              communicationStepSize=0.1))
    assert status == expected
    assert any(r[1] == 3 and r[3] == "do_step failed on purpose" for r in p.log)


def test_bad_parameter_at_exit_initialization(make_probe: Callable[..., Probe]) -> None:
    p = make_probe()
    p.fmu.enterInitializationMode()
    p.fmu.setReal([VR["gain"]], [-1.0])
    assert call_status(p.fmu.exitInitializationMode) == 3
    assert any("gain must be > 0" in r[3] for r in p.log)


def test_error_status_without_host_logging(make_probe: Callable[..., Probe]) -> None:
    """loggingOn is debug logging: off, a warning is a status only, but an error says why (as
    the Modelica Reference FMUs do; fmpy's simulate_fmu and fmusim leave logging off unless
    asked, and got a bare status 3)."""
    p = make_probe(logging_on=False)
    p.init()
    p.fmu.setReal([VR["u"]], [math.inf])  # a warning (fmpy raises from fmi2Error on)
    assert p.log == []
    assert call_status(lambda: p.fmu.setReal([VR["u"]], [math.nan])) == 3
    assert [(r[1], r[3]) for r in p.log] == [(3, "input u is NaN")]
    del p.log[:]
    p.fmu.setDebugLogging(True, [])
    p.fmu.reset()  # an fmi2Error leaves the instance in the error state (FMI 2.0): reset it
    p.fmu.setupExperiment(startTime=0.0)
    p.init()
    p.fmu.setReal([VR["u"]], [math.inf])
    assert call_status(lambda: p.fmu.setReal([VR["u"]], [math.nan])) == 3
    assert [(r[1], r[3]) for r in p.log] == [(1, "input u is infinite"), (3, "input u is NaN")]


def test_two_instances_are_independent(make_probe: Callable[..., Probe]) -> None:
    a = make_probe(name="a")
    b = make_probe(name="b")
    a.init()
    b.init()
    a.fmu.setReal([VR["u"]], [1.0])
    b.fmu.setReal([VR["u"]], [10.0])
    b.fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=1.0)
    assert call_status(lambda: b.fmu.setReal([VR["u"]], [math.nan])) == 3
    # a's next call is not polluted by b's error (b is now in the error state, a is not);
    # b's messages went to b only.
    a.fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=1.0)
    assert call_status(lambda: b.fmu.doStep(currentCommunicationPoint=1.0, communicationStepSize=1.0)) == 3
    assert a.fmu.getReal([VR["y"]]) == [pytest.approx(3.0)]
    assert b.fmu.getReal([VR["y"]]) == [pytest.approx(21.0)]
    assert [r for r in a.log if r[1] >= 3] == []
    b_errors = [(r[0], r[3]) for r in b.log if r[1] >= 3]
    assert b_errors[0] == ("b", "input u is NaN")
    assert len(b_errors) == 2 and b_errors[1][1].startswith("fmi2DoStep: not allowed in state error")
    assert "input u is NaN" in b_errors[1][1]


def test_missing_real_library_fails_instantiate(fmus: dict[str, Path], tmp_path: Path) -> None:
    broken = tmp_path / "broken"
    shutil.copytree(fmus["shim"], broken)
    (broken / "binaries" / "linux64" / REAL_LIBRARY_NAME).unlink()
    log: list[LogRecord] = []
    with pytest.raises(Exception, match="Failed to instantiate"):
        Probe(broken, "broken", log=log)
    assert len(log) == 1 and log[0][1] == 3
    assert REAL_LIBRARY_NAME in log[0][3] and "cannot open" in log[0][3]
