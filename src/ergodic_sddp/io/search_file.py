"""Search files: a problem file with [sensor], [targets] and [search] sections (``ergodic-sddp search FILE``).

The robot, domain, costs, planning horizon, limits and solver settings are the problem file's
sections, checked by ``problem_description.describe``; a search has no [density] (the EID
replaces it). The three search sections are checked here, key by key, with the same one-line
messages, into a :class:`SearchDescription` before anything is built:

  [domain]   K may be left out: the search chooses it from the domain and the sensor's range
             (K = ceil(longest side / range), within 4..24; docs/search.md)
  [sensor]   type = "range_detector" (range, p_max, false_alarm) | "bearing_sensor" (range, std,
             p_max, outlier)
  [targets]  positions (list of [x, y]: the truth to simulate) or count (targets drawn from a
             uniform prior, per trial); decoy ([x, y]), confusion (probability), decoy_target (index);
             modes (list of [x, y]) and mode_std: every target's prior is equal Gaussians there
  [search]   replan_every (steps), budget (seconds), threshold, success_radius (domain units),
             grid, eid_grid (cells per side), eid ("fisher" | "entropy"), methods (list of
             "sddp", "ddp", "fixed", "lawnmower", "greedy"), seed, lane
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..core.checks import ParameterError
from ..core.resources import MAX_TARGETS, check_search_grid, check_seed, check_work, estimate
from ..problems import search_rules
from .problem_description import ProblemDescription, describe, read_toml, table_errors

if TYPE_CHECKING:  # the build's types; a search file is read and checked without JAX (`ergodic-sddp check`)
    from ..target_search import loop, sensors
    from .problem_file import LoadedProblem
from .problem_schema import ProblemFileError, ProblemFileErrors, collected, err, finite, library, numbers, raise_all

SEARCH_SCHEMA = {
    "sensor": {"type": str, "range": float, "p_max": float, "false_alarm": float, "std": float, "outlier": float},
    "targets": {
        "positions": list,
        "count": int,
        "decoy": list,
        "confusion": float,
        "decoy_target": int,
        "modes": list,
        "mode_std": float,
    },
    "search": {
        "replan_every": int,
        "budget": float,
        "threshold": float,
        "success_radius": float,
        "grid": list,
        "eid_grid": list,
        "eid": str,
        "methods": list,
        "seed": int,
        "lane": float,
    },
}
SENSOR_KEYS = {
    "range_detector": ("range", "p_max", "false_alarm"),
    "bearing_sensor": ("range", "std", "p_max", "outlier"),
}
SEARCH_SECTIONS = tuple(SEARCH_SCHEMA)


@dataclasses.dataclass(frozen=True)
class Targets:
    """[targets], checked: the truth (None: ``count`` targets drawn per trial), the decoy."""

    truth: np.ndarray | None
    count: int
    decoy: np.ndarray | None
    confusion: float
    decoy_target: int
    modes: np.ndarray | None = None  # the prior of every target: equal Gaussians at these modes
    mode_std: float = 1.0


@dataclasses.dataclass(frozen=True)
class SearchDescription:
    """A search file, checked: the planning problem's description (with a uniform stand-in
    density), the sensor's type and parameters, the targets and the [search] settings."""

    problem: ProblemDescription
    sensor: str
    sensor_parameters: dict
    targets: Targets
    settings: dict  # keyword arguments of loop.SearchSettings, solver ones included
    methods: tuple
    seed: int


@dataclasses.dataclass(frozen=True)
class LoadedSearch:
    """A parsed search file: the planning problem, the sensor, the truth (or None: drawn) and settings."""

    loaded: LoadedProblem
    sensor: sensors.Sensor
    truth: np.ndarray | None
    n_targets: int
    decoy: np.ndarray | None
    confusion: float
    decoy_target: int
    settings: loop.SearchSettings
    methods: tuple
    seed: int
    path: Path | None = None
    prior: list | None = None  # one density per target (None: uniform)
    raw: dict | None = None  # the file as parsed (an interrupted search's rerun compares it: apps.search_unfinished)

    @property
    def problem(self):
        return self.loaded.problem


def _search_table_errors(raw: dict):
    for section in SEARCH_SECTIONS:
        table = raw.get(section)
        if not isinstance(table, dict):
            yield err(
                section,
                "missing (a search file needs [sensor], [targets] and [search])"
                if table is None
                else "must be a table ([section])",
            )
        else:
            yield from table_errors(section, table, SEARCH_SCHEMA[section])


def _sensor(table: dict) -> tuple[str, dict]:
    kind = table.get("type")
    if not isinstance(kind, str) or kind not in SENSOR_KEYS:  # a list is not hashable: checked first
        raise err("sensor.type", f"must be one of {', '.join(SENSOR_KEYS)}, got {kind!r}")
    extra = [k for k in table if k != "type" and k not in SENSOR_KEYS[kind]]
    if extra:
        raise err(f"sensor.{extra[0]}", f"not a parameter of {kind} (allowed: {', '.join(SENSOR_KEYS[kind])})")
    given = {k: table[k] for k in SENSOR_KEYS[kind] if k in table}
    try:  # the constructor's own rules (target_search.sensors reads the same function)
        search_rules.sensor_parameters(kind, given)
    except (TypeError, ValueError) as exc:
        name, _, why = str(exc).partition(": ")
        raise err(f"sensor.{name}", why) from None
    return kind, given


