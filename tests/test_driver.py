"""The solver's outer driver: one compilation serves every solve of a shape, and Ctrl-C keeps the work done."""
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ergodic_sddp as es
from ergodic_sddp.io import problem_file
from ergodic_sddp.solver import chunks, loop
from ergodic_sddp.core import compile_cache
from helpers import compiled_programs, paper_guess, paper_problem

def _small(text):
    """The init template at a tiny size: K = 2, 13 steps of 0.1 s, at most 40 iterations."""
    for key, value in (("K", "2"), ("T", "1.3"), ("dt", "0.1"), ("max_iterations", "40")):
        text = re.sub(rf"^{key} = \S+", f"{key} = {value}", text, count=1, flags=re.M)
    return text


PROBLEM = _small(problem_file.EXAMPLE)

def self_signalling(signum: str, main: str) -> str:
    """A ``python -c`` script that runs ``main`` (``module:function``) on the command line and sends
    ``signal.<signum>`` to its own process from the CLI's progress callback at iteration argv[1]."""
    module, function = main.split(":")
    return f"""
import os, signal, sys
from ergodic_sddp.apps import progress
from {module} import {function} as main
stop, real = int(sys.argv[1]), progress.SolveProgress.__call__
def call(self, record):
    real(self, record)
    if record.iteration == stop:
        os.kill(os.getpid(), signal.{signum})
progress.SolveProgress.__call__ = call
sys.exit(main(sys.argv[2:]))
"""


# SIGINT through the CLI's own main (Python's default SIGINT handler).
INTERRUPTER = self_signalling("SIGINT", "ergodic_sddp.apps.cli:main")


def cli(*args, env=None, script=None):
    command = [sys.executable, "-c", script, *args] if script else [sys.executable, "-m", "ergodic_sddp.apps.cli", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=300, env={**os.environ, **(env or {})})


def test_multi_chunk_solve_compiles_each_program_once(monkeypatch):
    """_start's state and _advance's must have the same types (weak vs strong scalars recompiled the loop)."""
    prob = paper_problem(sigma=0.3, horizon=37, dt=0.1, K=3)  # a shape no other test uses
    calls, real = [], loop.advance
    monkeypatch.setattr(loop, "advance", lambda *a, **k: (calls.append(1), real(*a, **k))[1])
    monkeypatch.setattr(chunks, "CHUNK_SECONDS", 0.0)  # one iteration per chunk: several chunks
    with compiled_programs() as names:
        sol = es.solve(prob, paper_guess(37), max_iterations=200)
    assert len(calls) >= 2 and sol.iterations > 1
    assert names.count("advance_impl") == 1 and names.count("start_impl") == 1, names
    with compiled_programs() as names:
        es.solve(prob, paper_guess(37) * 1.1, max_iterations=200)
    assert names == []


def test_a_new_horizon_compiles_the_solver_and_the_rollout_and_nothing_else():
    """Issue 35 (the cold suite compiles ~1400 programs): the initial guess went through jnp.asarray,
    a program of its own for every new shape, and simulate's nominal and gains three more."""
    warm = paper_problem(sigma=0.3, horizon=6, dt=0.1, K=2)  # the process's one-time programs, K = 2's
    es.simulate(warm, es.solve(warm, paper_guess(6), max_iterations=2), 2, seed=0)
    es.rollout(warm, paper_guess(6))
    prob = paper_problem(sigma=0.3, horizon=29, dt=0.1, K=2)  # a horizon no other test uses
    with compiled_programs() as names:
        sol = es.solve(prob, paper_guess(29), max_iterations=2)
        es.simulate(prob, sol, 2, seed=0)
        es.rollout(prob, paper_guess(29))
    assert sorted(names) == ["_batch", "advance_impl", "final_policy_impl", "open_loop_impl", "start_impl"], names


def test_a_solve_traces_each_backward_pass_once(monkeypatch):
    """Tracing is not skipped by the persistent cache, so a second process pays it on every first
    solve: the exact pass (the iteration's, its retries' and the final policy's) is traced once.
    The final policy's mu was weakly typed where the iteration's is not, which traced the exact
    pass a second time (~0.1 s of a new process's first solve)."""
    from ergodic_sddp.solver import direction as direction_module
    traced, real = [], direction_module.structured_backward
    monkeypatch.setattr(direction_module, "structured_backward",
                        lambda *a, **k: (traced.append(a[5]), real(*a, **k))[1])
    prob = paper_problem(sigma=0.3, horizon=23, dt=0.1, K=2)  # a shape no other test uses: every trace is new
    es.solve(prob, paper_guess(23), max_iterations=3)
    assert traced == [True], traced  # second_order: the exact pass


