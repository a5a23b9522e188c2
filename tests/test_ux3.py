"""What the third fresh-clone tryout found: Ctrl-C from the first instant, the history of a solve
with a huge iteration limit, messages that say what is true (issues 20 and 21)."""
import gc
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from helpers import tiny_problem_file

ROOT = Path(__file__).resolve().parents[1]


def console_script() -> str:
    """The ``module:function`` the installed ``ergodic-sddp`` command runs (pyproject.toml)."""
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]["ergodic-sddp"]


def _run_console_script(args, cwd, sigint_after=None):
    module, function = console_script().split(":")
    command = [sys.executable, "-c", f"import sys; from {module} import {function}; sys.exit({function}())", *args]
    proc = subprocess.Popen(command, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if sigint_after is not None:
        time.sleep(sigint_after)
        proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=300)
    return proc.returncode, out, err


# --- 1. Ctrl-C while the command starts (JAX being imported) ------------------------------------
@pytest.mark.parametrize("delay", [0.2, 0.5, 1.0])
def test_ctrl_c_while_the_command_starts_is_exit_130_and_one_line(tmp_path, delay):
    """Before: a SIGINT during `import jax` was ignored inside JAX's gc callback (the solve then ran
    to its end, exit 0) or printed a traceback from inside JAX."""
    (tmp_path / "p.toml").write_text(tiny_problem_file(max_iterations=1000))
    rc, out, err = _run_console_script(["solve", "p.toml", "--out", "o", "--no-progress"], tmp_path, delay)
    assert rc == 130, (rc, out, err)
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert len(err.strip().splitlines()) == 1 and err.startswith("interrupted"), err
    assert "results in" not in out and not (tmp_path / "o" / "solution.npz").exists()


def test_ctrl_c_inside_a_gc_callback_is_delivered_after_it():
    """Python ignores an exception raised in a gc callback; the console script's handler delivers
    the Ctrl-C again once the callback has returned. Run in a fresh interpreter: a test worker's
    own SIGINT disposition (pytest-xdist's) must not decide the outcome."""
    script = """
import gc, signal, time
import ergodic_sddp_entry as entry
handler = entry.Interrupts()
handler.started()
fired = []
def callback(phase, info):
    if phase == "start" and not fired:
        fired.append(True)
        signal.raise_signal(signal.SIGINT)  # the handler runs here, inside the callback
signal.signal(signal.SIGINT, handler)
gc.callbacks.append(callback)
try:
    gc.collect()
    time.sleep(5)  # the redelivered SIGINT ends this sleep after REDELIVER_SECONDS
    print("not delivered")
except KeyboardInterrupt:
    print("delivered" if fired else "no callback")
"""
    env = {k: v for k, v in os.environ.items()}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, env=env,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert out.stdout.strip() == "delivered", (out.stdout, out.stderr)


def test_the_console_script_leaves_an_ignored_sigint_alone():
    """An ignored SIGINT (a background job) and a SIGTERM handler set by a host program stay theirs;
    with SIGTERM at its default only SIGTERM is taken."""
    import ergodic_sddp_entry as entry
    host = lambda signum, frame: None
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN), signal.signal(signal.SIGTERM, host)
    try:
        assert entry.install() is None
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN and signal.getsignal(signal.SIGTERM) is host
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        handler = entry.install()
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN and signal.getsignal(signal.SIGTERM) is handler
    finally:
        signal.signal(signal.SIGINT, previous[0])
        signal.signal(signal.SIGTERM, previous[1])


# --- 3. each command's interrupt text is its own ------------------------------------------------
def _stop(*args, **kwargs):
    raise KeyboardInterrupt


