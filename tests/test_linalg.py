"""Definiteness from the Cholesky factorisation (solver/linalg.py, backward._gains): the backward
pass takes Q_uu + mu's positive definiteness from whether its Cholesky factorisation exists, with
no eigendecomposition (issue 35). Checked against numpy's eigvalsh on random positive definite and
indefinite matrices of the sizes of the unrolled factorisation (p <= linalg.SMALL) and of LAPACK's."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ergodic_sddp.solver import backward, linalg

SIZES = (1, 2, 3, linalg.SMALL, linalg.SMALL + 2)


def _matrices(p, rng, count=40):
    """Symmetric (p, p) matrices with eigenvalues drawn well away from 0, half of them with a
    negative one (so that rounding cannot decide the answer), and their smallest eigenvalue."""
    out = []
    for i in range(count):
        Q, _ = np.linalg.qr(rng.normal(size=(p, p)))
        w = rng.uniform(0.1, 10.0, p) * 10.0 ** rng.uniform(-3, 3)
        if i % 2:
            w[rng.integers(p)] *= -1.0
        M = (Q * w) @ Q.T
        out.append((0.5 * (M + M.T), np.linalg.eigvalsh(M).min()))
    return out


@pytest.mark.parametrize("p", SIZES)
def test_cholesky_says_positive_definite_exactly_where_eigvalsh_does(p):
    rng = np.random.default_rng(p)
    solve = jax.jit(linalg.cholesky_solve)
    seen = set()
    for M, smallest in _matrices(p, rng):
        rhs = rng.normal(size=(p, 3))
        X, ok = solve(jnp.asarray(M), jnp.asarray(rhs))
        assert bool(ok) == (smallest > 0), (M, smallest)
        seen.add(bool(ok))
        assert np.all(np.isfinite(np.asarray(X)))  # garbage where not PD, but finite
        if smallest > 0:
            np.testing.assert_allclose(M @ np.asarray(X), rhs, rtol=1e-8, atol=1e-8 * np.abs(M).max())
    assert seen == {True, False}  # both kinds were drawn


@pytest.mark.parametrize("p", (2, linalg.SMALL + 2))
def test_the_gains_are_refused_where_the_regularized_q_uu_is_indefinite(p):
    """_gains reads definiteness from the factorisation: pd False where eigvalsh has a negative
    eigenvalue; where positive definite, k = -Q_uu^-1 Q_u and K = -Q_uu^-1 Q_ux."""
    rng = np.random.default_rng(10 + p)
    gains = jax.jit(backward._gains)
    for M, smallest in _matrices(p, rng, count=12):
        Qu, Qux = rng.normal(size=p), rng.normal(size=(p, 4))
        k, K, pd = gains(jnp.asarray(M), jnp.asarray(Qu), jnp.asarray(Qux))
        assert bool(pd) == (smallest > 0)
        if smallest > 0:
            np.testing.assert_allclose(np.asarray(k), -np.linalg.solve(M, Qu), rtol=1e-7, atol=1e-10)
            np.testing.assert_allclose(np.asarray(K), -np.linalg.solve(M, Qux), rtol=1e-7, atol=1e-10)


def test_no_eigendecomposition_is_traced_in_a_backward_pass():
    """Issue 35: the pass had an eigh of Q_uu at each step (a branch for the indefinite case); the
    regularized pass retries with a larger mu instead, so no eigendecomposition is left in it."""
    from benchmarks.peers import unicycle

    problem = unicycle(horizon=5)
    xs, us = jnp.zeros((6, 3)), jnp.zeros((5, 2))
    for second_order in (False, True):
        text = str(jax.make_jaxpr(lambda mu: backward.dense_backward(problem, xs, us, mu, 0.0, second_order))(1.0))
        assert "eigh" not in text and ("cholesky" in text or "sqrt" in text)


def test_a_small_states_dense_pass_has_no_library_product():
    """On the CPU each library product (dot_general) is a kernel of its own, where the broadcast
    products fuse with the work around them; the regularization's B^T B and B^T A were written
    with ``@`` (35 kernels per step of the unicycle's pass, 32 without them; issue 35)."""
    from benchmarks.peers import unicycle

    problem = unicycle(horizon=5)
    xs, us = jnp.zeros((6, 3)), jnp.zeros((5, 2))
    for second_order in (False, True):
        text = str(jax.make_jaxpr(lambda mu: backward.dense_backward(problem, xs, us, mu, 0.0, second_order))(1.0))
        assert "while[" in text and "dot_general" not in text, second_order  # (the derivatives have none either)


@pytest.mark.parametrize("bad", (np.inf, -np.inf, np.nan))
@pytest.mark.parametrize("structured", (False, True))
def test_a_value_hessian_that_runs_away_at_any_step_makes_the_pass_unbounded(structured, bad):
    """``bounded`` is read from the pass's last carry (issue 35: the check of every step's V cost four
    kernels a step): a non-finite entry that enters the value Hessian through l_xx, whatever its
    sign, at the first step (the pass's last: no Q_uu reads it, only ``bounded`` can tell) or
    midway (it must still be in the last carry)."""
    problem, xs, us, run, taylor = _small_paper_pass(structured)
    assert bool(run(problem, xs, us, 0.0, 1.0, taylor=taylor).bounded)
    lx, lu, lxx, luu, lux = taylor.cost
    for step in (0, 3):
        spoiled = taylor._replace(cost=(lx, lu, lxx.at[step, 0, 0].set(bad), luu, lux))
        result = run(problem, xs, us, 0.0, 1.0, taylor=spoiled)
        assert not bool(result.bounded), step
        assert bool(result.pd) or step > 0  # at step 0 the definiteness test cannot see it


def _small_paper_pass(structured):
    """A paper problem of 6 steps along its guess: (problem, xs, us, the pass, its derivatives)."""
    import sys

    sys.path.insert(0, "tests")
    from helpers import paper_guess, paper_problem

    problem = paper_problem(sigma=0.3, horizon=6, dt=0.1, K=2)
    xs, us = jnp.asarray(es_rollout(problem, paper_guess(6))), jnp.asarray(paper_guess(6))
    run, derivatives = ((backward.structured_backward, backward.structured_derivatives) if structured
                        else (backward.dense_backward, backward.dense_derivatives))
    return problem, xs, us, run, derivatives(problem, xs, us, 1.0)


def es_rollout(problem, u):
    import ergodic_sddp as es

    return es.rollout(problem, u)[0]


@pytest.mark.parametrize("structured", (False, True))
def test_a_failing_pass_stops_at_its_first_indefinite_step(structured):
    """A pass that meets an indefinite Q_uu at step 3 runs no step before it: the solver retries a
    failed pass at a larger mu, so the rest of it was wasted work (a retry cost a whole pass;
    issue 35). The steps after it ran as in the pass without the defect, and under vmap
    (``batched``, where the pass scans every step) the pass fails the same way."""
    problem, xs, us, run, taylor = _small_paper_pass(structured)
    lx, lu, lxx, luu, lux = taylor.cost
    spoiled = taylor._replace(cost=(lx, lu, lxx, luu.at[3].set(-1e6 * jnp.eye(2)), lux))
    good = run(problem, xs, us, 0.0, 1.0, taylor=taylor)
    bad = run(problem, xs, us, 0.0, 1.0, taylor=spoiled)
    assert bool(good.pd) and not bool(bad.pd)
    assert np.array_equal(bad.k[4:], good.k[4:]) and np.all(bad.k[4:] != 0)
    assert np.all(bad.k[:3] == 0) and np.all(bad.K[:3] == 0)
    batched = jax.vmap(lambda t: run(problem, xs, us, 0.0, 1.0, taylor=t, batched=True))(
        jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], spoiled))
    assert not bool(batched.pd[0]) and np.allclose(batched.k[0, 4:], good.k[4:], rtol=1e-12, atol=0)
