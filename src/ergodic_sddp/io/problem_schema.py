"""The problem file's schema: which sections and keys exist, their types, and one-line errors.

Every message is ``section.key: what is wrong``, in the file's terms (never a library
parameter name or the solver's augmented [x; z] sizes).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from ..core.checks import OutsideDomainWarning, printable

FILE_HELP = """\
Sections and keys of a problem file (every key is checked; an unknown key, a wrong type, a
missing field or an out-of-range value is reported as one line `section.key: what is wrong`):

  [domain]   lengths (list of side lengths), K (int >= 1: modes 0..K per side),
             weights ("sobolev" | "paper"), normalization ("orthonormal" | "area": the Fourier
             normaliser h_k; docs/decisions.md)
  [density]  type = "gaussian" (mean, cov) | "mixture" (weights summing to 1, means, covs)
             | "image" (file: a picture or .npy array, at most 4096 x 4096 pixels; blur: std in
             domain units; invert: bool; brightness times opacity = information) | "uniform"
  [dynamics] model = "unicycle" | "single_integrator" (dim, kind) | "double_integrator" (dim, kind)
             | "diff_drive" (radius, axle) | "module:function": your own model, imported with the
             problem file's folder first on the import path and called once with sigma and
             noise_reading (or the older noise; if it takes them) and every other key of
             [dynamics] as keyword arguments, e.g.
             drag = 0.2; it returns an ergodic_sddp.StochasticSystem; then also state_dim,
             control_dim, explored. explored: indices of the state that are explored.
             Solving the file runs this function: solve only files whose code you trust.
  [noise]    sigma (>= 0), reading ("brownian" | "per-step")
  [cost]     q, qf (>= 0), R (list: diagonal, or matrix; one row per input), boundary (>= 0)
  [horizon]  T (> 0, seconds), dt (> 0, divides T), speed (> 0, optional: the robot's typical
             speed in domain units per second, default 1; only the horizon advice reads it)
  [initial]  x0 (list, the sensor state)
  [solver]   method ("sddp" | "ddp"), max_iterations, tolerance, guess (list: a constant input),
             hessian ("exact" | "gauss-newton"; expansion = "second-order" / "first-order" and
             second_order = true/false are its older spellings)
  [limits]   lower, upper (lists: box bounds on the input, handled inside the solver)
  [[agents]] several agents covering the density together, instead of [dynamics] and [initial]:
             one table each with model, x0 and the model's parameters; a "module:function"
             model takes state_dim, control_dim, explored and its own keys, as in [dynamics]
  [receding] replan_every (control steps), max_iterations: with --rollouts, also run a
             receding-horizon Monte Carlo and compare it with the fixed-gains policy

Numbers are numbers: strings ("5") and booleans (true) are refused in number lists and indices.
A problem whose solver would need more memory than the machine has (large K or T / dt) is
refused before anything is allocated ($ERGODIC_SDDP_MEMORY_GB sets the limit, in GiB).
Paths in the file (the image) are relative to the file's folder.
"""


class ProblemFileError(ValueError):
    """A problem file is invalid; the message is one line naming the key (``key``, when known)."""

    key: str | None = None
    meant: str | None = None  # an unknown key's closest known name (the key it was probably meant as)
    unknown_key: str | None = None  # an unknown key's own name, as the file spells it

    def __init__(self, message: str = ""):
        super().__init__(printable(message))  # a key or value holding a line break stays one line


class ProblemFileErrors(ProblemFileError):
    """Several broken rules of one file: ``errors``, one ProblemFileError (one line) each, in the
    file's order; the message is their lines."""

    def __init__(self, errors):
        self.errors = list(errors)
        ValueError.__init__(self, "\n".join(str(e) for e in self.errors))  # one line each (each escaped)


def raise_all(errors) -> None:
    """Raise ``errors`` (ProblemFileErrors): the one error itself, or all of them together."""
    if len(errors) == 1:
        raise errors[0]
    if errors:
        raise ProblemFileErrors(errors)


