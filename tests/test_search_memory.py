"""Search with memory, against sums written out by hand: a re-plan's z starts from the executed
path's coverage, each plan predicts the whole path's metric, and the whole path's metric is what a
search reports. The basis, its normaliser, the weights and the EID's coefficients are computed
here from their closed forms, not read from the library."""
import itertools

import numpy as np
import pytest

import ergodic_sddp as es
from ergodic_sddp.target_search import memory

L, K, DT, N = 6.0, 4, 0.25, 20
INDICES = np.array(list(itertools.product(range(K + 1), repeat=2)))          # last axis fastest
NORMS = np.sqrt(np.prod(np.where(INDICES == 0, 1.0, 0.5) * L, axis=1))       # int cos^2 cos^2 = h_k^2
WEIGHTS = (1.0 + np.sum(INDICES**2, axis=1)) ** -1.5                          # Sobolev, s = 3/2 in 2-D


def _G(points):
    """(steps, (K+1)^2) G_k of the points, written out."""
    p = np.asarray(points)
    return np.prod(np.cos(INDICES[None] * np.pi * p[:, None, :] / L), axis=-1) / NORMS


def _cell_integral(k, a, b):
    """int_a^b cos(k pi x / L) dx in closed form."""
    return b - a if k == 0 else L / (k * np.pi) * (np.sin(k * np.pi * b / L) - np.sin(k * np.pi * a / L))


def _phi(eid_values, cells):
    """phi_k of a piecewise-constant density on ``cells`` x ``cells`` equal cells, exactly."""
    edges = np.linspace(0.0, L, cells + 1)
    values = np.asarray(eid_values).reshape(cells, cells)
    values = values / (values.sum() * (L / cells) ** 2)
    out = np.zeros(INDICES.shape[0])
    for n, (k1, k2) in enumerate(INDICES):
        ix = np.array([_cell_integral(k1, edges[i], edges[i + 1]) for i in range(cells)])
        iy = np.array([_cell_integral(k2, edges[j], edges[j + 1]) for j in range(cells)])
        out[n] = ix @ values @ iy / NORMS[n]
    return out


@pytest.fixture(scope="module")
def searched():
    problem = es.ErgodicProblem(es.models.single_integrator(2, sigma=0.05), es.FourierBasis([L, L], K),
                                es.Uniform([L, L]), q=0.0, qf=100.0, R=0.01 * np.eye(2), x0=[1.0, 1.0], dt=DT,
                                horizon=N, control_bounds=([-1.0, -1.0], [1.0, 1.0]))
    sensor = es.range_detector(range=0.5, p_max=0.9, false_alarm=0.01)
    # a target the short budget cannot reach: three plans, none localising
    return es.search(problem, sensor, [[5.5, 5.5]], replan_every=5, budget=15, threshold=0.05, grid=(24, 24),
                     eid_grid=(12, 12), max_iterations=8, seed=2)


def test_a_replan_starts_its_accumulator_from_the_executed_path_coverage(searched):
    r = searched
    assert r.solves == 3 and list(r.replan_steps) == [0, 5, 10]
    for i, k in enumerate(r.replan_steps):
        coverage = _G(r.path[:k, :2]).sum(axis=0) * DT           # sum_j G(chi_j) dt over executed steps
        expected = coverage - k * DT * _phi(r.eids[i], 12)       # against the EID this plan spreads over
        np.testing.assert_allclose(r.plan_z0[i], expected, atol=1e-9)
    assert np.abs(r.plan_z0[2]).max() > 0.1                       # the memory is not empty


def test_each_plan_predicts_the_metric_of_the_executed_path_followed_by_its_own():
    problem = es.ErgodicProblem(es.models.single_integrator(2, sigma=0.05), es.FourierBasis([L, L], K),
                                es.Uniform([L, L]), q=0.0, qf=100.0, R=0.01 * np.eye(2), x0=[1.0, 1.0], dt=DT,
                                horizon=N, control_bounds=([-1.0, -1.0], [1.0, 1.0]))
    rng = np.random.default_rng(0)
    executed = rng.uniform(0.5, 5.5, size=(7, 2))
    planning = memory.with_memory(problem, _G(executed).sum(axis=0) * DT, 7 * DT)
    sol = es.solve(planning, np.full((N, 2), 0.1), max_iterations=3)
    whole = np.concatenate([executed, np.asarray(sol.x)[:N, :2]])  # executed, then planned
    c = _G(whole).mean(axis=0)
    phi = _phi(np.ones(4), 2)                                      # the uniform density's phi_k
    expected = np.sum(WEIGHTS * (c - phi) ** 2)
    np.testing.assert_allclose(memory.planned_metric(planning, sol.x[-1], 7 * DT), expected, rtol=1e-9)
    # the weights carry the whole path's normalisation: qf (T / (t + T))^2
    T = N * DT
    np.testing.assert_allclose(planning.qf, 100.0 * (T / (7 * DT + T)) ** 2, rtol=1e-12)


def test_the_reported_metric_is_the_whole_executed_path_s(searched):
    r = searched
    steps = r.controls.shape[0]
    assert steps == 15
    c = _G(r.path[:steps, :2]).mean(axis=0)
    np.testing.assert_allclose(r.ergodic_metric, np.sum(WEIGHTS * (c - _phi(r.eids[-1], 12)) ** 2), rtol=1e-9)
    np.testing.assert_allclose(r.prior_metric, np.sum(WEIGHTS * (c - _phi(r.eids[0], 12)) ** 2), rtol=1e-9)
    summary = r.summary()
    assert summary["ergodic_metric"] == r.ergodic_metric
    assert summary["failure"] == "budget spent before localising"
    assert len(summary["plan_iterations"]) == 3 and sum(summary["plan_status"].values()) == 3


def test_a_replan_is_warm_started_from_the_previous_plan_s_closed_loop_shifted(monkeypatch):
    """The guess of plan 2 is what plan 1's policy (gains on the sensor states) does from the measured
    state without noise, over the steps plan 1 had left, then its last input: a step-by-step loop."""
    from ergodic_sddp.target_search import loop
    seen, real = [], loop.solve
    monkeypatch.setattr(loop, "solve", lambda p, u, **kw: seen.append((p, np.asarray(u), real(p, u, **kw)))
                        or seen[-1][2])
    problem = es.ErgodicProblem(es.models.single_integrator(2, sigma=0.3), es.FourierBasis([L, L], K),
                                es.Uniform([L, L]), q=0.0, qf=100.0, R=0.01 * np.eye(2), x0=[1.0, 1.0], dt=DT,
                                horizon=N, control_bounds=([-1.0, -1.0], [1.0, 1.0]))
    es.search(problem, es.range_detector(range=0.5), [[5.5, 5.5]], replan_every=5, budget=10, threshold=0.05,
              grid=(24, 24), eid_grid=(12, 12), max_iterations=8, seed=2)
    (_, _, first), (second, guess, _) = seen
    x = np.asarray(second.initial_state)
    nx = 2
    assert np.abs(x[:nx] - first.x[5, :nx]).max() > 1e-2          # the noise moved the robot off the plan
    for j, k in enumerate(range(5, N)):
        u = first.u[k] + first.K[k][:, :nx] @ (x[:nx] - first.x[k, :nx])
        np.testing.assert_allclose(guess[j], u, rtol=1e-9, atol=1e-12)
        x = np.asarray(second.step_mean(x, u))
    np.testing.assert_allclose(guess[N - 5:], np.repeat(first.u[-1:], 5, 0), rtol=1e-9, atol=1e-12)
