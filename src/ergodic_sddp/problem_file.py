"""Problem files: a TOML description of one ergodic problem (``ergodic-sddp solve FILE``).

Sections and keys (every key is checked; an unknown key, a wrong type, a missing field or an
out-of-range value is reported as one line ``section.key: what is wrong``):

    [domain]   lengths (list), K (int >= 1), weights ("sobolev" | "paper"),
               normalization ("orthonormal" | "area", the Fourier normaliser h_k; docs/decisions.md)
    [density]  type = "gaussian" (mean, cov) | "mixture" (weights, means, covs)
               | "image" (file: PNG or .npy, blur: std in domain units, invert: bool) | "uniform"
    [dynamics] model = "unicycle" | "single_integrator" | "double_integrator" | "diff_drive"
               | "package.module:function" (returns a StochasticSystem; then also
               state_dim, control_dim), explored (indices), dim / kind / radius / axle (model parameters)
    [noise]    sigma (>= 0), reading ("brownian" | "per-step")
    [cost]     q, qf (>= 0), R (list: diagonal, or matrix), boundary (>= 0)
    [horizon]  T (> 0), dt (> 0, divides T)
    [initial]  x0 (list, the sensor state)
    [solver]   method ("sddp" | "ddp"), max_iterations, tolerance, second_order, guess (list: a constant input)
    [limits]   lower, upper (lists: box bounds on the input, handled inside the solver)
    [[agents]] several agents covering the density together, instead of [dynamics] and [initial]:
               one table each with model, x0 and the model's parameters (built-in models only)
    [receding] replan_every (control steps), max_iterations: with --rollouts, also run a
               receding-horizon Monte Carlo and compare it with the fixed-gains policy

Paths in the file (the image) are relative to the file's folder.
"""
from __future__ import annotations

import dataclasses
import importlib
import tomllib
from pathlib import Path

import numpy as np

from .basis import FourierBasis
from .densities import Gaussian, GaussianMixture, GridDensity, Uniform
from .dynamics import StochasticSystem
from .models import MODELS
from .problem import ErgodicProblem


class ProblemFileError(ValueError):
    """A problem file is invalid; the message is one line naming the key."""


SCHEMA = {
    "domain": {"lengths": list, "K": int, "weights": str, "normalization": str},
    "density": {"type": str, "mean": list, "cov": list, "weights": list, "means": list, "covs": list,
                "file": str, "blur": float, "invert": bool},
    "dynamics": {"model": str, "explored": list, "dim": int, "kind": str, "radius": float, "axle": float,
                 "state_dim": int, "control_dim": int},
    "noise": {"sigma": float, "reading": str},
    "cost": {"q": float, "qf": float, "R": list, "boundary": float},
    "horizon": {"T": float, "dt": float},
    "initial": {"x0": list},
    "solver": {"method": str, "max_iterations": int, "tolerance": float, "second_order": bool, "guess": list},
    "limits": {"lower": list, "upper": list},
    "receding": {"replan_every": int, "max_iterations": int},
}
AGENT_KEYS = {"model": str, "x0": list, "dim": int, "kind": str, "radius": float, "axle": float}
REQUIRED = {"domain": ("lengths", "K"), "density": ("type",), "dynamics": ("model",), "horizon": ("T", "dt"),
            "initial": ("x0",)}
DENSITY_KEYS = {"gaussian": ("mean", "cov"), "mixture": ("weights", "means", "covs"), "image": ("file",),
                "uniform": ()}


@dataclasses.dataclass(frozen=True)
class SolverSettings:
    method: str = "sddp"
    max_iterations: int = 500
    tolerance: float = 1e-6
    second_order: bool = True
    guess: tuple = ()


@dataclasses.dataclass(frozen=True)
class LoadedProblem:
    problem: ErgodicProblem
    solver: SolverSettings
    raw: dict
    path: Path | None

    @property
    def receding(self) -> dict | None:
        return self.raw.get("receding")

    def initial_guess(self) -> np.ndarray:
        p = self.problem.control_dim
        guess = np.asarray(self.solver.guess, dtype=float) if self.solver.guess else np.full(p, 0.05)
        if guess.shape != (p,):
            raise ProblemFileError(f"solver.guess: expected {p} numbers (one per input), got {guess.size}")
        return np.tile(guess, (self.problem.horizon, 1))


