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
import os
import shutil
from pathlib import Path

GIB = 2.0**30
MEMORY_VARIABLE = "ERGODIC_SDDP_MEMORY_GB"


def memory_limit_bytes() -> float:
    """The memory work may need: ``$ERGODIC_SDDP_MEMORY_GB`` GiB, else the memory available now."""
    text = os.environ.get(MEMORY_VARIABLE)
    if text:
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"{MEMORY_VARIABLE}: expected a number of GiB, got {text!r}") from None
        if not value > 0:
            raise ValueError(f"{MEMORY_VARIABLE}: must be > 0, got {text!r}")
        return value * GIB
    return float(_available_memory())


def _available_memory() -> int:
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    try:  # not Linux: half the physical memory
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2
    except (ValueError, OSError, AttributeError):  # not POSIX: assume a laptop
        return int(8 * GIB)


def solver_terms(n_sensor: int, n_controls: int, n_coefficients: int, horizon: int) -> dict:
    """Bytes of the solver's largest arrays, by what drives them: "value_hessian" (the n x n
    V_xx and its update, n = sensor states + coefficients) and "per_step" (nominal, trial and
    rollout states, gains, Jacobians for each of the ``horizon`` steps)."""
    n = n_sensor + n_coefficients
    return {"value_hessian": 8.0 * 3 * n * n,
            "per_step": 8.0 * horizon * (n * (4 + 2 * n_controls + n_sensor) + n_sensor**2)}


def check_solver_memory(n_sensor: int, n_controls: int, n_coefficients: int, horizon: int) -> None:
    """ValueError naming ``K`` or ``horizon`` (the larger term) when the estimate exceeds the limit."""
    terms = solver_terms(n_sensor, n_controls, n_coefficients, horizon)
    need, limit = sum(terms.values()), memory_limit_bytes()
    if need <= limit:
        return
    larger = max(terms, key=terms.get)
    key = "K" if larger == "value_hessian" else "horizon"  # the user's parameter that drives it
    why = (f"{n_coefficients} Fourier coefficients in the state" if key == "K"
           else f"{horizon} steps of a state of size {n_sensor + n_coefficients}")
    source = f"${MEMORY_VARIABLE}" if os.environ.get(MEMORY_VARIABLE) else f"available memory; set ${MEMORY_VARIABLE}"
    raise ValueError(f"{key}: the solver would need at least {need / GIB:.3g} GiB ({why}); "
                     f"limit {limit / GIB:.3g} GiB ({source} to change it)")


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
        raise ValueError(f"{option}: needs about {size_text(memory)} of memory, more than the "
                         f"{size_text(free)} available; ask for less")
    if disk and folder is not None:
        existing = Path(folder)
        while not existing.exists():
            existing = existing.parent
        room = shutil.disk_usage(existing).free
        if disk > room:
            raise ValueError(f"{option}: needs about {size_text(disk)} of disk, more than the "
                             f"{size_text(room)} free at {existing}; ask for less")
