"""``ergodic-sddp sweep FILE --out DIR``: the points of a sweep file solved on Dask distributed.

The client (this process) validates the sweep file, skips the points already finished in DIR,
groups the rest into tasks and submits them to a Dask cluster: a ``LocalCluster`` of N worker
processes by default, or an existing scheduler (``--scheduler tcp://host:8786``). A worker builds
each point's problem from its TOML dictionary (problems never travel: user functions need not
pickle), solves it (:func:`solve_points`), runs its Monte Carlo and sends back numbers and arrays;
the client alone writes files, so workers need no shared file system (only the files the base
problem names, such as an image map, at the same path).

Tasks. Points that differ only in ``montecarlo.*`` share one solve. Problems whose raw TOML has the
same shape signature go into one task (up to ``--batch``), and the worker solves those that really
share shapes and functions together with ``es.solve_many`` when the library has it, else one by one.

Folder layout (all files written atomically, so a kill at any moment leaves only whole files):

    DIR/sweep.json          the axes, the points (key, values, rollouts, seed) in the file's order
    DIR/points/KEY.npz      x, u, K of the solution; mc_ergodic_cost, mc_cost, mc_diverged per rollout
    DIR/points/KEY.json     the point's values, its full problem and its result row (written last:
                            a point counts as finished when its .json exists)
    DIR/table.csv           one row per point (swept keys first, named as in the file), + .parquet
                            when pyarrow is installed

Resume: KEY hashes the point's full problem with its rollouts and seed (sweep_file.point_key), so a
rerun, even of an edited sweep file, skips every point already in DIR/points. A point that raises is
recorded with a one-line error (status "error") and the sweep goes on; ``--retry-failed`` runs such
points again. A worker that dies has its task re-run by the scheduler on another worker; a task
whose workers keep dying is split into single points, and a single point that kills its worker
three times is recorded as an error.
"""
from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import re
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

from ..core.resources import MAX_SWEEP_POINTS, check_workers
from ..io import sweep_file
from ..io.store import Folder, StoreError, checked_path, npz_members, read_json
from ..core.compile_cache import enable_compile_cache

RESULT_COLUMNS = ("point", "status", "error", "converged", "iterations", "solve_seconds", "nominal_ergodic_cost",
                  "nominal_ergodic_metric", "nominal_cost", "expected_cost", "rollouts", "seed", "ergodic_cost_mean",
                  "ergodic_cost_std", "ergodic_cost_median", "cost_mean", "diverged", "worker")
# Records written before the ergodic cost had its own name called it "metric"; read under the new names.
RENAMED_COLUMNS = {"nominal_metric": "nominal_ergodic_cost", "metric_mean": "ergodic_cost_mean",
                   "metric_std": "ergodic_cost_std", "metric_median": "ergodic_cost_median"}
CONNECT_TIMEOUT = 30.0  # seconds for a --scheduler to answer
DEFAULT_POINT_TIMEOUT = 3600.0  # seconds per point: generous (a paper-size solve takes minutes)


# --- worker side ----------------------------------------------------------------------------
def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or "(no message)"
    return f"{type(exc).__name__}: {text}"[:500]


