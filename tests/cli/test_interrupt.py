"""Ctrl-C and SIGTERM (orchestrator/interrupt.py): a command stops where it is, keeps what it
recorded, says what in one line and exits with 128 + the signal (130, 143); no traceback, no
process left behind, no half-written file. Each command runs as the user runs it, in a process
(and a session) of its own, and is signalled while it works."""
from __future__ import annotations

import csv
import errno
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from orchestrator.cli.shared import MARKER
from orchestrator.errors import EnvironmentProblem
from orchestrator.runs import stream as stream_module
from orchestrator.runs.runner import RunResult
from orchestrator.runs.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="signals as on Linux")


def _child_env() -> dict:
    """The environment of a child rpic: this checkout first on its path."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}


def signalled(argv: list[str], cwd: Path, sig: int, after: float | str, group: bool,
              tmp: Path | None = None) -> tuple[int, str]:
    """Run ``rpic argv``, send ``sig`` (to the whole process group, as a terminal's Ctrl-C does, or
    to the command alone, as kill does) after ``after`` s, or, if ``after`` is a pattern, as soon
    as a line of stderr matches it (an event, so that a fast machine cannot finish the work first);
    its exit code and stderr, once no process of its session is left. ``tmp``: its temporary
    folder (TMPDIR), where fmpy unpacks the FMUs."""
    env = _child_env() | ({"TMPDIR": str(tmp)} if tmp else {})
    proc = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", *argv], env=env, cwd=cwd, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    heard = ""
    if isinstance(after, str):
        while not re.match(after, line := proc.stderr.readline()):
            assert line, f"the command ended before a line matched {after!r}: {heard}"
            heard += line
        heard += line
    else:
        time.sleep(after)
    assert proc.poll() is None, proc.communicate()
    (os.killpg if group else os.kill)(proc.pid, sig)
    try:
        _, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        raise
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and _session_alive(proc.pid):
        time.sleep(0.1)
    assert not _session_alive(proc.pid), "a process of the command is left behind"
    return proc.returncode, heard + err


def _session_alive(sid: int) -> bool:
    out = subprocess.run(["ps", "-e", "-o", "sid=,stat="], capture_output=True, text=True).stdout
    return any(int(s) == sid and not st.startswith("Z") for s, st in (line.split() for line in out.splitlines()))


def last_line(err: str) -> str:
    assert "Traceback" not in err, err
    return err.strip().splitlines()[-1]


def whole_rows(path: Path) -> int:
    """The CSV's rows, each as wide as its header, the file ending with a newline."""
    text = path.read_text()
    assert text.endswith("\n")
    rows = list(csv.reader(text.splitlines()))
    assert all(len(r) == len(rows[0]) for r in rows)
    return len(rows) - 1


@pytest.mark.parametrize("sig, group", [(signal.SIGINT, True),
                                        pytest.param(signal.SIGTERM, False, marks=pytest.mark.slow)],
                         ids=["ctrl-c", "sigterm"])  # SIGTERM to the command alone: reproduce's test too
