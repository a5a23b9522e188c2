"""A problem file read once into a typed, validated description; the build starts from it.

:func:`describe` takes a parsed TOML table and checks every section and key: the keys and
their types (``problem_schema.SCHEMA``), then the rules the file itself sets (choices, ranges,
required keys, whole steps of the horizon, which parameters a built-in model takes). It returns
a :class:`ProblemDescription` of frozen dataclasses and builds nothing: no model is imported,
no picture read. Two kinds of rule are left to the build (``problem_file.build``), which reports
them in the same one-line ``section.key: why`` form: the rules a library constructor owns (K >= 1,
the boundary weight), so that each rule is written once, and the checks that need the model (the
length of x0, the shape of R, the size of the limits). :func:`build_errors` runs those of them that
a built-in model's sizes, numpy and the file system show before the build (a covariance, a mixture's
arrays, the sizes, a picture that cannot be read), so that ``check`` and a sweep report them with
the file's other errors.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
import tomllib
from pathlib import Path

import numpy as np

from ..core import checks
from ..core.checks import ParameterError, nesting_error
from ..core.files import StoreError, regular_file
from ..core.resources import check_iterations, check_work, estimate
from ..problems.model_shapes import MODEL_SHAPES
from ..solver.options import EXPANSIONS, HESSIAN_OF_EXPANSION, HESSIANS, METHODS, SolverOptions
from .images import unreadable
from .problem_schema import (
    AGENT_KEYS,
    DENSITY_KEYS,
    REQUIRED,
    SCHEMA,
    USER_MODEL_KEYS,
    ProblemFileError,
    closest,
    closest_name,
    collected,
    density_keys,
    err,
    finite,
    integers,
    is_user_model,
    library,
    numbers,
    raise_all,
)

READINGS = ("brownian", "per-step")
DEFAULTS = {
    "weights": "sobolev",
    "normalization": "orthonormal",
    "sigma": 0.0,
    "reading": "brownian",
    "boundary": 100.0,
    "receding_iterations": 30,
}


@dataclasses.dataclass(frozen=True)
class Domain:
    lengths: np.ndarray
    K: int
    weights: str = DEFAULTS["weights"]
    normalization: str = DEFAULTS["normalization"]


@dataclasses.dataclass(frozen=True)
class Density:
    """[density]: ``type`` and the arrays (or the picture) that type needs; None where not given."""

    type: str
    mean: np.ndarray | None = None
    cov: np.ndarray | None = None
    weights: np.ndarray | None = None
    means: np.ndarray | None = None
    covs: np.ndarray | None = None
    file: str | None = None
    blur: float = 0.0
    invert: bool = False


@dataclasses.dataclass(frozen=True)
class Model:
    """[dynamics] or one [[agents]] table; ``key`` is where it is in the file, for messages.

    ``params``: a built-in model's parameters, or every key of a user model's table besides
    model, state_dim, control_dim, explored (and x0), passed to its function as keywords."""

    key: str
    model: str
    params: dict
    state_dim: int | None = None
    control_dim: int | None = None
    explored: tuple | None = None
    x0: np.ndarray | None = None

    @property
    def is_user_model(self) -> bool:
        return is_user_model(self.model)


@dataclasses.dataclass(frozen=True)
class Noise:
    """[noise]; ``given``: the keys the file sets (a user model must take what the file sets)."""

    sigma: float = DEFAULTS["sigma"]
    reading: str = DEFAULTS["reading"]
    given: tuple = ()


@dataclasses.dataclass(frozen=True)
class Cost:
    """[cost]; q or qf None: the balanced weight (``metric.balanced_weights``); R None: 0.1 per input."""

    q: float | None = None
    qf: float | None = None
    R: np.ndarray | None = None
    boundary: float = DEFAULTS["boundary"]


@dataclasses.dataclass(frozen=True)
class Horizon:
    T: float
    dt: float
    steps: int
    speed: float | None = None  # the robot's typical speed (domain units per second; None: not given)


@dataclasses.dataclass(frozen=True)
class Receding:
    replan_every: int | None = None
    max_iterations: int = DEFAULTS["receding_iterations"]


@dataclasses.dataclass(frozen=True)
class ProblemDescription:
    """Everything a problem file says, checked. ``models``: the one [dynamics] table, or the
    [[agents]] (``team`` True); ``x0`` is [initial] x0 (None with agents: each has its own)."""

    domain: Domain
    density: Density
    models: tuple
    team: bool
    x0: np.ndarray | None
    noise: Noise
    cost: Cost
    horizon: Horizon
    limits: tuple | None  # (lower, upper) arrays
    method: str
    options: SolverOptions  # max_iterations, tolerance, hessian
    guess: np.ndarray | None  # one constant input; None: 0.05 per input
    receding: Receding | None


def _type_error(key, v, want):
    """The error of value ``v`` at ``key`` that should have type ``want``; None when it has it."""
    if want is float:
        ok = isinstance(v, (int, float)) and not isinstance(v, bool)
    else:
        ok = isinstance(v, want) and not (want is int and isinstance(v, bool))
    return None if ok else err(key, f"expected {want.__name__}, got {type(v).__name__} ({v!r})")


def table_errors(key: str, table: dict, schema: dict, user_model: bool = False):
    """The errors of ``table`` (at ``key`` in the file): keys not in ``schema`` (with the closest
    known key) and values of the wrong type; with ``user_model``, other keys pass (a user model's
    own parameters, checked against its signature)."""
    for name, v in table.items():
        if name in schema:
            if (error := _type_error(f"{key}.{name}", v, schema[name])) is not None:
                yield error
        elif not user_model:
            error = err(f"{key}.{name}", f"unknown key{closest(name, schema)} (allowed: {', '.join(schema)})")
            error.meant = closest_name(name, schema)
            error.unknown_key = name
            yield error


def _agents_errors(raw: dict):
    agents = raw["agents"]
    if not isinstance(agents, list) or not agents or not all(isinstance(a, dict) for a in agents):
        yield err("agents", "must be an array of tables ([[agents]]), one per agent")
        return
    for section in ("dynamics", "initial"):
        if section in raw:
            yield err(section, "not allowed together with [[agents]] (give model and x0 per agent)")
    for j, agent in enumerate(agents):
        yield from table_errors(f"agents[{j}]", agent, AGENT_KEYS, is_user_model(agent.get("model")))
        for key in ("model", "x0"):
            if key not in agent:
                yield err(f"agents[{j}].{key}", "missing (required)")


def type_errors(raw: dict) -> list:
    """The errors of sections, keys and value types, and of required keys not given; every one
    (a required key is not reported missing where a misspelt key was taken for it)."""
    errors = list(_type_errors(raw))
    meant = {e.key.rpartition(".")[0] + "." + e.meant for e in errors if getattr(e, "meant", None)}
    return [e for e in errors if not (str(e).endswith("missing (required)") and e.key in meant)]


def _type_errors(raw: dict):
    team = "agents" in raw
    if team:
        yield from _agents_errors(raw)
    for section, value in raw.items():
        if section == "agents":
            continue
        if section not in SCHEMA:
            yield err(section, f"unknown section{closest(section, SCHEMA)} (allowed: {', '.join(SCHEMA)})")
        elif not isinstance(value, dict):
            yield err(section, "must be a table ([section])")
        else:
            yield from table_errors(
                section, value, SCHEMA[section], section == "dynamics" and is_user_model(value.get("model"))
            )
    for section, keys in REQUIRED.items():
        if team and section in ("dynamics", "initial"):
            continue
        for key in keys:
            if isinstance(raw.get(section, {}), dict) and key not in raw.get(section, {}):
                yield err(f"{section}.{key}", "missing (required)")


def check_types(raw: dict) -> None:
    """Sections, keys and value types; required keys present (every error, :func:`raise_all`)."""
    raise_all(list(type_errors(raw)))


def _domain(d: dict) -> Domain:
    lengths = numbers("domain.lengths", d["lengths"], 1)
    if not math.isfinite(math.prod(lengths.tolist())):  # the area enters every coefficient
        raise err("domain.lengths", f"the domain's size overflows (the product of {lengths.tolist()} is not finite)")
    if lengths.size < 1 or np.any(lengths <= 0):  # the build's rules, here so that `check` sees them
        raise err("domain.lengths", "need at least one side length, each > 0")
    if d["K"] < 1:
        raise err("domain.K", f"must be an integer >= 1, got {d['K']}")
    return Domain(
        lengths, d["K"], d.get("weights", DEFAULTS["weights"]), d.get("normalization", DEFAULTS["normalization"])
    )


def _horizon(hor: dict) -> Horizon:
    T = finite("horizon.T", hor["T"], 0.0)
    dt = finite("horizon.dt", hor["dt"])
    if dt <= 0 or dt > T:
        raise err("horizon.dt", f"must be in (0, T = {T}], got {dt}")
    steps = T / dt
    if not math.isfinite(steps):
        raise err("horizon.dt", f"T / dt is not a finite number of steps (T = {T}, dt = {dt})")
    if abs(steps - round(steps)) > 1e-9:
        raise err("horizon.dt", f"must divide T = {T} into whole steps, got {dt}")
    try:  # T = 30000 with dt = 0.05 (milliseconds meant as seconds) would run for hours
        check_work(estimate(horizon=round(steps)), {"steps": "horizon"})
    except ParameterError as exc:
        raise err("horizon.T", f"T / dt = {T:g} / {dt:g} gives {exc.why}") from None
    speed = None if "speed" not in hor else finite("horizon.speed", hor["speed"], 0.0)
    return Horizon(T, dt, int(round(steps)), speed)


DENSITY_ARRAYS = {"mean": 1, "cov": 2, "weights": 1, "means": 2, "covs": 3}  # key -> dimensions


def _density(d: dict) -> Density:
    kind = d["type"]
    if kind not in DENSITY_KEYS:
        raise err("density.type", f"must be one of {', '.join(DENSITY_KEYS)}, got {kind!r}")
    for key in DENSITY_KEYS[kind]:
        if key not in d:
            raise err(f"density.{key}", f"missing (required for type = \"{kind}\")")
    # A key of another type would be ignored: the map solved would not be the one the file (or a
    # sweep's axis over that key) names.
    takes = density_keys(kind)
    for key in d:
        if key not in takes:
            raise err(
                f"density.{key}",
                f"not used by type = \"{kind}\" (it takes {', '.join(takes[1:]) or 'no other key'}); "
                "remove it or change density.type",
            )
    arrays = {
        key: numbers(f"density.{key}", d[key], DENSITY_ARRAYS[key])
        for key in DENSITY_KEYS[kind]
        if key in DENSITY_ARRAYS
    }
    if kind != "image":
        return Density(kind, **arrays)
    return Density(
        kind,
        file=d["file"],
        blur=finite("density.blur", d.get("blur", 0.0), 0.0, allow_equal=True),
        invert=bool(d.get("invert", False)),
    )


def _noise(noise: dict) -> Noise:
    sigma = finite("noise.sigma", noise.get("sigma", DEFAULTS["sigma"]), 0.0, allow_equal=True)
    reading = noise.get("reading", DEFAULTS["reading"])
    if reading not in READINGS:
        raise err("noise.reading", f"must be \"brownian\" or \"per-step\", got {reading!r}")
    return Noise(sigma, reading, tuple(noise))


def _model(table: dict, key: str) -> Model:
    """A [dynamics] or [[agents]] table: the model's name and the parameters it takes."""
    model = table["model"]
    user = is_user_model(model)
    if not user and model not in MODEL_SHAPES:
        raise err(f"{key}.model", f"must be one of {', '.join(MODEL_SHAPES)} or \"module:function\", got {model!r}")
    params = {k: v for k, v in table.items() if k not in USER_MODEL_KEYS and k != "x0"}
    if not user:
        accepted = MODEL_SHAPES[model][0]
        for k in params:
            if k not in accepted:
                raise err(
                    f"{key}.{k}", f"not a parameter of model \"{model}\" (it takes: {', '.join(accepted) or 'none'})"
                )
    explored = integers(f"{key}.explored", table["explored"]) if "explored" in table else None
    x0 = numbers(f"{key}.x0", table["x0"], 1) if "x0" in table else None
    return Model(key, model, params, table.get("state_dim"), table.get("control_dim"), explored, x0)


