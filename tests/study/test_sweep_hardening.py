"""A sweep under abuse: nothing executable from a shared place, environment failures that are
not results, stores that heal, schedulers that are not schedulers, and Ctrl-C."""
from __future__ import annotations

import hashlib
import http.server
import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import threading
import time
import zipfile
from pathlib import Path

import pytest

from fmus import native
from orchestrator.cli.main import main
from orchestrator.errors import EXIT_BAD_INPUT, EXIT_ENVIRONMENT
from orchestrator.runs.scenario import Scenario
from orchestrator.study import task as task_module
from orchestrator.study.store import RunStore
from orchestrator.study.task import STATUS_ENVIRONMENT, STATUS_OK, FmuBundle, execute_run

ROOT = Path(__file__).resolve().parents[2]
#: a cache that cannot be used also costs the C step loop: its one-line warning is expected here
NO_CACHE = pytest.mark.filterwarnings("ignore:the C step loop cannot be cached")
TINY = ["--stop", "0.1", "--cases", "pic_exact", "--algorithms", "jacobi", "--steps", "1e-2,2e-2", "--phases", "1",
        "--verify", "0"]  # one phase, no verification pass: the runs these tests count
SCENARIO = Scenario(stop=0.1, step=1e-2)


@pytest.fixture
def private_env(tmp_path, monkeypatch):
    """A HOME, cache and temp folder of the test's own, and no bundle written by this process yet."""
    (tmp_path / "home").mkdir()
    (tmp_path / "tmp").mkdir()
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setenv("MPLCONFIGDIR", str(tmp_path / "home"))  # matplotlib's own needs are not ours
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    monkeypatch.setattr(task_module, "_PRIVATE_COPIES", {})
    return tmp_path


def _sweep(out: Path, fmu_dir: Path, *extra: str) -> list[str]:
    return ["sweep", "--in-process", "--out", str(out), "--fmu-dir", str(fmu_dir), *TINY, *extra]


def _numbers(record: dict) -> str:
    return json.dumps({k: v for k, v in record.items() if not k.endswith("_time")}, sort_keys=True)


# -- 1. nothing executable from a shared place ----------------------------------------------------
def test_planted_fmus_and_a_planted_cache_entry_are_never_used(private_env, fmu_dir):
    bundle = FmuBundle.from_dir(fmu_dir)
    honest = execute_run(SCENARIO, bundle).record
    assert honest["status"] == STATUS_OK
    shutil.rmtree(native.cache_root())  # from here on, the only entry for the bundle is a planted one

    # what another user could put at the old predictable path: right-sized files of their own
    planted = Path(tempfile.gettempdir()) / f"rpic-fmus-{bundle.digest}"
    planted.mkdir()
    for name, data in bundle.files:
        (planted / name).write_bytes(b"\x7fELF" + b"\0" * (len(data) - 4))
    # and a cache entry under the bundle's key that is whole and consistent, but not the bundle
    contents = dict(bundle.files)
    key = native.cache_key(contents)
    fake = {name: b"PK not ours" for name in contents}
    manifest = json.dumps({n: hashlib.sha256(d).hexdigest() for n, d in fake.items()}, sort_keys=True).encode()
    entry = native.cache_root() / f"fmu-bundle-{key}-{hashlib.sha256(manifest).hexdigest()}"
    entry.mkdir(parents=True, mode=0o700)
    for name, data in fake.items():
        (entry / name).write_bytes(data)
    (entry / native.MANIFEST).write_bytes(manifest)
    assert native.verify_entry(entry, list(fake))  # the cache itself would trust it

    folder = bundle.materialize()
    assert folder.name == native.entry_name("fmu-bundle", key, contents) and not entry.exists()
    assert {n: (folder / n).read_bytes() for n in contents} == contents
    again = execute_run(SCENARIO, bundle).record
    assert again["status"] == STATUS_OK and _numbers(again) == _numbers(honest)
    assert all((planted / n).read_bytes().startswith(b"\x7fELF") for n in contents)  # left as it was