def _err(key, msg):
    return ProblemFileError(f"{key}: {msg}")


def _check_types(raw: dict) -> None:
    if "agents" in raw:
        agents = raw["agents"]
        if not isinstance(agents, list) or not agents or not all(isinstance(a, dict) for a in agents):
            raise _err("agents", "must be an array of tables ([[agents]]), one per agent")
        for section in ("dynamics", "initial"):
            if section in raw:
                raise _err(section, "not allowed together with [[agents]] (give model and x0 per agent)")
        for j, agent in enumerate(agents):
            for key, v in agent.items():
                if key not in AGENT_KEYS:
                    raise _err(f"agents[{j}].{key}", f"unknown key (allowed: {', '.join(AGENT_KEYS)})")
            for key in ("model", "x0"):
                if key not in agent:
                    raise _err(f"agents[{j}].{key}", "missing (required)")
        raw = {k: v for k, v in raw.items() if k != "agents"}
        raw = {**raw, "dynamics": {"model": "team"}, "initial": {"x0": []}}
    for section, value in raw.items():
        if section not in SCHEMA:
            raise _err(section, f"unknown section (allowed: {', '.join(SCHEMA)})")
        if not isinstance(value, dict):
            raise _err(section, "must be a table ([section])")
        for key, v in value.items():
            if key not in SCHEMA[section]:
                raise _err(f"{section}.{key}", f"unknown key (allowed: {', '.join(SCHEMA[section])})")
            want = SCHEMA[section][key]
            ok = isinstance(v, want) and not (want is int and isinstance(v, bool))
            if want is float:
                ok = isinstance(v, (int, float)) and not isinstance(v, bool)
            if not ok:
                raise _err(f"{section}.{key}", f"expected {want.__name__}, got {type(v).__name__} ({v!r})")
    for section, keys in REQUIRED.items():
        for key in keys:
            if key not in raw.get(section, {}):
                raise _err(f"{section}.{key}", "missing (required)")


# where a parameter of the problem constructor lives in the file
_FILE_KEY = {"explored": "dynamics.explored", "x0": "initial.x0", "control_bounds": "limits", "R": "cost.R",
             "q": "cost.q", "qf": "cost.qf", "boundary": "cost.boundary", "dt": "horizon.dt"}


def _library(key_prefix: str, build):
    """Run a library constructor; re-raise its error as one line under ``key_prefix``."""
    try:
        return build()
    except (ValueError, TypeError) as exc:
        msg = str(exc)
        name, _, rest = msg.partition(": ")
        if rest and " " not in name:
            if key_prefix == "cost" and name in _FILE_KEY:
                raise _err(_FILE_KEY[name], rest) from None
            raise _err(f"{key_prefix}.{name.split('[')[0]}" if "." not in name else name, rest) from None
        raise _err(key_prefix, msg) from None


def _numbers(key, value, ndim=None):
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise _err(key, "must contain only numbers (and equal-length rows)") from None
    if ndim is not None and arr.ndim != ndim:
        raise _err(key, f"expected {ndim} dimension(s), got shape {arr.shape}")
    return arr


def _gaussian_blur(values: np.ndarray, sigmas_px) -> np.ndarray:
    out = values
    for axis, s in enumerate(sigmas_px):
        if s <= 0:
            continue
        r = int(np.ceil(4 * s))
        t = np.arange(-r, r + 1)
        kern = np.exp(-0.5 * (t / s) ** 2)
        kern /= kern.sum()
        pad = [(0, 0)] * out.ndim
        pad[axis] = (r, r)
        padded = np.pad(out, pad, mode="reflect")
        out = np.apply_along_axis(lambda line: np.convolve(line, kern, mode="valid"), axis, padded)
    return out


