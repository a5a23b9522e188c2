"""The Dask cluster of a sweep: a local one set up for the solver, or a scheduler's, and Ctrl-C.

A ``LocalCluster`` of N single-threaded worker processes by default, or an existing scheduler
(``--scheduler tcp://host:8786``) that must answer within a deadline. Only the client process
answers a Ctrl-C.
"""

from __future__ import annotations

import contextlib
import os

from ..core import cleanup
from ..core.checks import one_line
from ..core.resources import check_workers

CONNECT_TIMEOUT = 30.0  # seconds for a --scheduler to answer
CLUSTER_STOPPING_SECONDS = 30.0  # seconds a Ctrl-C waits for a local cluster's workers to close


def worker_environment(n_workers: int) -> dict:
    """Environment of LocalCluster workers: float64 on, few threads each (they share the cores)."""
    threads = max(1, (os.cpu_count() or 1) // max(n_workers, 1))
    flags = os.environ.get("XLA_FLAGS", "")
    if threads == 1 and "xla_cpu_multi_thread_eigen" not in flags:
        flags = f"{flags} --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1".strip()
    return {
        "JAX_ENABLE_X64": "1",
        "XLA_PYTHON_CLIENT_PREALLOCATE": "false",
        "XLA_FLAGS": flags,
        "OMP_NUM_THREADS": str(threads),
        "OPENBLAS_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
    }


def local_cluster(n_workers: int, dashboard_address=":0", env: dict | None = None):
    """A LocalCluster of ``n_workers`` single-threaded worker processes set up for the solver.

    Dask's statistical profiler samples every worker thread many times a second, holding the GIL that the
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
        cluster = LocalCluster(
            n_workers=n_workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=dashboard_address,
            silence_logs=logging.CRITICAL,
            local_directory=scratch,
            env={**worker_environment(n_workers), **(env or {})},
        )
    weakref.finalize(cluster, shutil.rmtree, scratch, True)
    # while it lives, a Ctrl-C ends the client only after it has closed its worker processes (or
    # after CLUSTER_STOPPING_SECONDS), and a process ended from outside removes the scratch folder
    weakref.finalize(cluster, cleanup.end_allowance, cleanup.allow_stopping(CLUSTER_STOPPING_SECONDS))
    weakref.finalize(cluster, cleanup.forget, cleanup.register(lambda: shutil.rmtree(scratch, True)))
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
        raise ValueError(
            "--scheduler: empty address; give tcp://host:port, or leave --scheduler out for a local cluster"
        )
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
    why = one_line(made["error"]) if "error" in made else "no answer"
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
