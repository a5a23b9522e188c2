"""No way out of the folder, no unbounded work, no stale or tampered record taken on trust.

Each test is one hostile input and the behaviour it must meet: links inside result folders,
tampered or hostile solution files, inputs that size work past any reason, inputs that block,
and records that lie."""
import json
import os
import socket
import threading
import time
import types
import zipfile
from pathlib import Path

import numpy as np
import pytest

import ergodic_sddp as es
from ergodic_sddp.apps import dask_cluster, sweep
from ergodic_sddp.apps.cli import main
from ergodic_sddp.io import problem_file, store, sweep_file, sweep_records
from helpers import one_line_error, tiny_problem_file

SMALL = tiny_problem_file(sigma=0.2, dt=0.5, max_iterations=2)


@pytest.fixture()
def victim(tmp_path):
    """A user's folder V with a file that must survive."""
    v = tmp_path / "V"
    v.mkdir()
    (v / "important.txt").write_text("x")
    return v


def _listing(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in folder.iterdir()}


# --- 1. links inside result folders ------------------------------------------------------------
def test_solve_refuses_a_linked_subfolder_named_in_the_manifest(tmp_path, victim, capsys):
    """`solve --out R` with R/sub -> V and "sub/important.txt" in the manifest deleted V's file."""
    problem = tmp_path / "p.toml"
    problem.write_text(SMALL)
    out = tmp_path / "R"
    with store.Folder.open(out, "solve") as folder:
        folder.write_json("summary.json", {})
    (out / "sub").symlink_to(victim)
    m = json.loads((out / "manifest.json").read_text())
    m["files"].append("sub/important.txt")
    (out / "manifest.json").write_text(json.dumps(m))
    assert main(["solve", str(problem), "--out", str(out), "--no-progress"]) == 2
    err = one_line_error(capsys)
    assert "symbolic link" in err and str(out / "sub") in err
    assert _listing(victim) == {"important.txt": b"x"}


def test_study_refuses_cells_linked_elsewhere(tmp_path, victim, capsys):
    """`reproduce --force` emptied V through cells/ -> V; without the manifest entry it wrote cells into V."""
    out = tmp_path / "R"
    store.Folder.open(out, "study").close()
    (out / "cells").symlink_to(victim)
    args = ["reproduce", "--out", str(out), "--sigmas", "0", "--rollouts", "4", "--dt", "0.5",
            "--max-iterations", "2", "--no-progress"]
    assert main(args) == 2  # no manifest entry: the cells would have been written into V
    assert "symbolic link" in one_line_error(capsys)
    m = json.loads((out / "manifest.json").read_text())
    m["files"] += ["cells/important.txt", "config.json"]
    (out / "manifest.json").write_text(json.dumps(m))
    (out / "config.json").write_text('{"study": {"other": true}}')
    assert main([*args, "--force"]) == 2
    assert "symbolic link" in one_line_error(capsys)
    assert _listing(victim) == {"important.txt": b"x"}


def test_sweep_refuses_points_linked_elsewhere(tmp_path, victim):
    """A sweep whose points/ -> V wrote the point files into V and adopted V's files."""
    (tmp_path / "base.toml").write_text(SMALL)
    (tmp_path / "s.toml").write_text('base = "base.toml"\n[montecarlo]\nrollouts = 0\n[sweep]\n"noise.sigma" = [0.1]\n')
    (victim / "user_notes.txt").write_text("mine")
    out = tmp_path / "R"
    store.Folder.open(out, "sweep").close()  # an earlier sweep's folder
    (out / "points").symlink_to(victim)
    with pytest.raises(store.StoreError, match="symbolic link"):
        sweep.run_sweep(sweep_file.load(tmp_path / "s.toml"), out, workers=1, progress=False, log=lambda m: None)
    assert sorted(_listing(victim)) == ["important.txt", "user_notes.txt"]
    assert json.loads((out / "manifest.json").read_text())["files"] == []


def test_folder_checks_every_component_and_records_its_folders(tmp_path, victim):
    with store.Folder.open(tmp_path / "R", "study") as folder:
        folder.write_json("cells/a/one.json", 1)
        assert folder.folders == ["cells", "cells/a"] and folder.files == ["cells/a/one.json"]
        (folder.path / "cells" / "b").symlink_to(victim)
        for act in (lambda: folder.write_json("cells/b/x.json", 1), lambda: folder.path_of("cells/b/important.txt"),
                    lambda: folder.subfolder("cells/b"), lambda: folder.path_of("../V/important.txt")):
            with pytest.raises(store.StoreError):
                act()
        (folder.path / "cells" / "a" / "two.json").symlink_to(victim / "important.txt")
        with pytest.raises(store.StoreError, match="symbolic link"):
            folder.path_of("cells/a/two.json")  # read through a link: refused
        folder.record("cells/b/important.txt")
        with pytest.raises(store.StoreError, match="symbolic link"):
            folder.remove_all()  # checked before anything is removed
        assert (folder.path / "cells" / "a" / "one.json").exists()
    assert _listing(victim) == {"important.txt": b"x"}


