"""ergodic_sddp: ergodic exploration under stochastic sensor dynamics.

Trajectory optimization by stochastic DDP (S-DDP) and DDP, after De La Torre,
Flaßkamp, Prabhakar and Murphey, "Ergodic Exploration with Stochastic Sensor
Dynamics". Importing the package enables JAX float64 (``jax_enable_x64``): the
solver's Riccati-type recursions and the 1e-8 accuracy targets need it.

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
* files: :meth:`Solution.save`, :func:`load_solution`, and problem files through
  :func:`ergodic_sddp.io.problem_file.load`.

Everything else lives in its subpackage: ``core`` (argument checks, pytrees, atomic files,
resource limits), ``problems``, ``solver``, ``simulation``, ``target_search``, ``io`` (result folders, problem and
sweep files) and ``apps`` (the command line and what it runs). Imports run one way:
core <- problems <- solver <- simulation <- target_search <- io <- apps.
"""
import jax

jax.config.update("jax_enable_x64", True)

from .core.compile_cache import enable_compile_cache  # noqa: E402
from .problems import models  # noqa: E402
from .problems.basis import FourierBasis  # noqa: E402
from .problems.densities import Gaussian, GaussianMixture, GridDensity, Uniform  # noqa: E402
from .problems.dynamics import StochasticSystem, team, unicycle  # noqa: E402
from .problems.metric import ergodic_metric  # noqa: E402
from .problems.problem import BlockForm, ControlProblem, ErgodicProblem  # noqa: E402
from .solver.driver import rollout, solve, solve_many  # noqa: E402
from .solver.options import SolverOptions  # noqa: E402
from .solver.results import IterationRecord, Solution, SolveInterrupted, Status, load_solution  # noqa: E402
from .solver.stationarity import Stationarity, stationarity  # noqa: E402
from .simulation.montecarlo import SimulationResult, simulate  # noqa: E402
from .simulation.policy import Policy  # noqa: E402
from .simulation.receding import receding_horizon  # noqa: E402
# ``es.search``: the search function of the target_search subpackage (named apart so that it is one thing)
from .target_search import SearchResult, Sensor, bearing_sensor, range_detector, search, user_sensor  # noqa: E402

from importlib.metadata import PackageNotFoundError, version as _installed_version  # noqa: E402

try:  # one version, pyproject.toml's, read from the installed package's metadata
    __version__ = _installed_version("ergodic_sddp")
except PackageNotFoundError:  # a source tree on sys.path that was never installed
    __version__ = "0+unknown"

__all__ = [
    "BlockForm", "ControlProblem", "models", "ErgodicProblem", "FourierBasis", "Gaussian", "GaussianMixture",
    "GridDensity", "IterationRecord", "Policy", "SearchResult", "Sensor", "SimulationResult", "Solution",
    "SolveInterrupted", "SolverOptions", "Stationarity", "Status", "StochasticSystem", "Uniform", "bearing_sensor",
    "enable_compile_cache", "ergodic_metric", "load_solution", "range_detector", "receding_horizon", "rollout",
    "search", "simulate", "solve", "solve_many", "stationarity", "team", "unicycle", "user_sensor",
]
