"""S-DDP and DDP against the exact (generalized) Riccati solution of a linear-quadratic
problem with state- and control-dependent noise F_i = C_i x + D_i u + g_i.

The Riccati recursion below is written from the formulas of the expectation of a
quadratic value under the discretized dynamics, independently of the solver code.
"""
import functools

import numpy as np
import jax.numpy as jnp
import pytest

import ergodic_sddp as es

DT, N = 0.05, 40
rng = np.random.default_rng(3)
n, p, m = 3, 2, 2
Ac = np.array([[0.0, 1.0, 0.0], [-1.0, -0.2, 0.5], [0.0, 0.3, -0.4]])
Bc = np.array([[0.0, 0.0], [1.0, 0.0], [0.2, 1.0]])
cc = np.array([0.1, -0.2, 0.05])
C = 0.3 * rng.standard_normal((m, n, n))
D = 0.2 * rng.standard_normal((m, n, p))
g = 0.2 * rng.standard_normal((m, n))
Q = np.diag([1.0, 0.5, 0.2])
R = np.array([[0.3, 0.05], [0.05, 0.2]])
qlin = np.array([0.1, 0.0, -0.2])
Qf = np.diag([5.0, 2.0, 1.0])
qf = np.array([0.0, 0.3, 0.0])
X0 = np.array([1.0, -0.5, 0.3])


def _drift(x, u):
    return jnp.asarray(Ac) @ x + jnp.asarray(Bc) @ u + jnp.asarray(cc)


def _running(x, u, t):
    return 0.5 * x @ Q @ x + 0.5 * u @ R @ u + qlin @ x


def _terminal(x):
    return 0.5 * x @ Qf @ x + qf @ x


@functools.lru_cache(maxsize=None)
def make_problem(mult=1.0):
    """``mult`` scales the state- and control-dependent noise (C_i, D_i). One object per ``mult``:
    the functions are static fields of the problem, so every solve of it reuses one compilation."""
    diffusion = lambda x, u: (mult * jnp.einsum("inm,m->ni", C, x) + mult * jnp.einsum("inp,p->ni", D, u)
                              + jnp.asarray(g).T)
    system = es.StochasticSystem(drift=_drift, diffusion=diffusion)
    return es.ControlProblem(system=system, running_cost=_running, terminal_cost=_terminal, x0=X0, dt=DT, horizon=N)


def riccati(noise: bool):
    """Exact optimal affine policy u = L_k x + l_k, value V_0(x0), and the mean path."""
    A, B, c = np.eye(n) + Ac * DT, Bc * DT, cc * DT
    s = np.sqrt(DT) if noise else 0.0
    Ch, Dh, gh = C * s, D * s, g * s
    P, pv, sc = Qf.copy(), qf.copy(), 0.0
    Ls, ls = [None] * N, [None] * N
    for k in reversed(range(N)):
        Hxx = Q * DT + A.T @ P @ A + sum(Ch[i].T @ P @ Ch[i] for i in range(m))
        Huu = R * DT + B.T @ P @ B + sum(Dh[i].T @ P @ Dh[i] for i in range(m))
        Hux = B.T @ P @ A + sum(Dh[i].T @ P @ Ch[i] for i in range(m))
        hx = qlin * DT + A.T @ (P @ c + pv) + sum(Ch[i].T @ P @ gh[i] for i in range(m))
        hu = B.T @ (P @ c + pv) + sum(Dh[i].T @ P @ gh[i] for i in range(m))
        const = 0.5 * c @ P @ c + pv @ c + sc + 0.5 * sum(gh[i] @ P @ gh[i] for i in range(m))
        Ls[k] = -np.linalg.solve(Huu, Hux)
        ls[k] = -np.linalg.solve(Huu, hu)
        P = Hxx - Hux.T @ np.linalg.solve(Huu, Hux)
        P = 0.5 * (P + P.T)
        pv = hx - Hux.T @ np.linalg.solve(Huu, hu)
        sc = const - 0.5 * hu @ np.linalg.solve(Huu, hu)
    value = 0.5 * X0 @ P @ X0 + pv @ X0 + sc
    xs, us = [X0], []
    for k in range(N):
        us.append(Ls[k] @ xs[-1] + ls[k])
        xs.append(A @ xs[-1] + B @ us[-1] + c)
    return np.array(Ls), np.array(xs), np.array(us), value


def rel(a, b):
    return np.max(np.abs(np.asarray(a) - np.asarray(b))) / max(np.max(np.abs(b)), 1e-300)


@pytest.fixture(scope="module")
def problem():
    return make_problem()


@pytest.mark.parametrize("method,noise", [("sddp", True), ("ddp", False)])
def test_matches_riccati(problem, method, noise):
    L, xs, us, value = riccati(noise)
    sol = es.solve(problem, np.zeros((N, p)), method=method)
    assert sol.converged, sol.status
    assert rel(sol.K, L) < 1e-8
    assert rel(sol.u, us) < 1e-8
    assert rel(sol.x, xs) < 1e-8
    assert abs(sol.expected_cost - value) / abs(value) < 1e-8
    if not noise:
        assert sol.expected_cost == pytest.approx(sol.cost, rel=1e-12)


def test_noise_changes_the_solution(problem):
    # Guards the test above against passing trivially (noise terms must matter here).
    L_noisy, *_ = riccati(True)
    L_clean, *_ = riccati(False)
    assert rel(L_noisy, L_clean) > 1e-2


def test_monte_carlo_matches_expected_cost():
    # Milder multiplicative noise: with the full C_i, D_i the cost is so heavy-tailed that a
    # Monte Carlo mean of a few thousand rollouts is not a usable estimate.
    problem = make_problem(mult=0.3)
    sol = es.solve(problem, np.zeros((N, p)), method="sddp")
    mc = es.simulate(problem, sol, n_rollouts=6000, seed=11, feedback="full")
    assert not mc.diverged.any()
    se = mc.cost.std(ddof=1) / np.sqrt(mc.n_rollouts)
    assert abs(mc.cost.mean() - sol.expected_cost) < 4 * se, (mc.cost.mean(), sol.expected_cost, se)
    # the noise-blind DDP policy does worse in expectation under the same noise
    ddp = es.solve(problem, np.zeros((N, p)), method="ddp")
    mc_ddp = es.simulate(problem, ddp, n_rollouts=6000, seed=11, feedback="full")
    assert mc_ddp.cost.mean() > mc.cost.mean()
