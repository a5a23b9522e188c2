"""Receding-horizon replanning under noise: re-solve from the measured state, warm-started.

``receding_horizon`` runs closed-loop rollouts of the noisy system like
:func:`~ergodic_sddp.simulate`, but every ``replan_every`` control steps it re-solves the
remaining-horizon problem from the measured state (the sensor state and the auxiliary z
accumulated so far), and continues with the new plan's feedforward and gains. The warm start
is the current policy's noise-free closed loop from the measured state, u = u_plan + K (x -
x_plan) with the gains the rollouts act with; the plan's own inputs, shifted, would run open
loop from a state off the plan and drift away from it (docs/decisions.md, "A re-plan starts from
the policy's noise-free closed loop", has the comparison). With the same seed it sees the same
noise as ``simulate`` (common random numbers), so the two policies compare rollout by rollout.

All rollouts advance together: each segment between re-plans is one ``vmap``-ed simulation,
and each round of re-plans is one :func:`~ergodic_sddp.solve_many` call over the rollouts.
A re-plan over the remaining N - k steps is posed on the full horizon N with the last k steps
marked as padding (``step_mask``: the state is held, no cost, no noise; see
``backward.step_mask``), so every re-plan has the same shapes and reuses one compiled solver
instead of compiling once per remaining length. The backward pass and the trial rollouts branch
past the padding steps (a few kernels each instead of a full step), so a re-plan costs about its
remaining steps; the derivatives are still taken at all N steps at once (one batched evaluation).
"""

from __future__ import annotations

import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ..core.checks import positive_int
from .feedback import acting_states
from .montecarlo import SimulationResult, finish, segment
from ..solver.driver import solve_many
from ..solver.linesearch import trial_rollout
from ..core.programs import jit


@partial(jit, static_argnames=("reading",))
def _run_segments(problem, xs_nom, us_nom, K, s0, xi, k0, reading):
    """One segment for every rollout at once (all arrays have a leading rollout axis)."""
    run = lambda x, u, g, s, e: segment(problem, x, u, g, s, e, k0, reading, 1, 1e6, problem.sensor_dim)
    return jax.vmap(run)(xs_nom, us_nom, K, s0, xi)


@jit
def closed_loop_guess(problem, xs_plan, us_plan, gains):
    """(N, p) the inputs of the current policy's noise-free closed loop u = u_plan + K (x - x_plan)
    from ``problem``'s start (the measured state): a trial rollout of step size 0 along the plan
    ``xs_plan`` (N+1, n), ``us_plan`` (N, p), ``gains`` (N, p, n). A re-plan's warm start (also
    the search's, ``search.loop``)."""
    N = us_plan.shape[0]
    none = lambda x, u: jnp.zeros((1, 1))
    return trial_rollout(problem, xs_plan, us_plan, jnp.zeros_like(us_plan), gains, jnp.zeros((N, 1, 1)), 0.0, none).us


def shifted(a, k0, fill):
    """``a`` from step k0 on, padded back to its length with ``fill`` (a re-plan's padded horizon)."""
    return np.concatenate([a[k0:], np.repeat(fill[None], k0, 0)])


@jit
def _finish_all(problem, states, dead, terms):
    return jax.vmap(lambda s, d, t: finish(problem, s, d, t))(states, dead, terms)


