"""S-DDP and DDP (§II, Algorithm 1) as one compiled program.

A solve is a ``lax.while_loop`` over a :class:`SolverState` (the nominal, mu, counters, a
status code and the history in fixed-length arrays). Each pass of the loop is one iteration,
built from pieces with one job each (as Crocoddyl splits its solver):

* the *direction* (:mod:`~ergodic_sddp.direction`): backward pass -> k, K, Q_u, d1, d2, V_xx;
* the *trial step* (:func:`_line_search`): closed-loop rollouts u = u_nom + a k + K (x - x_nom)
  judged by the merit below against the model a (d1 + a d2 / 2);
* the *regularization policy* (:mod:`~ergodic_sddp.regularization`), driven by the step length;
* the *stopping rule* (:mod:`~ergodic_sddp.stopping`): unregularized gradient, mu <= mu_min and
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

Driving the loop (Ctrl-C, progress, caching): the compiled loop holds no host callback, so
JAX's persistent cache can store it (:mod:`~ergodic_sddp.core.compile_cache`). Python runs it in
chunks of iterations sized by time (about CHUNK_SECONDS each, one iteration per chunk while a
callback listens), hands the new history entries to the callback after each chunk, and waits
for a chunk in short sleeps, so Ctrl-C is heard at once: the chunk in progress is finished and
:class:`SolveInterrupted` carries the partial :class:`Solution` (status ``Status.INTERRUPTED``,
the last accepted nominal and its gains).
"""
from __future__ import annotations

import dataclasses
import enum
import sys
import time
from functools import partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import regularization, stopping
from ._checks import as_float_array, choice, positive_float, positive_int
from .direction import direction, noise_rows, step_mask

METHODS = ("sddp", "ddp")
BACKWARDS = ("auto", "structured", "dense")
STRATEGIES = ("auto", "vmap", "loop")
CHUNK_SECONDS = 0.5  # target wall time of one compiled chunk: how long Ctrl-C may wait for its end
SLOW_ITERATION = 5.0  # seconds per iteration from which a solve says how long one takes
MAX_SHAPES = 16  # compiled solver shapes a process keeps (see _bound_compiled)


class Status(enum.IntEnum):
    """Why a solve ended (``Solution.result``); ``.message`` says it in words."""

    RUNNING = 0
    CONVERGED = 1
    MAX_ITERATIONS = 2
    REGULARIZATION_LIMIT = 3
    NONFINITE_START = 4
    NONFINITE_RESULT = 5
    INDEFINITE_GAINS = 6
    INTERRUPTED = 7
    REGULARIZED_GAINS = 8
    STALLED = 9

    @property
    def message(self) -> str:
        return _MESSAGES[self]

    @property
    def failed(self) -> bool:
        return self in (Status.REGULARIZATION_LIMIT, Status.NONFINITE_START, Status.NONFINITE_RESULT,
                        Status.INDEFINITE_GAINS)


_MESSAGES = {
    Status.RUNNING: "running",
    Status.CONVERGED: "converged: gradient, regularization and merit change below tolerance",
    Status.MAX_ITERATIONS: "max_iterations reached before convergence",
    Status.REGULARIZATION_LIMIT: "failed: regularization exceeded mu_max",
    Status.NONFINITE_START: "failed: the rollout of u_init is not finite",
    Status.NONFINITE_RESULT: "failed: non-finite result",
    Status.INDEFINITE_GAINS: "failed: Q_uu is not positive definite at the returned nominal for any mu <= mu_max",
    Status.INTERRUPTED: "interrupted: the last accepted iterate is returned",
    Status.REGULARIZED_GAINS: "stopped where Q_uu is not positive definite: the gains are regularized",
    Status.STALLED: "stalled: no step decreases the merit (rounding level) but the gradient is above "
                    "gradient_tolerance",
}

# why an iteration was rejected (IterationRecord.note)
_NOTES = ("", "Q_uu not positive definite", "no step size decreased the merit", "nothing to gain")


