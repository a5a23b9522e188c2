"""es.stationarity against an independent dense S-DDP recursion written from eqs. (6)-(12), with every
derivative of the dynamics, the diffusion and the costs taken by central finite differences (no autodiff,
none of the solver's derivative code); and the fixed points of the two expansions."""
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ergodic_sddp as es

jax.config.update("jax_enable_x64", True)

DATA = Path(__file__).parent / "data" / "convexified_sddp_pendulum.npz"
N = 30


def noisy_pendulum(horizon=N):
    """A damped pendulum with noise that grows with the angle (state) and with the input (control)."""
    drift = lambda x, u: jnp.array([x[1], -jnp.sin(x[0]) - 0.1 * x[1] + u[0]])
    diffusion = lambda x, u: jnp.array([[0.0, 0.0], [0.8 * (1.0 + x[0] ** 2), 0.5 * u[0]]])
    system = es.StochasticSystem(drift=drift, diffusion=diffusion)
    return es.ControlProblem(system=system, running_cost=lambda x, u, t: x @ x + 0.1 * u @ u,
                             terminal_cost=lambda x: 10.0 * x @ x, x0=[1.5, 0.0], dt=0.1, horizon=horizon)


def _fd_jac(fn, w, h=1e-5):
    """d fn / d w by central differences; fn returns any shape, the new axis is last."""
    cols = [(np.asarray(fn(w + h * e)) - np.asarray(fn(w - h * e))) / (2 * h) for e in np.eye(w.size)]
    return np.stack(cols, axis=-1)


def _fd_hess(fn, w, h=1e-4):
    return _fd_jac(lambda v: _fd_jac(fn, v, h), w, h)


def dense_reference(problem, u, method, expansion):
    """Q_u of every step: eqs. (6)-(12) at mu = 0, column-vector form, dense, finite differences.

    Two value Hessians run backwards: V, the recursion of the named expansion, and W, the model's
    (the first-order recursion of eq. 4 with its unregularized gains), which the noise terms read
    (S, U, F, Z, L and, in the second-order expansion, the noise columns' curvature)."""
    dt, n, p = problem.dt, 2, 1
    gain = 1.0 if method == "sddp" else 0.0
    mean = lambda w: np.asarray(problem.step_mean(jnp.asarray(w[:n]), jnp.asarray(w[n:])))
    cols = lambda w: gain * np.asarray(problem.noise_columns(jnp.asarray(w[:n]), jnp.asarray(w[n:])))
    stage = lambda w, k: float(problem.stage_cost(jnp.asarray(w[:n]), jnp.asarray(w[n:]), k))
    xs = [np.asarray(problem.x0, float)]
    for k in range(N):
        xs.append(mean(np.concatenate([xs[-1], u[k]])))
    final = lambda x: float(problem.final_cost(jnp.asarray(x)))
    v, V = _fd_jac(final, xs[-1]), _fd_hess(final, xs[-1])
    W = V.copy()

    def value(g, H):
        Qx, Qu, Qxx, Qux, Quu = g[:n], g[n:], H[:n, :n], H[n:, :n], H[n:, n:]
        kk, KK = -np.linalg.solve(Quu, Qu), -np.linalg.solve(Quu, Qux)
        Vn = Qxx + KK.T @ Quu @ KK + KK.T @ Qux + Qux.T @ KK
        return Qx + KK.T @ Quu @ kk + KK.T @ Qu + Qux.T @ kk, 0.5 * (Vn + Vn.T)

    Qus = np.zeros((N, p))
    for k in reversed(range(N)):
        w = np.concatenate([xs[k], u[k]])
        J, F, dF = _fd_jac(mean, w), cols(w), _fd_jac(cols, w)       # (n, d), (n, m), (n, m, d)
        lw, lww = _fd_jac(lambda z: stage(z, k), w), _fd_hess(lambda z: stage(z, k), w)
        # the noise terms S, U (gradient) and F, Z, L (Hessian) of eqs. (6)-(12), read from W
        g_noise = np.einsum("aid,ab,bi->d", dF, W, F)
        H_noise = np.einsum("aid,ab,bie->de", dF, W, dF)
        H = lww + J.T @ V @ J + H_noise
        if expansion == "second-order":
            H = H + np.einsum("a,ade->de", v, _fd_hess(mean, w)) + np.einsum("ab,bi,aide->de", W, F, _fd_hess(cols, w))
        g = lw + J.T @ v + g_noise
        _, W = value(np.zeros(n + p), lww + J.T @ W @ J + H_noise)
        v, V = value(g, H)
        Qus[k] = g[n:]
    return Qus


