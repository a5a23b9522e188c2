"""Solver: autodiff derivatives, structured vs dense backward pass, line search, paper problem."""
import numpy as np
import jax
import jax.numpy as jnp
import pytest

import ergodic_sddp as es
from ergodic_sddp.solver import backward
from helpers import paper_guess, paper_problem


def central_jacobian(f, x, eps=1e-6):
    x = np.asarray(x, float)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = eps
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * eps))
    return np.stack(cols, axis=-1)


def assert_jacobians_match_finite_differences(fn, x, u):
    """Autodiff Jacobians of fn(x, u) against central differences (both compiled: op by op, the
    2 (n + p) evaluations took minutes)."""
    f = jax.jit(fn)
    Jx, Ju = jax.jit(jax.jacfwd(fn, argnums=(0, 1)))(jnp.asarray(x), jnp.asarray(u))
    np.testing.assert_allclose(Jx, central_jacobian(lambda y: f(jnp.asarray(y), jnp.asarray(u)), x), atol=1e-8)
    np.testing.assert_allclose(Ju, central_jacobian(lambda v: f(jnp.asarray(x), jnp.asarray(v)), u), atol=1e-8)


@pytest.mark.parametrize("sigma", [0.0, 0.4])
def test_unicycle_derivatives_match_finite_differences(sigma):
    sys_ = es.unicycle(sigma)
    x, u = np.array([3.0, 4.0, 1.3, 0.7]), np.array([0.2, -0.4])
    for fn in (sys_.drift, sys_.diffusion_matrix):
        assert_jacobians_match_finite_differences(fn, x, u)


def test_ergodic_augmentation_derivatives_match_finite_differences():
    prob = paper_problem(sigma=0.3, horizon=10)
    rng = np.random.default_rng(1)
    s = np.concatenate([[4.2, 6.1, 0.8, 0.3], 0.05 * rng.standard_normal(prob.basis.size)])
    u = np.array([0.1, 0.2])
    A = jax.jit(jax.jacfwd(prob.step_mean, argnums=0))(jnp.asarray(s), jnp.asarray(u))  # compiled, as below
    step = jax.jit(prob.step_mean)
    A_fd = central_jacobian(lambda y: step(jnp.asarray(y), jnp.asarray(u)), s)
    np.testing.assert_allclose(A, A_fd, atol=1e-8)
    # stage cost gradient, including the boundary penalty outside the domain
    s_out = s.copy()
    s_out[0] = -0.7
    grad = jax.jit(jax.grad(prob.stage_cost))(jnp.asarray(s_out), jnp.asarray(u), 0)
    cost = jax.jit(prob.stage_cost)
    grad_fd = central_jacobian(lambda y: np.array(cost(jnp.asarray(y), jnp.asarray(u), 0)), s_out)
    np.testing.assert_allclose(grad, grad_fd, atol=1e-7)
    assert abs(grad[0]) > 0.1  # the penalty acts


# compiled: the dense second-order pass runs op by op for minutes in eager mode
STRUCTURED = jax.jit(backward.structured_backward, static_argnums=(5, 6))
DENSE = jax.jit(backward.dense_backward, static_argnums=(5, 6))


@pytest.mark.parametrize("normalization", ["orthonormal", "area"])
@pytest.mark.parametrize("second_order", [False, True])
def test_structured_backward_equals_dense(second_order, normalization):
    prob = paper_problem(sigma=0.5, horizon=60, dt=0.05, K=4, normalization=normalization)
    xs, _ = es.rollout(prob, paper_guess(60) + 0.3)
    xs, us = jnp.asarray(xs), jnp.asarray(paper_guess(60) + 0.3)
    # the exact second-order terms make Q_uu indefinite this far from a minimum: compare at a mu that is PD;
    # noisy: the noise terms read the noise model W (computed by each pass's own recursion)
    mu = 100.0 if second_order else 1e-4
    fast = STRUCTURED(prob, xs, us, mu, 1.0, second_order, True)
    slow = DENSE(prob, xs, us, mu, 1.0, second_order, True)
    assert bool(fast.pd & fast.bounded) and bool(slow.pd & slow.bounded)
    for a, b in ((fast.K, slow.K), (fast.k, slow.k), (fast.gradient, slow.gradient)):
        assert np.max(np.abs(a - b)) / np.max(np.abs(b)) < 1e-9
    a, b = np.asarray(fast.noise_hessian), np.asarray(slow.noise_hessian[:, :4, :4])
    assert np.max(np.abs(a - b)) / np.max(np.abs(b)) < 1e-9
    assert float(fast.descent) == pytest.approx(float(slow.descent), rel=1e-9)


