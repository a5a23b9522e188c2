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


# --- 2. the history a chunk carries does not grow with max_iterations ---------------------------
def _tiny_loaded(tmp_path, max_iterations=1000):
    from ergodic_sddp.io import problem_file
    path = tmp_path / "p.toml"
    path.write_text(tiny_problem_file(max_iterations=max_iterations))
    return problem_file.load(path)


def _state_bytes(loaded, max_iterations):
    """Bytes of the loop state a chunk takes in and gives back (traced, not compiled)."""
    import jax
    import numpy as np
    from ergodic_sddp.solver import loop
    from ergodic_sddp.solver.options import SolverOptions, compile_settings
    settings, program = compile_settings(SolverOptions.build(None, {"max_iterations": max_iterations}), "sddp",
                                         structured=True, limited=False)
    shapes = jax.eval_shape(lambda p, u, s: loop.start(p, u, s, program=program), loaded.problem,
                            np.asarray(loaded.initial_guess()), settings)
    return sum(np.prod(a.shape) * a.dtype.itemsize for a in jax.tree_util.tree_leaves(shapes))


def test_the_state_a_chunk_carries_does_not_grow_with_max_iterations(tmp_path):
    """Before: the history was preallocated for max_iterations on the device and copied with every
    chunk (a chunk per iteration while a callback listens): at max_iterations = 1e6, 72 MB an
    iteration, each iteration ~40x slower."""
    loaded = _tiny_loaded(tmp_path)
    assert _state_bytes(loaded, 10) == _state_bytes(loaded, 10**6)


def test_a_history_longer_than_the_device_ring_is_kept_whole(tmp_path, monkeypatch):
    """With a ring of 8 entries the solve's history (and what a callback hears) is the history of
    the same solve with a ring longer than it: every entry copied to the host between chunks.
    (About 15 s on a busy 2-core machine: a ring of 8 is a program shape of its own, compiled here.)"""
    import dataclasses
    import ergodic_sddp as es
    from ergodic_sddp.solver import options
    loaded = _tiny_loaded(tmp_path)
    run = lambda callback=None: es.solve(loaded.problem, loaded.initial_guess(), max_iterations=40,
                                         callback=callback)
    whole = run()
    assert whole.iterations > 20
    monkeypatch.setattr(options, "HISTORY_LENGTH", 8)
    heard = []
    for sol in (run(), run(heard.append)):
        assert sol.iterations == whole.iterations and sol.status == whole.status
        assert [dataclasses.astuple(r) for r in sol.history] == [dataclasses.astuple(r) for r in whole.history]
    assert [dataclasses.astuple(r) for r in heard] == [dataclasses.astuple(r) for r in whole.history]
