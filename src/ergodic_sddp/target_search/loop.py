"""The search loop: plan on the EID, execute on the noisy robot, measure, update, re-plan.

:func:`search` repeats, every ``replan_every`` control steps until the targets are localised
or the time budget is spent:

1. compute the EID of the current beliefs (``eid``) and write it into the problem's phi_k;
2. plan: solve the ergodic problem from the measured robot state with S-DDP (or DDP) over the
   problem's horizon, with memory (``memory``): z starts from the executed path's coverage
   against the current EID and the weights carry the metric's normalisation over the whole
   search, so a plan spreads the *whole path's* time over the current EID. Warm start: the
   previous plan's closed loop from the measured state, shifted by the executed steps;
3. execute the plan's closed-loop policy for ``replan_every`` steps on the noisy robot,
   measuring every target each step and updating the beliefs (``execute``).

Every plan has the shapes of the first, so one compiled solver serves the whole search (and
every trial of a Monte Carlo). A target is localised when the largest standard deviation of
its belief is below ``threshold``; the search succeeds when all targets are localised and every
posterior mean is then within ``success_radius`` of the truth. The baselines (``baselines``)
run through the same loop with another controller. Every plan's status and iteration count are
kept (``SearchResult.plan_status``, ``plan_iterations``), and the reported ergodic metric is the
whole executed path's.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..core.checks import as_float_array, choice, positive_int
from ..core.resources import check_work
from ..problems.search_rules import METHODS, PLANNED, check_settings, search_work  # noqa: F401 (the search reads them here)
from ..simulation.receding import closed_loop_guess, shifted
from ..solver.driver import solve
from ..solver.results import Status
from . import baselines, belief as bel, eid as eidmod, memory
from .execute import World, plan_feedback, run_segment
from ..core.programs import jit

_eid_jit = jit(eidmod.eid, static_argnames=("kind",))


@dataclasses.dataclass(frozen=True)
class SearchResult:
    """One search. Arrays are numpy; step k is time k * dt.

    Attributes:
        method: "sddp", "ddp", "fixed", "lawnmower" or "greedy".
        truth: (T, dim) target positions.
        decoy: (dim,) the decoy's position, or None.
        path: (steps + 1, n) robot states.
        controls: (steps, p) the inputs applied.
        measurements: (steps, T, 1 + m) the measurement of each target taken at path[k] before step k.
        entropy, spread, error: (steps + 1, T) belief entropy (nats), largest posterior std and
            distance of the posterior mean to the truth (domain units), before the first and after
            each measurement.
        estimate: (steps + 1, T, dim) posterior means.
        replan_steps: (rounds,) the steps at which plans (or EIDs) were made.
        beliefs: (rounds + 1, T, cells) log-beliefs at each re-plan and at the end.
        eids: (rounds, eid cells) the EID of each round.
        localised_step: first step after which every target is localised, or None.
        success: localised with every estimate within ``success_radius`` of its target.
        time_to_localise: localised_step * dt in seconds (inf if never).
        dt: the control step (seconds).
        solves: the number of plans.
        solve_seconds: the plans' wall time (seconds).
        not_converged: the number of plans that did not converge.
        plan_status, plan_iterations: (solves,) each plan's ``Status`` code and iteration count.
        plan_z0: (solves, (K+1)^N) the z each plan started from (the executed path's coverage,
            ``memory``).
        plan_metric: (solves,) the whole-path metric each plan predicted.
        localising_rounds: the lawnmower's rounds spent localising what it found (0 for the others).
        ergodic_metric: eq. (14) of the whole executed path against the last round's EID (the
            density the last plan aimed at); NaN for an empty path.
        prior_metric: the same against the prior's EID (one reference for every method).
    """

    method: str
    truth: np.ndarray
    decoy: np.ndarray | None
    path: np.ndarray
    controls: np.ndarray
    measurements: np.ndarray
    entropy: np.ndarray
    spread: np.ndarray
    error: np.ndarray
    estimate: np.ndarray
    replan_steps: np.ndarray
    beliefs: np.ndarray
    eids: np.ndarray
    localised_step: int | None
    success: bool
    time_to_localise: float
    dt: float
    solves: int
    solve_seconds: float
    not_converged: int
    plan_status: np.ndarray
    plan_iterations: np.ndarray
    plan_z0: np.ndarray
    plan_metric: np.ndarray
    ergodic_metric: float
    prior_metric: float
    localising_rounds: int = 0

    @property
    def failure(self) -> str | None:
        """Why the search failed, in words (None on success)."""
        if self.success:
            return None
        if self.localised_step is None:
            return "budget spent before localising"
        return "estimate outside the success radius"

    @property
    def plans_converged(self) -> float | None:
        """The fraction of plans that converged (None without plans: the sweep, greedy)."""
        return float(np.mean(self.plan_status == Status.CONVERGED)) if self.solves else None

    def summary(self) -> dict:
        statuses = [Status(int(c)).name.lower() for c in self.plan_status]
        return {
            "method": self.method,
            "success": bool(self.success),
            "failure": self.failure,
            "time_to_localise": _json(self.time_to_localise),
            "localised_step": self.localised_step,
            "steps": int(self.controls.shape[0]),
            "final_error": [float(e) for e in self.error[-1]],
            "final_spread": [float(s) for s in self.spread[-1]],
            "final_entropy": [float(h) for h in self.entropy[-1]],
            "solves": self.solves,
            "solve_seconds": self.solve_seconds,
            "not_converged": self.not_converged,
            "plans_converged": self.plans_converged,
            "plan_status": {name: statuses.count(name) for name in sorted(set(statuses))},
            "plan_iterations": [int(i) for i in self.plan_iterations],
            "ergodic_metric": _json(self.ergodic_metric),
            "prior_metric": _json(self.prior_metric),
            "localising_rounds": self.localising_rounds,
        }


def _json(v):
    return float(v) if np.isfinite(v) else None


@dataclasses.dataclass(frozen=True)
class SearchSettings:
    """The numbers of a search (see :func:`search` for their meaning)."""

    replan_every: int
    budget: int
    threshold: float = 0.25
    success_radius: float | None = None
    grid: tuple = (40, 40)
    eid_grid: tuple = (20, 20)
    eid: str = "fisher"
    max_iterations: int = 50
    tolerance: float = 1e-6
    lane: float | None = None

    def __post_init__(self):
        positive_int(self.replan_every, "replan_every")
        positive_int(self.budget, "budget")
        check_settings(self.threshold, self.success_radius, self.lane, self.max_iterations)
        choice(self.eid, "eid", eidmod.KINDS)

    @property
    def radius(self) -> float:
        return 3.0 * self.threshold if self.success_radius is None else self.success_radius


class Searcher:
    """The pieces a search needs, built once and shared by every method and trial: the grids,
    the problem with a grid density of the EID's shape (so every plan has its structure)."""

    def __init__(self, problem, sensor, settings: SearchSettings, prior=None, n_targets: int = 1):
        if not hasattr(problem, "basis"):
            raise TypeError("problem: expected an ergodic_sddp.ErgodicProblem")
        if problem.agents != 1:
            raise ValueError("problem: search plans for one robot (the problem has several agents)")
        if settings.replan_every > problem.horizon:
            raise ValueError(
                f"replan_every: must be <= the planning horizon ({problem.horizon} steps), got {settings.replan_every}"
            )
        lengths = np.asarray(problem.basis.lengths)
        self.problem0, self.sensor, self.settings = problem, sensor, settings
        self.grid = bel.Grid(lengths, settings.grid)
        self.eid_grid = bel.Grid(lengths, settings.eid_grid)
        self.n_targets = positive_int(n_targets if prior is None else len(prior), "targets")
        check_work(
            search_work(self.grid.shape, self.eid_grid.shape, settings.budget, settings.replan_every, self.n_targets),
            {"targets": "targets", "search": "grid", "beliefs": "grid"},
        )
        self.prior = bel.uniform(self.grid, self.n_targets) if prior is None else bel.from_density(self.grid, prior)
        self.prior_eid = self.eid_values(self.prior)
        self.base = eidmod.with_density(problem, self.prior_eid, problem.x0)

    def eid_values(self, logb, active=None):
        """The EID of ``logb`` on the EID grid, shaped as the grid; ``active`` (targets,) booleans: the
        targets that count (default the unlocalised ones)."""
        if active is None:
            active = np.asarray(bel.spread(logb, self.grid)) >= self.settings.threshold
        values = _eid_jit(
            logb, self.sensor, self.grid, self.eid_grid.points, kind=self.settings.eid, active=jnp.asarray(active)
        )
        return np.asarray(values).reshape(self.settings.eid_grid)

    def draw_truth(self, rng) -> np.ndarray:
        """(T, dim) target positions drawn from the prior beliefs (a cell, then uniform inside it)."""
        probs = np.exp(np.asarray(self.prior))
        cells = [rng.choice(probs.shape[1], p=p / p.sum()) for p in probs]
        pts = np.asarray(self.grid.points)[cells]
        return pts + (rng.uniform(size=pts.shape) - 0.5) * np.asarray(self.grid.spacing)


