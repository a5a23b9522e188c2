"""``python -m benchmarks.bench --sweep``: throughput of ``ergodic-sddp sweep`` (the numbers in BENCHMARKS.md).

1. Points per minute for the sweep file given to ``--sweep`` (default ``examples/sweeps/noise_spread.toml``,
   48 points, 16 solves; run from the repository root), each run in a
   fresh output folder on a fresh LocalCluster (worker start and compilation included), with 1 and
   2 workers, tasks of one problem (``--batch 1``) and of up to 8 (``--batch 8``: batched by
   ``es.solve_many`` when the library has it, else solved one by one inside the task).
2. Dask's overhead per task: the same small point (K = 4, N = 20, 16 rollouts) run M times by
   ``solve_points`` in a plain loop here and as M tasks on a warm 1-worker LocalCluster, in
   alternating rounds; and the round trip of an empty task.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from ergodic_sddp.apps import dask_cluster, sweep
from ergodic_sddp.apps.sweep_worker import solve_points

from ergodic_sddp.core.checks import ParameterError
from ergodic_sddp.io import sweep_file

SMALL_POINT = {
    "domain": {"lengths": [10.0, 10.0], "K": 4},
    "density": {"type": "gaussian", "mean": [5.0, 5.0], "cov": [[1.0, 0.0], [0.0, 1.0]]},
    "dynamics": {"model": "unicycle"},
    "noise": {"sigma": 0.2},
    "horizon": {"T": 1.0, "dt": 0.05},
    "initial": {"x0": [8.0, 8.0, 0.0, 1.57]},
    "solver": {"max_iterations": 40, "guess": [0.05, 0.1]},
}


def points_per_minute(example: Path, workers: int, batch: int, log) -> dict:
    spec = sweep_file.load(example)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        summary = sweep.run_sweep(
            spec, Path(tmp) / "out", workers=workers, batch=batch, progress=False, log=lambda m: None
        )
        wall = time.perf_counter() - t
    rate = summary["ran"] / wall * 60
    log(f"  {workers} worker(s), --batch {batch}: {summary['ran']} points in {wall:.1f} s = {rate:.1f} points/min")
    return {
        "workers": workers,
        "batch": batch,
        "points": summary["ran"],
        "failed": summary["failed"],
        "wall_seconds": wall,
        "points_per_minute": rate,
    }


def dask_overhead(tasks: int, rounds: int, log) -> dict:
    """Per-point time of the same small point in a plain loop here and as Dask tasks on a warm
    1-worker cluster, in alternating rounds (medians), and the round trip of an empty task."""
    from distributed import Client

    item = {"key": "bench", "raw": SMALL_POINT, "rollouts": 16, "seed": 0}
    solve_points([item], ".")  # compile here
    loop, dask = [], []
    with dask_cluster.local_cluster(1, dashboard_address=None) as cluster, Client(cluster) as client:
        client.submit(solve_points, [item], ".", pure=False).result()  # compile there
        for _ in range(rounds):
            t = time.perf_counter()
            for _ in range(tasks):
                solve_points([item], ".")
            loop.append((time.perf_counter() - t) / tasks)
            t = time.perf_counter()
            client.gather([client.submit(solve_points, [item], ".", pure=False) for _ in range(tasks)])
            dask.append((time.perf_counter() - t) / tasks)
        t = time.perf_counter()
        client.gather(client.map(len, [[i] for i in range(200)], pure=False))
        empty = (time.perf_counter() - t) / 200
    loop_ms, dask_ms = float(np.median(loop)) * 1e3, float(np.median(dask)) * 1e3
    log(
        f"  small point (K = 4, N = 20, 16 rollouts), median of {rounds} alternating rounds of {tasks}: plain loop "
        f"{loop_ms:.1f} ms, on Dask {dask_ms:.1f} ms per point (difference {dask_ms - loop_ms:.1f} ms); "
        f"an empty task: {empty * 1e3:.2f} ms"
    )
    return {
        "tasks": tasks,
        "rounds": rounds,
        "loop_ms": loop_ms,
        "dask_ms": dask_ms,
        "overhead_ms": dask_ms - loop_ms,
        "empty_task_ms": empty * 1e3,
        "loop_rounds_ms": [v * 1e3 for v in loop],
        "dask_rounds_ms": [v * 1e3 for v in dask],
    }


def main(args) -> int:
    log = lambda m: print(m, flush=True)
    example = Path(args.sweep)
    try:  # a file that cannot be a sweep is refused in one line before anything is printed or started
        sweep_file.load(example)
    except ValueError as exc:
        raise ParameterError("--sweep", str(exc)) from None
    log(f"sweep benchmarks ({os.cpu_count()} cpus)")
    log(f"1. {example}: fresh cluster and folder each run, compilation included")
    runs = [points_per_minute(example, w, b, log) for w, b in ((1, 1), (2, 1), (2, 8))]
    log("2. Dask overhead per task")
    overhead = dask_overhead(10, 3, log)
    result = {
        "date": time.strftime("%Y-%m-%d"),
        "cpus": os.cpu_count(),
        "example": str(example),
        "runs": runs,
        "overhead": overhead,
    }
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
        log(f"wrote {args.json}")
    return 0
