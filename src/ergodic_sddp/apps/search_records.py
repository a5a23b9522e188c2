"""The records of a search folder, checked before anything is drawn from them.

``search.json`` and each ``runs/<method>.npz`` were written by ``search``; a folder that was edited,
damaged or swapped must give one line naming the file and the field at fault (and what to run),
never a figure of meaningless data or an error from inside numpy or matplotlib. Every field that
``plot`` and ``animate`` read is checked: its type, its range, its shape against the others
(steps, targets, grid cells) and its finiteness. Fields a later version adds are left alone.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..io.store import StoreError
from ..target_search.loop import METHODS

# the arrays of one runs/<method>.npz besides "explored" (search_run writes them, check_run reads them)
RUN_KEYS = (
    "states",
    "controls",
    "measurements",
    "entropy",
    "spread",
    "error",
    "estimate",
    "replan_steps",
    "beliefs",
    "eids",
    "truth",
    "decoy",
)


# keys of search.json that plot and animate read, with what each must be
_POSITIVE = ("dt", "threshold", "success_radius", "budget_seconds")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_info(path: Path, info, advice: str) -> dict:
    """``search.json`` as read, checked field by field; StoreError naming ``path`` and the field."""

    def bad(field, why):
        return StoreError(f"{path}: {field}: {why}", advice)

    if not isinstance(info, dict):
        raise bad("keys", "expected a JSON object of the search's settings and runs")
    missing = [k for k in ("lengths", "grid", "eid_grid", "methods", "runs", *_POSITIVE) if k not in info]
    if missing:
        raise bad(missing[0], "missing")
    lengths = info["lengths"]
    if not isinstance(lengths, list) or len(lengths) != 2 or not all(_is_number(v) and v > 0 for v in lengths):
        raise bad("lengths", f"expected 2 positive finite side lengths, got {str(lengths)[:60]}")
    for key in ("grid", "eid_grid"):
        cells = info[key]
        if not isinstance(cells, list) or len(cells) != 2 or not all(_is_int(c) and 2 <= c <= 2**15 for c in cells):
            raise bad(key, f"expected 2 whole numbers of cells per side in [2, 32768], got {str(cells)[:60]}")
    for key in _POSITIVE:
        if not (_is_number(info[key]) and info[key] > 0):
            raise bad(key, f"expected a finite number > 0, got {str(info[key])[:60]}")
    methods = info["methods"]
    if not isinstance(methods, list) or not methods or not all(isinstance(m, str) for m in methods):
        raise bad("methods", f"expected a non-empty list of method names, got {str(methods)[:60]}")
    unknown = [m for m in methods if m not in METHODS]
    if unknown or len(set(methods)) != len(methods):
        raise bad("methods", f"each once and one of {', '.join(METHODS)}, got {str(unknown or methods)[:60]}")
    runs = info["runs"]
    if not isinstance(runs, dict) or any(not isinstance(runs.get(m), dict) for m in methods):
        raise bad("runs", "expected a summary (a JSON object) for each of the methods")
    for m in methods:
        ttl = runs[m].get("time_to_localise")
        if ttl is not None and not (_is_number(ttl) and ttl >= 0):
            raise bad(f"runs.{m}.time_to_localise", f"expected null or a finite number >= 0, got {str(ttl)[:60]}")
    return info


def check_run(path: Path, run: dict, info: dict, advice: str) -> dict:
    """The arrays of one ``runs/<method>.npz`` (``RUN_KEYS`` and ``explored``), checked
    against each other and against ``info`` (already :func:`check_info`-ed): shapes, dtypes and
    finiteness; StoreError naming ``path`` and the array."""

    def bad(field, why):
        return StoreError(f"{path}: {field}: {why}", advice)

    for key, value in run.items():
        if value.dtype.kind not in "iuf":
            raise bad(key, f"expected numbers, got {value.dtype}")
        # a log-belief may be -inf on a cell a measurement ruled out; nothing else may be
        if np.isnan(value).any() or (np.isinf(value).any() if key != "beliefs" else (value == np.inf).any()):
            raise bad(key, "all entries must be finite (no NaN or inf)")
    states, z, replans, controls = run["states"], run["measurements"], run["replan_steps"], run["controls"]
    if states.ndim != 2 or states.shape[0] < 1 or states.shape[1] < 2:
        raise bad("states", f"expected (steps + 1, n >= 2) robot states, got shape {states.shape}")
    steps, n = states.shape[0] - 1, states.shape[1]
    if z.ndim != 3 or z.shape[0] != steps or z.shape[2] < 1:
        raise bad("measurements", f"expected ({steps}, targets, 1 + readings) for {steps} steps, got shape {z.shape}")
    if controls.ndim != 2 or controls.shape[0] != steps:
        raise bad("controls", f"expected ({steps}, inputs) for {steps} steps, got shape {controls.shape}")
    if (
        replans.ndim != 1
        or replans.size < 1
        or replans.dtype.kind not in "iu"
        or np.any(replans < 0)
        or np.any(replans > steps)
        or np.any(np.diff(replans) <= 0)
    ):
        raise bad("replan_steps", f"expected one or more increasing steps in [0, {steps}]")
    targets, cells, eid_cells = z.shape[1], math.prod(info["grid"]), math.prod(info["eid_grid"])
    want = {
        "entropy": (steps + 1, targets),
        "spread": (steps + 1, targets),
        "error": (steps + 1, targets),
        "estimate": (steps + 1, targets, 2),
        "truth": (targets, 2),
        "explored": (2,),
        "beliefs": (replans.size + 1, targets, cells),
        "eids": (replans.size, eid_cells),
    }
    for key, shape in want.items():
        if run[key].shape != shape:
            raise bad(
                key,
                f"expected shape {shape} ({steps} steps, {targets} targets, {cells} grid cells, "
                f"{eid_cells} EID cells, {replans.size} plans), got {run[key].shape}",
            )
    if run["decoy"].shape not in ((0,), (2,)):
        raise bad("decoy", f"expected no entries or 2 coordinates, got shape {run['decoy'].shape}")
    explored = run["explored"]
    if explored.dtype.kind not in "iu" or np.any(explored < 0) or np.any(explored >= n) or explored[0] == explored[1]:
        raise bad("explored", f"expected 2 distinct state indices in [0, {n - 1}], got {explored.tolist()}")
    return run
