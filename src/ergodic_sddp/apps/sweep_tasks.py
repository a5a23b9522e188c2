"""A sweep's points grouped into Dask tasks, and what travels to a worker for each point.

Points that differ only in ``montecarlo.*`` share one solve. Problems whose raw TOML has the same
shape signature go into one task (up to ``--batch``); the worker checks exactly which of them
share shapes and functions before solving them together (:mod:`.sweep_worker`).
"""

from __future__ import annotations

import json
import math

import numpy as np

from ..io import sweep_file


def shape_signature(value):
    """The raw TOML with every float replaced by its type and every list by its shape: a cheap
    guess at which problems share shapes (the worker checks exactly before batching)."""
    if isinstance(value, dict):
        return {k: (v if k in ("horizon", "solver") else shape_signature(v)) for k, v in value.items()}
    if isinstance(value, list):
        return (
            [shape_signature(v) for v in value]
            if any(isinstance(v, (dict, str)) for v in value)
            else list(np.shape(np.asarray(value, dtype=object)))
        )
    if isinstance(value, float):
        return "float"
    return value


def make_tasks(points: list, batch: int, n_workers: int) -> list[list]:
    """Lists of points, one per task. The points of one problem (other seeds or rollouts) always
    share a task, so it is solved once; problems of one shape share a task up to ``batch`` of them,
    fewer when that would leave workers idle."""
    by_problem: dict = {}
    for p in points:
        by_problem.setdefault(sweep_file.point_key(p.raw, 0, 0), []).append(p)
    by_shape: dict = {}
    for group in by_problem.values():
        sig = json.dumps(shape_signature(group[0].raw), sort_keys=True)
        by_shape.setdefault(sig, []).append(group)
    tasks = []
    for groups in by_shape.values():
        size = max(1, min(batch, math.ceil(len(groups) / max(n_workers, 1))))
        for start in range(0, len(groups), size):
            tasks.append([p for g in groups[start : start + size] for p in g])
    return tasks


def payload(point) -> dict:
    return {"key": point.key, "raw": point.raw, "rollouts": point.rollouts, "seed": point.seed}
