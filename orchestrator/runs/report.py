"""The summary table of a set of runs, as text for the terminal and as CSV."""
from __future__ import annotations

import csv
from pathlib import Path
from typing import Sequence

from orchestrator.runs.analysis import Summary
from orchestrator.runs.scenario import CASE_LABELS

HEADER = ["case", "first contact (s)", "peak |f_e| (N)", "final |f_e| (N)", "max E (J)", "E0+S0 (J)",
          "max R (J)", "min S (J)", "passive", "end"]


def _row(s: Summary) -> list[str]:
    end = "completed" if s.completed else f"stopped at {s.stopped_at:.3f} s: {s.reason}"
    if not s.plant_resolved:
        end += f"; plant not resolved (energy off by {s.plant_energy_error:.2g} J: lower plant.max_substep)"
    contact = "none" if s.first_contact != s.first_contact else f"{s.first_contact:.3f}"
    return [s.label or CASE_LABELS.get(s.case, s.case), contact, f"{s.peak_fe:.2f}", f"{s.final_fe:.3f}",
            f"{s.max_E:.5f}", f"{s.E0_plus_S0:.5f}", f"{s.max_R:.2e}", f"{s.min_S:.2e}",
            "yes" if s.passive else "NO", end]


def table(summaries: Sequence[Summary]) -> str:
    """A fixed-width text table."""
    rows = [HEADER] + [_row(s) for s in summaries]
    widths = [max(len(r[i]) for r in rows) for i in range(len(HEADER))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def markdown_table(summaries: Sequence[Summary]) -> str:
    rows = [[c.replace("|", "\\|") for c in r] for r in [HEADER] + [_row(s) for s in summaries]]
    out = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(HEADER)]
    out += ["| " + " | ".join(r) + " |" for r in rows[1:]]
    return "\n".join(out)


def write_summary_csv(summaries: Sequence[Summary], path: Path) -> Path:
    path = Path(path)
    with path.open("w", newline="") as fh:
        fields = list(summaries[0].as_dict()) if summaries else []
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        for s in summaries:
            w.writerow(s.as_dict())
    return path
