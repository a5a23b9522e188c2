"""The compiled S-DDP / DDP loop (§II, Algorithm 1): one iteration and the programs around it.

A solve is a ``lax.while_loop`` over a :class:`SolverState`. One iteration (:func:`_iterate`) is
the split Crocoddyl's solvers use:

1. *direction* (:func:`~ergodic_sddp.solver.direction.regularized_direction`): a backward pass
   with the value Hessian regularized by mu (backward.py); where a pass is not positive
   definite or not bounded, mu is raised and the pass retried within the same iteration;
2. *stopping test* (:mod:`~ergodic_sddp.solver.stopping`) at the nominal;
3. *trial step* (:func:`_try_step`): the backtracking line search on the merit against the
   quadratic model a descent + a^2 curvature (:func:`~ergodic_sddp.solver.linesearch.backtrack`);
4. *mu update* (:func:`~ergodic_sddp.solver.regularization.next_mu`) from the step length and
   how well the model predicted it; what happened is an :class:`~ergodic_sddp.solver.results.Outcome`.

Merit: the cost is an expectation (eq. 2), so a step is judged by the deterministic cost of the
closed-loop rollout plus the 1/2 T noise terms of eq. (10) along it, with the nominal's noise
model W (backward.with_noise_model), which mu does not change:

    M(x, u) = sum_k l(x_k, u_k) dt + h(x_N) + 1/2 sum_k sum_i F_i(x_k, u_k)^T W(k+1) F_i(x_k, u_k).

For DDP, M is the deterministic cost. Because the whole solve is one pure function of the
problem's numbers, problems that share shapes and functions share one compilation, and
``solve_many`` runs a batch of them as one ``vmap``-ed program. The loop holds no host callback
(a program with one is not stored by JAX's persistent cache): the Python side
(:mod:`~ergodic_sddp.solver.driver`) runs it in chunks and reads the history between them.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import linesearch, regularization, stopping
from .direction import Direction, Taylor, derivatives, direction, exact_direction, noise_rows, regularized_direction
from .linesearch import steps_on
from .results import IterationRecord, Outcome, Status
from ..core.programs import jit


class History(NamedTuple):
    cost: jnp.ndarray
    merit: jnp.ndarray
    merit_before: jnp.ndarray
    expected_decrease: jnp.ndarray
    step: jnp.ndarray
    mu: jnp.ndarray
    outcome: jnp.ndarray
    gradient: jnp.ndarray
    passes: jnp.ndarray


class SolverState(NamedTuple):
    xs: jnp.ndarray  # (N+1, n) current nominal
    us: jnp.ndarray  # (N, p)
    cost: jnp.ndarray  # its deterministic cost
    mu: jnp.ndarray  # regularization the next backward pass starts from
    delta: jnp.ndarray  # the adaptive factor of the mu updates (regularization.py)
    iteration: jnp.ndarray  # iterations done (= history entries written)
    status: jnp.ndarray  # a Status code; RUNNING while the loop goes on
    last_change: jnp.ndarray  # relative merit change of the last accepted step (inf before any)
    gradient: jnp.ndarray  # the merit's gradient norm at the nominal (NaN before the first pass)
    history: History  # a ring of the last Program.history_length iterations
    taylor: Taylor  # derivatives (and noise model) along the nominal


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


def _merit(problem, state, settings, program):
    """The nominal's merit: its cost plus the 1/2 T terms with its noise model (DDP: the cost)."""
    if not program.noisy:
        return state.cost
    noise_fn = noise_rows(problem, program.structured, settings.noise_in_expansion)
    _, T = nominal_terms(problem, state.xs, state.us, state.taylor.noise_model, noise_fn)
    return state.cost + T


def _credible(d: Direction, merit) -> Direction:
    """``d`` counted as failed when its model promises more than 1e12 times the merit (plus one):
    no step of the line search could realize that, the value recursion has run away."""
    credible = jnp.abs(d.descent) <= 1e12 * (1.0 + jnp.abs(merit))
    return d._replace(ok=d.ok & credible, exact_pd=d.exact_pd & credible)


class _Step(NamedTuple):
    """What the trial step of one iteration did."""

    moved: jnp.ndarray  # a step was accepted (the nominal changes)
    null: jnp.ndarray  # no step, but the model itself calls the decrease negligible
    alpha: jnp.ndarray  # the accepted step length (1 for a null step, 0 when rejected)
    ratio: jnp.ndarray  # actual / predicted merit decrease of the accepted step (1 otherwise)
    xs: jnp.ndarray
    us: jnp.ndarray
    cost: jnp.ndarray
    merit: jnp.ndarray


