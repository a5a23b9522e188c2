"""Which gains act in the closed loop, and gains that fit the problem: one rule for the Monte
Carlo, the step-by-step :class:`~ergodic_sddp.Policy` and receding-horizon runs.

The paper's closed loop (§IV) uses the gains on the sensor states only, so the accumulated
coverage z does not change the input: ``feedback="states"`` with the problem's default
feedback states. ``"full"`` uses every gain, ``"none"`` none (open loop).
"""

from __future__ import annotations

from ..core.checks import as_float_array, choice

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
    repeated = sorted({i for i in keep if keep.count(i) > 1})
    if repeated:  # the Monte Carlo reads x[keep]: a repeated index would apply its gain twice
        raise ValueError(f"feedback_states: each index once, got {repeated[0]} more than once")
    return keep


def solution_arrays(solution, problem, name: str = "sol"):
    """``(x, u, K)`` of a solution as float64, checked against ``problem``: x (N+1, n), u (N, p),
    K (N, p, n), all real and finite (a ValueError naming ``name`` otherwise), so a tampered or
    foreign solution never yields meaningless controls."""
    N, n = problem.horizon, problem.state_dim
    # a ControlProblem does not declare its inputs: the solution's u says how many
    p = getattr(problem, "control_dim", None)
    arrays = []
    for field in ("x", "u", "K"):
        value = getattr(solution, field, None)
        if value is None:
            raise TypeError(f"{name}: expected a Solution (with x, u and K), got {type(solution).__name__}")
        arr = as_float_array(value, f"{name}.{field}")
        if field == "u" and p is None and arr.ndim == 2:
            p = arr.shape[1]
        want = {"x": (N + 1, n), "u": (N, p), "K": (N, p, n)}[field]
        if arr.shape != want:
            raise ValueError(
                f"{name}.{field}: shape {arr.shape} does not fit the problem (horizon {N}, "
                f"state {n}, inputs {p}: expected {want})"
            )
        arrays.append(arr)
    return tuple(arrays)