@dataclasses.dataclass(frozen=True)
class IterationRecord:
    """One solver iteration (Crocoddyl-style log line)."""

    iteration: int
    cost: float             # deterministic cost of the nominal after the iteration
    merit: float            # expected-cost merit after the iteration
    merit_before: float     # merit of the previous nominal, same V_xx (so the two compare)
    expected_decrease: float  # -sum k^T Q_u (first-order model decrease for a full step)
    step: float             # accepted step size (0 when rejected)
    regularization: float   # mu the iteration's backward pass ran with
    accepted: bool
    note: str = ""          # why a rejected iteration was rejected
    gradient: float = float("nan")  # sqrt(sum_k |Q_u|^2) at the nominal the iteration started from


@dataclasses.dataclass(frozen=True)
class Solution:
    """Result of :func:`solve`. Arrays are numpy.

    Attributes:
        x: (N+1, n) nominal states; u: (N, p) nominal controls; K: (N, p, n) gains.
            The policy (eq. 9) is ``u = u[k] + K[k] @ (x - x[k])``.
        cost: deterministic cost of the nominal.
        expected_cost: predicted expected cost of the policy: cost + 1/2 sum_k T_k (eq. 10);
            for DDP the noise-free value (= cost).
        iterations, converged, status: how the solve ended; ``status`` says why in words.
        history: list of :class:`IterationRecord`.
        method: "sddp" or "ddp"; solve_seconds: wall time of the solve (compilation included).
        result: the :class:`Status` code (None for solutions stored before it existed).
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
    result: Status | None = None

    def save(self, path, **arrays) -> None:
        """Every field, history included, to ``path`` (.npz, no pickle; ``es.load_solution`` reads it)."""
        from .solution_io import save_solution
        save_solution(self, path, **arrays)


class SolveInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`solve`: ``.solution`` is the partial :class:`Solution` (best iterate so far).

    From :func:`solve_many`, ``.solutions`` has one entry per problem: finished ones as they
    ended, unfinished ones INTERRUPTED, and None for problems a "loop" batch had not started.
    """

    def __init__(self, solution, solutions=None):
        super().__init__("solve interrupted; the partial solution is in .solution")
        self.solution = solution
        self.solutions = [solution] if solutions is None else list(solutions)


# --- the compiled program --------------------------------------------------------------------

class Settings(NamedTuple):
    """The numbers of a solve (traced: changing them does not recompile)."""

    noise_gain: float
    max_iterations: int
    tolerance: float
    decrease_tolerance: float
    gradient_tolerance: float
    armijo: float
    backtrack: float
    mu_init: float
    mu_min: float
    mu_max: float


class Options(NamedTuple):
    """What shapes the program (static: one compilation per combination)."""

    structured: bool
    second_order: bool
    max_backtracks: int
    history_length: int
    free_noise_hessian: bool = False  # S-DDP with control limits (backward.py)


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


def _steps_on(problem):
    """(N,) bool: the steps that happen (all but a padded horizon's padding, backward.step_mask)."""
    mask = step_mask(problem)
    return jnp.ones(problem.horizon, bool) if mask is None else mask


def _rollout_terms(problem, xs_nom, us_nom, k, K, Vn, alpha, noise_fn):
    """Closed-loop deterministic rollout u = u_nom + alpha k + K (x - x_nom); cost and 1/2 T terms."""

    def step(x, inp):
        xb, ub, kk, KK, V, idx, on = inp
        u = problem.clip_control(ub + alpha * kk + KK @ (x - xb))
        F = noise_fn(x, u)
        c, T = problem.stage_cost(x, u, idx), 0.5 * jnp.sum(F * (V @ F))
        return jnp.where(on, problem.step_mean(x, u), x), (x, u, jnp.where(on, c, 0.0), jnp.where(on, T, 0.0))

    idx = jnp.arange(problem.horizon)
    xN, (xs, us, c, T) = jax.lax.scan(step, problem.initial_state,
                                      (xs_nom[:-1], us_nom, k, K, Vn, idx, _steps_on(problem)))
    xs = jnp.concatenate([xs, xN[None]])
    cost = jnp.sum(c) + problem.final_cost(xN)
    return xs, us, cost, jnp.sum(T)


def _nominal_terms(problem, xs, us, Vn, noise_fn):
    """Cost and 1/2 T terms of the current nominal (states known: a vmap, not a rollout)."""
    idx, on = jnp.arange(problem.horizon), _steps_on(problem)
    costs = jnp.where(on, jax.vmap(problem.stage_cost)(xs[:-1], us, idx), 0.0)
    F = jax.vmap(noise_fn)(xs[:-1], us)
    T = 0.5 * jnp.sum(jnp.where(on, jnp.sum(F * jnp.einsum("kab,kbi->kai", Vn, F), axis=(1, 2)), 0.0))
    return jnp.sum(costs) + problem.final_cost(xs[-1]), T


