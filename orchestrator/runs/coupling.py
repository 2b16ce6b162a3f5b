"""How the controller's torque reaches the plant: the couplings a run can use (issue 11).

Each coupling is FMU parameters and connections only, so any FMI master can use it (the SSP
export writes exactly these):

- ``zoh``: the controller's tau held over each step (NOTES 4), the two FMUs alone.
- ``guard``: zoh with ArmWall's ``port_guard = 1``: inside its substeps, where qd(t) is known,
  the plant never lets the port deliver more power than the sampled tau_k . qd(t_k).
- ``layer``: PassivityLayer.fmu between controller and plant: a passivity observer of the
  sampled port (from the plant's actuator_work) and a damper that removes what it observed.
- ``tank``: the controller's ``coupling_tank = 1`` with the plant's actuator_work connected to
  it: the controller's storage (the impedance's spring, then S) pays for the energy the loop
  created beyond an allowance (controller/tank.py).
- ``force``: the controller's force feedback fed through to the plant (``fe_feedthrough = 1``;
  fe_gain and fe_ref connected): inside its substeps the plant applies the controller's torque
  for the contact force of each instant, tau + K (f_e(t) - f_ref), which Eq. (14) is exactly,
  being affine in f_e. The budget points to it: the held force feedback across the impact is
  what makes PIC's R (the H part).
- ``force+guard``: both.
- ``impedance``: force, and the law's first-order response to the motion (its stiffness and
  damping at the joints, ``motion_feedthrough = 1``; q_gain, qd_gain, q_ref, qd_ref connected):
  inside its substeps the plant follows the law between samples to first order, and under
  Jacobi corrects the controller's measurement, a step old.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

PLANT, CONTROLLER, LAYER = "plant", "controller", "layer"
#: The FMU of each simulator role.
FMU_OF = {PLANT: "ArmWall", CONTROLLER: "ImpedanceController", LAYER: "PassivityLayer"}

Connection = tuple[str, str, str, str]  # (source, output, target, input)

#: The plant's measurement, to the controller.
MEASUREMENT: list[Connection] = [(PLANT, f"{v}[{i}]", CONTROLLER, f"{v}[{i}]") for v in ("q", "qd", "fe")
                                 for i in (1, 2)]
#: Connections of the closed loop with the torque held: (source, output, target, input).
LOOP: list[Connection] = MEASUREMENT + [(CONTROLLER, f"tau[{i}]", PLANT, f"tau[{i}]") for i in (1, 2)]
#: The loop with the plant's actuator_work to the controller (its coupling tank).
TANK_LOOP: list[Connection] = LOOP + [(PLANT, "actuator_work", CONTROLLER, "actuator_work")]
#: The loop with the controller's force feedback to the plant.
FORCE_LOOP: list[Connection] = LOOP + [(CONTROLLER, f"fe_gain[{i}]", PLANT, f"fe_gain[{i}]") for i in (1, 2, 3, 4)] + [
    (CONTROLLER, f"fe_ref[{i}]", PLANT, f"fe_ref[{i}]") for i in (1, 2)]
#: The loop with the controller's force feedback and its response to the motion to the plant.
IMPEDANCE_LOOP: list[Connection] = FORCE_LOOP + [
    (CONTROLLER, f"{v}_gain[{i}]", PLANT, f"{v}_gain[{i}]") for v in ("q", "qd") for i in (1, 2, 3, 4)] + [
    (CONTROLLER, f"{v}_ref[{i}]", PLANT, f"{v}_ref[{i}]") for v in ("q", "qd") for i in (1, 2)]
#: The loop with PassivityLayer.fmu on the torque's way to the plant (NOTES 5).
LAYERED_LOOP: list[Connection] = MEASUREMENT + [
    (CONTROLLER, f"tau[{i}]", LAYER, f"tau_in[{i}]") for i in (1, 2)] + [
    (PLANT, f"qd[{i}]", LAYER, f"qd[{i}]") for i in (1, 2)] + [
    (PLANT, "actuator_work", LAYER, "actuator_work")] + [
    (LAYER, f"tau[{i}]", PLANT, f"tau[{i}]") for i in (1, 2)]


@dataclass(frozen=True)
class Coupling:
    """A way of coupling the controller to the plant: which simulators, which connections, and
    which parameter values it sets (by simulator; the run may not set them otherwise)."""

    name: str
    description: str
    simulators: tuple[str, ...]
    connections: tuple[Connection, ...]
    parameters: Mapping[str, Mapping[str, float]]


COUPLINGS: dict[str, Coupling] = {c.name: c for c in (
    Coupling("zoh", "the controller's torque held over each step", (PLANT, CONTROLLER), tuple(LOOP), {}),
    Coupling("guard", "zoh, with ArmWall's port_guard: the port never delivers more than the sampled power",
             (PLANT, CONTROLLER), tuple(LOOP), {PLANT: {"port_guard": 1}}),
    Coupling("layer", "PassivityLayer.fmu between controller and plant: observer and damper",
             (PLANT, CONTROLLER, LAYER), tuple(LAYERED_LOOP), {}),
    Coupling("tank", "the controller's storage pays for the energy the loop created (coupling_tank)",
             (PLANT, CONTROLLER), tuple(TANK_LOOP), {CONTROLLER: {"coupling_tank": 1}}),
    Coupling("force", "the controller's force feedback applied inside the plant's substeps (fe_feedthrough)",
             (PLANT, CONTROLLER), tuple(FORCE_LOOP), {CONTROLLER: {"fe_feedthrough": 1}}),
    Coupling("force+guard", "force and guard together", (PLANT, CONTROLLER), tuple(FORCE_LOOP),
             {PLANT: {"port_guard": 1}, CONTROLLER: {"fe_feedthrough": 1}}),
    Coupling("impedance", "force, and the law's stiffness and damping at the joints, applied inside the plant's "
             "substeps (fe_feedthrough, motion_feedthrough)", (PLANT, CONTROLLER), tuple(IMPEDANCE_LOOP),
             {CONTROLLER: {"fe_feedthrough": 1, "motion_feedthrough": 1}}),
)}
#: Parameters that belong to a coupling: set them with --coupling, not --set.
COUPLING_PARAMETERS = {(PLANT, "port_guard"), (CONTROLLER, "coupling_tank"), (CONTROLLER, "fe_feedthrough"),
                       (CONTROLLER, "motion_feedthrough")}


def column_name(who: str, output: str) -> str:
    """The recorded column of a simulator's output: the loop's two FMUs keep the contract's names
    (their outputs do not clash); the others are prefixed by their role (``layer.tau[1]``)."""
    return output if who in (PLANT, CONTROLLER) else f"{who}.{output}"