def _worker_name() -> str:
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
    out = [None] * len(loadeds)
    for (_, _, (method, options)), idx in groups.items():
        if len(idx) > 1:
            try:
                # in turn: the cluster's workers already share the cores (threads would oversubscribe them)
                sols = solve_many([loadeds[i].problem for i in idx], [loadeds[i].initial_guess() for i in idx],
                                  method=method, options=options,
                                  strategy="loop" if jax.default_backend() == "cpu" else "auto")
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
    row = {"status": sol.status, "error": None, "converged": bool(sol.converged), "iterations": int(sol.iterations),
           "solve_seconds": float(sol.solve_seconds), "nominal_ergodic_cost": _finite(prob.ergodic_cost_along(sol.x)),
           "nominal_ergodic_metric": _finite(prob.ergodic_metric_along(sol.x)),
           "nominal_cost": _finite(sol.cost), "expected_cost": _finite(sol.expected_cost),
           "rollouts": rollouts, "seed": seed, "ergodic_cost_mean": None, "ergodic_cost_std": None,
           "ergodic_cost_median": None,
           "cost_mean": None, "diverged": None}
    arrays = {"x": np.asarray(sol.x), "u": np.asarray(sol.u), "K": np.asarray(sol.K)}
    if rollouts:
        mc = es.simulate(prob, sol, rollouts, seed=seed, store_states=False)
        ergodic, cost = mc.summary(mc.ergodic_cost), mc.summary(mc.cost)
        row.update(ergodic_cost_mean=ergodic["mean"], ergodic_cost_std=ergodic["std"],
                   ergodic_cost_median=ergodic["median"],
                   cost_mean=cost["mean"], diverged=int(mc.diverged.sum()))
        arrays.update(mc_ergodic_cost=np.asarray(mc.ergodic_cost), mc_cost=np.asarray(mc.cost),
                      mc_diverged=np.asarray(mc.diverged))
    return row, arrays