# --- the lock: held while a process works, gone when it is done ----------------------------------
def test_a_finished_folder_holds_no_lock_file(tmp_path, capsys):
    """An empty .lock stayed in every finished folder (solve, plot, ...)."""
    problem = tmp_path / "p.toml"
    problem.write_text(SMALL)
    assert main(["solve", str(problem), "--out", str(tmp_path / "o")]) == 0
    assert not (tmp_path / "o" / store.LOCK).exists()
    assert main(["plot", str(tmp_path / "o")]) == 0
    assert not (tmp_path / "o" / store.LOCK).exists()
    with pytest.raises(store.StoreError):
        with store.Folder.open(tmp_path / "o", "solve"):
            raise store.StoreError("a run that fails")
    assert not (tmp_path / "o" / store.LOCK).exists()


def test_the_lock_keeps_other_takers_out_while_held(tmp_path, capsys):
    from filelock import FileLock
    out = tmp_path / "o"
    with store.Folder.open(out, "solve"):
        assert not store.FolderLock(out / store.LOCK).acquire()
        with pytest.raises(store.StoreError, match="in use by another"):
            store.Folder.open(out, "solve")
    with FileLock(str(out / store.LOCK)):  # a process holding filelock's lock on it keeps us out too
        with pytest.raises(store.StoreError, match="in use by another"):
            store.Folder.open(out, "solve")
    (out / store.LOCK).unlink()
    (out / store.LOCK).symlink_to(tmp_path / "elsewhere")
    with pytest.raises(store.StoreError, match="symbolic link"):
        store.Folder.open(out, "solve")
    assert not (tmp_path / "elsewhere").exists()


def test_a_lock_file_removed_after_it_was_opened_is_not_trusted(tmp_path, monkeypatch):
    """Removing the lock file on release must not let two processes hold the lock: a taker that
    opened the old file, then locks it after its holder removed it and a third process made and
    locked a new one, has to find that out and stay out."""
    out = tmp_path / "o"
    first = store.Folder.open(out, "solve")
    real_open, third = os.open, []

    def open_and_lose_the_race(path, *args, **kwargs):
        fd = real_open(path, *args, **kwargs)
        if str(path).endswith(store.LOCK) and not third:
            third.append(None)
            first.close()  # removes the file this taker has just opened
            third[0] = store.Folder.open(out, "solve")  # makes a new .lock and holds it
        return fd

    monkeypatch.setattr(os, "open", open_and_lose_the_race)
    with pytest.raises(store.StoreError, match="in use by another"):
        store.Folder.open(out, "solve")
    monkeypatch.undo()
    third[0].close()
    with store.Folder.open(out, "solve"):  # free again
        pass


# --- 2. solution files -------------------------------------------------------------------------
def _solution(N=4, n=3, p=2, **change):
    from ergodic_sddp.solver.results import IterationRecord, Status
    rng = np.random.default_rng(0)
    fields = dict(x=rng.normal(size=(N + 1, n)), u=rng.normal(size=(N, p)), K=rng.normal(size=(N, p, n)),
                  cost=1.5, expected_cost=1.7, iterations=2, converged=True, status="converged",
                  history=[IterationRecord(i, 1.0, 1.0, 1.1, 0.1, 1.0, 1e-6, True) for i in (1, 2)],
                  method="sddp", solve_seconds=0.1, result=Status.CONVERGED)
    fields.update(change)
    return es.Solution(**fields)


def _tampered(tmp_path, **arrays) -> Path:
    """A valid solution file with some arrays replaced (None: removed)."""
    from ergodic_sddp.solver.results import IterationRecord
    from ergodic_sddp.solver.solution_file import solution_arrays
    data = solution_arrays(_solution(), IterationRecord)
    for k, v in arrays.items():
        if v is None:
            data.pop(k)
        else:
            data[k] = np.asarray(v)
    path = tmp_path / "s.npz"
    np.savez(path, **data)
    return path


def test_a_valid_solution_round_trips(tmp_path):
    path = tmp_path / "ok.npz"
    _solution().save(path)
    back = es.load_solution(path)
    np.testing.assert_array_equal(back.K, _solution().K)
    assert back.converged is True and back.history[1].iteration == 2


