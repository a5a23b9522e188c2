"""ergodic_sddp: ergodic exploration under stochastic sensor dynamics.

Trajectory optimization by stochastic DDP (S-DDP) and DDP, after De La Torre,
Flaßkamp, Prabhakar and Murphey, "Ergodic Exploration with Stochastic Sensor
Dynamics". Importing the package enables JAX float64 (``jax_enable_x64``): the
solver's Riccati-type recursions and the 1e-8 accuracy targets need it.

The package imports nothing heavy itself: each public name below is loaded (JAX with it) the first
time it is used, so that the command line's ``--help``, ``init`` and ``check`` answer at once.

The public API, by what a user does with it:

* build a problem: :class:`StochasticSystem`, :func:`unicycle`, :func:`team`, :mod:`models`,
  :class:`FourierBasis`, the densities (:class:`Gaussian`, :class:`GaussianMixture`,
  :class:`GridDensity`, :class:`Uniform`), :class:`ErgodicProblem`, :class:`ControlProblem`,
  :class:`BlockForm`, :func:`ergodic_metric`;
* solve it: :func:`solve`, :func:`solve_many`, :func:`rollout`, :class:`Solution`,
  :class:`Status`, :class:`IterationRecord`, :class:`SolveInterrupted`, :func:`stationarity`
  (certify an answer: the unregularized gradient of the named expansion);
* use the result: :class:`Policy`, :func:`simulate`, :class:`SimulationResult`,
  :func:`receding_horizon`;
* files: :meth:`Solution.save`, :func:`load_solution`, :func:`load_problem` (a problem file: the
  very problem ``ergodic-sddp solve`` solves) and :func:`load_search` (a search file).

Everything else lives in its subpackage: ``core`` (argument checks, pytrees, atomic files,
resource limits), ``problems``, ``solver``, ``simulation``, ``target_search``, ``io`` (result folders, problem and
sweep files) and ``apps`` (the command line and what it runs). Imports run one way:
core <- problems <- solver <- simulation <- target_search <- io <- apps.
"""

import importlib
import os
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # what type checkers and the API reference read; at run time each name loads on first use
    from .core.compile_cache import enable_compile_cache
    from .io.problem_file import load_problem
    from .io.search_file import load_search
    from .problems import models
    from .problems.basis import FourierBasis
    from .problems.densities import Gaussian, GaussianMixture, GridDensity, Uniform
    from .problems.dynamics import StochasticSystem, team, unicycle
    from .problems.metric import ergodic_metric
    from .problems.problem import BlockForm, ControlProblem, ErgodicProblem
    from .simulation.montecarlo import SimulationResult, simulate
    from .simulation.policy import Policy
    from .simulation.receding import receding_horizon
    from .solver.driver import rollout, solve, solve_many
    from .solver.options import SolverOptions
    from .solver.results import IterationRecord, Solution, SolveInterrupted, Status, load_solution
    from .solver.stationarity import Stationarity, stationarity

    # ``es.search``: the search function of the target_search subpackage (named apart so that it is one thing)
    from .target_search import SearchResult, Sensor, bearing_sensor, range_detector, search, user_sensor

# public name -> the module that defines it (imported, with JAX, the first time the name is used)
_HOMES = {
    "enable_compile_cache": "core.compile_cache",
    "models": "problems.models",  # a module
    "FourierBasis": "problems.basis",
    **dict.fromkeys(["Gaussian", "GaussianMixture", "GridDensity", "Uniform"], "problems.densities"),
    **dict.fromkeys(["StochasticSystem", "team", "unicycle"], "problems.dynamics"),
    "ergodic_metric": "problems.metric",
    **dict.fromkeys(["BlockForm", "ControlProblem", "ErgodicProblem"], "problems.problem"),
    **dict.fromkeys(["rollout", "solve", "solve_many"], "solver.driver"),
    "SolverOptions": "solver.options",
    **dict.fromkeys(["IterationRecord", "Solution", "SolveInterrupted", "Status", "load_solution"], "solver.results"),
    **dict.fromkeys(["Stationarity", "stationarity"], "solver.stationarity"),
    **dict.fromkeys(["SimulationResult", "simulate"], "simulation.montecarlo"),
    "Policy": "simulation.policy",
    "receding_horizon": "simulation.receding",
    **dict.fromkeys(
        ["SearchResult", "Sensor", "bearing_sensor", "range_detector", "search", "user_sensor"], "target_search"
    ),
    "load_problem": "io.problem_file",
    "load_search": "io.search_file",
}
_MODULES = {"models"}  # public names that are modules themselves (es.stationarity is a function in a same-named module)
__all__ = [
    "BlockForm",
    "ControlProblem",
    "models",
    "ErgodicProblem",
    "FourierBasis",
    "Gaussian",
    "GaussianMixture",
    "GridDensity",
    "IterationRecord",
    "Policy",
    "SearchResult",
    "Sensor",
    "SimulationResult",
    "Solution",
    "SolveInterrupted",
    "SolverOptions",
    "Stationarity",
    "Status",
    "StochasticSystem",
    "Uniform",
    "bearing_sensor",
    "enable_compile_cache",
    "ergodic_metric",
    "load_problem",
    "load_search",
    "load_solution",
    "range_detector",
    "receding_horizon",
    "rollout",
    "search",
    "simulate",
    "solve",
    "solve_many",
    "stationarity",
    "team",
    "unicycle",
    "user_sensor",
]


def _enable_x64() -> None:
    """float64 in JAX for the process: set now where JAX is imported already, else through the
    variable JAX reads when it is imported (docs/decisions.md)."""
    if "jax" in sys.modules:
        sys.modules["jax"].config.update("jax_enable_x64", True)
    else:
        os.environ["JAX_ENABLE_X64"] = "1"


def _version() -> str:
    """One version, pyproject.toml's, read from the installed package's metadata (on first use:
    reading it costs a tenth of a second that --help need not spend)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ergodic_sddp")
    except PackageNotFoundError:  # a source tree on sys.path that was never installed
        return "0+unknown"


def __getattr__(name: str):
    if name == "__version__":
        globals()[name] = _version()
        return globals()[name]
    if name not in _HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    home = _HOMES[name]
    module = importlib.import_module(f"{__name__}.{home}")
    value = module if name in _MODULES else getattr(module, name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_HOMES))


_enable_x64()
