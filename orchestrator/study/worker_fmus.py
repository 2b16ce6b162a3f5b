"""The FMU bundle on Dask workers: sent once per worker as a worker plugin, not inside each task.

A task carries the bundle's digest; the plugin, kept by the scheduler, installs the bundle in
every worker process that joins, a worker restarted by its nanny after a death included (so a
retried run finds it again). Scattered data would not do: it lives on the workers, and when
the workers holding it die, every task that needs it is cancelled.
"""
from __future__ import annotations

from distributed.diagnostics.plugin import WorkerPlugin

from orchestrator.errors import warnings_in_one_line
from orchestrator.runs.scenario import Scenario
from orchestrator.study.task import STATUS_ENVIRONMENT, FmuBundle, RunOutcome, Task, failed_outcome

#: The bundles installed in this worker process, by digest.
INSTALLED: dict[str, FmuBundle] = {}


class FmuPlugin(WorkerPlugin):
    """Puts ``bundle`` into every worker process, once."""

    def __init__(self, bundle: FmuBundle):
        self.bundle = bundle
        self.digest = bundle.digest  # FmuBundle.from_dir's hash of the files
        self.name = f"rpic-fmus-{self.digest}"

    def setup(self, worker=None) -> None:
        INSTALLED[self.digest] = self.bundle
        warnings_in_one_line()  # a worker's warning (an uncacheable C loop) is one line, as the command's

    def teardown(self, worker=None) -> None:
        INSTALLED.pop(self.digest, None)


def run_installed(task: Task, scenario: Scenario, digest: str) -> RunOutcome:
    """``task`` on the bundle the plugin installed in this worker. A worker without it is the
    machine's failure, not the run's: an environment outcome (never stored)."""
    bundle = INSTALLED.get(digest)
    if bundle is None:
        return failed_outcome(STATUS_ENVIRONMENT, f"the FMUs (bundle {digest}) are not installed on this Dask "
                                                  f"worker")
    return task(scenario, bundle)
