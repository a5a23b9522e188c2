"""Receding-horizon replanning (es.receding_horizon): the plan kept without noise, the rollouts of
simulate under the same noise, warm starts from the policy's closed loop, one compilation, padding that changes nothing."""
import jax.numpy as jnp
import numpy as np
import pytest

import ergodic_sddp as es
from helpers import ergodic_cost_eq21, paper_guess, paper_problem

def small_paper(sigma):
    # dt = 0.05: at dt = 0.1 the exact expansion needs over 500 iterations here (docs/decisions.md)
    return paper_problem(sigma=sigma, horizon=120, dt=0.05, K=4)


def test_receding_horizon_without_noise_keeps_the_plan():
    prob = small_paper(0.0)
    sol = es.solve(prob, paper_guess(120), tolerance=1e-10, max_iterations=400)
    rh, info = es.receding_horizon(prob, sol, replan_every=40, n_rollouts=2, seed=0)
    assert info["replans"] == 4
    np.testing.assert_allclose(rh.ergodic_cost, ergodic_cost_eq21(prob, sol.x), rtol=1e-4)
    np.testing.assert_allclose(rh.states[0], sol.x[:, :4], atol=1e-3)


def test_receding_horizon_under_noise_matches_simulate_noise():
    prob = small_paper(0.3)
    sol = es.solve(prob, paper_guess(120), max_iterations=200)
    rh, info = es.receding_horizon(prob, sol, replan_every=60, n_rollouts=6, seed=3)
    ol = es.simulate(prob, sol, 6, seed=3)
    assert rh.states.shape == ol.states.shape
    # same noise: before the first re-plan the two runs are the same rollouts
    np.testing.assert_allclose(rh.states[:, :61], ol.states[:, :61], atol=1e-9)
    assert info["replans"] == 6 and np.all(np.isfinite(rh.ergodic_cost[~rh.diverged]))
    with pytest.raises(ValueError, match="replan_every"):
        es.receding_horizon(prob, sol, replan_every=120, n_rollouts=1)


def test_a_replan_starts_from_the_policys_noise_free_closed_loop(monkeypatch):
    """The warm start of a re-plan is what the policy in force would do from the measured state
    without noise: u_k = u_plan_k + K_k (x_k - x_plan_k) with the acting gains, x_{k+1} the mean
    step. (The plan's own inputs, shifted, drift away open loop from a measured state that is off
    the plan; 30 iterations did not recover them on examples/receding_unicycle.toml: median
    ergodic cost 332 against 22.3 for the fixed gains.) Checked against a step-by-step loop."""
    from ergodic_sddp.simulation import receding
    prob = small_paper(0.3)
    sol = es.solve(prob, paper_guess(120), max_iterations=100)
    seen, real = [], receding.solve_many
    monkeypatch.setattr(receding, "solve_many", lambda ps, us, **kw: seen.append((ps, us)) or real(ps, us, **kw))
    es.receding_horizon(prob, sol, replan_every=80, n_rollouts=2, seed=0, max_iterations=1)
    (problems, guesses), = seen
    nx, K = prob.sensor_dim, np.asarray(sol.K).copy()
    K[:, :, nx:] = 0.0  # the rollouts act on the sensor states only (the default feedback)
    for p, guess in zip(problems, guesses):
        x = np.asarray(p.initial_state)
        assert np.abs(x[:nx] - sol.x[80, :nx]).max() > 1e-2  # the noise moved it off the plan
        for j, k in enumerate(range(80, 120)):
            u = sol.u[k] + K[k] @ (x - sol.x[k])
            np.testing.assert_allclose(guess[j], u, rtol=1e-9, atol=1e-12)
            x = np.asarray(p.step_mean(jnp.asarray(x), jnp.asarray(u)))


def test_receding_replans_share_one_compilation():
    from ergodic_sddp.solver import loop
    prob = small_paper(0.3)
    sol = es.solve(prob, paper_guess(120), max_iterations=100)
    es.receding_horizon(prob, sol, replan_every=40, n_rollouts=2, seed=0, max_iterations=5)
    before = loop.advance_many._cache_size()
    # re-plans over 90, 60 and 30 remaining steps, another batch size would not matter either
    rh, info = es.receding_horizon(prob, sol, replan_every=30, n_rollouts=2, seed=1, max_iterations=5)
    assert info["replans"] == 6 and loop.advance_many._cache_size() == before


@pytest.mark.parametrize("method", ["sddp", "ddp"])
def test_a_padded_replan_is_the_short_problem(method):
    """A re-plan over the first 70 of 120 steps (the rest padding) gives the backward pass and the
    trial rollout of the 70-step problem from the same state: the padding steps change nothing
    (k = 0, K = 0 there), whichever way the compiled pass handles them. The pass is the Gauss–Newton
    one: from this iterate the exact expansion's value Hessian runs away (descent ~1e40, trial merits
    ~1e76), numbers whose last digits follow the compiler's rounding, not the padding."""
    import dataclasses
    from ergodic_sddp.solver import direction, linesearch
    prob = small_paper(0.3)
    sol = es.solve(prob, paper_guess(120), max_iterations=3)
    state, remaining, noise = jnp.asarray(sol.x[50]), 70, 1.0 if method == "sddp" else 0.0
    padded = prob.restarted(state, remaining)
    short = dataclasses.replace(prob, x0=state[:4], z0=state[4:], horizon=remaining)
    us = jnp.asarray(sol.u[50:])
    us_padded = jnp.concatenate([us, jnp.repeat(us[-1:], 50, 0)])
    xs_short, _ = es.rollout(short, us)
    xs_padded, _ = es.rollout(padded, us_padded)
    np.testing.assert_array_equal(xs_padded[remaining:], np.repeat(xs_short[-1:], 51, 0))
    shape = direction.PassShape(structured=True, second_order=False, noisy=method == "sddp")
    run = lambda p, x, u: direction.direction(p, jnp.asarray(x), u, 1e-3, noise, shape)
    d_short, d_padded = run(short, xs_short, us), run(padded, xs_padded, us_padded)
    for a, b in ((d_short.k, d_padded.k[:remaining]), (d_short.K, d_padded.K[:remaining]),
                 (d_short.noise_hessian, d_padded.noise_hessian[:remaining])):
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12)
    assert np.all(np.asarray(d_padded.k[remaining:]) == 0) and np.all(np.asarray(d_padded.K[remaining:]) == 0)
    np.testing.assert_allclose(d_padded.descent, d_short.descent, rtol=1e-9)
    noise_fn = direction.noise_rows(short, True, noise)
    trial = lambda p, x, u, d: linesearch.trial_rollout(p, jnp.asarray(x), u, d.k, d.K, d.noise_hessian, 0.5, noise_fn)
    t_short, t_padded = trial(short, xs_short, us, d_short), trial(padded, xs_padded, us_padded, d_padded)
    np.testing.assert_allclose(t_padded.merit, t_short.merit, rtol=1e-12)
    np.testing.assert_allclose(t_padded.xs[:remaining + 1], t_short.xs, rtol=1e-12, atol=1e-12)

