"""``ergodic-sddp bench --sweep``: throughput of ``ergodic-sddp sweep`` (the numbers in BENCHMARKS.md).

1. Points per minute for the sweep file given to ``--sweep`` (default ``examples/sweep_noise_spread.toml``,
   48 points, 16 solves; run from the repository root), each run in a
   fresh output folder on a fresh LocalCluster (worker start and compilation included), with 1 and
   2 workers, tasks of one problem (``--batch 1``) and of up to 8 (``--batch 8``: batched by
   ``es.solve_many`` when the library has it, else solved one by one inside the task).
2. Dask's overhead per task: the same small point (K = 4, N = 20, 16 rollouts) run M times by
   ``solve_points`` in a plain loop here and as M tasks on a warm 1-worker LocalCluster.
"""
from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

from . import sweep, sweep_file

SMALL_POINT = {
    "domain": {"lengths": [10.0, 10.0], "K": 4},
    "density": {"type": "gaussian", "mean": [5.0, 5.0], "cov": [[1.0, 0.0], [0.0, 1.0]]},
    "dynamics": {"model": "unicycle"}, "noise": {"sigma": 0.2}, "horizon": {"T": 1.0, "dt": 0.05},
    "initial": {"x0": [8.0, 8.0, 0.0, 1.57]}, "solver": {"max_iterations": 40, "guess": [0.05, 0.1]},
}


def points_per_minute(example: Path, workers: int, batch: int, log) -> dict:
    spec = sweep_file.load(example)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        summary = sweep.run_sweep(spec, Path(tmp) / "out", workers=workers, batch=batch, progress=False,
                                  log=lambda m: None)
        wall = time.perf_counter() - t
    rate = summary["ran"] / wall * 60
    log(f"  {workers} worker(s), --batch {batch}: {summary['ran']} points in {wall:.1f} s = {rate:.1f} points/min")
    return {"workers": workers, "batch": batch, "points": summary["ran"], "failed": summary["failed"],
            "wall_seconds": wall, "points_per_minute": rate}


def dask_overhead(tasks: int, log) -> dict:
    from distributed import Client, LocalCluster
    item = {"key": "bench", "raw": SMALL_POINT, "rollouts": 16, "seed": 0}
    sweep.solve_points([item], ".")  # compile here
    t = time.perf_counter()
    for _ in range(tasks):
        sweep.solve_points([item], ".")
    loop = time.perf_counter() - t
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None,
                      env=sweep.worker_environment(1)) as cluster, Client(cluster) as client:
        client.submit(sweep.solve_points, [item], ".", pure=False).result()  # compile there
        t = time.perf_counter()
        futures = [client.submit(sweep.solve_points, [item], ".", pure=False) for _ in range(tasks)]
        client.gather(futures)
        dask = time.perf_counter() - t
        t = time.perf_counter()
        client.gather(client.map(len, [[i] for i in range(tasks)], pure=False))
        empty = time.perf_counter() - t
    per_task = (dask - loop) / tasks
    log(f"  {tasks} small points: plain loop {loop / tasks * 1e3:.1f} ms each, on Dask {dask / tasks * 1e3:.1f} ms "
        f"each: overhead {per_task * 1e3:.1f} ms per task (an empty task: {empty / tasks * 1e3:.2f} ms)")
    return {"tasks": tasks, "loop_ms": loop / tasks * 1e3, "dask_ms": dask / tasks * 1e3,
            "overhead_ms": per_task * 1e3, "empty_task_ms": empty / tasks * 1e3}


def main(args) -> int:
    log = lambda m: print(m, flush=True)
    log(f"sweep benchmarks ({os.cpu_count()} cpus)")
    example = Path(args.sweep)
    log(f"1. {example}: fresh cluster and folder each run, compilation included")
    runs = [points_per_minute(example, w, b, log) for w, b in ((1, 1), (2, 1), (2, 8))]
    log("2. Dask overhead per task")
    overhead = dask_overhead(40, log)
    result = {"date": time.strftime("%Y-%m-%d"), "cpus": os.cpu_count(), "example": str(example),
              "runs": runs, "overhead": overhead}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
        log(f"wrote {args.json}")
    return 0