def _try_step(problem, state, d, merit0, mu, settings, program) -> _Step:
    """The line search along ``d`` when it is a descent direction, else no step."""
    noise_fn = noise_rows(problem, program.structured, settings.noise_in_expansion)
    usable = d.ok & (d.descent < 0)
    skip = lambda: (jnp.array(False), jnp.array(0.0), state.xs, state.us, state.cost, merit0)
    search = lambda: linesearch.backtrack(
        problem, state.xs, state.us, d, merit0, noise_fn, settings.armijo, settings.backtrack, program.max_backtracks
    )
    searched, alpha, xs, us, cost, merit = jax.lax.cond(usable, search, skip)
    moved = usable & searched
    # No step realizes a decrease the model itself calls negligible: rounding, not a bad model,
    # so mu is not raised; at a large mu only once stationary (a tiny decrease then comes from
    # mu, not from the gradient).
    small_mu = (mu <= settings.mu_min) | stopping.stationary(d, merit0, settings)
    null = ~moved & small_mu & stopping.nothing_to_gain(d, merit0, settings.decrease_tolerance)
    ratio = regularization.decrease_ratio(merit0 - merit, -d.model(alpha), merit0)
    return _Step(
        moved,
        null,
        jnp.where(moved, alpha, jnp.where(null, 1.0, 0.0)),
        jnp.where(moved, ratio, 1.0),
        jnp.where(moved, xs, state.xs),
        jnp.where(moved, us, state.us),
        jnp.where(moved, cost, state.cost),
        jnp.where(moved, merit, merit0),
    )


def _outcome(d, mu, step):
    return jnp.where(
        ~d.ok,
        int(Outcome.PASS_FAILED),
        jnp.where(
            step.null,
            int(Outcome.NOTHING_TO_GAIN),
            jnp.where(
                ~step.moved,
                int(Outcome.NO_DECREASE),
                jnp.where(mu == 0.0, int(Outcome.NEWTON_STEP), int(Outcome.REGULARIZED_STEP)),
            ),
        ),
    )


def _status(state, d, merit0, step, taylor, settings):
    stalled = step.null & ~stopping.stationary(d, merit0, settings)
    code = jnp.where(state.iteration + 1 >= settings.max_iterations, int(Status.MAX_ITERATIONS), int(Status.RUNNING))
    code = jnp.where(stalled, int(Status.STALLED), code)
    code = jnp.where(jnp.asarray(taylor.noise_model_ok), code, int(Status.NOISE_MODEL))
    return jnp.where(d.ok, code, int(Status.REGULARIZATION_LIMIT))


def _iterate(problem, state, settings, program):
    """One iteration: direction (with its retries), stopping test, trial step, mu update, history."""
    merit0 = _merit(problem, state, settings, program)
    pass_at = lambda mu: _credible(
        direction(
            problem, state.xs, state.us, mu, settings.noise_in_expansion, program.pass_shape, taylor=state.taylor
        ),
        merit0,
    )
    found = regularized_direction(pass_at, state.mu, state.delta, settings.mu_min, settings.mu_max)
    d, mu = found.direction, found.mu
    done = stopping.converged(d, merit0, mu, state.last_change, settings)
    step = _try_step(problem, state, d, merit0, mu, settings, program)
    mu_next, delta = regularization.next_mu(
        mu, found.delta, step.moved | step.null, step.alpha, settings.mu_min, step.ratio
    )
    change = jnp.where(
        step.moved,
        (merit0 - step.merit) / jnp.maximum(jnp.abs(merit0), 1e-300),
        jnp.where(step.null, 0.0, state.last_change),
    )
    i = state.iteration
    entry = History(
        step.cost,
        step.merit,
        merit0,
        jnp.where(d.ok, -d.descent, 0.0),
        step.alpha,
        mu,
        _outcome(d, mu, step),
        d.gradient_norm,
        found.passes,
    )
    history = jax.tree_util.tree_map(lambda a, v: a.at[i % a.shape[0]].set(v), state.history, entry)  # a ring
    taylor = jax.lax.cond(
        step.moved, lambda: _derivatives(problem, step.xs, step.us, settings, program), lambda: state.taylor
    )
    new = SolverState(
        xs=step.xs,
        us=step.us,
        cost=step.cost,
        mu=mu_next,
        delta=delta,
        iteration=i + 1,
        status=_status(state, d, merit0, step, taylor, settings),
        last_change=change,
        gradient=d.gradient_norm,
        history=history,
        taylor=taylor,
    )
    # The test passed at this nominal. Its Newton step is already computed, so it is taken when
    # the line search accepts it (near a solution it squares the error for free; an LQ problem
    # lands on its Riccati solution); otherwise the nominal is returned as it is.
    converged = jnp.array(int(Status.CONVERGED))
    stopped = _select(step.moved, new._replace(status=converged), state._replace(status=converged))
    return _select(done, stopped, new)


