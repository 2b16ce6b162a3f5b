"""Cost of co-simulation: the default PIC case at h = 1 ms for 10 s through the FMUs and the
master, beside the same loop calling plant/ and controller/ directly, in one run.

    python benchmarks/loop_overhead.py [--processes 3] [--repeats 5]

Each of --processes fresh interpreters alternates --repeats runs of both loops (so both see the
same machine noise) and takes medians; the figures printed are the medians over the processes,
with their range: on these 2-core virtual machines one process can run either loop a few
percent faster or slower than the next, more than the overhead measured. Prints the wall time
of each loop, the time per communication step split into plant, controller and
master-plus-FMI overhead, and the ratios against the targets (co-simulation <= 1.5x the direct
loop, overhead < 15 us/step, one 10 s run < 1 s).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from controller import centre, law
from controller.params import ControllerParams
from fmus.build import compile_shipped_library, ensure_fmus
from orchestrator.master.observers import Observer
from orchestrator.runs.runner import run_scenario
from orchestrator.runs.scenario import Scenario
from plant import arm, compiled, integrator, wall
from plant.params import ArmParams, WallParams

H, STOP = 1e-3, 10.0


def direct_loop(advance) -> tuple[float, float, float]:
    """The same work as the two FMUs do per step, without FMI: (total, plant, controller) in s.
    ``advance``: the integrator ArmWall steps with (plant/compiled.py's, or the Python one)."""
    model = integrator.PlantModel(ArmParams(), WallParams())
    k = model.coefficients
    cp = ControllerParams()
    y, contact = (0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0), False
    x0 = arm.forward_kinematics(cp.model, y[0], y[1])
    s = (x0[0], x0[1], cp.S0)
    tau = (0.0, 0.0)
    t_plant = t_ctrl = 0.0
    clock = time.perf_counter
    n = round(STOP / H)
    start = clock()
    for _ in range(n):
        a = clock()
        # plant outputs at t_k, as ArmWall computes them after each step
        x, xdot = integrator.task_state(model, y)
        fn = max(0.0, wall.normal_force(model.wall, x, xdot)) if contact else 0.0
        fe = (model.wall.normal[0] * fn, model.wall.normal[1] * fn)
        integrator.derivatives(k, y, contact, tau[0], tau[1])
        arm.kinetic_energy(model.arm, y[1], y[2], y[3])
        b = clock()
        o = law.evaluate(cp, (y[0], y[1]), (y[2], y[3]), fe, s)
        tau = o.tau
        xm = arm.forward_kinematics(cp.model, y[0], y[1])
        s = centre.advance(cp, xm, o.P, s, H)
        c = clock()
        y, contact = advance(model, y, contact, integrator.fold(tau[0], tau[1], None, None, model.wall.normal), H,
                             2.5e-4)
        d = clock()
        t_plant += (b - a) + (d - c)
        t_ctrl += c - b
    return clock() - start, t_plant, t_ctrl


class SteppingClock(Observer):
    """Wall time of the stepping alone: from the end of initialization to the last step (the
    direct loop has no instantiation either; one run's full wall time is reported apart)."""

    def __init__(self) -> None:
        self.start = self.end = 0.0

    def simulation_initialized(self, execution) -> None:
        self.start = time.perf_counter()

    def simulation_ended(self, execution, error) -> None:
        self.end = time.perf_counter()

    @property
    def seconds(self) -> float:
        return self.end - self.start


def cosim_split(fmu_dir: Path) -> tuple[float, float, float]:
    """The co-simulated loop with the physics inside the FMUs timed: (total, plant, controller).

    The FMUs run Python in this very process, so their modules are in sys.modules and their
    physics functions can be wrapped with a clock. This splits the co-simulation's own time
    (its physics runs with the caches the FMI machinery leaves behind), at the price of the
    wrappers' clock calls (counted as physics).
    """
    import sys

    run_scenario(Scenario(case="pic_exact", stop=0.01, step=H), fmu_dir)  # load the FMUs' modules
    clock = time.perf_counter
    spent = {"plant": 0.0, "controller": 0.0}
    patched = []

    def wrap(owner, name, who):
        original = getattr(owner, name)

        def timed(*args, **kwargs):
            t = clock()
            try:
                return original(*args, **kwargs)
            finally:
                spent[who] += clock() - t

        setattr(owner, name, timed)
        patched.append((owner, name, original))

    def vendored(model: str, name: str):  # each FMU imports its code as rpic_<model>_<build>.<name>
        return next(m for n, m in sys.modules.items() if n.startswith(f"rpic_{model}_") and n.endswith("." + name))

    armwall = vendored("armwall", "armwall")
    law_m, centre_m = (vendored("impedancecontroller", n) for n in ("controller.law", "controller.centre"))
    # the instances' own integrator (the compiled one, or the Python one without a compiler)
    wrap(vendored("armwall", "plant.compiled").CompiledAdvance, "__call__", "plant")
    wrap(vendored("armwall", "plant.integrator"), "advance_folded", "plant")
    wrap(armwall.ArmWall, "_update_outputs", "plant")
    # what ImpedanceController's refresh and do_step call (refresh: the measurement's kinematics,
    # then the law on them; do_step: the held motion and the centre)
    wrap(vendored("impedancecontroller", "impedance_controller").ImpedanceController, "_kinematics", "controller")
    wrap(law_m, "evaluate_motion", "controller")
    wrap(law_m, "held_motion", "controller")
    wrap(centre_m, "advance", "controller")
    clock_ = SteppingClock()
    try:
        run_scenario(Scenario(case="pic_exact", stop=STOP, step=H), fmu_dir, observers=[clock_])
    finally:
        for owner, name, original in patched:
            setattr(owner, name, original)
    return clock_.seconds, spent["plant"], spent["controller"]


def cosim_loop(fmu_dir: Path) -> tuple[float, float]:
    """(stepping time, whole run's wall time including instantiation) in s."""
    clock = SteppingClock()
    r = run_scenario(Scenario(case="pic_exact", stop=STOP, step=H), fmu_dir, observers=[clock])
    assert r.completed and r.steps == round(STOP / H)
    return clock.seconds, r.wall_time


def fmi_call_floor(fmu_dir: Path, n: int = 20000) -> float:
    """Seconds per fmi2GetReal of a single value on ArmWall: the fixed price of one FMI call
    through ctypes, the status shim and pythonfmu's C++ wrapper into Python and back."""
    import ctypes

    from orchestrator.master.simulator import Simulator

    sim = Simulator(fmu_dir / "ArmWall.fmu", "floor")
    try:
        sim.instantiate(0.0)
        sim.enter_initialization_mode()
        sim.exit_initialization_mode()
        vr = (ctypes.c_uint * 1)(sim.variables["q[1]"].value_reference)
        one = ctypes.c_size_t(1)
        value = (ctypes.c_double * 1)()
        get, c = sim._get_real, sim._c
        start = time.perf_counter()
        for _ in range(n):
            get(c, vr, one, value)
        return (time.perf_counter() - start) / n
    finally:
        sim.close()


def python_loop(fmu_dir: Path) -> float:
    """Stepping time of the same co-simulation with the master's calls made from Python (no C
    step loop), in s."""
    os.environ["RPIC_MASTER_KERNEL"] = "0"  # read when each execution is initialized
    try:
        return cosim_loop(fmu_dir)[0]
    finally:
        del os.environ["RPIC_MASTER_KERNEL"]


def measure(repeats: int) -> dict[str, float]:
    """One process's medians, in us per step (fmi_call in us per call, whole_run in s)."""
    fmu_dir = next(iter(ensure_fmus().values())).parent
    # the integrator ArmWall.fmu steps with, as its build compiles it (Python without a compiler)
    # (the folder goes when loaded: a loaded library outlives its file)
    with tempfile.TemporaryDirectory(prefix="rpic_plant_integrator_") as folder:
        advance = compiled.load(folder) if compile_shipped_library("ArmWall", Path(folder)) else integrator.advance_folded
    cosim, whole, direct, plant, ctrl, nokernel = [], [], [], [], [], []
    for _ in range(repeats):  # alternate, so all see the same machine noise
        stepping, run = cosim_loop(fmu_dir)
        cosim.append(stepping)
        whole.append(run)
        nokernel.append(python_loop(fmu_dir))
        t, p, c = direct_loop(advance)
        direct.append(t)
        plant.append(p)
        ctrl.append(c)
    med = statistics.median
    us = 1e6 / round(STOP / H)
    split = [cosim_split(fmu_dir) for _ in range(3)]
    st, sp, sc = (med([x[i] for x in split]) for i in range(3))
    return {
        "cosim": med(cosim) * us, "direct": med(direct) * us, "plant": med(plant) * us, "controller": med(ctrl) * us,
        "overhead": (med(cosim) - med(plant) - med(ctrl)) * us, "ratio": med(cosim) / med(direct),
        "whole_run": med(whole), "in_fmu_plant": sp * us, "in_fmu_controller": sc * us,
        "in_fmu_left": (st - sp - sc) * us, "fmi_call": fmi_call_floor(fmu_dir) * 1e6,
        "kernel_saving": (med(nokernel) - med(cosim)) * us, "kernel_ratio": med(nokernel) / med(cosim),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--processes", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(measure(args.repeats)))
        return
    ensure_fmus()  # built once, before the workers start
    runs = []
    for _ in range(args.processes):
        out = subprocess.run([sys.executable, __file__, "--worker", "--repeats", str(args.repeats)],
                             capture_output=True, text=True, check=True).stdout
        runs.append(json.loads(out.strip().splitlines()[-1]))

    def fig(key: str, fmt: str = "6.1f") -> str:
        values = sorted(r[key] for r in runs)
        m = statistics.median(values)
        return f"{m:{fmt}}" + (f"  [{values[0]:.{fmt.split('.')[1]}} .. {values[-1]:.{fmt.split('.')[1]}}]"
                               if len(values) > 1 else "")

    n = round(STOP / H)
    print(f"default PIC case, h = {H} s, {STOP} s ({n} steps); medians over {args.processes} processes "
          f"[range] of each one's median of {args.repeats} alternating runs")
    print(f"  co-simulation (2 FMUs + master), stepping: {fig('cosim')} us/step")
    print(f"  direct loop (plant/ + controller/):        {fig('direct')} us/step")
    print(f"    plant       {fig('plant')} us/step")
    print(f"    controller  {fig('controller')} us/step")
    print(f"    master + FMI overhead {fig('overhead')} us/step (co-simulation minus plant and controller)")
    print("  co-simulation with its own physics timed inside the FMUs (clock calls count as physics):")
    print(f"    plant in ArmWall.fmu          {fig('in_fmu_plant')} us/step")
    print(f"    controller in the controller  {fig('in_fmu_controller')} us/step")
    print(f"    master + FMI, what is left    {fig('in_fmu_left')} us/step")
    print(f"  floor: one single-value fmi2GetReal costs {fig('fmi_call', '.2f')} us; a Gauss-Seidel step makes 6 FMI "
          f"calls (2 get, 2 set, 2 doStep)")
    print(f"  the master's C step loop saves {fig('kernel_saving', '.1f')} us/step: co-simulation without it / "
          f"with it {fig('kernel_ratio', '.3f')}")
    print(f"  ratio co-simulation / direct: {fig('ratio', '.2f')}  (target <= 1.5)")
    print(f"  overhead: {fig('overhead', '.1f')} us/step  (target < 15)")
    print(f"  one 10 s run, instantiation included: {fig('whole_run', '.3f')} s  (target < 1 s)")


if __name__ == "__main__":
    main()
