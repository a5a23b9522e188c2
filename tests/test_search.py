"""Target search against independent truths: conjugate posterior, finite differences,
closed-form EID, a search that localises, the baselines' geometry, one compiled solver."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import spence

import ergodic_sddp as es
from ergodic_sddp.target_search import baselines, belief, eid, loop


def _position_sensor(std):
    """Always detects and reads the target's position plus N(0, std^2 I): the conjugate case."""
    return es.user_sensor(lambda x, t: jnp.ones(()), lambda x, t: t, std=[std, std])


def test_grid_filter_matches_the_conjugate_gaussian_posterior():
    grid = belief.Grid([10.0, 10.0], (80, 80))
    m0, P0, s = np.array([5.0, 4.5]), np.array([[1.0, 0.3], [0.3, 0.8]]), 0.7
    logb = belief.from_density(grid, [es.Gaussian(m0, P0)])
    z = np.array([1.0, 5.6, 4.1])                      # detected; the reading
    post = belief.update(logb, _position_sensor(s), grid, jnp.asarray(z)[None], jnp.zeros(2))
    mean, cov = belief.mean_and_cov(post, grid)
    P = np.linalg.inv(np.linalg.inv(P0) + np.eye(2) / s**2)
    m = P @ (np.linalg.solve(P0, m0) + z[1:] / s**2)
    np.testing.assert_allclose(mean[0], m, atol=1e-6)
    np.testing.assert_allclose(cov[0], P, atol=1e-6)


def _fd_score(f, theta, h=1e-5):
    return np.array([(f(theta + h * e) - f(theta - h * e)) / (2 * h) for e in np.eye(theta.size)])


def test_detector_fisher_information_equals_the_expected_squared_score():
    sensor = es.range_detector(range=1.2, p_max=0.8, false_alarm=0.05)
    x, theta = jnp.array([1.0, 2.0]), np.array([1.9, 1.4])
    q = float(sensor.probability(x, jnp.asarray(theta)))
    expected = np.zeros((2, 2))
    for d, pd in ((1.0, q), (0.0, 1 - q)):
        g = _fd_score(lambda t: float(sensor.loglik(jnp.array([d]), x, jnp.asarray(t))), theta)
        expected += pd * np.outer(g, g)
    np.testing.assert_allclose(sensor.fisher(x, jnp.asarray(theta)), expected, rtol=1e-6)


def test_bearing_fisher_information_equals_the_expected_squared_score():
    sensor = es.bearing_sensor(range=2.0, std=0.15, p_max=0.9, outlier=0.0)
    x, theta = jnp.array([1.0, 2.0]), np.array([2.2, 3.1])
    q = float(sensor.probability(x, jnp.asarray(theta)))
    h = float(jnp.arctan2(theta[1] - 2.0, theta[0] - 1.0))
    nodes, weights = np.polynomial.hermite_e.hermegauss(12)   # E over N(0, 1), exact for the quadratic log-lik
    weights = weights / weights.sum()
    expected = np.zeros((2, 2))
    g0 = _fd_score(lambda t: float(sensor.loglik(jnp.array([0.0, 0.0]), x, jnp.asarray(t))), theta)
    expected += (1 - q) * np.outer(g0, g0)
    for xi, w in zip(nodes, weights):
        y = h + 0.15 * xi
        g = _fd_score(lambda t: float(sensor.loglik(jnp.array([1.0, y]), x, jnp.asarray(t))), theta)
        expected += q * w * np.outer(g, g)
    np.testing.assert_allclose(sensor.fisher(x, jnp.asarray(theta)), expected, rtol=1e-5)


def test_fisher_eid_of_a_uniform_belief_matches_the_dilogarithm_closed_form():
    # q = p exp(-r^2 / 2R^2): int I dtheta over the plane = 2 pi Li2(p) * identity, Li2 the dilogarithm
    p, R, L = 0.9, 0.5, 20.0
    sensor = es.range_detector(range=R, p_max=p, false_alarm=0.0)
    grid = belief.Grid([L, L], (200, 200))
    probs = jnp.full(grid.points.shape[0], 1.0 / grid.points.shape[0])
    value = eid.fisher_map(sensor, jnp.array([[L / 2, L / 2]]), grid.points, probs)[0]
    li2 = spence(1.0 - p)
    np.testing.assert_allclose(value, (2 * np.pi * li2 / L**2) ** 2, rtol=1e-6)


