"""The compiled S-DDP / DDP loop (§II, Algorithm 1): one iteration and the programs around it.

A solve is a ``lax.while_loop`` over a :class:`SolverState` (the nominal, mu, counters, a
status code and the history in fixed-length arrays). Each pass of the loop is one iteration,
built from pieces with one job each (as Crocoddyl splits its solver):

* the *direction* (:mod:`~ergodic_sddp.solver.direction`): backward pass -> k, K, Q_u, descent, curvature, V_xx;
* the *trial step* (:func:`~ergodic_sddp.solver.linesearch.backtrack`): closed-loop rollouts u = u_nom + a k + K (x - x_nom)
  judged by the merit below against the model a descent + a^2 curvature;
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
M_new - M_old <= armijo * (a descent + a^2 curvature), the quadratic model of the backward pass.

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
from .direction import Direction, Taylor, blank_direction, derivatives, direction, exact_direction, noise_rows
from .linesearch import steps_on
from .results import NOTES, IterationRecord, Status
from ..core.programs import jit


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
    delta: jnp.ndarray        # the adaptive factor of the mu updates (regularization.py)
    gauss_newton: jnp.ndarray  # Gauss–Newton steps still allowed where Q_uu is indefinite (_step_direction)
    exact_wait: jnp.ndarray   # iterations that go straight to Gauss–Newton before the exact pass is retried
    exact_backoff: jnp.ndarray  # the wait after the next failed exact pass (doubles, up to MAX_EXACT_WAIT)
    iteration: jnp.ndarray    # iterations done (= history entries written)
    status: jnp.ndarray       # a Status code; RUNNING while the loop goes on
    last_change: jnp.ndarray  # relative merit change of the last accepted step (inf before any)
    gradient: jnp.ndarray     # gradient norm at the nominal when last measured
    history: History
    taylor: Taylor            # derivatives along the current nominal (kept while it does not move)
    exact: Direction          # the last direction, when it ran at mu = 0 on the current nominal
    exact_valid: jnp.ndarray  # whether ``exact`` is that (then the final policy is not recomputed)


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


open_loop = jit(open_loop_impl)


# Far from a solution the exact expansion's pass fails on iterate after iterate (its value Hessian
# runs away backward along the horizon: on the benchmark problem at each of the first 12 iterates),
# and each failure cost a whole pass before the Gauss–Newton pass that is then taken. After a
# failure the next 1, 2, 4, ... (at most MAX_EXACT_WAIT) iterations go straight to Gauss–Newton;
# they take the step the solver would have taken wherever the exact pass would have failed again,
# and once it succeeds it runs every iteration until it fails again.
MAX_EXACT_WAIT = 8


def _step_direction(problem, state, settings, program):
    """The direction of the named expansion; where its Q_uu + mu I is not positive definite, the
    step of the first-order expansion (Gauss–Newton) at the same mu, for as long as those steps
    keep the model's promise (``state.gauss_newton``); while ``state.exact_wait`` > 0 that step
    without trying the named one. Returns it, whether it is the named expansion's (only a pass
    of the named expansion may stop the solve), whether the named pass ran, and the next
    (exact_wait, exact_backoff)."""
    def run(second, taylor):
        return direction(problem, state.xs, state.us, state.mu, settings.noise_in_expansion, program.structured, second,
                         program.free_noise_hessian, taylor=taylor)

    if not program.second_order:
        return run(False, state.taylor), jnp.array(True), jnp.array(True), (state.exact_wait, state.exact_backoff)
    first = state.taylor._replace(mean_hessian=None, noise_hessian=None, accumulator_hessian=None)
    # Two conditionals in a row, not one nested in the other: under vmap (solve_many) a conditional
    # on a batched predicate runs both branches, and this order runs two passes, as without the wait.
    skip = state.gauss_newton & (state.exact_wait > 0)
    named = jax.lax.cond(skip, lambda: blank_direction(state.xs, state.us, state.taylor),
                         lambda: run(True, state.taylor))
    use = ~skip & (named.exact_pd | ~state.gauss_newton)
    d = jax.lax.cond(use, lambda: named, lambda: run(False, first))
    after_failure = (state.exact_backoff, jnp.minimum(2 * state.exact_backoff, MAX_EXACT_WAIT))
    after_success = (jnp.zeros_like(state.exact_wait), jnp.ones_like(state.exact_backoff))
    wait = jax.tree_util.tree_map(lambda w, ok, bad: jnp.where(skip, w, jnp.where(named.exact_pd, ok, bad)),
                                  (state.exact_wait - 1, state.exact_backoff), after_success, after_failure)
    return d, use, ~skip, wait


# A direction whose model promises more than this many times the merit (plus one) cannot pass the
# line search even at its shortest step (2^-29 of it still promises 1e3 times the merit): its
# trials would only be computed to be refused.
INCREDIBLE = 1e12


def _usable(d, merit0):
    """Whether the line search is worth running: a solvable pass, a descent direction, and a
    predicted decrease that is not absurd. Far from a minimum the exact expansion's value Hessian
    can run away backwards along the horizon (predicted decreases of 1e+40 to 1e+283 were seen on
    the two-agent example); such an iteration is rejected and mu raised either way, and skipping
    its 30 trial rollouts changes nothing but the time."""
    credible = jnp.abs(d.descent) <= INCREDIBLE * (1.0 + jnp.abs(merit0))
    return d.ok & (d.descent < 0) & credible


def _search_or_skip(problem, state, d, merit0, noise_fn, settings, program, usable):
    """The line search when the direction is usable (Q_uu PD, a descent direction), else no step."""
    skip = lambda: (jnp.array(False), jnp.array(0.0), state.xs, state.us, state.cost, merit0)
    search = lambda: linesearch.backtrack(problem, state.xs, state.us, d, merit0, noise_fn, settings.armijo,
                                          settings.backtrack, program.max_backtracks)
    return jax.lax.cond(usable, search, skip)


class _Step(NamedTuple):
    """What the trial step of one iteration did."""
    moved: jnp.ndarray     # a step was accepted (the nominal changes)
    null: jnp.ndarray      # no step, but the model itself calls the decrease negligible
    alpha: jnp.ndarray     # the accepted step length (1 for a null step, 0 when rejected)
    ratio: jnp.ndarray     # actual / predicted merit decrease of the accepted step (1 otherwise)
    xs: jnp.ndarray
    us: jnp.ndarray
    cost: jnp.ndarray
    merit: jnp.ndarray


def _trial_step(problem, state, d, merit0, noise_fn, settings, program, usable) -> _Step:
    searched, alpha, xs, us, cost, merit = _search_or_skip(problem, state, d, merit0, noise_fn, settings, program,
                                                           usable)
    moved = usable & searched
    # No step realizes a decrease the model itself calls negligible: rounding, not a bad model,
    # so mu is not raised (it would only slow the next steps down); at a large mu only once
    # stationary, since there a tiny model decrease comes from mu, not from the gradient.
    small_mu = (state.mu <= settings.mu_min) | stopping.stationary(d, merit0, settings)
    null = ~moved & small_mu & stopping.nothing_to_gain(d, merit0, settings.decrease_tolerance)
    ratio = regularization.decrease_ratio(merit0 - merit, -d.model(alpha), merit0)
    return _Step(moved, null, jnp.where(moved, alpha, jnp.where(null, 1.0, 0.0)), jnp.where(moved, ratio, 1.0),
                 jnp.where(moved, xs, state.xs), jnp.where(moved, us, state.us),
                 jnp.where(moved, cost, state.cost), jnp.where(moved, merit, merit0))


def _status(state, d, merit0, step, mu_next, settings):
    stalled = step.null & ~stopping.stationary(d, merit0, settings)
    return jnp.where(mu_next >= settings.mu_max, int(Status.REGULARIZATION_LIMIT),
                     jnp.where(stalled, int(Status.STALLED),
                               jnp.where(state.iteration + 1 >= settings.max_iterations, int(Status.MAX_ITERATIONS),
                                         int(Status.RUNNING))))


def _iterate(problem, state, settings, program):
    """One iteration: direction, stopping test, trial step, regularization update, history."""
    d, named, tried, (exact_wait, exact_backoff) = _step_direction(problem, state, settings, program)
    noise_fn = noise_rows(problem, program.structured, settings.noise_in_expansion)
    cost0, T0 = nominal_terms(problem, state.xs, state.us, d.noise_hessian, noise_fn)
    merit0 = jnp.where(d.ok, cost0 + T0, cost0)  # a failed backward pass has no V_xx, hence no noise terms
    done = named & stopping.converged(d, merit0, state.mu, state.last_change, settings)
    step = _trial_step(problem, state, d, merit0, noise_fn, settings, program, _usable(d, merit0))
    mu_next, delta = regularization.next_mu(state.mu, state.delta, step.moved | step.null, step.alpha,
                                            settings.mu_min, step.ratio)
    # the kind of step (NOTES): a Newton step, a |Q_uu| step (of either pass), or one of the two Gauss–Newton cases
    how = jnp.where(~d.exact_pd, 4, jnp.where(named, 0, jnp.where(tried, 5, 6)))
    note = jnp.where(~d.ok, 1, jnp.where(step.null, 3, jnp.where(step.moved, how, 2)))
    change = jnp.where(step.moved, (merit0 - step.merit) / jnp.maximum(jnp.abs(merit0), 1e-300),
                       jnp.where(step.null, 0.0, state.last_change))
    i = state.iteration
    # a failed pass (Q_uu + mu I not positive definite) measured nothing: its Q_u is not reported
    gradient = jnp.where(d.ok, d.gradient_norm, jnp.nan)
    entry = (step.cost, step.merit, merit0, jnp.where(d.ok, -d.descent, 0.0), step.alpha, state.mu,
             step.moved | step.null, note, gradient)
    history = History(*(a.at[i % a.shape[0]].set(v) for a, v in zip(state.history, entry)))  # a ring
    # the derivatives of a nominal that did not move are kept: a retry costs one recursion
    taylor = jax.lax.cond(step.moved, lambda: derivatives(problem, step.xs, step.us, settings.noise_in_expansion,
                                                          program.structured, program.second_order),
                          lambda: state.taylor)
    # a Gauss–Newton step that the model over-promised (or none passed) ends their use: the
    # neglected curvature is large here, and the regularized exact steps do better
    gauss_newton = state.gauss_newton & (named | (step.moved & (step.ratio >= regularization.POOR)))
    exact_valid = named & d.ok & d.exact_pd & (state.mu == 0.0)
    # a rejected step's pass says nothing about the nominal (its V_x carried the huge steps that
    # failed): the gradient reported in the status stays the last one measured by a usable pass
    measured = d.ok & (step.moved | step.null)
    new = SolverState(xs=step.xs, us=step.us, cost=step.cost, mu=mu_next, delta=delta, gauss_newton=gauss_newton,
                      exact_wait=exact_wait, exact_backoff=exact_backoff,
                      iteration=i + 1, status=_status(state, d, merit0, step, mu_next, settings),
                      last_change=change, gradient=jnp.where(measured, d.gradient_norm, state.gradient),
                      history=history, taylor=taylor, exact=d,
                      exact_valid=exact_valid & ~step.moved)
    # The test passed at this nominal. Its Newton step is already computed, so it is taken when
    # the line search accepts it (near a solution it squares the error for free; an LQ problem
    # lands on its Riccati solution); otherwise the nominal is returned as it is.
    converged = jnp.array(int(Status.CONVERGED))
    stopped = _select(step.moved, new._replace(status=converged),
                      state._replace(status=converged, gradient=d.gradient_norm, exact_valid=exact_valid))
    return _select(done, stopped, new)


# The leaves that every candidate state of one iteration shares (the nominal after the trial step,
# its derivatives, the last direction): equal in the two states wherever the second one is picked.
_SHARED = ("xs", "us", "cost", "taylor", "exact")


def _select(pick, a: SolverState, b: SolverState) -> SolverState:
    """a where ``pick``, else b, for the leaves that differ; the shared leaves are a's (b's are equal
    wherever b is picked). Selecting those too would read and write all of their ~20 MB (the paper
    problem) for equal values, twice per iteration: a quarter of a rejected iteration's time."""
    strip = lambda s: s._replace(**{name: None for name in _SHARED})
    small = jax.tree_util.tree_map(lambda x, y: jnp.where(pick, x, y), strip(a), strip(b))
    return small._replace(**{name: getattr(a, name) for name in _SHARED})