def test_ctrl_c_in_solve_keeps_the_iterate_the_callback_saw(tmp_path):
    """SIGINT at iteration 3 (from the progress callback): the saved result is iteration 3's, with its gains."""
    (tmp_path / "p.toml").write_text(PROBLEM)
    out = tmp_path / "out"
    run = cli("3", "solve", str(tmp_path / "p.toml"), "--out", str(out), "--verbose", script=INTERRUPTER,
              env={compile_cache.ENV: "off"})
    assert run.returncode == 130, run.stderr
    printed = [line.split() for line in run.stderr.splitlines() if line.startswith("iter")]
    assert [int(p[1]) for p in printed] == [1, 2, 3]
    sol = es.load_solution(out / "solution.npz")
    assert sol.result == es.Status.INTERRUPTED and sol.iterations == 3
    # (the record's cost comes from the rollout, the solution's from the final policy: rounding apart)
    assert sol.cost == pytest.approx(sol.history[-1].cost, rel=1e-13) and f"{sol.cost:.6e}" == printed[-1][3]
    assert np.all(np.isfinite(sol.K)) and np.any(sol.K != 0)


def test_ctrl_c_while_a_chunk_runs_keeps_the_iterate_last_printed(monkeypatch):
    """Ctrl-C while the chunk of iteration 3 ran: the chunk was finished and kept, but its record never
    reached the callback, so --verbose's last line was iteration 2 where iteration 3 was saved."""
    import io
    from ergodic_sddp.apps.progress import SolveProgress
    real, calls = chunks.wait, []

    def wait(array, expected=None):  # call 1: the start; calls 2, 3, 4: the chunks of iterations 1, 2, 3
        calls.append(expected)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(array, expected)

    monkeypatch.setattr(chunks, "wait", wait)
    lines = io.StringIO()
    with pytest.raises(es.SolveInterrupted) as stop:
        es.solve(paper_problem(sigma=0.3, horizon=37, dt=0.1, K=3), paper_guess(37), max_iterations=200,
                 callback=SolveProgress(200, mode="lines", stream=lines))
    sol, printed = stop.value.solution, lines.getvalue().splitlines()
    assert sol.iterations == 3 and [int(line.split()[1]) for line in printed] == [1, 2, 3]
    assert f"{sol.cost:.6e}" == printed[-1].split()[3]


