"""Default weights that follow the map and the horizon (docs/problems.md, "Weights
that cover your map"), used by `init` and by problem files that leave q or qf out."""
import copy
import tomllib

import numpy as np
import pytest

import ergodic_sddp as es
from ergodic_sddp.apps import study
from ergodic_sddp.io import problem_file
from ergodic_sddp.problems.metric import RELATIVE_WEIGHT, balanced_weights, still_sensor_metric


@pytest.mark.parametrize("normalization", ["orthonormal", "area"])
def test_still_sensor_metric_is_the_domain_average_of_a_point_sensors_metric(normalization):
    """By quadrature: eq. (14) of a sensor standing at x, averaged over a midpoint grid of M."""
    lengths = (20.0, 10.0)
    basis = es.FourierBasis(lengths, 4, normalization=normalization)
    dens = es.GaussianMixture([0.7, 0.3], [[5.0, 5.0], [15.0, 6.0]], [np.eye(2) * 2.0, np.eye(2) * 0.6])
    phi = basis.coefficients(dens)
    n = 80
    gx = (np.arange(n) + 0.5) * lengths[0] / n
    gy = (np.arange(n // 2) + 0.5) * lengths[1] / (n // 2)
    points = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)
    G = np.asarray(basis.evaluate(points))                        # a point sensor: c_k = G_k(x)
    per_point = np.sum(np.asarray(basis.weights) * (G - np.asarray(phi)) ** 2, axis=1)
    assert es.ergodic_metric(points[:1], basis, phi) == pytest.approx(per_point[0], rel=1e-12)
    assert still_sensor_metric(basis, phi) == pytest.approx(per_point.mean(), rel=2e-3)


def test_balanced_weights_give_every_map_the_same_still_sensor_cost():
    """A sensor that stays put pays relative * (1/6 + 1/2) of ergodic cost (21), averaged over where
    it stands, whatever the domain's size, the normaliser and the horizon; fixed weights do not."""
    costs, fixed = [], []
    for lengths, normalization, T in (((10.0, 10.0), "area", 10.0), ((20.0, 10.0), "orthonormal", 6.0),
                                      ((30.0, 12.0), "area", 15.0)):
        basis = es.FourierBasis(lengths, 3, normalization=normalization)
        dens = es.Gaussian([lengths[0] / 3, lengths[1] / 2], np.eye(2))
        N = 100
        dt = T / N
        gx, gy = ((np.arange(30) + 0.5) / 30 * L for L in lengths)
        spots = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)
        gap = np.asarray(basis.evaluate(spots)) - np.asarray(basis.coefficients(dens))   # G(x) - phi
        z = np.arange(N + 1)[:, None, None] * dt * gap[None]            # z_n of a still sensor, (N+1, spots, M)
        for (q, qf), out in ((balanced_weights(basis, dens, T), costs), ((100.0, 1000.0), fixed)):
            p = es.ErgodicProblem(es.models.single_integrator(2), basis, dens, q=q, qf=qf, R=np.eye(2),
                                  x0=[1.0, 1.0], dt=dt, horizon=N, boundary=0.0)
            xs = np.concatenate([np.ones((N + 1, spots.shape[0], 2)), z], axis=2)
            out.append(np.mean([p.ergodic_cost_along(xs[:, j]) for j in range(spots.shape[0])]))
    expected = RELATIVE_WEIGHT * (1 / 6 + 1 / 2)
    assert costs == pytest.approx([expected] * 3, rel=0.03)
    assert max(fixed) / min(fixed) > 10                           # what the rule removes


def test_problem_files_without_weights_use_the_rule_and_the_study_keeps_the_papers():
    raw = tomllib.loads(problem_file.EXAMPLE)
    assert "q" not in raw["cost"] and "qf" not in raw["cost"]       # `init` leaves them to the rule
    loaded = problem_file.parse(copy.deepcopy(raw))
    prob = loaded.problem
    q, qf = balanced_weights(prob.basis, prob.phi, prob.horizon * prob.dt)
    assert (prob.q, prob.qf) == pytest.approx((q, qf), rel=1e-12)
    raw["cost"]["q"] = 3.0                                          # a weight given is kept
    assert problem_file.parse(raw).problem.q == 3.0
    assert problem_file.parse(raw).problem.qf == pytest.approx(qf, rel=1e-12)
    config = study.StudyConfig()
    assert (config.q, config.qf, config.normalization) == (100.0, 1000.0, "area")
