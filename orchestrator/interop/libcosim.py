"""Drive the closed loop through libcosim (libcosimpy), the Open Simulation Platform's master.

Two algorithms: libcosim's fixed-step one (Jacobi in NOTES 4's sense, so it must agree with
our Jacobi to round-off) and its ECCO algorithm with one power bond per joint (tau, qd), whose
step sizes and power residuals are recorded. Every output of both FMUs and every input is
recorded at every communication point by a time-series observer.

libcosim can take the whole process down (a C++ std::terminate when an FMU call fails during
initialization; a segfault at exit after a failed step unless the execution is deleted first),
so :func:`run_isolated` runs it in a child process and returns the result through an .npz
file. :func:`run_libcosim` is the in-process driver the child calls.

libcosim's time is integer nanoseconds; it hands an FMU the step size
``to_double(t_k+1) - to_double(t_k)`` with ``to_double(t) = t / 1e9``, which differs from h by
an ulp on some steps; our master given libcosim's time points reproduces it (see the tests).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from orchestrator.errors import RunFailed
from orchestrator.runs.runner import fmu_paths
from orchestrator.runs.coupling import COUPLINGS, column_name
from orchestrator.runs.scenario import CONTROLLER, PLANT, Scenario

NS_PER_S = 1_000_000_000
ALGORITHMS = ("fixed-step", "ecco")


class LibcosimError(RunFailed):
    """libcosim refused the set-up or failed, or its process died."""


@dataclass(frozen=True)
class EccoSettings:
    """libcosim's ecco_parameters (step sizes in s). max_change_rate > 1 so the step can grow
    again: libcosimpy's default (0.2) only lets it shrink, down to min_step_size. Tolerances of
    1e-6 (J) make the step adapt on this loop (1e-4 just rides max_step_size, 1e-7 takes 3500
    steps for 8 s)."""

    safety_factor: float = 0.8
    step_size: float = 1e-3
    min_step_size: float = 1e-5
    max_step_size: float = 1e-2
    min_change_rate: float = 0.2
    max_change_rate: float = 1.5
    abs_tolerance: float = 1e-6
    rel_tolerance: float = 1e-6
    p_gain: float = 0.2
    i_gain: float = 0.15


@dataclass
class LibcosimResult:
    """What libcosim recorded: every output (contract names) and every input (``who.name``)
    at every communication point, and how the run ended."""

    algorithm: str
    time: np.ndarray
    columns: dict[str, np.ndarray]
    inputs: dict[str, np.ndarray]
    completed: bool
    error: Optional[str]
    wall_time: float
    ecco: Optional[EccoSettings] = None

    def vector(self, prefix: str) -> np.ndarray:
        """(n, 2) array of prefix[1], prefix[2]."""
        return np.column_stack([self.columns[f"{prefix}[1]"], self.columns[f"{prefix}[2]"]])

    @property
    def step_sizes(self) -> np.ndarray:
        return np.diff(self.time)

    def power_residual(self) -> np.ndarray:
        """(n, 2): per joint, the power the plant sees (qd out times the tau it holds) minus the
        power the controller sees (tau out times the qd it holds), at each point. This is
        libcosim's ECCO residual for a bond (y_a u_a - y_b u_b); row 0 is the initial point."""
        plant = self.vector("qd") * np.column_stack([self.inputs[f"{PLANT}.tau[{i}]"] for i in (1, 2)])
        ctrl = self.vector("tau") * np.column_stack([self.inputs[f"{CONTROLLER}.qd[{i}]"] for i in (1, 2)])
        return plant - ctrl

    def save(self, path: Path) -> None:
        arrays = {"time": self.time, **{f"out:{k}": v for k, v in self.columns.items()},
                  **{f"in:{k}": v for k, v in self.inputs.items()}}
        meta = {"algorithm": self.algorithm, "completed": self.completed, "error": self.error,
                "wall_time": self.wall_time, "ecco": asdict(self.ecco) if self.ecco else None}
        np.savez(path, meta=np.array(json.dumps(meta)), **arrays)

    @classmethod
    def load(cls, path: Path) -> "LibcosimResult":
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            cols = {k[4:]: z[k] for k in z.files if k.startswith("out:")}
            inputs = {k[3:]: z[k] for k in z.files if k.startswith("in:")}
            t = z["time"]
        return cls(meta["algorithm"], t, cols, inputs, meta["completed"], meta["error"], meta["wall_time"],
                   EccoSettings(**meta["ecco"]) if meta["ecco"] else None)


