"""Memory estimates: refuse a problem that cannot fit before anything large is allocated.

The solver's memory grows like n^2 (the dense value Hessian V_xx of the augmented state
[x; z], n = n_x + (K+1)^N, carried through the backward pass) plus N n (1 + p + n_x)
(states, gains and accumulator Jacobians for each of the N steps). :func:`solver_bytes`
counts those arrays (a lower bound: XLA adds temporaries). The limit is the machine's
physical memory, or ``ERGODIC_SDDP_MEMORY_GB`` (in GiB) when that variable is set.
"""
from __future__ import annotations

import os

GIB = 2.0**30
MEMORY_VARIABLE = "ERGODIC_SDDP_MEMORY_GB"


def memory_limit_bytes() -> float:
    """The memory a problem may need: ``$ERGODIC_SDDP_MEMORY_GB`` GiB, else the physical memory."""
    text = os.environ.get(MEMORY_VARIABLE)
    if text:
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"{MEMORY_VARIABLE}: expected a number of GiB, got {text!r}") from None
        if not value > 0:
            raise ValueError(f"{MEMORY_VARIABLE}: must be > 0, got {text!r}")
        return value * GIB
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # not POSIX: assume a laptop
        return 16 * GIB


def solver_terms(n_sensor: int, n_controls: int, n_coefficients: int, horizon: int) -> dict:
    """Bytes of the solver's largest arrays: per-problem ("K": the n x n value Hessian and its
    update) and per-step ("horizon": nominal, trial and rollout states, gains, Jacobians)."""
    n = n_sensor + n_coefficients
    return {"K": 8.0 * 3 * n * n,
            "horizon": 8.0 * horizon * (n * (4 + 2 * n_controls + n_sensor) + n_sensor**2)}


def check_solver_memory(n_sensor: int, n_controls: int, n_coefficients: int, horizon: int) -> None:
    """ValueError naming ``K`` or ``horizon`` (the larger term) when the estimate exceeds the limit."""
    terms = solver_terms(n_sensor, n_controls, n_coefficients, horizon)
    need, limit = sum(terms.values()), memory_limit_bytes()
    if need <= limit:
        return
    key = max(terms, key=terms.get)
    why = (f"{n_coefficients} Fourier coefficients in the state" if key == "K"
           else f"{horizon} steps of a state of size {n_sensor + n_coefficients}")
    source = f"${MEMORY_VARIABLE}" if os.environ.get(MEMORY_VARIABLE) else f"physical memory; set ${MEMORY_VARIABLE}"
    raise ValueError(f"{key}: the solver would need at least {need / GIB:.3g} GiB ({why}); "
                     f"limit {limit / GIB:.3g} GiB ({source} to change it)")
