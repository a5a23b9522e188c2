"""What fits on this machine: refuse work that cannot fit before anything large is allocated.

One memory policy for every check: the memory available now (``MemAvailable``), or
``ERGODIC_SDDP_MEMORY_GB`` (in GiB) when that variable is set.

The solver's memory grows like n^2 (the dense value Hessian V_xx of the augmented state
[x; z], n = n_x + (K+1)^N, carried through the backward pass) plus N n (1 + p + n_x)
(states, gains and accumulator Jacobians for each of the N steps). :func:`solver_bytes`
counts those arrays (a lower bound: XLA adds temporaries). The limit is the machine's
physical memory, or ``ERGODIC_SDDP_MEMORY_GB`` (in GiB) when that variable is set.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import shutil
import time
from pathlib import Path

import numpy as np

from .checks import ParameterError, positive_int

GIB = 2.0**30
MEMORY_VARIABLE = "ERGODIC_SDDP_MEMORY_GB"


def memory_limit_bytes() -> float:
    """The memory work may need: ``$ERGODIC_SDDP_MEMORY_GB`` GiB, else the memory available now."""
    gib = _variable(MEMORY_VARIABLE, "a number of GiB")
    return gib * GIB if gib is not None else float(_available_memory())


def _variable(name: str, what: str = "a number") -> float | None:
    """The number > 0 the environment variable ``name`` holds, None when it is unset or empty."""
    text = os.environ.get(name)
    if not text:
        return None
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{name}: expected {what}, got {text!r}") from None
    if not value > 0:
        raise ValueError(f"{name}: must be > 0, got {text!r}")
    return value


MEMINFO_SECONDS = (
    1.0  # how long one reading of /proc/meminfo serves (a read costs ~0.1 ms; a small solve checks it twice)
)
_MEMINFO: list = [None, -math.inf]  # the last reading of MemAvailable (bytes) and its time.monotonic()


def _available_memory() -> int:
    value, read_at = _MEMINFO
    if value is not None and time.monotonic() - read_at < MEMINFO_SECONDS:
        return value
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                _MEMINFO[:] = [int(line.split()[1]) * 1024, time.monotonic()]
                return _MEMINFO[0]
    try:  # not Linux: half the physical memory
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2
    except (ValueError, OSError, AttributeError):  # not POSIX: assume a laptop
        return int(8 * GIB)


def solver_terms(n_sensor: int, n_controls: int, n_coefficients: int, horizon: int) -> dict:
    """Bytes of the solver's largest arrays, by what drives them: "value_hessian" (the n x n
    V_xx and its update, n = sensor states + coefficients) and "per_step" (nominal, trial and
    rollout states, gains, Jacobians for each of the ``horizon`` steps)."""
    n = n_sensor + n_coefficients
    return {
        "value_hessian": 8.0 * 3 * n * n,
        "per_step": 8.0 * horizon * (n * (4 + 2 * n_controls + n_sensor) + n_sensor**2),
    }


def check_solver_memory(n_sensor: int, n_controls: int, n_coefficients: int, horizon: int) -> None:
    """ValueError naming ``K`` or ``horizon`` (the larger term) when the estimate exceeds the limit."""
    terms = solver_terms(n_sensor, n_controls, n_coefficients, horizon)
    need, limit = sum(terms.values()), memory_limit_bytes()
    if need <= limit:
        return
    larger = max(terms, key=terms.get)
    key = "K" if larger == "value_hessian" else "horizon"  # the user's parameter that drives it
    why = (
        f"{n_coefficients} Fourier coefficients in the state"
        if key == "K"
        else f"{horizon} steps of a state of size {n_sensor + n_coefficients}"
    )
    source = f"${MEMORY_VARIABLE}" if os.environ.get(MEMORY_VARIABLE) else f"available memory; set ${MEMORY_VARIABLE}"
    raise ValueError(
        f"{key}: the solver would need at least {need / GIB:.3g} GiB ({why}); "
        f"limit {limit / GIB:.3g} GiB ({source} to change it)"
    )


def size_text(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return ""


def check_fits(option: str, memory: float, disk: float = 0.0, folder=None) -> None:
    """Refuse, before allocating anything, work whose estimated memory or disk use does not fit."""
    free = memory_limit_bytes()
    if memory > free:
        raise ParameterError(
            option,
            f"needs about {size_text(memory)} of memory, more than the {size_text(free)} available; ask for less",
        )
    if disk and folder is not None:
        existing = Path(folder)
        while not existing.exists():
            existing = existing.parent
        room = shutil.disk_usage(existing).free
        if disk > room:
            raise ValueError(
                f"{option}: needs about {size_text(disk)} of disk, more than the "
                f"{size_text(room)} free at {existing}; ask for less"
            )


# --- bounds on work: every input that sizes work is checked here, before the work starts ----
# Each limit is far above what the paper's problems use; past it the run would take hours or
# exhaust memory before saying anything. Every message names the input and states the estimate.
MAX_ITERATIONS = 1_000_000  # solver.max_iterations / --max-iterations
HISTORY_BYTES = 600  # one iteration's record: the compiled history arrays and the Python record
MAX_SWEEP_POINTS = 10_000  # points of one sweep file
MAX_FRAMES = 5_000  # frames of one animation
WORKERS_PER_CORE = 4  # local Dask workers per core
# seeds of every file, flag and function: [0, 2**53). Streams are derived from a seed (the study's
# cells seed * 1000 + i, the search's trials seed * 100003 + t) and must stay in the 64 bits numpy's
# and JAX's generators take; 2**53 is also the largest integer a JSON reader keeps exactly.
MAX_SEED = 2**53 - 1
MAX_TRIALS = 1_000_000  # search --trials: each trial is a whole simulated search (seconds)
GRID_CELL_BYTES = 8 * 32  # a search grid cell: the belief, the information map and their work arrays


def _refuse(option: str, need: float, what: str) -> None:
    limit = memory_limit_bytes()
    if need > limit:
        raise ParameterError(
            option,
            f"{what} would need about {need / GIB:.3g} GiB of memory, more than the "
            f"{limit / GIB:.3g} GiB limit (${MEMORY_VARIABLE} changes it); ask for less",
        )


def check_iterations(max_iterations, option: str = "max_iterations") -> int:
    """``max_iterations`` as an int, refused past :data:`MAX_ITERATIONS` or when its history (one
    record per iteration, allocated up front) would not fit in memory."""
    n = positive_int(max_iterations, option, minimum=0)
    if n > MAX_ITERATIONS:
        raise ParameterError(
            option,
            f"{n} is more than the {MAX_ITERATIONS} iterations allowed (its history alone "
            f"would need about {n * HISTORY_BYTES / GIB:.3g} GiB); ask for fewer",
        )
    _refuse(option, n * HISTORY_BYTES, f"the history of {n} iterations")
    return n


def check_rollouts(
    rollouts, horizon: int, state_dim: int, control_dim: int, option: str = "--rollouts", keep_states: int = 0
) -> int:
    """Refuse a Monte Carlo whose memory does not fit: ~250 bytes per rollout (metric, cost, their
    statistics), one batch of up to 1000 rollouts' states inside the simulation, and
    ``keep_states`` rollouts whose states and inputs are kept (twice, while they are stacked)."""
    n = positive_int(rollouts, option, minimum=0)
    step = (horizon + 1) * (state_dim + control_dim) * 8
    need = n * 250.0 + min(n, 1000) * step * 2 + keep_states * step * 2
    _refuse(option, need, f"{n} rollouts of {horizon} steps")
    return n


def check_trials(trials, methods: int, option: str = "--trials", search_work: float = 0.0) -> int:
    """Search Monte Carlo trials, refused past :data:`MAX_TRIALS`, when the per-trial table of
    every method (a few numbers each) would not fit in memory, or when the whole Monte Carlo
    (trials x methods x ``search_work``, the cell evaluations of one search: :func:`estimate`)
    exceeds :data:`MAX_SEARCH_MC_WORK`; 0 means none."""
    n = positive_int(trials, option, minimum=0)
    if n > MAX_TRIALS:
        raise ParameterError(
            option,
            f"{n} is more than the {MAX_TRIALS} trials allowed (each is a whole simulated search); ask for fewer",
        )
    _refuse(option, n * methods * 8.0 * 4, f"{n} trials of {methods} methods")
    limit = _limit(SEARCH_MC_VARIABLE, MAX_SEARCH_MC_WORK)
    if n * methods * search_work > limit:
        raise ParameterError(
            option,
            f"{n} trials of {methods} methods are {n * methods * search_work:.3g} cell evaluations, more than the "
            f"{limit:.3g} a search Monte Carlo may have (${SEARCH_MC_VARIABLE} raises it); ask for fewer trials",
        )
    return n


def check_search_grid(cells, option: str) -> None:
    """A search grid (cells per side) whose belief and information maps would not fit in memory is
    refused before any is allocated."""
    count = math.prod(int(c) for c in cells)
    _refuse(option, count * GRID_CELL_BYTES, " x ".join(str(int(c)) for c in cells) + " cells")


def check_sweep_points(count: int, shape: str, mode: str = "grid") -> None:
    """Refuse a sweep of more than :data:`MAX_SWEEP_POINTS` points before any is made; ``mode``: the
    file's (a grid may list just the points it needs instead)."""
    if count > MAX_SWEEP_POINTS:
        instead = " or list only the points you need with mode = \"list\"" if mode == "grid" else ""
        raise ValueError(
            f"sweep: {shape} makes {count:.4g} points, more than the {MAX_SWEEP_POINTS} one sweep "
            f"may have; split it into several sweep files{instead}"
        )