# The paper problem (N = 1000, K = 8: minutes to compile and solve) is marked slow; its fast twin,
# the same tests on the problem at N = 200, K = 4 (the shape other modules compile too), fails on
# the same bugs: no convergence, leaving the domain, an accepted step that raises the merit, a
# nominal that is not the rollout of its controls, S-DDP not accounting for the noise.
# (max_iterations <= 1024 keeps the history size, so the twin reuses the other modules' compilation.)
@pytest.fixture(scope="module", params=[pytest.param((1000, 0.01, 8, 1500), id="paper", marks=pytest.mark.slow),
                                        pytest.param((200, 0.05, 4, 1000), id="small")])
def paper_solutions(request):
    horizon, dt, K, iterations = request.param
    prob = paper_problem(sigma=0.3, horizon=horizon, dt=dt, K=K)
    return prob, {m: es.solve(prob, paper_guess(horizon), method=m, max_iterations=iterations)
                  for m in ("ddp", "sddp")}


@pytest.mark.parametrize("method", ["ddp", "sddp"])
def test_paper_problem_converges_inside_domain(paper_solutions, method):
    prob, sols = paper_solutions
    sol = sols[method]
    assert sol.converged, sol.status
    assert np.all(sol.x[:, :2] > -0.05) and np.all(sol.x[:, :2] < 10.05)
    N, n = prob.horizon, 4 + (prob.basis.K + 1) ** 2
    assert sol.x.shape == (N + 1, n) and sol.u.shape == (N, 2) and sol.K.shape == (N, 2, n)
    # each accepted iteration lowers the merit (both evaluated with the same V_xx)
    accepted = [r for r in sol.history if r.accepted]
    assert accepted and all(r.merit < r.merit_before for r in accepted)
    # the nominal reported is the rollout of the returned controls
    xs, cost = es.rollout(prob, sol.u)
    np.testing.assert_allclose(xs, sol.x, atol=1e-10)
    assert cost == pytest.approx(sol.cost, rel=1e-10)


def test_sddp_accounts_for_noise(paper_solutions):
    prob, sols = paper_solutions
    ddp, sddp = sols["ddp"], sols["sddp"]
    assert ddp.expected_cost == pytest.approx(ddp.cost)
    assert sddp.expected_cost > sddp.cost          # the 1/2 T noise terms are positive
    assert sddp.cost > ddp.cost                    # DDP is optimal for the noise-free cost
    # S-DDP lowers the speed, where the noise (~V^2) is generated (Fig. 6)
    assert np.mean(np.abs(sddp.x[:, 2])) < np.mean(np.abs(ddp.x[:, 2]))


def test_the_hessian_changes_the_path_not_the_answer():
    """S-DDP's answer is where dM/du vanishes with the noise model W fixed; no second derivative of
    the dynamics enters that condition, so the Gauss–Newton solver started at the exact solver's
    answer stops there at once, on the same controls, and the certificate accepts it."""
    prob = paper_problem(sigma=0.3, horizon=60, dt=0.1, K=4)
    exact = es.solve(prob, paper_guess(60), method="sddp", max_iterations=300)
    assert exact.converged, exact.status
    gn = es.solve(prob, exact.u, method="sddp", hessian="gauss-newton", max_iterations=5)
    assert gn.converged and gn.iterations <= 2, gn.status
    assert np.max(np.abs(gn.u - exact.u)) <= 1e-5 * (1 + np.max(np.abs(exact.u)))
    assert es.stationarity(prob, gn, method="sddp").certified


def test_failure_is_reported_not_nan():
    drift = lambda x, u: jnp.exp(40.0 * x) + u   # blows up from the first rollout
    prob = es.ControlProblem(system=es.StochasticSystem(drift=drift), running_cost=lambda x, u, t: x @ x + u @ u,
                             terminal_cost=lambda x: x @ x, x0=[30.0], dt=0.1, horizon=5)
    sol = es.solve(prob, np.zeros((5, 1)))
    assert not sol.converged and sol.status.startswith("failed")


def test_max_iterations_status():
    prob = paper_problem(sigma=0.3, horizon=200, dt=0.05, K=4)   # the shape of the small paper problem above
    sol = es.solve(prob, paper_guess(200), max_iterations=2)
    assert not sol.converged and "max_iterations" in sol.status and sol.iterations == 2
    assert np.all(np.isfinite(sol.K))


@pytest.mark.parametrize("make,n,p", [
    (lambda: es.models.single_integrator(3, 0.3, kind="control"), 3, 3),
    (lambda: es.models.double_integrator(2, 0.3, kind="state"), 4, 2),
    (lambda: es.models.diff_drive(0.1, 0.5, 0.2), 3, 2),
])
def test_builtin_model_derivatives_match_finite_differences(make, n, p):
    sys_ = make()
    rng = np.random.default_rng(0)
    x, u = rng.standard_normal(n), rng.standard_normal(p)
    for fn in (sys_.drift, sys_.diffusion_matrix):
        assert_jacobians_match_finite_differences(fn, x, u)
