"""Closed-loop Monte Carlo: batched Euler–Maruyama rollouts of the noisy system.

The input is eq. (9), held constant over each control interval [k dt, (k+1) dt):
    v_k = u_k + K_k (x(t_k) - x_k)   (clipped to the problem's control bounds, if any),
with the columns of K outside ``feedback_states`` set to zero (the paper keeps the gains
on the sensor states only and drops those on z, §IV). With ``substeps = s`` the SDE is
integrated on the finer grid h = dt / s while the input is held (the paper's piecewise
constant input); the cost and the metric are integrated on the same grid.

Noise increments per integration step of length h: ``"brownian"``: F(x, v) xi sqrt(h),
xi ~ N(0, I) (eq. 1); ``"per-step"``: F(x, v) omega h with one omega ~ N(0, I) per control
step, held over its substeps (the literal §IV reading; docs/decisions.md typo 5).

Divergence: Euler–Maruyama with a diffusion growing like V^2 can blow up. A rollout whose
state becomes non-finite or leaves the box |x_i| <= ``divergence_bound`` (default 1e6) is
marked diverged; its state is frozen at the last good value and its cost and metric are
+inf, so no statistic averages them silently (see :meth:`SimulationResult.summary`).

Random numbers: rollout r uses the key ``fold_in(PRNGKey(seed), r)``, so results do not
depend on the batch size, and two policies simulated with the same seed see the same
noise histories (common random numbers).
"""

from __future__ import annotations

import dataclasses
import warnings
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import wait as futures_wait
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ..core.checks import choice, positive_float, positive_int, require_float64
from ..core.renames import renamed_attribute, renamed_keywords
from ..core.resources import check_rollouts, check_seed, check_work, cpu_cores, estimate
from ..problems.dynamics import NOISE_READINGS
from .feedback import acting_states, solution_arrays
from ..core.programs import jit


@dataclasses.dataclass(frozen=True)
class SimulationResult:
    """Monte Carlo rollouts; arrays are numpy.

    Attributes:
        states: (R, N+1, n_s) states at the control instants (the sensor states for an
            ergodic problem, the full state otherwise), or None if not stored.
        controls: (R, N, p) applied inputs, or None.
        cost: (R,) total cost of each rollout (+inf if diverged).
        terms: dict of (R,) arrays, the cost split by term (e.g. "ergodic_cost", "control", "boundary").
        ergodic_cost: (R,) the weighted ergodic term of eq. (21) for ergodic problems, else None
            (not the ergodic metric of eq. 14; docs/getting-started.md, "Two numbers").
        diverged: (R,) bool mask.
        seed: the seed the rollouts drew their noise from.
        noise_reading: the reading of the noise they ran under (``"brownian"`` or ``"per-step"``).
        substeps: integration steps per control step.
        feedback_states: indices of the (augmented) state whose gains acted.
    """

    states: np.ndarray | None
    controls: np.ndarray | None
    cost: np.ndarray
    terms: dict
    ergodic_cost: np.ndarray | None
    diverged: np.ndarray
    seed: int
    noise_reading: str
    substeps: int
    feedback_states: tuple

    noise = renamed_attribute("noise", "noise_reading", "SimulationResult")

    @property
    def metric(self) -> np.ndarray | None:
        """Deprecated name of :attr:`ergodic_cost` (eq. 21)."""
        warnings.warn(
            "SimulationResult.metric is ergodic_cost (the weighted term of eq. 21)", DeprecationWarning, stacklevel=2
        )
        return self.ergodic_cost

    @property
    def n_rollouts(self) -> int:
        return int(self.cost.shape[0])

    def summary(self, values: np.ndarray | None = None) -> dict:
        """Statistics of ``values`` (default: cost). Mean and std over the finite rollouts;
        median and quartiles counting diverged rollouts as +inf (None where infinite)."""
        return summarize(self.cost if values is None else values)


def quantile(sorted_values, q):
    """Linear-interpolation quantile of an ascending array that treats +inf as a value
    (numpy's gives NaN there)."""
    pos = q * (sorted_values.size - 1)
    lo, frac = int(np.floor(pos)), pos - np.floor(pos)
    a = sorted_values[lo]
    if frac == 0.0:
        return a
    b = sorted_values[lo + 1]
    return np.inf if np.isinf(b) else a + frac * (b - a)