@NO_CACHE
def test_without_a_cache_the_fmus_go_into_a_private_folder_of_the_process(private_env, fmu_dir):
    (private_env / "cache").write_text("not a folder")  # the cache cannot be created
    bundle = FmuBundle.from_dir(fmu_dir)
    folder = bundle.materialize()
    assert folder.parent == Path(tempfile.gettempdir()) and folder.name != f"rpic-fmus-{bundle.digest}"
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    assert bundle.materialize() == folder  # written once per process
    assert execute_run(SCENARIO, bundle).record["status"] == STATUS_OK


# -- 2. environment failures are not results ------------------------------------------------------
@NO_CACHE
def test_an_unusable_cache_and_temp_folder_store_nothing_and_a_rerun_computes_every_run(
        private_env, fmu_dir, capsys, monkeypatch):
    out = private_env / "out"
    (private_env / "cache").write_text("not a folder")  # as root, permission bits would not stop us
    (private_env / "badtmp").write_text("not a folder")
    monkeypatch.setattr(tempfile, "tempdir", str(private_env / "badtmp"))
    code = main(_sweep(out, fmu_dir))
    err = capsys.readouterr().err
    assert code == EXIT_ENVIRONMENT, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("rpic: error: 3 runs could not run: ") and "fix it and rerun (nothing stored" in last
    assert not list((out / "runs").glob("*.npz"))

    monkeypatch.setattr(tempfile, "tempdir", str(private_env / "tmp"))
    (private_env / "cache").unlink()
    assert main(_sweep(out, fmu_dir)) == 0
    assert "3 runs (3 computed now" in capsys.readouterr().out
    records = [RunStore(out / "runs").record(p.stem) for p in (out / "runs").glob("*.npz")]
    assert len(records) == 3 and all(r["status"] == STATUS_OK for r in records)
    assert all(r["plant_resolved"] is True and abs(r["plant_energy_error"]) < 1e-6 for r in records)


def test_a_run_whose_fmus_cannot_be_written_is_an_environment_failure(private_env, fmu_dir, monkeypatch):
    bundle = FmuBundle.from_dir(fmu_dir)

    def unwritable(self):
        raise PermissionError(13, "Permission denied", "/nowhere")

    monkeypatch.setattr(FmuBundle, "materialize", unwritable)
    outcome = execute_run(SCENARIO, bundle)
    assert outcome.record["status"] == STATUS_ENVIRONMENT and "Permission denied" in outcome.record["error"]
    store = RunStore(private_env / "runs")
    assert store.save("k", outcome) is None and not store.done("k")


# -- 3. stores heal -------------------------------------------------------------------------------
def _damage_member(path: Path, member: str) -> None:
    """Rewrite the run file with one trajectory member replaced by garbage; the record stays."""
    with zipfile.ZipFile(path) as z:
        members = {i.filename: z.read(i) for i in z.infolist()}
    assert member in members and "record.npy" in members
    members[member] = b"\x93NUMPY garbage"
    with zipfile.ZipFile(path, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)


def test_a_damaged_trajectory_in_an_intact_record_is_recomputed(private_env, fmu_dir, capsys):
    out = private_env / "out"
    assert main(_sweep(out, fmu_dir)) == 0
    capsys.readouterr()
    files = sorted((out / "runs").glob("*.npz"))
    damaged, unreadable = files[0].stem, files[1].stem
    _damage_member(files[0], "x_1.npy")
    files[1].write_bytes(b"not a zip")
    assert main(_sweep(out, fmu_dir)) == 0
    captured = capsys.readouterr()
    said = [line for line in captured.err.splitlines() if "stored file damaged" in line]
    assert len(said) == 2, captured.err
    assert any(line.startswith(f"run {damaged}: stored file damaged (") and line.endswith("); recomputing")
               for line in said)
    assert any(line.startswith(f"run {unreadable}: ") for line in said)
    assert "3 runs (2 computed now" in captured.out
    assert main(_sweep(out, fmu_dir)) == 0  # healed: nothing left to say or compute
    captured = capsys.readouterr()
    assert "damaged" not in captured.err and "3 runs (0 computed now" in captured.out