def _finite(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _error_result(item: dict, message: str, worker: str | None) -> dict:
    row = {c: None for c in RESULT_COLUMNS}
    row.update(point=item["key"], status="error", error=message, rollouts=item["rollouts"], seed=item["seed"],
               worker=worker)
    return {"key": item["key"], "row": row, "arrays": None}


def solve_points(items: list, base_dir: str) -> list:
    """The Dask task: solve and simulate a few points (dicts with key, raw, rollouts, seed).

    Returns one result per point: {"key", "row", "arrays"}; a point that raises gets an error row
    instead, so a task never fails because of one point."""
    from ..io import problem_file
    enable_compile_cache()  # in the worker process: its programs load from the machine's cache
    worker = _worker_name()
    results, loadeds, where = {}, [], {}
    for item in items:
        problem_key = sweep_file.point_key(item["raw"], 0, 0)
        try:
            if problem_key not in where:
                where[problem_key] = len(loadeds)
                loadeds.append(problem_file.parse(item["raw"], Path(base_dir)))
        except Exception as exc:  # noqa: BLE001
            where.pop(problem_key, None)
            results[item["key"]] = _error_result(item, _one_line(exc), worker)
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
            results[item["key"]] = _error_result(item, _one_line(exc), worker)
    return [results[item["key"]] for item in items]


# --- client side: tasks ---------------------------------------------------------------------
def _shape_signature(value):
    """The raw TOML with every float replaced by its type and every list by its shape: a cheap
    guess at which problems share shapes (the worker checks exactly before batching)."""
    if isinstance(value, dict):
        return {k: (v if k in ("horizon", "solver") else _shape_signature(v)) for k, v in value.items()}
    if isinstance(value, list):
        return [_shape_signature(v) for v in value] if any(isinstance(v, (dict, str)) for v in value) \
            else list(np.shape(np.asarray(value, dtype=object)))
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
        sig = json.dumps(_shape_signature(group[0].raw), sort_keys=True)
        by_shape.setdefault(sig, []).append(group)
    tasks = []
    for groups in by_shape.values():
        size = max(1, min(batch, math.ceil(len(groups) / max(n_workers, 1))))
        for start in range(0, len(groups), size):
            tasks.append([p for g in groups[start:start + size] for p in g])
    return tasks


def _payload(point) -> dict:
    return {"key": point.key, "raw": point.raw, "rollouts": point.rollouts, "seed": point.seed}


# --- client side: files ---------------------------------------------------------------------
KEY_PATTERN = re.compile(r"[0-9a-f]{16}")


def _record_name(key: str, suffix: str = ".json") -> str:
    """``points/KEY.json`` (or .npz); a key that is not a point hash is refused: it names a file."""
    if not isinstance(key, str) or not KEY_PATTERN.fullmatch(key):
        raise StoreError(f"sweep.json: point key {str(key)[:40]!r} is not a point hash (16 hex digits); "
                         "the folder was edited: rerun the sweep into a new folder")
    return f"points/{key}{suffix}"


RECOMPUTE_POINT = "delete it to recompute the point"


def load_record(out: Path, key: str) -> dict | None:
    """The record of point ``key`` in the sweep folder ``out``, or None when there is none.

    Checked on read (:class:`StoreError`, naming the file): JSON of the record's shape, whose
    stored key is the one in its file name (a record copied over another is refused), read
    without following links."""
    path = checked_path(out, _record_name(key), "--out")
    if not path.exists():
        return None
    rec = read_json(path)
    row = rec.get("row") if isinstance(rec, dict) else None
    if not isinstance(row, dict) or not isinstance(rec.get("problem"), dict) or \
            not isinstance(rec.get("values"), dict) or any(c not in row for c in ("status", "rollouts")):
        raise StoreError(f"{path}: not a point record (it needs key, values, problem and a row with status "
                         "and rollouts)", RECOMPUTE_POINT)
    if rec.get("key") != key or row.get("point") != key:
        raise StoreError(f"{path}: holds the record of point {str(rec.get('key'))[:40]!r}, not of {key}",
                         RECOMPUTE_POINT)
    rec["row"] = {RENAMED_COLUMNS.get(k, k): v for k, v in row.items()}
    return rec


def _arrays_intact(out: Path, key: str, rec: dict) -> bool:
    """Whether a finished point's arrays are there and whole (read from the headers)."""
    if rec["row"]["status"] == "error":
        return True
    need = {"x", "u", "K"} | ({"mc_cost", "mc_diverged"} if rec["row"]["rollouts"] else set())
    try:
        members = set(npz_members(checked_path(out, _record_name(key, ".npz"), "--out")))
    except (StoreError, OSError, ValueError, zipfile.BadZipFile):
        return False
    # points written before the rename hold the ergodic cost as mc_metric
    ergodic = not rec["row"]["rollouts"] or bool(members & {"mc_ergodic_cost", "mc_metric"})
    return need <= members and ergodic


def finished(out: Path, points: list, retry_failed: bool = False, log=print) -> set:
    """Keys of the points whose record and arrays are whole; a damaged, mismatched or incomplete
    point is said in one line and run again (its files are rewritten)."""
    done = set()
    for p in points:
        try:
            rec = load_record(out, p.key)
        except StoreError as exc:
            log(f"{exc.problem} (recomputing it)")
            continue
        if rec is None or (retry_failed and rec["row"]["status"] == "error"):
            continue
        if not _arrays_intact(out, p.key, rec):
            log(f"{out / _record_name(p.key, '.npz')}: missing or damaged (recomputing the point)")
            continue
        done.add(p.key)
    return done


def store_result(folder, point, result: dict) -> dict:
    """Write a point's arrays, then its record (the record marks the point finished)."""
    if result["arrays"] is not None:
        folder.write_npz(_record_name(point.key, ".npz"), **result["arrays"])
    record = {"key": point.key, "values": point.values, "rollouts": point.rollouts, "seed": point.seed,
              "problem": point.raw, "row": result["row"]}
    folder.write_json(_record_name(point.key), record)
    return record


def _cell(value):
    if isinstance(value, (list, dict)):
        return json.dumps(value)
    if isinstance(value, float):
        return repr(value)
    return "" if value is None else value


def table_rows(out: Path, sweep) -> list[dict]:
    """The table: one row per point of ``sweep`` that has a whole record, in the file's order."""
    rows = []
    for p in sweep.points:
        with contextlib.suppress(StoreError):  # a damaged record has no row (finished() said so)
            rec = load_record(out, p.key)
            if rec is not None:
                rows.append({**p.values, **{c: rec["row"].get(c) for c in RESULT_COLUMNS}})
    return rows


def write_table(folder, sweep) -> list[Path]:
    rows = table_rows(folder.path, sweep)
    columns = list(sweep.axes) + [c for c in RESULT_COLUMNS if c not in sweep.axes]
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row.get(c)) for c in columns])
    written = [folder.write_with("table.csv", lambda fh: fh.write(text.getvalue().encode()))]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return written
    data = {c: [json.dumps(r.get(c)) if isinstance(r.get(c), (list, dict)) else r.get(c) for r in rows]
            for c in columns}
    return written + [folder.write_with("table.parquet", lambda fh: pq.write_table(pa.table(data), fh))]


