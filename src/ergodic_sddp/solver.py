"""S-DDP and DDP with an Armijo line search (§II, Algorithm 1).

One compiled function per solver iteration (:func:`_iteration`): derivatives along the
nominal, the backward pass, and the backtracking line search as a ``lax.while_loop``.
The Python loop around it only handles regularization and stopping, and records the
history. Compilation is cached across solves of problems with the same shapes and
functions (problems are pytrees, their numbers are traced).

DDP is the same code with the noise switched off (F = 0, §II: "deterministic dynamics
can be considered by removing the diffusion vector fields").

Merit (docs/decisions.md, "S-DDP line search"): the cost is an expectation (eq. 2), so a
step is judged by the deterministic cost of the closed-loop rollout plus the 1/2 T
noise terms of eq. (10) accumulated along it, with V_xx from the current backward pass:

    M(x, u) = sum_k l(x_k, u_k) dt + h(x_N) + 1/2 sum_k sum_i F_i(x_k, u_k)^T V_xx(k+1) F_i(x_k, u_k).

For DDP, M is the deterministic cost. Armijo test of Algorithm 1 with the first-order
model: accept step size a = beta^j when M_new <= M_old + c a sum_k k^T Q_u.

Regularization (Levenberg–Marquardt on Q_uu): mu starts at ``mu_init``; when a Q_uu + mu I
is not positive definite or no step size passes the test, mu <- max(mu_min, mu * rho)
with rho growing geometrically (rho <- max(rho0, rho * rho0), rho0 = 2; Tassa et al. 2012);
after an accepted step rho <- min(1/rho0, rho / rho0) and mu <- mu * rho, set to 0 below mu_min.
"""
from __future__ import annotations

import dataclasses
import time
from functools import partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import as_float_array, choice, positive_float, positive_int
from .backward import dense_backward, noise_rows, structured_backward
from .linesearch import trial_rollout

METHODS = ("sddp", "ddp")
BACKWARDS = ("auto", "structured", "dense")


@dataclasses.dataclass(frozen=True)
class IterationRecord:
    """One solver iteration (Crocoddyl-style log line)."""

    iteration: int
    cost: float             # deterministic cost of the nominal after the iteration
    merit: float            # expected-cost merit after the iteration
    merit_before: float     # merit of the previous nominal, same V_xx (so the two compare)
    expected_decrease: float  # -sum k^T Q_u (first-order model decrease for a full step)
    step: float             # accepted step size (0 when rejected)
    regularization: float   # mu used in the backward pass
    accepted: bool
    note: str = ""          # why a rejected iteration was rejected


@dataclasses.dataclass(frozen=True)
class Solution:
    """Result of :func:`solve`. Arrays are numpy.

    Attributes:
        x: (N+1, n) nominal states; u: (N, p) nominal controls; K: (N, p, n) gains.
            The policy (eq. 9) is ``u = u[k] + K[k] @ (x - x[k])``.
        cost: deterministic cost of the nominal.
        expected_cost: predicted expected cost of the policy: cost + 1/2 sum_k T_k (eq. 10);
            for DDP the noise-free value (= cost).
        iterations, converged, status: how the solve ended; ``status`` says why.
        history: list of :class:`IterationRecord`.
        method: "sddp" or "ddp"; solve_seconds: wall time of the solve (compilation included).
    """

    x: np.ndarray
    u: np.ndarray
    K: np.ndarray
    cost: float
    expected_cost: float
    iterations: int
    converged: bool
    status: str
    history: list
    method: str
    solve_seconds: float

    def save(self, path, **arrays) -> None:
        """Every field, history included, to ``path`` (.npz, no pickle; ``es.load_solution`` reads it)."""
        from .solution_io import save_solution
        save_solution(self, path, **arrays)


class _IterationOut(NamedTuple):
    xs: jnp.ndarray
    us: jnp.ndarray
    cost: jnp.ndarray
    merit: jnp.ndarray
    merit_before: jnp.ndarray
    step: jnp.ndarray
    accepted: jnp.ndarray
    backward_ok: jnp.ndarray
    descent: jnp.ndarray
    max_feedforward: jnp.ndarray


def _rollout_terms(problem, xs_nom, us_nom, k, K, Vn, alpha, noise_fn):
    """Closed-loop deterministic rollout u = u_nom + alpha k + K (x - x_nom); cost and 1/2 T terms."""
    trial = trial_rollout(problem, xs_nom, us_nom, k, K, Vn, alpha, noise_fn)
    return trial.xs, trial.us, trial.cost, trial.noise


