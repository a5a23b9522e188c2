"""Ctrl-C and SIGTERM from the command line: from the first instant of a command to after it returned,
one line that says what is kept, exit 130, and the work done kept."""
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from helpers import run_cli, stderr_of, tiny_problem_file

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
    the Ctrl-C again once the callback has returned. Run in a fresh interpreter: a test worker's
    own SIGINT disposition (pytest-xdist's) must not decide the outcome."""
    script = """
import gc, signal, time
import ergodic_sddp_entry as entry
handler = entry.Interrupts()
handler.started()
fired = []
def callback(phase, info):
    if phase == "start" and not fired:
        fired.append(True)
        signal.raise_signal(signal.SIGINT)  # the handler runs here, inside the callback
signal.signal(signal.SIGINT, handler)
gc.callbacks.append(callback)
try:
    gc.collect()
    time.sleep(5)  # the redelivered SIGINT ends this sleep after REDELIVER_SECONDS
    print("not delivered")
except KeyboardInterrupt:
    print("delivered" if fired else "no callback")
"""
    env = {k: v for k, v in os.environ.items()}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, env=env,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert out.stdout.strip() == "delivered", (out.stdout, out.stderr)


def test_the_console_script_leaves_an_ignored_sigint_alone():
    """An ignored SIGINT (a background job) and a SIGTERM handler set by a host program stay theirs;
    with SIGTERM at its default only SIGTERM is taken."""
    import ergodic_sddp_entry as entry
    host = lambda signum, frame: None
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN), signal.signal(signal.SIGTERM, host)
    try:
        assert entry.install() is None
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN and signal.getsignal(signal.SIGTERM) is host
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        handler = entry.install()
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN and signal.getsignal(signal.SIGTERM) is handler
    finally:
        signal.signal(signal.SIGINT, previous[0])
        signal.signal(signal.SIGTERM, previous[1])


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
    result = stderr_of(cli.main, ["solve", "p.toml", "--out", "o", "--no-progress"])
    assert result.rc == 130
    assert "resume" not in result.text and "rerun" not in result.text, result.text
    assert len(result.text.strip().splitlines()) == 1, result.text


def test_a_solve_interrupted_while_drawing_keeps_its_results(tmp_path, monkeypatch):
    """Before: Ctrl-C while the figures were drawn, after the solve (and its simulations) had
    finished and been printed, discarded the whole result set (found by a fresh-clone tryout);
    now the results are kept, the summary says so, and `plot` draws the figures."""
    import json
    from ergodic_sddp.apps import cli, runs
    (tmp_path / "p.toml").write_text(tiny_problem_file())
    monkeypatch.setattr(runs, "_draw_into", _stop)
    monkeypatch.chdir(tmp_path)
    result = stderr_of(cli.main, ["solve", "p.toml", "--out", "o", "--no-progress"])
    assert result.rc == 130 and "draws the figures" in result.text, result.text
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["interrupted"] == runs.FIGURES_STOPPED and summary["iterations"] > 0
    assert (tmp_path / "o" / "solution.npz").is_file()
    monkeypatch.undo()
    assert cli.main(["plot", str(tmp_path / "o")]) == 0
    assert list((tmp_path / "o").glob("*.png"))


def test_a_sweep_stopped_while_it_checks_its_points_does_not_claim_kept_points(tmp_path, monkeypatch):
    """Before: "finished points are kept in OUT/points" while OUT did not exist yet."""
    from ergodic_sddp.io import sweep_file
    monkeypatch.setattr(sweep_file, "load", _stop)
    (tmp_path / "s.toml").write_text("")
    result = run_cli(["sweep", str(tmp_path / "s.toml"), "--out", str(tmp_path / "S"), "--no-progress"])
    assert result.rc == 130 and "are kept" not in result.text and "does not exist" in result.text, result.text