def _open_loop_impl(problem, us):
    def step(x, inp):
        u, idx, on = inp
        return jnp.where(on, problem.step_mean(x, u), x), (x, jnp.where(on, problem.stage_cost(x, u, idx), 0.0))

    xN, (xs, c) = jax.lax.scan(step, problem.initial_state, (us, jnp.arange(problem.horizon), _steps_on(problem)))
    return jnp.concatenate([xs, xN[None]]), jnp.sum(c) + problem.final_cost(xN)


_open_loop = jax.jit(_open_loop_impl)


def _line_search(problem, xs, us, d, merit0, noise_fn, settings, max_backtracks):
    """Backtracking from a = 1 until M_new - M_old <= armijo * model(a); returns the trial and a."""

    def trial(alpha):
        xs_n, us_n, cost, T = _rollout_terms(problem, xs, us, d.k, d.K, d.noise_hessian, alpha, noise_fn)
        merit = cost + T
        ok = jnp.isfinite(merit) & jnp.all(jnp.isfinite(xs_n)) & (merit - merit0 <= settings.armijo * d.model(alpha))
        return xs_n, us_n, cost, merit, ok

    def cond(c):
        return (~c[1]) & (c[0] < max_backtracks)

    def body(c):
        j = c[0]
        alpha = settings.backtrack ** j
        xs_n, us_n, cost, merit, ok = trial(alpha)
        return (j + 1, ok, alpha, xs_n, us_n, cost, merit)

    init = (jnp.array(0), jnp.array(False), jnp.array(0.0), xs, us, jnp.array(0.0), merit0)
    _, accepted, alpha, xs_n, us_n, cost, merit = jax.lax.while_loop(cond, body, init)
    return accepted, alpha, xs_n, us_n, cost, merit


def _iterate(problem, state, settings, options):
    """One iteration: direction, stopping test, trial step, regularization update, history."""
    d = direction(problem, state.xs, state.us, state.mu, settings.noise_gain, options.structured,
                  options.second_order, options.free_noise_hessian)
    noise_fn = noise_rows(problem, options.structured, settings.noise_gain)
    cost0, T0 = _nominal_terms(problem, state.xs, state.us, d.noise_hessian, noise_fn)
    merit0 = jnp.where(d.ok, cost0 + T0, cost0)  # a failed backward pass has no V_xx, hence no noise terms
    done = stopping.converged(d, merit0, state.mu, state.last_change, settings)
    searched, alpha, xs_n, us_n, cost_n, merit_n = _line_search(problem, state.xs, state.us, d, merit0, noise_fn,
                                                                settings, options.max_backtracks)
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


def _start_impl(problem, us, settings, options):
    xs, cost = _open_loop_impl(problem, us)
    finite = jnp.isfinite(cost) & jnp.all(jnp.isfinite(xs))
    H = options.history_length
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


def _advance_impl(problem, state, settings, stop_at, options):
    """Iterate until the status is no longer RUNNING or ``stop_at`` iterations are done."""
    cond = lambda s: (s.status == int(Status.RUNNING)) & (s.iteration < stop_at)
    return _strong(jax.lax.while_loop(cond, lambda s: _iterate(problem, s, settings, options), state))


def _final_policy_impl(problem, state, settings, options):
    """Gains of the same expansion the iterations used, at mu = 0 if Q_uu is positive definite there,
    else at the smallest mu_min * 10^j that makes it so; and the predicted expected cost."""

    def gains(mu):
        return direction(problem, state.xs, state.us, mu, settings.noise_gain, options.structured,
                         options.second_order, options.free_noise_hessian)

    def body(c):  # one traced backward pass (compile time grows with every copy)
        _, mu, _ = c
        nxt = jnp.where(mu < 0, 0.0, jnp.where(mu == 0.0, settings.mu_min, mu * regularization.FACTOR))
        return nxt, nxt, gains(nxt)

    blank = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(gains, 0.0))
    cond = lambda c: ~c[2].ok & (c[1] <= settings.mu_max)
    _, mu, d = jax.lax.while_loop(cond, body, (0.0, jnp.array(-1.0), blank))
    cost, T = _nominal_terms(problem, state.xs, state.us, d.noise_hessian,
                             noise_rows(problem, options.structured, settings.noise_gain))
    return d.K, cost, cost + T, d.ok, mu