def _cost(cost: dict) -> Cost:
    R = numbers("cost.R", cost["R"]) if "R" in cost else None
    return Cost(cost.get("q"), cost.get("qf"), R, cost.get("boundary", DEFAULTS["boundary"]))


def _limits(lim: dict | None):
    if lim is None:
        return None
    for key in ("lower", "upper"):
        if key not in lim:
            raise err(f"limits.{key}", "missing (give both lower and upper)")
    return numbers("limits.lower", lim["lower"], 1), numbers("limits.upper", lim["upper"], 1)


def _hessian(s: dict) -> str:
    """``solver.hessian``; ``solver.expansion`` and ``solver.second_order`` (a bool) are its older spellings."""
    given = [key for key in ("hessian", "expansion", "second_order") if key in s]
    if len(given) > 1:
        raise err(
            f"solver.{given[1]}",
            f"give one of solver.hessian, solver.expansion (older), "
            f"solver.second_order (older), not {' and '.join(given)}",
        )
    if "second_order" in s:
        return "exact" if s["second_order"] else "gauss-newton"
    if "expansion" in s:
        if s["expansion"] not in EXPANSIONS:
            raise err("solver.expansion", f"must be \"second-order\" or \"first-order\", got {s['expansion']!r}")
        return HESSIAN_OF_EXPANSION[s["expansion"]]
    hessian = s.get("hessian", "exact")
    if hessian not in HESSIANS:
        raise err("solver.hessian", f"must be \"exact\" or \"gauss-newton\", got {hessian!r}")
    return hessian


