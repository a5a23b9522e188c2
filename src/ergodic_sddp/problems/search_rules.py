"""The rules of a search that its file's check needs, apart from the search itself (which needs JAX).

``ergodic-sddp check`` and the search file's description read these without importing JAX; the
search (``target_search``) uses the same objects: the method names, the default basis order
from the sensor's range and the work estimate of one search.
"""

from __future__ import annotations

import math

import numpy as np

from ..core.checks import positive_float, positive_int
from ..core.resources import Work, estimate

METHODS = ("sddp", "ddp", "fixed", "lawnmower", "greedy")
PLANNED = ("sddp", "ddp", "fixed")
K_LIMITS = (4, 24)  # the default K's range: below 4 nothing is resolved; above 24, (K+1)^2 > 625 states
# The sensors' default ranges (the ``range`` defaults of target_search.sensors' constructors; a test
# holds them equal): what the default K reads when a search file gives no [sensor] range.
SENSOR_RANGES = {"range_detector": 1.0, "bearing_sensor": 2.0}


def default_K(lengths, sensor_range: float) -> int:
    """The default basis order of a search: the smallest K whose finest cosine's half-wavelength
    L / K on the longest side is at most the sensor's range (``K = ceil(L_max / range)``), kept
    within ``K_LIMITS``. A coarser basis cannot put the EID's structure, a footprint's width
    apart, into phi_k: K = 6 on a 10-unit side resolves 1.7 units against a range of 1."""
    L = float(np.max(np.asarray(lengths, dtype=float)))
    if not sensor_range > 0:
        raise ValueError(f"range: must be > 0, got {sensor_range}")
    return int(np.clip(np.ceil(L / float(sensor_range) - 1e-9), *K_LIMITS))


def search_work(grid, eid_grid, budget: int, replan_every: int, n_targets: int) -> Work:
    """The work of one search (``resources.estimate``): ``budget`` steps updating ``n_targets``
    beliefs on the cells of ``grid``, and an EID on ``eid_grid`` at each of the plans."""
    return estimate(
        targets=n_targets,
        cells=math.prod(int(c) for c in grid),
        eid_cells=math.prod(int(c) for c in eid_grid),
        search_steps=budget,
        replans=-(-int(budget) // int(replan_every)),
    )


def probability(value, name: str) -> float:
    """A probability in [0, 1) (ValueError naming ``name`` otherwise)."""
    v = positive_float(value, name, allow_zero=True)
    if v >= 1:
        raise ValueError(f"{name}: must be a probability in [0, 1), got {value}")
    return v


def sensor_parameters(kind: str, given: dict) -> dict:
    """The numbers of a built-in sensor (``range_detector`` or ``bearing_sensor``, the keywords of
    its constructor), checked: ``range`` and ``std`` > 0, ``p_max`` in (0, 1), ``false_alarm`` and
    ``outlier`` in [0, 1). Raises TypeError or ValueError naming the parameter."""
    checks = {
        "range": positive_float,
        "std": positive_float,
        "p_max": probability,
        "false_alarm": probability,
        "outlier": probability,
    }
    out = {name: checks[name](value, name) for name, value in given.items() if name in checks}
    if "p_max" in out and out["p_max"] <= 0:
        raise ValueError(
            f"p_max: must be > 0 (the {'detector' if kind == 'range_detector' else 'sensor'} would never see the target)"
        )
    return out


def check_settings(threshold, success_radius=None, lane=None, max_iterations: int = 50) -> None:
    """The numbers of a search's settings that need no grid or model: ``threshold``, ``success_radius``
    and ``lane`` > 0 (domain units), ``max_iterations`` >= 1. Raises TypeError or ValueError naming it."""
    positive_float(threshold, "threshold")
    if success_radius is not None:
        positive_float(success_radius, "success_radius")
    if lane is not None:
        positive_float(lane, "lane")
    positive_int(max_iterations, "max_iterations")
