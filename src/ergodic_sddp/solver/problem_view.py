"""The solver's view of a problem: the one interface every backward pass, rollout and line search reads.

:class:`~ergodic_sddp.problems.problem.ControlProblem`, :class:`~ergodic_sddp.problems.problem.ErgodicProblem`
and the padded re-plan problems of the receding horizon satisfy it; a user's own problem class
needs exactly these members. The solver reads them and nothing else (no ``getattr`` guesses):
an optional member is present and ``None`` when unused.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import jax.numpy as jnp

from ..problems.problem import BlockForm


@runtime_checkable
class SolverProblem(Protocol):
    """Shapes: n states, p inputs, m noise columns, N steps."""

    horizon: int  # N
    control_bounds: tuple | None  # (lower, upper), each (p,), or None: no limits
    step_mask: jnp.ndarray | None  # (N,), 0 on padding steps of a re-plan, or None: every step happens

    @property
    def initial_state(self) -> jnp.ndarray: ...  # (n,)

    def step_mean(self, x, u) -> jnp.ndarray: ...  # (n,) the mean of x_{k+1}
    def noise_columns(self, x, u) -> jnp.ndarray: ...  # (n, m) the discrete noise columns
    def stage_cost(self, x, u, k) -> jnp.ndarray: ...  # () l(x_k, u_k) dt
    def final_cost(self, x) -> jnp.ndarray: ...  # () h(x_N)
    def clip_control(self, u) -> jnp.ndarray: ...  # (p,) the input the actuator applies
    def block_form(self) -> BlockForm | None: ...  # the accumulator structure, or None


MEMBERS = (
    "horizon",
    "initial_state",
    "control_bounds",
    "step_mask",
    "step_mean",
    "noise_columns",
    "stage_cost",
    "final_cost",
    "clip_control",
    "block_form",
)  # SolverProblem's members, for the check below


def missing_members(problem) -> list:
    """The members of :class:`SolverProblem` that ``problem`` lacks (empty when it has them all)."""
    return [m for m in MEMBERS if not hasattr(problem, m)]
