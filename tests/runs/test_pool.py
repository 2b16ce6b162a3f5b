"""The worker pool of reproduce and budget (orchestrator/runs/pool.py) on the way out of an
interruption: a worker terminated halfway through sending its result must not keep the command
from exiting. The child process below is the command; a hang is the defect."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

CHILD = r'''
import struct, sys, time
from pathlib import Path
from orchestrator.runs.pool import process_pool

def half_a_result(ready):
    """What a worker terminated while it sends a case's arrays leaves in the pipe: the header of
    a 1 MB message and 10 of its bytes (written as Connection.send_bytes writes them)."""
    frame = sys._getframe()
    while "result_queue" not in frame.f_locals:  # concurrent.futures' _process_worker holds it
        frame = frame.f_back
    frame.f_locals["result_queue"]._writer._send(struct.pack("!i", 1 << 20) + b"x" * 10)
    Path(ready).touch()
    time.sleep(60)
'''

#: The command of a child: one worker runs TASK, and the command is interrupted once the task
#: says it is ready (and PAUSE s more).
COMMAND = r'''
if __name__ == "__main__":
    ready = Path(sys.argv[1])
    try:
        with process_pool(1) as pool:
            pool.submit(TASK, str(ready))
            while not ready.exists():
                time.sleep(0.01)
            time.sleep(PAUSE)
            raise KeyboardInterrupt
    except KeyboardInterrupt:
        print("out of the pool")
'''


def interrupted_child(tmp_path: Path, source: str, task: str, pause: float = 0.0,
                      env: dict | None = None) -> subprocess.CompletedProcess:
    """Run ``source`` with COMMAND over its function ``task`` as a process of its own."""
    script = tmp_path / "child.py"
    script.write_text(source + COMMAND.replace("TASK", task).replace("PAUSE", repr(pause)))
    env = {**os.environ, **(env or {}),
           "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    return subprocess.run([sys.executable, str(script), str(tmp_path / "ready")], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)


def test_a_worker_terminated_while_it_sends_its_result_does_not_hang_the_exit(tmp_path):
    done = interrupted_child(tmp_path, CHILD, "half_a_result", pause=0.2)  # the pool's thread reads the rest
    assert done.returncode == 0 and done.stdout.strip() == "out of the pool", done.stderr  # it hung before the fix


def test_a_workers_stop_landing_in_a_weakref_callback_is_not_printed():
    """The SIGTERM's exception, raised in a callback Python runs on its own, was printed as
    "Exception ignored in ... Interrupted" before the command's line (an outside battery, 1 of 71):
    a worker drops that one, since STOP ends the run at its next step, and prints any other."""
    probe = ("import weakref\n"
             "from orchestrator.interrupt import STOP, Interrupted, ignore_interrupts\n"
             "ignore_interrupts()\n"
             "class A: pass\n"
             "def stop(_): raise Interrupted(15)\n"
             "def bug(_): raise ValueError('a real one')\n"
             "a, b = A(), A()\n"
             "ra = weakref.ref(a, stop)\n"
             "STOP.request(15)\n"
             "del a\n"
             "rb = weakref.ref(b, bug)\n"
             "del b\n"
             "print('went on')\n")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])})
    assert done.returncode == 0 and done.stdout == "went on\n", done
    assert "Interrupted" not in done.stderr and "ValueError: a real one" in done.stderr, done.stderr


STUCK = r'''
import signal, sys, tempfile, time
from pathlib import Path
from orchestrator.runs.pool import process_pool

def stuck_with_a_temporary_folder(ready):
    """A worker that unpacked an FMU and then does not stop on SIGTERM (one seen in fmi2Instantiate
    under load): the command kills it after 5 s, and no cleanup of its own runs."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    folder = tempfile.mkdtemp()
    (Path(folder) / "modelDescription.xml").write_text("<x/>")
    Path(ready).write_text(folder)
    time.sleep(60)
'''


def test_a_worker_killed_before_its_cleanup_leaves_no_temporary_folder(tmp_path):
    """The interrupt test of reproduce found its TMPDIR holding one run's two unpacked FMUs (1 of
    12 tries beside two busy loops): a worker that had not stopped within 5 s was killed. The
    workers' temporary files are in the pool's folder, which goes with the pool."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    done = interrupted_child(tmp_path, STUCK, "stuck_with_a_temporary_folder", env={"TMPDIR": str(tmp)})
    assert done.stdout == "out of the pool\n", done
    assert (tmp_path / "ready").read_text().startswith(str(tmp))  # the worker's folder was in TMPDIR
    assert not list(tmp.iterdir())
