"""Problem files: a TOML description of one ergodic problem (``ergodic-sddp solve FILE``).

Public entry points: :func:`load` (a file), :func:`parse` (a parsed TOML dictionary),
:func:`describe` and :func:`build` (the two halves of ``parse``) and :class:`ProblemFileError`
(one line naming the key). A file is checked once, whole, into a typed description
(``problem_description``; the sections and keys are listed in ``problem_schema.FILE_HELP``,
also shown by ``ergodic-sddp solve --help``); this module builds the problem from that
description, with pictures from ``images`` and models from ``user_models``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..problems.basis import FourierBasis
from ..problems.densities import Gaussian, GaussianMixture, GridDensity, Uniform
from .images import load_image
from .init_template import EXAMPLE
from ..problems.problem import ErgodicProblem
from .problem_description import Density, Model, ProblemDescription, control_weight, describe, read_toml
from .problem_schema import ProblemFileError, err, library
from ..core.resources import check_solver_memory
from ..solver.options import SolverOptions
from .user_models import agents_team, names, table_system

__all__ = [
    "EXAMPLE",
    "LoadedProblem",
    "ProblemFileError",
    "build",
    "describe",
    "load",
    "load_image",
    "load_problem",
    "parse",
]


@dataclasses.dataclass(frozen=True)
class LoadedProblem:
    """A built problem file: the problem, the checked description it came from, and its names."""

    problem: ErgodicProblem
    description: ProblemDescription
    path: Path | None
    state_names: tuple = ()  # of the sensor state, for the figures (the model's, else x_0, x_1, ...)
    control_names: tuple = ()

    @property
    def method(self) -> str:
        return self.description.method

    @property
    def options(self) -> SolverOptions:
        """The solver options the file sets (max_iterations, tolerance, hessian)."""
        return self.description.options

    @property
    def receding(self) -> dict | None:
        """[receding] as {"replan_every": steps (when given), "max_iterations": n}; None without it."""
        r = self.description.receding
        if r is None:
            return None
        return {
            **({"replan_every": r.replan_every} if r.replan_every is not None else {}),
            "max_iterations": r.max_iterations,
        }

    def solve(self, guess=None, callback=None):
        """Solve as ``ergodic-sddp solve`` does: the file's solver.method and options, from
        ``guess`` ((N, p); default: :meth:`initial_guess`); a :class:`~ergodic_sddp.Solution`."""
        from ..solver.driver import solve

        return solve(
            self.problem,
            self.initial_guess() if guess is None else guess,
            method=self.method,
            options=self.options,
            callback=callback,
        )

    def initial_guess(self) -> np.ndarray:
        p = self.problem.control_dim
        guess = self.description.guess if self.description.guess is not None else np.full(p, 0.05)
        if guess.shape != (p,):
            raise ProblemFileError(f"solver.guess: expected {p} numbers (one per input), got {guess.size}")
        return np.tile(guess, (self.problem.horizon, 1))


def _density(d: Density, lengths, base: Path):
    if d.type == "gaussian":
        return library("density", lambda: Gaussian(d.mean, d.cov))
    if d.type == "mixture":
        return library("density", lambda: GaussianMixture(d.weights, d.means, d.covs))
    if d.type == "uniform":
        return Uniform(lengths)
    values = load_image((base / d.file).expanduser(), lengths, d.blur, d.invert)
    return library("density", lambda: GridDensity(values, lengths))


def _bounds(limits, n_control: int):
    if limits is not None and (limits[0].size != n_control or limits[1].size != n_control):
        raise err("limits", f"lower and upper need {n_control} entries (one per input)")
    return limits


def _state_size_error(m: Model, system, n_state: int, n_control: int, x0) -> ProblemFileError:
    """x0 and the model's state size disagree: blame ``dynamics.state_dim`` when the user's model
    itself takes a state of x0's length, else ``initial.x0``."""
    if m.is_user_model:
        x, u = jnp.asarray(x0), jnp.zeros(n_control)
        try:
            shapes = (jax.eval_shape(system.drift, x, u).shape, jax.eval_shape(system.diffusion_matrix, x, u).shape)
        except Exception:  # noqa: BLE001  (the model refuses x0's length: x0 is the wrong one)
            shapes = None
        if shapes is not None and shapes[0] == (x0.size,) and shapes[1][:1] == (x0.size,):
            return err(
                "dynamics.state_dim",
                f"is {n_state}, but {m.model} takes a state of {x0.size} numbers "
                f"(as initial.x0 gives): set state_dim = {x0.size}",
            )
    return err("initial.x0", f"expected {n_state} numbers (the state of {m.model}), got {x0.size}")