def _world(truth, decoy, confusion, decoy_target, dim):
    d = np.zeros(dim) if decoy is None else as_float_array(decoy, "decoy", shape=(dim,))
    return World(jnp.asarray(truth), jnp.asarray(d), int(decoy_target), float(confusion if decoy is not None else 0.0))


def _controller(method, searcher, values, sol_or_none, lane_state):
    """(controller, params) for one round; the lawnmower's localising rounds steer as greedy does."""
    prob = searcher.base
    if method in PLANNED:
        nx = prob.sensor_dim
        sol = sol_or_none
        return plan_feedback, (jnp.asarray(sol.x[:, :nx]), jnp.asarray(sol.u), jnp.asarray(sol.K[:, :, :nx]))
    vmax = baselines.speed_limit(prob)
    if method == "greedy" or method == LOCALISING:
        return baselines.greedy, baselines.greedy_params(values, searcher.eid_grid.points, prob.basis.lengths, vmax)
    return baselines.lawnmower, (jnp.asarray(lane_state), vmax)


LOCALISING = "lawnmower, localising"  # the lawnmower's rounds after something was found


def _round_values(method, searcher, logb, finds=None, seg=None):
    """(controller name, EID values) of a round. The sweep ignores the EID and "fixed" keeps the
    prior's (both store the prior's for the figures); the lawnmower localises, steering up the EID
    of the targets it has found and not yet localised, while there are any (``baselines.Finds``,
    from the last round's measurements ``seg``)."""
    if method in ("sddp", "ddp", "greedy"):
        return method, searcher.eid_values(logb)
    if method == "lawnmower" and seg is not None:
        localised = np.asarray(bel.spread(logb, searcher.grid)) < searcher.settings.threshold
        active = finds.update(np.any(seg.z[:, :, 0] > 0.5, axis=0), localised)
        if active.any():
            return LOCALISING, searcher.eid_values(logb, active=active)
    return method, searcher.prior_eid