@pytest.mark.parametrize("name, value, field", [
    ("x", np.zeros(5), "x"), ("x", np.array(1.0), "x"), ("x", np.ones((5, 3), bool), "x"),
    ("x", np.ones((5, 3), complex), "x"), ("x", np.array(["2020-01-01"] * 15, "datetime64[D]").reshape(5, 3), "x"),
    ("x", np.full((5, 3), np.nan), "x"), ("u", np.full((4, 2), np.inf), "u"),
    ("K", np.zeros((3, 2, 3)), "K"), ("u", np.zeros((20, 2)), "u"),
    ("converged", np.array("False"), "converged"), ("iterations", np.array(True), "iterations"),
    ("history.cost", np.array(["1.0", "2.0"]), "history.cost"), ("history.length", np.array(10**9), "history"),
    ("format", np.array("ergodic_sddp.solution/99"), "format"), ("result", np.array(77), "result"),
    ("method", np.array("magic"), "method"),
])
def test_load_solution_refuses_each_tampered_field(tmp_path, name, value, field):
    with pytest.raises(ValueError, match=f"s.npz: {field}"):
        es.load_solution(_tampered(tmp_path, **{name: value}))


@pytest.mark.parametrize("make", ["truncated", "npy", "text", "zip_of_text"])
def test_damaged_or_foreign_files_are_value_errors(tmp_path, make):
    path = tmp_path / "bad.npz"
    if make == "truncated":
        _solution().save(path)
        path.write_bytes(path.read_bytes()[:300])
    elif make == "npy":
        np.save(tmp_path / "bad.npy", np.zeros(3))
        (tmp_path / "bad.npy").rename(path)
    elif make == "text":
        path.write_text("hello")
    else:
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("x.npy", "not an array")
    with pytest.raises(ValueError):
        es.load_solution(path)


def test_a_decompression_bomb_is_refused_before_inflating(tmp_path):
    """An .npz whose x inflates ~1000x (8 MB -> 8 GiB is possible; 256 MiB here) is refused from
    its headers, before anything is inflated."""
    path = tmp_path / "bomb.npz"
    np.savez_compressed(path, x=np.zeros((2**25, 1)), u=np.zeros((1, 1)), K=np.zeros((1, 1, 1)))
    assert path.stat().st_size < 2**20
    with pytest.raises(ValueError, match="would inflate from .* to 256.0 MiB"):
        es.load_solution(path)


def test_a_header_larger_than_its_member_is_refused(tmp_path):
    path = tmp_path / "liar.npz"
    import io
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": (10**9, 3)})
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("x.npy", buf.getvalue() + b"\0" * 64)
    with pytest.raises(ValueError, match="declares 22.4 GiB"):
        es.load_solution(path)


def test_fifo_inputs_are_refused_without_blocking(tmp_path):
    fifo = tmp_path / "pipe.npz"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match="FIFO"):
        es.load_solution(fifo)
    problem = tmp_path / "p.toml"
    os.mkfifo(problem)
    with pytest.raises(ValueError, match="FIFO"):
        problem_file.load(problem)
    from ergodic_sddp.io.search_file import load_search
    search = tmp_path / "s.toml"
    os.mkfifo(search)
    with pytest.raises(ValueError, match="FIFO"):
        load_search(search)
    image = tmp_path / "map.png"
    os.mkfifo(image)
    text = SMALL.replace('type = "gaussian"\nmean = [5.0, 5.0]\ncov = [[1.0, 0.0], [0.0, 1.0]]',
                         'type = "image"\nfile = "map.png"')
    (tmp_path / "q.toml").write_text(text)
    with pytest.raises(ValueError, match="density.file: .*FIFO"):
        problem_file.load(tmp_path / "q.toml")


# --- the policy, float64 and seeds --------------------------------------------------------------
@pytest.fixture(scope="module")
def lq():
    import tomllib
    return problem_file.parse(tomllib.loads(SMALL), Path(".")).problem


def test_policy_refuses_meaningless_solutions_and_inputs(lq):
    N, n, p = lq.horizon, lq.state_dim, lq.control_dim
    good = _solution(N, n, p)
    with pytest.raises(ValueError, match="solution.x"):
        es.Policy(_solution(N, n, p, x=np.full((N + 1, n), np.nan)), lq)
    with pytest.raises(ValueError, match="solution.u"):
        es.Policy(_solution(N, n, p, u=np.zeros((N, p + 1))), lq)
    policy = es.Policy(good, lq)
    s = lq.sensor_dim
    with pytest.raises(TypeError, match="t:"):
        policy("0", np.zeros(s))
    with pytest.raises(TypeError, match="x_measured"):
        policy(0, np.zeros(s) + 1j)
    with pytest.raises(ValueError, match="sol.K"):
        es.simulate(lq, _solution(N, n, p, K=np.full((N, p, n), np.inf)), 2)


