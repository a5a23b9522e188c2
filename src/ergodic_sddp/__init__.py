"""ergodic_sddp: ergodic exploration under stochastic sensor dynamics.

Trajectory optimization by stochastic DDP (S-DDP) and DDP, after De La Torre,
Flaßkamp, Prabhakar and Murphey, "Ergodic Exploration with Stochastic Sensor
Dynamics". Importing the package enables JAX float64 (``jax_enable_x64``): the
solver's Riccati-type recursions and the 1e-8 accuracy targets need it.
"""
import jax

jax.config.update("jax_enable_x64", True)

from .basis import FourierBasis  # noqa: E402
from .core.compile_cache import enable_compile_cache  # noqa: E402
from .densities import Gaussian, GaussianMixture, GridDensity, Uniform  # noqa: E402
from .dynamics import StochasticSystem, team, unicycle  # noqa: E402
from . import models  # noqa: E402
from .ergodic import ergodic_metric  # noqa: E402
from .problem import BlockForm, ControlProblem, ErgodicProblem  # noqa: E402
from .receding import receding_horizon  # noqa: E402
from .montecarlo import SimulationResult, simulate  # noqa: E402
from .solver import IterationRecord, Solution, SolveInterrupted, Status, rollout, solve, solve_many  # noqa: E402
from .solution_io import load_solution  # noqa: E402
from .policy import Policy  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "BlockForm", "ControlProblem", "models", "ErgodicProblem", "FourierBasis", "Gaussian", "GaussianMixture",
    "GridDensity", "IterationRecord", "Policy", "SimulationResult", "Solution", "SolveInterrupted", "Status",
    "StochasticSystem", "Uniform", "enable_compile_cache", "ergodic_metric", "load_solution", "receding_horizon", "rollout", "simulate",
    "solve", "solve_many", "team", "unicycle",
]