def _solver(s: dict) -> tuple[str, SolverOptions, np.ndarray | None]:
    """[solver]: every broken key at once (``raise_all``)."""
    errors: list = []
    rule = partial(collected, errors)
    method = s.get("method", "sddp")
    if method not in METHODS:
        errors.append(err("solver.method", f"must be \"sddp\" or \"ddp\", got {method!r}"))
    iterations = s.get("max_iterations", SolverOptions.max_iterations)
    if iterations < 1:  # one message for 0 and -5 (a file's solve needs an iteration)
        errors.append(err("solver.max_iterations", f"must be >= 1, got {iterations}"))
    else:
        rule(lambda: library("solver", lambda: check_iterations(iterations)))
    tolerance = s.get("tolerance", SolverOptions.tolerance)
    if not 0 < tolerance < 1:
        errors.append(err("solver.tolerance", f"must be in (0, 1), got {tolerance}"))
    hessian = rule(lambda: _hessian(s))
    guess = rule(lambda: numbers("solver.guess", s["guess"]) if s.get("guess") else None)
    raise_all(errors)
    options = library(
        "solver", lambda: SolverOptions(max_iterations=iterations, tolerance=float(tolerance), hessian=hessian)
    )
    return method, options, guess


def _receding(rec: dict | None, steps: int) -> Receding | None:
    if rec is None:
        return None
    if "replan_every" in rec and not 1 <= rec["replan_every"] < steps:
        raise err("receding.replan_every", f"must be in [1, {steps - 1}], got {rec['replan_every']}")
    iterations = library(
        "receding", lambda: check_iterations(rec.get("max_iterations", DEFAULTS["receding_iterations"]))
    )
    return Receding(rec.get("replan_every"), iterations)


