"""Control limits inside the solver: the box-constrained QP and the bounded solves."""
import itertools

import jax
import numpy as np
import jax.numpy as jnp
import pytest
from hypothesis import given, settings, strategies as st

import ergodic_sddp as es
from ergodic_sddp.solver.backward import box_qp
from helpers import paper_guess, paper_problem


def brute_force_box_qp(H, g, lo, hi):
    """Enumerate the active sets (each input free, at its lower or at its upper bound)."""
    p = len(g)
    best, best_val = None, np.inf
    for pattern in itertools.product((0, 1, 2), repeat=p):
        x = np.zeros(p)
        fixed = [i for i in range(p) if pattern[i]]
        free = [i for i in range(p) if not pattern[i]]
        for i in fixed:
            x[i] = lo[i] if pattern[i] == 1 else hi[i]
        if free:
            rhs = -(g[free] + H[np.ix_(free, fixed)] @ x[fixed]) if fixed else -g[free]
            x[free] = np.linalg.solve(H[np.ix_(free, free)], rhs)
        if np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12):
            val = 0.5 * x @ H @ x + g @ x
            if val < best_val:
                best, best_val = x, val
    return best


BOX_QP = jax.jit(box_qp)  # one compilation per size p; op by op it takes about a second per example


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10**6), p=st.integers(1, 3))
def test_box_qp_matches_enumeration(seed, p):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((p, p))
    H = A @ A.T + 0.1 * np.eye(p)
    g = 3 * rng.standard_normal(p)
    lo = -rng.uniform(0.1, 2.0, p)
    hi = rng.uniform(0.1, 2.0, p)
    x, free = BOX_QP(jnp.asarray(H), jnp.asarray(g), jnp.asarray(lo), jnp.asarray(hi), jnp.zeros(p))
    ref = brute_force_box_qp(H, g, lo, hi)
    f = lambda v: 0.5 * v @ H @ v + g @ v
    assert f(np.asarray(x)) <= f(ref) + 1e-9 * (1 + abs(f(ref)))
    np.testing.assert_allclose(x, ref, atol=1e-6)


@pytest.mark.parametrize("seed,p", [(79543, 3), (2871, 2), (2966, 3)])
def test_box_qp_does_not_stall_when_a_newton_step_crosses_a_near_limit(seed, p):
    """Cases where a plain projected Newton stalls away from the optimum (the projection of a
    Newton step over a nearby limit does not descend): found by the random test above."""
    test_box_qp_matches_enumeration.hypothesis.inner_test(seed=seed, p=p)


def small_problem(bounds=None, sigma=0.3):
    prob = paper_problem(sigma=sigma, horizon=200, dt=0.05, K=4)
    return es.ErgodicProblem(prob.system, prob.basis, prob.density, explored=(0, 1), q=prob.q, qf=prob.qf, R=prob.R,
                             x0=prob.x0, dt=prob.dt, horizon=prob.horizon, boundary=prob.boundary,
                             control_bounds=bounds)


@pytest.fixture(scope="module")
def unconstrained():
    sol = es.solve(small_problem(), paper_guess(200), max_iterations=600)
    assert sol.result == es.Status.CONVERGED, sol.status
    return sol


def test_bounds_hold_and_bind(unconstrained):
    umax = np.abs(unconstrained.u).max(axis=0)
    limit = 0.5 * umax
    prob = small_problem((-limit, limit))
    sol = es.solve(prob, paper_guess(200), max_iterations=600)
    assert np.all(sol.u <= limit + 1e-12) and np.all(sol.u >= -limit - 1e-12)
    assert np.any(np.isclose(np.abs(sol.u), limit, rtol=0, atol=1e-9))   # the limits are active
    assert sol.expected_cost > unconstrained.expected_cost                # and cost something
    at_limit = np.isclose(np.abs(sol.u), limit, atol=1e-9)
    assert np.all(sol.K[at_limit] == 0.0)   # no feedback on a saturated input
    mc = es.simulate(prob, sol, 20, seed=0)
    assert np.all(np.abs(mc.controls) <= limit + 1e-12)


def test_loose_bounds_recover_the_unconstrained_solution(unconstrained):
    """Limits that do not bind leave the solution and its gains as they are. (Started from the
    guess they may bind on the way, since the early Newton steps are long, and a saturated path
    can end elsewhere; started from the solution they never bind.)"""
    loose = 10 * np.abs(unconstrained.u).max(axis=0)
    sol = es.solve(small_problem((-loose, loose)), unconstrained.u, max_iterations=50)
    free = es.solve(small_problem(), unconstrained.u, max_iterations=50)   # the same steps without limits
    assert sol.result == free.result == es.Status.CONVERGED, sol.status
    np.testing.assert_allclose(sol.u, free.u, atol=1e-9 * np.abs(free.u).max())
    np.testing.assert_allclose(sol.K, free.K, atol=1e-9 * np.abs(free.K).max())
    assert sol.expected_cost == pytest.approx(free.expected_cost, rel=1e-10)
    np.testing.assert_allclose(sol.u, unconstrained.u, atol=1e-4 * np.abs(unconstrained.u).max())


