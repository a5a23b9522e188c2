"""Closed-loop Monte Carlo: determinism, common random numbers, divergence, options."""
import numpy as np
import pytest

import ergodic_sddp as es
from ergodic_sddp.simulation.montecarlo import summarize
from helpers import compiled_programs, paper_guess, paper_problem


@pytest.fixture(scope="module")
def solved():
    prob = paper_problem(sigma=0.3, horizon=200, dt=0.05, K=4)
    sol = es.solve(prob, paper_guess(200), max_iterations=600)
    assert sol.converged, sol.status
    return prob, sol


def test_same_seed_same_numbers_and_batch_independence(solved):
    prob, sol = solved
    a = es.simulate(prob, sol, 50, seed=4)
    again = es.simulate(prob, sol, 50, seed=4)
    np.testing.assert_array_equal(a.cost, again.cost)
    np.testing.assert_array_equal(a.states, again.states)
    # another batch size draws the same noise; only the vectorized rounding order changes
    b = es.simulate(prob, sol, 50, seed=4, batch_size=16)
    np.testing.assert_allclose(a.cost, b.cost, rtol=1e-9)
    np.testing.assert_allclose(a.states, b.states, rtol=1e-9, atol=1e-8)
    c = es.simulate(prob, sol, 50, seed=5)
    assert not np.allclose(a.cost, c.cost)
    assert a.states.shape == (50, 201, 4) and a.controls.shape == (50, 200, 2)
    np.testing.assert_allclose(a.cost, a.terms["ergodic_cost"] + a.terms["control"] + a.terms["boundary"])


def test_threads_split_the_rollouts_without_changing_them(solved, monkeypatch):
    """On several cores the rollouts run in one batch per core, side by side: the same rollouts
    (each has its own key), in order, with the progress reported in order, as on one core."""
    from ergodic_sddp.simulation import montecarlo
    prob, sol = solved
    runs = {}
    for cores in (1, 3):
        monkeypatch.setattr(montecarlo, "cpu_cores", lambda cores=cores: cores)
        ticks = []
        runs[cores] = es.simulate(prob, sol, 200, seed=7, progress=lambda d, n: ticks.append(d))
        assert ticks == sorted(ticks) and ticks[-1] == 200 and (len(ticks) == 1) == (cores == 1)
    one, three = runs[1], runs[3]
    np.testing.assert_allclose(three.cost, one.cost, rtol=1e-12)
    np.testing.assert_allclose(three.states, one.states, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(three.diverged, one.diverged)


def test_no_rollout_count_recompiles(solved):
    prob, sol = solved
    es.simulate(prob, sol, 64, seed=0, batch_size=32)
    with compiled_programs() as names:
        odd = es.simulate(prob, sol, 45, seed=0, batch_size=32)    # one full batch and a short one
        more = es.simulate(prob, sol, 1000, seed=0, batch_size=32)
    assert "_batch" not in names, names
    # the padded last batch changes no rollout: the first 45 of 1000 are the same rollouts
    np.testing.assert_allclose(odd.cost, more.cost[:45], rtol=1e-12)
    assert odd.n_rollouts == 45 and odd.states.shape[0] == 45


def test_zero_noise_reproduces_the_nominal(solved):
    prob, sol = solved
    quiet = paper_problem(sigma=0.0, horizon=200, dt=0.05, K=4)
    mc = es.simulate(quiet, sol, 3, seed=0, feedback="full")
    np.testing.assert_allclose(mc.states[0], sol.x[:, :4], atol=1e-10)
    assert mc.cost[0] == pytest.approx(sol.cost, rel=1e-10)
    assert 0 < mc.ergodic_cost[0] < mc.cost[0]


def test_feedback_modes_differ_and_sensor_feedback_helps(solved):
    prob, sol = solved
    none = es.simulate(prob, sol, 200, seed=1, feedback="none")
    states = es.simulate(prob, sol, 200, seed=1, feedback="states")
    assert states.feedback_states == (0, 1, 2, 3) and none.feedback_states == ()
    assert np.median(states.ergodic_cost) < np.median(none.ergodic_cost)


def test_divergence_is_marked_and_never_averaged():
    prob = paper_problem(sigma=3.0, horizon=200, dt=0.05, K=4)
    u = paper_guess(200)
    u[:, 1] = 1.0  # fast: V grows to ~10, noise ~ sigma V^2
    sol = es.solve(prob, u, max_iterations=0)
    mc = es.simulate(prob, sol, 200, seed=0, feedback="none", divergence_bound=1e3)
    assert mc.diverged.any() and not mc.diverged.all()
    assert np.all(np.isinf(mc.cost[mc.diverged])) and np.all(np.isfinite(mc.cost[~mc.diverged]))
    stats = mc.summary()
    assert stats["diverged"] == mc.diverged.sum()
    assert stats["mean"] == pytest.approx(mc.cost[~mc.diverged].mean())
    assert np.all(np.isfinite(mc.states))  # frozen at the last good state


def test_summary_counts_divergence_as_infinite():
    s = summarize([1.0, 2.0, np.inf, np.inf, np.inf])
    assert s["mean"] == 1.5 and s["median"] is None and s["q1"] == 2.0 and s["diverged"] == 3


def test_substeps_and_per_step_noise(solved):
    prob, sol = solved
    fine = es.simulate(prob, sol, 400, seed=2, substeps=4)
    coarse = es.simulate(prob, sol, 400, seed=2)
    per_step = es.simulate(prob, sol, 400, seed=2, noise_reading="per-step")
    assert fine.substeps == 4 and per_step.noise_reading == "per-step"
    # same noise intensity: finer integration changes the statistics only a little
    assert np.median(fine.ergodic_cost) == pytest.approx(np.median(coarse.ergodic_cost), rel=0.3)
    # the per-step reading has effective intensity sigma sqrt(dt): much less spread
    assert summarize(per_step.ergodic_cost)["std"] < summarize(coarse.ergodic_cost)["std"]
    assert per_step.diverged.sum() <= coarse.diverged.sum()


def test_a_repeated_feedback_state_is_refused_everywhere(solved):
    """feedback_states=[1, 1, 1] applied the gain on state 1 three times in the Monte Carlo (and once
    in Policy): one line naming the option instead, in both."""
    prob, sol = solved
    with pytest.raises(ValueError, match="feedback_states: each index once, got 1 more than once"):
        es.simulate(prob, sol, 4, feedback_states=[1, 1, 1])
    with pytest.raises(ValueError, match="feedback_states: each index once"):
        es.Policy(sol, prob, feedback_states=[0, 2, 2])