def test_ctrl_c_in_the_monte_carlo_keeps_the_finished_solve(tmp_path, monkeypatch):
    """Found by trying it (ux3): Ctrl-C during `solve --rollouts N`'s Monte Carlo discarded the whole
    finished solve. Now the solve is kept (exit 130, summary.json says so), without rollouts.npz."""
    import json
    from ergodic_sddp.apps import runs
    (tmp_path / "p.toml").write_text(tiny_problem_file())

    def stopped(*args, **kwargs):
        raise KeyboardInterrupt

    def drawn(*args, **kwargs):
        # found by a new user's tryout (issue 34): the figures were still drawn after the interrupt, which
        # took longer than the 2 s the console script allows a stopping command, so in 2 of 6 tries it
        # ended the process and removed the staging folder: the finished solve was lost
        raise AssertionError("figures drawn after the Monte Carlo was interrupted")

    monkeypatch.setattr(runs, "simulate", stopped)
    monkeypatch.setattr(runs, "_draw_into", drawn)
    result = run_cli(["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "R"), "--rollouts", "50",
                   "--no-progress"])
    assert result.rc == 130 and "kept" in result.text and len(result.text.strip().splitlines()) == 1, result.text
    summary = json.loads((tmp_path / "R" / "summary.json").read_text())
    assert summary["interrupted"] and "monte_carlo" not in summary and summary["iterations"] == 3
    assert "ergodic-sddp plot" in summary["figures"]
    assert not (tmp_path / "R" / "rollouts.npz").exists()
    monkeypatch.undo()
    assert run_cli(["plot", str(tmp_path / "R")]).rc == 0


def test_ctrl_c_after_the_command_returned_ends_with_its_status():
    """Found by trying it (ux3): a second Ctrl-C while Dask's atexit function closed the cluster
    printed a traceback from inside Dask. Once the command has returned, Ctrl-C ends the process
    at once with the command's exit status."""
    code = ("import atexit, os, signal, time, ergodic_sddp_entry as entry\n"
            "handler = entry.install()\n"
            "handler.started()\n"
            "handler.finished(3)\n"
            "atexit.register(lambda: (os.kill(os.getpid(), signal.SIGINT), time.sleep(5)))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3 and "Traceback" not in proc.stderr, proc.stderr


def test_a_local_clusters_processes_are_started_deaf_to_ctrl_c():
    """Found by trying it (ux3): Ctrl-C during a sweep printed a traceback from a Dask worker process
    (the terminal's SIGINT reaches the whole process group). Threads and processes started while a
    local cluster is made inherit a blocked SIGINT; the client's main thread gets it back after."""
    import threading
    from ergodic_sddp.apps.dask_cluster import ctrl_c_for_this_process_only
    child = [sys.executable, "-c", "import signal; print(signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, []))"]
    seen = {}
    with ctrl_c_for_this_process_only():
        thread = threading.Thread(target=lambda: seen.update(out=subprocess.run(child, capture_output=True,
                                                                               text=True).stdout.strip()))
        thread.start()
        thread.join()
    assert seen["out"] == "True"
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, [])


def test_interrupt_lines_claim_kept_work_only_when_there_is_some(tmp_path):
    """An interrupted sweep said 'finished points are kept' over an empty points/ folder, an
    interrupted reproduce 'finished cells are kept' before any cell had finished."""
    import argparse
    from ergodic_sddp.apps import cli, sweep
    (tmp_path / "points").mkdir()
    assert "no point had finished" in sweep.what_is_kept(tmp_path)
    (tmp_path / "points" / "0123456789abcdef.json").write_text("{}")
    assert "finished points are kept" in sweep.what_is_kept(tmp_path)
    args = argparse.Namespace(command="reproduce", out=str(tmp_path / "r"))
    (tmp_path / "r" / "cells").mkdir(parents=True)
    assert "no cell of the study had finished" in cli.interrupted_text(args)
    assert "to start" in cli.interrupted_text(args)
    # finished solves but no cell yet (a tryout saw "no cell had finished; rerun to start" over kept solves)
    (tmp_path / "r" / "solutions").mkdir()
    (tmp_path / "r" / "solutions" / "ddp.npz").write_bytes(b"")
    assert "finished solves are kept" in cli.interrupted_text(args) and "to resume" in cli.interrupted_text(args)
    (tmp_path / "r" / "cells" / "ddp.json").write_text("{}")
    assert "finished cells are kept" in cli.interrupted_text(args)



def test_the_line_after_a_command_returned_names_its_results_only_after_a_success():
    """Once a command has returned, a Ctrl-C prints where its results are (0), or nothing more after a
    command that failed or was interrupted: its own last line said what it left."""
    import argparse
    from ergodic_sddp.apps import cli
    search = argparse.Namespace(command="search", file=Path("runs/s.toml"), out=None)
    assert cli.finished_text(search, 0) == "interrupted: search had finished; its results are kept in runs/s/"
    assert cli.finished_text(search, 2) is None and cli.finished_text(search, 130) is None
    assert "p.toml is written" in cli.finished_text(argparse.Namespace(command="init", file="p.toml"), 0)
