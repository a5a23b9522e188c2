"""``ergodic-sddp sweep FILE --out DIR``: the points of a sweep file solved on Dask distributed.

The client (this process) validates the sweep file, skips the points already finished in DIR,
groups the rest into tasks (:mod:`.sweep_tasks`) and submits them to a Dask cluster
(:mod:`.dask_cluster`); each task solves its points on a worker (:mod:`.sweep_worker`) and the
client stores every point as its task ends (:mod:`ergodic_sddp.io.sweep_records`, which gives
the folder's layout).

Resume: a rerun, even of an edited sweep file, skips every point already in DIR/points. A point
that raises is recorded with a one-line error (status "error") and the sweep goes on;
``--retry-failed`` runs such points again. A worker that dies has its task re-run by the
scheduler on another worker; a task whose workers keep dying is split into single points, and a
single point that kills its worker three times is recorded as an error.
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
from pathlib import Path

from ..core.checks import one_line
from ..core.resources import check_workers
from ..io import sweep_file
from ..io.store import Folder
from ..io.sweep_records import error_result, finished, store_result, table_rows, write_manifest, write_table
from .dask_cluster import connect, dashboard_link, quiet_dask
from .sweep_tasks import make_tasks, payload
from .sweep_worker import solve_points


def run_sweep(
    sweep,
    out,
    workers: int | None = None,
    scheduler: str | None = None,
    batch: int | None = None,
    retry_failed: bool = False,
    progress: bool = True,
    log=print,
    point_timeout: float = sweep_file.DEFAULT_POINT_TIMEOUT,
) -> dict:
    """Solve every unfinished point of ``sweep`` on Dask and write DIR (see the module docstring)."""
    # A store folder (store.Folder): only a new, empty or earlier sweep folder is used, one
    # process at a time, and the temporary files of a killed run are removed.
    with Folder.open(out, "sweep", label="--out") as folder:
        return _run_sweep(sweep, folder, workers, scheduler, batch, retry_failed, progress, log, point_timeout)


def _run_sweep(sweep, folder, workers, scheduler, batch, retry_failed, progress, log, point_timeout) -> dict:
    from .runs import mark_untracked

    folder.subfolder("points")
    write_manifest(folder, sweep)
    folder.adopt(mark_untracked(folder.path))
    done = finished(folder.path, sweep.points, retry_failed, log=log)
    todo = [p for p in sweep.points if p.key not in done]
    log(f"{len(sweep.points)} points: {len(done)} finished before, {len(todo)} to run")
    start = time.perf_counter()
    if todo and (notice := compile_notice(todo)):
        log(notice)
    if todo:
        if batch is None:
            # one point per task unless asked (--batch): on the CPU solve_many solves in turn anyway,
            # and one point per task spreads the points over the workers
            batch = 1
        client, cluster = connect(workers, scheduler)
        try:
            n_workers = len(client.scheduler_info().get("workers", {})) or (workers or 1)
            link = dashboard_link(client, local=cluster is not None)
            log(f"Dask: {n_workers} workers" + (f", dashboard {link}" if link else ""))
            first = _run_tasks(client, make_tasks(todo, batch, n_workers), sweep, folder, progress, point_timeout)
            from . import startup

            for d in point_shapes(todo).values():  # compiled now: the next sweep's notice says cached
                startup.remember(d, first)
        except KeyboardInterrupt:
            quiet_dask()  # the cluster is closed under running work: Dask logs that as errors
            raise
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    write_table(folder, sweep)
    rows = table_rows(folder.path, sweep)
    failed = [r for r in rows if r["status"] == "error"]
    unconverged = [r for r in rows if r["status"] != "error" and not r["converged"]]
    return {
        "points": len(sweep.points),
        "ran": len(todo),
        "failed": len(failed),
        "unconverged": len(unconverged),
        "unconverged_statuses": sorted({str(r["status"]) for r in unconverged}),
        "wall_seconds": time.perf_counter() - start,
    }


def point_shapes(points) -> dict:
    """{solver shape key: a checked description of that shape} of the sweep's points."""
    from ..io.problem_description import describe
    from . import startup

    shapes: dict = {}
    for p in points:
        try:
            d = describe(p.raw)
        except ValueError:  # the point's own error is recorded when it runs
            continue
        shapes.setdefault(startup.shape_key(d), d)
    return shapes


def compile_notice(points) -> str | None:
    """What the workers do before the first point finishes: compile the solver for each shape of
    the points that this machine has not compiled (``startup``), None when every shape is cached."""
    from ..core import compile_cache
    from . import startup

    shapes = point_shapes(points)
    new = [d for key, d in shapes.items() if not compile_cache.compiled_before(key)]
    if not new:
        return None
    first = startup.first_line(new[0])
    count = f"{len(new)} shapes" if len(new) > 1 else "these shapes"
    return (
        first.replace("for these shapes", f"for {count}", 1) + " per worker, before its first point finishes "
        "(the bar counts finished points)"
    )


