"""plant/arm.py and controller/impedance.py over whole trajectories at once.

The analysis evaluates the arm model at every recorded point. Their functions are plain
arithmetic on floats and tuples apart from sin and cos, so the very same source, executed once
more with numpy's sin and cos, takes one array per component where it took a float: one
implementation of the physics, and the analysis of a run costs a few numpy passes instead of a
Python loop over its points (about 30 us each).
"""
from __future__ import annotations

import importlib.util
import sys
from functools import cache
from types import ModuleType, SimpleNamespace

import numpy as np

import controller.impedance
import plant.arm


def _twin(module: ModuleType, **names: object) -> ModuleType:
    """A fresh copy of ``module`` (its source executed again) with ``names`` rebound: the
    functions look them up in their module's namespace when they run."""
    spec = importlib.util.spec_from_file_location(f"{module.__name__}[numpy]", module.__file__)
    twin = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = twin  # only while it runs: dataclasses look their module up there
    try:
        spec.loader.exec_module(twin)
    finally:
        del sys.modules[spec.name]
    for name, value in names.items():
        if not hasattr(twin, name):
            raise AttributeError(f"{module.__name__} has no {name!r} to rebind")
        setattr(twin, name, value)
    return twin


@cache
def on_arrays() -> SimpleNamespace:
    """``arm`` and ``impedance``: plant.arm and controller.impedance taking numpy arrays."""
    arm = _twin(plant.arm, sin=np.sin, cos=np.cos)
    return SimpleNamespace(arm=arm, impedance=_twin(controller.impedance, arm=arm))
