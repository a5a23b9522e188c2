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
import os
import zipfile
from pathlib import Path

import numpy as np

from ..core.checks import printable
from ..core.files import StoreError, npz_members, write_npz  # write_npz: atomic (a temporary name, then os.replace)

FORMAT = "ergodic_sddp.solution/1"
# x or u past this is refused: its square overflows float64, so no solve with a finite cost wrote
# it and no use of it (a rollout, a figure) is finite. The one rule for every reader of a file.
MAX_VALUE = 1e150


class MissingSolutionFile(FileNotFoundError, ValueError):
    """The solution file does not exist: a FileNotFoundError (what Python's own readers raise) that
    is also the ValueError every other refusal of :func:`load` is."""

    def __init__(self, path):
        super().__init__(2, "does not exist", str(path))

    def __str__(self):
        return f"{self.filename} does not exist"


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
        arrays[f"history.{f.name}"] = (
            np.array(column, dtype=str) if all(isinstance(v, str) for v in column) and column else np.array(column)
        )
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
    return _MISSING.get(_kind(f), None)


def _kind(f) -> str:
    return str(f.type).split("|")[0].strip()


class _Checker:
    """The checks of one file's fields; every failure is a ValueError naming the file and field."""

    def __init__(self, path):
        self.path = path

    def fail(self, name: str, why: str):
        why = " ".join(str(why).split())  # an array's repr spans lines: one line
        raise ValueError(printable(f"{self.path}: {name}: {why}; not a valid solution file"))

    def scalar(self, name: str, value, kind: str):
        """A stored number, flag or text of the annotated ``kind`` (a bool is not a number, a string
        is not a flag), as a plain Python value."""
        arr = np.asarray(value)
        if arr.ndim != 0:
            self.fail(name, f"expected a single value, got an array of shape {arr.shape}")
        wanted = {"float": "iuf", "int": "iu", "bool": "b", "str": "U"}[kind]
        if arr.dtype.kind not in wanted:
            self.fail(
                name,
                f"expected {'a number' if kind in ('float', 'int') else 'a ' + kind}, "
                f"got {arr.dtype} ({arr.item()!r:.40})",
            )
        return {"float": float, "int": int, "bool": bool, "str": str}[kind](arr.item())

    def real_array(self, name: str, value, ndim: int) -> np.ndarray:
        """A finite real array of ``ndim`` dimensions, as float64."""
        arr = np.asarray(value)
        if arr.dtype.kind not in "iuf":
            self.fail(name, f"expected real numbers, got {arr.dtype}")
        if arr.ndim != ndim:
            self.fail(name, f"expected {ndim} dimensions, got shape {arr.shape}")
        arr = arr.astype(np.float64)
        if not np.isfinite(arr).all():
            self.fail(name, "holds NaN or infinite values")
        return arr

    def trajectory(self, x, u, K):
        """x (N+1, n), u (N, p), K (N, p, n): finite and of matching shapes."""
        x, u, K = self.real_array("x", x, 2), self.real_array("u", u, 2), self.real_array("K", K, 3)
        for name, values in (("x", x), ("u", u)):
            if values.size and np.abs(values).max() > MAX_VALUE:
                self.fail(
                    name,
                    f"holds values as large as {np.abs(values).max():.3g}, past the {MAX_VALUE:.0e} "
                    "that no solve with a finite cost writes",
                )
        N, n = x.shape[0] - 1, x.shape[1]
        if N < 1 or n < 1:
            self.fail("x", f"expected (N+1, n) states with N >= 1, got shape {x.shape}")
        if u.shape[0] != N or u.shape[1] < 1:
            self.fail("u", f"expected {N} rows (one per step of x's {N + 1} states), got shape {u.shape}")
        if K.shape != (N, u.shape[1], n):
            self.fail("K", f"expected shape {(N, u.shape[1], n)} from x {x.shape} and u {u.shape}, got {K.shape}")
        return x, u, K