@pytest.mark.parametrize("where", ["starting", "solving"])
def test_an_interrupted_solve_does_not_promise_a_resume(tmp_path, monkeypatch, where):
    """Before: a solve stopped before its work began printed reproduce's "files already finished
    are kept; rerun the same command to resume"; a solve does not resume."""
    from ergodic_sddp.apps import cli, runs
    from ergodic_sddp.core import compile_cache
    (tmp_path / "p.toml").write_text(tiny_problem_file())
    monkeypatch.setattr(*((compile_cache, "enable_compile_cache", _stop) if where == "starting" else
                          (runs, "solve_to_directory", _stop)))
    monkeypatch.chdir(tmp_path)
    result = _stderr_of(cli.main, ["solve", "p.toml", "--out", "o", "--no-progress"])
    assert result.rc == 130
    assert "resume" not in result.text and "rerun" not in result.text, result.text
    assert len(result.text.strip().splitlines()) == 1, result.text


def test_a_solve_interrupted_while_drawing_keeps_its_results(tmp_path, monkeypatch):
    """Before: Ctrl-C while the figures were drawn, after the solve (and its simulations) had
    finished and been printed, discarded the whole result set (found by a fresh-clone tryout);
    now the results are kept, the summary says so, and `plot` draws the figures."""
    import json
    from ergodic_sddp.apps import cli, runs
    (tmp_path / "p.toml").write_text(tiny_problem_file())
    monkeypatch.setattr(runs, "_draw_into", _stop)
    monkeypatch.chdir(tmp_path)
    result = _stderr_of(cli.main, ["solve", "p.toml", "--out", "o", "--no-progress"])
    assert result.rc == 130 and "draws the figures" in result.text, result.text
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["interrupted"] == runs.FIGURES_STOPPED and summary["iterations"] > 0
    assert (tmp_path / "o" / "solution.npz").is_file()
    monkeypatch.undo()
    assert cli.main(["plot", str(tmp_path / "o")]) == 0
    assert list((tmp_path / "o").glob("*.png"))


class _Result:
    def __init__(self, rc, text):
        self.rc, self.text = rc, text


def _stderr_of(function, argv):
    import contextlib
    import io
    buffer = io.StringIO()
    with contextlib.redirect_stderr(buffer):
        try:
            rc = function(argv)
        except SystemExit as exc:  # a usage mistake (argparse)
            rc = exc.code
    return _Result(rc, buffer.getvalue())


# --- 2. the history a chunk carries does not grow with max_iterations ---------------------------
def _tiny_loaded(tmp_path, max_iterations=1000):
    from ergodic_sddp.io import problem_file
    path = tmp_path / "p.toml"
    path.write_text(tiny_problem_file(max_iterations=max_iterations))
    return problem_file.load(path)


def _state_bytes(loaded, max_iterations):
    """Bytes of the loop state a chunk takes in and gives back (traced, not compiled)."""
    import jax
    import numpy as np
    from ergodic_sddp.solver import loop
    from ergodic_sddp.solver.options import SolverOptions, compile_settings
    settings, program = compile_settings(SolverOptions.build(None, {"max_iterations": max_iterations}), "sddp",
                                         structured=True, limited=False)
    shapes = jax.eval_shape(lambda p, u, s: loop.start(p, u, s, program=program), loaded.problem,
                            np.asarray(loaded.initial_guess()), settings)
    return sum(np.prod(a.shape) * a.dtype.itemsize for a in jax.tree_util.tree_leaves(shapes))


def test_the_state_a_chunk_carries_does_not_grow_with_max_iterations(tmp_path):
    """Before: the history was preallocated for max_iterations on the device and copied with every
    chunk (a chunk per iteration while a callback listens): at max_iterations = 1e6, 72 MB an
    iteration, each iteration ~40x slower."""
    loaded = _tiny_loaded(tmp_path)
    assert _state_bytes(loaded, 10) == _state_bytes(loaded, 10**6)