def cpu_cores() -> int:
    """The CPU cores this process may run on (its affinity where the system tells it): the worker
    threads of ``solve_many`` and ``simulate`` on the CPU."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def check_workers(workers, cores: int | None = None, option: str = "--workers") -> int:
    """Local worker processes: at most :data:`WORKERS_PER_CORE` per core (each holds a JAX runtime
    of a few hundred MiB); a larger cluster is started apart and given as ``--scheduler``."""
    n = positive_int(workers, option, minimum=1)
    cores = cores or os.cpu_count() or 1
    if n > WORKERS_PER_CORE * cores:
        raise ValueError(
            f"{option}: {n} worker processes on {cores} cores (at most {WORKERS_PER_CORE * cores}; "
            f"about {n * 0.3:.3g} GiB of memory); start a Dask cluster and give --scheduler instead"
        )
    return n


def check_frames(frames, option: str = "--frames") -> int:
    n = positive_int(frames, option, minimum=1)
    if n > MAX_FRAMES:
        raise ValueError(
            f"{option}: {n} frames is more than the {MAX_FRAMES} allowed (each is drawn and kept "
            f"in the GIF: about {n * 0.2:.3g} s and {n * 50 / 1024:.3g} MiB); ask for fewer"
        )
    return n


SEED_RANGE = "[0, 2^53)"


def check_seed(seed, option: str = "seed") -> int:
    """A seed as an int in [0, 2**53) (:data:`MAX_SEED`), the one range of every file, flag and
    function; TypeError for what is not an integer, ParameterError outside the range."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"{option}: expected an integer in {SEED_RANGE}, got {seed!r:.60}")
    if not 0 <= int(seed) <= MAX_SEED:
        raise ParameterError(option, f"must be an integer in {SEED_RANGE}, got {seed}")
    return int(seed)


