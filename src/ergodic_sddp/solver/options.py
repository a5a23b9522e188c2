"""The solver's options: one validated record shared by :func:`solve` and :func:`solve_many`.

:class:`SolverOptions` is what a user sets (keyword arguments of ``solve``/``solve_many``, or
an instance passed as ``options=``); it is checked once, when it is built. The compiled loop
reads two derived records: :class:`Settings` (numbers, traced: changing them does not
recompile) and :class:`Program` (what shapes the program, static: one compilation per value).
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import NamedTuple


from ..core.checks import choice, positive_float, positive_int, require_float64
from ..core.resources import check_iterations

METHODS = ("sddp", "ddp")
BACKWARDS = ("auto", "structured", "dense")
HESSIANS = ("exact", "gauss-newton")
EXPANSIONS = ("second-order", "first-order")  # the older names of HESSIANS, still read (with a warning)
HESSIAN_OF_EXPANSION = dict(zip(EXPANSIONS, HESSIANS))  # older name -> hessian


@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """How a solve runs (every field has a default; see :func:`ergodic_sddp.solve`).

    Attributes:
        max_iterations: iterations before the solve stops with MAX_ITERATIONS (0: evaluate only).
        tolerance: relative merit change of an accepted step below which the merit has settled.
        decrease_tolerance: relative predicted decrease of a full step below which nothing is left to gain.
        gradient_tolerance: sqrt(sum_k |Q_u|^2) / (1 + |merit|) at which the gradient counts as zero.
        armijo, backtrack, max_backtracks: the backtracking line search (accept when the merit falls by
            at least ``armijo`` times the model's decrease; shrink the step by ``backtrack``).
        mu_init, mu_min, mu_max: regularization of the value Hessian (V' + mu I, Tassa et al. 2012):
            start, the value below which it is 0, and the value at which the solve fails.
        backward: "auto", "structured" (needs a problem with a block form) or "dense".
        hessian: the Hessian of the step: "exact" (the second derivatives of the dynamics and
            noise columns included: Newton steps) or "gauss-newton" (the dynamics and noise
            linearized, the paper's eq. 4). It changes the steps, not the answer: both stop where
            the merit's gradient vanishes (docs/decisions.md, "What the S-DDP answer is"). On
            ergodic problems Gauss–Newton converges slowly (often not within 1000 iterations);
            on sums of squares, such as Crocoddyl's unicycle, it can take fewer iterations.
        expansion: the older name of ``hessian`` ("second-order" = "exact", "first-order" =
            "gauss-newton"); still read, with a DeprecationWarning.
    """

    max_iterations: int = 500
    tolerance: float = 1e-6
    decrease_tolerance: float = 1e-12
    gradient_tolerance: float = 1e-6
    armijo: float = 1e-4
    backtrack: float = 0.5
    max_backtracks: int = 30
    mu_init: float = 0.0
    mu_min: float = 1e-6
    mu_max: float = 1e10
    backward: str = "auto"
    hessian: str = "exact"
    expansion: str | None = None

    def __post_init__(self):
        choice(self.hessian, "hessian", HESSIANS)
        if self.expansion is not None:
            choice(self.expansion, "expansion", EXPANSIONS)
            warnings.warn(
                "expansion is now called hessian: expansion='second-order' is hessian='exact', "
                "'first-order' is 'gauss-newton'",
                DeprecationWarning,
                stacklevel=4,
            )
            object.__setattr__(self, "hessian", HESSIAN_OF_EXPANSION[self.expansion])
            object.__setattr__(self, "expansion", None)
        check_iterations(self.max_iterations)  # bounded: its history is allocated up front
        positive_int(self.max_backtracks, "max_backtracks")
        for name in ("tolerance", "decrease_tolerance", "gradient_tolerance", "mu_min", "mu_max"):
            positive_float(getattr(self, name), name)
        positive_float(self.mu_init, "mu_init", allow_zero=True)
        for name in ("armijo", "backtrack"):
            if not 0 < getattr(self, name) < 1:
                raise ValueError(f"{name}: must be in (0, 1), got {getattr(self, name)}")
        choice(self.backward, "backward", BACKWARDS)
        choice(self.hessian, "hessian", HESSIANS)

    @classmethod
    def build(cls, options: "SolverOptions | None", overrides: dict) -> "SolverOptions":
        """``options`` (or the defaults) with the keyword arguments ``overrides`` replacing fields."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise TypeError(f"{unknown[0]}: not a solver option; the options are {', '.join(sorted(known))}")
        if options is None:
            return cls(**overrides)  # checked once (the defaults and then the overrides would be twice)
        if not isinstance(options, cls):
            raise TypeError(f"options: expected a SolverOptions, got {type(options).__name__}")
        return dataclasses.replace(options, **overrides) if overrides else options


class Settings(NamedTuple):
    """The numbers of a solve (traced: changing them does not recompile)."""

    noise_in_expansion: float  # 1.0 for S-DDP, 0.0 for DDP: whether the noise terms enter the expansion
    max_iterations: int
    tolerance: float
    decrease_tolerance: float
    gradient_tolerance: float
    armijo: float
    backtrack: float
    mu_init: float
    mu_min: float
    mu_max: float


class PassShape(NamedTuple):
    """What shapes a backward pass and its derivatives (static), the part of :class:`Program` the
    direction reads: programs that differ only in the loop's own sizes share the pass's trace."""

    structured: bool  # the structure-exploiting pass (ergodic problems), else the dense one
    second_order: bool  # the exact Hessian, else Gauss–Newton
    noisy: bool = False  # S-DDP: the noise terms read the nominal's noise model W (backward.with_noise_model)
    batched: bool = False  # run under vmap (solve_many's one program): the backward passes scan every step


class Program(NamedTuple):
    """What shapes the compiled program (static: one compilation per combination)."""

    structured: bool
    second_order: bool
    max_backtracks: int
    history_length: int
    noisy: bool = False  # S-DDP: the noise terms read the nominal's noise model W (backward.with_noise_model)
    batched: bool = False  # run under vmap (solve_many's one program): the backward passes scan every step

    @property
    def pass_shape(self) -> PassShape:
        return PassShape(self.structured, self.second_order, self.noisy, self.batched)


HISTORY_LENGTH = 1024  # history entries the compiled loop holds: the last ones, a ring (loop.py)


def history_length(max_iterations: int) -> int:
    """The device-side history's fixed length, whatever ``max_iterations``: the loop keeps its last
    HISTORY_LENGTH entries and the driver copies them to the host between chunks of at most that
    many iterations, so an iteration costs the same under any iteration limit and every limit
    shares one compilation."""
    return HISTORY_LENGTH


def compile_settings(
    options: SolverOptions, method: str, *, structured: bool, limited: bool
) -> tuple[Settings, Program]:
    """The traced numbers and the static program shape of a solve with ``options``."""
    choice(method, "method", METHODS)
    require_float64("solve")
    o = options
    settings = Settings(
        noise_in_expansion=1.0 if method == "sddp" else 0.0,
        max_iterations=int(o.max_iterations),
        tolerance=float(o.tolerance),
        decrease_tolerance=float(o.decrease_tolerance),
        gradient_tolerance=float(o.gradient_tolerance),
        armijo=float(o.armijo),
        backtrack=float(o.backtrack),
        mu_init=float(o.mu_init),
        mu_min=float(o.mu_min),
        mu_max=float(o.mu_max),
    )
    program = Program(
        structured=bool(structured),
        second_order=o.hessian == "exact",
        max_backtracks=int(o.max_backtracks),
        history_length=history_length(o.max_iterations),
        noisy=method == "sddp",
    )
    return settings, program