def test_a_history_longer_than_the_device_ring_is_kept_whole(tmp_path, monkeypatch):
    """With a ring of 8 entries the solve's history (and what a callback hears) is the history of
    the same solve with a ring longer than it: every entry copied to the host between chunks.
    (About 15 s on a busy 2-core machine: a ring of 8 is a program shape of its own, compiled here.)"""
    import dataclasses
    import ergodic_sddp as es
    from ergodic_sddp.solver import options
    loaded = _tiny_loaded(tmp_path)
    run = lambda callback=None: es.solve(loaded.problem, loaded.initial_guess(), max_iterations=40,
                                         callback=callback)
    whole = run()
    assert whole.iterations > 20
    monkeypatch.setattr(options, "HISTORY_LENGTH", 8)
    heard = []
    as_text = lambda records: [repr(dataclasses.astuple(r)) for r in records]  # NaN equals NaN here
    for sol in (run(), run(heard.append)):
        assert sol.iterations == whole.iterations and sol.status == whole.status
        assert as_text(sol.history) == as_text(whole.history)
    assert as_text(heard) == as_text(whole.history)


# --- 8. what a rejected iteration records -------------------------------------------------------
def test_a_rejected_iteration_records_no_gradient_of_its_failed_model(tmp_path):
    """Before: rejected iterations recorded the gradient of their failed pass, ~1e18 (tryout 2), at a
    nominal whose accepted neighbours measured ~1. Now NaN (IterationRecord says why)."""
    import math
    import ergodic_sddp as es
    loaded = _tiny_loaded(tmp_path)
    sol = es.solve(loaded.problem, loaded.initial_guess(), max_iterations=40)
    rejected = [r for r in sol.history if not r.accepted]
    accepted = [r for r in sol.history if r.accepted]
    assert rejected and accepted
    assert all(math.isnan(r.gradient) for r in rejected), [r.gradient for r in rejected]
    assert all(math.isfinite(r.gradient) for r in accepted)
    assert all(r.merit == r.merit_before and r.step == 0 for r in rejected)  # the nominal did not move


# --- 5, 6, 7: damaged folders and files, in the words of the command that reads them -----------
@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    """A finished `solve` folder of the tiny problem (3 iterations), copied by each test that tampers."""
    from ergodic_sddp.apps import cli
    root = tmp_path_factory.mktemp("solved")
    (root / "p.toml").write_text(tiny_problem_file())
    assert cli.main([
        "solve", str(root / "p.toml"), "--out", str(root / "R"), "--no-progress"]) == 0
    return root


def _copy(solved, tmp_path, name="D"):
    import shutil
    return Path(shutil.copytree(solved / "R", tmp_path / name))


def _tamper(path, **changes):
    """Rewrite the .npz ``path`` with some arrays changed (``f(array) -> array``)."""
    import numpy as np
    with np.load(path) as d:
        arrays = {k: d[k] for k in d.files}
    arrays.update({k: f(arrays[k]) for k, f in changes.items()})
    np.savez(path, **arrays)


def _cli(argv):
    from ergodic_sddp.apps import cli
    return _stderr_of(cli.main, argv)


def test_plot_without_density_npz_says_what_to_run(solved, tmp_path):
    """Before: "D/density.npz does not exist" and nothing about what to do."""
    d = _copy(solved, tmp_path)
    (d / "density.npz").unlink()
    result = _cli(["plot", str(d)])
    assert result.rc == 2 and "density.npz" in result.text
    assert f"ergodic-sddp solve FILE --out {d}` again" in result.text, result.text


def test_plot_calls_a_manifest_that_is_not_an_object_invalid(solved, tmp_path):
    """Before: "D has no manifest.json" for a manifest.json that is there but is `[1, 2]`."""
    d = _copy(solved, tmp_path)
    (d / "manifest.json").write_text("[1, 2]")
    result = _cli(["plot", str(d)])
    assert result.rc == 2 and "not a valid manifest" in result.text and "has no" not in result.text, result.text


def test_plot_of_a_path_that_does_not_exist_says_so(tmp_path):
    result = _cli(["plot", str(tmp_path / "nowhere")])
    assert result.rc == 2 and "does not exist" in result.text, result.text