def _nominal_terms(problem, xs, us, Vn, noise_fn):
    """Cost and 1/2 T terms of the current nominal (states known: a vmap, not a rollout)."""
    idx = jnp.arange(problem.horizon)
    costs = jax.vmap(problem.stage_cost)(xs[:-1], us, idx)
    F = jax.vmap(noise_fn)(xs[:-1], us)
    T = 0.5 * jnp.sum(F * jnp.einsum("kab,kbi->kai", Vn, F))
    return jnp.sum(costs) + problem.final_cost(xs[-1]), T


def _backward(problem, xs, us, mu, noise_gain, structured, second_order):
    fn = structured_backward if structured else dense_backward
    return fn(problem, xs, us, mu, noise_gain, second_order)


@partial(jax.jit, static_argnames=("structured", "second_order", "max_backtracks"))
def _iteration(problem, xs, us, mu, noise_gain, armijo, backtrack, structured, second_order, max_backtracks):
    bw = _backward(problem, xs, us, mu, noise_gain, structured, second_order)
    noise_fn = noise_rows(problem, structured, noise_gain)
    cost0, T0 = _nominal_terms(problem, xs, us, bw.noise_hessian, noise_fn)
    merit0 = cost0 + T0

    def trial(j):
        alpha = backtrack**j
        xs_n, us_n, cost, T = _rollout_terms(problem, xs, us, bw.k, bw.K, bw.noise_hessian, alpha, noise_fn)
        merit = cost + T
        ok = jnp.isfinite(merit) & jnp.all(jnp.isfinite(xs_n)) & (merit <= merit0 + armijo * alpha * bw.descent)
        return xs_n, us_n, cost, merit, ok

    def cond(state):
        j, accepted = state[0], state[1]
        return (~accepted) & (j < max_backtracks) & bw.ok & (bw.descent < 0)

    def body(state):
        j = state[0]
        xs_n, us_n, cost, merit, ok = trial(j)
        return (j + 1, ok, xs_n, us_n, cost, merit)

    init = (jnp.array(0), jnp.array(False), xs, us, cost0, merit0)
    j, accepted, xs_n, us_n, cost, merit = jax.lax.while_loop(cond, body, init)
    # A rejected iteration keeps the current nominal (and reports its numbers, not the trial's).
    xs_n, us_n = jnp.where(accepted, xs_n, xs), jnp.where(accepted, us_n, us)
    cost, merit = jnp.where(accepted, cost, cost0), jnp.where(accepted, merit, merit0)
    step = jnp.where(accepted, backtrack ** (j - 1), 0.0)
    max_ff = jnp.max(jnp.abs(bw.k)) / (jnp.max(jnp.abs(us)) + 1.0)
    return _IterationOut(xs_n, us_n, cost, merit, merit0, step, accepted, bw.ok, bw.descent, max_ff)


@partial(jax.jit, static_argnames=("structured", "second_order"))
def _final_policy(problem, xs, us, mu, noise_gain, structured, second_order):
    # Gains and V_xx of the same expansion the iterations used, so that expected_cost
    # is the merit the solver minimized.
    bw = _backward(problem, xs, us, mu, noise_gain, structured, second_order)
    cost, T = _nominal_terms(problem, xs, us, bw.noise_hessian, noise_rows(problem, structured, noise_gain))
    return bw.K, cost, cost + T, bw.ok


@jax.jit
def _open_loop(problem, us):
    def step(x, inp):
        u, idx = inp
        return problem.step_mean(x, u), (x, problem.stage_cost(x, u, idx))

    xN, (xs, c) = jax.lax.scan(step, problem.initial_state, (us, jnp.arange(problem.horizon)))
    return jnp.concatenate([xs, xN[None]]), jnp.sum(c) + problem.final_cost(xN)


def rollout(problem, u):
    """Deterministic (noise-free) rollout of a control sequence ``u`` (N, p).

    Returns:
        x: (N+1, n) states and the cost J = sum_k l(x_k, u_k, k dt) dt + h(x_N).
    """
    u = _check_controls(problem, u)
    xs, cost = _open_loop(problem, jnp.asarray(u))
    return np.asarray(xs), float(cost)