def _default_lane(sensor, problem) -> float:
    r = sensor.params.get("range")
    return float(2.0 * r) if r is not None else float(np.min(np.asarray(problem.basis.lengths)) / 8)


def run(
    searcher: Searcher,
    method: str,
    truth,
    seed: int = 0,
    decoy=None,
    confusion: float = 0.0,
    decoy_target: int = 0,
    u_init=None,
    progress=None,
) -> SearchResult:
    """One search by ``method`` against targets at ``truth`` (T, dim) (module docstring).

    ``progress``, when given, is called after every round with a dict: "method", "round" (from 1),
    "step" and "budget" (control steps executed and allowed), and for a planned method the round's
    plan: "iterations", "converged" and "seconds" (the first plan's include the compilation)."""
    choice(method, "method", METHODS)
    s, prob = searcher.settings, searcher.base
    truth = as_float_array(truth, "targets", ndim=2)
    if truth.shape != (searcher.n_targets, searcher.grid.lengths.shape[0]):
        raise ValueError(
            f"targets: expected {searcher.n_targets} positions of {searcher.grid.lengths.shape[0]} "
            f"coordinates, got shape {truth.shape}"
        )
    if method in ("lawnmower", "greedy"):
        baselines.check_velocity_robot(prob)
    world = _world(truth, decoy, confusion, decoy_target, truth.shape[1])
    key = jax.random.PRNGKey(int(seed))
    x = jnp.asarray(prob.x0)
    logb = searcher.prior
    N, R = prob.horizon, s.replan_every
    u_guess = np.full((N, prob.control_dim), 0.05) if u_init is None else np.asarray(u_init, float)
    waypoints = None
    if method == "lawnmower":
        lane = s.lane or _default_lane(searcher.sensor, prob)
        waypoints = baselines.lawnmower_waypoints(prob.basis.lengths, lane, np.asarray(x)[list(prob.agent_explored[0])])
    cstate = jnp.asarray(0)
    segments, replans, beliefs, eids = [], [], [logb], []
    plans = _Plans(prob.basis.size)
    executed = np.zeros(prob.basis.size)  # sum of G(chi) dt along the executed path (``memory``)
    visits = []  # G(chi) of every executed step, segment by segment
    explored = list(prob.agent_explored[0])
    localised, k, sol, localising = None, 0, None, 0
    finds = baselines.Finds(searcher.n_targets)
    while k < s.budget and localised is None:
        steering, values = _round_values(method, searcher, logb, finds, segments[-1] if segments else None)
        if method in PLANNED:
            planning = memory.with_memory(eidmod.with_density(prob, values, x), executed, k * prob.dt)
            guess = u_guess if sol is None else _warm_start(planning, sol, R)
            t = time.perf_counter()
            sol = solve(
                planning,
                guess,
                method="ddp" if method == "ddp" else "sddp",
                max_iterations=s.max_iterations,
                tolerance=s.tolerance,
            )
            plans.add(sol, planning, k * prob.dt, time.perf_counter() - t)
            cstate = jnp.asarray(0)
        controller, params = _controller(steering, searcher, values, sol, waypoints)
        localising += steering == LOCALISING
        x, logb, cstate, seg = run_segment(
            prob, searcher.sensor, searcher.grid, world, controller, params, cstate, x, logb, key, k, R
        )
        seg = jax.tree_util.tree_map(np.asarray, seg)
        visits.append(memory.basis_values(prob.basis, seg.states[:, explored]))
        executed = executed + visits[-1].sum(axis=0) * prob.dt
        replans.append(k)
        eids.append(values.ravel())
        beliefs.append(logb)
        segments.append(seg)
        done = np.flatnonzero(np.all(seg.spread < s.threshold, axis=1))
        if done.size:
            localised = k + int(done[0]) + 1
        k += R
        if progress is not None:
            planned = (
                {}
                if method not in PLANNED
                else {
                    "iterations": plans.iterations[-1],
                    "converged": plans.status[-1] == int(Status.CONVERGED),
                    "seconds": plans.last_seconds,
                }
            )
            progress({"method": method, "round": len(replans), "step": min(k, s.budget), "budget": s.budget, **planned})
    result = _result(
        searcher, method, truth, decoy, segments, x, replans, beliefs, eids, localised, plans, np.concatenate(visits)
    )
    return dataclasses.replace(result, localising_rounds=int(localising))