def summarize(values) -> dict:
    """Mean and std over the finite values; quartiles with non-finite values counted as +inf."""
    values = np.asarray(values, dtype=np.float64)
    finite = values[np.isfinite(values)]
    ranked = np.sort(np.where(np.isfinite(values), values, np.inf))
    q1, med, q3 = (quantile(ranked, q) for q in (0.25, 0.5, 0.75))
    as_json = lambda v: float(v) if np.isfinite(v) else None
    return {
        "mean": as_json(finite.mean()) if finite.size else None,
        "std": as_json(finite.std(ddof=1)) if finite.size > 1 else None,
        "q1": as_json(q1),
        "median": as_json(med),
        "q3": as_json(q3),
        "finite": int(finite.size),
        "diverged": int(values.size - finite.size),
    }


def _control_step(problem, reading, substeps, bound, n_store, feedback_states, record=None):
    """One control step of the closed loop for one rollout: ``(carry, inputs) -> (carry, stored)``
    with carry (state, diverged, accumulated stage terms), for use in a ``lax.scan``; stored is
    (state[:n_store], input) and, with ``record``, record(state) at the start of every substep."""
    h = problem.dt / substeps
    # With a block form the noise reaches the sensor rows only: integrate it there alone.
    block = problem.block_form()
    noisy = problem.state_dim if block is None else block.n_sensor
    if feedback_states is None:
        read = lambda x: x
    elif tuple(feedback_states) == tuple(range(len(feedback_states))):
        read = lambda x: x[: len(feedback_states)]  # a slice, not a gather
    else:
        read = lambda x: x[jnp.array(feedback_states, dtype=int)]

    def control_step(carry, inp):
        x, dead, acc = carry
        xb, ub, Kk, xik, k = inp
        u = problem.clip_control(ub + Kk @ read(x - xb))

        def substep(c, j):
            x, acc = c
            terms = problem.stage_terms(x, u, k + j / substeps)
            acc = {n: acc[n] + terms[n] / substeps for n in acc}
            F = problem.diffusion(x, u)[:noisy]
            incr = F @ xik[j] * jnp.sqrt(h) if reading == "brownian" else F @ xik[0] * h
            return ((x + problem.drift(x, u) * h).at[:noisy].add(incr), acc), None if record is None else record(x)

        (x_new, acc_new), seen = jax.lax.scan(substep, (x, acc), jnp.arange(substeps))
        # one reduction each: NaN fails the comparison, so this also catches non-finite states
        bad = ~(jnp.max(jnp.abs(x_new)) <= bound) | ~jnp.isfinite(sum(acc_new.values()))
        dead_new = dead | bad
        x_keep = jnp.where(dead_new, x, x_new)
        acc_keep = {n: jnp.where(dead_new, acc[n], acc_new[n]) for n in acc}
        return (x_keep, dead_new, acc_keep), (x[:n_store], u) if record is None else (x[:n_store], u, seen)

    return control_step


def _zero_terms(problem, xs_nom, us_nom):
    return {n: jnp.zeros(()) for n in problem.stage_terms(xs_nom[0], us_nom[0], 0)}


def segment(problem, xs_nom, us_nom, K, s0, xi, k0, reading, substeps, bound, n_store, feedback_states=None):
    """Closed-loop Euler–Maruyama over len(us_nom) control steps from s0 with noise xi (steps, substeps, m).

    ``K`` is (steps, p, n), or (steps, p, len(feedback_states)) when ``feedback_states`` (a
    tuple of state indices) is given: the input then reads only those states, which saves
    the (p, n) product per step when the gains act on a few sensor states (the paper's loop).
    Returns the end state, the divergence flag, the stage terms accumulated (no final
    terms), the stored states at the control instants before each step, and the inputs."""
    step = _control_step(problem, reading, substeps, bound, n_store, feedback_states)
    idx = k0 + jnp.arange(us_nom.shape[0], dtype=jnp.float64)
    (s_end, dead, acc), (xs, us) = jax.lax.scan(
        step, (s0, jnp.array(False), _zero_terms(problem, xs_nom, us_nom)), (xs_nom[:-1], us_nom, K, xi, idx)
    )
    return s_end, dead, acc, xs, us


def finish(problem, s_end, dead, acc):
    """The accumulated stage terms plus the final terms at s_end; +inf for a diverged rollout."""
    final = problem.final_terms(s_end)
    acc = {n: acc[n] + final.get(n, 0.0) for n in acc}
    return {n: jnp.where(dead, jnp.inf, v) for n, v in acc.items()}


def rollout_keys(seed: int, start: int, count: int):
    """The keys of rollouts start, ..., start + count - 1: ``fold_in(PRNGKey(seed), r)``."""
    base = jax.random.PRNGKey(int(seed))
    return jax.vmap(lambda r: jax.random.fold_in(base, r))(jnp.arange(start, start + count))