_start = jax.jit(_start_impl, static_argnames=("options",))
_advance = jax.jit(_advance_impl, static_argnames=("options",))
_final_policy = jax.jit(_final_policy_impl, static_argnames=("options",))


@partial(jax.jit, static_argnames=("options",))
def _start_many(problems, us, settings, options):
    return jax.vmap(lambda p, u: _start_impl(p, u, settings, options))(problems, us)


@partial(jax.jit, static_argnames=("options",))
def _advance_many(problems, states, settings, stop_at, options):
    return jax.vmap(lambda p, s: _advance_impl(p, s, settings, stop_at, options))(problems, states)


@partial(jax.jit, static_argnames=("options",))
def _final_many(problems, states, settings, options):
    return jax.vmap(lambda p, s: _final_policy_impl(p, s, settings, options))(problems, states)


def _bound_compiled():
    """Drop the compiled solver programs once they serve MAX_SHAPES problem shapes.

    XLA's CPU backend maps about 900 memory regions per compiled solver shape (its code, section
    by section) and Linux refuses new maps past vm.max_map_count (65 530 by default): a process
    that solves many shapes in turn (a sweep worker, a notebook, a test suite) crashed inside
    XLA after ~60. Dropping the programs unmaps them; the next solve of a dropped shape compiles
    again, or loads from the persistent cache (:mod:`~ergodic_sddp.core.compile_cache`)."""
    if sum(program._cache_size() for program in _LOOPS) >= MAX_SHAPES:
        for program in _PROGRAMS:
            program.clear_cache()


_LOOPS = (_advance, _advance_many)  # one compilation per problem shape (and Options)
_PROGRAMS = (_open_loop, _start, _final_policy, _start_many, _final_many) + _LOOPS


# --- the Python side -------------------------------------------------------------------------

def rollout(problem, u):
    """Deterministic (noise-free) rollout of a control sequence ``u`` (N, p).

    Returns:
        x: (N+1, n) states and the cost J = sum_k l(x_k, u_k, k dt) dt + h(x_N).
    """
    u = _check_controls(problem, u)
    xs, cost = _open_loop(problem, jnp.asarray(u))
    return np.asarray(xs), float(cost)


def _check_float64():
    if not jax.config.jax_enable_x64:
        raise RuntimeError("jax_enable_x64 is off: the solver needs float64 (its Riccati-type recursions and "
                           "tolerances are meaningless in float32). Call jax.config.update('jax_enable_x64', True) "
                           "before building the problem, and do not turn it off after importing ergodic_sddp.")


def _check_controls(problem, u, functions=True):
    """u_init checked against the problem (and, with ``functions``, the drift and diffusion shapes)."""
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
    if not functions:
        return _clip_to_bounds(problem, u)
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
    return _clip_to_bounds(problem, u)


def _clip_to_bounds(problem, u):
    if problem.control_bounds is not None:  # start inside the box
        lo, hi = (np.asarray(b) for b in problem.control_bounds)
        u = np.clip(u, lo, hi)
    return u


def _limited(problem):
    return getattr(problem, "control_bounds", None) is not None


def _structured_choice(problem, backward):
    choice(backward, "backward", BACKWARDS)
    has = problem.block_form() is not None
    if backward == "structured" and not has:
        raise ValueError("backward: 'structured' needs a problem that declares a block form "
                         "(e.g. ErgodicProblem); use 'dense' or 'auto'")
    return has if backward == "auto" else backward == "structured"


def _history_length(max_iterations):
    """Fixed history size (at least 1024, else the next power of two), so that solves with
    different max_iterations share one compilation."""
    return max(1024, 1 << max(0, int(max_iterations) - 1).bit_length())