def _check_controls(problem, u):
    u = as_float_array(u, "u_init", ndim=2)
    if u.shape[0] != problem.horizon:
        raise ValueError(f"u_init: expected shape (horizon={problem.horizon}, p), got {u.shape}")
    p_expected = getattr(problem, "control_dim", None)
    if p_expected is not None and u.shape[1] != p_expected:
        raise ValueError(f"u_init: expected {p_expected} control inputs per step (R is {p_expected}x{p_expected}), "
                         f"got shape {u.shape}")
    bounds = getattr(problem, "control_bounds", None)
    if bounds is not None and bounds[0].shape[0] != u.shape[1]:
        raise ValueError(f"control_bounds: have {bounds[0].shape[0]} entries but u_init has {u.shape[1]} inputs")
    x0 = problem.initial_state
    try:
        f = jax.eval_shape(problem.drift, x0, jnp.asarray(u[0]))
        F = jax.eval_shape(problem.diffusion, x0, jnp.asarray(u[0]))
    except Exception as exc:  # user functions: report which one failed and with which shapes
        raise ValueError(f"drift/diffusion: evaluating at x of shape {x0.shape} and u of shape {u[0].shape} "
                         f"failed: {exc}") from exc
    if f.shape != x0.shape:
        raise ValueError(f"drift: f(x, u) must return shape {x0.shape} (the state), got {f.shape}")
    if len(F.shape) != 2 or F.shape[0] != x0.shape[0]:
        raise ValueError(f"diffusion: F(x, u) must return shape ({x0.shape[0]}, m), got {F.shape}")
    return u


def _structured_choice(problem, backward):
    choice(backward, "backward", BACKWARDS)
    has = problem.block_form() is not None
    if backward == "structured" and not has:
        raise ValueError("backward: 'structured' needs a problem that declares a block form "
                         "(e.g. ErgodicProblem); use 'dense' or 'auto'")
    return has if backward == "auto" else backward == "structured"