def load_image(path: Path, lengths, blur: float = 0.0, invert: bool = False) -> np.ndarray:
    """A grayscale map as GridDensity values[i_x, i_y]; brighter = more information.

    PNG files are read with matplotlib (row 0 is the top of the picture, so it is flipped);
    ``.npy`` arrays are taken as values[i_x, i_y] directly."""
    if not path.exists():
        raise _err("density.file", f"cannot read {path}: no such file")
    try:
        if path.suffix.lower() == ".npy":
            values = np.asarray(np.load(path), dtype=float)
        else:
            import matplotlib.image as mpimg
            img = np.asarray(mpimg.imread(path), dtype=float)
            if img.ndim == 3:
                img = img[..., :3].mean(axis=-1)
            values = np.flipud(img).T
    except Exception as exc:  # unreadable or not an image
        raise _err("density.file", f"cannot read {path} as an image or .npy array ({type(exc).__name__})") from None
    if values.ndim != len(lengths):
        raise _err("density.file", f"the map has {values.ndim} dimensions but the domain has {len(lengths)}")
    if not np.all(np.isfinite(values)) or values.min() < 0:
        raise _err("density.file", "the map must be finite and >= 0")
    if invert:
        values = values.max() - values
    if blur > 0:
        values = _gaussian_blur(values, [blur * n / L for n, L in zip(values.shape, lengths)])
    if values.sum() <= 0:
        raise _err("density.file", "the map has no mass (all zero)")
    return values


def _density(d: dict, lengths, base: Path):
    kind = d["type"]
    if kind not in DENSITY_KEYS:
        raise _err("density.type", f"must be one of {', '.join(DENSITY_KEYS)}, got {kind!r}")
    for key in DENSITY_KEYS[kind]:
        if key not in d:
            raise _err(f"density.{key}", f"missing (required for type = \"{kind}\")")
    if kind == "gaussian":
        mean = _numbers("density.mean", d["mean"], 1)
        cov = _numbers("density.cov", d["cov"], 2)
        return _library("density", lambda: Gaussian(mean, cov))
    if kind == "mixture":
        args = (_numbers("density.weights", d["weights"], 1), _numbers("density.means", d["means"], 2),
                _numbers("density.covs", d["covs"], 3))
        return _library("density", lambda: GaussianMixture(*args))
    if kind == "uniform":
        return Uniform(lengths)
    blur = float(d.get("blur", 0.0))
    if blur < 0:
        raise _err("density.blur", f"must be >= 0, got {blur}")
    values = load_image((base / d["file"]).expanduser(), lengths, blur, bool(d.get("invert", False)))
    return _library("density", lambda: GridDensity(values, lengths))


def _builtin(d: dict, key: str, sigma: float, reading: str):
    """A built-in model from its table ``d`` (``key``: where the table is, for messages)."""
    model = d["model"]
    make, accepted, n_state, n_control, explored = MODELS[model]
    params = {k: d[k] for k in ("dim", "kind", "radius", "axle") if k in d}
    for k in params:
        if k not in accepted:
            raise _err(f"{key}.{k}", f"not a parameter of model \"{model}\" (it takes: {', '.join(accepted) or 'none'})")
    system = _library(key, lambda: make(sigma=sigma, noise=reading, **params))
    return system, n_state(params), n_control(params), explored(params)


def _team(agents: list, sigma: float, reading: str):
    """Stack the built-in models of [[agents]] into one team system."""
    from .dynamics import team
    systems, ns, ps, explored, x0s = [], [], [], [], []
    offset = 0
    for j, agent in enumerate(agents):
        if agent["model"] not in MODELS:
            raise _err(f"agents[{j}].model", f"must be one of {', '.join(MODELS)}, got {agent['model']!r}")
        system, n, p, expl = _builtin(agent, f"agents[{j}]", sigma, reading)
        x0 = _numbers(f"agents[{j}].x0", agent["x0"], 1)
        if x0.size != n:
            raise _err(f"agents[{j}].x0", f"expected {n} numbers (the state of {agent['model']}), got {x0.size}")
        systems.append(system)
        ns.append(n)
        ps.append(p)
        x0s.append(x0)
        explored.append(tuple(offset + i for i in expl))
        offset += n
    return team(systems, ns, ps), offset, sum(ps), tuple(explored), np.concatenate(x0s)