class _U:
    def __init__(self, u):
        self.u = u


@pytest.mark.parametrize("expansion", ["second-order", "first-order"])
def test_stationarity_matches_finite_difference_recursion(expansion):
    prob = noisy_pendulum()
    u = 0.5 * np.sin(np.arange(N) / 4.0)[:, None] - 0.3     # not a solution: Q_u of order 1
    got = es.stationarity(prob, _U(u), method="sddp", expansion=expansion)
    ref = dense_reference(prob, u, "sddp", expansion)
    assert got.regularization == 0.0
    assert np.max(np.abs(got.Qu - ref)) <= 1e-6 * np.max(np.abs(ref)), (got.Qu - ref)
    assert got.gradient == pytest.approx(np.linalg.norm(ref), rel=1e-6)


def test_expansions_differ_for_sddp_not_for_ddp():
    prob = noisy_pendulum()
    u = 0.5 * np.sin(np.arange(N) / 4.0)[:, None] - 0.3
    second, first = (dense_reference(prob, u, "sddp", e) for e in ("second-order", "first-order"))
    assert np.linalg.norm(second - first) > 1e-3 * np.linalg.norm(second)   # the test above can tell them apart
    second, first = (es.stationarity(prob, _U(u), method="ddp", expansion=e).gradient
                     for e in ("second-order", "first-order"))
    assert second != first   # away from a solution the two DDP recursions differ too (they share only fixed points)


def test_converged_sddp_is_stationary_for_its_expansion_and_not_the_convexified_answer():
    prob = noisy_pendulum()
    sol = es.solve(prob, np.zeros((N, 1)), method="sddp")
    assert sol.result == es.Status.CONVERGED, sol.status
    now = es.stationarity(prob, sol, method="sddp", expansion="second-order")
    assert now.relative <= 1e-6 and now.regularization == 0.0
    # The answer of the earlier solver (|H|-convexified second-order terms in the model; stored from its
    # CONVERGED solve of this problem from u = 0, with gradient 1.35e-5 by its own measure, expected cost 13.45 where this one predicts 16.10) is not a fixed
    # point of the exact expansion:
    old = np.load(DATA)
    before = es.stationarity(prob, _U(old["u"]), method="sddp", expansion="second-order")
    assert before.relative > 100 * 1e-6, before.relative
    assert np.max(np.abs(old["u"] - sol.u)) > 1e-3


def test_stationarity_of_a_loaded_solution(tmp_path):
    prob = noisy_pendulum()
    sol = es.solve(prob, np.zeros((N, 1)), method="ddp")
    sol.save(tmp_path / "s.npz")
    loaded = es.load_solution(tmp_path / "s.npz")
    for expansion in ("second-order", "first-order"):   # DDP: one fixed point for both expansions
        assert es.stationarity(prob, loaded, method="ddp", expansion=expansion).relative <= 1e-6
    assert es.stationarity(prob, loaded, method="sddp").relative > 1e-4   # DDP's answer is not S-DDP's


def test_stationarity_rejects_an_unknown_expansion():
    with pytest.raises(ValueError, match="expansion"):
        es.stationarity(noisy_pendulum(), _U(np.zeros((N, 1))), expansion="third-order")
