"""Each FMU's reference result, as the Modelica Reference-FMUs ship them: a standalone run of
the FMU through fmpy's own simulator, driven by an input CSV kept beside the source.

    python -m fmus.reference          # rewrite fmus/<Model>_ref.csv from fresh runs

A test runs the same function and compares it with the stored file.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from fmpy import simulate_fmu
from fmpy.util import read_csv, write_csv

HERE = Path(__file__).resolve().parent
MODELS = ("ArmWall", "ImpedanceController", "PassivityLayer")
STEP = 1e-3
OUTPUT_INTERVAL = 1e-2


def input_csv(model: str) -> Path:
    return HERE / f"{model}_in.csv"


def reference_csv(model: str) -> Path:
    return HERE / f"{model}_ref.csv"


def simulate(fmu: Path, model: str) -> np.ndarray:
    """Run ``fmu`` standalone over its input CSV's time span; every output at 10 ms."""
    signals = read_csv(str(input_csv(model)))
    return simulate_fmu(
        str(fmu), start_time=0.0, stop_time=float(signals["time"][-1]), step_size=STEP,
        output_interval=OUTPUT_INTERVAL, input=signals, validate=False,
    )


def main(argv: "list[str] | None" = None) -> int:
    import argparse

    from fmus.build import ensure_fmus

    # no options: the parser is there so that --help (or a typo) prints what it does, not rewrites
    argparse.ArgumentParser(prog="python -m fmus.reference",
                            description="rewrite fmus/<Model>_ref.csv from fresh runs of the FMUs").parse_args(argv)
    fmus = ensure_fmus()
    for model in MODELS:
        result = simulate(fmus[model], model)
        write_csv(str(reference_csv(model)), result)
        print(f"wrote {reference_csv(model)} ({len(result)} rows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