def test_an_interrupted_run_keeps_every_row_it_recorded(tmp_path, fmu_dir, sig, group):
    out = tmp_path / "out"
    code, err = signalled(["run", "--fmu-dir", str(fmu_dir), "--stop", "8", "--step", "2e-5", "--out", str(out)],
                          tmp_path, sig, 3.0, group)
    line = last_line(err)
    assert code == 128 + sig, err
    m = re.fullmatch(rf"rpic: interrupted \({signal.Signals(sig).name}\): '(.+)' keeps the (\d+) rows recorded, "
                     rf"to t = ([0-9.e+-]+) s", line)
    assert m, line
    path = Path(m.group(1))
    assert path == out / "pic_exact.csv" and whole_rows(path) == int(m.group(2)) > 0
    with path.open() as fh:
        t_last = float(fh.readlines()[-1].split(",")[0])
    assert f"{t_last:.6g}" == m.group(3)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_a_signal_while_the_commands_are_imported_is_one_line(tmp_path, sig):
    """The signal arrives from inside build_parser, before any command module is imported."""
    child = ("import os, signal, sys\n"
             "import orchestrator.cli.main as m\n"
             "build = m.build_parser\n"
             "def signalled_build():\n"
             f"    os.kill(os.getpid(), {int(sig)})\n"
             "    return build()\n"
             "m.build_parser = signalled_build\n"
             "sys.exit(m.main(['build-fmus', '--out', sys.argv[1]]))\n")
    done = subprocess.run([sys.executable, "-c", child, str(tmp_path / "fmus")], env=_child_env(), cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 128 + sig, done.stderr
    assert last_line(done.stderr) == f"rpic: interrupted ({signal.Signals(sig).name})"
    assert not (tmp_path / "fmus").exists()


LATE = """
import argparse, os, signal, sys, time
import orchestrator.cli.main as m


class Late:
    \"\"\"Alive until Python clears the modules, after it has taken its signal handlers out.\"\"\"

    def __del__(self):
        print("finalizing", flush=True)
        end = time.perf_counter() + 2.0
        while time.perf_counter() < end:
            pass


late = Late()
during = sys.argv[1]


def command(args):
    if during != "none":  # the command is stopped and says so
        os.kill(os.getpid(), getattr(signal, during))
        time.sleep(5)
    print("done", flush=True)
    return 0


class Parser:
    def parse_args(self, argv):
        return argparse.Namespace(func=command)


m.build_parser = Parser
sys.exit(m.main())
"""


@pytest.mark.parametrize("late, during, code", [("SIGTERM", "none", 0), ("SIGINT", "none", 0),
                                                ("SIGINT", "SIGTERM", 143)])
def test_a_signal_while_the_process_exits_keeps_the_commands_exit_code(tmp_path, late, during, code):
    """After the results were printed, Python's own shutdown put SIG_DFL back: a signal in the
    last 40-160 ms killed the process by the signal without a line, and a second signal after
    the first one's line did the same (an outside signal battery, and its re-check: a handler of
    ours is taken out with Python's). Signalled once Python is clearing its modules."""
    proc = subprocess.Popen([sys.executable, "-c", LATE, during], env=_child_env(), cwd=tmp_path, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out = ""
    while (line := proc.stdout.readline()) and line.strip() != "finalizing":
        out += line
    assert line, out
    proc.send_signal(getattr(signal, late))
    rest, err = proc.communicate(timeout=60)
    assert proc.returncode == code, (proc.returncode, err)
    assert "Traceback" not in err, err
    if code:  # the first signal's line, and the second signal did not kill the process
        assert err.strip().splitlines()[-1] == "rpic: interrupted (SIGTERM)" and not out
    else:
        assert out.strip() == "done"


def test_an_interrupted_reproduce_stops_its_workers_and_writes_what_ended(tmp_path, fmu_dir):
    out = tmp_path / "out"
    out.mkdir()
    (out / "ic.csv").write_text("an earlier reproduce's\n")  # a set is of one run: it goes once a case ends
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    code, err = signalled(["reproduce", "--fmu-dir", str(fmu_dir), "--stop", "8", "--step", "1e-4", "--workers", "2",
                           "--out", str(out)], tmp_path, signal.SIGTERM, r"\[1/4\] ", group=False, tmp=tmp)
    line = last_line(err)
    assert code == 143, err
    assert not list(tmp.iterdir())  # a terminated worker closed its FMUs: it left their unpacked folders
    m = re.fullmatch(r"rpic: interrupted \(SIGTERM\): (\d) of 4 cases written to '(.+)'(?: \((.+)\) with their "
                     r"summary)?; not run to the end: (.+)", line)
    assert m, line
    assert m.group(3), line
    written = m.group(3).split(", ")
    assert 1 <= int(m.group(1)) == len(written) < 4  # signalled as the first case ended
    names = {p.name for p in out.iterdir()}
    assert not [n for n in names if n.startswith(".") and n != MARKER], names  # no half-written file
    # the earlier set went as the first case of this one ended
    assert {n for n in names if n.endswith(".csv") and not n.startswith("summary")} == {f"{c}.csv" for c in written}
    with (out / "summary.csv").open() as fh:
        assert len(list(csv.DictReader(fh))) == len(written)


def test_a_reproduce_killed_outright_leaves_no_worker_behind(tmp_path, fmu_dir):
    """SIGKILL runs no cleanup: the workers die with the command (PR_SET_PDEATHSIG), so none goes
    on writing into the folder and holding it."""
    env = _child_env()
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "reproduce", "--fmu-dir", str(fmu_dir),
                             "--stop", "8", "--step", "1e-4", "--workers", "2", "--out", str(out)], env=env,
                            cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    while not proc.stderr.readline().startswith("[1/4] "):  # killed as it works, however fast the machine
        assert proc.poll() is None, "reproduce ended before its first case"
    proc.kill()
    proc.wait(timeout=30)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and _session_alive(proc.pid):
        time.sleep(0.1)
    alive = _session_alive(proc.pid)
    if alive:
        os.killpg(proc.pid, signal.SIGKILL)
    assert not alive, "a worker outlived the command"


def test_an_interrupted_budget_writes_the_runs_that_ended(tmp_path, fmu_dir):
    out, tmp = tmp_path / "out", tmp_path / "tmp"
    tmp.mkdir()
    code, err = signalled(["budget", "--fmu-dir", str(fmu_dir), "--cases", "pic_exact,rpic", "--algorithms",
                           "gauss-seidel", "--steps", "1e-4,2e-4", "--trace-step", "2e-4", "--stop", "4", "--workers",
                           "2", "--out", str(out)], tmp_path, signal.SIGINT, r"\[1/4\] ", group=True, tmp=tmp)
    line = last_line(err)
    assert code == 130, err
    assert not list(tmp.iterdir())  # the FMUs of the runs cut short closed, their folders removed
    m = re.fullmatch(r"rpic: interrupted \(SIGINT\): budget\.csv holds the (\d) of 4 runs that ended, the figures "
                     r"are not drawn; not run to the end: (.+)", line)
    assert m, line
    ended = int(m.group(1))  # signalled as the first ended: the runs of 1e-4 s take twice as long
    rest = m.group(2).split(", ")  # named as the progress lines name a run
    assert 1 <= ended < 4 and len(rest) == 4 - ended and all(
        re.fullmatch(r"(pic_exact|rpic) gauss-seidel zoh h = 0\.000[12] s", r) for r in rest), rest
    assert whole_rows(out / "budget.csv") == ended and not (out / "budget.png").exists()


def test_a_full_disk_leaves_the_csv_at_its_last_whole_row_and_says_how_far(tmp_path, monkeypatch):
    """The write that fails cuts a row in half: the CSV goes back to its last whole row."""
    path = tmp_path / "pic_exact.csv"
    sink = stream_module.CsvStream(path)
    real = stream_module.write_csv_rows

    def chunk(t0: float) -> RunResult:
        t = t0 + np.arange(5) * 1e-3
        cols = {"plant.q[1]": np.sin(t), "plant.q[2]": np.cos(t)}
        return RunResult(Scenario(), t, cols, {}, True, None, 0.0, 4, "", "")

    def fill_up(fh, cols):  # the second block runs out of room in the middle of its third row
        text = "\n".join(",".join(f"{v:.12g}" for v in row) for row in zip(*cols.values()))
        fh.write(text[: len(text) // 2])
        fh.flush()
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(stream_module.analysis.Accumulator, "series", lambda self, c: _NoColumns())
    monkeypatch.setattr(stream_module.analysis.Accumulator, "add", lambda self, c, s: None)
    sink(chunk(0.0))
    monkeypatch.setattr(stream_module, "write_csv_rows", fill_up)
    with pytest.raises(EnvironmentProblem) as e:
        sink(chunk(0.005))
    monkeypatch.setattr(stream_module, "write_csv_rows", real)
    rows = list(csv.reader(path.read_text().splitlines()))
    assert path.read_text().endswith("\n") and all(len(r) == len(rows[0]) for r in rows)
    assert len(rows) == 1 + 5 + 2  # the first block, and the second's rows that were whole
    assert str(e.value).endswith(f"it keeps the rows written, to t = {float(rows[-1][0]):.6g} s")
    assert "No space left on device" in str(e.value)


class _NoColumns:
    def columns(self) -> dict:
        return {}


def test_a_reproduce_interrupted_once_every_case_ended_says_all_is_written(tmp_path, fmu_dir, capsys, monkeypatch):
    """The signal came as the pool closed, every case ended: the line said '4 of 4 cases written
    ...; not run to the end: ' with nothing after it (an outside signal battery)."""
    from concurrent.futures import wait

    from orchestrator.cli.main import main
    from orchestrator.runs import reproduce

    def interrupted_once_all_ended(futures, poll=0.25):
        wait(list(futures))
        raise KeyboardInterrupt
        yield  # a generator, as as_they_end is

    monkeypatch.setattr(reproduce, "as_they_end", interrupted_once_all_ended)
    out = tmp_path / "out"
    code = main(["reproduce", "--fmu-dir", str(fmu_dir), "--stop", "0.05", "--workers", "2", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 130 and err == f"rpic: interrupted (SIGINT): all 4 cases and their summary written to '{out}'", err
    assert {p.name for p in out.iterdir() if p.suffix == ".csv"} == {"pic_exact.csv", "pic_mass1.8.csv", "rpic.csv",
                                                                    "ic.csv", "summary.csv"}


def test_a_run_after_an_interrupted_command_in_the_same_process_is_not_stopped(tmp_path, fmu_dir, monkeypatch,
                                                                               capsys):
    """STOP outlived the command it stopped: every later run in the process (a library user's, a
    test's) ended at its first step, interrupted, since runs end at the step after a stop."""
    import argparse

    import orchestrator.cli.main as cli_main
    from orchestrator.runs.runner import run_scenario

    def command(args):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
        return 0

    class Parser:
        def parse_args(self, argv):
            return argparse.Namespace(func=command)

    monkeypatch.setattr(cli_main, "build_parser", Parser)
    assert cli_main.main([]) == 143
    assert capsys.readouterr().err.strip() == "rpic: interrupted (SIGTERM)"
    try:
        result = run_scenario(Scenario(stop=0.05), fmu_dir)
    except KeyboardInterrupt as e:  # a failure of this test, not the end of the session
        pytest.fail(f"the run was stopped by the earlier command's signal: {e!r}")
    assert result.completed and result.steps == 50


def test_an_interruption_that_wrote_nothing_says_the_earlier_results_are_as_they_were(tmp_path, fmu_dir, capsys,
                                                                                      monkeypatch):
    """'nothing written' left a user to guess what the folder's files were (a README battery): a
    budget rerun into its folder and a run's CSV name the earlier files they left as they were."""
    from orchestrator.cli.main import main
    from orchestrator.runs import budget_report

    out = tmp_path / "out"
    argv = ["budget", "--fmu-dir", str(fmu_dir), "--cases", "pic_exact", "--algorithms", "jacobi", "--steps", "1e-2",
            "--trace-step", "1e-2", "--stop", "0.05", "--workers", "1", "--out", str(out)]
    assert main(argv) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def interrupted_at_once(futures, poll=0.25):
        raise KeyboardInterrupt
        yield  # a generator, as as_they_end is

    monkeypatch.setattr(budget_report, "as_they_end", interrupted_at_once)
    capsys.readouterr()
    assert main(argv) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "no run had ended, nothing written (budget.csv, budget.png, trace.png there as they were)" in err, err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    path = tmp_path / "run.csv"
    assert stream_module.CsvStream(path).kept() == f"nothing was recorded yet, {str(path)!r} not written"
    path.write_text("t\n0\n")
    assert stream_module.CsvStream(path).kept() == (f"nothing was recorded yet, {str(path)!r} not written, the file "
                                                    f"there as it was")


def test_a_run_claims_its_folder_once_what_it_runs_with_is_imported(tmp_path, fmu_dir):
    """The half second of imports after the claim was a window in which a signal's line could not
    say what the folder held (2 of 36 tries of an outside battery): the claim now comes after them."""
    probe = ("import sys\n"
             "from orchestrator.cli import shared\n"
             "real = shared.claimed\n"
             "def claimed(out, command):\n"
             "    assert 'orchestrator.runs.stream' in sys.modules, 'claimed before the imports'\n"
             "    return real(out, command)\n"
             "shared.claimed = claimed\n"
             "from orchestrator.cli.main import main\n"
             f"sys.exit(main(['run', '--fmu-dir', {str(fmu_dir)!r}, '--stop', '0.01', '--out', {str(tmp_path / 'o')!r}]))\n")
    done = subprocess.run([sys.executable, "-c", probe], env=_child_env(), cwd=tmp_path, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "o" / "pic_exact.csv").is_file()
