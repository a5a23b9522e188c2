"""Problem files: a TOML description of one ergodic problem (``ergodic-sddp solve FILE``).

Public entry points: :func:`parse` (a parsed TOML dictionary), :func:`load` (a file) and
:class:`ProblemFileError` (one line naming the key). The sections and keys are listed in
``problem_schema.FILE_HELP`` (also shown by ``ergodic-sddp solve --help``). The work is split
by job: the schema and its messages (``problem_schema``), pictures (``images``), models
(``user_models``) and the ``init`` example (``init_template``); this module assembles them.
"""
from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import numpy as np

from ..problems.basis import FourierBasis
from ..problems.densities import Gaussian, GaussianMixture, GridDensity, Uniform
from .images import load_image
from .init_template import EXAMPLE
from ..problems.problem import ErgodicProblem
from .problem_schema import DENSITY_KEYS, ProblemFileError, check_types, err, finite, integers, library, numbers
from ..core.resources import check_solver_memory
from .user_models import agents_team, system_from_table

__all__ = ["EXAMPLE", "LoadedProblem", "ProblemFileError", "SolverSettings", "load", "load_image", "parse"]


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


def _density(d: dict, lengths, base: Path):
    kind = d["type"]
    if kind not in DENSITY_KEYS:
        raise err("density.type", f"must be one of {', '.join(DENSITY_KEYS)}, got {kind!r}")
    for key in DENSITY_KEYS[kind]:
        if key not in d:
            raise err(f"density.{key}", f"missing (required for type = \"{kind}\")")
    if kind == "gaussian":
        mean = numbers("density.mean", d["mean"], 1)
        cov = numbers("density.cov", d["cov"], 2)
        return library("density", lambda: Gaussian(mean, cov))
    if kind == "mixture":
        args = (numbers("density.weights", d["weights"], 1), numbers("density.means", d["means"], 2),
                numbers("density.covs", d["covs"], 3))
        return library("density", lambda: GaussianMixture(*args))
    if kind == "uniform":
        return Uniform(lengths)
    blur = finite("density.blur", d.get("blur", 0.0), 0.0, allow_equal=True)
    values = load_image((base / d["file"]).expanduser(), lengths, blur, bool(d.get("invert", False)))
    return library("density", lambda: GridDensity(values, lengths))


def _horizon(hor: dict) -> int:
    T = finite("horizon.T", hor["T"], 0.0)
    dt = finite("horizon.dt", hor["dt"])
    if dt <= 0 or dt > T:
        raise err("horizon.dt", f"must be in (0, T = {T}], got {dt}")
    steps = T / dt
    if abs(steps - round(steps)) > 1e-9:
        raise err("horizon.dt", f"must divide T = {T} into whole steps, got {dt}")
    return int(round(steps))


def _noise(noise: dict):
    sigma = finite("noise.sigma", noise.get("sigma", 0.0), 0.0, allow_equal=True)
    reading = noise.get("reading", "brownian")
    if reading not in ("brownian", "per-step"):
        raise err("noise.reading", f"must be \"brownian\" or \"per-step\", got {reading!r}")
    return sigma, reading


def _control_weight(cost: dict, n_control: int) -> np.ndarray:
    R = numbers("cost.R", cost.get("R", [0.1] * n_control))
    R = np.diag(R) if R.ndim == 1 else R
    if R.shape != (n_control, n_control):
        raise err("cost.R", f"expected {n_control} diagonal entries or a {n_control}x{n_control} matrix (one row "
                            f"per input), got shape {R.shape}")
    return R


def _bounds(raw: dict, n_control: int):
    if "limits" not in raw:
        return None
    lim = raw["limits"]
    for key in ("lower", "upper"):
        if key not in lim:
            raise err(f"limits.{key}", "missing (give both lower and upper)")
    bounds = (numbers("limits.lower", lim["lower"], 1), numbers("limits.upper", lim["upper"], 1))
    if bounds[0].size != n_control or bounds[1].size != n_control:
        raise err("limits", f"lower and upper need {n_control} entries (one per input)")
    return bounds


def _solver_settings(s: dict) -> SolverSettings:
    method = s.get("method", "sddp")
    if method not in ("sddp", "ddp"):
        raise err("solver.method", f"must be \"sddp\" or \"ddp\", got {method!r}")
    if s.get("max_iterations", 500) < 1:
        raise err("solver.max_iterations", f"must be >= 1, got {s['max_iterations']}")
    if not 0 < s.get("tolerance", 1e-6) < 1:
        raise err("solver.tolerance", f"must be in (0, 1), got {s['tolerance']}")
    return SolverSettings(method=method, max_iterations=s.get("max_iterations", 500),
                          tolerance=float(s.get("tolerance", 1e-6)), second_order=s.get("second_order", True),
                          guess=tuple(numbers("solver.guess", s.get("guess", []))))


def parse(raw: dict, base: Path = Path(".")) -> LoadedProblem:
    """Build the problem from a parsed TOML dictionary (``problem_schema.FILE_HELP``);
    ``base``: the folder that relative paths (the image, a user model's module) start from."""
    check_types(raw)
    dom = raw["domain"]
    lengths = numbers("domain.lengths", dom["lengths"], 1)
    horizon = _horizon(raw["horizon"])
    # before the basis is built: (K+1)^N coefficients alone may not fit (ErgodicProblem checks the rest)
    library("domain", lambda: check_solver_memory(0, 0, (dom["K"] + 1) ** lengths.size, 1))
    basis = library("domain", lambda: FourierBasis(lengths, dom["K"], weights=dom.get("weights", "sobolev"),
                                                   normalization=dom.get("normalization", "orthonormal")))
    density = _density(raw["density"], lengths, base)
    sigma, reading = _noise(raw.get("noise", {}))
    if "agents" in raw:
        system, n_state, n_control, explored, x0 = agents_team(raw["agents"], sigma, reading)
    else:
        system, n_state, n_control, explored = system_from_table(raw["dynamics"], sigma, reading,
                                                                 raw.get("noise", {}), base)
        if "explored" in raw["dynamics"]:
            explored = integers("dynamics.explored", raw["dynamics"]["explored"])
        x0 = numbers("initial.x0", raw["initial"]["x0"], 1)
        if x0.size != n_state:
            raise err("initial.x0", f"expected {n_state} numbers (the state of {raw['dynamics']['model']}), "
                                    f"got {x0.size}")
    cost = raw.get("cost", {})
    R = _control_weight(cost, n_control)
    bounds = _bounds(raw, n_control)
    problem = library("cost", lambda: ErgodicProblem(
        system, basis, density, explored=explored, q=cost.get("q", 100.0), qf=cost.get("qf", 1000.0), R=R, x0=x0,
        dt=float(raw["horizon"]["dt"]), horizon=horizon, boundary=cost.get("boundary", 100.0),
        control_bounds=bounds))
    rec = raw.get("receding", {})
    if "replan_every" in rec and not 1 <= rec["replan_every"] < problem.horizon:
        raise err("receding.replan_every", f"must be in [1, {problem.horizon - 1}], got {rec['replan_every']}")
    loaded = LoadedProblem(problem, _solver_settings(raw.get("solver", {})), raw, None)
    loaded.initial_guess()  # validates the guess size
    return loaded


def load(path) -> LoadedProblem:
    """Read and :func:`parse` a problem file; relative paths in it start from its folder."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ProblemFileError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ProblemFileError(f"{path}: not a text file (TOML expected)") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProblemFileError(f"{path}: not valid TOML ({exc})") from None
    return dataclasses.replace(parse(raw, path.parent), path=path)