def test_second_process_compiles_nothing_and_a_corrupt_cache_still_solves(tmp_path):
    """Three CLI processes (the only way to see what a second process compiles): fill, reuse, corrupt."""
    (tmp_path / "p.toml").write_text(PROBLEM)
    env = {compile_cache.ENV: str(tmp_path / "cache"), "JAX_LOG_COMPILES": "1"}
    first = cli("solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "a"), env=env)
    assert first.returncode == 0, first.stderr
    entries = [p for p in (tmp_path / "cache").iterdir() if p.is_file() and not p.name.startswith(".")]
    assert any("advance" in p.name for p in entries)
    second = cli("solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "b"), env=env)
    assert second.returncode == 0, second.stderr
    compiling = [line for line in second.stderr.splitlines() if line.startswith("Compiling jit(")]
    hits = [line for line in second.stderr.splitlines() if "Persistent compilation cache hit" in line]
    assert any("advance_impl" in line for line in compiling) and len(hits) == len(compiling)
    for p in entries:
        p.write_bytes(b"not a compiled program")
    third = cli("solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "c"), env=env)
    assert third.returncode == 0, third.stderr
    cost = lambda d: json.loads((tmp_path / d / "summary.json").read_text())["cost"]
    assert cost("c") == cost("a") == cost("b")
    assert "Error reading persistent compilation cache" in third.stderr


def test_cache_folder_follows_the_environment(tmp_path):
    assert compile_cache.cache_folder({compile_cache.ENV: "off"}) is None
    assert compile_cache.cache_folder({compile_cache.ENV: str(tmp_path)}) == tmp_path
    assert compile_cache.cache_folder({"XDG_CACHE_HOME": str(tmp_path)}) == tmp_path / "ergodic_sddp"
    assert compile_cache.cache_folder({}) == Path.home() / ".cache" / "ergodic_sddp"


def test_unusable_cache_folder_warns_and_does_not_enable(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.warns(RuntimeWarning, match="compilation cache: cannot use"):
        assert compile_cache.usable_folder(blocker / "cache") is None


def _quadratic_stage(x, u, t):
    return x @ x + u @ u


def _quadratic_end(x):
    return x @ x


def _lq_problem(horizon):
    system = es.StochasticSystem(drift=lambda x, u: u, diffusion=lambda x, u: np.eye(2), noise_intensity=0.1)
    return es.ControlProblem(system, running_cost=_quadratic_stage, terminal_cost=_quadratic_end, x0=np.ones(2),
                             dt=0.1, horizon=horizon)


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="counts the process's memory maps (Linux)")
def test_many_shapes_keep_the_memory_maps_bounded(monkeypatch):
    """At most MAX_SHAPES compiled solver shapes stay mapped (here 1 of 3 horizons)."""
    monkeypatch.setattr(chunks, "MAX_SHAPES", 1)
    chunks.bound_compiled()  # drops whatever earlier tests left
    maps = [len(Path("/proc/self/maps").read_text().splitlines())]
    for horizon in (5, 6, 7):  # a small LQ problem: its solver compiles in a third of the paper problem's time
        es.solve(_lq_problem(horizon), np.zeros((horizon, 2)), max_iterations=2)
        maps.append(len(Path("/proc/self/maps").read_text().splitlines()))
        assert loop.advance._cache_size() <= 1
    per_shape = maps[1] - maps[0]
    assert per_shape > 100 and maps[3] < maps[1] + per_shape / 2, maps


def test_ctrl_c_while_a_chunk_runs_keeps_that_chunk(monkeypatch):
    """Ctrl-C heard while waiting for a chunk: the chunk is finished and its iterate is the one returned."""
    prob, calls, real = paper_problem(sigma=0.3, horizon=37, dt=0.1, K=3), [], chunks.wait

    def wait(array, expected=None):
        calls.append(1)
        if len(calls) == 2:  # 1: the start state; 2: the first chunk
            raise KeyboardInterrupt
        return real(array, expected)

    monkeypatch.setattr(chunks, "wait", wait)
    monkeypatch.setattr(chunks, "CHUNK_SECONDS", 0.0)  # chunks of one iteration
    with pytest.raises(es.SolveInterrupted) as info:
        es.solve(prob, paper_guess(37), max_iterations=200)
    monkeypatch.undo()
    partial = info.value.solution
    assert partial.result == es.Status.INTERRUPTED and partial.iterations == 1
    np.testing.assert_array_equal(partial.u, es.solve(prob, paper_guess(37), max_iterations=1).u)


def test_slow_iterations_are_announced(monkeypatch, capsys):
    monkeypatch.setattr(chunks, "SLOW_ITERATION", 0.0)
    es.solve(paper_problem(sigma=0.3, horizon=37, dt=0.1, K=3), paper_guess(37), max_iterations=3)
    assert "solve: one iteration takes about" in capsys.readouterr().err


@pytest.mark.parametrize("structured", [True, False])
@pytest.mark.parametrize("second_order", [True, False])
@pytest.mark.parametrize("noise_in_expansion", [1.0, 0.0])
def test_the_start_placeholder_has_the_shapes_of_a_real_pass(structured, second_order, noise_in_expansion):
    """The start state's direction is built from shapes instead of tracing a pass: it must match
    what the pass returns in every variant, or the loop's state changes type and recompiles."""
    import jax
    import jax.numpy as jnp
    from ergodic_sddp.solver.direction import PassShape, blank_direction, derivatives, direction
    problem = paper_problem(sigma=0.3, horizon=6, dt=0.1, K=2)
    us = jnp.asarray(paper_guess(6))
    xs = jnp.asarray(es.rollout(problem, us)[0])
    taylor = derivatives(problem, xs, us, noise_in_expansion, PassShape(structured, second_order))
    shape = PassShape(structured, second_order, noise_in_expansion > 0)
    real = jax.eval_shape(lambda: direction(problem, xs, us, 0.0, noise_in_expansion, shape, taylor=taylor))
    blank = blank_direction(xs, us, taylor)
    assert [(a.shape, a.dtype) for a in blank] == [(a.shape, a.dtype) for a in real]


def test_the_first_chunk_is_sized_from_the_start_program():
    """Without a callback the first chunk is as long as the start program's time allows (an iteration
    at most START_SHARE times the start): a small solve is one chunk, not a one-iteration chunk and
    the rest; a slow start, a callback or the history ring keep it short."""
    pace = chunks._Pace(one_at_a_time=False, longest=1024)
    pace.started(1e-3)
    assert pace.size == int(chunks.CHUNK_SECONDS / (chunks.START_SHARE * 1e-3))
    pace.started(1.0)
    assert pace.size == 1
    pace.started(1e-9)
    assert pace.size == 1024   # never past the history ring
    listened = chunks._Pace(one_at_a_time=True, longest=1024)
    listened.started(1e-3)
    assert listened.size == 1


# SIGTERM through the console script (its signal handlers).
TERMINATOR = self_signalling("SIGTERM", "ergodic_sddp_entry:main")


def test_sigterm_in_solve_keeps_the_iterate_and_leaves_no_lock(tmp_path):
    """`kill` (or a scheduler's SIGTERM) at iteration 3 is Ctrl-C's path: iteration 3 saved with its
    gains, no lock or temporary file left, exit status 143. Before, the process died on the spot
    (status -15) with nothing saved and the folder's lock file left behind."""
    (tmp_path / "p.toml").write_text(PROBLEM)
    out = tmp_path / "out"
    run = cli("3", "solve", str(tmp_path / "p.toml"), "--out", str(out), "--verbose", script=TERMINATOR,
              env={compile_cache.ENV: "off"})
    assert run.returncode == 143, (run.returncode, run.stderr)
    sol = es.load_solution(out / "solution.npz")
    assert sol.result == es.Status.INTERRUPTED and sol.iterations == 3
    assert np.all(np.isfinite(sol.K)) and np.any(sol.K != 0)
    leftovers = [p.name for p in out.iterdir() if p.name.startswith(".") and p.name != ".gitignore"]
    assert not leftovers and "Traceback" not in run.stderr, (leftovers, run.stderr)


@pytest.mark.parametrize("ready_at", [0.003, 0.0125, 0.025, 0.4, 3.0])
def test_a_wait_ends_soon_after_the_result_is_ready(monkeypatch, ready_at):
    """wait() polls so that Ctrl-C is heard, and ends up to one sleep after the result is ready:
    that sleep must stay a small share of the wait. On a fake clock: a result ready after 25 ms
    was seen at 33 ms when the sleeps only doubled (a small solve's chunk, 30 % longer)."""
    clock = [0.0]
    monkeypatch.setattr(chunks.time, "perf_counter", lambda: clock[0])
    monkeypatch.setattr(chunks.time, "sleep", lambda s: clock.__setitem__(0, clock[0] + max(s, 1e-6)))

    class Pending:
        def is_ready(self):
            return clock[0] >= ready_at

    chunks.wait(Pending())
    assert ready_at <= clock[0] <= ready_at * (1 + chunks.OVERSHOOT) + chunks.MIN_PAUSE


def test_a_stop_after_the_last_chunk_keeps_the_solve_as_it_ended():
    """solve_many's threads stop their solves through an event read between chunks: a solve whose
    last chunk ended it (converged, or at max_iterations) is returned as it ended, not relabelled
    INTERRUPTED (a fresh-clone tryout saw a finished 500-iteration solve come back INTERRUPTED)."""
    import threading
    from typing import Any, NamedTuple

    import jax.numpy as jnp

    class State(NamedTuple):
        status: Any
        iteration: Any

    stop = threading.Event()

    def advance(state, stop_at):  # the chunk that ends the solve; Ctrl-C arrives while it runs
        stop.set()
        return State(jnp.asarray(int(es.Status.MAX_ITERATIONS)), jnp.asarray(500))

    end = chunks.drive(advance, State(jnp.asarray(int(es.Status.RUNNING)), jnp.asarray(0)), stop=stop)
    assert int(end.status) == es.Status.MAX_ITERATIONS
    with pytest.raises(chunks.Stopped):  # a solve still running when the event is set is stopped
        chunks.drive(advance, State(jnp.asarray(int(es.Status.RUNNING)), jnp.asarray(0)), stop=stop)