def receding_horizon(
    problem,
    sol,
    replan_every: int,
    n_rollouts: int,
    seed: int = 0,
    method: str = "sddp",
    max_iterations: int = 30,
    tolerance: float = 1e-6,
    feedback_states=None,
    progress=None,
) -> tuple[SimulationResult, dict]:
    """Monte Carlo of receding-horizon replanning from ``sol`` (the plan at t = 0).

    Args:
        problem: an :class:`~ergodic_sddp.ErgodicProblem`.
        sol: its solution (the first plan).
        replan_every: control steps between re-plans (1 <= replan_every < horizon).
        n_rollouts, seed: as for :func:`~ergodic_sddp.simulate` (same seed, same noise).
        method, max_iterations, tolerance: settings of every re-plan.
        feedback_states: gains used between re-plans (default: the sensor states).
        progress: optional callable(done, total) called after each round of re-plans (in steps).

    Returns:
        (result, info): a :class:`~ergodic_sddp.SimulationResult` (states are the sensor
        states), and counts and timings of the re-plans.

    Raises:
        TypeError: ``replan_every`` or ``n_rollouts`` is not an integer.
        ValueError: ``replan_every`` not in [1, horizon), ``n_rollouts`` < 1, ``feedback_states`` out of
            range, or a re-plan setting that :func:`~ergodic_sddp.solve_many` refuses (each message
            names the parameter).
    """
    N = problem.horizon
    replan_every = positive_int(replan_every, "replan_every")
    if replan_every >= N:
        raise ValueError(f"replan_every: must be < horizon = {N}, got {replan_every}")
    R = positive_int(n_rollouts, "n_rollouts")
    keep = acting_states(problem, "states", feedback_states)
    mask = np.zeros(problem.state_dim)
    mask[list(keep)] = 1.0
    base = jax.random.PRNGKey(int(seed))
    m = np.asarray(problem.diffusion(jnp.asarray(sol.x[0]), jnp.asarray(sol.u[0]))).shape[1]
    xi = jax.vmap(lambda r: jax.random.normal(jax.random.fold_in(base, r), (N, 1, m)))(jnp.arange(R))
    reading = problem.system.noise_reading
    # every rollout's current plan, in absolute time
    plan_x = np.repeat(np.asarray(sol.x)[None], R, 0)
    plan_u = np.repeat(np.asarray(sol.u)[None], R, 0)
    plan_K = np.repeat((np.asarray(sol.K) * mask)[None], R, 0)  # the gains the rollouts act with
    states = np.repeat(np.asarray(problem.initial_state)[None], R, 0)
    dead = np.zeros(R, bool)
    terms, xs_all, us_all = None, [], []
    solve_time, replans, not_converged, k0 = 0.0, 0, 0, 0
    while k0 < N:
        seg = min(replan_every, N - k0)
        out = _run_segments(
            problem,
            jnp.asarray(plan_x[:, k0 : k0 + seg + 1]),
            jnp.asarray(plan_u[:, k0 : k0 + seg]),
            jnp.asarray(plan_K[:, k0 : k0 + seg]),
            jnp.asarray(states),
            xi[:, k0 : k0 + seg],
            float(k0),
            reading,
        )
        s_end, seg_dead, acc, xs, us = jax.tree_util.tree_map(np.asarray, out)
        terms = acc if terms is None else {n: terms[n] + acc[n] for n in terms}
        xs_all.append(xs)
        us_all.append(us)
        dead, states, k0 = dead | seg_dead, s_end, k0 + seg
        if k0 >= N or dead.all():
            break
        t = time.perf_counter()
        remaining = N - k0
        alive = np.flatnonzero(~dead)
        problems = [problem.restarted(states[r], remaining) for r in alive]
        guesses = [
            closed_loop_guess(
                p,
                shifted(plan_x[r], k0, plan_x[r, -1]),
                shifted(plan_u[r], k0, plan_u[r, -1]),
                shifted(plan_K[r], k0, np.zeros_like(plan_K[r, 0])),
            )
            for p, r in zip(problems, alive)
        ]
        sols = dict(
            zip(alive, solve_many(problems, guesses, method=method, max_iterations=max_iterations, tolerance=tolerance))
        )
        solve_time += time.perf_counter() - t
        for r in alive:
            plan_x[r, k0:] = sols[r].x[: remaining + 1]
            plan_u[r, k0:] = sols[r].u[:remaining]
            plan_K[r, k0:] = sols[r].K[:remaining] * mask
            replans += 1
            not_converged += int(not sols[r].converged)
        if progress is not None:
            progress(k0, N)
    final = jax.tree_util.tree_map(
        np.asarray,
        _finish_all(problem, jnp.asarray(states), jnp.asarray(dead), {n: jnp.asarray(v) for n, v in terms.items()}),
    )
    nx = problem.sensor_dim
    paths = np.concatenate(xs_all + [states[:, None, :nx]], axis=1)
    controls = np.concatenate(us_all, axis=1)
    if paths.shape[1] < N + 1:  # every rollout diverged before the end: pad with the last state
        paths = np.concatenate([paths, np.repeat(paths[:, -1:], N + 1 - paths.shape[1], 1)], axis=1)
        controls = np.concatenate([controls, np.repeat(controls[:, -1:], N - controls.shape[1], 1)], axis=1)
    result = SimulationResult(
        states=paths,
        controls=controls,
        cost=sum(final.values()),
        terms=final,
        ergodic_cost=final.get("ergodic_cost"),
        diverged=dead,
        seed=int(seed),
        noise_reading=reading,
        substeps=1,
        feedback_states=keep,
    )
    info = {
        "replans": replans,
        "replans_not_converged": not_converged,
        "solve_seconds": solve_time,
        "replan_every": replan_every,
    }
    return result, info