def normal_draws(problem, keys, substeps: int, m: int):
    """The standard normals of the rollouts of ``keys``, time-major (steps, rollouts, substeps, m):
    rollout r draws ``normal(keys[r], (horizon, substeps, m))`` (see the module docstring)."""
    xi = jax.vmap(lambda key: jax.random.normal(key, (problem.horizon, substeps, m)))(keys)
    return jnp.moveaxis(xi, 0, 1)


# XLA's CPU backend hands small dots and reductions to the YNNPACK library by default; in the
# Monte Carlo's time loop, on (rollouts, a few) arrays, that costs more than XLA's own loops
# (the solver's programs are faster with it; docs/benchmarks-history.md, "Issue 17, fourth session").
_NO_YNNPACK = {"xla_cpu_experimental_ynn_fusion_type": ""}


@partial(
    jit,
    extra_options=_NO_YNNPACK,
    static_argnames=("reading", "substeps", "n_store", "store", "keep", "coverage_after"),
)
def _batch(problem, xs_nom, us_nom, K, keys, reading, substeps, bound, n_store, store, keep, coverage_after=False):
    """All rollouts of ``keys`` at once: one scan over time whose body is the control step
    vmapped over the rollouts. The noise is laid out time-major (steps, rollouts, ...), so that
    each step reads one contiguous slice instead of one strided element per rollout.

    With ``coverage_after`` (see :func:`coverage_after`) the scan moves the sensor alone
    (:class:`~ergodic_sddp.problems.problem.SensorView`) and records chi at every integration
    step; :func:`coverage_terms` then integrates z and its cost over blocks of steps."""
    xi = normal_draws(problem, keys, substeps, problem.diffusion(xs_nom[0], us_nom[0]).shape[1])
    moving = problem.sensor_view() if coverage_after else problem
    record = problem.chi if coverage_after else None
    step = jax.vmap(
        _control_step(moving, reading, substeps, bound, n_store, keep, record), in_axes=(0, (None, None, None, 0, None))
    )
    batch = keys.shape[0]
    s0 = jnp.broadcast_to(problem.initial_state[: moving.state_dim], (batch, moving.state_dim))
    acc0 = {n: jnp.zeros(batch) for n in _zero_terms(moving, xs_nom[:, : moving.state_dim], us_nom)}
    idx = jnp.arange(problem.horizon, dtype=jnp.float64)
    (s_end, dead, acc), stored = jax.lax.scan(
        step, (s0, jnp.zeros(batch, bool), acc0), (xs_nom[:-1, : moving.state_dim], us_nom, K, xi, idx)
    )
    xs, us = stored[0], stored[1]
    terms = jax.vmap(lambda s, d, a: finish(moving, s, d, a))(s_end, dead, acc)
    if coverage_after:
        # (steps, rollouts, substeps, agents, dim) -> (steps * substeps, rollouts, agents, dim)
        chis = jnp.swapaxes(stored[2], 1, 2).reshape((-1, batch) + stored[2].shape[3:])
        ergodic = jnp.where(dead, jnp.inf, coverage_terms(problem, chis, substeps))
        terms = {"ergodic_cost": ergodic, **terms}  # the general path's order (the total sums in it)
    if not store:
        return None, None, terms, dead
    xs = jnp.concatenate([jnp.moveaxis(xs, 0, 1), s_end[:, None, :n_store]], axis=1)
    return xs, jnp.moveaxis(us, 0, 1), terms, dead


# Integration steps per block of coverage_terms: the block's cosine tables are one batched
# evaluation and its steps one pass over z (unrolled; XLA fuses them). 10-40 measured alike.
COVERAGE_BLOCK = 20
# The chi record of one batch (steps * substeps * rollouts * agents * dim floats) is kept whole;
# past this many bytes the general path runs instead.
COVERAGE_RECORD_BYTES = 1 << 28


def coverage_after(problem, keep, substeps: int, bound: float, batch: int) -> bool:
    """Whether a batch can move the sensor alone and integrate z afterwards, with the numbers of the
    general path: an ergodic problem (a ``sensor_view``), gains on sensor states only (so z never
    acts on the input), z unable to reach the divergence bound (it is bounded: eq. 20; the
    general path would stop a rollout there), and a chi record that fits
    :data:`COVERAGE_RECORD_BYTES`."""
    if not hasattr(problem, "sensor_view") or any(i >= problem.sensor_dim for i in keep):
        return False
    record = problem.horizon * substeps * batch * problem.agents * problem.basis.dim * 8
    return problem.accumulator_bound <= bound and record <= COVERAGE_RECORD_BYTES