def test_float64_is_required_by_policy_simulate_and_rollout(lq):
    import jax
    N, n, p = lq.horizon, lq.state_dim, lq.control_dim
    sol = _solution(N, n, p)
    jax.config.update("jax_enable_x64", False)
    try:
        for call in (lambda: es.Policy(sol, lq), lambda: es.simulate(lq, sol, 2), lambda: es.rollout(lq, sol.u)):
            with pytest.raises(RuntimeError, match="jax_enable_x64 is off"):
                call()
    finally:
        jax.config.update("jax_enable_x64", True)


def test_seeds_are_range_checked(lq):
    sol = _solution(lq.horizon, lq.state_dim, lq.control_dim)
    with pytest.raises(ValueError, match=r"seed: must be an integer in \[0, 2\^53\)"):
        es.simulate(lq, sol, 2, seed=2**70)


# --- 3. every input that sizes work is bounded before the work ----------------------------------
def _never(what):
    """A stand-in for the work that the check must refuse before: it fails the test if it runs (a
    work count, not a wall-clock bound, which a loaded machine can break)."""

    def run(*args, **kwargs):
        raise AssertionError(f"{what} ran before the size was checked")

    return run


def test_fourier_basis_refuses_a_huge_K_from_the_api(monkeypatch):
    from ergodic_sddp.problems import basis

    monkeypatch.setattr(basis, "itertools", types.SimpleNamespace(product=_never("the enumeration of 10^10 indices")))
    with pytest.raises(ValueError, match="K: the solver would need at least .* GiB"):
        es.FourierBasis([10.0, 10.0], K=10**5)


def test_max_iterations_is_bounded_with_an_estimate(lq, tmp_path, capsys):
    with pytest.raises(ValueError, match=r"max_iterations: 100000000 is more than .* \(its history alone would need"):
        es.solve(lq, np.zeros((lq.horizon, lq.control_dim)), max_iterations=10**8)
    problem = tmp_path / "p.toml"
    problem.write_text(SMALL.replace("max_iterations = 2", f"max_iterations = {2**63 - 1}"))
    assert main(["solve", str(problem), "--out", str(tmp_path / "o")]) == 2
    assert "solver.max_iterations: 9223372036854775807 is more than" in one_line_error(capsys)


def test_a_search_monte_carlo_is_bounded_as_a_whole_before_any_search_runs(tmp_path, monkeypatch, capsys):
    """Each search was bounded, the trials' count too (1e6), but not their product: 20 000 trials of
    the large map's five methods (3.7e13 cell evaluations, thousands of CPU-hours) were accepted."""
    from ergodic_sddp.apps import search_run

    monkeypatch.setattr(search_run, "run_search", _never("the search"))
    large_map = Path(__file__).resolve().parents[1] / "examples" / "search_large_map.toml"
    assert main(["search", str(large_map), "--trials", "20000", "--out", str(tmp_path / "o")]) == 2
    line = one_line_error(capsys)
    assert line.startswith("error: --trials: 20000 trials of 5 methods are 3.73e+13 cell evaluations, more than "
                           "the 2e+13 a search Monte Carlo may have ($ERGODIC_SDDP_MAX_SEARCH_MC_WORK raises it)"), line
    assert not (tmp_path / "o").exists()


def test_a_long_search_monte_carlo_says_how_long_it_will_take():
    from ergodic_sddp.apps import search_run

    assert search_run.trials_estimate(2.0, 20, workers=2) is None  # 20 s: no line
    line = search_run.trials_estimate(30.0, 100, workers=1)  # 3000 s
    assert line.startswith("Monte Carlo: 100 trials, about 50 min on this machine (the single searches above "
                           "took 30 s, compilation included; 1 at a time)"), line
    assert "about 8.3 h" in search_run.trials_estimate(300.0, 100, workers=1)
    # the second tryout: on the large map the line came only after five single searches; it comes after the first
    early = search_run.trials_estimate(5 * 60.0, 1000, workers=1, basis="sddp's search above took 60 s")
    assert early == "Monte Carlo: 1000 trials, about 83.3 h on this machine (sddp's search above took 60 s; 1 at a time)"


def _sweep_file(tmp_path, axes: str, montecarlo="rollouts = 0") -> Path:
    (tmp_path / "base.toml").write_text(SMALL)
    path = tmp_path / "s.toml"
    path.write_text(f'base = "base.toml"\n[montecarlo]\n{montecarlo}\n[sweep]\n{axes}\n')
    return path


def test_a_huge_grid_is_refused_before_enumerating(tmp_path, monkeypatch):
    axes = "\n".join(f'"cost.{k}" = {[1 + i / 100 for i in range(100)]}' for k in ("q", "qf", "boundary")) + \
        "\n" + "\n".join(f'"noise.sigma{i}" = {list(range(100))}' for i in range(3))
    monkeypatch.setattr(sweep_file, "_points", _never("the enumeration of the grid's points"))
    with pytest.raises(ValueError, match=r"100 x 100 x 100 x 100 x 100 x 100 values makes 1e\+12 points"):
        sweep_file.load(_sweep_file(tmp_path, axes))


