"""S-DDP and DDP from Python: :func:`solve`, :func:`solve_many` and :func:`rollout`.

The compiled loop (:mod:`~ergodic_sddp.solver.loop`) runs in timed chunks from Python
(:mod:`~ergodic_sddp.solver.chunks`), carrying its state, so that Ctrl-C is heard: it raises
:class:`SolveInterrupted`, which carries the partial :class:`Solution` (status
``Status.INTERRUPTED``, the last accepted nominal and its gains). The driver checks the inputs,
turns the loop's final state into a :class:`Solution`, and batches problems for ``solve_many``.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import wait as futures_wait
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import chunks, loop
from ..core.checks import as_float_array, choice, require_float64
from ..core.resources import cpu_cores
from .options import SolverOptions, compile_settings
from .problem_view import missing_members
from .results import IterationRecord, Outcome, Solution, SolveInterrupted, Status  # noqa: F401  (re-exported)

STRATEGIES = ("auto", "vmap", "loop", "threads")


def rollout(problem, u):
    """Deterministic (noise-free) rollout of a control sequence ``u`` (N, p).

    Returns:
        x: (N+1, n) states and the cost J = sum_k l(x_k, u_k, k dt) dt + h(x_N).
    """
    require_float64("rollout")
    u = check_controls(problem, u)
    xs, cost = loop.open_loop(problem, u)  # numpy as it is: jnp.asarray would compile a program per shape
    return np.asarray(xs), float(cost)


def check_controls(problem, u, functions=True):
    """u_init checked against the problem (and, with ``functions``, the drift and diffusion shapes).

    The problem is any :class:`~ergodic_sddp.solver.problem_view.SolverProblem`; one without its
    members is refused here with their names, not deep inside a compiled program."""
    missing = missing_members(problem)
    if missing:
        raise TypeError(
            f"problem: a {type(problem).__name__} lacks {', '.join(missing)} "
            "(see ergodic_sddp.solver.problem_view.SolverProblem)"
        )
    u = as_float_array(u, "u_init", ndim=2)
    if u.shape[0] != problem.horizon:
        raise ValueError(f"u_init: expected shape (horizon={problem.horizon}, p), got {u.shape}")
    p_expected = getattr(problem, "control_dim", None)
    if p_expected is not None and u.shape[1] != p_expected:
        raise ValueError(
            f"u_init: expected {p_expected} control inputs per step (R is {p_expected}x{p_expected}), "
            f"got shape {u.shape}"
        )
    bounds = problem.control_bounds
    if bounds is not None and bounds[0].shape[0] != u.shape[1]:
        raise ValueError(f"control_bounds: have {bounds[0].shape[0]} entries but u_init has {u.shape[1]} inputs")
    x0 = problem.initial_state
    if not functions:
        return _clip_to_bounds(problem, u)
    f, F = _function_shapes(problem, u.shape[1])
    if f.shape != x0.shape:
        raise ValueError(f"drift: f(x, u) must return shape {x0.shape} (the state), got {f.shape}")
    if len(F.shape) != 2 or F.shape[0] != x0.shape[0]:
        raise ValueError(f"diffusion: F(x, u) must return shape ({x0.shape[0]}, m), got {F.shape}")
    return _clip_to_bounds(problem, u)


_SHAPES: dict = {}  # problem structure -> (drift, diffusion) output shapes: tracing them costs ms a solve


def _function_shapes(problem, p):
    """Output shapes of the drift and diffusion at x0 and p inputs (kept per problem structure)."""
    leaves, tree = jax.tree_util.tree_flatten(problem)
    key = (tree, tuple((np.shape(a), str(getattr(a, "dtype", type(a).__name__))) for a in leaves), p)
    try:
        return _SHAPES[key]
    except (KeyError, TypeError):  # TypeError: a structure that cannot be a key is traced every time
        pass
    x0, u0 = problem.initial_state, jnp.zeros(p)
    try:
        shapes = (jax.eval_shape(problem.drift, x0, u0), jax.eval_shape(problem.diffusion, x0, u0))
    except Exception as exc:  # user functions: report which one failed and with which shapes
        raise ValueError(
            f"drift/diffusion: evaluating at x of shape {x0.shape} and u of shape {u0.shape} failed: {exc}"
        ) from exc
    try:
        if len(_SHAPES) >= 256:
            _SHAPES.clear()
        _SHAPES[key] = shapes
    except TypeError:
        pass
    return shapes


def _clip_to_bounds(problem, u):
    if problem.control_bounds is not None:  # start inside the box
        lo, hi = (np.asarray(b) for b in problem.control_bounds)
        u = np.clip(u, lo, hi)
    return u


def limited(problem):
    """Whether the problem has control limits (then S-DDP's noise terms read the free-gain V_xx)."""
    return problem.control_bounds is not None


def structured_choice(problem, backward):
    has = problem.block_form() is not None
    if backward == "structured" and not has:
        raise ValueError(
            "backward: 'structured' needs a problem that declares a block form "
            "(e.g. ErgodicProblem); use 'dense' or 'auto'"
        )
    return has if backward == "auto" else backward == "structured"


def _status_text(code, state, settings, mu_final):
    """The words for the final ``code``: decided after the code, so the two cannot disagree."""
    gradient = f"gradient {float(state.gradient):.2e}"
    if code == Status.CONVERGED:
        return (
            f"converged: {gradient}, mu {float(state.mu):.1e} <= mu_min, "
            f"relative merit change {float(state.last_change):.2e}"
        )
    if code == Status.REGULARIZED_GAINS:
        return code.message + f" ({gradient}; {_regularized(mu_final)})"
    if code == Status.STALLED:
        return code.message + f" ({float(state.gradient):.2e})"
    if code == Status.MAX_ITERATIONS:
        return f"max_iterations={settings.max_iterations} reached before convergence ({gradient})"
    if code == Status.REGULARIZATION_LIMIT:
        return f"failed: regularization exceeded mu_max={settings.mu_max:g} ({Outcome.PASS_FAILED.message}; {gradient})"
    return code.message


def _regularized(mu_final):
    return f"Q_uu is not positive definite at mu = 0, the gains use mu = {float(mu_final):.1e}"


def _final_text(code, loop_code, state, settings, mu_final):
    """The status words of a solve whose loop ended with ``loop_code`` and whose result is ``code``."""
    if code == Status.REGULARIZED_GAINS:
        return _status_text(code, state, settings, mu_final)
    text = _status_text(loop_code, state, settings, mu_final)
    if code == Status.INDEFINITE_GAINS:
        return code.message + f" ({text})"
    if code == Status.NONFINITE_RESULT:
        return f"failed: non-finite result ({text})"
    return text + (f"; {_regularized(mu_final)}" if float(mu_final) > 0 else "")


def _final_code(code, ok, mu_final, cost, expected, K):
    """The loop's status corrected by what the final policy found (one place decides)."""
    if code == Status.NONFINITE_START:
        return code
    if not bool(ok):
        return Status.INDEFINITE_GAINS
    if not (np.isfinite(cost) and np.isfinite(expected) and np.all(np.isfinite(K))):
        return Status.NONFINITE_RESULT
    if float(mu_final) > 0 and code == Status.CONVERGED:
        return Status.REGULARIZED_GAINS
    return code


def _solution(state, final, settings, method, start, history, interrupted=False):
    """A Solution from the (numpy) loop state, the final policy and the host-side ``history``."""
    K, cost, expected, ok, mu_final = final
    loop_code = Status.INTERRUPTED if interrupted else Status(int(state.status))
    code = _final_code(loop_code, ok, mu_final, cost, expected, K)
    common = dict(
        x=np.asarray(state.xs),
        u=np.asarray(state.us),
        method=method,
        result=code,
        solve_seconds=time.perf_counter() - start,
        converged=code == Status.CONVERGED,
    )
    if code == Status.NONFINITE_START:
        p, n = state.us.shape[1], state.xs.shape[1]
        return Solution(
            K=np.zeros((state.us.shape[0], p, n)),
            cost=float("nan"),
            expected_cost=float("nan"),
            iterations=0,
            status=code.message,
            history=[],
            **common,
        )
    text = _final_text(code, loop_code, state, settings, mu_final)
    if code == Status.INDEFINITE_GAINS:
        K = np.zeros_like(K)
    n = int(state.iteration)
    return Solution(
        K=np.asarray(K),
        cost=float(cost),
        expected_cost=float(expected),
        iterations=n,
        status=text,
        history=list(history[:n]),
        **common,
    )


def _to_numpy(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


# Leaves of the loop state that no Solution reads (the derivatives along the nominal and the last
# direction, most of the state's bytes): copying them to the host cost more than the rest of a
# small solve's epilogue.
_DEVICE_ONLY = ("taylor",)


def _host_state(state):
    """The loop state on the host, without the leaves only the device needs."""
    return _to_numpy(state._replace(**{name: None for name in _DEVICE_ONLY}))


class _History:
    """The records of each problem of a solve, on the host. The loop's own history is a ring of
    its last ``Program.history_length`` entries (so that an iteration's cost does not grow with
    max_iterations); chunks are never longer than that, and :meth:`take` copies each chunk's
    entries here."""

    def __init__(self, batch=None):
        self.batch, self.kept = batch, [[] for _ in range(batch or 1)]

    def take(self, state) -> list:
        """The records each problem made since the last call, also appended to ``kept``."""
        history, iterations = _to_numpy(state.history), np.atleast_1d(np.asarray(state.iteration))
        fresh = []
        for j, kept in enumerate(self.kept):
            own = history if self.batch is None else jax.tree_util.tree_map(lambda a: a[j], history)
            fresh.append(
                [
                    r if r.accepted else dataclasses.replace(r, gradient=float("nan"))  # IterationRecord
                    for r in loop.records(own, int(iterations[j]), first=len(kept))
                ]
            )
            kept.extend(fresh[-1])
        return fresh


def solve(
    problem,
    u_init,
    method: str = "sddp",
    *,
    callback: Callable | None = None,
    verbose: bool = False,
    options: SolverOptions | None = None,
    **settings,
) -> Solution:
    """Solve ``problem`` by S-DDP (``method="sddp"``) or DDP (``"ddp"``) from ``u_init`` (N, p).

    The answer: for DDP the controls where the cost's gradient vanishes; for S-DDP where the
    gradient of the merit J + (1/2) sum_k tr(W_k Sigma_k) vanishes, W_k the value Hessian of the
    Gauss–Newton recursion along the nominal (docs/decisions.md). ``hessian="exact"`` (default)
    uses the exact second derivatives of the dynamics and the noise columns in the step,
    ``"gauss-newton"`` drops them; both stop at the same kind of answer, the exact one in far
    fewer iterations on ergodic problems (docs/decisions.md). Where the step's Q_uu is not positive definite the pass is repeated
    with a larger value-Hessian regularization mu inside the same iteration;
    :func:`~ergodic_sddp.stationarity` certifies a returned answer independently.

    Stopping (:mod:`~ergodic_sddp.solver.stopping`; all must hold, each relative to 1 + |merit|):
    gradient sqrt(sum |Q_u|^2) <= ``gradient_tolerance``, mu <= ``mu_min``, and the last
    accepted step changed the merit by <= ``tolerance`` or a full step is predicted to change it
    by <= ``decrease_tolerance``. Otherwise the solve ends at ``max_iterations`` or when mu
    exceeds ``mu_max``; ``status`` says which, ``result`` is the :class:`Status` code.

    ``callback(record)`` receives an :class:`IterationRecord` after every iteration, accepted
    or not (``verbose=True`` prints one line per iteration). Ctrl-C raises
    :class:`SolveInterrupted` carrying the partial solution (status INTERRUPTED): the last
    accepted iterate and its gains, once the iteration in progress ends (with a callback, the
    iterate of the last record it received). When one iteration takes more than
    ``chunks.SLOW_ITERATION`` seconds, the solve says so on stderr after the first one.
    Needs ``jax_enable_x64`` (a RuntimeError says so otherwise).

    Options: keyword arguments named as the fields of :class:`SolverOptions` (``max_iterations``,
    ``tolerance``, ``gradient_tolerance``, ``mu_min``, ``backward``, ``hessian``, ...), or a
    ``SolverOptions`` as ``options=`` (keywords then replace its fields).
    """
    options = SolverOptions.build(options, settings)
    settings, program = compile_settings(
        options, method, structured=structured_choice(problem, options.backward), limited=limited(problem)
    )
    u = check_controls(problem, u_init)
    chunks.bound_compiled()
    start = time.perf_counter()
    # u as numpy: the compiled start takes it as it is; jnp.asarray first is a dispatch of its own
    return _run(problem, u, settings, program, method, start, _printer(callback, verbose))


def _run(problem, u, settings, program, method, start, report=None, stop=None):
    """The compiled solve from Python (:func:`chunks.drive`); ``report(record)`` gets every iteration;
    ``stop`` (a threading.Event) set: interrupted as by Ctrl-C."""
    state = loop.start(problem, u, settings, program=program)
    history = _History()

    def deliver(s, done, now):
        for record in history.take(s)[0]:
            if report is not None:
                report(record)

    advance = lambda s, stop_at: loop.advance(problem, s, settings, stop_at, program=program)
    try:
        state = chunks.drive(
            advance, state, deliver, one_at_a_time=report is not None, longest=program.history_length, stop=stop
        )
    except chunks.Stopped as stop:
        history.take(stop.state)  # entries a second Ctrl-C kept from being copied
        final = _to_numpy(loop.final_policy(problem, stop.state, settings, program=program))
        raise SolveInterrupted(
            _solution(_host_state(stop.state), final, settings, method, start, history.kept[0], interrupted=True)
        ) from None
    final = loop.final_policy(problem, state, settings, program=program)
    try:
        chunks.wait(final[1])
    except KeyboardInterrupt:  # the solve is done: keep all of it (the final pass, a moment more)
        jax.block_until_ready(final)
        raise SolveInterrupted(
            _solution(_host_state(state), _to_numpy(final), settings, method, start, history.kept[0], interrupted=True)
        ) from None
    return _solution(_host_state(state), _to_numpy(final), settings, method, start, history.kept[0])


def _printer(callback, verbose):
    if not verbose:
        return callback

    def report(record):
        print(
            f"iter {record.iteration:4d}  cost {record.cost:.8e}  merit {record.merit:.8e}  "
            f"dec {record.expected_decrease:.2e}  grad {record.gradient:.2e}  step {record.step:.3g}  "
            f"mu {record.regularization:.2e}{'' if record.accepted else '  rejected: ' + record.note}"
        )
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
            raise ValueError(
                f"problems[{i}]: differs from problems[0] in shapes or functions (horizon, basis size, "
                "dynamics, explored states, bounds present or not); solve_many batches problems that "
                "differ only in numbers"
            )


def stack_problems(problems):
    """One pytree with a leading batch axis from problems that share shapes and functions."""
    problems = list(problems)
    _check_batchable(problems)
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *problems)


def solve_many(
    problems,
    u_inits,
    method: str = "sddp",
    *,
    strategy: str = "auto",
    on_solved: Callable | None = None,
    options: SolverOptions | None = None,
    **settings,
) -> list[Solution]:
    """Solve a batch of problems that share one compilation; a list of Solutions.

    The problems must share shapes and functions (same dynamics, horizon, basis, explored states)
    and may differ in numbers: noise scale sigma_s, x0, z0, phi, weights, bounds. With "loop" and
    "threads" each Solution is the one :func:`solve` returns for that problem, to the last bit;
    with "vmap" it is the same up to rounding (a batched program rounds differently, and on a
    problem that needs many iterations a rounding difference can flip a trust-region decision:
    iteration counts can then differ by a few). ``solve_seconds`` is the wall time of the whole
    batch. Settings as for :func:`solve`.

    ``strategy``: "vmap" runs the batch as one ``vmap``-ed program (every problem iterates until
    the last one stops); "loop" solves the problems in turn with the one compiled solver;
    "threads" solves them in turn in one worker thread per CPU core (:func:`cpu_cores`), each
    problem exactly as "loop" does (XLA releases Python's lock while a program runs, and a
    solve's loop runs on one core); "auto" (default) is "vmap" on an accelerator and, on the CPU,
    "threads" where there are two cores or more, else "loop": on the CPU a batched backward step
    costs far more than an unbatched one and the batch waits for its slowest member, while the
    threads keep every core busy (docs/decisions.md, "A batch of solves on the CPU runs in
    threads, one per core", has the measurements).
    ``on_solved(i, solution)`` is called in the calling thread as each problem ``i`` finishes
    (with "vmap", at the end), e.g. to save each result as soon as it exists; its
    ``solve_seconds`` is that solve's own time (the returned list's is the batch's); if it raises,
    the running solves stop at their chunk's end and the error propagates.
    Ctrl-C raises :class:`SolveInterrupted` whose ``.solutions`` holds one Solution per problem
    (status INTERRUPTED for those not finished; None for those not started by "loop" or
    "threads"); it is heard at once and takes effect when the compiled chunks in progress end
    (about ``chunks.CHUNK_SECONDS``, or one iteration when an iteration takes longer); during the
    very first compilation it is a plain KeyboardInterrupt with "loop", while "threads" and "vmap"
    wait for that compilation to end (XLA's compiler cannot be stopped; it runs in a worker thread
    or before the first chunk) and then return every problem as above.
    """
    choice(strategy, "strategy", STRATEGIES)
    if on_solved is not None and not callable(on_solved):
        raise TypeError(f"on_solved: expected a function of (index, solution), got {on_solved!r}")
    if strategy == "auto":
        strategy = auto_strategy()
    problems = list(problems)
    _check_batchable(problems)
    options = SolverOptions.build(options, settings)
    settings, program = compile_settings(
        options, method, structured=structured_choice(problems[0], options.backward), limited=limited(problems[0])
    )
    u_inits = list(u_inits)
    if len(u_inits) != len(problems):
        raise ValueError(f"u_inits: need one initial guess per problem ({len(problems)}), got {len(u_inits)}")
    us = np.stack([_checked_guess(i, p, u) for i, (p, u) in enumerate(zip(problems, u_inits))])
    chunks.bound_compiled()
    start = time.perf_counter()
    if strategy == "loop" or (strategy == "threads" and len(problems) == 1):
        sols = _solve_in_turn(problems, us, settings, program, method, on_solved)
    elif strategy == "threads":
        sols = _solve_in_threads(problems, us, settings, program, method, on_solved)
    else:
        sols = _solve_batched(stack_problems(problems), us, settings, program, method, start)
        for i, sol in enumerate(sols):
            if on_solved is not None:
                on_solved(i, sol)
    wall = time.perf_counter() - start
    return [dataclasses.replace(s, solve_seconds=wall) for s in sols]


def auto_strategy() -> str:
    """What ``strategy="auto"`` means here: "vmap" on an accelerator; on the CPU "threads" with two
    cores or more, else "loop"."""
    return "vmap" if jax.default_backend() != "cpu" else ("threads" if cpu_cores() > 1 else "loop")


def _checked_guess(i, problem, u):
    """u_inits[i] checked against problems[i]; a refusal names which guess it is."""
    try:
        return np.asarray(check_controls(problem, u, functions=i == 0))
    except ValueError as exc:
        if type(exc) is not ValueError:
            raise
        raise ValueError(f"u_inits[{i}]: {str(exc).removeprefix('u_init: ')}") from None


def _solve_in_turn(problems, us, settings, program, method, on_solved=None):
    sols = []
    for prob, u in zip(problems, us):
        start = time.perf_counter()
        try:
            sols.append(_run(prob, u, settings, program, method, start))
        except SolveInterrupted as stop:
            missing = [None] * (len(problems) - len(sols) - 1)
            raise SolveInterrupted(stop.solution, sols + [stop.solution] + missing) from None
        if on_solved is not None:
            on_solved(len(sols) - 1, sols[-1])
    return sols


def _solve_in_threads(problems, us, settings, program, method, on_solved=None):
    """Each problem solved as by "loop", in ``cpu_cores()`` worker threads. Ctrl-C (heard by this,
    the main thread) sets ``stop``: each running solve ends with its chunk in progress, as
    INTERRUPTED, and those not started are None."""
    stop = threading.Event()

    def one(prob, u):
        if stop.is_set():
            return None
        try:
            return _run(prob, u, settings, program, method, time.perf_counter(), stop=stop)
        except SolveInterrupted as interrupted:
            return interrupted.solution

    pool = ThreadPoolExecutor(max_workers=min(cpu_cores(), len(problems)), thread_name_prefix="ergodic-sddp-solve")
    futures, reported = [], set()
    try:
        futures += [pool.submit(one, prob, u) for prob, u in zip(problems, us)]
        while len(reported) < len(futures):  # in short waits, so that Ctrl-C is heard at once
            futures_wait(futures, timeout=0.05)
            for i in [i for i, f in enumerate(futures) if f.done() and i not in reported]:
                reported.add(i)
                solution = futures[i].result()  # a solve that raised raises here, stopping the others
                if on_solved is not None:
                    on_solved(i, solution)
    except KeyboardInterrupt:
        stop.set()
        pool.shutdown(wait=False, cancel_futures=True)
        sols = [None if f.cancelled() else f.result() for f in futures]  # a second Ctrl-C: plain, at once
        sols += [None] * (len(problems) - len(sols))
        stopped = [s for s in sols if s is not None and s.result == Status.INTERRUPTED]
        raise SolveInterrupted(stopped[0] if stopped else None, sols) from None
    except BaseException:  # a solve or on_solved raised: the other solves stop at their chunk's end
        stop.set()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return [f.result() for f in futures]


def _solve_batched(batch, us, settings, program, method, start):
    history = _History(batch=us.shape[0])

    def solutions(state, interrupted):
        """One Solution per problem; ``interrupted`` (per problem) marks those stopped by Ctrl-C."""
        history.take(state)
        host, final = _host_state(state), _to_numpy(loop.final_many(batch, state, settings, program))
        pick = lambda tree, i: jax.tree_util.tree_map(lambda a: a[i], tree)
        return [
            _solution(
                pick(host, i),
                pick(final, i),
                settings,
                method,
                start,
                history.kept[i],
                interrupted=bool(interrupted[i]),
            )
            for i in range(us.shape[0])
        ]

    state = loop.start_many(batch, us, settings, program)
    try:
        state = chunks.drive(
            lambda s, stop_at: loop.advance_many(batch, s, settings, stop_at, program),
            state,
            lambda s, done, now: history.take(s),
            one_at_a_time=False,
            longest=program.history_length,
        )
    except chunks.Stopped as stop:
        running = np.asarray(stop.state.status) == Status.RUNNING
        sols = solutions(stop.state, running)
        raise SolveInterrupted(next((s for s, r in zip(sols, running) if r), sols[0]), sols) from None
    return solutions(state, np.zeros(us.shape[0], bool))