def control_weight(cost: Cost, n_control: int) -> np.ndarray:
    """The (n_control, n_control) input weight R of [cost] (default 0.1 per input), in the robot's terms
    when its size is wrong (the build and `check` share this rule)."""
    given = np.full(n_control, 0.1) if cost.R is None else cost.R
    R = np.diag(given) if given.ndim == 1 else given
    if R.shape != (n_control, n_control):
        got = (
            f"{given.size} numbers"
            if given.ndim == 1
            else f"a {' x '.join(str(n) for n in given.shape)} {'matrix' if given.ndim == 2 else 'array'}"
        )
        example = ", ".join(["0.1"] * n_control)
        raise err(
            "cost.R",
            f"this robot has {n_control} inputs, so R takes {n_control} numbers (one weight per "
            f"input, e.g. R = [{example}]) or a {n_control} x {n_control} matrix; got {got}",
        )
    return R


def read_toml(path: Path) -> dict:
    """The parsed TOML of a problem or search file; what cannot be read is one line naming the path."""
    try:
        text = regular_file(path).read_text()  # a FIFO would block forever
    except StoreError as exc:
        raise ProblemFileError(str(exc)) from None
    except OSError as exc:
        raise ProblemFileError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ProblemFileError(f"{path}: not a text file (TOML expected)") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProblemFileError(f"{path}: not valid TOML ({exc})") from None
    except RecursionError:  # Python's TOML reader recurses once per level of nesting
        raise ProblemFileError(f"{path}: lists nested too deeply to read (no key takes more than 3 levels)") from None
    deep = nesting_error(data)
    if deep:
        raise ProblemFileError(deep)
    return data