@pytest.mark.parametrize("mode", ["grid", "list"])
def test_a_long_axis_is_counted_before_its_values_are_looked_at(tmp_path, mode, monkeypatch):
    """One axis of 200 000 values: the grid's repeat check compared every value with every earlier one
    (2e10 comparisons, minutes) before the count was checked; the count comes from the lengths first."""
    values = [0.1 + i * 1e-6 for i in range(200_000)]
    path = _sweep_file(tmp_path, f'"noise.sigma" = {values}\n"cost.q" = {values}')
    path.write_text(f'mode = "{mode}"\n' + path.read_text())
    monkeypatch.setattr(sweep_file, "_refuse_repeats", _never("the repeat check of 200 000 values"))
    monkeypatch.setattr(sweep_file, "_points", _never("the enumeration of the points"))
    with pytest.raises(ValueError, match="200000 (x 200000 )?values makes (4e\\+10|2e\\+05) points"):
        sweep_file.load(path)


def test_grid_axes_still_refuse_a_repeated_value(tmp_path):
    with pytest.raises(ValueError, match='sweep."noise.sigma": the value 0.2 appears twice'):
        sweep_file.load(_sweep_file(tmp_path, '"noise.sigma" = [0.1, 0.2, 0.3, 0.2]'))
    with pytest.raises(ValueError, match='sweep."noise.sigma": the value 1.0 appears twice'):
        sweep_file.load(_sweep_file(tmp_path, '"noise.sigma" = [1, 0.5, 1.0]'))


def test_sweep_rollouts_are_bounded_as_in_solve(tmp_path):
    with pytest.raises(ValueError, match=r"rollouts: 1000000000000 rollouts of 2 steps would need about .* GiB"):
        sweep_file.load(_sweep_file(tmp_path, '"noise.sigma" = [0.1]', "rollouts = 1000000000000"))


def test_sweep_rollouts_name_where_they_were_set(tmp_path, capsys):
    """sweep --rollouts 1e12 was blamed on montecarlo.rollouts, a key the file did not set."""
    path = _sweep_file(tmp_path, '"noise.sigma" = [0.1]')
    assert main(["sweep", str(path), "--out", str(tmp_path / "o"), "--rollouts", "1000000000000"]) == 2
    assert one_line_error(capsys).startswith("error: --rollouts: 1000000000000 rollouts of 2 steps would need")
    path = _sweep_file(tmp_path, '"montecarlo.rollouts" = [2, 1000000000000]')
    assert main(["sweep", str(path), "--out", str(tmp_path / "o"), "--rollouts", "5"]) == 2
    assert one_line_error(capsys).startswith('error: sweep."montecarlo.rollouts": 1000000000000 rollouts')


def test_sweep_workers_and_empty_scheduler_are_refused(tmp_path, capsys):
    path = _sweep_file(tmp_path, '"noise.sigma" = [0.1]')
    assert main(["sweep", str(path), "--out", str(tmp_path / "o"), "--workers", "1000"]) == 2
    assert "--workers: 1000 worker processes on" in one_line_error(capsys)
    assert main(["sweep", str(path), "--out", str(tmp_path / "o"), "--scheduler", ""]) == 2
    assert "--scheduler: empty address" in one_line_error(capsys)


@pytest.mark.parametrize("flag, value", [("--sigmas", "0,nan"), ("--dt", "nan"), ("--dt", "0"), ("--substeps", "0"),
                                         ("--rollouts", "1"), ("--max-iterations", "2000000"), ("--boundary", "nan")])
def test_reproduce_names_its_flags_as_typed(tmp_path, capsys, flag, value):
    """StudyConfig's checks named its fields ("sigmas:", "dt:"); --boundary nan failed writing JSON."""
    assert main(["reproduce", "--out", str(tmp_path / "o"), "--quick", "--no-progress", flag, value]) == 2
    err = one_line_error(capsys)
    assert err.startswith(f"error: {flag}: "), err
    assert not (tmp_path / "o").exists()


def test_animate_frames_are_bounded(tmp_path, capsys):
    assert main(["animate", str(tmp_path), "--frames", "1000000"]) == 2
    assert "--frames: 1000000 frames is more than" in one_line_error(capsys)


