"""What a Dask worker runs for a sweep: build each point's problem, solve, simulate, send back.

A worker builds each point's problem from its TOML dictionary (problems never travel: user
functions need not pickle), solves it, runs its Monte Carlo and sends back numbers and arrays;
the client alone writes files (:mod:`ergodic_sddp.io.sweep_records`), so workers need no shared
file system (only the files the base problem names, such as an image map, at the same path).
Problems that really share shapes and functions are solved together by ``es.solve_many``.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from ..core.checks import one_line
from ..core.compile_cache import enable_compile_cache
from ..io import sweep_file
from ..io.sweep_records import error_result


def worker_name() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        import socket

        return f"{socket.gethostname()}:{os.getpid()}"


def _solve_one(loaded):
    import ergodic_sddp as es

    return es.solve(loaded.problem, loaded.initial_guess(), method=loaded.method, options=loaded.options)


def _batch_signature(loaded):
    """Problems with equal signatures share shapes, functions and solver settings: one batched solve."""
    import jax

    leaves, treedef = jax.tree_util.tree_flatten(loaded.problem)
    shapes = tuple((np.shape(leaf), str(np.asarray(leaf).dtype)) for leaf in leaves)
    return treedef, shapes, (loaded.method, loaded.options)


def solve_all(loadeds: list) -> list:
    """Solutions of the problems (an exception object in place of a solve that raised).

    Problems sharing a batch signature go to ``es.solve_many``; if it raises, each is solved
    alone so that one bad problem cannot fail its neighbours."""
    import jax
    from ..solver.driver import solve_many

    groups: dict = {}
    for i, loaded in enumerate(loadeds):
        groups.setdefault(_batch_signature(loaded), []).append(i)
    out: list = [None] * len(loadeds)
    for (_, _, (method, options)), idx in groups.items():
        if len(idx) > 1:
            try:
                # in turn: the cluster's workers already share the cores (threads would oversubscribe them)
                sols = solve_many(
                    [loadeds[i].problem for i in idx],
                    [loadeds[i].initial_guess() for i in idx],
                    method=method,
                    options=options,
                    strategy="loop" if jax.default_backend() == "cpu" else "auto",
                )
                for i, sol in zip(idx, sols):
                    out[i] = sol
                continue
            except Exception:  # noqa: BLE001  (fall back: the single solves say which problem is at fault)
                pass
        for i in idx:
            try:
                out[i] = _solve_one(loadeds[i])
            except Exception as exc:  # noqa: BLE001  (recorded as the point's error)
                out[i] = exc
    return out


def _evaluate(loaded, sol, rollouts: int, seed: int) -> tuple[dict, dict]:
    """The result row of a solved point and its arrays (Monte Carlo included)."""
    import ergodic_sddp as es

    prob = loaded.problem
    row = {
        "status": sol.status,
        "error": None,
        "converged": bool(sol.converged),
        "iterations": int(sol.iterations),
        "solve_seconds": float(sol.solve_seconds),
        "nominal_ergodic_cost": _finite(prob.ergodic_cost_along(sol.x)),
        "nominal_ergodic_metric": _finite(prob.ergodic_metric_along(sol.x)),
        "nominal_cost": _finite(sol.cost),
        "expected_cost": _finite(sol.expected_cost),
        "rollouts": rollouts,
        "seed": seed,
        "ergodic_cost_mean": None,
        "ergodic_cost_std": None,
        "ergodic_cost_median": None,
        "cost_mean": None,
        "diverged": None,
    }
    arrays = {"x": np.asarray(sol.x), "u": np.asarray(sol.u), "K": np.asarray(sol.K)}
    if rollouts:
        mc = es.simulate(prob, sol, rollouts, seed=seed, store_states=False)
        ergodic, cost = mc.summary(mc.ergodic_cost), mc.summary(mc.cost)
        row.update(
            ergodic_cost_mean=ergodic["mean"],
            ergodic_cost_std=ergodic["std"],
            ergodic_cost_median=ergodic["median"],
            cost_mean=cost["mean"],
            diverged=int(mc.diverged.sum()),
        )
        arrays.update(
            mc_ergodic_cost=np.asarray(mc.ergodic_cost),
            mc_cost=np.asarray(mc.cost),
            mc_diverged=np.asarray(mc.diverged),
        )
    return row, arrays


def _finite(v):
    v = float(v)
    return v if math.isfinite(v) else None


def solve_points(items: list, base_dir: str) -> list:
    """The Dask task: solve and simulate a few points (dicts with key, raw, rollouts, seed).

    Returns one result per point: {"key", "row", "arrays"}; a point that raises gets an error row
    instead, so a task never fails because of one point."""
    from ..io import problem_file

    enable_compile_cache()  # in the worker process: its programs load from the machine's cache
    worker = worker_name()
    results: dict[str, dict] = {}
    loadeds: list = []
    where: dict[str, int] = {}
    for item in items:
        problem_key = sweep_file.point_key(item["raw"], 0, 0)
        try:
            if problem_key not in where:
                where[problem_key] = len(loadeds)
                loadeds.append(problem_file.parse(item["raw"], Path(base_dir)))
        except Exception as exc:  # noqa: BLE001
            where.pop(problem_key, None)
            results[item["key"]] = error_result(item, one_line(exc), worker)
    solutions = solve_all(loadeds)
    for item in items:
        if item["key"] in results:
            continue
        j = where[sweep_file.point_key(item["raw"], 0, 0)]
        sol = solutions[j]
        try:
            if isinstance(sol, BaseException):
                raise sol
            row, arrays = _evaluate(loadeds[j], sol, item["rollouts"], item["seed"])
            row.update(point=item["key"], worker=worker)
            results[item["key"]] = {"key": item["key"], "row": row, "arrays": arrays}
        except Exception as exc:  # noqa: BLE001
            results[item["key"]] = error_result(item, one_line(exc), worker)
    return [results[item["key"]] for item in items]