def _system(d: dict, sigma: float, reading: str):
    model = d["model"]
    if model in MODELS:
        return _builtin(d, "dynamics", sigma, reading)
    if ":" not in model:
        raise _err("dynamics.model", f"must be one of {', '.join(MODELS)} or \"module:function\", got {model!r}")
    module_name, _, func_name = model.partition(":")
    try:
        func = getattr(importlib.import_module(module_name), func_name)
    except (ImportError, AttributeError) as exc:
        raise _err("dynamics.model", f"cannot import {model!r} ({exc})") from None
    try:
        system = func(sigma=sigma, noise=reading)
    except TypeError:
        system = func()
    if not isinstance(system, StochasticSystem):
        raise _err("dynamics.model", f"{model} must return an ergodic_sddp.StochasticSystem, got {type(system).__name__}")
    for key in ("state_dim", "control_dim", "explored"):
        if key not in d:
            raise _err(f"dynamics.{key}", f"missing (required for a user model {model})")
    return system, d["state_dim"], d["control_dim"], tuple(d["explored"])


def parse(raw: dict, base: Path = Path(".")) -> LoadedProblem:
    """Build the problem from a parsed TOML dictionary (see the module docstring)."""
    _check_types(raw)
    dom = raw["domain"]
    lengths = _numbers("domain.lengths", dom["lengths"], 1)
    basis = _library("domain", lambda: FourierBasis(lengths, dom["K"], weights=dom.get("weights", "sobolev"),
                                                    normalization=dom.get("normalization", "orthonormal")))
    density = _density(raw["density"], lengths, base)
    noise = raw.get("noise", {})
    sigma = float(noise.get("sigma", 0.0))
    if sigma < 0:
        raise _err("noise.sigma", f"must be >= 0, got {sigma}")
    reading = noise.get("reading", "brownian")
    if reading not in ("brownian", "per-step"):
        raise _err("noise.reading", f"must be \"brownian\" or \"per-step\", got {reading!r}")
    if "agents" in raw:
        system, n_state, n_control, explored, x0 = _team(raw["agents"], sigma, reading)
    else:
        system, n_state, n_control, explored = _system(raw["dynamics"], sigma, reading)
        explored = tuple(raw["dynamics"].get("explored", explored))
        x0 = _numbers("initial.x0", raw["initial"]["x0"], 1)
        if x0.size != n_state:
            raise _err("initial.x0", f"expected {n_state} numbers (the state of {raw['dynamics']['model']}), "
                                     f"got {x0.size}")
    hor = raw["horizon"]
    T, dt = float(hor["T"]), float(hor["dt"])
    if T <= 0:
        raise _err("horizon.T", f"must be > 0, got {T}")
    if dt <= 0 or dt > T:
        raise _err("horizon.dt", f"must be in (0, T = {T}], got {dt}")
    steps = T / dt
    if abs(steps - round(steps)) > 1e-9:
        raise _err("horizon.dt", f"must divide T = {T} into whole steps, got {dt}")
    cost = raw.get("cost", {})
    R = _numbers("cost.R", cost.get("R", [0.1] * n_control))
    R = np.diag(R) if R.ndim == 1 else R
    if R.shape != (n_control, n_control):
        raise _err("cost.R", f"expected {n_control} diagonal entries or a {n_control}x{n_control} matrix, got shape {R.shape}")
    bounds = None
    if "limits" in raw:
        lim = raw["limits"]
        for key in ("lower", "upper"):
            if key not in lim:
                raise _err(f"limits.{key}", "missing (give both lower and upper)")
        bounds = (_numbers("limits.lower", lim["lower"], 1), _numbers("limits.upper", lim["upper"], 1))
        if bounds[0].size != n_control or bounds[1].size != n_control:
            raise _err("limits", f"lower and upper need {n_control} entries (one per input)")
    problem = _library("cost", lambda: ErgodicProblem(
        system, basis, density, explored=explored, q=cost.get("q", 100.0), qf=cost.get("qf", 1000.0), R=R, x0=x0,
        dt=dt, horizon=int(round(steps)), boundary=cost.get("boundary", 100.0), control_bounds=bounds))
    rec = raw.get("receding", {})
    if "replan_every" in rec and not 1 <= rec["replan_every"] < problem.horizon:
        raise _err("receding.replan_every", f"must be in [1, {problem.horizon - 1}], got {rec['replan_every']}")
    s = raw.get("solver", {})
    method = s.get("method", "sddp")
    if method not in ("sddp", "ddp"):
        raise _err("solver.method", f"must be \"sddp\" or \"ddp\", got {method!r}")
    if s.get("max_iterations", 500) < 1:
        raise _err("solver.max_iterations", f"must be >= 1, got {s['max_iterations']}")
    if not 0 < s.get("tolerance", 1e-6) < 1:
        raise _err("solver.tolerance", f"must be in (0, 1), got {s['tolerance']}")
    settings = SolverSettings(method=method, max_iterations=s.get("max_iterations", 500),
                              tolerance=float(s.get("tolerance", 1e-6)), second_order=s.get("second_order", True),
                              guess=tuple(_numbers("solver.guess", s.get("guess", []))))
    loaded = LoadedProblem(problem, settings, raw, None)
    loaded.initial_guess()  # validates the guess size
    return loaded