def _default_K(lengths, kind: str, parameters: dict) -> int:
    """[domain] K when the search file leaves it out: ``eid.default_K`` from the sensor's range."""
    sensor_range: Any = parameters.get("range", search_rules.SENSOR_RANGES[kind])
    try:
        return search_rules.default_K(np.asarray(lengths, dtype=float), float(sensor_range))
    except (TypeError, ValueError):
        return 1  # lengths or range are wrong: their own checks name them


def _inside(key, pts, lengths):
    if np.any(pts < 0) or np.any(pts > lengths):
        raise err(key, f"every position must lie in the domain [0, {lengths.tolist()}]")


def _check_targets(key: str, count: int) -> None:
    if count > MAX_TARGETS:
        raise err(
            key, f"{count:,} targets, more than the {MAX_TARGETS} a search may have (the EID holds one map per target)"
        )


def _targets(table: dict, lengths) -> Targets:
    if ("positions" in table) == ("count" in table):
        raise err("targets", "give either positions (the truth) or count (drawn from a uniform prior)")
    truth = None
    if "positions" in table:
        truth = numbers("targets.positions", table["positions"], 2)
        if truth.shape[1] != lengths.size or truth.shape[0] < 1:
            raise err("targets.positions", f"expected a list of [{', '.join(['x', 'y'][: lengths.size])}] positions")
        count = truth.shape[0]
        _check_targets("targets.positions", count)
        _inside("targets.positions", truth, lengths)
    else:
        count = table["count"]
        if count < 1:
            raise err("targets.count", f"must be >= 1, got {count}")
        _check_targets("targets.count", count)
    decoy = None
    if "decoy" in table:
        decoy = numbers("targets.decoy", table["decoy"], 1)
        if decoy.size != lengths.size:
            raise err("targets.decoy", f"expected {lengths.size} coordinates, got {decoy.size}")
        _inside("targets.decoy", decoy, lengths)
    confusion = finite("targets.confusion", table.get("confusion", 0.5 if decoy is not None else 0.0), 0.0, True)
    if confusion > 1:
        raise err("targets.confusion", f"must be a probability in [0, 1], got {confusion}")
    which = table.get("decoy_target", 0)
    if not 0 <= which < count:
        raise err("targets.decoy_target", f"must be a target index in [0, {count - 1}], got {which}")
    return Targets(truth, count, decoy, confusion, which, *_modes(table, lengths))


def _modes(table: dict, lengths) -> tuple:
    """[targets] modes and mode_std: a prior with separated modes (equal isotropic Gaussians)."""
    if "modes" not in table:
        if "mode_std" in table:
            raise err("targets.mode_std", "given without modes (the prior's mode centres)")
        return None, 1.0
    modes = numbers("targets.modes", table["modes"], 2)
    if modes.shape[1] != lengths.size or modes.shape[0] < 1:
        raise err("targets.modes", f"expected a list of [{', '.join(['x', 'y'][: lengths.size])}] mode centres")
    _inside("targets.modes", modes, lengths)
    return modes, finite("targets.mode_std", table.get("mode_std", float(np.min(lengths)) / 10), 0.0)