def coverage_terms(problem, chis, substeps: int):
    """The ergodic term of eq. (21) of every rollout, from chi at the start of each of its integration
    steps: ``chis`` (steps * substeps, rollouts, agents, dim). z and the running term are integrated
    as the general path does (z += (G - phi) h, running term q/2 z^T Lambda z dt / substeps per
    step), the running term summed over steps before the weights (rounding-level differences)."""
    steps, rollouts = chis.shape[:2]
    # z as a grid (rollouts, K+1, ..., K+1): the outer product of the tables needs no index
    # arithmetic then (the flat layout's reshape cost a division per element and step)
    z0 = problem.basis.as_grid(problem.initial_state[problem.sensor_dim :])
    carry = (jnp.broadcast_to(z0, (rollouts,) + z0.shape), jnp.zeros((rollouts,) + z0.shape))
    advance = partial(_coverage_block, problem, problem.dt / substeps)
    size = min(COVERAGE_BLOCK, steps)
    full = steps // size
    carry, _ = jax.lax.scan(advance, carry, chis[: full * size].reshape((full, size) + chis.shape[1:]))
    if steps % size:
        carry, _ = advance(carry, chis[full * size :])
    z, squares = (a.reshape(rollouts, -1) for a in carry)
    return problem.ergodic_rate(squares) * problem.dt / substeps + problem.ergodic_final(z**2)


def _coverage_block(problem, h, carry, chis):
    """z and the sum of z**2 over a block of integration steps; chis (steps, rollouts, agents, dim)."""
    z, squares = carry
    tables = problem.basis.cosine_tables(chis)
    for i in range(chis.shape[0]):
        squares = squares + z * z
        z = z + problem.accumulator_rate_from_tables(tables[i], flat=False) * h
    return (z, squares), None


def batch_shape(n_rollouts: int, batch_size: int) -> int:
    """Rollouts per compiled batch: ``batch_size``, or for fewer rollouts the next power of two
    (at least 16). A short last batch is padded to this shape, so one program serves every
    ``n_rollouts`` of the same power-of-two class and every count beyond ``batch_size``."""
    return min(batch_size, max(16, 1 << (int(n_rollouts) - 1).bit_length()))


# On a CPU with several cores the rollouts are split into one batch per core, run in worker
# threads (XLA releases Python's lock while a program runs): 1.4x on 2 cores for the bench
# problem. Below MIN_ROLLOUTS_PER_THREAD rollouts per core a batch is too small to be worth a
# thread; at most MAX_THREADS batches are in memory at once (each holds its own work arrays).
MIN_ROLLOUTS_PER_THREAD = 64
MAX_THREADS = 8


