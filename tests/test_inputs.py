"""Bad input gets a ValueError/TypeError naming the parameter and what is allowed."""
import numpy as np
import jax.numpy as jnp
import pytest

import ergodic_sddp as es

BASIS = es.FourierBasis([10.0, 10.0], 3)
GAUSS = es.Gaussian([5.0, 5.0], np.eye(2))


def ergodic(**kw):
    args = dict(system=es.unicycle(0.1), basis=BASIS, density=GAUSS, explored=(0, 1), q=1.0, qf=1.0,
                R=np.eye(2), x0=[1.0, 1.0, 0.0, 0.0], dt=0.1, horizon=10)
    args.update(kw)
    return es.ErgodicProblem(**args)


def control(**kw):
    args = dict(system=es.StochasticSystem(drift=lambda x, u: -x + u), running_cost=lambda x, u, t: x @ x + u @ u,
                terminal_cost=lambda x: x @ x, x0=[1.0, 2.0], dt=0.1, horizon=10)
    args.update(kw)
    return es.ControlProblem(**args)


CASES = [
    ("x0", lambda: ergodic(x0=[1.0, np.nan, 0.0, 0.0])),
    ("x0", lambda: control(x0=[np.inf, 0.0])),
    ("R", lambda: ergodic(R=np.array([[1.0, 0.0], [0.0, -1.0]]))),
    ("R", lambda: ergodic(R=np.array([[1.0, 2.0], [0.0, 1.0]]))),
    ("dt", lambda: ergodic(dt=0.0)),
    ("dt", lambda: control(dt=-1.0)),
    ("horizon", lambda: ergodic(horizon=0)),
    ("horizon", lambda: control(horizon=2.5)),
    ("K", lambda: es.FourierBasis([10.0, 10.0], 0)),
    ("lengths", lambda: es.FourierBasis([10.0, -1.0], 3)),
    ("weights", lambda: es.FourierBasis([10.0], 3, weights="flat")),
    ("explored", lambda: ergodic(explored=(0, 7))),
    ("explored", lambda: ergodic(explored=(0,))),
    ("explored", lambda: ergodic(explored=(1, 1))),
    ("density", lambda: ergodic(density=es.Gaussian([50.0, 50.0], np.eye(2) * 0.01))),
    ("density", lambda: ergodic(density=object())),
    ("values", lambda: es.GridDensity(-np.ones((3, 3)), [10.0, 10.0])),
    ("values", lambda: es.GridDensity(np.zeros((3, 3)), [10.0, 10.0])),
    ("cov", lambda: es.Gaussian([0.0, 0.0], [[1.0, 2.0], [2.0, 1.0]])),
    ("weights", lambda: es.GaussianMixture([-1.0, 2.0], [[1.0, 1.0], [2.0, 2.0]], [np.eye(2)] * 2)),
    ("q", lambda: ergodic(q=-1.0)),
    ("boundary", lambda: ergodic(boundary=-5.0)),
    ("sigma", lambda: es.unicycle(-0.1)),
    ("noise_reading", lambda: es.unicycle(0.1, noise_reading="white")),
    ("drift", lambda: es.StochasticSystem(drift=3.0)),
]


@pytest.mark.parametrize("name,make", CASES, ids=[f"{c[0]}-{i}" for i, c in enumerate(CASES)])
def test_bad_construction(name, make):
    with pytest.raises((ValueError, TypeError)) as info:
        make()
    assert name in str(info.value)


def test_bad_solve_arguments():
    prob = ergodic()
    good = np.zeros((10, 2))
    bad_calls = [
        ("u_init", lambda: es.solve(prob, np.zeros((9, 2)))),
        ("u_init", lambda: es.solve(prob, np.zeros((10, 3)))),
        ("u_init", lambda: es.solve(prob, np.full((10, 2), np.nan))),
        ("method", lambda: es.solve(prob, good, method="ilqr")),
        ("armijo", lambda: es.solve(prob, good, armijo=2.0)),
        ("backward", lambda: es.solve(control(), np.zeros((10, 2)), backward="structured")),
        ("drift", lambda: es.solve(control(system=es.StochasticSystem(drift=lambda x, u: jnp.zeros(3))),
                                   np.zeros((10, 2)))),
        ("n_rollouts", lambda: es.simulate(prob, es.solve(prob, good, max_iterations=1), 0)),
        ("feedback", lambda: es.simulate(prob, es.solve(prob, good, max_iterations=1), 4, feedback="some")),
        ("chi", lambda: es.ergodic_metric(np.zeros((5, 3)), BASIS, GAUSS)),
    ]
    for name, call in bad_calls:
        with pytest.raises((ValueError, TypeError)) as info:
            call()
        assert name in str(info.value), (name, str(info.value))