def _configure(method, max_iterations, tolerance, decrease_tolerance, gradient_tolerance, armijo, backtrack,
               max_backtracks, mu_init, mu_min, mu_max, second_order, structured, limited):
    choice(method, "method", METHODS)
    positive_int(max_iterations, "max_iterations", minimum=0)
    positive_int(max_backtracks, "max_backtracks")
    for name, value in (("tolerance", tolerance), ("decrease_tolerance", decrease_tolerance),
                        ("gradient_tolerance", gradient_tolerance), ("mu_min", mu_min), ("mu_max", mu_max)):
        positive_float(value, name)
    positive_float(mu_init, "mu_init", allow_zero=True)
    if not 0 < armijo < 1:
        raise ValueError(f"armijo: must be in (0, 1), got {armijo}")
    if not 0 < backtrack < 1:
        raise ValueError(f"backtrack: must be in (0, 1), got {backtrack}")
    _check_float64()
    settings = Settings(noise_gain=1.0 if method == "sddp" else 0.0, max_iterations=int(max_iterations),
                        tolerance=float(tolerance), decrease_tolerance=float(decrease_tolerance),
                        gradient_tolerance=float(gradient_tolerance), armijo=float(armijo), backtrack=float(backtrack),
                        mu_init=float(mu_init), mu_min=float(mu_min), mu_max=float(mu_max))
    options = Options(structured=bool(structured), second_order=bool(second_order),
                      max_backtracks=int(max_backtracks), history_length=_history_length(max_iterations),
                      free_noise_hessian=bool(limited) and method == "sddp")
    return settings, options


def _records(history, n, first=0):
    """IterationRecords ``first + 1 .. n`` of a (host) history."""
    return [_record(i + 1, jax.tree_util.tree_map(lambda a: a[i], history)) for i in range(first, n)]


def _record(iteration, h):
    return IterationRecord(iteration=iteration, cost=float(h.cost), merit=float(h.merit),
                           merit_before=float(h.merit_before), expected_decrease=float(h.expected_decrease),
                           step=float(h.step), regularization=float(h.mu), accepted=bool(h.accepted),
                           note=_NOTES[int(h.note)], gradient=float(h.gradient))


def _status_text(code, state, settings):
    if code == Status.CONVERGED:
        return (f"converged: gradient {float(state.gradient):.2e}, mu {float(state.mu):.1e} <= mu_min, "
                f"relative merit change {float(state.last_change):.2e}")
    if code == Status.STALLED:
        return code.message + f" ({float(state.gradient):.2e})"
    if code == Status.MAX_ITERATIONS:
        return f"max_iterations={settings.max_iterations} reached before convergence"
    if code == Status.REGULARIZATION_LIMIT:
        last = _NOTES[int(state.history.note[int(state.iteration) - 1])] if int(state.iteration) else ""
        return f"failed: regularization exceeded mu_max={settings.mu_max:g} ({last})"
    return code.message


def _solution(state, final, settings, method, start, interrupted=False):
    """A Solution from the (numpy) loop state and the final policy."""
    K, cost, expected, ok, mu_final = final
    code = Status.INTERRUPTED if interrupted else Status(int(state.status))
    if code == Status.NONFINITE_START:
        p, n = state.us.shape[1], state.xs.shape[1]
        return Solution(x=np.asarray(state.xs), u=np.asarray(state.us), K=np.zeros((state.us.shape[0], p, n)),
                        cost=float("nan"), expected_cost=float("nan"), iterations=0, converged=False,
                        status=code.message, history=[], method=method, solve_seconds=time.perf_counter() - start,
                        result=code)
    text = _status_text(code, state, settings)
    if not bool(ok):
        code, text, K = Status.INDEFINITE_GAINS, Status.INDEFINITE_GAINS.message + f" ({text})", np.zeros_like(K)
    elif float(mu_final) > 0:  # the exact Q_uu is indefinite here: the gains are regularized, say so
        code = Status.REGULARIZED_GAINS if code == Status.CONVERGED else code
        text += f"; Q_uu is not positive definite at mu = 0, the gains use mu = {float(mu_final):.1e}"
    if code not in (Status.INDEFINITE_GAINS,) and not (np.isfinite(cost) and np.isfinite(expected)
                                                        and np.all(np.isfinite(K))):
        code, text = Status.NONFINITE_RESULT, f"failed: non-finite result ({text})"
    n = int(state.iteration)
    return Solution(x=np.asarray(state.xs), u=np.asarray(state.us), K=np.asarray(K), cost=float(cost),
                    expected_cost=float(expected), iterations=n, converged=code == Status.CONVERGED, status=text,
                    history=_records(state.history, n), method=method, solve_seconds=time.perf_counter() - start,
                    result=code)


