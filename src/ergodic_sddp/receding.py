"""Receding-horizon replanning under noise: re-solve from the measured state, warm-started.

``receding_horizon`` runs closed-loop rollouts of the noisy system like
:func:`~ergodic_sddp.simulate`, but every ``replan_every`` control steps it re-solves the
remaining-horizon problem from the measured state (the sensor state and the auxiliary z
accumulated so far), warm-started from the rest of the current plan, and continues with the
new plan's feedforward and gains. With the same seed it sees the same noise as
``simulate`` (common random numbers), so the two policies compare rollout by rollout.

Each rollout replans on its own (solves cannot be batched across rollouts), so this costs
about (N / replan_every - 1) warm-started solves per rollout; the solver compiles once per
remaining-horizon length.
"""
from __future__ import annotations

import copy
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import positive_int
from .montecarlo import SimulationResult, finish as _finish, segment as _segment
from .solver import solve


def _restart(problem, state, horizon):
    """The problem from ``state`` over ``horizon`` steps (no re-validation, no re-quadrature)."""
    new = copy.copy(problem)
    nx = problem.sensor_dim
    object.__setattr__(new, "x0", jnp.asarray(state[:nx]))
    object.__setattr__(new, "z0", jnp.asarray(state[nx:]))
    object.__setattr__(new, "horizon", int(horizon))
    return new


@partial(jax.jit, static_argnames=("noise",))
def _run_segment(problem, xs_nom, us_nom, K, s0, xi, k0, noise):
    return _segment(problem, xs_nom, us_nom, K, s0, xi, k0, noise, 1, 1e6, problem.sensor_dim)


def receding_horizon(problem, sol, replan_every: int, n_rollouts: int, seed: int = 0, method: str = "sddp",
                     max_iterations: int = 30, tolerance: float = 1e-6, feedback_states=None,
                     progress=None) -> tuple[SimulationResult, dict]:
    """Monte Carlo of receding-horizon replanning from ``sol`` (the plan at t = 0).

    Args:
        problem: an :class:`~ergodic_sddp.ErgodicProblem`.
        sol: its solution (the first plan).
        replan_every: control steps between re-plans (1 <= replan_every < horizon).
        n_rollouts, seed: as for :func:`~ergodic_sddp.simulate` (same seed, same noise).
        method, max_iterations, tolerance: settings of every re-plan.
        feedback_states: gains used between re-plans (default: the sensor states).

    Returns:
        (result, info): a :class:`~ergodic_sddp.SimulationResult` (states are the sensor
        states), and counts and timings of the re-plans.
    """
    N = problem.horizon
    replan_every = positive_int(replan_every, "replan_every")
    if replan_every >= N:
        raise ValueError(f"replan_every: must be < horizon = {N}, got {replan_every}")
    n_rollouts = positive_int(n_rollouts, "n_rollouts")
    keep = tuple(problem.default_feedback_states if feedback_states is None else feedback_states)
    mask = np.zeros(problem.state_dim)
    mask[list(keep)] = 1.0
    base = jax.random.PRNGKey(int(seed))
    m = np.asarray(problem.diffusion(jnp.asarray(sol.x[0]), jnp.asarray(sol.u[0]))).shape[1]
    noise = problem.system.noise
    nx = problem.sensor_dim
    records, solve_time, replans, not_converged = [], 0.0, 0, 0
    for r in range(n_rollouts):
        xi = np.asarray(jax.random.normal(jax.random.fold_in(base, r), (N, 1, m)))
        plan_x, plan_u, plan_K = np.asarray(sol.x), np.asarray(sol.u), np.asarray(sol.K) * mask
        state = np.asarray(problem.initial_state)
        k0, dead, terms, xs_all, us_all = 0, False, None, [], []
        while k0 < N:
            seg = min(replan_every, N - k0)
            out = _run_segment(problem, jnp.asarray(plan_x[: seg + 1]), jnp.asarray(plan_u[:seg]),
                               jnp.asarray(plan_K[:seg]), jnp.asarray(state), jnp.asarray(xi[k0:k0 + seg]),
                               float(k0), noise)
            s_end, seg_dead, acc, xs, us = jax.tree_util.tree_map(np.asarray, out)
            terms = acc if terms is None else {n: terms[n] + acc[n] for n in terms}
            xs_all.append(xs)
            us_all.append(us)
            dead = dead or bool(seg_dead)
            state, k0 = s_end, k0 + seg
            if k0 >= N or dead:
                break
            t = time.perf_counter()
            new = solve(_restart(problem, state, N - k0), plan_u[seg:], method=method, max_iterations=max_iterations,
                        tolerance=tolerance)
            solve_time += time.perf_counter() - t
            replans += 1
            not_converged += int(not new.converged)
            plan_x, plan_u, plan_K = new.x, new.u, new.K * mask
        final = jax.tree_util.tree_map(np.asarray, _finish(problem, jnp.asarray(state), jnp.asarray(dead),
                                                             {n: jnp.asarray(v) for n, v in terms.items()}))
        states = np.concatenate(xs_all + [state[None, :nx]])
        controls = np.concatenate(us_all)
        if dead:  # pad a rollout that diverged before the end with its last state
            states = np.concatenate([states, np.repeat(states[-1:], N + 1 - len(states), 0)])
            controls = np.concatenate([controls, np.repeat(controls[-1:], N - len(controls), 0)])
        records.append((states, controls, final, dead))
        if progress is not None:
            progress(r + 1, n_rollouts)
    terms = {n: np.array([rec[2][n] for rec in records]) for n in records[0][2]}
    result = SimulationResult(states=np.stack([rec[0] for rec in records]),
                              controls=np.stack([rec[1] for rec in records]), cost=sum(terms.values()), terms=terms,
                              metric=terms.get("metric"), diverged=np.array([rec[3] for rec in records]),
                              seed=int(seed), noise=noise, substeps=1, feedback_states=keep)
    info = {"replans": replans, "replans_not_converged": not_converged, "solve_seconds": solve_time,
            "replan_every": replan_every}
    return result, info
