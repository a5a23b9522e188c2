"""Problem files: a TOML description of one ergodic problem (``ergodic-sddp solve FILE``).

Public entry points: :func:`parse` (a parsed TOML dictionary), :func:`load` (a file) and
:class:`ProblemFileError` (one line naming the key). The sections and keys are listed in
``problem_schema.FILE_HELP`` (also shown by ``ergodic-sddp solve --help``). The work is split
by job: the schema and its messages (``problem_schema``), pictures (``images``), models
(``user_models``) and the ``init`` example (``init_template``); this module assembles them.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..problems.basis import FourierBasis
from ..problems.densities import Gaussian, GaussianMixture, GridDensity, Uniform
from ..problems.metric import balanced_weights
from .images import load_image
from .init_template import EXAMPLE
from ..problems.problem import ErgodicProblem
from .problem_schema import (DENSITY_KEYS, ProblemFileError, check_types, err, finite, integers, is_user_model,
                             library, numbers)
from ..core.resources import check_iterations, check_solver_memory
from ..core.files import StoreError, regular_file
from .user_models import agents_team, names, system_from_table

__all__ = ["EXAMPLE", "LoadedProblem", "ProblemFileError", "SolverSettings", "load", "load_image", "parse"]


@dataclasses.dataclass(frozen=True)
class SolverSettings:
    method: str = "sddp"
    max_iterations: int = 500
    tolerance: float = 1e-6
    expansion: str = "second-order"
    guess: tuple = ()


@dataclasses.dataclass(frozen=True)
class LoadedProblem:
    problem: ErgodicProblem
    solver: SolverSettings
    raw: dict
    path: Path | None
    state_names: tuple = ()    # of the sensor state, for the figures (the model's, else x_0, x_1, ...)
    control_names: tuple = ()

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
    if not math.isfinite(steps):
        raise err("horizon.dt", f"T / dt is not a finite number of steps (T = {T}, dt = {dt})")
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


def _weights(cost: dict, basis, density, duration: float) -> tuple[float, float]:
    """[cost] q and qf; a weight left out follows the balanced rule (``ergodic.balanced_weights``:
    the same ergodic cost for a sensor that stays put, on every map, normaliser and horizon)."""
    if "q" in cost and "qf" in cost:
        return cost["q"], cost["qf"]
    q, qf = library("density", lambda: balanced_weights(basis, basis.coefficients(density), duration))
    return cost.get("q", q), cost.get("qf", qf)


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
    library("solver", lambda: check_iterations(s.get("max_iterations", 500)))
    if s.get("max_iterations", 500) < 1:
        raise err("solver.max_iterations", f"must be >= 1, got {s['max_iterations']}")
    if not 0 < s.get("tolerance", 1e-6) < 1:
        raise err("solver.tolerance", f"must be in (0, 1), got {s['tolerance']}")
    return SolverSettings(method=method, max_iterations=s.get("max_iterations", 500),
                          tolerance=float(s.get("tolerance", 1e-6)), expansion=_expansion(s, err),
                          guess=tuple(numbers("solver.guess", s.get("guess", []))))


def _expansion(s: dict, err) -> str:
    """``solver.expansion``; ``solver.second_order`` (a bool) is the older spelling of it."""
    if "second_order" in s:
        if "expansion" in s:
            raise err("solver.second_order", "give solver.expansion or the older solver.second_order, not both")
        return "second-order" if s["second_order"] else "first-order"
    expansion = s.get("expansion", "second-order")
    if expansion not in ("second-order", "first-order"):
        raise err("solver.expansion", f"must be \"second-order\" or \"first-order\", got {expansion!r}")
    return expansion


def _state_size_error(d: dict, system, n_state: int, n_control: int, x0) -> ProblemFileError:
    """x0 and the model's state size disagree: blame ``dynamics.state_dim`` when the user's model
    itself takes a state of x0's length, else ``initial.x0``."""
    if is_user_model(d["model"]):
        x, u = jnp.asarray(x0), jnp.zeros(n_control)
        try:
            shapes = (jax.eval_shape(system.drift, x, u).shape, jax.eval_shape(system.diffusion_matrix, x, u).shape)
        except Exception:  # noqa: BLE001  (the model refuses x0's length: x0 is the wrong one)
            shapes = None
        if shapes is not None and shapes[0] == (x0.size,) and shapes[1][:1] == (x0.size,):
            return err("dynamics.state_dim", f"is {n_state}, but {d['model']} takes a state of {x0.size} numbers "
                                             f"(as initial.x0 gives): set state_dim = {x0.size}")
    return err("initial.x0", f"expected {n_state} numbers (the state of {d['model']}), got {x0.size}")


