"""The ergodic metric (eq. 14) and the ergodic cost (eq. 21) have distinct names,
and the relation between them holds, computed here by hand from a trajectory and the basis."""
import copy
import json
import tomllib

import numpy as np
import pytest

import ergodic_sddp as es
from ergodic_sddp.apps import runs
from ergodic_sddp.io import problem_file

L = (10.0, 6.0)


def _by_hand(x, explored, ks, lengths, lam, phi, dt, q, qf):
    """eq. (14) at every step t_n (over the steps before n) and eq. (21), from the cosines."""
    chi = x[:, list(explored)]
    G = np.prod(np.cos(chi[:, None, :] * ks[None] * np.pi / np.asarray(lengths)), axis=-1)
    h = np.sqrt(np.prod(lengths) * np.prod(np.where(ks == 0, 1.0, 0.5), axis=1))  # orthonormal h_k
    G = G / h
    N = x.shape[0] - 1
    z = np.vstack([np.zeros(ks.shape[0]), np.cumsum((G[:-1] - phi) * dt, axis=0)])   # z_n, n = 0..N
    metric_T = np.sum(lam * (G[:-1].mean(0) - phi) ** 2)                             # eq. (14) over [0, T]
    cost = 0.5 * qf * np.sum(lam * z[N] ** 2) + 0.5 * q * dt * np.sum(lam * z[:N] ** 2)  # eq. (21)
    t = np.arange(N + 1) * dt
    metric_t = np.array([np.sum(lam * (G[:n].mean(0) - phi) ** 2) if n else 0.0 for n in range(N + 1)])
    return metric_T, cost, t, metric_t


def test_ergodic_metric_and_ergodic_cost_by_hand():
    basis = es.FourierBasis(L, 4)
    dens = es.Gaussian([4.0, 3.0], np.diag([0.6, 0.4]))
    N, dt, q, qf = 120, 0.05, 7.0, 30.0
    prob = es.ErgodicProblem(es.unicycle(0.0), basis, dens, q=q, qf=qf, R=np.eye(2) * 0.1,
                             x0=[6.0, 2.0, 0.4, 1.0], dt=dt, horizon=N, boundary=0.0)
    u = np.stack([0.3 * np.sin(np.linspace(0, 5, N)), 0.2 * np.cos(np.linspace(0, 4, N))], 1)
    x, _ = es.rollout(prob, u)
    x = np.asarray(x)
    ks = np.asarray(basis.indices)
    lam = (1 + np.sum(ks**2, axis=1)) ** -1.5
    metric, cost, t, metric_t = _by_hand(x, (0, 1), ks, L, lam, np.asarray(prob.phi), dt, q, qf)
    assert prob.ergodic_metric_along(x) == pytest.approx(metric, rel=1e-10)
    assert es.ergodic_metric(x[:-1, :2], basis, prob.phi) == pytest.approx(metric, rel=1e-10)
    assert prob.ergodic_cost_along(x) == pytest.approx(cost, rel=1e-10)
    # the relation stated in the README: cost = q/2 sum_n t_n^2 metric(t_n) dt + qf/2 T^2 metric(T)
    T = N * dt
    assert cost == pytest.approx(0.5 * q * dt * np.sum(t[:-1] ** 2 * metric_t[:-1]) + 0.5 * qf * T**2 * metric,
                                 rel=1e-10)
    assert cost / metric > 100  # the two differ by orders of magnitude: they need two names
    with pytest.warns(DeprecationWarning, match="ergodic_cost_along"):
        assert prob.metric_along(x) == prob.ergodic_cost_along(x)


def test_monte_carlo_names_the_weighted_term_ergodic_cost():
    basis = es.FourierBasis(L, 3)
    prob = es.ErgodicProblem(es.unicycle(0.2), basis, es.Gaussian([5.0, 3.0], np.eye(2)), R=np.eye(2) * 0.1,
                             x0=[6.0, 2.0, 0.4, 1.0], dt=0.05, horizon=40)
    sol = es.solve(prob, np.full((40, 2), 0.1), max_iterations=3)
    mc = es.simulate(prob, sol, 8, seed=1)
    assert "ergodic_cost" in mc.terms and "metric" not in mc.terms
    np.testing.assert_array_equal(mc.ergodic_cost, mc.terms["ergodic_cost"])
    with pytest.warns(DeprecationWarning):
        np.testing.assert_array_equal(mc.metric, mc.ergodic_cost)


def _tiny_raw():
    raw = copy.deepcopy(tomllib.loads(problem_file.EXAMPLE))
    raw["domain"].update(lengths=list(L), K=3, normalization="orthonormal")
    raw["density"].update(mean=[4.0, 3.0])
    raw["horizon"].update(T=2.0, dt=0.05)
    raw["initial"]["x0"] = [6.0, 2.0, 0.0, 1.0]
    raw["solver"].update(max_iterations=4)
    return raw


def test_solve_summary_holds_both_numbers_and_reads_old_files(tmp_path):
    loaded = problem_file.parse(_tiny_raw())
    out = tmp_path / "run"
    runs.solve_to_directory(loaded, out, rollouts=6, log=lambda *_: None)
    s = json.loads((out / "summary.json").read_text())
    x = np.load(out / "solution.npz")["x"]
    prob = loaded.problem
    ks = np.asarray(prob.basis.indices)
    lam = (1 + np.sum(ks**2, axis=1)) ** -1.5
    metric, cost, _, _ = _by_hand(x, (0, 1), ks, L, lam, np.asarray(prob.phi), prob.dt, prob.q, prob.qf)
    assert s["ergodic_metric"] == pytest.approx(metric, rel=1e-9)
    assert s["ergodic_cost"] == pytest.approx(cost, rel=1e-9)
    assert "metric" not in s and "ergodic_cost" in s["monte_carlo"] and "metric" not in s["monte_carlo"]
    assert "ergodic_cost" in np.load(out / "rollouts.npz").files
    # a summary.json written before the names split is still read
    old = {**{k: v for k, v in s.items() if k not in ("ergodic_cost", "ergodic_metric")}, "metric": s["ergodic_cost"]}
    assert runs.renamed_summary(old)["ergodic_cost"] == s["ergodic_cost"]