def _section(error: ProblemFileError) -> str:
    """The section an error is in: "domain" of "domain.K", "agents" of "agents[1].x0"."""
    return (error.key or "").split(".")[0].split("[")[0]


@dataclasses.dataclass(frozen=True)
class Sections:
    """What :func:`read_sections` could read of a file: each section's reading, None where it is
    broken (or, for ``limits`` and ``receding``, not given)."""

    domain: Domain | None
    horizon: Horizon | None
    density: Density | None
    noise: Noise | None
    team: bool
    models: tuple | None
    x0: np.ndarray | None
    cost: Cost | None
    limits: tuple | None
    receding: Receding | None
    solver: tuple | None  # (method, SolverOptions, guess)

    def description(self) -> ProblemDescription:
        """The whole description (only when every section was read: :func:`describe` raised otherwise)."""
        if self.solver is None:
            raise ValueError("Sections.description: a section was not read")
        method, options, guess = self.solver
        return ProblemDescription(
            self.domain, self.density, self.models, self.team, self.x0, self.noise, self.cost,
            self.horizon, self.limits, method, options, guess, self.receding,
        )  # fmt: skip


def _readable(raw: dict, errors: list) -> tuple[dict, set]:
    """(tables, skipped): the sections to read, and those not to. A section with errors is skipped
    (its rules would only repeat them), unless its only errors are unknown keys: it is read without
    them (an R of the wrong size beside a misspelt key is still reported), except where one was
    probably meant as a required key (the reading would only say that key is missing)."""
    tables = dict(raw)
    skipped = set()
    for section in {_section(e) for e in errors}:
        mine = [e for e in errors if _section(e) == section]
        unknown = [e for e in mine if getattr(e, "unknown_key", None) is not None and e.key.count(".") == 1]
        meant_required = any(e.meant in REQUIRED.get(section, ()) for e in unknown)
        if len(unknown) < len(mine) or meant_required or not isinstance(raw.get(section), dict):
            skipped.add(section)
        else:
            dropped = {e.unknown_key for e in unknown}
            tables[section] = {k: v for k, v in raw[section].items() if k not in dropped}
    return tables, skipped