def test_entropy_eid_of_a_uniform_belief_matches_its_series():
    # I(d; theta) = h(pbar) - mean h(q), pbar = 2 pi R^2 p / |A|, and
    # int h(q) = 2 pi R^2 [p (1 - log p) + p - sum_{n>=2} p^n / (n^2 (n - 1))]
    p, R, L = 0.9, 0.5, 20.0
    sensor = es.range_detector(range=R, p_max=p, false_alarm=0.0)
    grid = belief.Grid([L, L], (200, 200))
    logb = belief.uniform(grid, 1)
    value = eid.entropy_map(sensor, jnp.array([[L / 2, L / 2]]), grid.points, jnp.exp(logb[0]), jnp.eye(2))[0]
    A = L**2
    pbar = 2 * np.pi * R**2 * p / A
    n = np.arange(2, 400)
    integral = 2 * np.pi * R**2 * (p * (1 - np.log(p)) + p - np.sum(p**n / (n**2 * (n - 1))))
    h = lambda v: -v * np.log(v) - (1 - v) * np.log1p(-v)
    np.testing.assert_allclose(value, h(pbar) - integral / A, rtol=1e-6)


def _problem(sigma=0.05, x0=(1.0, 1.0)):
    return es.ErgodicProblem(es.models.single_integrator(2, sigma=sigma), es.FourierBasis([6.0, 6.0], 4),
                             es.Uniform([6.0, 6.0]), q=0.0, qf=100.0, R=0.01 * np.eye(2), x0=list(x0), dt=0.25,
                             horizon=20, control_bounds=([-1.0, -1.0], [1.0, 1.0]))


SEARCH = dict(replan_every=5, budget=160, threshold=0.3, grid=(24, 24), eid_grid=(12, 12), max_iterations=20)


def test_search_localises_one_target_from_a_known_start_with_one_compiled_solver():
    sensor = es.range_detector(range=0.8, p_max=0.9, false_alarm=0.01)
    first = es.search(_problem(), sensor, [[4.0, 4.5]], seed=3, **SEARCH)
    assert first.success and first.localised_step is not None
    assert first.error[first.localised_step, 0] < 0.6
    assert first.entropy[-1, 0] < first.entropy[0, 0] - 2.0
    compiles = []
    listener = lambda event, duration, **kw: compiles.append(event) if "backend_compile" in event else None
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:   # other targets, other noise, new EIDs every round: the same compiled programs
        again = es.search(_problem(), sensor, [[2.0, 4.8]], seed=4, **SEARCH)
    finally:
        jax.monitoring.clear_event_listeners()
    assert again.solves > 1 and compiles == []


def test_lawnmower_sweeps_lanes_that_cover_the_domain_at_the_speed_limit():
    problem = _problem(sigma=0.0, x0=(0.5, 0.5))
    sensor = es.range_detector(range=0.5, p_max=0.9, false_alarm=0.0)
    lane = 1.0   # a target out of the sensor's reach: never detected, so the sweep never stops to localise
    r = es.search(problem, sensor, [[30.0, 30.0]], method="lawnmower", lane=lane, **{**SEARCH, "threshold": 1e-3})
    xy = r.path
    assert np.all(np.abs(np.diff(xy, axis=0)) <= 1.0 * problem.dt + 1e-9)         # the speed box
    assert np.all((xy >= 0) & (xy <= 6.0))
    gx = np.stack(np.meshgrid(np.linspace(0, 6, 31), np.linspace(0, 6, 31)), -1).reshape(-1, 2)
    near = np.min(np.linalg.norm(gx[:, None] - xy[None], axis=-1), axis=1)
    assert near.max() <= lane / 2 * np.sqrt(2) + 1e-6                               # every point within reach
    ys = np.unique(np.round(xy[np.abs(np.diff(xy[:, 0], prepend=xy[0, 0])) > 0.2, 1], 6))
    assert set(np.round((np.arange(6) + 0.5) * 1.0, 6)) <= set(ys)                  # the lanes, 1 apart


