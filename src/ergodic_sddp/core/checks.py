"""Input validation helpers: every message names the parameter and what is allowed."""

from __future__ import annotations

import re

import numpy as np


class ParameterError(ValueError):
    """A value of one named parameter that is refused; the message is ``"name: why"``.

    ``named(names)`` is the same error under the name the user typed: a command-line tool
    that fills a config's fields from its flags maps ``"max_iterations"`` to
    ``"--max-iterations"``, so the message names the flag."""

    def __init__(self, name: str, why: str):
        super().__init__(printable(f"{name}: {why}"))
        self.name, self.why = name, why

    def __reduce__(self):  # rebuilt from its parts (a sweep worker's error crosses to the client)
        return type(self), (self.name, self.why)

    def named(self, names: dict) -> "ParameterError":
        return ParameterError(names.get(self.name, self.name), self.why)


def _dtype_kind(value) -> str:
    try:
        return np.asarray(value).dtype.kind
    except (TypeError, ValueError):  # ragged lists: the float conversion below reports them
        return "O"


def as_float_array(value, name: str, shape: tuple | None = None, ndim: int | None = None) -> np.ndarray:
    if isinstance(value, (str, bytes)) or _dtype_kind(value) in "USbcMmV":
        # numpy would turn "5" into 5.0, True into 1.0 and 1+2j into 1.0 (dropping the imaginary
        # part): none is the real number the user meant
        raise TypeError(f"{name}: expected an array of numbers, got {type(value).__name__} {value!r:.60}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected an array of numbers, got {type(value).__name__}") from exc
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name}: expected {ndim} dimension(s), got shape {arr.shape}")
    if shape is not None and arr.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: all entries must be finite (no NaN or inf)")
    return arr


def positive_float(value, name: str, allow_zero: bool = False) -> float:
    if isinstance(value, (str, bytes, bool, np.bool_)):
        raise TypeError(f"{name}: expected a number, got {type(value).__name__} {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected a number, got {type(value).__name__}") from exc
    ok = v >= 0 if allow_zero else v > 0
    if not np.isfinite(v) or not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ParameterError(name, f"must be a finite number {bound}, got {value!r}")
    return v


