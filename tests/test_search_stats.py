"""The search's Monte Carlo output decides: intervals against textbook values and hand sums, the best
method named, a warning below 30 trials, the right failure reason, plans converged per method."""
import numpy as np

import ergodic_sddp as es
from ergodic_sddp.target_search import statistics, trials
from ergodic_sddp.solver.results import Status


def test_median_interval_takes_the_binomial_ranks_of_the_tables():
    # 95 % distribution-free intervals of the median: ranks (6, 15) for n = 20, (40, 61) for n = 100
    assert statistics.median_interval(np.arange(1.0, 21.0)[::-1]) == (6.0, 15.0)
    assert statistics.median_interval(np.arange(1.0, 101.0)) == (40.0, 61.0)
    assert statistics.median_interval(np.arange(5.0)) == (-np.inf, np.inf)    # 2 / 2^5 > 5 %: no interval


def test_success_difference_interval_is_agresti_min_by_hand():
    a = np.array([True] * 30 + [False] * 10)
    b = np.array([True] * 20 + [False] * 20)      # 10 trials a only, none b only
    diff, lo, hi = statistics.success_interval(a, b)
    p10, p01, m = 10.5 / 42, 0.5 / 42, 42
    half = 1.959963984540054 * np.sqrt((p10 + p01 - (p10 - p01) ** 2) / m)
    assert diff == 0.25
    np.testing.assert_allclose([lo, hi], [p10 - p01 - half, p10 - p01 + half], rtol=1e-12)


def _mc(n):
    rng = np.random.default_rng(1)
    fast = rng.uniform(10, 30, n)
    times = {"sddp": fast + 8.0, "greedy": fast, "lawnmower": np.where(np.arange(n) % 4 == 0, np.inf, fast + 20)}
    success = {m: np.isfinite(v) for m, v in times.items()}
    failure = {m: np.where(s, 0, 1) for m, s in success.items()}
    status = np.array([Status.CONVERGED] * 29 + [Status.MAX_ITERATIONS])
    plans = {"sddp": {"trial": np.zeros(30, int), "status": status, "iterations": np.full(30, 7)},
             "greedy": {k: np.zeros(0, int) for k in ("trial", "status", "iterations")},
             "lawnmower": {k: np.zeros(0, int) for k in ("trial", "status", "iterations")}}
    return {"times": times, "success": success, "failure": failure, "plans": plans}


def test_the_table_names_the_best_method_with_its_intervals_and_plans_converged():
    mc = _mc(40)
    text = trials.markdown(trials.table(mc, 80.0), "sddp")
    assert "| sddp | 100 % | 0 / 0 |" in text and "97 % of 30" in text          # 29 of 30 plans converged
    assert "| lawnmower | 75 % | 10 / 0 |" in text                                # 10 failures, budget spent
    decision = trials.decision(mc, 80.0)
    assert decision["method"] == "greedy" and set(decision["separated_from"]) == {"sddp", "lawnmower"}
    words = statistics.describe(decision)
    assert "against sddp: sddp - greedy paired median 8.0 s [95 % 8.0, 8.0]" in words and "warning" not in words
    assert "warning: 12 trials (fewer than 30)" in statistics.describe(trials.decision(_mc(12), 80.0))


def test_an_exact_tie_is_called_a_tie():
    """Found by a new user's tryout (issue 34): S-DDP and DDP equal in every trial, and the summary
    said "best: sddp" (the first method in the file's order)."""
    times = {"sddp": np.array([12.0, 20.0, 31.0]), "ddp": np.array([12.0, 20.0, 31.0]),
             "greedy": np.array([15.0, 25.0, 40.0])}
    success = {m: np.ones(3, bool) for m in times}
    words = statistics.describe(statistics.best(times, success, 80.0))
    assert words.splitlines()[0].startswith("best: sddp, ddp, tied (the same median time to localise and success")
    times["ddp"] = times["ddp"] + 0.5
    assert statistics.describe(statistics.best(times, success, 80.0)).splitlines()[0].startswith("best: sddp (")


def test_a_search_that_localises_off_target_says_so_and_one_out_of_time_says_that():
    problem = es.ErgodicProblem(es.models.single_integrator(2, sigma=0.0), es.FourierBasis([6.0, 6.0], 4),
                                es.Uniform([6.0, 6.0]), q=0.0, qf=100.0, R=0.01 * np.eye(2), x0=[0.5, 0.5], dt=0.25,
                                horizon=20, control_bounds=([-1.0, -1.0], [1.0, 1.0]))
    sensor = es.range_detector(range=0.6, p_max=0.9, false_alarm=0.01)
    prior = [es.Gaussian([4.0, 4.0], 0.15 * np.eye(2))]
    settings = dict(method="greedy", replan_every=5, threshold=0.35, grid=(24, 24), eid_grid=(12, 12), seed=1)
    off = es.search(problem, sensor, prior, budget=40, success_radius=1e-3, **settings)
    assert off.localised_step is not None and not off.success
    assert off.failure == "estimate outside the success radius"
    late = es.search(problem, sensor, prior, budget=5, **settings)
    assert late.localised_step is None and late.failure == "budget spent before localising"
