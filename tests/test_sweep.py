"""`ergodic-sddp sweep`: sweep files, the Dask run against serial solves, resume after kills.

The Dask tests share one LocalCluster of 2 worker processes (module fixture) and one small
problem (K = 4, N = 20, 16 rollouts), so the workers compile the solver once. The reference is
computed here, point by point, with the library's own solve and simulate (no sweep code).
"""
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import ergodic_sddp as es
from ergodic_sddp.apps import dask_cluster, sweep, sweep_tasks
from ergodic_sddp.io import problem_file, sweep_file, sweep_records
from helpers import SMALL_RUN, toml_text

ROOT = Path(__file__).resolve().parents[1]
BASE = toml_text({"domain": {"lengths": [10.0, 10.0], "K": 4},
                  "density": {"type": "gaussian", "mean": [5.0, 5.0], "cov": [[1.0, 0.0], [0.0, 1.0]]},
                  "dynamics": {"model": "sweep_models:fragile", "state_dim": 4, "control_dim": 2, "explored": [0, 1]},
                  **SMALL_RUN, "solver": {"max_iterations": 40, "guess": [0.05, 0.1]}})
# sigma = 0.8 makes the fragile model raise inside the worker: 8 of the 16 points fail
SWEEP = """
base = "base.toml"
[montecarlo]
rollouts = 16
[sweep]
"initial.x0" = [[8.0, 8.0, 0.0, 1.57], [2.0, 3.0, 0.0, 0.0]]
"solver.method" = ["ddp", "sddp"]
"noise.sigma" = [0.2, 0.8]
"montecarlo.seed" = [0, 1]
"""
COMPARED = ("converged", "iterations", "nominal_ergodic_cost", "nominal_ergodic_metric", "nominal_cost", "expected_cost",
            "ergodic_cost_mean", "ergodic_cost_std", "ergodic_cost_median", "cost_mean", "diverged")
N_POINTS, N_FAILING = 16, 8


def _write(folder: Path, sweep_text=SWEEP, base_text=BASE) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "base.toml").write_text(base_text)
    (folder / "sweep.toml").write_text(sweep_text)
    return folder / "sweep.toml"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return _write(tmp_path_factory.mktemp("sweepfiles"))


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    env = {"JAX_COMPILATION_CACHE_DIR": str(tmp_path_factory.mktemp("jaxcache"))}
    with dask_cluster.local_cluster(2, dashboard_address=None, env=env) as c:
        yield c.scheduler_address


@pytest.fixture(scope="module")
def serial(files):
    """Every valid point solved and simulated here, one by one, with es.solve and es.simulate."""
    ref = {}
    for p in sweep_file.load(files).points:
        if p.values["noise.sigma"] > 0.5:
            continue
        loaded = problem_file.parse(p.raw, files.parent)
        sol = es.solve(loaded.problem, loaded.initial_guess(), method=loaded.method, options=loaded.options)
        mc = es.simulate(loaded.problem, sol, p.rollouts, seed=p.seed)
        ergodic, cost = mc.summary(mc.ergodic_cost), mc.summary(mc.cost)
        ref[p.key] = {"converged": sol.converged, "iterations": sol.iterations,
                      "nominal_ergodic_cost": loaded.problem.ergodic_cost_along(sol.x),
                      "nominal_ergodic_metric": loaded.problem.ergodic_metric_along(sol.x), "nominal_cost": sol.cost,
                      "expected_cost": sol.expected_cost, "ergodic_cost_mean": ergodic["mean"], "ergodic_cost_std": ergodic["std"],
                      "ergodic_cost_median": ergodic["median"], "cost_mean": cost["mean"],
                      "diverged": int(mc.diverged.sum()), "x": sol.x, "K": sol.K}
    return ref


