"""Solutions on disk: one ``.npz`` file holding every field of a :class:`~ergodic_sddp.Solution`.

The classes come from :mod:`~ergodic_sddp.solver.results` (which calls this module, so this one
imports none of them). Written and read field by field from the dataclass definitions, so a field added to
``Solution`` or ``IterationRecord`` is stored without changing this module. Arrays and
numbers are stored as arrays, strings as unicode arrays, other values (dicts, lists) as JSON
text; nothing needs pickle (files are read with ``allow_pickle=False``). The iteration history
is stored column by column: ``history.<field>`` holds that field of every record.

A file written by ``ergodic-sddp solve`` (``DIR/solution.npz``) is such a file; older ones
with only ``x``, ``u``, ``K`` also load (the numbers they lack read as NaN, the status as
"unknown").
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from ..core.files import write_npz  # the atomic writer (a temporary name, then os.replace)

FORMAT = "ergodic_sddp.solution/1"
_RESERVED = ("format", "none_fields", "history.length")
# what a field of an old, partial file reads as, by its annotation
_MISSING = {"float": float("nan"), "int": 0, "bool": False, "str": "unknown (not stored in this file)", "list": []}


def _storable(name: str, value) -> dict:
    """``{name: array}`` for numbers, arrays and strings; ``{name.json: text}`` for anything else."""
    if isinstance(value, (str, np.ndarray, np.generic)) or _numeric(value):
        arr = np.asarray(value)
        if arr.dtype.kind in "biufcU":
            return {name: arr}
    return {f"{name}.json": np.array(json.dumps(value))}


def _numeric(value) -> bool:
    if isinstance(value, (dict, str)):
        return False
    try:
        return np.asarray(value).dtype.kind in "biufc"
    except (TypeError, ValueError):
        return False


def _history_arrays(history, record_type) -> dict:
    arrays = {"history.length": np.array(len(history))}
    for f in dataclasses.fields(record_type):
        column = [getattr(r, f.name) for r in history]
        arrays[f"history.{f.name}"] = np.array(column, dtype=str) if all(isinstance(v, str) for v in column) \
            and column else np.array(column)
    return arrays


def solution_arrays(sol, record_type, **extra) -> dict:
    """The arrays :func:`save` writes (``extra``: more arrays, e.g. the time grid ``t``);
    ``record_type`` is the dataclass of the history's records."""
    arrays = {"format": np.array(FORMAT)}
    none_fields = []
    for f in dataclasses.fields(sol):
        value = getattr(sol, f.name)
        if f.name == "history":
            arrays.update(_history_arrays(value, record_type))
        elif value is None:
            none_fields.append(f.name)
        else:
            arrays.update(_storable(f.name, value))
    arrays["none_fields"] = np.array(none_fields, dtype=str)
    for name, value in extra.items():
        if name in arrays or name in _RESERVED or name.startswith("history."):
            raise ValueError(f"{name}: is a field of the solution; pick another name for the extra array")
        arrays[name] = np.asarray(value)
    return arrays


def save(sol, record_type, path, **extra) -> None:
    """Write ``sol`` (every field, the history included) to ``path`` atomically; no pickle."""
    write_npz(Path(path), **solution_arrays(sol, record_type, **extra))


def _value(d, name):
    if name in d.files:
        arr = d[name]
        return arr.item() if arr.ndim == 0 else arr
    return json.loads(str(d[f"{name}.json"]))


def _has(d, name) -> bool:
    return name in d.files or f"{name}.json" in d.files


def _default(f):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return _MISSING.get(str(f.type).split("|")[0].strip(), None)


def _history(d, IterationRecord) -> list:
    if "history.length" not in d.files:
        return []
    fields = dataclasses.fields(IterationRecord)
    columns = {f.name: list(d[f"history.{f.name}"].tolist()) for f in fields if f"history.{f.name}" in d.files}
    n = int(d["history.length"])
    return [IterationRecord(**{f.name: columns[f.name][i] if f.name in columns else _default(f) for f in fields})
            for i in range(n)]


def load(path, Solution, IterationRecord, Status):
    """Read a solution file into the given classes (:func:`ergodic_sddp.load_solution` names them)."""
    path = Path(path)
    try:
        d = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise ValueError(f"{path}: cannot read as a solution file ({type(exc).__name__}: {exc})") from None
    with d:
        if not hasattr(d, "files") or any(k not in d.files for k in ("x", "u", "K")):
            raise ValueError(f"{path}: not a solution file (it needs the arrays x, u and K)")
        none_fields = set(d["none_fields"].tolist()) if "none_fields" in d.files else set()
        kwargs = {}
        for f in dataclasses.fields(Solution):
            if f.name == "history":
                kwargs["history"] = _history(d, IterationRecord)
            elif f.name in none_fields:
                kwargs[f.name] = None
            elif _has(d, f.name):
                kwargs[f.name] = _value(d, f.name)
            else:
                kwargs[f.name] = _default(f)
    for name in ("x", "u", "K"):
        kwargs[name] = np.asarray(kwargs[name], dtype=np.float64)
    if kwargs.get("result") is not None:  # the status code is stored as its integer
        kwargs["result"] = Status(int(kwargs["result"]))
    return Solution(**kwargs)