@pytest.mark.parametrize("damage,says", [
    ({"x": lambda x: x * float("nan")}, "x: holds NaN"),
    ({"x": lambda x: x[:10]}, "expected"),
    ({"x": lambda x: x * 1e300}, "x: holds values as large as"),
    ({"u": lambda u: u * float("nan")}, "u: holds NaN"),
    ("truncate", "cannot read"),
])
def test_a_warm_start_is_checked_as_plot_checks_it(solved, tmp_path, damage, says):
    """Before: a solution.npz whose x is broken was accepted as a warm start (only u was read); a NaN
    u was reported as a shape mismatch; a truncated file got "delete it to recompute"."""
    d = _copy(solved, tmp_path)
    if damage == "truncate":
        data = (d / "solution.npz").read_bytes()
        (d / "solution.npz").write_bytes(data[: len(data) // 2])
    else:
        _tamper(d / "solution.npz", **damage)
    (tmp_path / "p.toml").write_text(tiny_problem_file())
    result = _cli(["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "W"), "--warm-start", str(d),
                   "--no-progress"])
    assert result.rc == 2 and result.text.startswith("error: --warm-start:"), result.text
    assert says in result.text and "delete it" not in result.text, result.text
    assert not (tmp_path / "W" / "solution.npz").exists()
    assert _cli(["plot", str(d)]).rc == 2  # the same file, refused by plot too


def test_load_solution_of_a_missing_file_is_file_not_found(tmp_path):
    """Before: ValueError only. Now a FileNotFoundError, still a ValueError (the documented type)."""
    import ergodic_sddp as es
    with pytest.raises(FileNotFoundError) as caught:
        es.load_solution(tmp_path / "missing.npz")
    assert isinstance(caught.value, ValueError) and "does not exist" in str(caught.value)


def test_load_solution_and_plot_refuse_huge_values_alike(solved, tmp_path):
    """Before: x * 1e300 loaded through the API while `plot` refused it (past 1e150)."""
    import ergodic_sddp as es
    d = _copy(solved, tmp_path)
    _tamper(d / "solution.npz", x=lambda x: x * 1e300)
    with pytest.raises(ValueError, match="x: holds values as large as"):
        es.load_solution(d / "solution.npz")
    result = _cli(["plot", str(d)])
    assert result.rc == 2 and "x: holds values as large as" in result.text


# --- 9. reproduce --max-iterations 0 -----------------------------------------------------------
@pytest.mark.parametrize("value", ["0", "-1"])
def test_reproduce_needs_at_least_one_iteration(tmp_path, value):
    result = _cli(["reproduce", "--out", str(tmp_path / "r"), "--max-iterations", value, "--quick"])
    assert result.rc == 2 and "--max-iterations" in result.text and ">= 1" in result.text, result.text
    assert not (tmp_path / "r").exists()


# --- 4. the sweep's point cap and its interrupt message ----------------------------------------
def test_the_point_cap_suggests_list_mode_only_to_a_grid():
    from ergodic_sddp.core.resources import MAX_SWEEP_POINTS, check_sweep_points
    with pytest.raises(ValueError) as grid:
        check_sweep_points(MAX_SWEEP_POINTS + 1, "a grid", mode="grid")
    with pytest.raises(ValueError) as listed:
        check_sweep_points(MAX_SWEEP_POINTS + 1, "a list", mode="list")
    assert 'mode = "list"' in str(grid.value) and 'mode = "list"' not in str(listed.value)


def test_the_point_cap_is_in_sweep_help_and_the_readme():
    from ergodic_sddp.apps import cli
    from ergodic_sddp.core.resources import MAX_SWEEP_POINTS
    import contextlib
    import io
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        cli.main(["sweep", "--help"])
    assert f"at most {MAX_SWEEP_POINTS} points" in " ".join(out.getvalue().split())
    section = (ROOT / "README.md").read_text().split("## Sweeps on Dask")[1].split("\n## ")[0]
    assert f"{MAX_SWEEP_POINTS:,}".replace(",", " ") + " points" in section


def test_a_sweep_stopped_while_it_checks_its_points_does_not_claim_kept_points(tmp_path, monkeypatch):
    """Before: "finished points are kept in OUT/points" while OUT did not exist yet."""
    from ergodic_sddp.io import sweep_file
    monkeypatch.setattr(sweep_file, "load", _stop)
    (tmp_path / "s.toml").write_text("")
    result = _cli(["sweep", str(tmp_path / "s.toml"), "--out", str(tmp_path / "S"), "--no-progress"])
    assert result.rc == 130 and "are kept" not in result.text and "does not exist" in result.text, result.text


def test_ctrl_c_in_the_monte_carlo_keeps_the_finished_solve(tmp_path, monkeypatch):
    """Found by trying it (ux3): Ctrl-C during `solve --rollouts N`'s Monte Carlo discarded the whole
    finished solve. Now the solve is kept (exit 130, summary.json says so), without rollouts.npz."""
    import json
    from ergodic_sddp.apps import runs
    (tmp_path / "p.toml").write_text(tiny_problem_file())

    def stopped(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(runs, "simulate", stopped)
    result = _cli(["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "R"), "--rollouts", "50",
                   "--no-progress"])
    assert result.rc == 130 and "kept" in result.text and len(result.text.strip().splitlines()) == 1, result.text
    summary = json.loads((tmp_path / "R" / "summary.json").read_text())
    assert summary["interrupted"] and "monte_carlo" not in summary and summary["iterations"] == 3
    assert not (tmp_path / "R" / "rollouts.npz").exists()
    assert _cli(["plot", str(tmp_path / "R")]).rc == 0


def test_a_solve_with_a_nan_expected_cost_writes_null_not_a_json_error(tmp_path):
    """Found by trying it (ux3): `--sigma 1e308` ended in "error: Out of range float values are not
    JSON compliant: nan" after the solve; the result (the nominal, its status) is now kept with
    null where a number is not finite."""
    import json
    (tmp_path / "p.toml").write_text(tiny_problem_file())
    result = _cli(["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "R"), "--sigma", "1e308",
                   "--no-progress"])
    assert result.rc == 0 and "JSON" not in result.text, result.text
    assert "did not converge" in result.text and "raise solver.max_iterations" not in result.text  # it failed
    summary = json.loads((tmp_path / "R" / "summary.json").read_text())
    assert summary["expected_cost"] is None and summary["cost"] > 0 and not summary["converged"]


def test_a_warm_start_that_is_a_file_is_named(tmp_path):
    """Found by trying it (ux3): `--warm-start problem.toml` said "problem.toml/solution.npz: Not a directory"."""
    (tmp_path / "p.toml").write_text(tiny_problem_file())
    result = _cli(["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "R"), "--warm-start",
                   str(tmp_path / "p.toml"), "--no-progress"])
    assert result.rc == 2 and result.text.startswith("error: --warm-start:") and "not a folder" in result.text


@pytest.mark.parametrize("argv,flag", [
    (["reproduce", "--substeps", "1.5"], "--substeps"),
    (["animate", "nowhere", "--frames", "2.5"], "--frames"),
])
def test_whole_number_flags_say_so_in_one_style(argv, flag):
    """Found by trying it (ux3): `--substeps 1.5` gave argparse's "invalid int value"."""
    result = _cli(argv)
    assert result.rc == 2 and f"{flag}: expected a whole number" in result.text, result.text


def test_whole_number_flags_take_the_e_notation(tmp_path):
    from ergodic_sddp.apps import cli
    assert cli._at_least_one("1e3") == 1000 and cli._count("2e1") == 20


def test_ctrl_c_after_the_command_returned_ends_with_its_status():
    """Found by trying it (ux3): a second Ctrl-C while Dask's atexit function closed the cluster
    printed a traceback from inside Dask. Once the command has returned, Ctrl-C ends the process
    at once with the command's exit status."""
    code = ("import atexit, os, signal, time, ergodic_sddp_entry as entry\n"
            "handler = entry.install()\n"
            "handler.started()\n"
            "handler.finished(3)\n"
            "atexit.register(lambda: (os.kill(os.getpid(), signal.SIGINT), time.sleep(5)))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3 and "Traceback" not in proc.stderr, proc.stderr


def test_a_local_clusters_processes_are_started_deaf_to_ctrl_c():
    """Found by trying it (ux3): Ctrl-C during a sweep printed a traceback from a Dask worker process
    (the terminal's SIGINT reaches the whole process group). Threads and processes started while a
    local cluster is made inherit a blocked SIGINT; the client's main thread gets it back after."""
    import threading
    from ergodic_sddp.apps.sweep import ctrl_c_for_this_process_only
    child = [sys.executable, "-c", "import signal; print(signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, []))"]
    seen = {}
    with ctrl_c_for_this_process_only():
        thread = threading.Thread(target=lambda: seen.update(out=subprocess.run(child, capture_output=True,
                                                                               text=True).stdout.strip()))
        thread.start()
        thread.join()
    assert seen["out"] == "True"
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, [])


def test_plot_of_a_sweep_without_sweep_json_says_what_to_run(tmp_path):
    """Found by trying it (ux3): "error: S/sweep.json does not exist", no advice."""
    (tmp_path / "S").mkdir()
    (tmp_path / "S" / "manifest.json").write_text('{"kind": "sweep", "files": [], "complete": true}')
    result = _cli(["plot", str(tmp_path / "S")])
    assert result.rc == 2 and "lacks sweep.json" in result.text and "ergodic-sddp sweep FILE --out" in result.text, \
        result.text


@pytest.mark.parametrize("method", ["sddp", "../../outside"])
def test_plot_of_a_search_reads_its_runs_inside_the_folder_and_says_what_to_run(tmp_path, method):
    """Found by trying it (ux3): a deleted runs/sddp.npz was "does not exist" with no advice, and a method
    name in search.json was joined to the folder's path unchecked."""
    from ergodic_sddp.apps import search_run
    (tmp_path / "outside.npz").write_bytes(b"")
    with pytest.raises(ValueError) as caught:
        search_run._runs(tmp_path, {"methods": [method], "runs": {method: {}}})
    text = str(caught.value)
    assert ("ergodic-sddp search FILE --out DIR` again" in text) if method == "sddp" else ("not a name inside" in text)


def test_a_list_mode_sweep_file_past_the_cap_is_not_told_to_use_list_mode():
    from ergodic_sddp.core.resources import MAX_SWEEP_POINTS
    from ergodic_sddp.io import sweep_file
    examples = Path(__file__).resolve().parents[1] / "examples"
    data = {"base": "sweep_base.toml", "mode": "list",
            "sweep": {"noise.sigma": [0.01 * i for i in range(MAX_SWEEP_POINTS + 1)]}}
    with pytest.raises(ValueError) as refused:
        sweep_file.parse(data, examples)
    assert "points" in str(refused.value) and 'mode = "list"' not in str(refused.value)


def test_simulate_refuses_a_monte_carlo_that_cannot_fit_before_any_work():
    import numpy as np
    import ergodic_sddp as es
    from helpers import paper_guess, paper_problem
    problem = paper_problem(sigma=0.3, horizon=6, dt=0.1, K=2)
    solution = es.solve(problem, paper_guess(6), max_iterations=1)
    with pytest.raises(ValueError) as refused:   # (before the check: minutes of work, then killed for memory)
        es.simulate(problem, solution, 10**12)
    assert "n_rollouts" in str(refused.value) and "1000000000000 rollouts" in str(refused.value)
    assert np.isfinite(es.simulate(problem, solution, 4).ergodic_cost).all()


def test_a_huge_time_is_named_in_a_short_line():
    import ergodic_sddp as es
    from helpers import paper_guess, paper_problem
    problem = paper_problem(sigma=0.3, horizon=6, dt=0.1, K=2)
    policy = es.Policy(es.solve(problem, paper_guess(6), max_iterations=1), problem)
    with pytest.raises(ValueError) as refused:
        policy(1e300, problem.x0[:problem.sensor_dim])
    assert "t: step 1e+301 is outside the horizon [0, 5]" in str(refused.value) and len(str(refused.value)) < 80


# --- the fresh-clone tryout of the merged tree ---------------------------------------------------
def test_bench_refuses_repeat_counts_below_one_and_a_missing_sweep_file(tmp_path):
    """--solve-repeats 0 crashed (UnboundLocalError), --repeats 0 or -1 started benchmarking, and a
    missing --sweep file printed two header lines then an 'unexpected' error."""
    for flag in ("--repeats", "--solve-repeats"):
        for value in ("0", "-1", "1.5"):
            result = _cli(["bench", flag, value, "--json", str(tmp_path / "b.json")])
            assert result.rc == 2 and flag in result.text and ">= 1" in result.text, result.text
    result = _cli(["bench", "--sweep", str(tmp_path / "none.toml")])
    assert result.rc == 2 and result.text.startswith("error: --sweep:") and "unexpected" not in result.text
    assert len(result.text.strip().splitlines()) == 1, result.text
    assert not (tmp_path / "b.json").exists()


def test_search_refuses_trials_and_grids_that_cannot_fit_before_running(tmp_path):
    """--trials 1e11 ran every method, then died of a MemoryError; grid = [100000, 100000] of an XLA
    out-of-memory error: both 'unexpected'."""
    from ergodic_sddp.io.search_file import parse_search
    examples = Path(__file__).resolve().parents[1] / "examples"
    raw = tomllib.loads((examples / "search_one_target.toml").read_text())
    raw["search"]["grid"] = [100000, 100000]
    with pytest.raises(ValueError) as refused:
        parse_search(raw, examples)
    assert "search.grid" in str(refused.value) and "100000 x 100000 cells" in str(refused.value)
    result = _cli(["search", str(examples / "search_one_target.toml"), "--out", str(tmp_path / "s"),
                   "--trials", "100000000000"])
    assert result.rc == 2 and "--trials" in result.text and "unexpected" not in result.text, result.text
    assert not (tmp_path / "s" / "search.json").exists()


def test_reproduce_refuses_a_repeated_sigma(tmp_path):
    result = _cli(["reproduce", "--out", str(tmp_path / "r"), "--sigmas", "0,0.3,0", "--quick"])
    assert result.rc == 2 and "--sigmas" in result.text and "more than once" in result.text, result.text


def test_interrupt_lines_claim_kept_work_only_when_there_is_some(tmp_path):
    """An interrupted sweep said 'finished points are kept' over an empty points/ folder, an
    interrupted reproduce 'finished cells are kept' before any cell had finished."""
    import argparse
    from ergodic_sddp.apps import cli, sweep
    (tmp_path / "points").mkdir()
    assert "no point had finished" in sweep.what_is_kept(tmp_path)
    (tmp_path / "points" / "0123456789abcdef.json").write_text("{}")
    assert "finished points are kept" in sweep.what_is_kept(tmp_path)
    args = argparse.Namespace(command="reproduce", out=str(tmp_path / "r"))
    (tmp_path / "r" / "cells").mkdir(parents=True)
    assert "no cell of the study had finished" in cli.interrupted_text(args)
    assert "to start" in cli.interrupted_text(args)
    # finished solves but no cell yet (a tryout saw "no cell had finished; rerun to start" over kept solves)
    (tmp_path / "r" / "solutions").mkdir()
    (tmp_path / "r" / "solutions" / "ddp.npz").write_bytes(b"")
    assert "finished solves are kept" in cli.interrupted_text(args) and "to resume" in cli.interrupted_text(args)
    (tmp_path / "r" / "cells" / "ddp.json").write_text("{}")
    assert "finished cells are kept" in cli.interrupted_text(args)


def test_the_first_policy_call_is_told_to_be_step_zero():
    import ergodic_sddp as es
    from helpers import paper_guess, paper_problem
    problem = paper_problem(sigma=0.3, horizon=6, dt=0.1, K=2)
    policy = es.Policy(es.solve(problem, paper_guess(6), max_iterations=1), problem)
    with pytest.raises(ValueError) as refused:
        policy(3, problem.x0[:problem.sensor_dim])
    assert "as the first call (the first is step 0" in str(refused.value) and "None" not in str(refused.value)
