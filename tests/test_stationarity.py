"""es.stationarity against independent truths: the gradient of the merit M(U; W) by central finite
differences of a numpy rollout, with W from a finite-difference recursion (no autodiff, none of the
library's code); a perturbed answer, a saddle and the answer of a deliberately broken solver are refused."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ergodic_sddp as es

jax.config.update("jax_enable_x64", True)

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


def numpy_noise_model(problem, u):
    """W(k+1) of every step by finite differences (no autodiff, none of the library's code): the
    Gauss–Newton value recursion at mu = 0 with free gains whose noise terms read its own W."""
    n = 2
    mean = lambda w: np.asarray(problem.step_mean(jnp.asarray(w[:n]), jnp.asarray(w[n:])))
    cols = lambda w: np.asarray(problem.noise_columns(jnp.asarray(w[:n]), jnp.asarray(w[n:])))
    stage = lambda w, k: float(problem.stage_cost(jnp.asarray(w[:n]), jnp.asarray(w[n:]), k))
    xs = rollout_numpy(problem, u)
    W = _fd_hess(lambda x: float(problem.final_cost(jnp.asarray(x))), xs[-1])
    Ws = [None] * N
    for k in reversed(range(N)):
        Ws[k] = W
        w = np.concatenate([xs[k], u[k]])
        J, dF = _fd_jac(mean, w), _fd_jac(cols, w)
        H = _fd_hess(lambda z: stage(z, k), w) + J.T @ W @ J + np.einsum("aid,ab,bie->de", dF, W, dF)
        Qxx, Qux, Quu = H[:n, :n], H[n:, :n], H[n:, n:]
        W = Qxx - Qux.T @ np.linalg.solve(Quu, Qux)
        W = 0.5 * (W + W.T)
    return np.stack(Ws)


def rollout_numpy(problem, u):
    xs = [np.asarray(problem.x0, float)]
    for k in range(len(u)):
        xs.append(np.asarray(problem.step_mean(jnp.asarray(xs[-1]), jnp.asarray(u[k]))))
    return xs


def numpy_merit(problem, u, W):
    """M(U; W) = J(U) + 1/2 sum_k sum_i F_i^T W(k+1) F_i along the noise-free rollout (W None: J)."""
    xs = rollout_numpy(problem, u)
    total = float(problem.final_cost(jnp.asarray(xs[-1])))
    for k in range(len(u)):
        total += float(problem.stage_cost(jnp.asarray(xs[k]), jnp.asarray(u[k]), k))
        if W is not None:
            F = np.asarray(problem.noise_columns(jnp.asarray(xs[k]), jnp.asarray(u[k])))
            total += 0.5 * float(np.sum(F * (W[k] @ F)))
    return total


def fd_gradient(problem, u, W, h=1e-6):
    g = np.zeros_like(u)
    for idx in np.ndindex(u.shape):
        e = np.zeros_like(u)
        e[idx] = h
        g[idx] = (numpy_merit(problem, u + e, W) - numpy_merit(problem, u - e, W)) / (2 * h)
    return g


class _U:
    def __init__(self, u):
        self.u = u


U_TEST = 0.5 * np.sin(np.arange(N) / 4.0)[:, None] - 0.3     # not a solution: a gradient of order 1


@pytest.mark.parametrize("method", ["sddp", "ddp"])
def test_certificate_gradient_matches_finite_differences(method):
    prob = noisy_pendulum()
    got = es.stationarity(prob, _U(U_TEST), method=method)
    W = numpy_noise_model(prob, U_TEST) if method == "sddp" else None
    ref = fd_gradient(prob, U_TEST, W)
    assert np.max(np.abs(got.per_step - ref)) <= 1e-5 * np.max(np.abs(ref)), got.per_step - ref
    assert got.merit == pytest.approx(numpy_merit(prob, U_TEST, W), rel=1e-7)  # W by finite differences
    assert not got.certified   # far from an answer


def test_noise_model_is_the_one_of_the_merit():
    """A wrong W (the final cost's Hessian everywhere) gives another gradient: the test above can tell."""
    prob = noisy_pendulum()
    W = numpy_noise_model(prob, U_TEST)
    wrong = np.broadcast_to(W[-1], W.shape)
    assert np.max(np.abs(fd_gradient(prob, U_TEST, W) - fd_gradient(prob, U_TEST, wrong))) > 1e-2


@pytest.mark.parametrize("method", ["sddp", "ddp"])
def test_converged_answer_is_certified_and_a_perturbed_one_is_not(method):
    prob = noisy_pendulum()
    sol = es.solve(prob, np.zeros((N, 1)), method=method)
    assert sol.result == es.Status.CONVERGED, sol.status
    cert = es.stationarity(prob, sol, method=method)
    assert cert.certified and cert.regularization == 0.0 and cert.min_curvature > 0, cert
    bumped = sol.u + 1e-6 * np.cos(np.arange(N))[:, None]
    assert not es.stationarity(prob, _U(bumped), method=method, tolerance=1e-8).certified
    assert es.stationarity(prob, _U(bumped), method=method, tolerance=1e-8).relative > 10 * cert.relative


def test_ddp_answer_is_not_certified_as_sddp():
    prob = noisy_pendulum()
    sol = es.solve(prob, np.zeros((N, 1)), method="ddp")
    assert es.stationarity(prob, sol, method="ddp").certified
    assert not es.stationarity(prob, sol, method="sddp").certified
    assert es.stationarity(prob, sol, method="sddp").relative > 1e-4


def test_a_saddle_with_zero_gradient_is_not_certified():
    """x' = u from x0 = 0 with the double-well input cost (u^2 - 1)^2: u = 0 has a zero gradient
    and a negative curvature in every input."""
    system = es.StochasticSystem(drift=lambda x, u: u)
    prob = es.ControlProblem(system=system, running_cost=lambda x, u, t: x @ x + 5.0 * jnp.sum((u**2 - 1.0) ** 2),
                             terminal_cost=lambda x: x @ x, x0=[0.0], dt=0.1, horizon=10)
    cert = es.stationarity(prob, _U(np.zeros((10, 1))), method="ddp")
    assert cert.relative <= 1e-12 and cert.min_curvature < 0 and cert.regularization > 0
    assert not cert.certified


def test_an_answer_of_a_solver_missing_a_noise_term_is_rejected(monkeypatch):
    """The solver with the noise terms dropped from its noise model's recursion (a monkeypatched
    pass) converges by its own measure to a point the certificate, which shares none of its code,
    rejects."""
    from ergodic_sddp.solver import backward
    prob = noisy_pendulum()
    real = backward.with_noise_model

    def quiet_noise_model(problem, xs, us, taylor, run, *args):
        A, B, F, Fx, Fu = taylor.dyn
        quiet = taylor._replace(dyn=(A, B, 0 * F, 0 * Fx, 0 * Fu))
        return taylor._replace(noise_model=real(problem, xs, us, quiet, run, *args).noise_model)

    jax.clear_caches()
    monkeypatch.setattr(backward, "with_noise_model", quiet_noise_model)
    try:
        wrong = es.solve(prob, np.zeros((N, 1)), method="sddp")
    finally:
        monkeypatch.undo()
        jax.clear_caches()
    assert wrong.converged, wrong.status   # by the broken solver's own measure
    cert = es.stationarity(prob, wrong, method="sddp")
    assert not cert.certified and cert.relative > 1e-4, cert.relative


@pytest.mark.parametrize("kwargs,match", [({"method": "ilqr"}, "method"), ({"tolerance": float("nan")}, "tolerance"),
                                          ({"tolerance": -1.0}, "tolerance"), ({"tolerance": "tight"}, "tolerance")])
def test_stationarity_checks_its_arguments(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        es.stationarity(noisy_pendulum(), _U(np.zeros((N, 1))), **kwargs)


def test_total_merit_differentiates_through_the_noise_model():
    """total_merit(U) = M(U; W(U)), W recomputed from U: its slope along a direction is the central
    difference of the numpy merit with the numpy noise model rebuilt at each end (a W held fixed
    would give another slope), and at S-DDP's answer (a zero gradient with W fixed) it is not zero."""
    from ergodic_sddp.solver.stationarity import total_merit

    prob = noisy_pendulum()
    merit = total_merit(prob)
    v, h = np.cos(np.arange(N) / 3.0)[:, None], 3e-3  # the numpy W is itself differences: a wide step
    ends = [U_TEST + s * h * v for s in (1, -1)]
    reference = (numpy_merit(prob, ends[0], numpy_noise_model(prob, ends[0]))
                 - numpy_merit(prob, ends[1], numpy_noise_model(prob, ends[1]))) / (2 * h)
    slope = float(jnp.sum(jax.grad(merit)(jnp.asarray(U_TEST)) * v))
    held = float(np.sum(fd_gradient(prob, U_TEST, numpy_noise_model(prob, U_TEST)) * v))
    assert slope == pytest.approx(reference, rel=1e-4) and abs(slope - held) > 1e-3 * abs(slope), (slope, held)
    sol = es.solve(prob, np.zeros((N, 1)), method="sddp")
    fixed = es.stationarity(prob, sol).gradient
    total = float(jnp.linalg.norm(jax.grad(merit)(jnp.asarray(sol.u))))
    assert fixed < 1e-6 and total > 1e3 * fixed, (fixed, total)
