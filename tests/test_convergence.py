"""The solver loop: honest convergence, every path of the regularization, callbacks, interrupts,
float64, batching and compilation reuse."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ergodic_sddp as es
from ergodic_sddp.solver import chunks, driver as solver, loop
from helpers import open_loop_gradient, paper_guess, paper_problem
from test_lq import N as LQ_N, make_problem as lq_problem, p as LQ_P, rel, riccati


def test_large_initial_regularization_still_reaches_riccati():
    # mu_init = 1e6 shrinks the first steps to nothing: a stopping rule that read the step size
    # would say "converged" after one iteration with u unchanged (expected cost 33.80, not 31.39).
    L, xs, us, value = riccati(True)
    sol = es.solve(lq_problem(), np.zeros((LQ_N, LQ_P)), mu_init=1e6)
    assert sol.converged, sol.status
    assert sol.result == es.Status.CONVERGED
    assert rel(sol.u, us) < 1e-8 and rel(sol.K, L) < 1e-8
    assert abs(sol.expected_cost - value) / abs(value) < 1e-8


@pytest.mark.parametrize("mu_init", [0.0, 1e4])
def test_converged_means_small_gradient(mu_init):
    # DDP minimizes the deterministic cost, so at "converged" its true gradient must be small,
    # whatever mu the solve started from (a large mu_init = 1e4 shrinks the steps, not the gradient).
    prob = paper_problem(sigma=0.3, horizon=60, dt=0.1, K=4)
    sol = es.solve(prob, paper_guess(60), method="ddp", mu_init=mu_init, max_iterations=500)
    grad, cost = open_loop_gradient(prob, sol.u)
    if sol.converged:
        assert np.linalg.norm(grad) <= 1e-5 * (1 + abs(cost)), np.linalg.norm(grad)
        assert sol.history[-1].regularization <= 1e-6
    else:
        assert not sol.status.startswith("converged")


def _integrator(x, u):
    return u


def _double_well(x, u, t):
    return x @ x + 5.0 * jnp.sum((u**2 - 1.0) ** 2)


def _squared(x):
    return x @ x


def nonconvex_problem():
    """x' = u with the double-well input cost (u^2 - 1)^2: Q_uu < 0 at u = 0 (module-level
    functions, so that every solve of it reuses one compilation)."""
    system = es.StochasticSystem(drift=_integrator)
    return es.ControlProblem(system=system, running_cost=_double_well, terminal_cost=_squared, x0=[0.5], dt=0.1,
                             horizon=10)


def test_indefinite_start_is_regularized_within_the_iteration_then_converges():
    from ergodic_sddp.solver.direction import PassShape, direction
    records = []
    prob = nonconvex_problem()
    sol = es.solve(prob, np.zeros((10, 1)), method="ddp", callback=records.append)
    assert sol.converged, sol.status
    first = sol.history[0]
    # at u = 0, Q_uu < 0: the pass at mu = 0 fails (checked independently of the solver's records),
    # and the iteration retries it with a larger mu instead of being rejected
    xs = jnp.asarray(es.rollout(prob, np.zeros((10, 1)))[0])
    assert not bool(direction(prob, xs, jnp.zeros((10, 1)), 0.0, 0.0, PassShape(False, True)).ok)
    assert first.accepted and first.passes >= 2 and first.regularization > 0
    assert first.merit < first.merit_before
    # the callback saw every iteration, in order
    assert [r.iteration for r in records] == list(range(1, sol.iterations + 1))
    assert [r.accepted for r in records] == [r.accepted for r in sol.history]
    assert np.all(np.abs(np.abs(sol.u) - 1.0) < 0.2)   # in a well: Q_uu > 0 at the answer
    # at the answer the exact pass needs no regularization (the stopping rule's Newton step exists)
    assert bool(direction(prob, jnp.asarray(sol.x), jnp.asarray(sol.u), 0.0, 0.0, PassShape(False, True)).ok)
    assert es.stationarity(prob, sol, method="ddp").certified


def test_indefinite_gains_within_mu_max_are_a_failure():
    # one step from the maximum at u = 0 leaves Q_uu < 0; no mu <= mu_max makes it positive definite
    sol = es.solve(nonconvex_problem(), np.zeros((10, 1)), method="ddp", mu_max=1e-4, max_iterations=1)
    assert not sol.converged
    assert sol.result == es.Status.INDEFINITE_GAINS, sol.status
    assert "mu_max" in sol.status and np.all(sol.K == 0)


def test_fallback_gains_are_regularized_and_said_so():
    # stopped after one iteration near u = 0, where Q_uu < 0: the gains need mu > 0
    sol = es.solve(nonconvex_problem(), np.zeros((10, 1)), method="ddp", max_iterations=1)
    assert not sol.converged and sol.result == es.Status.MAX_ITERATIONS
    assert "gains use mu" in sol.status and np.all(np.isfinite(sol.K)) and np.any(sol.K != 0)


def test_rejected_line_search_raises_mu():
    prob = paper_problem(sigma=0.3, horizon=60, dt=0.1, K=4)
    sol = es.solve(prob, paper_guess(60), method="ddp", hessian="gauss-newton", max_backtracks=1,
                   max_iterations=40)
    rejected = [i for i, r in enumerate(sol.history[:-1]) if r.note == "no step size decreased the merit"]
    assert rejected
    for i in rejected:
        assert sol.history[i + 1].regularization > sol.history[i].regularization


def test_float32_is_refused():
    prob = lq_problem()
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(RuntimeError, match="jax_enable_x64"):
            es.solve(prob, np.zeros((LQ_N, LQ_P)))
    finally:
        jax.config.update("jax_enable_x64", True)


def test_interrupt_keeps_the_iterate(monkeypatch):
    prob = paper_problem(sigma=0.3, horizon=60, dt=0.1, K=4)
    calls = []
    real = loop.advance

    def advance(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(loop, "advance", advance)
    monkeypatch.setattr(chunks, "CHUNK_SECONDS", 0.0)  # chunks of one iteration: the interrupt lands mid-solve
    with pytest.raises(es.SolveInterrupted) as info:
        es.solve(prob, paper_guess(60), max_iterations=500)
    partial = info.value.solution
    monkeypatch.undo()
    assert partial.result == es.Status.INTERRUPTED and not partial.converged
    assert partial.iterations >= 1  # the first chunk's iterations
    ref = es.solve(prob, paper_guess(60), max_iterations=partial.iterations)
    np.testing.assert_array_equal(partial.u, ref.u)
    np.testing.assert_array_equal(partial.K, ref.K)


def small_problem(system, x0=(8.0, 8.0, 0.0, np.pi / 2), horizon=60):
    prob = paper_problem(sigma=0.3, horizon=horizon, dt=0.1, K=4)
    return es.ErgodicProblem(system, prob.basis, prob.density, explored=(0, 1), q=prob.q, qf=prob.qf, R=prob.R,
                             x0=list(x0), dt=prob.dt, horizon=prob.horizon, boundary=prob.boundary)


def compiled_programs():
    return sum(f._cache_size() for f in (loop.start, loop.advance, loop.final_policy))


def test_second_problem_of_the_same_shape_does_not_recompile():
    es.solve(small_problem(es.unicycle(0.3)), paper_guess(60), max_iterations=30)
    before = compiled_programs()
    other = small_problem(es.unicycle(0.5), x0=(2.0, 3.0, 0.1, 0.0))   # other sigma, x0 (and so z, phi unchanged)
    sol = es.solve(other, paper_guess(60) * 1.5, max_iterations=20, tolerance=1e-7, mu_init=1.0)
    assert sol.iterations > 0 and compiled_programs() == before


@pytest.mark.parametrize("strategy", ["vmap", "loop"])
def test_solve_many_equals_one_by_one(strategy):
    """A batch solves each problem as a solve of its own would. The solver's decisions (the trust
    region's ratio tests) can flip on a rounding difference, and a vmapped program rounds
    differently from a single one (fused operations), so the paths are compared over a few
    iterations, where they agree to rounding amplified by those few steps; "loop" is exact."""
    sigmas = [0.0, 0.2, 0.4]
    starts = [(8.0, 8.0, 0.0, np.pi / 2), (2.0, 3.0, 0.0, 0.0), (1e200, 1.0, 0.1, 1.0)]  # the last cannot start
    probs = [small_problem(es.unicycle(s), x0) for s, x0 in zip(sigmas, starts)]
    guesses = [paper_guess(60) * (1 + 0.2 * i) for i in range(3)]
    its, tol = (4, 1e-5) if strategy == "vmap" else (60, 1e-10)  # "threads": test_on_solved_... below
    many = es.solve_many(probs, guesses, max_iterations=its, strategy=strategy)
    for prob, guess, got in zip(probs, guesses, many):
        one = es.solve(prob, guess, max_iterations=its)
        assert got.iterations == one.iterations and got.result == one.result
        for a, b in ((got.u, one.u), (got.x[:-1], one.x[:-1]), (got.K, one.K)):
            assert np.array_equal(np.isfinite(a), np.isfinite(b))
            ok = np.isfinite(b)
            assert np.max(np.abs(a[ok] - b[ok]), initial=0) <= tol * (1 + np.max(np.abs(b[ok]), initial=0))
        if one.iterations:
            assert got.expected_cost == pytest.approx(one.expected_cost, rel=tol, abs=0)
    assert all(s.iterations > 0 for s in many[:2]) and many[2].iterations == 0
    assert many[2].result == es.Status.NONFINITE_START


@pytest.mark.parametrize("strategy,patched", [("vmap", "advance_many"), ("loop", "advance")])
def test_solve_many_interrupt_returns_every_problem(monkeypatch, strategy, patched):
    """Ctrl-C in a batch: the finished solutions survive and the running ones come back INTERRUPTED."""
    probs = [small_problem(es.unicycle(s)) for s in (0.2, 0.4)]
    guesses = [paper_guess(60)] * 2
    calls, real = [], getattr(loop, patched)

    def advance(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(loop, patched, advance)
    monkeypatch.setattr(chunks, "CHUNK_SECONDS", 0.0)  # chunks of one iteration: the interrupt lands mid-solve
    with pytest.raises(es.SolveInterrupted) as info:
        es.solve_many(probs, guesses, max_iterations=500, strategy=strategy)
    monkeypatch.undo()
    got = info.value.solutions
    assert len(got) == 2 and info.value.solution.result == es.Status.INTERRUPTED
    first = got[0].iterations  # the first chunk's
    ref = es.solve(probs[0], guesses[0], max_iterations=first)
    if strategy == "vmap":   # both were running: both interrupted after one chunk, at the same iterate
        assert [s.result for s in got] == [es.Status.INTERRUPTED] * 2
        np.testing.assert_allclose(got[0].u, ref.u, rtol=0, atol=1e-10)
    else:                    # the first had finished (or run its first chunk), the second had not started
        assert got[0].result == es.Status.INTERRUPTED and first >= 1 and got[1] is None
        np.testing.assert_array_equal(got[0].u, ref.u)


def test_ctrl_c_in_a_threaded_batch_keeps_every_running_solve(monkeypatch):
    """strategy="threads": Ctrl-C reaches the main thread only (a real SIGINT here, sent from a
    worker's second chunk); every solve running then ends with its chunk in progress, INTERRUPTED,
    at the iterate a solve of its own reaches in as many iterations; none is lost, none finishes."""
    import os
    import signal
    import threading
    from ergodic_sddp.solver import driver
    probs = [small_problem(es.unicycle(s)) for s in (0.2, 0.4)]
    guesses = [paper_guess(60)] * 2
    calls, real, lock = [], loop.advance, threading.Lock()
    both_started = threading.Barrier(2, timeout=60)  # on a busy machine one worker may start late

    def advance(*args, **kwargs):
        with lock:
            calls.append(threading.get_ident())
            first, count = calls.count(calls[-1]) == 1, len(calls)
        if first:
            both_started.wait()
        if count == 3:
            os.kill(os.getpid(), signal.SIGINT)
        return real(*args, **kwargs)

    monkeypatch.setattr(driver, "cpu_cores", lambda: 2)  # two workers whatever this machine has
    monkeypatch.setattr(loop, "advance", advance)
    monkeypatch.setattr(chunks, "CHUNK_SECONDS", 0.0)  # chunks of one iteration: the interrupt lands mid-solve
    with pytest.raises(es.SolveInterrupted) as info:
        es.solve_many(probs, guesses, max_iterations=500, strategy="threads")
    monkeypatch.undo()
    got = info.value.solutions
    assert [s.result for s in got] == [es.Status.INTERRUPTED] * 2, [s and s.status for s in got]
    for prob, guess, sol in zip(probs, guesses, got):
        ref = es.solve(prob, guess, max_iterations=sol.iterations)
        assert sol.iterations >= 1
        np.testing.assert_array_equal(sol.u, ref.u)


def test_threads_solve_as_loop_and_report_each_problem_once_in_the_calling_thread(monkeypatch):
    """strategy="threads" gives each problem the solve "loop" gives it (to the last bit: the same
    programs on the same inputs); on_solved, through which the study saves each sigma's solution
    as soon as it ends, reports every problem once, in the caller's thread (file writes and
    progress bars need no lock), with the solution solve_many returns for it."""
    import threading
    from ergodic_sddp.solver import driver
    monkeypatch.setattr(driver, "cpu_cores", lambda: 2)  # two workers whatever this machine has
    probs = [small_problem(es.unicycle(s)) for s in (0.0, 0.2, 0.4)]
    guesses = [paper_guess(60) * (1 + 0.2 * i) for i in range(3)]
    in_turn = es.solve_many(probs, guesses, max_iterations=60, strategy="loop")
    for strategy in ("threads", "loop"):
        seen = []
        many = es.solve_many(probs, guesses, max_iterations=60, strategy=strategy,
                             on_solved=lambda i, sol: seen.append((i, sol, threading.current_thread())))
        assert sorted(i for i, _, _ in seen) == [0, 1, 2]
        assert all(thread is threading.main_thread() for _, _, thread in seen)
        for i, sol, _ in seen:
            assert sol is many[i] or np.array_equal(sol.u, many[i].u)
            assert many[i].iterations == in_turn[i].iterations and many[i].result == in_turn[i].result
            for a, b in ((many[i].u, in_turn[i].u), (many[i].x, in_turn[i].x), (many[i].K, in_turn[i].K)):
                np.testing.assert_array_equal(a, b)


def test_an_error_in_one_threaded_solve_stops_the_others(monkeypatch):
    """A solve that raises in a worker thread ends the batch with its error, and the other running
    solves stop at their chunk's end instead of running on unseen in the background."""
    import threading
    import time as clock
    from ergodic_sddp.solver import driver
    probs = [small_problem(es.unicycle(s)) for s in (0.2, 0.4)]
    calls, real = [], loop.advance

    def advance(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("a broken solve")
        clock.sleep(0.05)  # slow chunks: the other solve is surely still running when this one fails
        return real(*args, **kwargs)

    monkeypatch.setattr(driver, "cpu_cores", lambda: 2)
    monkeypatch.setattr(loop, "advance", advance)
    monkeypatch.setattr(chunks, "CHUNK_SECONDS", 0.0)
    with pytest.raises(RuntimeError, match="a broken solve"):
        es.solve_many(probs, [paper_guess(60)] * 2, max_iterations=500, strategy="threads")
    for thread in [t for t in threading.enumerate() if t.name.startswith("ergodic-sddp-solve")]:
        thread.join(timeout=60.0)
    assert len(calls) < 10, len(calls)  # the other solve stopped after a chunk or two, not 500


def test_solve_many_refuses_different_shapes():
    a = small_problem(es.unicycle(0.3))
    b = small_problem(es.unicycle(0.3), horizon=50)
    with pytest.raises(ValueError, match="problems\\[1\\]"):
        es.solve_many([a, b], [paper_guess(60), paper_guess(50)])


def test_no_iteration_of_the_coarse_problem_is_wasted():
    """The coarse paper problem (N = 100, dt = 0.1, K = 4) from the study's guess: the old solver
    rejected 45 % of its iterations (regularizing Q_uu only, the value Hessian ran away behind it).
    With the value Hessian regularized and failed passes retried inside the iteration, no iteration
    is rejected, and both answers pass the independent certificate."""
    prob = paper_problem(0.5, 100, 0.1, 4)
    for method, cap in (("ddp", 60), ("sddp", 80)):
        sol = es.solve(prob, paper_guess(100), method, max_iterations=cap)
        assert sol.converged, (method, sol.status)
        assert all(r.accepted for r in sol.history), method
        assert es.stationarity(prob, sol, method).certified, method


def test_on_solved_must_be_a_function():
    probs = [small_problem(es.unicycle(s)) for s in (0.2, 0.4)]
    with pytest.raises(TypeError, match="on_solved: expected a function"):
        es.solve_many(probs, [paper_guess(60)] * 2, on_solved=3)


def test_a_wrong_guess_in_a_batch_is_named_by_its_index():
    probs = [small_problem(es.unicycle(s)) for s in (0.2, 0.4, 0.6)]
    guesses = [paper_guess(60), paper_guess(60), paper_guess(60)[:-1]]
    with pytest.raises(ValueError, match=r"^u_inits\[2\]: expected shape \(horizon=60, p\), got \(59, 2\)"):
        es.solve_many(probs, guesses)