# -- 4. the Dask side -----------------------------------------------------------------------------
class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:  # the server's log is not the sweep's stderr
        pass


@pytest.fixture
def web_server():
    """Any web server: it accepts the connection and answers, but not as a Dask scheduler."""
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _QuietHandler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"tcp://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def test_a_port_that_is_not_a_dask_scheduler_is_an_environment_problem_within_the_timeout(
        web_server, tmp_path, fmu_dir, capsys):
    t0 = time.monotonic()
    code = main(["sweep", "--scheduler", web_server, "--connect-timeout", "1", "--out", str(tmp_path / "out"),
                 "--fmu-dir", str(fmu_dir), *TINY])
    took = time.monotonic() - t0
    err = capsys.readouterr().err
    assert code == EXIT_ENVIRONMENT and f"no Dask scheduler answers at {web_server}" in err, err
    assert len(err.strip().splitlines()) == 1 and took < 5, (took, err)
    assert not (tmp_path / "out" / "runs").exists()


def test_a_tls_scheduler_without_a_tls_configuration_is_one_line(tmp_path, fmu_dir, capsys):
    code = main(["sweep", "--scheduler", "tls://127.0.0.1:8786", "--out", str(tmp_path / "out"),
                 "--fmu-dir", str(fmu_dir), *TINY])
    err = capsys.readouterr().err
    assert code == EXIT_BAD_INPUT and len(err.strip().splitlines()) == 1 and "distributed.comm.tls" in err, err


def test_a_local_cluster_the_machine_cannot_start_is_one_line_and_exit_4(tmp_path, fmu_dir, capsys):
    """Dask's 'RuntimeError: Cluster failed to start: [Errno ...]' was a traceback and exit 1 (an
    outside re-check, 2026-12-21): its scratch folder under a file here."""
    afile = tmp_path / "afile"
    afile.write_text("")
    import dask

    # DASK_TEMPORARY_DIRECTORY, as Dask reads it at import: its configuration's key
    with dask.config.set({"temporary-directory": str(afile / "scratch")}):
        code = main(["sweep", "--workers", "1", "--out", str(tmp_path / "out"), "--fmu-dir", str(fmu_dir), *TINY])
    err = capsys.readouterr().err
    assert code == EXIT_ENVIRONMENT and err.count("\n") == 1, err
    assert "the local Dask cluster did not start" in err and "Not a directory" in err and "--in-process" in err
    assert not list((tmp_path / "out").glob("runs/*.npz")) if (tmp_path / "out").exists() else True


def test_a_local_cluster_leaves_no_scratch_folder_behind(tmp_path, fmu_dir):
    """Dask's dask-scratch-space (the scheduler's, the nannies' and workers') stayed in the
    temporary folder after every sweep (an outside signal battery): the sweep's own is removed."""
    import dask

    scratch = tmp_path / "tmp"
    scratch.mkdir()
    with dask.config.set({"temporary-directory": str(scratch)}):
        assert main(["sweep", "--workers", "1", "--out", str(tmp_path / "out"), "--fmu-dir", str(fmu_dir), *TINY]) == 0
    assert not list(scratch.iterdir())


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:  # gone meanwhile
        return []