def derived_seed(seed: int, stride: int, index: int) -> int:
    """The seed of stream ``index`` of ``seed``: ``seed * stride + index``, wrapped into the
    64-bit range (unchanged for every seed below 2**63 / stride, so results of earlier runs hold)."""
    return (int(seed) * int(stride) + int(index)) % 2**63


# --- the work of a command, estimated from its inputs before anything is allocated ----------
# Memory is bounded by the machine (memory_limit_bytes); time has no such bound, so the inputs that
# multiply it have documented limits, each raised by its variable. The paper's problem uses 1000
# steps and its search examples about 5e5 belief updates: the limits are 100 times above them.
STEPS_VARIABLE = "ERGODIC_SDDP_MAX_STEPS"
MAX_STEPS = 100_000  # time steps of one trajectory: horizon (T / dt) x substeps
SEARCH_VARIABLE = "ERGODIC_SDDP_MAX_SEARCH_WORK"
MAX_SEARCH_WORK = 5e9  # cell evaluations of one search (steps x targets x cells, and the EID's)
MAX_TARGETS = 100  # targets of a search: the EID program holds one map per target, unrolled
SEARCH_MC_VARIABLE = "ERGODIC_SDDP_MAX_SEARCH_MC_WORK"
# cell evaluations of a whole search Monte Carlo: 100 times examples/search_large_map.toml's 100 trials
# of 5 methods (1.9e11, about 20 CPU-hours on a 2-core laptop)
MAX_SEARCH_MC_WORK = 2e13
BELIEF_CELL_BYTES = 8 * 6  # one target's belief on one cell: the log-belief, its update and likelihoods