def _settings(table: dict, problem: ProblemDescription) -> tuple:
    hor, dim = problem.horizon, problem.domain.lengths.size
    replan = table.get("replan_every", max(1, hor.steps // 4))
    if not 1 <= replan <= hor.steps:
        raise err("search.replan_every", f"must be in [1, {hor.steps}] (the planning horizon), got {replan}")
    budget_s = finite("search.budget", table.get("budget", 4 * (hor.steps * hor.dt)), 0.0)
    budget = round(min(budget_s / hor.dt, 1e18))  # a huge budget is refused below, not overflowed
    if budget < 1:
        raise err("search.budget", f"must be at least one step (dt = {hor.dt}), got {budget_s}")
    try:
        check_work(estimate(horizon=budget), {"steps": "search.budget"})
    except ParameterError as exc:
        raise err("search.budget", f"{budget_s:g} s at dt = {hor.dt:g} gives {exc.why}") from None
    for key in ("grid", "eid_grid"):
        if key in table:
            cells = table[key]
            if len(cells) != dim or not all(isinstance(c, int) and c >= 2 for c in cells):
                raise err(f"search.{key}", f"expected {dim} whole numbers >= 2 (cells per side)")
            check_search_grid(cells, f"search.{key}")
    methods = tuple(table.get("methods", search_rules.METHODS))
    bad = [m for m in methods if m not in search_rules.METHODS]
    if bad or not methods:
        raise err("search.methods", f"each must be one of {', '.join(search_rules.METHODS)}, got {bad or methods}")
    if table.get("eid", "fisher") not in ("fisher", "entropy"):
        raise err("search.eid", f"must be \"fisher\" or \"entropy\", got {table['eid']!r}")
    seed = library("search", lambda: check_seed(table.get("seed", 0), "search.seed"))
    kw = dict(
        replan_every=replan,
        budget=budget,
        threshold=table.get("threshold", 0.25),
        success_radius=table.get("success_radius"),
        grid=tuple(table.get("grid", (40, 40))),
        eid_grid=tuple(table.get("eid_grid", (20, 20))),
        eid=table.get("eid", "fisher"),
        max_iterations=problem.options.max_iterations,
        tolerance=problem.options.tolerance,
        lane=table.get("lane"),
    )
    try:  # SearchSettings' own rules, without its JAX
        search_rules.check_settings(kw["threshold"], kw["success_radius"], kw["lane"], kw["max_iterations"])
    except (TypeError, ValueError) as exc:
        name, _, why = str(exc).partition(": ")
        raise err(f"search.{name}", why) from None
    return kw, methods, seed


def describe_search(raw: dict) -> SearchDescription:
    """Check a parsed search file (module docstring) into its description; builds nothing. Every
    broken rule is raised at once (as ``problem_description.describe`` does)."""
    errors = list(_search_table_errors(raw))
    if "density" in raw:
        errors.append(err("density", "not used by a search (the EID of the beliefs replaces it); remove the section"))
    rest = {k: v for k, v in raw.items() if k not in SEARCH_SECTIONS and k != "density"}
    sensor = None
    if isinstance(raw.get("sensor"), dict):
        try:
            sensor = _sensor(raw["sensor"])
        except ProblemFileError as exc:
            errors.append(exc)
    if isinstance(rest.get("domain"), dict) and "K" not in rest["domain"] and "lengths" in rest["domain"]:
        # K left out: the default rule needs the sensor's range (a broken sensor is reported; K's stand-in is the
        # rule's floor, so that the rest is still checked)
        K = 4 if sensor is None else _default_K(rest["domain"]["lengths"], *sensor)
        rest["domain"] = {**rest["domain"], "K": K}
    try:
        problem = describe({**rest, "density": {"type": "uniform"}})
    except ProblemFileErrors as exc:
        raise_all(errors + exc.errors)
        raise
    except ProblemFileError as exc:
        raise_all(errors + [exc])
        raise
    if problem.domain.lengths.size != 2:
        errors.append(err("domain.lengths", "a search runs on a 2-D domain"))
        raise_all(errors)
    # the targets and the settings are checked beside a broken sensor: every error at once
    targets = collected(errors, lambda: _targets(raw["targets"], problem.domain.lengths))
    read = collected(errors, lambda: _settings(raw["search"], problem))
    raise_all(errors)
    assert sensor is not None and targets is not None and read is not None  # else an error was raised
    kind, parameters = sensor
    settings, methods, seed = read
    work = search_rules.search_work(
        settings["grid"], settings["eid_grid"], settings["budget"], settings["replan_every"], targets.count
    )
    library("search", lambda: check_work(work, {"search": "search.grid", "beliefs": "search.grid"}))
    return SearchDescription(problem, kind, parameters, targets, settings, methods, seed)


def build_search(d: SearchDescription, base: Path = Path(".")) -> LoadedSearch:
    """The planning problem, sensor and settings of a checked search description."""
    import jax.numpy as jnp

    from ..problems.densities import GaussianMixture
    from ..target_search import loop, sensors
    from .problem_file import build

    loaded = build(d.problem, base)
    sensor = library("sensor", lambda: sensors.SENSORS[d.sensor](**d.sensor_parameters))
    settings = library("search", lambda: loop.SearchSettings(**d.settings))
    t = d.targets
    prior = None
    if t.modes is not None:
        n, dim = t.modes.shape
        covs = np.repeat((t.mode_std**2 * np.eye(dim))[None], n, axis=0)
        weights, means = jnp.full(n, 1.0 / n), jnp.asarray(t.modes)
        prior = [library("targets", lambda: GaussianMixture(weights, means, jnp.asarray(covs)))] * t.count
    return LoadedSearch(
        loaded, sensor, t.truth, t.count, t.decoy, t.confusion, t.decoy_target, settings, d.methods, d.seed, prior=prior
    )


def parse_search(raw: dict, base: Path = Path(".")) -> LoadedSearch:
    """Build a search from a parsed TOML dictionary: :func:`describe_search`, then :func:`build_search`."""
    return dataclasses.replace(build_search(describe_search(raw), base), raw=copy.deepcopy(raw))


def load_search(path) -> LoadedSearch:
    """A search file, as ``ergodic-sddp search`` reads it: :func:`parse_search` of its TOML.

    Args:
        path: the search file (TOML); relative paths in it start from its folder.

    Returns:
        A :class:`LoadedSearch`: the planning problem (``.problem``), the sensor, the targets and
        the settings ``es.search`` takes.

    Raises:
        ProblemFileError: (a ValueError) every broken key of the file at once, one line each.
    """
    path = Path(path)
    out = parse_search(read_toml(path), path.parent)
    return dataclasses.replace(out, loaded=dataclasses.replace(out.loaded, path=path), path=path)