def _to_numpy(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def solve(problem, u_init, method: str = "sddp", *, max_iterations: int = 500, tolerance: float = 1e-6,
          decrease_tolerance: float = 1e-12, gradient_tolerance: float = 1e-6, armijo: float = 1e-4,
          backtrack: float = 0.5, max_backtracks: int = 30, mu_init: float = 0.0, mu_min: float = 1e-6,
          mu_max: float = 1e10, backward: str = "auto", second_order: bool = True,
          callback: Callable | None = None, verbose: bool = False) -> Solution:
    """Solve ``problem`` by S-DDP (``method="sddp"``) or DDP (``"ddp"``) from ``u_init`` (N, p).

    Expansion: ``second_order=True`` (default) adds the convexified (|H|)
    second-order dynamics terms V'_x . f_(xu)(xu) to the Q-function (see
    ``backward._convexify``); on the ergodic problem the z dynamics G(chi) are strongly
    curved and the first-order expansion of eq. (4) (``second_order=False``, the paper's
    literal algorithm, iLQR-like) takes step sizes of 1/16–1/32 and many more iterations.
    For linear dynamics the two are identical.

    Stopping (:mod:`~ergodic_sddp.stopping`; all must hold, each relative to 1 + |merit|):
    gradient sqrt(sum |Q_u|^2) <= ``gradient_tolerance``, mu <= ``mu_min``, and the last
    accepted step changed the merit by <= ``tolerance`` or a full step is predicted to change it
    by <= ``decrease_tolerance``. Otherwise the solve ends at ``max_iterations`` or when mu
    exceeds ``mu_max``; ``status`` says which, ``result`` is the :class:`Status` code.

    ``callback(record)`` receives an :class:`IterationRecord` after every iteration, accepted
    or not (``verbose=True`` prints one line per iteration). Ctrl-C raises
    :class:`SolveInterrupted` carrying the partial solution (status INTERRUPTED): the last
    accepted iterate and its gains, after the iteration in progress ends (with a callback, the
    iterate of the last record it received). When one iteration takes more than SLOW_ITERATION
    seconds, the solve says so on stderr after the first one.
    Needs ``jax_enable_x64`` (a RuntimeError says so otherwise).
    """
    structured = _structured_choice(problem, backward)
    settings, options = _configure(method, max_iterations, tolerance, decrease_tolerance, gradient_tolerance,
                                   armijo, backtrack, max_backtracks, mu_init, mu_min, mu_max, second_order,
                                   structured, _limited(problem))
    u = _check_controls(problem, u_init)
    _bound_compiled()
    start = time.perf_counter()
    return _run(problem, jnp.asarray(u), settings, options, method, start, _printer(callback, verbose))


def _run(problem, u, settings, options, method, start, report=None):
    """The compiled solve from Python, in chunks (:func:`_drive`); ``report(record)`` gets every iteration."""
    state = _start(problem, u, settings, options=options)
    deliver = None if report is None else partial(_deliver, report)
    try:
        state = _drive(lambda s, stop: _advance(problem, s, settings, stop, options=options), state, deliver)
    except _Stopped as stop:
        final = _to_numpy(_final_policy(problem, stop.state, settings, options=options))
        raise SolveInterrupted(_solution(_to_numpy(stop.state), final, settings, method, start,
                                         interrupted=True)) from None
    final = _final_policy(problem, state, settings, options=options)
    return _solution(_to_numpy(state), _to_numpy(final), settings, method, start)


def _deliver(report, state, done, now):
    """Records ``done + 1 .. now`` of the (host) history to ``report``."""
    history = _to_numpy(state.history)
    for record in _records(history, now, first=done):
        report(record)


class _Stopped(Exception):
    """Ctrl-C was heard; ``state`` is the last completed state of the loop."""

    def __init__(self, state):
        super().__init__("stopped")
        self.state = state


def _drive(advance, state, deliver=None):
    """``state = advance(state, stop_at)`` in chunks until no problem is RUNNING; the last state.

    Chunks last about CHUNK_SECONDS (one iteration while ``deliver`` listens, so that it sees the
    iterate the loop holds); ``deliver(state, done, now)`` gets the iterations of each chunk.
    Ctrl-C raises :class:`_Stopped` with the last completed state: a chunk in progress is finished
    first (XLA cannot drop it), and a second Ctrl-C during that wait is a plain KeyboardInterrupt.
    """
    pace = _Pace(one_at_a_time=deliver is not None)
    try:
        _wait(state.status)
    except KeyboardInterrupt:
        raise _Stopped(_finish(state, 0.0)) from None
    while (done := _iterations_of_running(state)) is not None:
        try:
            pending = advance(state, np.int64(done + pace.size))  # compiles on the first call
        except KeyboardInterrupt:
            raise _Stopped(state) from None
        began = time.perf_counter()
        try:
            _wait(pending.status)
        except KeyboardInterrupt:
            raise _Stopped(_finish(pending, pace.expected(began))) from None
        state = pending
        now = int(np.max(np.asarray(state.iteration)))
        pace.measured(time.perf_counter() - began, now - done)
        try:
            if deliver is not None:
                deliver(state, done, now)
        except KeyboardInterrupt:
            raise _Stopped(state) from None
    return state


def _iterations_of_running(state):
    """Iterations done by the problems still RUNNING (they advance together), None when none is."""
    status, iterations = np.asarray(state.status), np.asarray(state.iteration)
    running = status == Status.RUNNING
    return int(np.max(iterations[running])) if np.any(running) else None


def _wait(array):
    """Block until ``array`` is computed, in short sleeps: Python hears Ctrl-C while XLA works."""
    pause = 1e-5
    while not array.is_ready():
        time.sleep(pause)
        pause = min(2 * pause, 0.02)


def _finish(pending, seconds_left):
    """After Ctrl-C: wait for the chunk in progress (a second Ctrl-C stops at once, losing it)."""
    if seconds_left > 2.0:
        print(f"Ctrl-C: finishing the iteration in progress (about {seconds_left:.0f} s more) to keep it; "
              "Ctrl-C again stops at once without a result", file=sys.stderr, flush=True)
    _wait(pending.status)
    return pending


class _Pace:
    """Iterations per chunk from the measured time per iteration (about CHUNK_SECONDS a chunk)."""

    def __init__(self, one_at_a_time):
        self.size, self.one_at_a_time, self.per_iteration = 1, one_at_a_time, None

    def measured(self, seconds, iterations):
        if iterations <= 0:
            return
        first, self.per_iteration = self.per_iteration is None, seconds / iterations
        if first and self.per_iteration > SLOW_ITERATION:
            print(f"solve: one iteration takes about {self.per_iteration:.0f} s at this size "
                  "(Ctrl-C keeps the last finished one)", file=sys.stderr, flush=True)
        if not self.one_at_a_time:
            self.size = int(min(max(CHUNK_SECONDS / max(self.per_iteration, 1e-9), 1), 1 << 30))

    def expected(self, began):
        """Seconds the chunk started at ``began`` still needs, by the last measurement."""
        if self.per_iteration is None:
            return 0.0
        return max(self.per_iteration * self.size - (time.perf_counter() - began), 0.0)


def _printer(callback, verbose):
    if not verbose:
        return callback

    def report(record):
        print(f"iter {record.iteration:4d}  cost {record.cost:.8e}  merit {record.merit:.8e}  "
              f"dec {record.expected_decrease:.2e}  grad {record.gradient:.2e}  step {record.step:.3g}  "
              f"mu {record.regularization:.2e}{'' if record.accepted else '  rejected: ' + record.note}")
        if callback is not None:
            callback(record)

    return report


def _check_batchable(problems):
    """The problems share shapes and functions (one compiled solver serves them all)."""
    if not problems:
        raise ValueError("problems: need at least one problem")
    leaves0, tree0 = jax.tree_util.tree_flatten(problems[0])
    for i, prob in enumerate(problems[1:], start=1):
        leaves, tree = jax.tree_util.tree_flatten(prob)
        if tree != tree0 or any(np.shape(a) != np.shape(b) for a, b in zip(leaves, leaves0)):
            raise ValueError(f"problems[{i}]: differs from problems[0] in shapes or functions (horizon, basis size, "
                             "dynamics, explored states, bounds present or not); solve_many batches problems that "
                             "differ only in numbers")


def stack_problems(problems):
    """One pytree with a leading batch axis from problems that share shapes and functions."""
    problems = list(problems)
    _check_batchable(problems)
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *problems)


