"""Limits a user can move through the environment (RPIC_MAX_ARCHIVE_BYTES, RPIC_MAX_SUBSTEPS):
one reader, so every such variable is parsed and refused alike."""
from __future__ import annotations

import os
from typing import Callable

from orchestrator.errors import BadInput


def environment_limit(name: str, default: float, what: str = "a positive number",
                      cast: Callable[[float], float] = float, error: type[BadInput] = BadInput) -> float:
    """The positive number in the environment variable ``name`` (``cast`` of it), or ``default``
    when it is not set; ``error`` (a BadInput) naming the variable and its value otherwise."""
    raw = os.environ.get(name)
    if raw is None:
        return default
    try:
        value = cast(float(raw))
    except (ValueError, OverflowError):
        value = 0
    if not value > 0:  # also false for NaN
        raise error(f"{name} must be {what}, got {raw!r}")
    return value