def test_bad_bounds():
    with pytest.raises(ValueError, match="control_bounds"):
        small_problem(([1.0, 1.0], [0.0, 2.0]))
    with pytest.raises(ValueError, match="control_bounds"):
        small_problem(([0.0], [1.0]))


@pytest.fixture(scope="module")
def binding(unconstrained):
    """Limits at half the unconstrained solution's largest inputs: they bind over long stretches."""
    limit = 0.5 * np.abs(unconstrained.u).max(axis=0)
    return small_problem((-limit, limit)), limit


def limits_example(dt=0.05):
    """examples/limits_unicycle.toml at a coarser step (N = 200): the same limits bind."""
    from pathlib import Path
    from ergodic_sddp.io.problem_file import load
    p = load(Path(__file__).resolve().parents[1] / "examples" / "limits_unicycle.toml").problem
    N = int(round(p.duration / dt))
    return es.ErgodicProblem(p.system, p.basis, p.density, explored=p.explored, q=p.q, qf=p.qf, R=p.R, x0=p.x0,
                             dt=dt, horizon=N, boundary=p.boundary, control_bounds=p.control_bounds)


def test_sddp_with_binding_limits_converges():
    """With the clamped-gain value Hessian in its noise terms, S-DDP's merit moved with the active
    set and this solve ran to max_iterations (600) without converging; with the free-gain one it
    converges (97 iterations when written)."""
    from ergodic_sddp.solver.direction import PassShape, direction
    prob = limits_example()
    lo, hi = (np.asarray(b) for b in prob.control_bounds)
    sol = es.solve(prob, np.tile([0.05, 0.1], (prob.horizon, 1)), max_iterations=600)
    assert sol.result == es.Status.CONVERGED, sol.status
    gradient = jax.jit(lambda p, x, u: direction(p, x, u, 0.0, 1.0, PassShape(True, True, True)).gradient_norm)
    g = gradient(prob, jnp.asarray(sol.x), jnp.asarray(sol.u))
    assert float(g) <= 1e-6 * (1 + sol.expected_cost)   # projected on the limits, recomputed
    assert es.stationarity(prob, sol, "sddp").certified  # and by the independent certificate
    assert np.all(sol.u >= lo - 1e-12) and np.all(sol.u <= hi + 1e-12)
    at_limit = np.isclose(sol.u, lo, rtol=0, atol=1e-9) | np.isclose(sol.u, hi, rtol=0, atol=1e-9)
    assert at_limit.sum() >= 20 and np.all(sol.K[at_limit] == 0.0)


def test_free_noise_hessian_is_the_unconstrained_value_hessian(binding):
    """In the first-order expansion its recursion never reads the value gradient, so at any nominal
    it must equal the value Hessian of the same problem without limits (an independent pass), in
    both implementations. (The second-order terms weight the dynamics' curvature by V_x, which
    the clamped steps change; and far from a minimum their exact Q_uu is not positive definite.)"""
    from ergodic_sddp.solver.backward import dense_backward, structured_backward
    prob, limit = binding
    free = small_problem()
    rng = np.random.default_rng(3)
    us = jnp.asarray(np.clip(paper_guess(200) + 0.3 * rng.standard_normal((200, 2)), -limit, limit))
    xs, _ = es.rollout(free, us)
    xs = jnp.asarray(xs)
    ref = jax.jit(lambda p, x, u: structured_backward(p, x, u, 0.0, 1.0, False).noise_hessian)(free, xs, us)
    scale = np.max(np.abs(ref))
    for backward in (structured_backward, dense_backward):
        run = jax.jit(backward, static_argnums=(5, 6))
        clamped = run(prob, xs, us, 0.0, 1.0, False, False)
        got = run(prob, xs, us, 0.0, 1.0, False, True)
        nh = np.asarray(got.noise_hessian)
        if backward is dense_backward:
            nh = nh[:, :4, :4]
        assert np.max(np.abs(nh - np.asarray(ref))) <= 1e-10 * scale
        assert np.any(np.all(np.asarray(got.K) == 0.0, axis=2))   # the box QP still clamps rows here
        assert np.max(np.abs(np.asarray(clamped.noise_hessian)[:, :4, :4] - np.asarray(ref))) > 1e-3 * scale