@dataclasses.dataclass(frozen=True)
class Work:
    """A command's work, estimated from its inputs (:func:`estimate`).

    ``steps``: time steps of one trajectory (horizon x substeps); ``targets``: targets of a
    search; ``search``: cell evaluations of one search (each step updates every target's belief
    on every cell, each re-plan evaluates the EID at every EID cell against every belief cell);
    ``memory``: bytes, by what drives them (a lower bound: the arrays counted, not XLA's
    temporaries)."""

    steps: int = 0
    targets: int = 0
    search: float = 0.0
    memory: dict = dataclasses.field(default_factory=dict)


def estimate(
    *,
    horizon: int = 0,
    substeps: int = 1,
    sensor_states: int = 0,
    controls: int = 0,
    coefficients: int = 0,
    rollouts: int = 0,
    targets: int = 0,
    cells: int = 0,
    eid_cells: int = 0,
    search_steps: int = 0,
    replans: int = 0,
) -> Work:
    """The work of a command from the sizes of its inputs, before anything is built.

    ``horizon`` steps of a state of ``sensor_states`` with ``controls`` inputs and ``coefficients``
    Fourier coefficients (the solver), ``rollouts`` Monte Carlo rollouts of ``substeps`` per step;
    a search of ``search_steps`` steps and ``replans`` plans with ``targets`` beliefs on ``cells``
    cells and an EID on ``eid_cells``. Python integers throughout, so that no size wraps around
    (a count of 2**62 is refused, not overflowed)."""
    horizon, substeps, rollouts, targets, cells, eid_cells, search_steps, replans = (
        int(v) for v in (horizon, substeps, rollouts, targets, cells, eid_cells, search_steps, replans)
    )
    memory = {}
    if coefficients or sensor_states:
        memory.update(solver_terms(sensor_states, controls, coefficients, horizon))
    if rollouts:
        step = (horizon + 1) * (sensor_states + controls) * 8
        memory["rollouts"] = rollouts * 250.0 + min(rollouts, 1000) * step * 2
    if targets and cells:  # the beliefs in the loop and the one kept per plan for the figures
        memory["beliefs"] = float(targets * cells * (BELIEF_CELL_BYTES + 8 * (replans + 1)))
    search = targets * cells * (search_steps + replans * eid_cells)
    return Work(steps=horizon * substeps, targets=targets, search=float(search), memory=memory)


def _limit(variable: str, default: float) -> float:
    value = _variable(variable)
    return default if value is None else value


def check_work(work: Work, names: dict) -> None:
    """Refuse ``work`` past a limit in one line naming the input that drives it: ``names`` maps
    "steps", "targets", "search" and each memory term ("value_hessian", "per_step", "rollouts",
    "beliefs") to the user's name of that input (a flag or a file key)."""

    def refuse(term: str, why: str):
        raise ParameterError(names.get(term, term), why)

    steps, search = _limit(STEPS_VARIABLE, MAX_STEPS), _limit(SEARCH_VARIABLE, MAX_SEARCH_WORK)
    if work.steps > steps:
        refuse(
            "steps",
            f"{work.steps:,} time steps per trajectory, more than the {steps:,.0f} allowed "
            f"(${STEPS_VARIABLE} raises it); ask for fewer (a longer dt, a shorter T, fewer substeps)",
        )
    if work.targets > MAX_TARGETS:
        refuse(
            "targets",
            f"{work.targets:,} targets, more than the {MAX_TARGETS} a search may have (the EID holds "
            f"one map per target)",
        )
    if work.search > search:
        refuse(
            "search",
            f"{work.search:.3g} cell evaluations per search (steps x targets x cells, and the EID's at "
            f"each plan), more than the {search:.3g} allowed (${SEARCH_VARIABLE} raises it); ask for a "
            f"coarser grid or a shorter budget",
        )
    need, limit = sum(work.memory.values()), memory_limit_bytes()
    if need > limit:
        refuse(
            max(work.memory, key=work.memory.get),
            f"would need about {need / GIB:.3g} GiB of memory, more than "
            f"the {limit / GIB:.3g} GiB limit (${MEMORY_VARIABLE} changes "
            f"it); ask for less",
        )
