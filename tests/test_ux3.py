"""What the third fresh-clone tryout found: Ctrl-C from the first instant, the history of a solve
with a huge iteration limit, messages that say what is true (issues 20 and 21)."""
import gc
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from helpers import tiny_problem_file

ROOT = Path(__file__).resolve().parents[1]


def console_script() -> str:
    """The ``module:function`` the installed ``ergodic-sddp`` command runs (pyproject.toml)."""
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]["ergodic-sddp"]


def _run_console_script(args, cwd, sigint_after=None):
    module, function = console_script().split(":")
    command = [sys.executable, "-c", f"import sys; from {module} import {function}; sys.exit({function}())", *args]
    proc = subprocess.Popen(command, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if sigint_after is not None:
        time.sleep(sigint_after)
        proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=300)
    return proc.returncode, out, err


# --- 1. Ctrl-C while the command starts (JAX being imported) ------------------------------------
@pytest.mark.parametrize("delay", [0.2, 0.5, 1.0])
def test_ctrl_c_while_the_command_starts_is_exit_130_and_one_line(tmp_path, delay):
    """Before: a SIGINT during `import jax` was ignored inside JAX's gc callback (the solve then ran
    to its end, exit 0) or printed a traceback from inside JAX."""
    (tmp_path / "p.toml").write_text(tiny_problem_file(max_iterations=1000))
    rc, out, err = _run_console_script(["solve", "p.toml", "--out", "o", "--no-progress"], tmp_path, delay)
    assert rc == 130, (rc, out, err)
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert len(err.strip().splitlines()) == 1 and err.startswith("interrupted"), err
    assert "results in" not in out and not (tmp_path / "o" / "solution.npz").exists()


def test_ctrl_c_inside_a_gc_callback_is_delivered_after_it():
    """Python ignores an exception raised in a gc callback; the console script's handler delivers
    the Ctrl-C again once the callback has returned."""
    import ergodic_sddp_entry as entry
    handler = entry.Interrupts()
    handler.started()
    fired = []

    def callback(phase, info):
        if phase == "start" and not fired:
            fired.append(True)
            signal.raise_signal(signal.SIGINT)  # the handler runs here, inside the callback

    previous = signal.signal(signal.SIGINT, handler)
    gc.callbacks.append(callback)
    try:
        with pytest.raises(KeyboardInterrupt):
            gc.collect()
            time.sleep(5)  # the redelivered SIGINT ends this sleep after REDELIVER_SECONDS
    finally:
        gc.callbacks.remove(callback)
        signal.signal(signal.SIGINT, previous)
    assert fired


def test_the_console_script_leaves_an_ignored_sigint_alone():
    import ergodic_sddp_entry as entry
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        assert entry.install() is None and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


# --- 3. each command's interrupt text is its own ------------------------------------------------
def _stop(*args, **kwargs):
    raise KeyboardInterrupt


@pytest.mark.parametrize("where", ["starting", "solving"])
def test_an_interrupted_solve_does_not_promise_a_resume(tmp_path, monkeypatch, where):
    """Before: a solve stopped before its work began printed reproduce's "files already finished
    are kept; rerun the same command to resume"; a solve does not resume."""
    from ergodic_sddp.apps import cli, runs
    from ergodic_sddp.core import compile_cache
    (tmp_path / "p.toml").write_text(tiny_problem_file())
    monkeypatch.setattr(*((compile_cache, "enable_compile_cache", _stop) if where == "starting" else
                          (runs, "solve_to_directory", _stop)))
    monkeypatch.chdir(tmp_path)
    result = _stderr_of(cli.main, ["solve", "p.toml", "--out", "o", "--no-progress"])
    assert result.rc == 130
    assert "resume" not in result.text and "rerun" not in result.text, result.text
    assert len(result.text.strip().splitlines()) == 1, result.text


class _Result:
    def __init__(self, rc, text):
        self.rc, self.text = rc, text


def _stderr_of(function, argv):
    import contextlib
    import io
    buffer = io.StringIO()
    with contextlib.redirect_stderr(buffer):
        rc = function(argv)
    return _Result(rc, buffer.getvalue())