def _history(d, check: _Checker, IterationRecord, iterations: int) -> list:
    """The iteration records, every column checked against its annotation and the stored length;
    the length checked against ``iterations`` (one record per iteration at most) and against the
    columns present before any record is made, so a file declaring 1e9 records is refused at once."""
    if "history.length" not in d.files:
        return []
    n = check.scalar("history.length", d["history.length"], "int")
    if not 0 <= n <= iterations + 1:
        check.fail("history.length", f"must be in [0, {iterations + 1}] (iterations is {iterations}), got {n}")
    if n and not any(f"history.{f.name}" in d.files for f in dataclasses.fields(IterationRecord)):
        check.fail("history.length", f"declares {n} records, but the file holds no history column")
    columns = {}
    for f in dataclasses.fields(IterationRecord):
        name = f"history.{f.name}"
        if name not in d.files:
            continue
        col = d[name]
        if col.shape != (n,):
            check.fail(name, f"expected {n} values (history.length), got shape {col.shape}")
        columns[f.name] = [check.scalar(name, v, _kind(f)) for v in col] if n else []
    return [
        IterationRecord(
            **{
                f.name: columns[f.name][i] if f.name in columns else _default(f)
                for f in dataclasses.fields(IterationRecord)
            }
        )
        for i in range(n)
    ]


def load(path, Solution, IterationRecord, Status):
    """Read a solution file into the given classes (:func:`ergodic_sddp.load_solution` names them).

    Every field is checked (its type, x, u and K finite and of matching shapes, x and u below
    :data:`MAX_VALUE`, the history's columns against its length, the format tag) and array
    sizes are read from the file's headers before anything is inflated; any failure is a
    ValueError naming the file and the field. A path that does not exist raises
    :class:`MissingSolutionFile`, a FileNotFoundError that is also a ValueError. A FIFO or other
    non-regular file is refused without being opened."""
    path = Path(path)
    if not os.path.lexists(path):
        raise MissingSolutionFile(path)
    try:
        npz_members(path)
        d = np.load(path, allow_pickle=False)
    except StoreError as exc:
        raise ValueError(exc.problem) from None  # the file's problem; what to do is the caller's to say
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: cannot read as a solution file ({type(exc).__name__}: {exc})") from None
    if not hasattr(d, "files"):
        raise ValueError(f"{path}: not a solution file (a single .npy array, not an .npz of x, u and K)")
    try:
        with d:
            return _read(d, _Checker(path), Solution, IterationRecord, Status)
    except (OSError, EOFError, zipfile.BadZipFile, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: damaged solution file ({type(exc).__name__}: {exc})") from None


def _read(d, check: _Checker, Solution, IterationRecord, Status):
    if any(k not in d.files for k in ("x", "u", "K")):
        check.fail("x, u, K", "missing (not a solution file: it needs the arrays x, u and K)")
    if "format" in d.files and (d["format"].dtype.kind != "U" or d["format"].ndim or str(d["format"]) != FORMAT):
        check.fail("format", f"expected {FORMAT!r}, got {d['format']!r:.60}")
    none_fields = set()
    if "none_fields" in d.files:
        nf = d["none_fields"]
        if nf.dtype.kind != "U" or nf.ndim != 1:
            check.fail("none_fields", f"expected a list of field names, got {nf.dtype} of shape {nf.shape}")
        none_fields = set(nf.tolist())
    kwargs: dict = {}
    for f in dataclasses.fields(Solution):
        if f.name in ("x", "u", "K"):
            continue
        if f.name == "history":
            continue  # read last, against iterations
        if f.name in none_fields:
            if f.default is dataclasses.MISSING:
                check.fail("none_fields", f"names {f.name}, which cannot be None")
            kwargs[f.name] = None
        elif not _has(d, f.name):
            kwargs[f.name] = _default(f)
        elif f.name == "result":
            code = check.scalar("result", _value(d, "result"), "int")
            if code not in {s.value for s in Status}:
                check.fail("result", f"unknown status code {code}")
            kwargs["result"] = Status(code)
        else:
            kwargs[f.name] = check.scalar(f.name, _value(d, f.name), _kind(f))
    if kwargs["iterations"] < 0:
        check.fail("iterations", f"must be >= 0, got {kwargs['iterations']}")
    kwargs["history"] = _history(d, check, IterationRecord, kwargs["iterations"])
    if _has(d, "method") and kwargs["method"] not in ("sddp", "ddp"):
        check.fail("method", f"expected 'sddp' or 'ddp', got {kwargs['method']!r:.40}")
    kwargs["x"], kwargs["u"], kwargs["K"] = check.trajectory(d["x"], d["u"], d["K"])
    return Solution(**kwargs)