def positive_int(value, name: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ParameterError(name, f"must be an integer >= {minimum}, got {value}")
    return int(value)


def spd_matrix(value, name: str, size: int | None = None) -> np.ndarray:
    arr = as_float_array(value, name, ndim=2)
    if arr.shape[0] != arr.shape[1] or (size is not None and arr.shape[0] != size):
        want = f"({size}, {size})" if size is not None else "square"
        raise ValueError(f"{name}: expected a {want} matrix, got shape {arr.shape}")
    if not np.allclose(arr, arr.T, rtol=1e-10, atol=1e-12):
        raise ValueError(f"{name}: must be symmetric positive definite (it is not symmetric)")
    if np.linalg.eigvalsh(arr).min() <= 0:
        raise ValueError(f"{name}: must be symmetric positive definite (smallest eigenvalue <= 0)")
    return arr


def mixture_arrays(weights, means, covs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A Gaussian mixture's (J,) weights (normalized), (J, d) means and (J, d, d) covariances,
    checked: weights >= 0 summing to 1 (within 1e-6), one mean and one symmetric positive definite
    covariance per weight. Raises ValueError naming ``weights``, ``means``, ``covs`` or ``covs[j]``."""
    w = as_float_array(weights, "weights", ndim=1)
    if w.size < 1 or np.any(w < 0) or w.sum() <= 0:
        raise ValueError("weights: need at least one weight, all >= 0 with a positive sum")
    if abs(w.sum() - 1.0) > 1e-6:
        raise ValueError(f"weights: must sum to 1, got {w.sum():.6g}; divide them by their sum")
    means = as_float_array(means, "means", ndim=2)
    if means.shape[0] != w.size:
        raise ValueError(f"means: expected {w.size} rows (one per weight), got shape {means.shape}")
    covs = as_float_array(covs, "covs", ndim=3)
    if covs.shape != (w.size, means.shape[1], means.shape[1]):
        raise ValueError(f"covs: expected shape {(w.size, means.shape[1], means.shape[1])}, got {covs.shape}")
    for j in range(w.size):
        spd_matrix(covs[j], f"covs[{j}]")
    return w / w.sum(), means, covs


def choice(value, name: str, allowed) -> str:
    if value not in allowed:
        raise ParameterError(name, f"must be one of {sorted(allowed)}, got {value!r}")
    return value


def require_float64(what: str) -> None:
    """RuntimeError unless JAX computes in float64 (``import ergodic_sddp`` turns it on; code that
    turned it off afterwards would get float32 results that look fine and are not)."""
    import jax

    if not jax.config.jax_enable_x64:
        raise RuntimeError(
            f"{what}: jax_enable_x64 is off, so JAX would compute in float32; the library needs "
            "float64 (its recursions and tolerances are meaningless in float32). Call "
            "jax.config.update('jax_enable_x64', True) before using ergodic_sddp"
        )


# what str.splitlines() breaks a line at, and every other control character: a key, a value or a
# path from a file that holds one is shown escaped, so that a message stays one line
_BREAKS = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029]")


def printable(text: str) -> str:
    """``text`` with its control characters and line breaks written as escapes (``\\n``): one line."""
    return _BREAKS.sub(lambda m: repr(m.group())[1:-1], str(text))


MAX_NESTING = 16  # levels of lists and tables a file's value may have (the deepest any key takes is 3)


def nesting_error(data, limit: int = MAX_NESTING) -> str | None:
    """Where ``data`` (parsed TOML or JSON) holds lists or tables nested more than ``limit`` levels
    deep, ``"key: why"`` naming the first such key; None when none does. Iterative: a value nested
    thousands of levels deep is measured without recursion."""
    stack = [(data, "", 0)]
    while stack:
        value, where, depth = stack.pop()
        if depth > limit:
            return f"{where or 'file'}: nested more than {limit} levels deep (lists of lists ...); no key takes that"
        if isinstance(value, dict):
            stack += [(v, f"{where}.{k}" if where else str(k), depth + 1) for k, v in value.items()]
        elif isinstance(value, list):
            stack += [(v, where, depth + 1) for v in value]
    return None


def one_line(exc: BaseException) -> str:
    """An exception as one line of at most 500 characters (``Type: message``), for a record or a terminal."""
    text = " ".join(str(exc).split()) or "(no message)"
    return f"{type(exc).__name__}: {text}"[:500]


def outside_domain(x0, explored, lengths) -> str | None:
    """The warning text (key ``x0``) when x0 puts a sensor outside the domain [0, L_1] x ... x
    [0, L_N], else None. ``explored``: the state indices of one sensor, or a tuple of such tuples
    for a team. Numpy only: the problem file's checks read it without JAX."""
    groups = explored if explored and isinstance(explored[0], tuple) else (explored,)
    x0, lengths = np.asarray(x0, dtype=float), np.asarray(lengths, dtype=float)
    for group in groups:
        position = x0[list(group)]
        if np.any(position < 0) or np.any(position > lengths):
            return (
                f"x0: puts the sensor at {position.tolist()}, outside the domain [0, L] with L = "
                f"{lengths.tolist()}; the solve may stop where it starts (its coverage counts only time "
                "inside): start it inside"
            )
    return None


class OutsideDomainWarning(UserWarning):
    """x0 puts a sensor outside the domain [0, L_1] x ... x [0, L_N]: accepted (a sensor may
    start outside and enter), but its coverage counts nothing until it enters and the boundary
    penalty's gradient dominates, so a solve from there often stops where it started. (Defined
    here, with the checks, so that the problem file's schema reads it without importing JAX;
    ``problems.problem`` warns it.)"""