def _check_against_serial(out: Path, serial: dict) -> None:
    rows = sweep_records.read_table(out)
    assert len(rows) == N_POINTS
    failing = [r for r in rows if r["status"] == "error"]
    assert len(failing) == N_FAILING and all(r["noise.sigma"] == 0.8 for r in failing)
    for r in failing:
        assert "fragile model: no drift for sigma = 0.8" in r["error"] and "\n" not in r["error"]
    for r in rows:
        if r["status"] == "error":
            continue
        ref = serial[r["point"]]
        for col in COMPARED:
            if ref[col] is None:   # a summary over no finite rollout (every rollout diverged)
                assert r[col] is None, col
                continue
            assert r[col] == pytest.approx(ref[col], rel=1e-10, abs=1e-12), col
        with np.load(out / "points" / f"{r['point']}.npz") as d:
            np.testing.assert_allclose(d["x"], ref["x"], rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(d["K"], ref["K"], rtol=1e-10, atol=1e-12)


def _cli(*args, **kw):
    env = {**os.environ, "PYTHONPATH": f"{ROOT / 'src'}{os.pathsep}{ROOT / 'tests'}"}
    return subprocess.Popen([sys.executable, "-m", "ergodic_sddp.apps.cli", *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def _records(out: Path) -> list:
    # finished records only: not the hidden temporary files of a write in progress
    return sorted(p for p in (out / "points").glob("*.json") if not p.name.startswith(".")) \
        if (out / "points").exists() else []


# --- the Dask runs ------------------------------------------------------------------------------
def test_table_equals_serial_solves_and_failing_points_are_recorded(files, cluster, serial, tmp_path):
    out = tmp_path / "run"
    summary = sweep.run_sweep(sweep_file.load(files), out, scheduler=cluster, progress=False, log=lambda m: None)
    assert summary == {**summary, "points": N_POINTS, "ran": N_POINTS, "failed": N_FAILING}
    header = (out / "table.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["initial.x0", "solver.method", "noise.sigma", "montecarlo.seed"]
    _check_against_serial(out, serial)
    # a rerun finds every point finished, runs nothing and writes the same table
    table = (out / "table.csv").read_text()
    again = sweep.run_sweep(sweep_file.load(files), out, scheduler=cluster, progress=False, log=lambda m: None)
    assert again["ran"] == 0 and (out / "table.csv").read_text() == table
    from ergodic_sddp.apps.sweep_plot import sweep_figure
    assert [p.name for p in sweep_figure(out)] == ["sweep.png", "sweep.pdf"]


def test_killed_worker_points_are_rerun(files, cluster, serial, tmp_path):
    from distributed import Client
    out = tmp_path / "run"
    with Client(cluster) as client:
        pids = client.run(os.getpid)
        result = {}
        thread = threading.Thread(target=lambda: result.update(sweep.run_sweep(
            sweep_file.load(files), out, scheduler=cluster, progress=False, log=lambda m: None)))
        thread.start()
        busy, deadline = [], time.monotonic() + 120
        while not busy and time.monotonic() < deadline:
            busy = [w for w, tasks in client.processing().items() if tasks and w in pids]
            time.sleep(0.01)
        assert busy, "no task ever reached a worker"
        os.kill(pids[busy[0]], signal.SIGKILL)
        finished_at_kill = len(_records(out))
        thread.join(timeout=300)
    assert finished_at_kill < N_POINTS and result["ran"] == N_POINTS
    _check_against_serial(out, serial)


def test_resume_after_client_sigkill(files, cluster, serial, tmp_path):
    out = tmp_path / "run"
    args = ("sweep", str(files), "--out", str(out), "--scheduler", cluster, "--no-progress")
    proc = _cli(*args)
    deadline = time.monotonic() + 180
    while not _records(out) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    kept = _records(out)
    assert 1 <= len(kept) < N_POINTS, "the client was not killed in the middle of the sweep"
    for path in kept:  # every record written is whole, and its arrays are there
        rec = json.loads(path.read_text())
        assert rec["row"]["status"] == "error" or path.with_suffix(".npz").exists()
    rerun = _cli(*args)
    stdout, stderr = rerun.communicate(timeout=300)
    assert rerun.returncode == 1, stderr  # 1: the sweep finished with failing points
    assert f"{len(kept)} finished before, {N_POINTS - len(kept)} to run" in stdout
    assert f"{N_FAILING} of {N_POINTS} points failed" in stderr and "Traceback" not in stderr
    _check_against_serial(out, serial)


# --- sweep files ---------------------------------------------------------------------------------
@pytest.mark.parametrize("text, message", [
    ('bse = "base.toml"\n[sweep]\n"noise.sigma" = [0.1]', "bse: unknown key; did you mean 'base'? (allowed: base, mode, montecarlo, sweep)"),
    ('[sweep]\n"noise.sigma" = [0.1]', "base: missing"),
    ('base = "nothere.toml"\n[sweep]\n"noise.sigma" = [0.1]', "base: cannot read"),
    ('base = "base.toml"\nmode = "random"\n[sweep]\n"noise.sigma" = [0.1]', 'mode: must be "grid" or "list"'),
    ('base = "base.toml"', "sweep: missing"),
    ('base = "base.toml"\n[sweep]\n"noise.sigma" = 0.1', 'sweep."noise.sigma": must be a non-empty list'),
    ('base = "base.toml"\n[sweep]\n"noise.sigma" = [0.1, 0.1]', 'sweep."noise.sigma": the value 0.1 appears twice'),
    ('base = "base.toml"\nmode = "list"\n[sweep]\n"noise.sigma" = [0.1, 0.2, 0.3]\n"solver.method" = ["ddp", "sddp"]',
     'sweep."solver.method": has 2 values but "noise.sigma" has 3 (mode = "list"'),
    ('base = "base.toml"\n[sweep]\n"noise.sigmaa" = [0.1]', 'sweep."noise.sigmaa": noise.sigmaa: unknown key'),
    ('base = "base.toml"\n[sweep]\n"nose.sigma" = [0.1]', 'sweep."nose.sigma" = 0.1: nose: unknown section'),
    ('base = "base.toml"\n[sweep]\n"noise.sigma" = [0.1, -1.0]', 'sweep."noise.sigma" = -1.0: noise.sigma: must be >= 0'),
    ('base = "base.toml"\n[sweep]\n"solver.method" = ["ddp", "ilqr"]', 'sweep."solver.method" = "ilqr": solver.method'),
    ('base = "base.toml"\n[sweep]\n"noise.sigma" = [0.1]\n"initial.x0" = [[1.0, 2.0]]',
     'sweep."initial.x0" = [1.0, 2.0]: initial.x0: expected 4 numbers'),
    ('base = "base.toml"\n[sweep]\n"montecarlo.seeds" = [1]', 'sweep."montecarlo.seeds": unknown key'),
    ('base = "base.toml"\n[sweep]\n"montecarlo.seed" = [-1]', 'sweep."montecarlo.seed": must be an integer in [0, 2^53)'),
    ('base = "base.toml"\n[montecarlo]\nrolouts = 3\n[sweep]\n"noise.sigma" = [0.1]', "montecarlo.rolouts: unknown key"),
    ('base = "base.toml"\nmode = "list"\n[sweep]\n"noise.sigma" = [0.1, 0.1]', "points 0 and 1 are the same problem"),
])
def test_bad_sweep_file_is_one_line_naming_the_key(tmp_path, text, message):
    path = _write(tmp_path, text, BASE.replace("sweep_models:fragile", "unicycle"))
    with pytest.raises(sweep_file.SweepFileError) as info:
        sweep_file.load(path)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_a_point_invalid_only_in_combination_is_refused_when_the_file_is_read(tmp_path):
    """Every point's problem goes through the problem file's checks at load, not only the points
    where one axis moves: replan_every = 15 fits the 20 steps of dt = 0.05 but not the 10 of dt = 0.1."""
    text = ('base = "base.toml"\n[sweep]\n"receding.replan_every" = [5, 15]\n"horizon.dt" = [0.05, 0.1]\n'
            '"noise.sigma" = [0.1, 0.2]')
    with pytest.raises(sweep_file.SweepFileError) as info:
        sweep_file.load(_write(tmp_path, text, BASE.replace("sweep_models:fragile", "unicycle")))
    assert str(info.value).startswith('sweep."receding.replan_every" = 15: receding.replan_every: must be in [1, 9]')


def test_bad_sweep_file_through_the_cli(tmp_path):
    path = _write(tmp_path, 'base = "base.toml"\n[sweep]\n"noise.sigma" = [-0.5]')
    proc = _cli("sweep", str(path), "--out", str(tmp_path / "out"))
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 2 and "Traceback" not in stderr
    assert stderr.strip() == 'error: sweep."noise.sigma" = -0.5: noise.sigma: must be >= 0, got -0.5'
    assert not (tmp_path / "out").exists()


def test_points_grid_list_and_unquoted_keys(tmp_path):
    base = BASE.replace("sweep_models:fragile", "unicycle")
    grid = sweep_file.load(_write(tmp_path / "g", 'base = "base.toml"\n[sweep]\nnoise.sigma = [0.1, 0.2]\n'
                                                  'solver.method = ["ddp", "sddp"]', base))
    assert list(grid.axes) == ["noise.sigma", "solver.method"]
    assert [(p.raw["noise"]["sigma"], p.raw["solver"]["method"]) for p in grid.points] == [
        (0.1, "ddp"), (0.1, "sddp"), (0.2, "ddp"), (0.2, "sddp")]
    listed = sweep_file.load(_write(tmp_path / "l", 'base = "base.toml"\nmode = "list"\n[sweep]\n'
                                                    '"noise.sigma" = [0.1, 0.2]\n"cost.q" = [50.0, 70.0]', base))
    assert [(p.raw["noise"]["sigma"], p.raw["cost"]["q"]) for p in listed.points] == [(0.1, 50.0), (0.2, 70.0)]
    # the key is the whole problem: the same point from another file (another order) has the same key
    assert listed.points[0].key == sweep_file.point_key(
        {**listed.points[0].raw, "noise": {"sigma": 0.1}, "cost": {"q": 50.0}}, 200, 0)


def test_tasks_share_a_solve_across_seeds_and_batch_by_shape(files):
    points = sweep_file.load(files).points
    tasks = sweep_tasks.make_tasks(points, batch=1, n_workers=2)
    assert sorted(len(t) for t in tasks) == [2] * 8  # one task per problem, its two seeds together
    assert all(len({sweep_file.point_key(p.raw, 0, 0) for p in t}) == 1 for t in tasks)
    batched = sweep_tasks.make_tasks(points, batch=8, n_workers=2)
    # per method, 4 problems of one shape: 2 per task so that both workers get work
    assert sorted(len(t) for t in batched) == [4, 4, 4, 4]
    assert all(len({p.raw["solver"]["method"] for p in t}) == 1 for t in batched)


@pytest.mark.slow
def test_a_point_past_its_timeout_is_recorded_and_the_sweep_goes_on(cluster, tmp_path):
    """A point whose model hangs on a worker is stopped at its timeout and recorded as failed,
    and the rest of the sweep finishes.
    Slow (~1 min): the timeout must exceed the good point's solve, compilation on a fresh worker
    included; its fast twin is test_overdue_tasks_are_found_from_the_scheduler. Last in this
    file: it restarts the worker that ran the hung point."""
    text = 'base = "base.toml"\n[montecarlo]\nrollouts = 0\n[sweep]\n"noise.sigma" = [0.2, 0.8]\n'
    files = _write(tmp_path, text, BASE.replace("sweep_models:fragile", "sweep_models:sleepy"))
    out = tmp_path / "out"
    start = time.perf_counter()
    summary = sweep.run_sweep(sweep_file.load(files), out, scheduler=cluster, progress=False, log=lambda m: None,
                              point_timeout=40.0)
    assert time.perf_counter() - start < 300
    rows = {r["noise.sigma"]: r for r in sweep_records.read_table(out)}
    assert summary["failed"] == 1 and rows[0.2]["status"] != "error"
    assert rows[0.8]["status"] == "error" and "timed out" in rows[0.8]["error"] and "--point-timeout" in rows[0.8]["error"]


def test_overdue_tasks_are_found_from_the_scheduler(monkeypatch):
    """The per-point clock starts when the scheduler shows a task processing, not at submission."""
    class Future:
        def __init__(self, key):
            self.key = key

    class Client:
        def processing(self):
            return {"tcp://w1": ["a"], "tcp://w2": []}

    clock = [100.0]
    monkeypatch.setattr(sweep.time, "monotonic", lambda: clock[0])
    running, queued = Future("a"), Future("b")
    pending, started = {running: ["p1", "p2"], queued: ["p3"]}, {}
    assert sweep._overdue(Client(), pending, started, point_timeout=5.0) == []
    clock[0] = 109.0  # 9 s < 2 points x 5 s
    assert sweep._overdue(Client(), pending, started, point_timeout=5.0) == []
    clock[0] = 111.0
    assert sweep._overdue(Client(), pending, started, point_timeout=5.0) == [(running, ["p1", "p2"], "tcp://w1")]


def test_a_local_cluster_leaves_nothing_in_the_temporary_folder(tmp_path, monkeypatch):
    """Old code: Dask's dask-scratch-space/{global,purge}.lock stayed in the system's temporary folder."""
    import gc
    import tempfile
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with dask_cluster.local_cluster(1, dashboard_address=None) as c:
        assert c.scheduler_address
    del c
    gc.collect()
    assert sorted(p.name for p in tmp_path.iterdir()) == []