def solve_many(problems, u_inits, method: str = "sddp", *, max_iterations: int = 500, tolerance: float = 1e-6,
               decrease_tolerance: float = 1e-12, gradient_tolerance: float = 1e-6, armijo: float = 1e-4,
               backtrack: float = 0.5, max_backtracks: int = 30, mu_init: float = 0.0, mu_min: float = 1e-6,
               mu_max: float = 1e10, backward: str = "auto", second_order: bool = True,
               strategy: str = "auto") -> list[Solution]:
    """Solve a batch of problems that share one compilation; a list of Solutions.

    The problems must share shapes and functions (same dynamics, horizon, basis, explored states)
    and may differ in numbers: noise scale sigma_s, x0, z0, phi, weights, bounds. Each Solution
    is the one :func:`solve` returns for that problem (same iterates, same status), and
    ``solve_seconds`` is the wall time of the whole batch. Settings as for :func:`solve`.

    ``strategy``: "vmap" runs the batch as one ``vmap``-ed program (every problem iterates until
    the last one stops); "loop" solves the problems in turn with the one compiled solver;
    "auto" (default) is "vmap" on an accelerator and "loop" on the CPU, where a batch of 8
    paper-problem solves ran 0.21x as fast batched as in turn (BENCHMARKS.md: a batched backward
    step costs 15x an unbatched one there, and the batch waits for its slowest member).
    Ctrl-C raises :class:`SolveInterrupted` whose ``.solutions`` holds one Solution per problem
    (status INTERRUPTED for those not finished; None for those not started by "loop"); it is
    heard at once and takes effect when the compiled chunk in progress ends (about
    CHUNK_SECONDS, or one iteration when an iteration takes longer); during the very first
    compilation it is a plain KeyboardInterrupt.
    """
    choice(strategy, "strategy", STRATEGIES)
    if strategy == "auto":
        strategy = "vmap" if jax.default_backend() != "cpu" else "loop"
    problems = list(problems)
    _check_batchable(problems)
    structured = _structured_choice(problems[0], backward)
    settings, options = _configure(method, max_iterations, tolerance, decrease_tolerance, gradient_tolerance,
                                   armijo, backtrack, max_backtracks, mu_init, mu_min, mu_max, second_order,
                                   structured, _limited(problems[0]))
    u_inits = list(u_inits)
    if len(u_inits) != len(problems):
        raise ValueError(f"u_inits: need one initial guess per problem ({len(problems)}), got {len(u_inits)}")
    us = jnp.stack([jnp.asarray(_check_controls(p, u, functions=i == 0))
                    for i, (p, u) in enumerate(zip(problems, u_inits))])
    _bound_compiled()
    start = time.perf_counter()
    if strategy == "loop":
        sols = _solve_in_turn(problems, us, settings, options, method)
    else:
        sols = _solve_batched(stack_problems(problems), us, settings, options, method, start)
    wall = time.perf_counter() - start
    return [dataclasses.replace(s, solve_seconds=wall) for s in sols]