# --- 4. nothing blocks forever -------------------------------------------------------------------
def test_a_scheduler_that_does_not_speak_dask_errors_in_time():
    """A plain HTTP-like server accepts the connection and never answers the handshake."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()
    accepted = []
    threading.Thread(target=lambda: accepted.append(server.accept()), daemon=True).start()
    start = time.perf_counter()
    try:
        with pytest.raises(ValueError, match="--scheduler: no Dask scheduler answered"):
            dask_cluster.connect(scheduler=f"tcp://127.0.0.1:{server.getsockname()[1]}", timeout=2.0)
    finally:
        server.close()
    assert time.perf_counter() - start < 10


# --- 5. records carry what produced them -----------------------------------------------------------
def test_point_keys_hash_the_files_the_problem_reads(tmp_path):
    """Replacing the image a sweep's base names is a new problem: its points are solved again,
    not taken from the finished ones."""
    np.save(tmp_path / "map.npy", np.ones((8, 8)))
    (tmp_path / "base.toml").write_text(SMALL.replace(
        'type = "gaussian"\nmean = [5.0, 5.0]\ncov = [[1.0, 0.0], [0.0, 1.0]]', 'type = "image"\nfile = "map.npy"'))
    path = tmp_path / "s.toml"
    path.write_text('base = "base.toml"\n[montecarlo]\nrollouts = 0\n[sweep]\n"noise.sigma" = [0.1, 0.2]\n')
    before = [p.key for p in sweep_file.load(path).points]
    assert before == [p.key for p in sweep_file.load(path).points]
    grid = np.ones((8, 8))
    grid[0, 0] = 5.0
    np.save(tmp_path / "map.npy", grid)
    after = [p.key for p in sweep_file.load(path).points]
    assert not set(before) & set(after)


def test_point_keys_hash_user_model_modules(tmp_path):
    (tmp_path / "robots_h21.py").write_text("import ergodic_sddp as es\ndef bot(sigma=0.0, noise='brownian'):\n"
                                            "    return es.unicycle(sigma, noise_reading=noise)\n")
    raw = {"dynamics": {"model": "robots_h21:bot"}}
    first = sweep_file.input_digest(raw, tmp_path)
    (tmp_path / "robots_h21.py").write_text((tmp_path / "robots_h21.py").read_text() + "# changed\n")
    assert first and sweep_file.input_digest(raw, tmp_path) != first


def _point(sigma):
    return sweep_file.Point(0, {"noise.sigma": sigma}, {"noise": {"sigma": sigma}}, 0, 0)


def _store(folder, point):
    row = {c: None for c in sweep_records.RESULT_COLUMNS}
    row.update(point=point.key, status="converged", rollouts=0, nominal_cost=point.values["noise.sigma"])
    arrays = {"x": np.zeros((3, 2)), "u": np.zeros((2, 1)), "K": np.zeros((2, 1, 2))}
    sweep_records.store_result(folder, point, {"row": row, "arrays": arrays})


def test_records_that_lie_or_are_damaged_are_recomputed(tmp_path):
    a, b, c, d = (_point(s) for s in (0.1, 0.2, 0.3, 0.4))
    with store.Folder.open(tmp_path / "R", "sweep") as folder:
        for p in (a, b, c, d):
            _store(folder, p)
    points = tmp_path / "R" / "points"
    (points / f"{b.key}.json").write_bytes((points / f"{a.key}.json").read_bytes())  # A's record over B's
    npz = points / f"{c.key}.npz"
    npz.write_bytes(npz.read_bytes()[:100])                                          # truncated arrays
    (points / f"{d.key}.json").write_text('{"key": "%s"}' % d.key)                   # a record without row
    said = []
    done = sweep_records.finished(tmp_path / "R", [a, b, c, d], log=said.append)
    assert done == {a.key}
    assert any(f"{b.key}.json: holds the record of point {a.key!r}" in m for m in said)
    assert any(f"{c.key}.npz: missing or damaged" in m for m in said)
    assert any(f"{d.key}.json: not a point record" in m for m in said)


def test_a_key_that_is_not_a_hash_is_refused(tmp_path):
    with pytest.raises(store.StoreError, match="is not a point hash"):
        sweep_records.load_record(tmp_path, "../../etc/evil")


# --- 6. user models and images ---------------------------------------------------------------------
def test_a_user_model_that_exits_is_one_line(tmp_path, capsys):
    (tmp_path / "quitter_h21.py").write_text("import sys\ndef bot(sigma=0.0):\n    sys.exit(0)\n")
    text = SMALL.replace('model = "unicycle"', 'model = "quitter_h21:bot"\nstate_dim = 4\ncontrol_dim = 2\n'
                                               'explored = [0, 1]')
    (tmp_path / "p.toml").write_text(text)
    assert main(["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "dynamics.model: quitter_h21:bot(sigma) raised SystemExit (it called sys.exit(0)" in one_line_error(capsys)


def test_a_user_module_named_like_the_standard_library_is_named(tmp_path, capsys):
    (tmp_path / "json.py").write_text("def bot(sigma=0.0):\n    pass\n")
    text = SMALL.replace('model = "unicycle"', 'model = "json:bot"\nstate_dim = 4\ncontrol_dim = 2\nexplored = [0, 1]')
    (tmp_path / "p.toml").write_text(text)
    assert main(["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "'json' is the name of a Python standard module" in one_line_error(capsys)


def test_complex_arrays_are_refused_and_exif_orientation_honoured(tmp_path):
    from PIL import Image
    from ergodic_sddp.io.images import load_image
    np.save(tmp_path / "c.npy", np.ones((4, 4), complex))
    with pytest.raises(ValueError, match="complex128 values; the map needs real numbers"):
        load_image(tmp_path / "c.npy", [1.0, 1.0])
    # a 4 x 2 picture, bright in its top-left pixel, stored with orientation 6 (shown rotated 90 degrees
    # clockwise): the shown picture is 2 wide and 4 tall, bright at its top right
    img = Image.new("L", (4, 2), 0)
    img.putpixel((0, 0), 255)
    exif = Image.Exif()
    exif[0x0112] = 6
    img.save(tmp_path / "o.jpg", exif=exif, quality=100)
    values = load_image(tmp_path / "o.jpg", [1.0, 1.0])  # values[i_x, i_y], i_y = 0 at the bottom
    assert values.shape == (2, 4)
    assert np.unravel_index(values.argmax(), values.shape) == (1, 3)


@pytest.mark.parametrize("old, new, message", [
    ("T = 1.0\ndt = 0.5", "T = 1e308\ndt = 1e-308", "horizon.dt: T / dt is not a finite number of steps"),
    ("lengths = [10.0, 10.0]", "lengths = [1e308, 1e308]", "domain.lengths: the domain's size overflows"),
])
def test_overflowing_numbers_name_their_key(old, new, message):
    """T = 1e308, dt = 1e-308 was an OverflowError ("unexpected"); huge lengths blamed the density."""
    import tomllib
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the one-line error must come before any numpy overflow warning
        with pytest.raises(ValueError, match=message):
            problem_file.parse(tomllib.loads(SMALL.replace(old, new)), Path("."))


def test_a_guess_whose_rollout_overflows_is_named(tmp_path, capsys):
    """solver.guess = [1e308, 1e308] failed when summary.json was written ("Out of range float values
    are not JSON compliant: nan"): the solve's start is refused with one line naming the key."""
    problem = tmp_path / "p.toml"
    problem.write_text(tiny_problem_file(sigma=0.2, dt=0.5, max_iterations=2, guess=[1e308, 1e308]))
    assert main(["solve", str(problem), "--out", str(tmp_path / "o")]) == 2
    assert "error: solver.guess: the rollout of this initial input is not finite" in one_line_error(capsys)
    assert not (tmp_path / "o" / "summary.json").exists() and not (tmp_path / "o" / "solution.npz").exists()
    # the folder the failed run made stays out of git like a finished one (found by a fresh-clone tryout)
    from ergodic_sddp.apps.runs import GITIGNORE
    assert (tmp_path / "o" / ".gitignore").read_text() == GITIGNORE


def _drawable(tmp_path, tamper=lambda stage: None) -> Path:
    """A small solve folder that plot draws, after ``tamper(folder)`` changed its files."""
    out = tmp_path / "o"
    with store.Folder.open(out, "solve") as folder:
        with folder.staging() as stage:
            store.write_json(stage / "figure.json", {"method": "sddp", "lengths": [10.0, 10.0], "K": 3, "dim": 2,
                                                     "explored": [[0, 1]], "sensor_dim": 4})
            x = np.array([[8.0, 8.0, 0.0, 1.5], [7.5, 8.2, 0.5, 1.6], [7.0, 8.5, 0.6, 1.7]])
            np.savez(stage / "solution.npz", x=x, u=np.full((2, 2), 0.1), K=np.zeros((2, 2, 4)), t=np.arange(3.0))
            np.savez(stage / "density.npz", grid=np.ones((4, 4)))
            tamper(stage)
            folder.switch(stage)
    return out


def test_plot_draws_the_untampered_folder(tmp_path):
    assert main(["plot", str(_drawable(tmp_path))]) == 0  # so that each refusal below is the tampering's


@pytest.mark.parametrize("tamper, message", [
    (lambda out: _edit_json(out / "figure.json", sensor_dim=-5), "figure.json: sensor_dim: expected an integer in"),
    (lambda out: np.savez(out / "density.npz", grid=np.full((4, 4), np.nan)), "density.npz: grid must be"),
    (lambda out: _edit_npz(out / "solution.npz", x=np.inf), "solution.npz: x: holds NaN or infinite values"),
    (lambda out: _edit_npz(out / "solution.npz", u=np.nan), "solution.npz: u: holds NaN or infinite values"),
    # x lost columns: figure.json's sensor_dim = 4 was blamed; the solution disagrees with its own gains
    (lambda out: _transform_npz(out / "solution.npz", x=lambda x: x[:, :2]), "solution.npz: K: expected shape"),
    (lambda out: _transform_npz(out / "solution.npz", t=lambda t: t[::-1]), "solution.npz: t: the times must"),
    (lambda out: _transform_npz(out / "solution.npz", t=lambda t: 0 * t), "solution.npz: t: the times must"),
    (lambda out: _transform_npz(out / "solution.npz", x=lambda x: 1e300 * x),
     "solution.npz: x: holds values as large as 8.5e+300"),
    (lambda out: _edit_json(out / "figure.json", state_names=["X"]), "figure.json: state_names: expected a list"),
])
def test_plot_refuses_tampered_data(tmp_path, capsys, tamper, message):
    """plot drew a path with sensor_dim = -5, an all-NaN density, an all-inf path, a reversed t, an x
    scaled by 1e300 or NaN inputs with exit 0, and blamed figure.json for x's lost columns."""
    out = _drawable(tmp_path, tamper)
    assert main(["plot", str(out)]) == 2
    err = one_line_error(capsys)
    assert message in err, err
    assert err.endswith(f"run `ergodic-sddp solve FILE --out {out}` again to rewrite the folder"), err


@pytest.mark.parametrize("damaged", ["solution.npz", "density.npz", "figure.json"])
def test_plot_says_what_to_run_about_a_damaged_file(tmp_path, capsys, damaged):
    """"delete it to recompute" was advised by plot, which cannot recompute."""
    out = _drawable(tmp_path, lambda stage: (stage / damaged).write_bytes((stage / damaged).read_bytes()[:40]))
    assert main(["plot", str(out)]) == 2
    err = one_line_error(capsys)
    assert f"{damaged}: " in err and "delete it" not in err, err
    assert err.endswith(f"run `ergodic-sddp solve FILE --out {out}` again to rewrite the folder"), err


def test_a_damaged_manifest_is_not_advised_away(tmp_path, capsys):
    """"delete it or use another folder" for manifest.json: without it the folder is no run's to take."""
    out = _drawable(tmp_path)
    (out / store.MANIFEST).write_text("{")
    assert main(["plot", str(out)]) == 2
    err = one_line_error(capsys)
    assert "manifest.json: unreadable" in err and err.endswith(store.LOST_MANIFEST), err


def test_plot_names_every_kind_of_folder_it_draws(tmp_path, capsys):
    """"holds no `solve`, `reproduce` or `sweep` result" left out search folders."""
    assert main(["plot", str(tmp_path)]) == 2
    assert "is not a result folder of `solve`, `reproduce`, `sweep` or `search`" in one_line_error(capsys)
    with store.Folder.open(tmp_path / "study", "study"):
        pass
    assert main(["animate", str(tmp_path / "study")]) == 2
    assert "holds a `reproduce` result; give a result folder of `solve` or `search`" in one_line_error(capsys)


def _edit_json(path, **change):
    path.write_text(json.dumps({**json.loads(path.read_text()), **change}))


def _transform_npz(path, **change):
    with np.load(path) as d:
        arrays = {k: d[k] for k in d.files}
    np.savez(path, **{**arrays, **{k: f(arrays[k]) for k, f in change.items()}})


def _edit_npz(path, **fill):
    with np.load(path) as d:
        arrays = {k: d[k] for k in d.files}
    for k, v in fill.items():
        arrays[k] = np.full_like(arrays[k], v)
    np.savez(path, **arrays)


def test_errors_with_parts_survive_pickling():
    """A sweep worker's error reaches the client pickled: ParameterError(name, why) and
    StoreError(problem, advice) must come back whole (an __init__ of two arguments does not by itself)."""
    import pickle
    from ergodic_sddp.core.checks import ParameterError
    back = pickle.loads(pickle.dumps(ParameterError("dt", "must be > 0")))
    assert (str(back), back.name, back.why) == ("dt: must be > 0", "dt", "must be > 0")
    back = pickle.loads(pickle.dumps(store.StoreError("f.npz: damaged", "delete it")))
    assert (str(back), back.problem, back.advice) == ("f.npz: damaged; delete it", "f.npz: damaged", "delete it")


@pytest.mark.parametrize("text", ["0,,0.1", "0,0.1,", "0;0.1"])
def test_sigmas_with_an_empty_or_bad_item_are_refused_naming_the_flag_once(text, capsys):
    """`--sigmas 0,,0.1` is refused naming the flag, not read as 0, 0.1 (a real study)."""
    with pytest.raises(SystemExit) as info:
        main(["reproduce", "--sigmas", text, "--out", "unused"])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: --sigmas: ") and err.count("--sigmas") == 1, err