def start_impl(problem, us, settings, program):
    xs, cost = open_loop_impl(problem, us)
    finite = jnp.isfinite(cost) & jnp.all(jnp.isfinite(xs))
    H = program.history_length
    zeros = jnp.zeros(H)
    history = History(zeros, zeros, zeros, zeros, zeros, zeros, jnp.zeros(H, bool), jnp.zeros(H, jnp.int32), zeros)
    status = jnp.where(~finite, int(Status.NONFINITE_START),
                       jnp.where(settings.max_iterations <= 0, int(Status.MAX_ITERATIONS), int(Status.RUNNING)))
    taylor = derivatives(problem, xs, us, settings.noise_in_expansion, program.structured, program.second_order)
    blank = blank_direction(xs, us, taylor)
    state = SolverState(xs=xs, us=us, cost=cost, mu=settings.mu_init, delta=1.0, gauss_newton=True, exact_wait=0,
                        exact_backoff=min(1, MAX_EXACT_WAIT), iteration=0,
                        status=status, last_change=jnp.inf, gradient=jnp.nan, history=history, taylor=taylor,
                        exact=blank, exact_valid=False)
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
    """Gains of the named expansion at mu = 0 if Q_uu is positive definite there, else at the
    smallest mu_min * 10^j that makes it so, and the predicted expected cost. When the last
    backward pass ran at mu = 0 on this nominal, its gains are those (no new pass)."""
    d, mu = exact_direction(problem, state.xs, state.us, settings.noise_in_expansion, program.structured,
                            program.second_order, program.free_noise_hessian, settings.mu_min, settings.mu_max,
                            taylor=state.taylor, known=(state.exact, state.exact_valid))
    cost, T = nominal_terms(problem, state.xs, state.us, d.noise_hessian,
                             noise_rows(problem, program.structured, settings.noise_in_expansion))
    return d.K, cost, cost + T, d.ok & d.exact_pd, mu