def test_greedy_climbs_to_the_information_around_a_confident_prior():
    problem = _problem(sigma=0.0, x0=(0.5, 0.5))
    sensor = es.range_detector(range=0.6, p_max=0.9, false_alarm=0.01)
    prior = [es.Gaussian([4.0, 4.0], 0.15 * np.eye(2))]
    r = es.search(problem, sensor, prior, method="greedy", seed=1, **{**SEARCH, "budget": 40, "threshold": 1e-3})
    d = np.linalg.norm(r.path - np.array([4.0, 4.0]), axis=1)
    assert d[0] > 4.5 and d[-1] < 1.5                    # it went to the information
    speeds = np.abs(np.diff(r.path[:10], axis=0)).max(axis=1) / problem.dt
    np.testing.assert_allclose(speeds, 1.0, atol=1e-9)   # at the speed limit, on the steeper axis


def test_search_refuses_a_replanning_period_longer_than_the_horizon():
    with pytest.raises(ValueError, match="replan_every"):
        es.search(_problem(), es.range_detector(), [[3.0, 3.0]], **{**SEARCH, "replan_every": 21})


def test_search_names_a_problem_that_is_not_an_ergodic_problem():
    """Its docstring says TypeError naming problem; it was an AttributeError ('int' object has no
    attribute 'horizon') from the default budget, computed before the problem was checked."""
    with pytest.raises(TypeError, match="^problem: expected an ergodic_sddp.ErgodicProblem"):
        es.search(1, es.range_detector(), [[3.0, 3.0]], replan_every=5)


def test_lawnmower_localises_what_it_finds_then_resumes_its_sweep():
    """Target 0 lies half a lane off the first lane: the sweep detects it in passing, localises it
    (a plain sweep on the same noise localised it only on its way back, at step 181) and goes on
    to find target 1 near the far side."""
    problem = _problem(sigma=0.0, x0=(0.5, 0.5))
    sensor = es.range_detector(range=0.5, p_max=0.9, false_alarm=0.01)
    r = es.search(problem, sensor, [[3.0, 1.0], [2.0, 5.0]], method="lawnmower", lane=1.0, seed=1,
                  **{**SEARCH, "budget": 200})
    first_detection = int(np.argmax(r.measurements[:, 0, 0] > 0.5))
    found_0 = int(np.argmax(r.spread[:, 0] < SEARCH["threshold"]))
    assert first_detection < 15 and found_0 - first_detection < 30 and r.localising_rounds > 0
    assert r.success and np.max(r.path[found_0:, 1]) > 4.5       # the sweep went on to the far lanes


def test_finds_localise_from_a_detection_until_localised_or_a_round_without_one():
    finds = baselines.Finds(2, patience=1)
    no, yes = [False, False], [True, False]
    assert list(finds.update(no, no)) == [False, False]           # nothing seen: sweep
    assert list(finds.update(yes, no)) == [True, False]           # target 0 detected: localise it
    assert list(finds.update(no, no)) == [True, False]            # one round without: keep trying
    assert list(finds.update(no, no)) == [False, False]           # a second: resume the sweep
    assert list(finds.update(yes, no)) == [True, False]
    assert list(finds.update(yes, yes)) == [False, False]         # localised: done with it