def collected(errors: list, read):
    """``read()``, or None with its broken rules (a ProblemFileError, or each of a ProblemFileErrors)
    added to ``errors``: the rules after it are still checked, and :func:`raise_all` raises them all."""
    try:
        return read()
    except ProblemFileErrors as exc:
        errors.extend(exc.errors)
    except ProblemFileError as exc:
        errors.append(exc)
    return None


def closest_name(name: str, known) -> str | None:
    """The known name closest to a misspelt ``name`` (difflib's, or the same name in another
    case), None when none is close."""
    import difflib

    match = difflib.get_close_matches(str(name), list(known), n=1, cutoff=0.6)
    match = match or [k for k in known if k.lower() == str(name).lower()]
    return match[0] if match else None


def closest(name: str, known) -> str:
    """ "; did you mean 'lengths'?" for the known name closest to a misspelt ``name``, else ""."""
    match = closest_name(name, known)
    return f"; did you mean {match!r}?" if match else ""


SCHEMA = {
    "domain": {"lengths": list, "K": int, "weights": str, "normalization": str},
    "density": {
        "type": str,
        "mean": list,
        "cov": list,
        "weights": list,
        "means": list,
        "covs": list,
        "file": str,
        "blur": float,
        "invert": bool,
    },
    "dynamics": {
        "model": str,
        "explored": list,
        "dim": int,
        "kind": str,
        "radius": float,
        "axle": float,
        "state_dim": int,
        "control_dim": int,
    },
    "noise": {"sigma": float, "reading": str},
    "cost": {"q": float, "qf": float, "R": list, "boundary": float},
    "horizon": {"T": float, "dt": float, "speed": float},
    "initial": {"x0": list},
    "solver": {
        "method": str,
        "max_iterations": int,
        "tolerance": float,
        "hessian": str,
        "expansion": str,
        "second_order": bool,
        "guess": list,
    },
    "limits": {"lower": list, "upper": list},
    "receding": {"replan_every": int, "max_iterations": int},
}
AGENT_KEYS = {
    "model": str,
    "x0": list,
    "dim": int,
    "kind": str,
    "radius": float,
    "axle": float,
    "state_dim": int,
    "control_dim": int,
    "explored": list,
}
REQUIRED = {
    "domain": ("lengths", "K"),
    "density": ("type",),
    "dynamics": ("model",),
    "horizon": ("T", "dt"),
    "initial": ("x0",),
}
DENSITY_KEYS = {"gaussian": ("mean", "cov"), "mixture": ("weights", "means", "covs"), "image": ("file",), "uniform": ()}
DENSITY_OPTIONAL = {"image": ("blur", "invert")}


def density_keys(kind: str) -> tuple:
    """Every key a [density] of ``kind`` takes (type first); a key of another type is refused, not
    ignored (the problem file and the editors' JSON schema both read this)."""
    return ("type", *DENSITY_KEYS[kind], *DENSITY_OPTIONAL.get(kind, ()))


# Keys of [dynamics] that the file itself reads; any other key of a user model's table is passed to
# its function as a keyword argument.
USER_MODEL_KEYS = ("model", "state_dim", "control_dim", "explored")


def err(key, msg) -> ProblemFileError:
    error = ProblemFileError(f"{key}: {msg}")
    error.key = str(key)
    return error


def is_user_model(model) -> bool:
    return isinstance(model, str) and ":" in model


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def numbers(key, value, ndim=None) -> np.ndarray:
    """A list (of lists) of numbers as a float array; booleans and strings are refused
    (numpy would read True as 1 and "5" as 5)."""

    def leaves(v):
        return [x for e in v for x in leaves(e)] if isinstance(v, list) else [v]

    if not isinstance(value, list) or not all(_is_number(v) for v in leaves(value)):
        raise err(key, f"must be a list of numbers (no strings or booleans), got {value!r:.80}")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise err(key, "must contain only numbers (and equal-length rows)") from None
    if ndim is not None and arr.ndim != ndim:
        raise err(key, f"expected {ndim} dimension(s), got shape {arr.shape}")
    return arr