start = jit(start_impl, static_argnames=("program",))
advance = jit(advance_impl, static_argnames=("program",))
final_policy = jit(final_policy_impl, static_argnames=("program",))


@partial(jit, static_argnames=("program",))
def start_many(problems, us, settings, program):
    return jax.vmap(lambda p, u: start_impl(p, u, settings, program))(problems, us)


@partial(jit, static_argnames=("program",))
def advance_many(problems, states, settings, stop_at, program):
    return jax.vmap(lambda p, s: advance_impl(p, s, settings, stop_at, program))(problems, states)


@partial(jit, static_argnames=("program",))
def final_many(problems, states, settings, program):
    return jax.vmap(lambda p, s: final_policy_impl(p, s, settings, program))(problems, states)


def records(history, n, first=0) -> list:
    """History entries ``first + 1 .. n`` (numpy) as :class:`IterationRecord` s; the ring holds the
    last ``len(history.cost)`` of them."""
    return [record(i + 1, jax.tree_util.tree_map(lambda a: a[i % a.shape[0]], history)) for i in range(first, n)]


def record(iteration, h) -> IterationRecord:
    return IterationRecord(iteration=iteration, cost=float(h.cost), merit=float(h.merit),
                           merit_before=float(h.merit_before), expected_decrease=float(h.expected_decrease),
                           step=float(h.step), regularization=float(h.mu), accepted=bool(h.accepted),
                           note=NOTES[int(h.note)], gradient=float(h.gradient))