def test_a_search_reports_every_round_and_its_plan():
    """Found by trying it (issue 34): a search printed nothing for minutes. ``run``'s progress is
    called once per round, with the round's plan (its first includes compiling); the command's
    line names the round, the time spent of the budget and the plan."""
    from ergodic_sddp.apps.search_run import _round_line
    sensor = es.range_detector(range=0.8, p_max=0.9, false_alarm=0.01)
    searcher = loop.Searcher(_problem(), sensor, loop.SearchSettings(**{**SEARCH, "budget": 15}))
    rounds = []
    r = loop.run(searcher, "sddp", [[4.0, 4.5]], seed=3, progress=rounds.append)
    assert [p["round"] for p in rounds] == [1, 2, 3] == list(range(1, r.solves + 1))
    assert [p["step"] for p in rounds] == [5, 10, 15] and all(p["budget"] == 15 for p in rounds)
    assert [p["iterations"] for p in rounds] == list(r.plan_iterations)
    lines, first = [], {}
    report = _round_line(lines.append, 0.25, first)
    for p in rounds:
        report(p)
    # the first plan, then (found by a new user's tryout: 96 lines, the lawnmower 31 of them, one per
    # round) a line at most every ROUND_LINE_SECONDS: these three rounds take less
    assert lines == [f"  sddp at 1.2 of 3.8 s: plan 1, {rounds[0]['iterations']} iterations, "
                     f"{'converged' if rounds[0]['converged'] else 'not converged'}, {rounds[0]['seconds']:.1f} s "
                     "(compiling included)"] and first == {"seconds": rounds[0]["seconds"]}
    lawn = []
    loop.run(searcher, "lawnmower", [[4.0, 4.5]], seed=3, progress=lawn.append)
    assert lawn and "iterations" not in lawn[0]  # a method that plans nothing reports its rounds
    for p in lawn:
        report(p)
    assert len(lines) == 1  # and they print nothing: its verdict line says how it ended


def test_monte_carlo_in_threads_gives_each_trial_the_numbers_it_gets_alone_and_compiles_nothing_new():
    """workers = 2: trial 0 alone (compiling), then the others in two threads on the same programs."""
    from ergodic_sddp.target_search import trials
    sensor = es.range_detector(range=0.8, p_max=0.9, false_alarm=0.01)
    settings = loop.SearchSettings(**{**SEARCH, "budget": 30})
    searcher = loop.Searcher(_problem(), sensor, settings)
    alone = trials.monte_carlo(searcher, ("sddp", "greedy"), 4, seed=1)
    compiles, order = [], []
    listener = lambda event, duration, **kw: compiles.append(event) if "backend_compile" in event else None
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        threaded = trials.monte_carlo(searcher, ("sddp", "greedy"), 4, seed=1, workers=2,
                                      progress=lambda t, m, r: order.append((t, m)))
    finally:
        jax.monitoring.clear_event_listeners()
    assert compiles == [] and order == [(t, m) for t in range(4) for m in ("sddp", "greedy")]
    for key in ("times", "success", "failure"):
        for m in ("sddp", "greedy"):
            np.testing.assert_array_equal(threaded[key][m], alone[key][m])
    for part in ("trial", "status", "iterations"):
        np.testing.assert_array_equal(threaded["plans"]["sddp"][part], alone["plans"]["sddp"][part])
    assert alone["plans"]["sddp"]["status"].size > 4
    # trials 2 and 3 alone (a Monte Carlo resumed after trial 1), joined to trials 0 and 1: the same numbers
    rest = trials.monte_carlo(searcher, ("sddp", "greedy"), 4, seed=1, workers=2, first=2,
                              finished=lambda t, part: order.append((t, "finished")))
    assert order[-2:] == [(2, "finished"), (3, "finished")] and rest["times"]["sddp"].shape == (2,)
    head = {key: {m: alone[key][m][:2] for m in ("sddp", "greedy")} for key in ("times", "success", "failure")}
    head["plans"] = {m: {k: v[alone["plans"][m]["trial"] < 2] for k, v in alone["plans"][m].items()}
                     for m in ("sddp", "greedy")}
    joined = trials.concatenate([head, rest], ("sddp", "greedy"))
    for key in ("times", "success", "failure"):
        np.testing.assert_array_equal(joined[key]["sddp"], alone[key]["sddp"])
    for part in ("trial", "status", "iterations"):
        np.testing.assert_array_equal(joined["plans"]["sddp"][part], alone["plans"]["sddp"][part])
    with pytest.raises(ValueError, match="workers"):
        trials.monte_carlo(searcher, ("greedy",), 2, workers=0)
