"""Which gains act in the closed loop, and gains that fit the problem: one rule for the Monte
Carlo, the step-by-step :class:`~ergodic_sddp.Policy` and receding-horizon runs.

The paper's closed loop (§IV) uses the gains on the sensor states only, so the accumulated
coverage z does not change the input: ``feedback="states"`` with the problem's default
feedback states. ``"full"`` uses every gain, ``"none"`` none (open loop).
"""
from __future__ import annotations

import numpy as np

from ..core.checks import choice

FEEDBACK = ("states", "full", "none")


def acting_states(problem, feedback: str = "states", feedback_states=None) -> tuple[int, ...]:
    """The indices of the (augmented) state whose gains act, checked against the problem."""
    choice(feedback, "feedback", FEEDBACK)
    n = problem.state_dim
    if feedback == "none":
        return ()
    if feedback == "full":
        return tuple(range(n))
    keep = tuple(int(i) for i in (problem.default_feedback_states if feedback_states is None else feedback_states))
    if any(not 0 <= i < n for i in keep):
        raise ValueError(f"feedback_states: indices must be in [0, {n - 1}], got {keep}")
    return keep


def checked_gains(K, problem, name: str = "sol") -> np.ndarray:
    """``K`` as a float64 (N, p, n) array that fits ``problem``; ValueError naming ``name`` otherwise."""
    K = np.asarray(K, dtype=np.float64)
    if K.ndim != 3 or K.shape[0] != problem.horizon or K.shape[2] != problem.state_dim:
        raise ValueError(f"{name}: gains of shape {K.shape} do not fit the problem "
                         f"(horizon {problem.horizon}, state {problem.state_dim})")
    return K
