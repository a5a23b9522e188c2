"""Line-search candidates as one batch (linesearch.py) against one-by-one evaluation."""
import functools

import jax
import jax.numpy as jnp
import numpy as np

import ergodic_sddp as es
from ergodic_sddp.solver import backward, linesearch
from helpers import paper_guess, paper_problem


one_step = jax.jit(linesearch.trial_rollout, static_argnames=("noise_fn",))
batched = jax.jit(linesearch.trial_rollouts, static_argnames=("noise_fn",))
noise_columns = jax.jit(lambda prob, xs, us: jax.vmap(prob.noise_columns)(xs, us))


@functools.lru_cache(maxsize=1)
def _setup():
    prob = paper_problem(sigma=0.5, horizon=60, dt=0.05, K=4)
    u = paper_guess(60) + 0.2
    xs, cost = es.rollout(prob, u)
    xs, us = jnp.asarray(xs), jnp.asarray(u)
    # first-order: its Q_uu is positive definite at this far-from-optimal nominal (the exact one is not)
    bw = jax.jit(backward.structured_backward, static_argnames=("second_order",))(prob, xs, us, 1e-4, 1.0, False)
    return prob, xs, us, cost, bw, backward.noise_rows(prob, True, 1.0)


def test_batched_candidates_equal_sequential_rollouts():
    prob, xs, us, cost0, bw, noise_fn = _setup()
    alphas = jnp.array([1.0, 0.25, 0.0])
    batch = batched(prob, xs, us, bw.k, bw.K, bw.noise_hessian, alphas, noise_fn)
    assert batch.xs.shape == (3, 61, prob.state_dim)
    for a, alpha in enumerate(alphas):
        one = one_step(prob, xs, us, bw.k, bw.K, bw.noise_hessian, alpha, noise_fn)
        np.testing.assert_allclose(batch.xs[a], one.xs, rtol=1e-12, atol=1e-12)
        assert abs(float(batch.merit[a]) - float(one.merit)) < 1e-10 * (1 + abs(float(one.merit)))
        # independent truth: the open-loop rollout of the inputs the closed loop applied
        x_open, c_open = es.rollout(prob, np.asarray(batch.us[a]))
        np.testing.assert_allclose(batch.xs[a], x_open, rtol=1e-11, atol=1e-11)
        assert abs(float(batch.cost[a]) - c_open) < 1e-10 * (1 + abs(c_open))
        # the merit adds 1/2 F^T V' F on the sensor rows, here summed with numpy
        F = np.asarray(noise_columns(prob, batch.xs[a][:-1], batch.us[a]))[:, :4]
        T = 0.5 * np.einsum("kai,kab,kbi->", F, np.asarray(bw.noise_hessian), F)
        assert abs(float(batch.merit[a]) - (c_open + T)) < 1e-10 * (1 + abs(c_open + T))
    # a zero step with the gains follows the nominal exactly (the nominal is a rollout of us)
    np.testing.assert_allclose(batch.xs[-1], xs, atol=1e-12)
    assert abs(float(batch.cost[-1]) - cost0) < 1e-12 * (1 + abs(cost0))


def test_first_accepted_is_the_sequential_backtrack():
    prob, xs, us, _, bw, noise_fn = _setup()
    alphas = 0.5 ** jnp.arange(8.0)
    trials = batched(prob, xs, us, bw.k, bw.K, bw.noise_hessian, alphas, noise_fn)
    merit0 = float(one_step(prob, xs, us, bw.k, bw.K, bw.noise_hessian, 0.0, noise_fn).merit)
    assert float(bw.descent) < 0
    merits = [float(one_step(prob, xs, us, bw.k, bw.K, bw.noise_hessian, a, noise_fn).merit) for a in alphas]
    for armijo, curv in ((1e-4, 0.0), (0.5, 0.0), (0.9, 0.0), (0.999, 0.0), (0.5, float(bw.curvature))):
        sequential = None
        for j, alpha in enumerate(np.asarray(alphas)):    # Algorithm 1 one candidate after the other
            predicted = alpha * float(bw.descent) + alpha**2 * curv
            if np.isfinite(merits[j]) and merits[j] <= merit0 + armijo * predicted:
                sequential = j
                break
        index, found = linesearch.first_accepted(trials, alphas, merit0, bw.descent, armijo, curv)
        assert bool(found) == (sequential is not None)
        if sequential is not None:
            assert int(index) == sequential
    # a test nothing passes says so
    _, found = linesearch.first_accepted(trials, alphas, merit0 - 1e6, bw.descent, 1e-4)
    assert not bool(found)


def test_an_absurd_promise_counts_as_a_failed_pass():
    """A pass whose model promises a decrease of 1e20 on a merit of 1 cannot pass even the shortest
    trial step: its value recursion ran away, so it counts as failed (and is retried with a larger mu)."""
    import jax.numpy as jnp
    from ergodic_sddp.solver.direction import Direction
    from ergodic_sddp.solver.loop import _credible
    z = jnp.zeros((3, 1))
    make = lambda descent, ok=True: Direction(k=z, K=jnp.zeros((3, 1, 2)), gradient=z, descent=jnp.asarray(descent),
                                              curvature=jnp.asarray(1.0), noise_hessian=jnp.zeros((3, 2, 2)),
                                              ok=jnp.asarray(ok))
    merit = jnp.asarray(1.0)
    usable = lambda d: bool(_credible(d, merit).ok)
    assert usable(make(-1.0)) and usable(make(-1e11))
    assert not usable(make(-1e20)) and not usable(make(jnp.nan)) and not usable(make(-1.0, ok=False))