def _a_worker_started(pid: int) -> bool:
    """A Dask worker process exists below the sweep: spawned by it (multiprocessing's spawn) or
    forked by its fork server (a grandchild)."""
    for child in _children(pid):
        try:
            spawned = b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes()
        except OSError:
            continue
        if spawned or _children(child):
            return True
    return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="signals and /proc as on Linux")
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_a_signal_while_the_local_cluster_starts_stops_the_sweep_in_one_line(tmp_path, fmu_dir, signum):
    """The sweep ignored SIGINT while its cluster started (for the workers to inherit that), so a
    Ctrl-C of those 2 s was lost and the sweep ran to its end; a SIGTERM there left a traceback
    (an outside README battery). Signalled, as a terminal does, the moment the first worker process
    exists: the cluster is still starting (its workers register a second or two later)."""
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    argv = [sys.executable, "-m", "orchestrator.cli", "sweep", "--workers", "2", "--out", str(out), "--fmu-dir",
            str(fmu_dir), *TINY]
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                            start_new_session=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not _a_worker_started(proc.pid) and proc.poll() is None:
        time.sleep(0.005)
    assert proc.poll() is None, proc.communicate()
    os.killpg(proc.pid, signum)
    try:
        stdout, stderr = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    name = signal.Signals(signum).name
    assert proc.returncode == 128 + signum and stderr.strip() == f"rpic: interrupted ({name}): 0 runs stored; " \
        f"rerun to continue", stderr
    assert not list((out / "runs").glob("*.npz")) if (out / "runs").exists() else True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="signals as on Linux")
@pytest.mark.parametrize("where", [["--workers", "1"], ["--in-process"]])
def test_ctrl_c_during_a_sweep_stops_it_in_one_line_and_keeps_the_store(tmp_path, fmu_dir, capsys, where):
    """In-process the interrupt usually strikes inside an FMU, which turns it into an FMU error:
    that run must not be stored as merely stopped."""
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    argv = [sys.executable, "-m", "orchestrator.cli", "sweep", *where, "--out", str(out),
            "--fmu-dir", str(fmu_dir), "--stop", "2", "--cases", "pic_exact", "--algorithms", "jacobi",
            "--steps", "1e-4,1.5e-4,1e-2", "--reference-step", "5e-5", "--phases", "1", "--verify", "0"]  # longest first

    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                            start_new_session=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list((out / "runs").glob("[!.]*.npz")) and proc.poll() is None:
        time.sleep(0.02)
    assert proc.poll() is None, proc.communicate()
    time.sleep(0.3)  # well into the next run (0.8 s): in-process, inside the FMUs
    os.killpg(proc.pid, signal.SIGINT)  # as Ctrl-C in a terminal: the sweep and its worker processes
    t0 = time.monotonic()
    try:
        stdout, stderr = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    assert proc.returncode == 130, stderr
    assert time.monotonic() - t0 < 15
    assert "Traceback" not in stderr, stderr
    stored = list((out / "runs").glob("[!.]*.npz"))
    assert stored == list((out / "runs").glob("*.npz"))  # and nothing half-written
    assert f"rpic: interrupted (SIGINT): {len(stored)} runs stored; rerun to continue" in stderr, stderr
    assert 1 <= len(stored) < 4
    store = RunStore(out / "runs")
    records = [store.record(p.stem) for p in stored]
    assert all(r is not None and r["status"] == STATUS_OK for r in records), records  # whole, and results
    assert main(["sweep", "--in-process", *argv[argv.index("--out"):]]) == 0  # continues where it stopped
    assert f"4 runs ({4 - len(stored)} computed now" in capsys.readouterr().out


def test_a_signal_while_the_outputs_are_written_says_all_is_written(tmp_path, fmu_dir, capsys, monkeypatch):
    """The signal is heard once every table and figure is written; the line said "rerun to
    continue", with nothing left to continue."""
    from orchestrator.study import plots

    draw = plots.write_plots

    def signalled(*a, **k):
        os.kill(os.getpid(), signal.SIGTERM)
        return draw(*a, **k)

    monkeypatch.setattr(plots, "write_plots", signalled)
    out = tmp_path / "out"
    code = main(["sweep", "--in-process", "--out", str(out), "--fmu-dir", str(fmu_dir), *TINY])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    runs = len(list((out / "runs").glob("*.npz")))
    assert code == 143 and err == f"rpic: interrupted (SIGTERM): all {runs} runs stored, and their 8 tables and " \
        f"figures written to '{out}'", err
    assert runs == 3 and all((out / n).stat().st_size > 0 for n in ("convergence.csv", "errors.png", "passivity.png",
                                                                   "phase.png", "runs.csv", "runs.parquet",
                                                                   "summary.md", "wall_time.png"))