def _names(raw: dict, n_state: int, n_control: int) -> tuple[tuple, tuple]:
    """State and input names; with [[agents]], each agent's names marked with its number."""
    if "agents" not in raw:
        states, inputs = names(raw["dynamics"], n_state, n_control)
        return tuple(states), tuple(inputs)
    states, inputs = [], []
    for j, agent in enumerate(raw["agents"]):
        n, p = len(agent["x0"]), agent.get("control_dim")
        s, u = names(agent, n, p if p is not None else 0)
        states += [f"{name} [{j + 1}]" for name in s]
        inputs += [f"{name} [{j + 1}]" for name in u]
    if len(inputs) != n_control:  # a user agent without names: number the inputs of the team
        inputs = [f"$u_{{{i}}}$" for i in range(n_control)]
    return tuple(states), tuple(inputs)


def parse(raw: dict, base: Path = Path(".")) -> LoadedProblem:
    """Build the problem from a parsed TOML dictionary (``problem_schema.FILE_HELP``);
    ``base``: the folder that relative paths (the image, a user model's module) start from."""
    check_types(raw)
    dom = raw["domain"]
    lengths = numbers("domain.lengths", dom["lengths"], 1)
    if not math.isfinite(math.prod(lengths.tolist())):  # the area enters every coefficient
        raise err("domain.lengths", f"the domain's size overflows (the product of {lengths.tolist()} is not finite)")
    horizon = _horizon(raw["horizon"])
    # before the basis is built: (K+1)^N coefficients alone may not fit (ErgodicProblem checks the rest)
    library("domain", lambda: check_solver_memory(0, 0, (dom["K"] + 1) ** lengths.size, 1))
    basis = library("domain", lambda: FourierBasis(lengths, dom["K"], weights=dom.get("weights", "sobolev"),
                                                   normalization=dom.get("normalization", "orthonormal")))
    density = _density(raw["density"], lengths, base)
    sigma, reading = _noise(raw.get("noise", {}))
    if "agents" in raw:
        system, n_state, n_control, explored, x0 = agents_team(raw["agents"], sigma, reading, raw.get("noise", {}),
                                                               base)
    else:
        system, n_state, n_control, explored = system_from_table(raw["dynamics"], sigma, reading,
                                                                 raw.get("noise", {}), base)
        if "explored" in raw["dynamics"]:
            explored = integers("dynamics.explored", raw["dynamics"]["explored"])
        x0 = numbers("initial.x0", raw["initial"]["x0"], 1)
        if x0.size != n_state:
            raise _state_size_error(raw["dynamics"], system, n_state, n_control, x0)
    cost = raw.get("cost", {})
    R = _control_weight(cost, n_control)
    bounds = _bounds(raw, n_control)
    q, qf = _weights(cost, basis, density, horizon * float(raw["horizon"]["dt"]))
    problem = library("cost", lambda: ErgodicProblem(
        system, basis, density, explored=explored, q=q, qf=qf, R=R, x0=x0,
        dt=float(raw["horizon"]["dt"]), horizon=horizon, boundary=cost.get("boundary", 100.0),
        control_bounds=bounds))
    rec = raw.get("receding", {})
    if "replan_every" in rec and not 1 <= rec["replan_every"] < problem.horizon:
        raise err("receding.replan_every", f"must be in [1, {problem.horizon - 1}], got {rec['replan_every']}")
    library("receding", lambda: check_iterations(rec.get("max_iterations", 30)))
    state_names, control_names = _names(raw, n_state, n_control)
    loaded = LoadedProblem(problem, _solver_settings(raw.get("solver", {})), raw, None, state_names, control_names)
    loaded.initial_guess()  # validates the guess size
    return loaded


def load(path, overrides: dict | None = None) -> LoadedProblem:
    """Read and :func:`parse` a problem file; relative paths in it start from its folder.
    ``overrides``: {"section.key": value} set in the file's tables before parsing (the CLI's
    ``--method`` and ``--sigma``), checked like the file's own keys."""
    path = Path(path)
    try:
        text = regular_file(path).read_text()  # a FIFO would block forever
    except StoreError as exc:
        raise ProblemFileError(str(exc)) from None
    except OSError as exc:
        raise ProblemFileError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ProblemFileError(f"{path}: not a text file (TOML expected)") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProblemFileError(f"{path}: not valid TOML ({exc})") from None
    for dotted, value in (overrides or {}).items():
        section, _, key = dotted.partition(".")
        raw.setdefault(section, {})[key] = value
    return dataclasses.replace(parse(raw, path.parent), path=path)