def _derivatives(problem, xs, us, settings, program):
    return derivatives(problem, xs, us, settings.noise_in_expansion, program.pass_shape)


# The leaves that every candidate state of one iteration shares (the nominal after the trial step
# and its derivatives): equal in the two states wherever the second one is picked.
_SHARED = ("xs", "us", "cost", "taylor")


def _select(pick, a: SolverState, b: SolverState) -> SolverState:
    """a where ``pick``, else b, for the leaves that differ; the shared leaves are a's (b's are equal
    wherever b is picked): selecting those too would read and write all of their bytes (MBs for
    the paper problem) for equal values."""
    strip = lambda s: s._replace(**{name: None for name in _SHARED})
    small = jax.tree_util.tree_map(lambda x, y: jnp.where(pick, x, y), strip(a), strip(b))
    return small._replace(**{name: getattr(a, name) for name in _SHARED})


def start_impl(problem, us, settings, program):
    xs, cost = open_loop_impl(problem, us)
    finite = jnp.isfinite(cost) & jnp.all(jnp.isfinite(xs))
    H = program.history_length
    zeros = jnp.zeros(H)
    ints = jnp.zeros(H, jnp.int32)
    history = History(zeros, zeros, zeros, zeros, zeros, zeros, ints, zeros, ints)
    taylor = _derivatives(problem, xs, us, settings, program)
    status = jnp.where(settings.max_iterations <= 0, int(Status.MAX_ITERATIONS), int(Status.RUNNING))
    status = jnp.where(jnp.asarray(taylor.noise_model_ok), status, int(Status.NOISE_MODEL))
    status = jnp.where(finite, status, int(Status.NONFINITE_START))
    state = SolverState(
        xs=xs,
        us=us,
        cost=cost,
        mu=settings.mu_init,
        delta=1.0,
        iteration=0,
        status=status,
        last_change=jnp.inf,
        gradient=jnp.nan,
        history=history,
        taylor=taylor,
    )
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
    """Gains at mu = 0 if that pass succeeds, else at the smallest mu_min * 10^j that does, and
    the predicted expected cost (eq. 10, with the value Hessian the noise terms read)."""
    d, mu = exact_direction(
        problem,
        state.xs,
        state.us,
        settings.noise_in_expansion,
        program.pass_shape,
        settings.mu_min,
        settings.mu_max,
        taylor=state.taylor,
    )
    cost, T = nominal_terms(
        problem,
        state.xs,
        state.us,
        d.noise_hessian,
        noise_rows(problem, program.structured, settings.noise_in_expansion),
    )
    return d.K, cost, cost + T, d.ok, mu


start = jit(start_impl, static_argnames=("program",))
advance = jit(advance_impl, static_argnames=("program",))
final_policy = jit(final_policy_impl, static_argnames=("program",))


@partial(jit, static_argnames=("program",))
def start_many(problems, us, settings, program):
    program = program._replace(batched=True)
    return jax.vmap(lambda p, u: start_impl(p, u, settings, program))(problems, us)


@partial(jit, static_argnames=("program",))
def advance_many(problems, states, settings, stop_at, program):
    program = program._replace(batched=True)
    return jax.vmap(lambda p, s: advance_impl(p, s, settings, stop_at, program))(problems, states)


@partial(jit, static_argnames=("program",))
def final_many(problems, states, settings, program):
    program = program._replace(batched=True)
    return jax.vmap(lambda p, s: final_policy_impl(p, s, settings, program))(problems, states)


def records(history, n, first=0) -> list:
    """History entries ``first + 1 .. n`` (numpy) as :class:`IterationRecord` s; the ring holds the
    last ``len(history.cost)`` of them."""
    return [record(i + 1, jax.tree_util.tree_map(lambda a: a[i % a.shape[0]], history)) for i in range(first, n)]


def record(iteration, h) -> IterationRecord:
    outcome = Outcome(int(h.outcome))
    return IterationRecord(
        iteration=iteration,
        cost=float(h.cost),
        merit=float(h.merit),
        merit_before=float(h.merit_before),
        expected_decrease=float(h.expected_decrease),
        step=float(h.step),
        regularization=float(h.mu),
        accepted=outcome.accepted,
        note=outcome.message,
        gradient=float(h.gradient),
        passes=int(h.passes),
    )