def read_table(out: Path) -> list[dict]:
    """table.csv back as dicts of Python values (numbers, booleans, JSON lists, None)."""
    with open(Path(out) / "table.csv", newline="") as fh:
        return [{k: _parse_cell(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def _parse_cell(text: str):
    if text == "":
        return None
    if text in ("True", "False"):
        return text == "True"
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _write_manifest(folder, sweep) -> None:
    folder.write_json("sweep.json", {
        "sweep_file": str(sweep.path) if sweep.path else None, "base": str(sweep.base_path), "mode": sweep.mode,
        "axes": sweep.axes, "columns": list(sweep.axes) + list(RESULT_COLUMNS),
        "points": [{"key": p.key, "values": p.values, "rollouts": p.rollouts, "seed": p.seed}
                   for p in sweep.points]})


# --- client side: the cluster ---------------------------------------------------------------
def worker_environment(n_workers: int) -> dict:
    """Environment of LocalCluster workers: float64 on, few threads each (they share the cores)."""
    threads = max(1, (os.cpu_count() or 1) // max(n_workers, 1))
    flags = os.environ.get("XLA_FLAGS", "")
    if threads == 1 and "xla_cpu_multi_thread_eigen" not in flags:
        flags = f"{flags} --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1".strip()
    return {"JAX_ENABLE_X64": "1", "XLA_PYTHON_CLIENT_PREALLOCATE": "false", "XLA_FLAGS": flags,
            "OMP_NUM_THREADS": str(threads), "OPENBLAS_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}


def local_cluster(n_workers: int, dashboard_address=":0", env: dict | None = None):
    """A LocalCluster of ``n_workers`` single-threaded worker processes set up for the solver.

    Dask's statistical profiler samples every worker thread each 10 ms, holding the GIL that the
    solver's Python (tracing, op-by-op dispatch) needs, so it is off in these workers (the
    dashboard's profile page stays empty). Workers copy the config when they are created."""
    import dask
    import logging
    import shutil
    import tempfile
    import weakref
    from distributed import LocalCluster
    # The workers' scratch space in a folder of this cluster's own, removed with it: Dask's default
    # (the system's dask-scratch-space) kept its lock files after every sweep.
    scratch = tempfile.mkdtemp(prefix="ergodic-sddp-dask-")
    with dask.config.set({"distributed.worker.profile.enabled": False, "temporary-directory": scratch}):
        # the workers' own log lines are CRITICAL only: a point's error is in its row, and a worker
        # still solving when the client stops (Ctrl-C) logs its lost scheduler as errors
        cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                               dashboard_address=dashboard_address, silence_logs=logging.CRITICAL,
                               local_directory=scratch, env={**worker_environment(n_workers), **(env or {})})
    weakref.finalize(cluster, shutil.rmtree, scratch, True)
    return cluster


def connect(workers: int | None = None, scheduler: str | None = None, timeout: float = CONNECT_TIMEOUT):
    """A Dask client: to ``scheduler`` if given (a one-line error when it does not answer within
    ``timeout`` seconds), else to a new LocalCluster of ``workers`` processes."""
    from distributed import Client
    if scheduler is not None:
        return _remote_client(scheduler, timeout), None
    with ctrl_c_for_this_process_only():
        cluster = local_cluster(check_workers(workers or os.cpu_count() or 1))
        return Client(cluster), cluster


@contextlib.contextmanager
def ctrl_c_for_this_process_only():
    """SIGINT blocked in this (the main) thread while the block runs, so that the threads and the
    processes started inside inherit the block: a local cluster's event-loop thread, its worker
    processes and the ones it restarts later. A Ctrl-C in the terminal reaches every process of
    the foreground group; the client alone should answer it (one line, exit 130, the cluster
    closed), where a worker printed a traceback from inside Dask. A Ctrl-C that comes while the
    block runs waits, and is delivered to this thread when it ends."""
    import signal
    import threading
    from multiprocessing import resource_tracker
    if not hasattr(signal, "pthread_sigmask") or threading.current_thread() is not threading.main_thread():
        yield
        return
    # started here first: starting it unblocks SIGINT in the thread that does (CPython's own code)
    resource_tracker.ensure_running()
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def quiet_dask() -> None:
    """Dask's and Tornado's loggers in this process to CRITICAL: for a cluster closed after Ctrl-C,
    whose tasks in flight end in errors that only say so (the command's own line says what was kept)."""
    import logging
    for name in ("distributed", "tornado"):
        logging.getLogger(name).setLevel(logging.CRITICAL)


def _remote_client(address: str, timeout: float = CONNECT_TIMEOUT):
    """A client of the scheduler at ``address``, or a one-line error within ``timeout`` seconds.

    Dask's own connect timeout covers opening the connection, not a peer that accepts it and
    never answers the handshake (an HTTP server on that port): the client is therefore made in
    a helper thread that is abandoned when the deadline passes."""
    import threading
    from distributed import Client
    if not isinstance(address, str) or not address.strip():
        raise ValueError("--scheduler: empty address; give tcp://host:port, or leave --scheduler out for a "
                         "local cluster")
    made: dict = {}

    def make():
        try:
            made["client"] = Client(address, timeout=f"{timeout:g}s")
        except BaseException as exc:  # noqa: BLE001  (reported by the caller's thread)
            made["error"] = exc

    thread = threading.Thread(target=make, daemon=True, name="dask-connect")
    thread.start()
    thread.join(timeout + 2.0)
    if "client" in made:
        return made["client"]
    why = _one_line(made["error"]) if "error" in made else "no answer"
    raise ValueError(f"--scheduler: no Dask scheduler answered at {address} within {timeout:g} s ({why})")


def dashboard_link(client, local: bool) -> str | None:
    """The dashboard's address; a local one only when bokeh is installed (without it the page is empty)."""
    if local:
        try:
            import bokeh  # noqa: F401
        except ImportError:
            return None
    try:
        if "dashboard" in client.scheduler_info().get("services", {}):
            return client.dashboard_link
    except Exception:  # noqa: BLE001  (no dashboard is not an error)
        pass
    return None


def run_sweep(sweep, out, workers: int | None = None, scheduler: str | None = None, batch: int | None = None,
              retry_failed: bool = False, progress: bool = True, log=print,
              point_timeout: float = DEFAULT_POINT_TIMEOUT) -> dict:
    """Solve every unfinished point of ``sweep`` on Dask and write DIR (see the module docstring)."""
    # A store folder (store.Folder): only a new, empty or earlier sweep folder is used, one
    # process at a time, and the temporary files of a killed run are removed.
    with Folder.open(out, "sweep", label="--out") as folder:
        return _run_sweep(sweep, folder, workers, scheduler, batch, retry_failed, progress, log, point_timeout)


def _run_sweep(sweep, folder, workers, scheduler, batch, retry_failed, progress, log, point_timeout) -> dict:
    from .runs import mark_untracked
    folder.subfolder("points")
    _write_manifest(folder, sweep)
    folder.adopt(mark_untracked(folder.path))
    done = finished(folder.path, sweep.points, retry_failed, log=log)
    todo = [p for p in sweep.points if p.key not in done]
    log(f"{len(sweep.points)} points: {len(done)} finished before, {len(todo)} to run")
    start = time.perf_counter()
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
            _run_tasks(client, make_tasks(todo, batch, n_workers), sweep, folder, progress, point_timeout)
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
    return {"points": len(sweep.points), "ran": len(todo), "failed": len(failed),
            "unconverged": len(unconverged), "unconverged_statuses": sorted({str(r["status"]) for r in unconverged}),
            "wall_seconds": time.perf_counter() - start}


def _run_tasks(client, tasks: list, sweep, folder, progress: bool, point_timeout: float) -> None:
    """Submit the tasks and store each point as its task ends. A task running longer than
    ``point_timeout`` seconds per point is cancelled, its points are recorded as timed out, and its
    worker is restarted (a stuck solve holds its thread: only a new process frees it)."""
    from distributed import wait
    from tqdm import tqdm
    base_dir = str(sweep.base_dir.resolve())
    pending, started = {}, {}

    def submit(task):
        fut = client.submit(solve_points, [_payload(p) for p in task], base_dir, pure=False)
        pending[fut] = task

    for t in tasks:
        submit(t)
    bar = tqdm(total=sum(len(t) for t in tasks), unit="point", disable=not progress, file=sys.stderr)
    last_table = time.monotonic()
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
            for fut, task, worker in _overdue(client, pending, started, point_timeout):
                pending.pop(fut)
                fut.cancel()
                message = f"timed out: still running after {point_timeout:g} s per point (--point-timeout)"
                for p in task:
                    store_result(folder, p, _error_result(_payload(p), message, worker))
                bar.update(len(task))
                with contextlib.suppress(Exception):  # a worker without a nanny cannot restart: it is left
                    client.restart_workers([worker], raise_for_error=False)
            if time.monotonic() - last_table > 5.0:
                write_table(folder, sweep)
                last_table = time.monotonic()
    finally:
        bar.close()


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
        return [_error_result(_payload(task[0]), f"the task failed: {_one_line(exc)}", None)]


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
def add_parser(sub):
    p = sub.add_parser("sweep", help="solve every point of a sweep file on Dask (a LocalCluster or a scheduler)",
                       description="Solve the points of the sweep FILE (a base problem file and axes over its "
                                   "keys) on Dask distributed and write DIR/table.csv and DIR/points/. "
                                   f"A sweep file may have at most {MAX_SWEEP_POINTS} points (a grid: the "
                                   "product of its axes' lengths); split a larger one into several files. "
                                   "Resumable: rerun the same command to finish an interrupted sweep.")
    p.add_argument("file", type=Path, help="sweep file (TOML: base, mode, [montecarlo], [sweep])")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=None,
                   help="worker processes of the local cluster (default: the number of cores)")
    g.add_argument("--scheduler", default=None, help="address of a running Dask scheduler (tcp://host:8786)")
    p.add_argument("--rollouts", type=int, default=None,
                   help=f"Monte Carlo rollouts per point (default: the file's [montecarlo] rollouts, else "
                        f"{sweep_file.DEFAULT_ROLLOUTS})")
    p.add_argument("--batch", type=int, default=None,
                   help="problems per task solved together by es.solve_many (default 1: one by one; e.g. 8)")
    p.add_argument("--point-timeout", type=float, default=DEFAULT_POINT_TIMEOUT, metavar="SECONDS",
                   help=f"a point still running after this is recorded as timed out and its worker restarted "
                        f"(default {DEFAULT_POINT_TIMEOUT:g})")
    p.add_argument("--retry-failed", action="store_true", help="run again the points recorded with an error")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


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
        summary = run_sweep(sweep, args.out, workers=args.workers, scheduler=args.scheduler, batch=args.batch,
                            retry_failed=args.retry_failed, progress=not args.no_progress,
                            point_timeout=args.point_timeout)
    except (ValueError, OSError) as exc:  # SweepFileError and ProblemFileError are ValueErrors
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\ninterrupted: {what_is_kept(args.out)}", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001  (the cluster went away, a scheduler refused...: one line)
        print(f"error: the sweep stopped ({_one_line(exc)}); {what_is_kept(args.out)}", file=sys.stderr)
        return 1
    print(f"results in {args.out}/table.csv ({summary['ran']} points run in {summary['wall_seconds']:.1f} s)")
    if summary["unconverged"]:
        print(f"warning: {summary['unconverged']} of {summary['points']} points did not converge "
              f"({', '.join(summary['unconverged_statuses'])}): see the converged and status columns of "
              f"{args.out}/table.csv; the sweep figure marks them", file=sys.stderr)
    if summary["failed"]:
        print(f"error: {summary['failed']} of {summary['points']} points failed (their one-line errors are in "
              f"the error column of {args.out}/table.csv)", file=sys.stderr)
        return 1
    return 0
