"""Control limits inside the solver: the box-constrained QP and the bounded solves."""
import itertools

import numpy as np
import jax.numpy as jnp
import pytest
from hypothesis import given, settings, strategies as st

import ergodic_sddp as es
from ergodic_sddp.backward import box_qp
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


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10**6), p=st.integers(1, 3))
def test_box_qp_matches_enumeration(seed, p):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((p, p))
    H = A @ A.T + 0.1 * np.eye(p)
    g = 3 * rng.standard_normal(p)
    lo = -rng.uniform(0.1, 2.0, p)
    hi = rng.uniform(0.1, 2.0, p)
    x, free = box_qp(jnp.asarray(H), jnp.asarray(g), jnp.asarray(lo), jnp.asarray(hi), jnp.zeros(p))
    ref = brute_force_box_qp(H, g, lo, hi)
    f = lambda v: 0.5 * v @ H @ v + g @ v
    assert f(np.asarray(x)) <= f(ref) + 1e-9 * (1 + abs(f(ref)))
    np.testing.assert_allclose(x, ref, atol=1e-6)


@pytest.mark.parametrize("seed,p", [(79543, 3), (2871, 2), (2966, 3)])
def test_box_qp_does_not_stall_when_a_newton_step_crosses_a_near_limit(seed, p):
    """Cases where the old projected Newton stalled away from the optimum (the projection of a
    Newton step over a nearby limit did not descend): found by the random test above."""
    test_box_qp_matches_enumeration.hypothesis.inner_test(seed=seed, p=p)


def small_problem(bounds=None, sigma=0.3):
    prob = paper_problem(sigma=sigma, horizon=200, dt=0.05, K=4)
    return es.ErgodicProblem(prob.system, prob.basis, prob.density, explored=(0, 1), q=prob.q, qf=prob.qf, R=prob.R,
                             x0=prob.x0, dt=prob.dt, horizon=prob.horizon, boundary=prob.boundary,
                             control_bounds=bounds)


@pytest.fixture(scope="module")
def unconstrained():
    return es.solve(small_problem(), paper_guess(200), max_iterations=200)


def test_bounds_hold_and_bind(unconstrained):
    umax = np.abs(unconstrained.u).max(axis=0)
    limit = 0.5 * umax
    prob = small_problem((-limit, limit))
    sol = es.solve(prob, paper_guess(200), max_iterations=200)
    assert np.all(sol.u <= limit + 1e-12) and np.all(sol.u >= -limit - 1e-12)
    assert np.any(np.isclose(np.abs(sol.u), limit, rtol=0, atol=1e-9))   # the limits are active
    assert sol.expected_cost > unconstrained.expected_cost                # and cost something
    at_limit = np.isclose(np.abs(sol.u), limit, atol=1e-9)
    assert np.all(sol.K[at_limit] == 0.0)   # no feedback on a saturated input
    mc = es.simulate(prob, sol, 20, seed=0)
    assert np.all(np.abs(mc.controls) <= limit + 1e-12)


def test_loose_bounds_recover_the_unconstrained_solution(unconstrained):
    loose = 10 * np.abs(unconstrained.u).max(axis=0)
    sol = es.solve(small_problem((-loose, loose)), paper_guess(200), max_iterations=200)
    np.testing.assert_allclose(sol.u, unconstrained.u, atol=1e-9)
    np.testing.assert_allclose(sol.K, unconstrained.K, atol=1e-9)
    assert sol.expected_cost == pytest.approx(unconstrained.expected_cost, rel=1e-12)


def test_bad_bounds():
    with pytest.raises(ValueError, match="control_bounds"):
        small_problem(([1.0, 1.0], [0.0, 2.0]))
    with pytest.raises(ValueError, match="control_bounds"):
        small_problem(([0.0], [1.0]))