def _warm_start(planning, previous, executed_steps: int):
    """The previous plan's closed loop (gains on the sensor states) from the measured state,
    shifted by the executed steps and padded with its last input."""
    nx = planning.sensor_dim
    K = np.asarray(previous.K).copy()
    K[:, :, nx:] = 0.0  # the policy the robot ran reads the sensor states only
    xs, us = np.asarray(previous.x), np.asarray(previous.u)
    return np.asarray(
        closed_loop_guess(
            planning,
            shifted(xs, executed_steps, xs[-1]),
            shifted(us, executed_steps, us[-1]),
            shifted(K, executed_steps, np.zeros_like(K[0])),
        )
    )


class _Plans:
    """Every plan's status, iterations, starting z and predicted whole-path metric."""

    def __init__(self, size: int):
        self.size, self.status, self.iterations, self.z0, self.metric = size, [], [], [], []
        self.seconds = self.last_seconds = 0.0

    def add(self, sol, planning, elapsed: float, seconds: float) -> None:
        self.status.append(
            int(
                sol.result if sol.result is not None else (Status.CONVERGED if sol.converged else Status.MAX_ITERATIONS)
            )
        )
        self.iterations.append(int(sol.iterations))
        self.z0.append(np.asarray(planning.initial_state)[planning.sensor_dim :])
        self.metric.append(memory.planned_metric(planning, sol.x[-1], elapsed))
        self.seconds += seconds
        self.last_seconds = seconds

    def arrays(self) -> dict:
        return {
            "plan_status": np.asarray(self.status, dtype=np.int64),
            "plan_iterations": np.asarray(self.iterations, dtype=np.int64),
            "plan_z0": np.asarray(self.z0, dtype=float).reshape(-1, self.size),
            "plan_metric": np.asarray(self.metric, dtype=float),
        }