def _solve_in_turn(problems, us, settings, options, method):
    sols = []
    for prob, u in zip(problems, us):
        start = time.perf_counter()
        try:
            sols.append(_run(prob, u, settings, options, method, start))
        except SolveInterrupted as stop:
            missing = [None] * (len(problems) - len(sols) - 1)
            raise SolveInterrupted(stop.solution, sols + [stop.solution] + missing) from None
    return sols


def _solve_batched(batch, us, settings, options, method, start):
    def solutions(state, interrupted):
        """One Solution per problem; ``interrupted`` (per problem) marks those stopped by Ctrl-C."""
        host, final = _to_numpy(state), _to_numpy(_final_many(batch, state, settings, options))
        pick = lambda tree, i: jax.tree_util.tree_map(lambda a: a[i], tree)
        return [_solution(pick(host, i), pick(final, i), settings, method, start, interrupted=bool(interrupted[i]))
                for i in range(us.shape[0])]

    state = _start_many(batch, us, settings, options)
    try:
        state = _drive(lambda s, stop: _advance_many(batch, s, settings, stop, options), state)
    except _Stopped as stop:
        running = np.asarray(stop.state.status) == Status.RUNNING
        sols = solutions(stop.state, running)
        raise SolveInterrupted(next((s for s, r in zip(sols, running) if r), sols[0]), sols) from None
    return solutions(state, np.zeros(us.shape[0], bool))
