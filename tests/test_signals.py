"""Signals heard everywhere (issue 33): Ctrl-C and SIGTERM end a command within about 2 s even when
its main thread is inside compiled code, which Python cannot interrupt, and an ended command leaves
no lock, staging folder or temporary file. Before, a long-horizon solve ignored Ctrl-C for minutes
(XLA compiling), SIGTERM for 30 s, and was SIGKILLed with its lock and staging folder left behind."""
import ast
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from helpers import tiny_problem_file

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "ERGODIC_SDDP_CACHE": "off"}

# A command whose main thread is stuck in C: it holds a folder's lock, a staging folder and a
# temporary file, then blocks the signals in its main thread (they go to another thread, as they do
# while XLA compiles) and sleeps in libc for 60 s.
STUCK = """
import ctypes, signal, sys, time
import ergodic_sddp_entry as entry
handler = entry.install()
entry.watch(handler)
from ergodic_sddp.core import files
from ergodic_sddp.io.store import Folder
handler.started()
with Folder.open(sys.argv[1], "solve") as folder, folder.staging() as stage:
    (stage / "solution.npz").write_bytes(b"half")
    with files.atomic_path(folder.path / "figure.png") as tmp:
        tmp.write_bytes(b"half")
        if sys.argv[2] == "stuck":
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
            try:
                print("ready", flush=True)
                ctypes.CDLL(None).sleep(60)
            except KeyboardInterrupt:  # heard on the way in (the test waits to avoid it): stuck all the same
                ctypes.CDLL(None).sleep(60)
        else:  # heard, but not stopping (every KeyboardInterrupt swallowed)
            for second in range(60):
                try:
                    if second == 0:
                        print("ready", flush=True)
                    time.sleep(1)
                except KeyboardInterrupt:
                    pass
print("not ended", flush=True)
"""


def _run(tmp_path, how, signals, spacing=0.0):
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", STUCK, str(out), how], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV)
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(0.3)  # into the sleep
    sent = time.monotonic()
    for signum in signals:
        proc.send_signal(signum)
        time.sleep(spacing)
    _, err = proc.communicate(timeout=60)
    return proc.returncode, time.monotonic() - sent, err, sorted(p.name for p in out.iterdir())


@pytest.mark.parametrize("signum, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_command_inside_compiled_code_ends_within_2_s_and_leaves_nothing(tmp_path, signum, status):
    rc, seconds, err, left = _run(tmp_path, "stuck", [signum])
    assert rc == status and seconds < 2.5, (rc, seconds, err)
    assert left == ["manifest.json"], left  # no .lock, no .staging-*, no temporary file
    assert len(err.strip().splitlines()) == 1 and "inside compiled code" in err and "Traceback" not in err, err


def test_a_command_that_heard_ctrl_c_but_does_not_stop_is_ended_after_2_s(tmp_path):
    rc, seconds, err, left = _run(tmp_path, "heard", [signal.SIGINT])
    assert rc == 130 and 1.9 < seconds < 3.0, (rc, seconds, err)
    assert left == ["manifest.json"] and "still stopping after 2 s" in err, (left, err)


def test_a_second_ctrl_c_ends_at_once(tmp_path):
    rc, seconds, err, left = _run(tmp_path, "heard", [signal.SIGINT, signal.SIGINT], spacing=0.3)
    assert rc == 130 and seconds < 1.5, (rc, seconds, err)
    assert left == ["manifest.json"] and "a second signal" in err, (left, err)


def test_one_signal_delivered_twice_is_one_ctrl_c(tmp_path):
    """Found by a new user's tryout (issue 34): `timeout -s INT 12 ergodic-sddp solve ...` ended 2 of 5
    solves with "a second signal" and kept nothing: GNU timeout signals the command and then its process
    group, so one SIGINT arrives twice, microseconds apart. Two that close are one; the command then
    stops as for one Ctrl-C (here it does not stop, so it is ended after 2 s, not at once)."""
    rc, seconds, err, left = _run(tmp_path, "heard", [signal.SIGINT, signal.SIGINT])
    assert rc == 130 and 1.9 < seconds < 3.0 and "still stopping after 2 s" in err, (rc, seconds, err)


def test_the_console_script_takes_the_signals_before_importing_python_modules():
    """Before: a Ctrl-C 30-50 ms after the start printed a KeyboardInterrupt traceback from importlib
    (signal.py and threading import enum, collections, ... before the handler was in). The entry
    module imports only the C module _signal (and os and sys, which the interpreter has loaded)."""
    tree = ast.parse((ROOT / "src" / "ergodic_sddp_entry.py").read_text())
    top = {a.name for node in tree.body if isinstance(node, ast.Import) for a in node.names}
    top |= {node.module for node in tree.body if isinstance(node, ast.ImportFrom)}
    assert top == {"__future__", "_signal", "os", "sys", "time"}, top
    assert "time" in sys.builtin_module_names  # compiled into the interpreter: no Python file to import
    main = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "main")
    assert ast.unparse(main.body[1]).startswith("handler = install()")  # the first statement after the docstring


@pytest.mark.slow
def test_ctrl_c_while_a_long_horizon_solve_compiles_ends_within_2_s(tmp_path):
    """The issue's case at a size this machine holds: a 30 000-step horizon (T = 1500 s, dt = 0.05),
    Ctrl-C once the solve holds its folder (it is building and compiling its programs). Before:
    heard only when XLA returned, 20 s later on a loaded 2-core machine (minutes at T = 30000)."""
    (tmp_path / "p.toml").write_text(tiny_problem_file(max_iterations=1000).replace("T = 1.0", "T = 1500.0"))
    code = "import sys; from ergodic_sddp_entry import main; sys.exit(main())"
    proc = subprocess.Popen([sys.executable, "-c", code, "solve", "p.toml", "--out", "o", "--no-progress"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    deadline = time.monotonic() + 240
    while not (tmp_path / "o" / ".lock").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)
    sent = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    seconds = time.monotonic() - sent
    assert proc.returncode == 130 and seconds < 2.6, (proc.returncode, seconds, err)
    left = sorted(p.name for p in (tmp_path / "o").iterdir())
    assert not [n for n in left if n.startswith(".") and n != ".gitignore"], left
    assert "Traceback" not in err, err
