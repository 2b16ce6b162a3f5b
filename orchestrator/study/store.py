"""The runs of a study on disk: one ``<key>.npz`` per finished run, written atomically on the
client (workers of a remote cluster need not share a file system), so a rerun computes only
what is missing. The key hashes the run's full configuration and the FMU bytes (task.run_key).
"""
from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path
from typing import Optional

import numpy as np

from orchestrator.study.task import RETRY_ON_RERUN, TRAJECTORY, RunOutcome


class RunStore:
    """One ``<key>.npz`` per finished run: the record (as JSON) and the trajectory arrays."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, key: str) -> Path:
        return self.root / f"{key}.npz"

    def save(self, key: str, outcome: RunOutcome) -> Path:
        path = self.path(key)
        fd, tmp = tempfile.mkstemp(dir=self.root, prefix=f".{key}.", suffix=".npz")
        with os.fdopen(fd, "wb") as fh:
            # uncompressed: deflating float64 trajectories saves a fifth of the bytes and costs
            # the client about 10 us per point (0.85 s for an 8 s run at 0.1 ms), on a core
            # that the workers need
            np.savez(fh, record=np.array(json.dumps(outcome.record)),
                     **{_safe(n): a for n, a in outcome.trajectory.items()})
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a result is not
        os.replace(tmp, path)  # a sweep killed mid-write leaves no half file under the real name
        return path

    def record(self, key: str) -> Optional[dict]:
        path = self.path(key)
        if not path.is_file():
            return None
        try:
            with np.load(path) as z:
                return json.loads(str(z["record"]))
        except Exception:  # a damaged file is as good as missing
            return None

    def trajectory(self, key: str) -> dict[str, np.ndarray]:
        with np.load(self.path(key)) as z:
            return {n: z[_safe(n)] for n in TRAJECTORY if _safe(n) in z}

    def done(self, key: str) -> bool:
        rec = self.record(key)
        return rec is not None and rec.get("status") not in RETRY_ON_RERUN


def _safe(name: str) -> str:
    return re.sub(r"\[(\d+)\]", r"_\1", name)