# -- in-process driver -----------------------------------------------------------------------
def _samples(observer, slave: int, ref: int, max_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """All samples of a real time series. libcosimpy 0.0.6's time_series_real_samples trims its
    answer by counting step-0 entries and so always drops the last sample: call libcosimc."""
    from ctypes import POINTER, c_double, c_int, c_int64, c_size_t, c_uint32

    from libcosimpy._internal import libcosimc
    from libcosimpy.CosimObserver import CosimObserver

    f = libcosimc().cosim_observer_slave_get_real_samples
    f.restype = c_int64
    f.argtypes = [POINTER(CosimObserver), c_int, c_uint32, c_int64, c_size_t,
                  POINTER(c_double), POINTER(c_int64), POINTER(c_int64)]
    vals, steps, times = (c_double * max_samples)(), (c_int64 * max_samples)(), (c_int64 * max_samples)()
    n = f(observer.ptr(), slave, ref, 0, max_samples, vals, steps, times)
    if n < 0:
        raise LibcosimError("cosim_observer_slave_get_real_samples failed")
    return np.array(times[:n], dtype=np.int64), np.array(vals[:n])


def run_libcosim(scenario: Scenario, fmu_dir: Optional[Path] = None, algorithm: str = "fixed-step",
                 ecco: Optional[EccoSettings] = None, ssp: Optional[Path] = None) -> LibcosimResult:
    """Run the scenario's loop under libcosim in this process and record every point.

    With ``ssp`` the execution is loaded from the package (CosimExecution.from_ssp_file: its
    FMUs, parameters, connections and step); otherwise it is built through the API from
    ``fmu_dir`` and the scenario, like our master. ECCO starts at ``ecco.step_size`` and steps
    until it reaches the stop time (its last step may overshoot it, as libcosim decides).
    """
    from libcosimpy.CosimAlgorithm import CosimAlgorithm, EccoParams
    from libcosimpy.CosimEnums import CosimVariableCausality, CosimVariableType
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave
    from libcosimpy._internal import get_last_error_message

    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown libcosim algorithm {algorithm!r}; choose one of {', '.join(ALGORITHMS)}")
    log_output_level(CosimLogLevel.ERROR)
    h_ns = round(scenario.step * NS_PER_S)
    start_ns, stop_ns = round(scenario.start * NS_PER_S), round(scenario.stop * NS_PER_S)
    if algorithm == "fixed-step" and (stop_ns - start_ns) % h_ns:
        raise ValueError(f"libcosim's fixed step needs a stop time on the step grid: {scenario.stop} s is not "
                         f"start + k * {scenario.step} s")
    if start_ns:
        raise ValueError("libcosimpy starts every execution at t = 0; the scenario starts at "
                         f"{scenario.start} s")
    ecco = (ecco or EccoSettings()) if algorithm == "ecco" else None
    t0 = time.perf_counter()
    keep = []  # slaves and the algorithm must outlive the execution's use of them
    if ssp is not None:
        if algorithm != "fixed-step":
            raise ValueError("libcosim sets up only its fixed-step algorithm from an SSP file")
        try:
            ex = CosimExecution.from_ssp_file(ssp_path=str(ssp), step_size=h_ns)
        except AssertionError:
            raise LibcosimError(f"libcosim could not load {ssp}: {get_last_error_message()}") from None
        idx = {who: ex.slave_index_from_instance_name(who) for who in scenario.simulators}
        algo = None
    else:
        paths = fmu_paths(fmu_dir, scenario.simulators)
        if algorithm == "ecco":
            algo = CosimAlgorithm.create_ecco_algorithm(EccoParams(**asdict(ecco)))
            ex = CosimExecution.from_algorithm(algo)
            keep.append(algo)
        else:
            algo = None
            ex = CosimExecution.from_step_size(step_size=h_ns)
        idx = {}
        for who in scenario.simulators:
            slave = CosimLocalSlave(fmu_path=str(paths[who]), instance_name=who)
            keep.append(slave)
            idx[who] = ex.add_local_slave(local_slave=slave)
            if idx[who] < 0:
                raise LibcosimError(f"libcosim could not add {paths[who]}: {get_last_error_message()}")
    try:
        variables = {who: {v.name.decode(): v for v in ex.slave_variables(i)} for who, i in idx.items()}
        refs = {who: {n: v.reference for n, v in vs.items()} for who, vs in variables.items()}
        if ssp is None:
            for src, out, dst, inp in COUPLINGS[scenario.coupling].connections:
                if ex.connect_real_variables(idx[src], refs[src][out], idx[dst], refs[dst][inp]) != 0:
                    raise LibcosimError(f"libcosim refused {src}.{out} -> {dst}.{inp}: {get_last_error_message()}")
            for who, values in scenario.parameters().items():
                for name, value in values.items():
                    if name not in refs[who]:
                        raise KeyError(f"{who} has no parameter {name!r}")
                    is_int = variables[who][name].type == CosimVariableType.INTEGER.value
                    ok = (ex.integer_initial_value(idx[who], refs[who][name], int(value)) if is_int
                          else ex.real_initial_value(idx[who], refs[who][name], float(value)))
                    if not ok:
                        raise LibcosimError(f"libcosim refused {who}.{name} = {value}: {get_last_error_message()}")
        if algo is not None:
            # one bond per joint: plant (out qd, in tau) <-> what drives its tau (out tau, in qd)
            driver = next(src for src, out, dst, inp in COUPLINGS[scenario.coupling].connections
                          if (dst, inp) == (PLANT, "tau[1]"))
            for i in (1, 2):
                if algo.add_power_bond(idx[PLANT], refs[PLANT][f"qd[{i}]"], refs[PLANT][f"tau[{i}]"],
                                       idx[driver], refs[driver][f"tau[{i}]"],
                                       refs[driver][f"qd[{i}]"]) != 0:
                    raise LibcosimError(f"libcosim refused the power bond of joint {i}: {get_last_error_message()}")
        real = CosimVariableType.REAL.value
        INPUT, OUTPUT = CosimVariableCausality.INPUT.value, CosimVariableCausality.OUTPUT.value
        series = {who: [n for n, v in vs.items() if v.type == real and v.causality in (INPUT, OUTPUT)]
                  for who, vs in variables.items()}
        observer = CosimObserver.create_time_series()
        ex.add_observer(observer=observer)
        last = CosimObserver.create_last_value()  # ECCO reads the bonds' inputs through an observer
        ex.add_observer(observer=last)
        for who, names in series.items():
            for n in names:
                observer.start_time_series(idx[who], refs[who][n], CosimVariableType.REAL)
        error = None
        if algorithm == "fixed-step":
            if not ex.simulate_until(target_time=stop_ns):
                error = get_last_error_message()
            n_max = (stop_ns - start_ns) // h_ns + 1
        else:
            n_max = 1
            while ex.status().current_time < stop_ns:
                if not ex.step():
                    error = get_last_error_message()
                    break
                n_max += 1
        columns, inputs, t_ns = {}, {}, None
        for who, names in series.items():
            for n in names:
                ts, vals = _samples(observer, idx[who], refs[who][n], n_max + 1)
                t_ns = ts if t_ns is None or len(ts) < len(t_ns) else t_ns
                if variables[who][n].causality == OUTPUT:
                    columns[column_name(who, n)] = vals
                else:
                    inputs[f"{who}.{n}"] = vals
        n = len(t_ns)
        columns = {k: v[:n] for k, v in columns.items()}
        inputs = {k: v[:n] for k, v in inputs.items()}
        wall = time.perf_counter() - t0
        return LibcosimResult(algorithm, t_ns / NS_PER_S, columns, inputs, error is None, error, wall, ecco)
    finally:
        del ex  # an execution left to the interpreter's exit segfaults after a failed step


# -- out of process ----------------------------------------------------------------------------
def run_isolated(scenario: Scenario, fmu_dir: Optional[Path] = None, algorithm: str = "fixed-step",
                 ecco: Optional[EccoSettings] = None, ssp: Optional[Path] = None,
                 timeout: float = 600.0) -> LibcosimResult:
    """:func:`run_libcosim` in a child process, so that a libcosim crash is an exception here."""
    with tempfile.TemporaryDirectory(prefix="rpic_libcosim_") as tmp:
        request = {"scenario": {**asdict(scenario), "plant": dict(scenario.plant),
                                "controller": dict(scenario.controller), "layer": dict(scenario.layer)},
                   "fmu_dir": str(fmu_dir) if fmu_dir else None, "algorithm": algorithm,
                   "ecco": asdict(ecco) if ecco else None, "ssp": str(ssp) if ssp else None}
        req, out = Path(tmp) / "request.json", Path(tmp) / "result.npz"
        req.write_text(json.dumps(request))
        proc = subprocess.run([sys.executable, "-m", "orchestrator.interop.libcosim", str(req), str(out)],
                              capture_output=True, text=True, timeout=timeout)
        if proc.returncode != 0 or not out.is_file():
            tail = " | ".join(line for line in (proc.stdout + proc.stderr).strip().splitlines()[-5:])
            how = f"died from signal {-proc.returncode}" if proc.returncode < 0 else f"exited with {proc.returncode}"
            raise LibcosimError(f"the libcosim process {how}: {tail}")
        return LibcosimResult.load(out)


def _child(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(description="run one libcosim request (used by run_isolated)")
    p.add_argument("request")
    p.add_argument("out")
    a = p.parse_args(argv)
    req = json.loads(Path(a.request).read_text())
    result = run_libcosim(Scenario(**req["scenario"]), Path(req["fmu_dir"]) if req["fmu_dir"] else None,
                          req["algorithm"], EccoSettings(**req["ecco"]) if req["ecco"] else None,
                          Path(req["ssp"]) if req["ssp"] else None)
    result.save(Path(a.out))
    sys.stdout.flush()
    os._exit(0)  # skip libcosim's teardown at interpreter exit


if __name__ == "__main__":
    sys.exit(_child(sys.argv[1:]))
