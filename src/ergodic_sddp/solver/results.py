"""What a solve returns: the :class:`Solution`, its :class:`Status`, the per-iteration
:class:`IterationRecord`, and :class:`SolveInterrupted` for Ctrl-C.

``Solution.save`` and :func:`load_solution` read and write the one file format of a solution
(:mod:`~ergodic_sddp.solver.solution_file`).
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np

from . import solution_file


class Status(enum.IntEnum):
    """Why a solve ended (``Solution.result``); ``.message`` says it in words."""

    RUNNING = 0
    CONVERGED = 1
    MAX_ITERATIONS = 2
    REGULARIZATION_LIMIT = 3
    NONFINITE_START = 4
    NONFINITE_RESULT = 5
    INDEFINITE_GAINS = 6
    INTERRUPTED = 7
    REGULARIZED_GAINS = 8
    STALLED = 9
    NOISE_MODEL = 10

    @property
    def message(self) -> str:
        return _MESSAGES[self]

    @property
    def failed(self) -> bool:
        return self in (
            Status.REGULARIZATION_LIMIT,
            Status.NONFINITE_START,
            Status.NONFINITE_RESULT,
            Status.INDEFINITE_GAINS,
            Status.NOISE_MODEL,
        )


_MESSAGES = {
    Status.RUNNING: "running",
    Status.CONVERGED: "converged: gradient, regularization and merit change below tolerance",
    Status.MAX_ITERATIONS: "max_iterations reached before convergence",
    Status.REGULARIZATION_LIMIT: "failed: regularization exceeded mu_max",
    Status.NONFINITE_START: "failed: the rollout of u_init is not finite",
    Status.NONFINITE_RESULT: "failed: non-finite result",
    Status.INDEFINITE_GAINS: "failed: Q_uu is not positive definite at the returned nominal for any mu <= mu_max",
    Status.INTERRUPTED: "interrupted: the last accepted iterate is returned",
    Status.REGULARIZED_GAINS: "stopped where Q_uu is not positive definite: the gains are regularized",
    Status.NOISE_MODEL: "failed: the noise model's recursion (W) is not positive definite at this nominal "
    "(a stage cost that is not convex in the inputs?)",
    Status.STALLED: "stalled: no step decreases the merit (rounding level) but the gradient is above "
    "gradient_tolerance",
}


class Outcome(enum.IntEnum):
    """What one iteration did (``IterationRecord.outcome``); ``.message`` says it in words."""

    NEWTON_STEP = 0  # accepted, the pass ran at mu = 0
    REGULARIZED_STEP = 1  # accepted, the pass needed mu > 0
    NO_DECREASE = 2  # no step size passed the line search
    NOTHING_TO_GAIN = 3  # the model's decrease is at rounding level: no step, nothing lost
    PASS_FAILED = 4  # no mu <= mu_max gave a positive definite, bounded pass

    @property
    def message(self) -> str:
        return _OUTCOMES[self]

    @property
    def accepted(self) -> bool:
        return self in (Outcome.NEWTON_STEP, Outcome.REGULARIZED_STEP, Outcome.NOTHING_TO_GAIN)


_OUTCOMES = {
    Outcome.NEWTON_STEP: "",
    Outcome.REGULARIZED_STEP: "regularized step",
    Outcome.NO_DECREASE: "no step size decreased the merit",
    Outcome.NOTHING_TO_GAIN: "nothing to gain",
    Outcome.PASS_FAILED: "no mu <= mu_max gave a positive definite, bounded backward pass",
}


@dataclasses.dataclass(frozen=True)
class IterationRecord:
    """One solver iteration (Crocoddyl-style log line)."""

    iteration: int
    cost: float  # deterministic cost of the nominal after the iteration
    merit: float  # expected-cost merit after the iteration
    merit_before: float  # merit of the previous nominal, same V_xx (so the two compare)
    # -sum k^T Q_u, the model's decrease for a full step: of a rejected iteration, what the model
    # promised and the line search did not find
    expected_decrease: float
    step: float  # accepted step size (0 when rejected)
    regularization: float  # mu the iteration's backward pass ran with
    accepted: bool
    note: str = ""  # Outcome.message: why a rejected iteration was rejected, or how a step was made
    # sqrt(sum_k |dM/du_k|^2) at the nominal the iteration started from (M the merit with the
    # noise model held fixed; for DDP the cost): the number the stopping test reads
    gradient: float = float("nan")
    passes: int = 1  # backward passes the iteration ran (retries with a larger mu included)


@dataclasses.dataclass(frozen=True)
class Solution:
    """Result of :func:`solve`. Arrays are numpy.

    Attributes:
        x: (N+1, n) nominal states; u: (N, p) nominal controls; K: (N, p, n) gains.
            The policy (eq. 9) is ``u = u[k] + K[k] @ (x - x[k])``.
        cost: deterministic cost of the nominal.
        expected_cost: predicted expected cost of the policy: cost + 1/2 sum_k T_k (eq. 10);
            for DDP the noise-free value (= cost).
        iterations, converged, status: how the solve ended; ``status`` says why in words.
        history: list of :class:`IterationRecord`.
        method: "sddp" or "ddp"; solve_seconds: wall time of the solve (compilation included).
        result: the :class:`Status` code (None for solutions stored before it existed).
    """

    x: np.ndarray
    u: np.ndarray
    K: np.ndarray
    cost: float
    expected_cost: float
    iterations: int
    converged: bool
    status: str
    history: list
    method: str
    solve_seconds: float
    result: Status | None = None

    def __post_init__(self):
        # one result, one source: ``converged`` is what ``result`` says, never set apart from it
        if self.result is not None and bool(self.converged) != (self.result == Status.CONVERGED):
            raise ValueError(f"converged: {self.converged} contradicts result {self.result.name}")

    def save(self, path, **arrays) -> None:
        """Every field, history included, to ``path`` (.npz, no pickle; ``es.load_solution`` reads it)."""
        solution_file.save(self, IterationRecord, path, **arrays)


class SolveInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`solve`: ``.solution`` is the partial :class:`Solution` (best iterate so far).

    From :func:`solve_many`, ``.solutions`` has one entry per problem: finished ones as they
    ended, unfinished ones INTERRUPTED, and None for problems a "loop" batch had not started.
    """

    def __init__(self, solution, solutions=None):
        super().__init__(
            "solve interrupted; the partial solution is in .solution"
            + ("" if solutions is None else ", every problem's in .solutions")
        )
        self.solution = solution
        self.solutions = [solution] if solutions is None else list(solutions)


def load_solution(path) -> Solution:
    """Read a :class:`Solution` written by :meth:`Solution.save` (or ``ergodic-sddp solve``).

    Raises FileNotFoundError when ``path`` does not exist (it is also a ValueError), and
    ValueError naming the file and the field for anything else that is not a sound solution file:
    unreadable, damaged or not an ``.npz``, a field of the wrong type or shape, NaN or infinite
    values, x or u past 1e150 (:data:`~ergodic_sddp.solver.solution_file.MAX_VALUE`: no solve
    with a finite cost writes them), an unknown format tag."""
    return solution_file.load(path, Solution, IterationRecord, Status)