def solve(problem, u_init, method: str = "sddp", *, max_iterations: int = 500, tolerance: float = 1e-6,
          decrease_tolerance: float = 1e-12, gradient_tolerance: float = 1e-9, armijo: float = 1e-4,
          backtrack: float = 0.5, max_backtracks: int = 30, mu_init: float = 0.0, mu_min: float = 1e-6,
          mu_max: float = 1e10, backward: str = "auto", second_order: bool = True,
          callback: Callable | None = None,
          verbose: bool = False) -> Solution:
    """Solve ``problem`` by S-DDP (``method="sddp"``) or DDP (``"ddp"``) from ``u_init`` (N, p).

    Expansion: ``second_order=True`` (default) adds the convexified (|H|)
    second-order dynamics terms V'_x . f_(xu)(xu) to the Q-function (see
    ``backward._convexify``); on the ergodic problem the z dynamics G(chi) are strongly
    curved and the first-order expansion of eq. (4) (``second_order=False``, the paper's
    literal algorithm, iLQR-like) takes step sizes of 1/16–1/32 and many more iterations.
    For linear dynamics the two are identical.

    Stopping (any one means converged): relative merit change of an accepted step and
    the relative first-order predicted decrease both below ``tolerance``; first-order expected decrease below ``decrease_tolerance * (1 + |merit|)``;
    largest feedforward step below ``gradient_tolerance * (1 + max|u|)``. Otherwise the solve
    ends at ``max_iterations`` or when mu exceeds ``mu_max`` (``status`` says which).
    """
    choice(method, "method", METHODS)
    positive_int(max_iterations, "max_iterations", minimum=0)
    for name, value in (("tolerance", tolerance), ("decrease_tolerance", decrease_tolerance),
                        ("gradient_tolerance", gradient_tolerance), ("mu_min", mu_min), ("mu_max", mu_max)):
        positive_float(value, name)
    positive_float(mu_init, "mu_init", allow_zero=True)
    if not 0 < armijo < 1:
        raise ValueError(f"armijo: must be in (0, 1), got {armijo}")
    if not 0 < backtrack < 1:
        raise ValueError(f"backtrack: must be in (0, 1), got {backtrack}")
    u = _check_controls(problem, u_init)
    if problem.control_bounds is not None:  # start inside the box
        lo, hi = (np.asarray(b) for b in problem.control_bounds)
        u = np.clip(u, lo, hi)
    structured = _structured_choice(problem, backward)
    noise_gain = 1.0 if method == "sddp" else 0.0
    start = time.perf_counter()

    xs, cost = _open_loop(problem, jnp.asarray(u))
    us = jnp.asarray(u)
    if not (np.isfinite(float(cost)) and bool(jnp.all(jnp.isfinite(xs)))):
        return _failed(problem, xs, us, method, start, "failed: the rollout of u_init is not finite")

    mu, rho, rho0 = float(mu_init), 1.0, 2.0
    history, status, converged = [], None, False
    for it in range(1, max_iterations + 1):
        out = _iteration(problem, xs, us, mu, noise_gain, armijo, backtrack, structured, bool(second_order),
                         max_backtracks)
        descent = float(out.descent)
        if bool(out.backward_ok) and descent >= -decrease_tolerance * (1 + abs(float(out.merit_before))):
            status, converged = "converged: expected decrease below tolerance", True
            break
        if bool(out.backward_ok) and float(out.max_feedforward) < gradient_tolerance:
            status, converged = "converged: feedforward step below gradient tolerance", True
            break
        if not (bool(out.backward_ok) and bool(out.accepted)):
            rho = max(rho0, rho * rho0)
            mu = max(mu_min, mu * rho)
            history.append(_record(it, out, mu, accepted=False))
            if mu > mu_max:
                why = "Q_uu not positive definite" if not bool(out.backward_ok) else "no step size decreased the merit"
                status = f"failed: regularization exceeded mu_max={mu_max:g} ({why})"
                break
            continue
        record = _record(it, out, mu, accepted=True)
        history.append(record)
        if callback is not None:
            callback(record)
        if verbose:
            print(f"iter {it:4d}  cost {record.cost:.8e}  merit {record.merit:.8e}  "
                  f"dec {record.expected_decrease:.2e}  step {record.step:.3g}  mu {mu:.2e}")
        rel = (float(out.merit_before) - float(out.merit)) / max(abs(float(out.merit_before)), 1e-300)
        xs, us = out.xs, out.us
        rho = min(1.0 / rho0, rho / rho0)
        mu = mu * rho if mu * rho >= mu_min else 0.0
        predicted = -descent / max(abs(float(out.merit_before)), 1e-300)
        if rel < tolerance and predicted < tolerance:
            status, converged = (f"converged: relative merit change {rel:.2e} and predicted decrease "
                                 f"{predicted:.2e} < tolerance {tolerance:g}"), True
            break
    if status is None:
        status = f"max_iterations={max_iterations} reached before convergence"

    K, cost, expected, ok = _final_policy(problem, xs, us, 0.0, noise_gain, structured, bool(second_order))
    if not bool(ok):  # the exact Q_uu is indefinite at the optimum: report the regularized gains
        K, cost, expected, ok = _final_policy(problem, xs, us, max(mu, mu_min), noise_gain, structured,
                                               bool(second_order))
    sol = Solution(x=np.asarray(xs), u=np.asarray(us), K=np.asarray(K), cost=float(cost),
                   expected_cost=float(expected), iterations=len(history), converged=converged,
                   status=status, history=history, method=method, solve_seconds=time.perf_counter() - start)
    if not (np.isfinite(sol.cost) and np.isfinite(sol.expected_cost) and np.all(np.isfinite(sol.K))):
        return dataclasses.replace(sol, converged=False, status=f"failed: non-finite result ({status})")
    return sol


def _record(it, out, mu, accepted):
    ok = bool(out.backward_ok)
    note = "" if accepted else ("Q_uu not positive definite" if not ok else "no step size decreased the merit")
    # a failed backward pass has no V_xx, hence no noise terms: report the cost as the merit
    merit = float(out.merit) if ok else float(out.cost)
    before = float(out.merit_before) if ok else float(out.cost)
    return IterationRecord(iteration=it, cost=float(out.cost), merit=merit, merit_before=before,
                           expected_decrease=-float(out.descent) if ok else 0.0, step=float(out.step),
                           regularization=float(mu), accepted=accepted, note=note)


def _failed(problem, xs, us, method, start, status):
    n, p = xs.shape[1], us.shape[1]
    return Solution(x=np.asarray(xs), u=np.asarray(us), K=np.zeros((problem.horizon, p, n)),
                    cost=float("nan"), expected_cost=float("nan"), iterations=0, converged=False, status=status,
                    history=[], method=method, solve_seconds=time.perf_counter() - start)