def integers(key, value) -> tuple:
    """A list of integer indices (booleans refused)."""
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise err(key, f"must be a list of integer indices, got {value!r:.80}")
    return tuple(value)


def finite(key, value, low=None, allow_equal=False) -> float:
    """A finite float, optionally > low (>= low with allow_equal)."""
    v = float(value)
    if not math.isfinite(v):
        raise err(key, f"must be a finite number, got {value!r}")
    if low is not None and (v < low or (v == low and not allow_equal)):
        raise err(key, f"must be {'>=' if allow_equal else '>'} {low:g}, got {value!r}")
    return v


# where a parameter of a library constructor lives in the file
LIBRARY_KEY = {
    "explored": "dynamics.explored",
    "x0": "initial.x0",
    "control_bounds": "limits",
    "R": "cost.R",
    "q": "cost.q",
    "qf": "cost.qf",
    "boundary": "cost.boundary",
    "dt": "horizon.dt",
    "horizon": "horizon.T",
    "K": "domain.K",
    "density": "density",
    "drift": "dynamics.model",
    "diffusion": "dynamics.model",
    "sigma": "noise.sigma",
    "noise": "noise.reading",
    "noise_reading": "noise.reading",
}


def library(key_prefix: str, build):
    """Run a library constructor; re-raise its error as one line in the file's terms.

    A message ``name: text`` becomes ``<file key of name>: text`` when ``name`` is a known
    constructor parameter (``LIBRARY_KEY``), else ``key_prefix.name: text``. An
    :class:`~ergodic_sddp.problems.problem.OutsideDomainWarning` is warned again in the file's terms."""
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", OutsideDomainWarning)
            result = build()
        for w in caught:
            if issubclass(w.category, OutsideDomainWarning):
                name, _, rest = str(w.message).partition(": ")
                warnings.warn(f"{LIBRARY_KEY.get(name, name)}: {rest}", OutsideDomainWarning, stacklevel=2)
            else:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        return result
    except (ValueError, TypeError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        name, _, rest = msg.partition(": ")
        if rest and " " not in name:
            base = name.split("[")[0]
            if base in LIBRARY_KEY:
                raise err(LIBRARY_KEY[base], rest) from None
            raise err(f"{key_prefix}.{base}" if "." not in name else name, rest) from None
        raise err(key_prefix, msg) from None


def input_files(raw: dict, base) -> list:
    """The files a problem reads besides its own text: the density's image or array, and the
    source of each user model's module (found on the import path, never imported here).

    Results keyed by a problem (a sweep's points) hash these files' content too, so replacing a
    picture or editing a model module is a new problem. Only the module's own file is found (or
    every ``.py`` file of a package): modules it imports in turn are not followed."""
    import importlib.machinery
    import sys
    from pathlib import Path

    base = Path(base)
    files = []
    density = raw.get("density") if isinstance(raw, dict) else None
    if isinstance(density, dict) and isinstance(density.get("file"), str):
        files.append((base / density["file"]).expanduser())
    tables = [raw.get("dynamics")] + list(raw.get("agents") or []) if isinstance(raw, dict) else []
    for table in tables:
        model = table.get("model") if isinstance(table, dict) else None
        if not is_user_model(model):
            continue
        top = model.partition(":")[0].split(".")[0]
        spec = importlib.machinery.PathFinder.find_spec(top, [str(base.resolve())] + sys.path)
        if spec is None or not spec.origin or not spec.has_location:
            continue
        if spec.submodule_search_locations:
            files += sorted(p for loc in spec.submodule_search_locations for p in Path(loc).rglob("*.py"))
        else:
            files.append(Path(spec.origin))
    return files