def read_sections(raw: dict) -> tuple[Sections, list]:
    """Every section of a parsed problem file that can be read, and every broken rule found
    (``ProblemFileError`` each); :func:`describe` raises them."""
    errors = list(type_errors(raw))
    tables, skipped = _readable(raw, errors)

    def checked(section, read):
        if section in skipped:
            return None
        return collected(errors, lambda: read(tables.get(section)))

    domain = checked("domain", _domain)
    horizon = checked("horizon", _horizon)
    density = checked("density", _density)
    noise = checked("noise", lambda table: _noise(table or {}))
    team = "agents" in raw
    if team:
        models = checked("agents", lambda agents: tuple(_model(a, f"agents[{j}]") for j, a in enumerate(agents)))
        x0 = None
    else:
        models = checked("dynamics", lambda table: (_model(table, "dynamics"),))
        x0 = checked("initial", lambda table: numbers("initial.x0", table["x0"], 1))
    cost = checked("cost", lambda table: _cost(table or {}))
    limits = checked("limits", _limits)
    receding = checked("receding", lambda table: _receding(table, horizon.steps)) if horizon else None
    solver = checked("solver", lambda table: _solver(table or {}))
    parts = Sections(domain, horizon, density, noise, team, models, x0, cost, limits, receding, solver)
    return parts, errors


def build_errors(d: Sections, base: Path):
    """The errors the build would raise that a built-in model's table (sizes), numpy and the file
    system show already: x0's length, R's shape, the limits' and the guess's lengths, a covariance
    that is not positive definite, a map file that cannot be read. ``d``: the sections that could
    be read (``problem_description.Sections``; None where broken), so that these errors come
    together with the others of the file."""
    if d.density is not None:
        image = d.density.file if d.density.type == "image" else None
        if image is not None and (problem := unreadable((base / image).expanduser())) is not None:
            yield err("density.file", problem)
        yield from _density_rule_errors(d.density)
    if d.models is None or d.team or d.models[0].is_user_model:
        return
    model = d.models[0]
    _, n_state, n_control, _ = MODEL_SHAPES[model.model]
    n_state, n_control = n_state(model.params), n_control(model.params)
    if d.x0 is not None and d.x0.size != n_state:
        yield err("initial.x0", f"expected {n_state} numbers (the state of {model.model}), got {d.x0.size}")
    if d.cost is not None:
        try:
            control_weight(d.cost, n_control)
        except ProblemFileError as exc:
            yield exc
    if d.limits is not None and (d.limits[0].size != n_control or d.limits[1].size != n_control):
        yield err("limits", f"lower and upper need {n_control} entries (one per input)")
    guess = None if d.solver is None else d.solver[2]
    if guess is not None and guess.size != n_control:
        yield err("solver.guess", f"expected {n_control} numbers (one per input), got {guess.size}")


def _density_rule_errors(density):
    """The solve's own rules of a Gaussian (density.cov symmetric positive definite) or a mixture
    (weights, means and covariances: core.checks.mixture_arrays), in numpy."""
    try:
        if density.type == "gaussian" and density.cov is not None:
            checks.spd_matrix(density.cov, "cov")
        elif density.type == "mixture" and all(v is not None for v in (density.weights, density.means, density.covs)):
            checks.mixture_arrays(density.weights, density.means, density.covs)
    except (TypeError, ValueError) as exc:
        name, _, why = str(exc).partition(": ")
        yield err(f"density.{name}", why)


def describe(raw: dict) -> ProblemDescription:
    """The checked description of a parsed problem file (``problem_schema.FILE_HELP``).

    Raises every broken rule at once (``problem_schema.raise_all``): a ``ProblemFileError`` of one
    line naming the key, or a ``ProblemFileErrors`` of one such line each. A section whose keys or
    types are wrong is not checked further (its rules would only repeat the error), except that
    a misspelt key does not hide the rules of its section's other keys."""
    parts, errors = read_sections(raw)
    raise_all(errors)
    return parts.description()