def _run_tasks(client, tasks: list, sweep, folder, progress: bool, point_timeout: float) -> float | None:
    """Submit the tasks and store each point as its task ends; the seconds until the first task
    finished (compile included; None when none did). A task running longer than
    ``point_timeout`` seconds per point is cancelled, its points are recorded as timed out, and its
    worker is restarted (a stuck solve holds its thread: only a new process frees it)."""
    from distributed import wait
    from tqdm import tqdm

    base_dir = str(sweep.base_dir.resolve())
    pending: dict = {}
    started: dict = {}

    def submit(task):
        fut = client.submit(solve_points, [payload(p) for p in task], base_dir, pure=False)
        pending[fut] = task

    for t in tasks:
        submit(t)
    bar = tqdm(
        total=sum(len(t) for t in tasks),
        unit="point",
        disable=not progress,
        file=sys.stderr,
        postfix="compiling, solving",
    )
    last_table = submitted = time.monotonic()
    first = None
    try:
        while pending:
            try:
                done = wait(list(pending), timeout=2.0, return_when="FIRST_COMPLETED").done
            except TimeoutError:
                done = set()
            for fut in done:
                task = pending.pop(fut)
                started.pop(fut.key, None)
                results = _task_results(fut, task, submit)
                if results is not None:
                    for p, result in zip(task, results):
                        store_result(folder, p, result)
                    bar.update(len(task))
                    if first is None:
                        first = time.monotonic() - submitted
                        bar.set_postfix_str("solving")
            for fut, task, worker in _overdue(client, pending, started, point_timeout):
                pending.pop(fut)
                fut.cancel()
                message = f"timed out: still running after {point_timeout:g} s per point (--point-timeout)"
                for p in task:
                    store_result(folder, p, error_result(payload(p), message, worker))
                bar.update(len(task))
                with contextlib.suppress(Exception):  # a worker without a nanny cannot restart: it is left
                    client.restart_workers([worker], raise_for_error=False)
            if time.monotonic() - last_table > 5.0:
                write_table(folder, sweep)
                last_table = time.monotonic()
    finally:
        bar.close()
    return first


def _task_results(fut, task, submit):
    """The results of a finished task; None when it failed as a whole and its points were
    resubmitted one by one (to find the point at fault)."""
    try:
        return fut.result()
    except Exception as exc:  # noqa: BLE001  (KilledWorker and the like)
        if len(task) > 1:
            for p in task:
                submit([p])
            return None
        return [error_result(payload(task[0]), f"the task failed: {one_line(exc)}", None)]


def _overdue(client, pending: dict, started: dict, point_timeout: float) -> list:
    """(future, task, worker) of the tasks running past their time. A task's clock starts when the
    scheduler first shows it processing on a worker (queued tasks are not charged)."""
    now = time.monotonic()
    try:
        processing = client.processing()
    except Exception:  # noqa: BLE001  (a scheduler that does not answer: checked again next tick)
        return []
    where = {key: worker for worker, keys in processing.items() for key in keys}
    overdue = []
    for fut, task in pending.items():
        if fut.key in where:
            began = started.setdefault(fut.key, (now, where[fut.key]))
            if now - began[0] > point_timeout * len(task):
                overdue.append((fut, task, began[1]))
    return overdue


# --- CLI ------------------------------------------------------------------------------------
def what_is_kept(out: Path) -> str:
    """What a stopped sweep leaves in ``out``, in words that are true: it may have stopped while
    it still read and checked its points, before the folder existed."""
    points = Path(out) / "points"
    if not points.is_dir() or points.is_symlink():
        return f"no point was solved ({points} does not exist yet); rerun the same command to start"
    if not any(points.glob("*.json")):  # a point is kept once its record is written
        return f"no point had finished ({points} holds none yet); rerun the same command to start"
    return f"finished points are kept in {points}; rerun the same command to continue"


def main(args) -> int:
    try:
        for name in ("workers", "batch"):
            value = getattr(args, name)
            if value is not None and value < 1:
                raise ValueError(f"--{name}: must be >= 1, got {value}")
        if args.workers is not None:
            check_workers(args.workers)
        if not args.point_timeout > 0 or not math.isfinite(args.point_timeout):
            raise ValueError(f"--point-timeout: must be a finite number of seconds > 0, got {args.point_timeout}")
        sweep = sweep_file.load(args.file, rollouts=args.rollouts)
        summary = run_sweep(
            sweep,
            args.out,
            workers=args.workers,
            scheduler=args.scheduler,
            batch=args.batch,
            retry_failed=args.retry_failed,
            progress=not args.no_progress,
            point_timeout=args.point_timeout,
        )
    except (ValueError, OSError) as exc:  # SweepFileError and ProblemFileError are ValueErrors
        from .check import report

        report(exc)  # several broken rules: a line each, as check prints them
        return 2
    except KeyboardInterrupt:
        print(f"\ninterrupted: {what_is_kept(args.out)}", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001  (the cluster went away, a scheduler refused...: one line)
        print(f"error: the sweep stopped ({one_line(exc)}); {what_is_kept(args.out)}", file=sys.stderr)
        return 1
    print(f"results in {args.out}/table.csv ({summary['ran']} points run in {summary['wall_seconds']:.1f} s)")
    if summary["unconverged"]:
        print(
            f"warning: {summary['unconverged']} of {summary['points']} points did not converge "
            f"({', '.join(summary['unconverged_statuses'])}): see the converged and status columns of "
            f"{args.out}/table.csv; the sweep figure marks them",
            file=sys.stderr,
        )
    if summary["failed"]:
        print(
            f"error: {summary['failed']} of {summary['points']} points failed (their one-line errors are in "
            f"the error column of {args.out}/table.csv)",
            file=sys.stderr,
        )
        return 1
    return 0