def _result(
    searcher, method, truth, decoy, segments, x_end, replans, beliefs, eids, localised, plans, visits
) -> SearchResult:
    s, prob = searcher.settings, searcher.base
    cat = lambda name: np.concatenate([getattr(seg, name) for seg in segments])
    steps = min(localised if localised is not None else s.budget, sum(seg.controls.shape[0] for seg in segments))
    prior = np.asarray(searcher.prior)
    mean0, _ = bel.mean_and_cov(searcher.prior, searcher.grid)
    first = lambda fn: np.asarray(fn)[None]
    entropy = np.concatenate([first(bel.entropy(prior)), cat("entropy")])[: steps + 1]
    spread = np.concatenate([first(bel.spread(prior, searcher.grid)), cat("spread")])[: steps + 1]
    estimate = np.concatenate([first(mean0), cat("mean")])[: steps + 1]
    path = np.concatenate([cat("states"), np.asarray(x_end)[None]])
    path = path[: steps + 1] if steps < path.shape[0] - 1 else path
    error = np.linalg.norm(estimate - truth[None], axis=-1)
    success = localised is not None and localised <= s.budget and bool(np.all(error[localised] < s.radius))
    ttl = localised * prob.dt if localised is not None and localised <= s.budget else np.inf
    visits, last_eid = visits[:steps], eids[-1].reshape(s.eid_grid)  # the steps the search spent
    return SearchResult(
        method=method,
        truth=np.asarray(truth),
        decoy=None if decoy is None else np.asarray(decoy),
        path=path,
        controls=cat("controls")[:steps],
        measurements=cat("z")[:steps],
        entropy=entropy,
        spread=spread,
        error=error,
        estimate=estimate,
        replan_steps=np.asarray(replans),
        beliefs=np.stack([np.asarray(b) for b in beliefs]),
        eids=np.stack(eids),
        localised_step=localised if localised is not None and localised <= s.budget else None,
        success=success,
        time_to_localise=float(ttl),
        dt=prob.dt,
        solves=len(plans.status),
        solve_seconds=plans.seconds,
        not_converged=int(sum(c != Status.CONVERGED for c in plans.status)),
        **plans.arrays(),
        ergodic_metric=memory.path_metric(prob.basis, visits, memory.phi_of(prob.basis, last_eid)),
        prior_metric=memory.path_metric(prob.basis, visits, np.asarray(prob.phi)),
    )


