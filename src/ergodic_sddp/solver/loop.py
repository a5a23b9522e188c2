"""The compiled S-DDP / DDP loop (§II, Algorithm 1): one iteration and the programs around it.

A solve is a ``lax.while_loop`` over a :class:`SolverState` (the nominal, mu, counters, a
status code and the history in fixed-length arrays). Each pass of the loop is one iteration,
built from pieces with one job each (as Crocoddyl splits its solver):

* the *direction* (:mod:`~ergodic_sddp.solver.direction`): backward pass -> k, K, Q_u, d1, d2, V_xx;
* the *trial step* (:func:`~ergodic_sddp.solver.linesearch.backtrack`): closed-loop rollouts u = u_nom + a k + K (x - x_nom)
  judged by the merit below against the model a (d1 + a d2 / 2);
* the *regularization policy* (:mod:`~ergodic_sddp.solver.regularization`), driven by the step length;
* the *stopping rule* (:mod:`~ergodic_sddp.solver.stopping`): unregularized gradient, mu <= mu_min and
  a settled merit.

Because the whole solve is one pure function of the problem's numbers, problems that share
shapes and functions share one compilation, and :func:`solve_many` runs a batch of them as one
``vmap``-ed program. DDP is the same code with the noise switched off (F = 0, §II).

Merit: the cost is an expectation (eq. 2), so a step is judged by the deterministic cost of the
closed-loop rollout plus the 1/2 T noise terms of eq. (10) along it, with V_xx of the current
backward pass (the nominal's merit uses the same V_xx, so the two compare):

    M(x, u) = sum_k l(x_k, u_k) dt + h(x_N) + 1/2 sum_k sum_i F_i(x_k, u_k)^T V_xx(k+1) F_i(x_k, u_k).

For DDP, M is the deterministic cost. A step size a = backtrack^j is accepted when
M_new - M_old <= armijo * a (d1 + a d2 / 2), the quadratic model of the backward pass.

The loop holds no host callback (a program with one is not stored by JAX's persistent cache,
:mod:`~ergodic_sddp.core.compile_cache`): the Python side (:mod:`~ergodic_sddp.solver.driver`)
runs it in chunks and reads the history between them.
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import linesearch, regularization, stopping
from .direction import direction, noise_rows
from .linesearch import steps_on
from .results import NOTES, IterationRecord, Status


class History(NamedTuple):
    cost: jnp.ndarray
    merit: jnp.ndarray
    merit_before: jnp.ndarray
    expected_decrease: jnp.ndarray
    step: jnp.ndarray
    mu: jnp.ndarray
    accepted: jnp.ndarray
    note: jnp.ndarray
    gradient: jnp.ndarray


class SolverState(NamedTuple):
    xs: jnp.ndarray           # (N+1, n) current nominal
    us: jnp.ndarray           # (N, p)
    cost: jnp.ndarray         # its deterministic cost
    mu: jnp.ndarray           # regularization for the next backward pass
    iteration: jnp.ndarray    # iterations done (= history entries written)
    status: jnp.ndarray       # a Status code; RUNNING while the loop goes on
    last_change: jnp.ndarray  # relative merit change of the last accepted step (inf before any)
    gradient: jnp.ndarray     # gradient norm at the nominal when last measured
    history: History


def nominal_terms(problem, xs, us, Vn, noise_fn):
    """Cost and 1/2 T terms of the current nominal (states known: a vmap, not a rollout)."""
    idx, on = jnp.arange(problem.horizon), steps_on(problem)
    costs = jnp.where(on, jax.vmap(problem.stage_cost)(xs[:-1], us, idx), 0.0)
    F = jax.vmap(noise_fn)(xs[:-1], us)
    T = 0.5 * jnp.sum(jnp.where(on, jnp.sum(F * jnp.einsum("kab,kbi->kai", Vn, F), axis=(1, 2)), 0.0))
    return jnp.sum(costs) + problem.final_cost(xs[-1]), T


def open_loop_impl(problem, us):
    def step(x, inp):
        u, idx, on = inp
        return jnp.where(on, problem.step_mean(x, u), x), (x, jnp.where(on, problem.stage_cost(x, u, idx), 0.0))

    xN, (xs, c) = jax.lax.scan(step, problem.initial_state, (us, jnp.arange(problem.horizon), steps_on(problem)))
    return jnp.concatenate([xs, xN[None]]), jnp.sum(c) + problem.final_cost(xN)


open_loop = jax.jit(open_loop_impl)


def _iterate(problem, state, settings, program):
    """One iteration: direction, stopping test, trial step, regularization update, history."""
    d = direction(problem, state.xs, state.us, state.mu, settings.noise_gain, program.structured,
                  program.second_order, program.free_noise_hessian)
    noise_fn = noise_rows(problem, program.structured, settings.noise_gain)
    cost0, T0 = nominal_terms(problem, state.xs, state.us, d.noise_hessian, noise_fn)
    merit0 = jnp.where(d.ok, cost0 + T0, cost0)  # a failed backward pass has no V_xx, hence no noise terms
    done = stopping.converged(d, merit0, state.mu, state.last_change, settings)
    searched, alpha, xs_n, us_n, cost_n, merit_n = linesearch.backtrack(
        problem, state.xs, state.us, d, merit0, noise_fn, settings.armijo, settings.backtrack, program.max_backtracks)
    moved = d.ok & searched
    # No step realizes a decrease the model itself calls negligible: rounding, not a bad model,
    # so mu is not raised (it would only slow the next steps down).
    # (at a large mu only once stationary: there a tiny model decrease comes from mu, not from the gradient)
    small_mu = (state.mu <= settings.mu_min) | stopping.stationary(d, merit0, settings)
    null = ~moved & small_mu & stopping.nothing_to_gain(d, merit0, settings.decrease_tolerance)
    accepted = moved | null
    step = jnp.where(moved, alpha, jnp.where(null, 1.0, 0.0))
    mu_next = regularization.next_mu(state.mu, accepted, step, settings.mu_min)
    note = jnp.where(~d.ok, 1, jnp.where(null, 3, jnp.where(moved, 0, 2)))
    cost = jnp.where(moved, cost_n, state.cost)
    merit = jnp.where(moved, merit_n, merit0)
    change = jnp.where(moved, (merit0 - merit_n) / jnp.maximum(jnp.abs(merit0), 1e-300),
                       jnp.where(null, 0.0, state.last_change))
    stalled = null & ~stopping.stationary(d, merit0, settings)
    i = state.iteration
    entry = (cost, merit, merit0, jnp.where(d.ok, -d.d1, 0.0), step, state.mu, accepted, note, d.gradient_norm)
    history = History(*(a.at[i].set(v) for a, v in zip(state.history, entry)))
    status = jnp.where(mu_next >= settings.mu_max, int(Status.REGULARIZATION_LIMIT),
                       jnp.where(stalled, int(Status.STALLED),
                                 jnp.where(i + 1 >= settings.max_iterations, int(Status.MAX_ITERATIONS),
                                           int(Status.RUNNING))))
    new = SolverState(xs=jnp.where(moved, xs_n, state.xs), us=jnp.where(moved, us_n, state.us), cost=cost,
                      mu=mu_next, iteration=i + 1, status=status, last_change=change, gradient=d.gradient_norm,
                      history=history)
    # A converged nominal is left as it is: the test passed before any step was taken.
    stopped = state._replace(status=jnp.array(int(Status.CONVERGED)), gradient=d.gradient_norm)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), stopped, new)


def start_impl(problem, us, settings, program):
    xs, cost = open_loop_impl(problem, us)
    finite = jnp.isfinite(cost) & jnp.all(jnp.isfinite(xs))
    H = program.history_length
    zeros = jnp.zeros(H)
    history = History(zeros, zeros, zeros, zeros, zeros, zeros, jnp.zeros(H, bool), jnp.zeros(H, jnp.int32), zeros)
    status = jnp.where(~finite, int(Status.NONFINITE_START),
                       jnp.where(settings.max_iterations <= 0, int(Status.MAX_ITERATIONS), int(Status.RUNNING)))
    state = SolverState(xs=xs, us=us, cost=cost, mu=settings.mu_init, iteration=0, status=status,
                        last_change=jnp.inf, gradient=jnp.nan, history=history)
    return _strong(state)


def _strong(state):
    """Every leaf strongly typed (int64/float64): the types the loop returns, so that the chunk
    compiled for the start state also serves every later chunk."""
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.result_type(a)), state)


def advance_impl(problem, state, settings, stop_at, program):
    """Iterate until the status is no longer RUNNING or ``stop_at`` iterations are done."""
    cond = lambda s: (s.status == int(Status.RUNNING)) & (s.iteration < stop_at)
    return _strong(jax.lax.while_loop(cond, lambda s: _iterate(problem, s, settings, program), state))


def final_policy_impl(problem, state, settings, program):
    """Gains of the same expansion the iterations used, at mu = 0 if Q_uu is positive definite there,
    else at the smallest mu_min * 10^j that makes it so; and the predicted expected cost."""

    def gains(mu):
        return direction(problem, state.xs, state.us, mu, settings.noise_gain, program.structured,
                         program.second_order, program.free_noise_hessian)

    def body(c):  # one traced backward pass (compile time grows with every copy)
        _, mu, _ = c
        nxt = jnp.where(mu < 0, 0.0, jnp.where(mu == 0.0, settings.mu_min, mu * regularization.FACTOR))
        return nxt, nxt, gains(nxt)

    blank = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(gains, 0.0))
    cond = lambda c: ~c[2].ok & (c[1] <= settings.mu_max)
    _, mu, d = jax.lax.while_loop(cond, body, (0.0, jnp.array(-1.0), blank))
    cost, T = nominal_terms(problem, state.xs, state.us, d.noise_hessian,
                             noise_rows(problem, program.structured, settings.noise_gain))
    return d.K, cost, cost + T, d.ok, mu


start = jax.jit(start_impl, static_argnames=("program",))
advance = jax.jit(advance_impl, static_argnames=("program",))
final_policy = jax.jit(final_policy_impl, static_argnames=("program",))


@partial(jax.jit, static_argnames=("program",))
def start_many(problems, us, settings, program):
    return jax.vmap(lambda p, u: start_impl(p, u, settings, program))(problems, us)


@partial(jax.jit, static_argnames=("program",))
def advance_many(problems, states, settings, stop_at, program):
    return jax.vmap(lambda p, s: advance_impl(p, s, settings, stop_at, program))(problems, states)


@partial(jax.jit, static_argnames=("program",))
def final_many(problems, states, settings, program):
    return jax.vmap(lambda p, s: final_policy_impl(p, s, settings, program))(problems, states)


def records(history, n, first=0) -> list:
    """History entries ``first + 1 .. n`` (numpy) as :class:`IterationRecord` s."""
    return [record(i + 1, jax.tree_util.tree_map(lambda a: a[i], history)) for i in range(first, n)]


def record(iteration, h) -> IterationRecord:
    return IterationRecord(iteration=iteration, cost=float(h.cost), merit=float(h.merit),
                           merit_before=float(h.merit_before), expected_decrease=float(h.expected_decrease),
                           step=float(h.step), regularization=float(h.mu), accepted=bool(h.accepted),
                           note=NOTES[int(h.note)], gradient=float(h.gradient))