def _threads(n_rollouts: int) -> int:
    if jax.default_backend() != "cpu":
        return 1
    return max(1, min(cpu_cores(), MAX_THREADS, n_rollouts // MIN_ROLLOUTS_PER_THREAD))


def _in_threads(work, starts, threads, done=None):
    """``[work(s) for s in starts]``, in ``threads`` worker threads; ``done(s)`` in this thread as each
    ends, in order. Ctrl-C (heard here) cancels the batches not started."""
    if threads <= 1 or len(starts) <= 1:
        out = []
        for s in starts:
            out.append(work(s))
            if done is not None:
                done(s)
        return out
    pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="ergodic-sddp-simulate")
    try:
        futures = [pool.submit(work, s) for s in starts]
        out = []
        for s, future in zip(starts, futures):
            while not future.done():  # short waits: Ctrl-C is heard at once
                futures_wait([future], timeout=0.05)
            out.append(future.result())
            if done is not None:
                done(s)
        return out
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


@renamed_keywords("simulate", noise="noise_reading")
def simulate(
    problem,
    sol,
    n_rollouts: int,
    seed: int = 0,
    feedback: str = "states",
    feedback_states=None,
    substeps: int = 1,
    noise_reading: str | None = None,
    divergence_bound: float = 1e6,
    batch_size: int = 1000,
    store_states: bool = True,
    progress=None,
) -> SimulationResult:
    """Closed-loop Monte Carlo of ``sol``'s policy on ``problem``'s noisy system.

    Args:
        problem: the problem that was solved (its system's ``noise_intensity`` sets the noise).
        sol: a :class:`~ergodic_sddp.Solution` (or anything with ``x``, ``u``, ``K``).
        n_rollouts: number of rollouts R (>= 1).
        seed: integer seed; same seed, same numbers.
        feedback: ``"full"`` (all gains), ``"none"`` (open loop) or ``"states"`` (gains on
            ``feedback_states`` only).
        feedback_states: indices of the (augmented) state whose gains act under ``"states"``
            (default: the sensor states of an ergodic problem, the whole state otherwise).
        substeps: integration steps per control step (>= 1).
        noise_reading: ``"brownian"`` or ``"per-step"``; default: the system's own reading
            (``noise``, the older name of this keyword, still works and warns).
        divergence_bound: a rollout with any |x_i| above this is marked diverged: every entry of the
            augmented state, an unwrapped heading and the coverage z included.
        batch_size: rollouts per compiled batch (see :func:`batch_shape`: no count of rollouts
            recompiles a batch size once compiled); on a CPU with several cores the rollouts are
            split into one batch per core (at most ``MAX_THREADS``), run side by side in threads.
            Each rollout draws its own noise (its key is ``fold_in`` of the seed and its index), so
            its numbers do not depend on the batch it runs in (to rounding, ~1e-14, for batches of
            1-3 rollouts, which XLA vectorizes differently).
        store_states: keep every rollout's states and inputs (``states``, ``controls``); False keeps
            only the per-rollout numbers (no (R, N+1, n_s) states or (R, N, p) inputs in memory).
        progress: optional callable(done, total), called as batches of rollouts finish.

    Returns:
        a :class:`SimulationResult` of the R rollouts.

    Raises:
        TypeError: a count or the seed that is not an integer, or ``sol`` without ``x``, ``u`` and ``K``.
        ValueError: a count, bound or seed out of range, an unknown ``feedback`` or ``noise_reading``,
            ``sol``'s arrays that do not fit ``problem``, or work or memory beyond this machine's bounds
            (``core.resources``: the message names the parameter and the estimate).
        RuntimeError: JAX's float64 was switched off after the package turned it on.
    """
    n_rollouts = positive_int(n_rollouts, "n_rollouts")
    substeps = positive_int(substeps, "substeps")
    check_work(estimate(horizon=problem.horizon, substeps=substeps), {"steps": "substeps"})
    batch_size = positive_int(batch_size, "batch_size")
    positive_float(divergence_bound, "divergence_bound")
    reading = choice(
        problem.system.noise_reading if noise_reading is None else noise_reading, "noise_reading", NOISE_READINGS
    )
    require_float64("simulate")
    seed = check_seed(seed)
    n = problem.state_dim
    x_nom, u_nom, K = solution_arrays(sol, problem, "sol")
    # before any work: a count whose per-rollout numbers (or states) cannot fit is refused with the estimate
    check_rollouts(
        n_rollouts,
        problem.horizon,
        n,
        u_nom.shape[1],
        option="n_rollouts",
        keep_states=n_rollouts if store_states else 0,
    )
    keep = acting_states(problem, feedback, feedback_states)
    # device_put, not jnp.asarray: the latter compiles a program of its own for every new shape (horizon)
    K = jax.device_put(np.asarray(K)[:, :, list(keep)])  # only the gains that act
    n_store = int(getattr(problem, "sensor_dim", n))
    xs_nom, us_nom = jax.device_put(np.asarray(x_nom)), jax.device_put(np.asarray(u_nom))
    threads = _threads(n_rollouts)
    shape = batch_shape(-(-n_rollouts // threads), batch_size)
    split = coverage_after(problem, keep, substeps, float(divergence_bound), shape)

    def piece(start):
        # Every batch has the compiled shape; the rollouts past n_rollouts of the last one are dropped.
        keys = rollout_keys(seed, start, shape)
        out = _batch(
            problem,
            xs_nom,
            us_nom,
            K,
            keys,
            reading,
            substeps,
            float(divergence_bound),
            n_store,
            bool(store_states),
            keep,
            split,
        )
        return jax.tree_util.tree_map(lambda a: np.asarray(a)[: min(shape, n_rollouts - start)], out)

    pieces = _in_threads(
        piece,
        list(range(0, n_rollouts, shape)),
        threads,
        None if progress is None else lambda start: progress(min(start + shape, n_rollouts), n_rollouts),
    )
    cat = lambda i: None if pieces[0][i] is None else np.concatenate([p[i] for p in pieces])
    terms = {name: np.concatenate([p[2][name] for p in pieces]) for name in pieces[0][2]}
    cost = sum(terms.values())
    return SimulationResult(
        states=cat(0),
        controls=cat(1),
        cost=cost,
        terms=terms,
        ergodic_cost=terms.get("ergodic_cost"),
        diverged=cat(3),
        seed=int(seed),
        noise_reading=reading,
        substeps=substeps,
        feedback_states=keep,
    )
