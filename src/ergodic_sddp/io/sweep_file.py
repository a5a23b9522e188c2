"""Sweep files: a base problem file plus axes over its keys (``ergodic-sddp sweep FILE``).

    base = "problem.toml"        # any problem file; the path is relative to the sweep file
    mode = "grid"                # every combination (default), or "list": point j takes value j of every axis
    [montecarlo]                 # optional defaults of the closed-loop Monte Carlo of every point
    rollouts = 200
    seed = 0
    [sweep]                      # axis name = list of values; the name is a problem-file key in dotted form
    "noise.sigma" = [0.0, 0.3, 0.6]
    "solver.method" = ["ddp", "sddp"]
    "initial.x0" = [[8.0, 8.0, 0.0, 1.57], [2.0, 2.0, 0.0, 0.0]]
    "montecarlo.seed" = [0, 1, 2]

An axis replaces one value of the base problem's TOML; a path component that is a number indexes an
array of tables (``"agents.1.x0"``). ``montecarlo.rollouts`` and ``montecarlo.seed`` are the two keys
that are not in a problem file. Unquoted dotted names (``noise.sigma = [...]``) are read the same way.

Validation is as strict as for problem files and every message is one line naming the key: unknown
top-level keys, an axis that is not a non-empty list, unequal lengths in list mode, a value that
appears twice, and any value the problem file would reject. The sweep file's own keys are checked
first (:func:`describe`); then every point's merged problem goes through the problem file's own
checks (``problem_description.describe``, which builds nothing), and the problems of the points where one
axis moves from the first point are built too (every value of every axis is built at least once),
for the rules that need the model (x0's length, R's shape). A point whose build fails only in
combination fails alone when the sweep runs.

Each point is keyed by :func:`point_key`: a hash of its whole problem (the merged TOML), its rollouts
and its seed, so a rerun finds the points it has already finished whatever the order of the file.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
import math
import tomllib
from pathlib import Path

from . import problem_description
from .problem_schema import ProblemFileError, closest, input_files
from ..core.checks import nesting_error, printable
from ..core.files import StoreError, regular_file
from ..core.resources import check_rollouts, check_seed, check_sweep_points

TOP_KEYS = ("base", "mode", "montecarlo", "sweep")
MODES = ("grid", "list")
MONTECARLO_KEYS = ("rollouts", "seed")
DEFAULT_ROLLOUTS = 200
DEFAULT_POINT_TIMEOUT = 3600.0  # seconds per point: generous (a paper-size solve takes minutes)


class SweepFileError(ValueError):
    """A sweep file is invalid; the message is one line naming the key."""

    def __init__(self, message: str):
        super().__init__(printable(message))  # a key or value holding a line break stays one line


class SweepFileErrors(SweepFileError):
    """Several broken rules of one point of a sweep: ``errors``, one SweepFileError (one line)
    each; the message is their lines."""

    def __init__(self, errors):
        self.errors = list(errors)
        ValueError.__init__(self, "\n".join(str(e) for e in self.errors))


@dataclasses.dataclass(frozen=True)
class Point:
    """One point of a sweep: its swept values, its full problem (TOML dictionary) and its Monte Carlo."""

    index: int
    values: dict  # axis name -> value, in the file's order
    raw: dict  # the merged problem-file dictionary
    rollouts: int
    seed: int
    inputs: str = ""  # hash of the content of the files the problem reads (input_digest)

    @property
    def key(self) -> str:
        return point_key(self.raw, self.rollouts, self.seed, self.inputs)


@dataclasses.dataclass(frozen=True)
class Sweep:
    path: Path | None
    base_path: Path
    base_raw: dict
    mode: str
    axes: dict  # axis name -> list of values, in the file's order
    points: list

    @property
    def base_dir(self) -> Path:
        return self.base_path.parent


def point_key(raw: dict, rollouts: int, seed: int, inputs: str = "") -> str:
    """A 16-hex-digit hash of the canonical JSON of the point's problem, rollouts and seed, and of
    ``inputs``, the hash of the files the problem reads (:func:`input_digest`; none: left out)."""
    data = {"problem": raw, "rollouts": rollouts, "seed": seed, **({"inputs": inputs} if inputs else {})}
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def input_digest(raw: dict, base_dir: Path, cache: dict | None = None) -> str:
    """A hash of the names and content of every file the problem reads (the density's picture
    or array, user model modules: :func:`problem_schema.input_files`); "" when it reads none.
    A file that cannot be read enters by name only (building the problem reports it)."""
    cache = {} if cache is None else cache
    h = hashlib.sha256()
    files = input_files(raw, base_dir)
    for path in files:
        if path not in cache:
            try:
                cache[path] = hashlib.sha256(regular_file(path).read_bytes()).hexdigest()
            except (OSError, ValueError):
                cache[path] = "unreadable"
        h.update(f"{path}\0{cache[path]}\0".encode())
    return h.hexdigest()[:16] if files else ""


def _err(key: str, msg: str) -> SweepFileError:
    return SweepFileError(f"{key}: {msg}")


def _axis(name: str) -> str:
    return f'sweep."{name}"'


def _flatten(table: dict, prefix: str = "") -> dict:
    """Unquoted dotted names (``noise.sigma = [...]``) arrive as nested tables: join them back."""
    out = {}
    for k, v in table.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, name + "."))
        else:
            out[name] = v
    return out


def set_key(raw: dict, name: str, value) -> None:
    """Set the problem-file key ``name`` (dotted; numbers index arrays of tables) to ``value`` in place."""
    parts = name.split(".")
    node = raw
    for depth, part in enumerate(parts[:-1]):
        where = ".".join(parts[: depth + 1])
        if isinstance(node, list):
            node = _list_item(node, part, where)
        else:
            child = node.setdefault(part, {})
            if not isinstance(child, (dict, list)):
                raise _err(_axis(name), f"{where} is a value in the base problem, not a table")
            node = child
    last = parts[-1]
    if isinstance(node, list):
        index = int(last) if last.isdigit() else None
        if index is None or index >= len(node):
            raise _err(_axis(name), f"{last!r} is not an index of the {len(node)} tables of {'.'.join(parts[:-1])}")
        node[index] = value
    else:
        node[last] = value


def _list_item(node: list, part: str, where: str):
    if not part.isdigit() or int(part) >= len(node):
        raise SweepFileError(f"{where}: not an index of the {len(node)} tables in the base problem")
    return node[int(part)]


def _check_montecarlo(key: str, value) -> int:
    if key.rstrip('"').endswith("seed"):  # the one range of every seed (also as a sweep axis)
        try:
            return check_seed(value, key)
        except (TypeError, ValueError) as exc:
            raise _err(key, str(exc).partition(": ")[2]) from None
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise _err(key, f"must be an integer >= 0, got {value!r:.60}")
    return value


def _read_toml(path: Path, what: str) -> dict:
    try:
        text = regular_file(path).read_text()
    except StoreError as exc:
        if not path.exists() and not path.is_symlink():
            raise _err(what, f"cannot read {path.name}: there is no file {path.resolve()}") from None
        raise _err(what, f"cannot read {path.name}: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise _err(what, f"cannot read {path} ({getattr(exc, 'strerror', None) or exc})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise _err(what, f"{path} is not valid TOML ({exc})") from None
    except RecursionError:  # Python's TOML reader recurses once per level of nesting
        raise _err(what, "lists nested too deeply to read (no key takes more than 3 levels)") from None
    deep = nesting_error(data)
    if deep:
        raise SweepFileError(deep)
    return data


def load(path, rollouts: int | None = None, build: bool = True) -> Sweep:
    """Read and validate a sweep file; ``rollouts`` (the CLI's --rollouts) overrides the file's;
    ``build``: as for :func:`parse`."""
    path = Path(path)
    return parse(_read_toml(path, str(path)), path.parent, path=path, rollouts=rollouts, build=build)


@dataclasses.dataclass(frozen=True)
class SweepDescription:
    """A sweep file's own keys, checked: the base problem's path (as written), the mode, the Monte
    Carlo defaults ({"rollouts", "seed"}, --rollouts applied) and the axes (name -> values)."""

    base: str
    mode: str
    montecarlo: dict
    axes: dict


def describe(data: dict, rollouts: int | None = None) -> SweepDescription:
    """Check a parsed sweep file's keys (the values an axis gives are checked per point, by the
    problem file's own ``problem_description.describe``)."""
    for key in data:
        if key not in TOP_KEYS:
            raise _err(key, f"unknown key{closest(key, TOP_KEYS)} (allowed: {', '.join(TOP_KEYS)})")
    if "base" not in data:
        raise _err("base", "missing (required: the problem file the axes change)")
    if not isinstance(data["base"], str):
        raise _err("base", f"expected a path (string), got {data['base']!r}")
    mode = data.get("mode", "grid")
    if mode not in MODES:
        raise _err("mode", f'must be "grid" or "list", got {mode!r}')
    defaults = _montecarlo_defaults(data.get("montecarlo", {}), rollouts)
    return SweepDescription(data["base"], mode, defaults, _axes(data.get("sweep"), mode))


def parse(data: dict, folder: Path, path: Path | None = None, rollouts: int | None = None, build: bool = True) -> Sweep:
    """The sweep of a parsed sweep file: its description, the base problem it reads and its points,
    each point checked (module docstring); ``build=False``: the points are described, not built
    (no JAX: ``ergodic-sddp check``)."""
    d = describe(data, rollouts)
    base_path = (Path(folder) / d.base).expanduser()
    base_raw = _read_toml(base_path, "base")
    sweep = Sweep(
        path, base_path, base_raw, d.mode, d.axes, _points(base_raw, d.axes, d.mode, d.montecarlo, base_path.parent)
    )
    # the setting the points' rollouts come from, in the user's terms: an axis, else --rollouts, else the file's
    source = (
        _axis("montecarlo.rollouts")
        if "montecarlo.rollouts" in d.axes
        else "--rollouts"
        if rollouts is not None
        else "montecarlo.rollouts"
    )
    _validate(sweep, source, build)
    return sweep


def _montecarlo_defaults(table, rollouts) -> dict:
    if not isinstance(table, dict):
        raise _err("montecarlo", "must be a table ([montecarlo])")
    for key in table:
        if key not in MONTECARLO_KEYS:
            raise _err(
                f"montecarlo.{key}",
                f"unknown key{closest(key, MONTECARLO_KEYS)} (allowed: {', '.join(MONTECARLO_KEYS)})",
            )
    out = {"rollouts": DEFAULT_ROLLOUTS, "seed": 0}
    out.update({k: _check_montecarlo(f"montecarlo.{k}", v) for k, v in table.items()})
    if rollouts is not None:
        out["rollouts"] = _check_montecarlo("--rollouts", rollouts)
    return out


def _axes(table, mode: str) -> dict:
    if table is None:
        raise _err("sweep", "missing (give at least one axis: [sweep] \"section.key\" = [values])")
    if not isinstance(table, dict):
        raise _err("sweep", "must be a table ([sweep])")
    axes = _flatten(table)
    if not axes:
        raise _err("sweep", "has no axis (give at least one: \"section.key\" = [values])")
    for name, values in axes.items():
        if not isinstance(values, list) or not values:
            raise _err(_axis(name), f"must be a non-empty list of values, got {str(values)[:60]}")
    _check_count(axes, mode)  # from the axes' lengths alone, before any value is looked at
    for name, values in axes.items():
        if mode == "grid":
            _refuse_repeats(name, values)
        if name.startswith("montecarlo."):
            if name[len("montecarlo.") :] not in MONTECARLO_KEYS:
                raise _err(_axis(name), f"unknown key (montecarlo allows: {', '.join(MONTECARLO_KEYS)})")
            for v in values:
                _check_montecarlo(_axis(name), v)
    return axes


def _check_count(axes: dict, mode: str) -> None:
    """Refuse a sweep of too many points (:func:`check_sweep_points`), counted from the lengths of
    the axes: a grid has their product, a list the common length (unequal lengths are refused)."""
    sizes = [len(v) for v in axes.values()]
    if mode == "list":
        first = next(iter(axes))
        for name, size in zip(axes, sizes):
            if size != sizes[0]:
                raise _err(
                    _axis(name),
                    f'has {size} values but "{first}" has {sizes[0]} '
                    f'(mode = "list" needs one value per point on every axis)',
                )
        check_sweep_points(sizes[0], f"{sizes[0]} values", mode="list")
    else:
        check_sweep_points(math.prod(sizes), " x ".join(map(str, sizes)) + " values")


def _refuse_repeats(name: str, values: list) -> None:
    """A grid axis lists each value once; one pass over the values (1 and 1.0 are the same value)."""
    seen = set()
    for v in values:
        same = (
            ("number", float(v))
            if isinstance(v, (int, float)) and not isinstance(v, bool)
            else ("other", json.dumps(v, sort_keys=True, default=str))
        )
        if same in seen:
            raise _err(_axis(name), f"the value {v!r} appears twice")
        seen.add(same)


def _points(base_raw: dict, axes: dict, mode: str, defaults: dict, base_dir: Path) -> list:
    names = list(axes)  # their number was checked from the axes' lengths (_check_count)
    combos = itertools.product(*axes.values()) if mode == "grid" else zip(*axes.values())
    points, files = [], {}
    for index, combo in enumerate(combos):
        raw = copy.deepcopy(base_raw)
        mc = dict(defaults)
        for name, value in zip(names, combo):
            if name.startswith("montecarlo."):
                mc[name.split(".", 1)[1]] = value
            else:
                set_key(raw, name, copy.deepcopy(value))
        points.append(
            Point(index, dict(zip(names, combo)), raw, mc["rollouts"], mc["seed"], input_digest(raw, base_dir, files))
        )
    return points


def _cross_indices(axes: dict, mode: str) -> list[int]:
    """Indices of the points that differ from point 0 in one axis only (all points in list mode)."""
    if mode == "list":
        return list(range(len(next(iter(axes.values())))))
    sizes = [len(v) for v in axes.values()]
    strides = [1] * len(sizes)
    for i in range(len(sizes) - 2, -1, -1):
        strides[i] = strides[i + 1] * sizes[i + 1]
    problem_axes = [i for i, name in enumerate(axes) if not name.startswith("montecarlo.")]
    return [0] + [j * strides[i] for i in problem_axes for j in range(1, sizes[i])]


def _validate(sweep: Sweep, rollouts_source: str = "montecarlo.rollouts", build: bool = True) -> None:
    keys = {}
    for p in sweep.points:
        if p.key in keys:
            raise _err("sweep", f"points {keys[p.key]} and {p.index} are the same problem ({_describe(p.values)})")
        keys[p.key] = p.index
    described, broken = set(), {}
    for p in sweep.points:  # every point through the problem file's checks (cheap: nothing is built)
        problem = point_key(p.raw, 0, 0)
        if problem not in described:
            for line in point_errors(p, sweep.base_dir):
                broken.setdefault(line, None)  # each broken rule once, in the points' order
            described.add(problem)
    if broken:
        lines = list(broken)
        shown = lines[:MAX_ERROR_LINES] + (
            [f"... and {len(lines) - MAX_ERROR_LINES} more broken rules of other points"]
            if len(lines) > MAX_ERROR_LINES
            else []
        )
        errors = [SweepFileError(line) for line in shown]
        raise errors[0] if len(errors) == 1 else SweepFileErrors(errors)
    if not build:
        return
    built = set()
    most = max(sweep.points, key=lambda p: p.rollouts)
    for i in _cross_indices(sweep.axes, sweep.mode):
        problem = point_key(sweep.points[i].raw, 0, 0)
        if problem not in built:  # points that differ only in montecarlo.* are one problem
            prob = check_point(sweep.points[i], sweep.base_dir).problem
            try:
                check_rollouts(most.rollouts, prob.horizon, prob.state_dim, prob.control_dim, option=rollouts_source)
            except ValueError as exc:
                raise SweepFileError(str(exc)) from None
            built.add(problem)


MAX_ERROR_LINES = 20  # a sweep's broken rules printed; the rest are counted


def point_errors(point: Point, base_dir: Path) -> list[str]:
    """Every broken rule of the point's problem that the file shows without building it (the
    problem file's checks and the build's size rules, ``problem_description.build_errors``), one
    line each naming the swept key it comes from."""
    sections, errors = problem_description.read_sections(copy.deepcopy(point.raw))
    errors += list(problem_description.build_errors(sections, base_dir))
    # a misspelt axis is wrong whatever its value: one line for the axis, not one per value
    misspelt = lambda e: getattr(e, "unknown_key", None) is not None and e.key in point.values
    return [f"{_axis(e.key)}: {e}" if misspelt(e) else _blame(str(e), point.values) for e in errors]


def describe_point(point: Point):
    """The checked description of the point's problem (a ``ProblemDescription``); a rejection
    names the swept key it comes from."""
    try:
        return problem_description.describe(copy.deepcopy(point.raw))
    except ProblemFileError as exc:
        raise _blamed(exc, point.values) from None


def check_point(point: Point, base_dir: Path):
    """Build the point's problem (a LoadedProblem) from its description; a rejection names the
    swept key it comes from."""
    from . import problem_file  # the build imports JAX: describing a point (`check`) does not

    description = describe_point(point)
    try:
        return problem_file.build(description, base_dir)
    except ProblemFileError as exc:
        raise _blamed(exc, point.values) from None


def _blamed(exc: ProblemFileError, values: dict) -> SweepFileError:
    """The problem file's refusal of a point, each of its broken rules (one line each) naming the
    swept key it comes from."""
    errors = [SweepFileError(_blame(str(e), values)) for e in getattr(exc, "errors", [exc])]
    return errors[0] if len(errors) == 1 else SweepFileErrors(errors)


def _blame(message: str, values: dict) -> str:
    key, _, rest = message.partition(": ")
    for name, value in values.items():
        if key == name or key.startswith(name + ".") or name.startswith(key + "."):
            return f"{_axis(name)} = {json.dumps(value)}: {message}"
    return f"{message} (at the point {_describe(values)})"


def _describe(values: dict) -> str:
    return ", ".join(f"{k} = {json.dumps(v)}" for k, v in values.items())
