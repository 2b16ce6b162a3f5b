"""The runs of a study on disk: one ``<key>.npz`` per finished run, written atomically on the
client (workers of a remote cluster need not share a file system), so a rerun computes only
what is missing. The key hashes the run's full configuration and the FMU bytes (task.run_key).
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import sys
from pathlib import Path
from typing import Optional

import numpy as np

from orchestrator.runs.whole import replaced_whole
from orchestrator.study.task import RETRY_ON_RERUN, STATUS_ENVIRONMENT, STATUS_ERROR, STATUS_LOST, TRAJECTORY, \
    RunOutcome

#: Records that carry no trajectory (the run gave none).
NO_TRAJECTORY = {STATUS_ERROR, STATUS_LOST}


class RunStore:
    """One ``<key>.npz`` per finished run: the record (as JSON) and the trajectory arrays."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self._checked: dict[str, dict] = {}  # key -> record of a file read whole and found intact

    def path(self, key: str) -> Path:
        return self.root / f"{key}.npz"

    def save(self, key: str, outcome: RunOutcome) -> Optional[Path]:
        if outcome.record.get("status") == STATUS_ENVIRONMENT:
            return None  # the machine failed, not the run: nothing to keep, a rerun computes it
        path = self.path(key)
        with replaced_whole(path, suffix=".npz") as fh:  # a sweep killed mid-write leaves no half file
            # uncompressed: deflating float64 trajectories saves a fifth of the bytes and costs
            # the client about 10 us per point (0.85 s for an 8 s run at 0.1 ms), on a core
            # that the workers need
            np.savez(fh, record=np.array(json.dumps(outcome.record)),
                     **{_safe(n): a for n, a in outcome.trajectory.items()})
        self._checked[key] = json.loads(json.dumps(outcome.record))
        return path

    def record(self, key: str) -> Optional[dict]:
        path = self.path(key)
        if key in self._checked and path.is_file():
            return self._checked[key]
        if not path.is_file():
            return None
        try:
            record = _read_whole(path)
        except Exception as e:  # noqa: BLE001 - a damaged file is as good as missing: recompute it
            self._set_aside(key, f"{type(e).__name__}: {e}" if str(e) else type(e).__name__)
            return None
        self._checked[key] = record
        return record

    def _set_aside(self, key: str, why: str) -> None:
        """Say so in one line and move a damaged run file out of the way (kept for a look)."""
        print(f"run {key}: stored file damaged ({' '.join(why.split())}); recomputing", file=sys.stderr)
        self._checked.pop(key, None)
        try:
            os.replace(self.path(key), self.root / f".damaged-{key}.npz")
        except OSError:
            with contextlib.suppress(OSError):
                self.path(key).unlink()

    def trajectory(self, key: str) -> dict[str, np.ndarray]:
        with np.load(self.path(key)) as z:
            return {n: z[_safe(n)] for n in TRAJECTORY if _safe(n) in z}

    def done(self, key: str) -> bool:
        rec = self.record(key)
        return rec is not None and rec.get("status") not in RETRY_ON_RERUN


def _read_whole(path: Path) -> dict:
    """The record of a run file, after every member has been read and checked: the record a
    dict with a status, and, for a run that gave one, the whole trajectory of equal lengths."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {n: z[n] for n in z.files}  # reads (and CRC-checks) every member
    record = json.loads(str(arrays.pop("record")))
    if not isinstance(record, dict) or not isinstance(record.get("status"), str):
        raise ValueError("the record is not a run's record")
    if record["status"] not in NO_TRAJECTORY:
        lengths = set()
        for n in TRAJECTORY:
            a = arrays.get(_safe(n))
            if a is None or a.ndim != 1 or a.dtype.kind != "f":
                raise ValueError(f"no trajectory {n}")
            lengths.add(len(a))
        if len(lengths) != 1:
            raise ValueError(f"trajectory arrays of different lengths {sorted(lengths)}")
    return record


def _safe(name: str) -> str:
    return re.sub(r"\[(\d+)\]", r"_\1", name)


