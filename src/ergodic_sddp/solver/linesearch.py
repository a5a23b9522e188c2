"""The trial step of an iteration: closed-loop rollouts and the backtracking line search.

:func:`backtrack` is the solver's search: a = 1, beta, beta^2, ... until the merit passes the
test against the quadratic model. :func:`trial_rollouts` and :func:`first_accepted` evaluate
several step sizes as one batch instead (measured in ``bench``; see below).

A backtracking search (Algorithm 1) tries a = 1, beta, beta^2, ... one after the other, each
a sequential closed-loop rollout of N steps. The rollouts for different step sizes are
independent, so they can run as one ``vmap`` over the step sizes: one pass of N steps whose
operations work on a batch of candidates instead of N steps per candidate. On a GPU, or
whenever the search backtracks several times, that saves sequential steps; on the CPU the
batch costs more than the first candidate alone (BENCHMARKS.md measures both).

The trial step (the same as the solver's): u = clip(u_nom + a k + K (x - x_nom)), x' =
step_mean(x, u), and the merit cost + 1/2 sum_k sum_i F_i(x_k, u_k)^T V_xx(k+1) F_i(x_k, u_k)
with ``noise_hessian`` from the backward pass on the rows ``noise_fn`` covers.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .backward import step_mask
from .linalg import SMALL_STATE, small_dot


class Trials(NamedTuple):
    xs: jnp.ndarray  # (A, N+1, n) states of each candidate's rollout
    us: jnp.ndarray  # (A, N, p) its applied inputs
    cost: jnp.ndarray  # (A,) deterministic cost
    merit: jnp.ndarray  # (A,) cost + noise
    noise: jnp.ndarray  # (A,) the 1/2 T noise terms summed along the rollout


def steps_on(problem):
    """(N,) bool: the steps that happen (all but a padded horizon's padding, backward.step_mask)."""
    mask = step_mask(problem)
    return jnp.ones(problem.horizon, bool) if mask is None else mask


def trial_rollout(problem, xs_nom, us_nom, k, K, noise_hessian, alpha, noise_fn) -> Trials:
    """The closed-loop rollout of one step size ``alpha``: states, inputs, cost and merit.

    Padding steps (a re-plan padded to a fixed horizon) keep the state and cost nothing."""

    small = lambda size: small_dot if size <= SMALL_STATE else jnp.matmul
    dot, dot_noise = small(xs_nom.shape[1]), small(noise_hessian.shape[1])

    def step(x, inp):
        xb, ub, kk, KK, V, idx, on = inp
        u = problem.clip_control(ub + alpha * kk + dot(KK, x - xb))
        F = noise_fn(x, u)
        c, T = problem.stage_cost(x, u, idx), 0.5 * jnp.sum(F * dot_noise(V, F))
        return jnp.where(on, problem.step_mean(x, u), x), (x, u, jnp.where(on, c, 0.0), jnp.where(on, T, 0.0))

    if step_mask(problem) is not None:  # padding steps branched past (k = 0 and K = 0 there)
        full = step

        def step(x, inp):
            hold = lambda x, inp: (x, (x, problem.clip_control(inp[1]), jnp.zeros(()), jnp.zeros(())))
            return jax.lax.cond(inp[-1], full, hold, x, inp)

    idx = jnp.arange(problem.horizon)
    xN, (xs, us, c, T) = jax.lax.scan(
        step, problem.initial_state, (xs_nom[:-1], us_nom, k, K, noise_hessian, idx, steps_on(problem))
    )
    cost = jnp.sum(c) + problem.final_cost(xN)
    return Trials(jnp.concatenate([xs, xN[None]]), us, cost, cost + jnp.sum(T), jnp.sum(T))


def backtrack(problem, xs, us, d, merit0, noise_fn, armijo, shrink, max_backtracks):
    """Backtracking from a = 1 until M_new - M_old <= armijo * d.model(a).

    Returns (accepted, a, states, inputs, cost, merit) of the accepted trial (the last one tried
    when none passed)."""

    def trial(alpha):
        t = trial_rollout(problem, xs, us, d.k, d.K, d.noise_hessian, alpha, noise_fn)
        ok = jnp.isfinite(t.merit) & jnp.all(jnp.isfinite(t.xs)) & (t.merit - merit0 <= armijo * d.model(alpha))
        return t.xs, t.us, t.cost, t.merit, ok

    def cond(c):
        return (~c[1]) & (c[0] < max_backtracks)

    def body(c):
        j = c[0]
        alpha = shrink**j
        xs_n, us_n, cost, merit, ok = trial(alpha)
        return (j + 1, ok, alpha, xs_n, us_n, cost, merit)

    init = (jnp.array(0), jnp.array(False), jnp.array(0.0), xs, us, jnp.array(0.0), merit0)
    _, accepted, alpha, xs_n, us_n, cost, merit = jax.lax.while_loop(cond, body, init)
    return accepted, alpha, xs_n, us_n, cost, merit


def trial_rollouts(problem, xs_nom, us_nom, k, K, noise_hessian, alphas, noise_fn) -> Trials:
    """:func:`trial_rollout` for every entry of ``alphas`` (shape (A,)) in one batched call."""
    one = lambda a: trial_rollout(problem, xs_nom, us_nom, k, K, noise_hessian, a, noise_fn)
    return jax.vmap(one)(jnp.asarray(alphas))


def first_accepted(trials: Trials, alphas, merit0, descent, armijo, curvature=0.0):
    """Index of the first candidate (in the order of ``alphas``, largest step first for a
    backtracking search) with a finite rollout whose merit passes merit <= merit0 + armijo *
    predicted, and whether there is one; the same choice as trying them one after the other.

    predicted = a descent + a^2 curvature: with the default ``curvature=0`` the first-order
    Armijo test of Algorithm 1; with ``curvature`` = BackwardResult.curvature (1/2 sum k^T Q_uu k)
    the quadratic model of the backward pass (``Direction.model``), which Crocoddyl accepts against.
    """
    a = jnp.asarray(alphas)
    finite = jnp.isfinite(trials.merit) & jnp.all(jnp.isfinite(trials.xs), axis=(1, 2))
    ok = finite & (trials.merit <= merit0 + armijo * (a * descent + a**2 * curvature))
    return jnp.argmax(ok), jnp.any(ok)