def _names(d: ProblemDescription, n_state: int, n_control: int) -> tuple[tuple, tuple]:
    """State and input names; with [[agents]], each agent's names marked with its number."""
    if not d.team:
        states, inputs = names(d.models[0], n_state, n_control)
        return tuple(states), tuple(inputs)
    states, inputs = [], []
    for j, m in enumerate(d.models):
        s, u = names(m, m.x0.size, m.control_dim if m.control_dim is not None else 0)
        states += [f"{name} [{j + 1}]" for name in s]
        inputs += [f"{name} [{j + 1}]" for name in u]
    if len(inputs) != n_control:  # a user agent without names: number the inputs of the team
        inputs = [f"$u_{{{i}}}$" for i in range(n_control)]
    return tuple(states), tuple(inputs)


def _system(d: ProblemDescription, base: Path):
    """The sensor system of [dynamics] or the team of [[agents]]: (system, state size, input size,
    explored, x0)."""
    if d.team:
        return agents_team(d.models, d.noise, base)
    m = d.models[0]
    system, n_state, n_control, explored = table_system(m, d.noise, base)
    explored = m.explored if m.explored is not None else explored
    if d.x0.size != n_state:
        raise _state_size_error(m, system, n_state, n_control, d.x0)
    return system, n_state, n_control, explored, d.x0


def build(d: ProblemDescription, base: Path = Path(".")) -> LoadedProblem:
    """The problem of a checked description; ``base``: the folder that relative paths (the
    image, a user model's module) start from. Runs a user model's function."""
    lengths, K, hor = d.domain.lengths, d.domain.K, d.horizon
    # before the basis is built: (K+1)^N coefficients alone may not fit (ErgodicProblem checks the rest)
    library("domain", lambda: check_solver_memory(0, 0, (K + 1) ** lengths.size, 1))
    basis = library(
        "domain", lambda: FourierBasis(lengths, K, weights=d.domain.weights, normalization=d.domain.normalization)
    )
    density = _density(d.density, lengths, base)
    system, n_state, n_control, explored, x0 = _system(d, base)
    R = control_weight(d.cost, n_control)
    bounds = _bounds(d.limits, n_control)
    problem = library(
        "cost",
        lambda: ErgodicProblem(
            system,
            basis,
            density,
            explored=explored,
            q=d.cost.q,
            qf=d.cost.qf,
            R=R,
            x0=x0,
            dt=hor.dt,
            horizon=hor.steps,
            boundary=d.cost.boundary,
            control_bounds=bounds,
        ),
    )
    state_names, control_names = _names(d, n_state, n_control)
    loaded = LoadedProblem(problem, d, None, state_names, control_names)
    loaded.initial_guess()  # validates the guess size
    return loaded


def parse(raw: dict, base: Path = Path(".")) -> LoadedProblem:
    """Check a parsed TOML dictionary (``problem_schema.FILE_HELP``) into its description, then
    build the problem from it; ``base``: the folder relative paths start from."""
    return build(describe(raw), base)


def load_problem(path) -> LoadedProblem:
    """The problem file at ``path``, as ``ergodic-sddp solve`` reads it: the same checks, the same
    defaults (weights q, qf left out are balanced for the map and horizon, as
    :class:`~ergodic_sddp.ErgodicProblem` balances them; R 0.1 per input; guess 0.05 per input).

    Args:
        path: the problem file (TOML); relative paths in it (a map picture, a model's module)
            start from its folder.

    Returns:
        A :class:`LoadedProblem`: ``.problem`` (the ErgodicProblem), ``.method``, ``.options``,
        ``.initial_guess()``; ``.solve()`` solves it as the command does.

    Raises:
        ProblemFileError: (a ValueError) every broken key of the file at once, one line each.
    """
    return load(path)


def load(path, overrides: dict | None = None) -> LoadedProblem:
    """Read and :func:`parse` a problem file; relative paths in it start from its folder.
    ``overrides``: {"section.key": value} set in the file's tables before parsing (the CLI's
    ``--method`` and ``--sigma``), checked like the file's own keys."""
    path = Path(path)
    raw = read_toml(path)
    for dotted, value in (overrides or {}).items():
        section, _, key = dotted.partition(".")
        raw.setdefault(section, {})[key] = value
    return dataclasses.replace(parse(raw, path.parent), path=path)