def search(
    problem,
    sensor,
    targets_or_prior,
    replan_every: int,
    method: str = "sddp",
    *,
    budget: int | None = None,
    threshold: float = 0.25,
    success_radius: float | None = None,
    grid=(40, 40),
    eid_grid=(20, 20),
    eid: str = "fisher",
    seed: int = 0,
    decoy=None,
    confusion: float = 0.0,
    decoy_target: int = 0,
    max_iterations: int = 50,
    tolerance: float = 1e-6,
    lane: float | None = None,
    u_init=None,
) -> SearchResult:
    """Search for hidden targets with ``sensor`` by ergodic exploration of the EID, re-planned from measurements.

    Args:
        problem: an :class:`~ergodic_sddp.ErgodicProblem`: the robot, the domain and basis, the
            costs, the planning horizon (its density is replaced by the EID).
        sensor: a :class:`~ergodic_sddp.target_search.Sensor`.
        targets_or_prior: (T, dim) true target positions (the prior is then uniform), or a list
            of T densities (anything with ``.pdf``), the prior per target, from which the true
            positions are drawn with ``seed``.
        replan_every: control steps between plans (<= the problem's horizon).
        method: "sddp" (default), "ddp", "fixed" (phi stays the prior's EID), "lawnmower" or "greedy".
        budget: control steps before the search gives up (default 4 horizons).
        threshold: a target is localised when its belief's largest std is below this (domain units).
        success_radius: the estimate must be this close to the truth (default 3 * threshold).
        grid, eid_grid: cells per axis of the beliefs and of the EID.
        eid: "fisher" or "entropy" (``eid`` module).
        seed: the robot's and the sensor's random numbers.
        decoy, confusion, decoy_target: a decoy position that target ``decoy_target``'s
            measurements come from with probability ``confusion`` each step.
        max_iterations, tolerance: settings of every plan.
        lane: the lawnmower's lane spacing (domain units; default twice the sensor's range).
        u_init: (N, p) the first plan's initial guess (default: the library's own).

    Returns:
        a :class:`SearchResult`.

    Raises:
        TypeError: ``problem`` is not an :class:`~ergodic_sddp.ErgodicProblem`, or a setting of the
            wrong type.
        ValueError: a problem with several agents, ``replan_every`` beyond the planning horizon, a
            setting out of range (budget, threshold, grids, ``eid``, ``method``, ...), or a search whose
            work (steps x targets x cells) passes the bounds of ``core.resources``; each message names
            the parameter.
    """
    if not hasattr(problem, "basis"):  # before the default budget reads its horizon
        raise TypeError("problem: expected an ergodic_sddp.ErgodicProblem")
    if budget is None:
        budget = 4 * problem.horizon
    settings = SearchSettings(
        replan_every=replan_every,
        budget=budget,
        threshold=threshold,
        success_radius=success_radius,
        grid=tuple(grid),
        eid_grid=tuple(eid_grid),
        eid=eid,
        max_iterations=max_iterations,
        tolerance=tolerance,
        lane=lane,
    )
    prior = None
    if isinstance(targets_or_prior, (list, tuple)) and targets_or_prior and hasattr(targets_or_prior[0], "pdf"):
        prior = list(targets_or_prior)
    searcher = Searcher(
        problem,
        sensor,
        settings,
        prior=prior,
        n_targets=1 if prior is not None else len(np.atleast_2d(targets_or_prior)),
    )
    truth = searcher.draw_truth(np.random.default_rng(int(seed))) if prior is not None else targets_or_prior
    return run(
        searcher, method, truth, seed=seed, decoy=decoy, confusion=confusion, decoy_target=decoy_target, u_init=u_init
    )