def load(path) -> LoadedProblem:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ProblemFileError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProblemFileError(f"{path}: not valid TOML ({exc})") from None
    return dataclasses.replace(parse(raw, path.parent), path=path)


EXAMPLE = """\
# ergodic-sddp problem file: the paper's §IV problem (De La Torre et al.), ready to run:
#     ergodic-sddp solve problem.toml --out solution/ --rollouts 200
# Every section and key is described in `ergodic-sddp solve --help`.

[domain]
lengths = [10.0, 10.0]   # the box [0, L1] x [0, L2]
K = 8                    # Fourier modes 0..K per dimension ((K+1)^2 = 81 here)
weights = "sobolev"      # Lambda_k: "sobolev" (1+|k|^2)^-s, or "paper" 1/(1+|k|^s)
# The paper's convention: Fourier coefficients are averages over the domain (h_k = |M|).
# Only at this scale does this problem give the paper's numbers (metric ~0.22, cost ~0.40
# at sigma 0); "orthonormal" (the default when the key is left out) weighs the metric
# 100-400x more against R and gives another trajectory. See docs/decisions.md.
normalization = "area"   # "area" (h_k = |M|) or "orthonormal"

[density]                # the information map phi, renormalized on the domain
type = "gaussian"        # "gaussian" | "mixture" | "image" | "uniform"
mean = [5.0, 5.0]
cov = [[0.25, 0.0], [0.0, 0.25]]   # standard deviation 0.5
# type = "image"; file = "map.png"; blur = 0.2     (brighter = more information)

[dynamics]
model = "unicycle"       # state [X, Y, V, theta], input [u1, u2] (eqs. 24-27)
# model = "double_integrator"; dim = 2; kind = "state"     # or "my_package.robots:my_robot"

[noise]
sigma = 0.3              # noise intensity sigma_s
reading = "brownian"     # "brownian" (eq. 1) or "per-step" (omega ~ N(0, sigma^2) per step)

[cost]
q = 100.0                # running weight of the ergodic metric (21)
qf = 1000.0              # terminal weight
R = [0.1, 0.1]           # control weight (diagonal, or a full matrix)
boundary = 100.0         # penalty on leaving the domain (0 = the paper's cost exactly)

[horizon]
T = 10.0                 # seconds
dt = 0.01                # time step

[initial]
x0 = [8.0, 8.0, 0.0, 1.5707963267948966]

[solver]
method = "sddp"          # "sddp" or "ddp"
max_iterations = 1000
tolerance = 1e-6         # relative change of the expected-cost merit
second_order = true      # convexified second-order terms (false: the paper's first-order eq. 4)
guess = [0.05, 0.1]      # constant initial input (u = 0 would leave V = 0 where the gradient vanishes)
"""
