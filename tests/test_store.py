"""Result folders are safe to run, safe to open, and lose nothing: a folder we did not write is never touched, a killed run resumes bit for bit, a damaged file is one line.

Each test is one way a store can fail and the behaviour it must meet instead: deleting foreign
files with --force, writing through symbolic links, running user code when a folder is opened,
mixing files of two solves, reusing cells of another configuration, memory blow-ups and tracebacks."""
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ergodic_sddp.io import problem_file
from ergodic_sddp.apps.cli import main
from helpers import one_line_error

TINY = ["--dt", "0.5", "--rollouts", "4", "--max-iterations", "3", "--no-progress"]
TINY_PROBLEM = problem_file.EXAMPLE.replace("dt = 0.01 ", "dt = 0.5 ").replace("max_iterations = 1000",
                                                                              "max_iterations = 3")


def tree(folder: Path) -> dict:
    """Every file below ``folder`` with its bytes (links as their target's name)."""
    return {str(p.relative_to(folder)): (os.readlink(p) if p.is_symlink() else p.read_bytes())
            for p in sorted(folder.rglob("*")) if p.is_file() or p.is_symlink()}


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("store") / "study"
    assert main(["reproduce", "--out", str(out), "--sigmas", "0,0.3", *TINY]) == 0
    return out


@pytest.fixture()
def problem(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(TINY_PROBLEM)
    return path


# --- 1: --force removes only what the store wrote --------------------------------------
def test_force_refuses_a_folder_that_is_not_a_store(tmp_path, monkeypatch, capsys):
    repo = tmp_path / "repo"
    (repo / ".git").mkdir(parents=True)
    (repo / ".git" / "HEAD").write_text("ref: refs/heads/main\n")
    (repo / "config.json").write_text('{"mine": true}')  # a user's own config.json
    (repo / "notes.txt").write_text("precious")
    before = tree(repo)
    monkeypatch.chdir(repo)
    assert main(["reproduce", "--out", ".", "--force", "--sigmas", "0", *TINY]) == 2
    assert "nothing there was touched" in one_line_error(capsys)
    assert tree(repo) == before


def test_force_keeps_files_the_store_did_not_write(study, tmp_path, monkeypatch, capsys):
    import shutil
    monkeypatch.chdir(tmp_path)
    out = Path("copy")  # relative, as users type it
    shutil.copytree(study, out)
    (out / "my_notes.txt").write_text("keep me")
    (out / "cells" / "my_cell_notes.txt").write_text("keep me too")
    assert main(["reproduce", "--out", str(out), "--sigmas", "0", "--seed", "5", *TINY]) == 2  # refused
    assert "different configuration" in one_line_error(capsys)
    assert main(["reproduce", "--out", str(out), "--force", "--sigmas", "0", "--seed", "5", *TINY]) == 0
    assert (out / "my_notes.txt").read_text() == "keep me"
    assert (out / "cells" / "my_cell_notes.txt").read_text() == "keep me too"
    assert json.loads((out / "config.json").read_text())["study"]["seed"] == 5
    assert not list((out / "cells").glob("sigma0p3_*"))  # the old configuration's cells are gone
    listed = json.loads((out / "manifest.json").read_text())["files"]
    assert all((out / name).is_file() for name in listed) and "fig2_metric_low.png" in listed


def test_a_manifest_naming_outside_files_is_refused(study, tmp_path, capsys):
    import shutil
    out = tmp_path / "crafted"
    shutil.copytree(study, out)
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["files"].append("../victim.txt")
    (out / "manifest.json").write_text(json.dumps(manifest))
    assert main(["reproduce", "--out", str(out), "--force", "--sigmas", "0", "--seed", "9", *TINY]) == 2
    assert "outside the folder" in one_line_error(capsys)
    assert victim.read_text() == "precious"


# --- 2: never write through a link ------------------------------------------------------
def test_plot_replaces_a_link_instead_of_writing_through_it(problem, tmp_path):
    out = tmp_path / "out"
    assert main(["solve", str(problem), "--out", str(out)]) == 0
    victim = tmp_path / "victim.txt"
    victim.write_text("do not touch")
    (out / "path.png").unlink()
    (out / "path.png").symlink_to(victim)
    (out / "coverage.gif").symlink_to(victim)
    assert main(["plot", str(out)]) == 0
    assert main(["animate", str(out), "--frames", "3"]) == 0
    assert victim.read_text() == "do not touch"
    assert not (out / "path.png").is_symlink() and (out / "path.png").read_bytes()[:4] == b"\x89PNG"
    assert not (out / "coverage.gif").is_symlink() and (out / "coverage.gif").read_bytes()[:3] == b"GIF"


def test_init_force_replaces_a_link(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (tmp_path / "problem.toml").symlink_to(victim)
    assert main(["init", str(tmp_path / "problem.toml"), "--force"]) == 0
    assert victim.read_text() == "precious" and not (tmp_path / "problem.toml").is_symlink()


def test_atomic_writers_replace_links(tmp_path):
    from ergodic_sddp.io.store import write_json, write_npz
    victim = tmp_path / "victim"
    victim.write_text("x")
    for name, write in (("a.json", lambda p: write_json(p, {"a": 1})), ("b.npz", lambda p: write_npz(p, a=[1]))):
        (tmp_path / name).symlink_to(victim)
        write(tmp_path / name)
        assert not (tmp_path / name).is_symlink()
    assert victim.read_text() == "x" and sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.npz", "victim"]


# --- 3 and 14: opening a folder runs no user code and needs no file beside it -------------
def test_plot_and_animate_never_call_user_code(tmp_path, monkeypatch):
    marker = tmp_path / "called"
    (tmp_path / "spy_robot.py").write_text(
        "import pathlib\nimport jax.numpy as jnp\nimport ergodic_sddp as es\n"
        "def robot(sigma=0.0, noise_reading='brownian'):\n"
        f"    pathlib.Path({str(marker)!r}).write_text('called')\n"
        "    return es.StochasticSystem(drift=lambda x, u: u, diffusion=lambda x, u: jnp.eye(2),"
        " noise_intensity=sigma, noise_reading=noise_reading)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    text = TINY_PROBLEM.replace('model = "unicycle"', 'model = "spy_robot:robot"\nstate_dim = 2\ncontrol_dim = 2\n'
                                'explored = [0, 1]').replace("x0 = [8.0, 8.0, 0.0, 1.5707963267948966]",
                                                             "x0 = [8.0, 8.0]")
    (tmp_path / "spy.toml").write_text(text)
    out = tmp_path / "out"
    assert main(["solve", str(tmp_path / "spy.toml"), "--out", str(out)]) == 0
    assert marker.exists()  # solve runs the named function (documented)
    marker.unlink()
    (tmp_path / "spy_robot.py").unlink()
    assert main(["plot", str(out)]) == 0
    assert main(["animate", str(out), "--frames", "3"]) == 0
    assert not marker.exists()


def test_plot_image_density_after_solve(tmp_path):
    import matplotlib.pyplot as plt
    pic = np.zeros((30, 30))
    pic[5:12, 18:25] = 1.0
    plt.imsave(tmp_path / "map.png", pic, cmap="gray")
    gaussian_keys = ("mean =", "cov =")  # refused with type = "image"
    text = "\n".join(line for line in TINY_PROBLEM.splitlines() if not line.startswith(gaussian_keys))
    (tmp_path / "img.toml").write_text(text.replace('type = "gaussian"', 'type = "image"\nfile = "map.png"'))
    out = tmp_path / "results" / "img"
    assert main(["solve", str(tmp_path / "img.toml"), "--out", str(out)]) == 0
    (out / "path.png").unlink()
    assert main(["plot", str(out)]) == 0 and (out / "path.png").exists()
    assert main(["animate", str(out), "--frames", "3"]) == 0


# --- 4: a solve folder holds one complete result set ------------------------------------
def test_resolve_leaves_no_stale_rollouts(problem, tmp_path):
    out = tmp_path / "out"
    assert main(["solve", str(problem), "--out", str(out), "--rollouts", "4"]) == 0
    assert (out / "rollouts.npz").exists() and (out / "rollouts.png").exists()
    assert main(["solve", str(problem), "--out", str(out)]) == 0
    assert not (out / "rollouts.npz").exists() and not (out / "rollouts.png").exists()
    assert "monte_carlo" not in json.loads((out / "summary.json").read_text())


def test_failed_solve_keeps_the_previous_result_set(problem, tmp_path, monkeypatch, capsys):
    from ergodic_sddp.apps import runs
    out = tmp_path / "out"
    assert main(["solve", str(problem), "--out", str(out)]) == 0
    capsys.readouterr()  # the first solve's output (a non-convergence warning) is not the failed one's
    before = tree(out)
    problem.write_text(TINY_PROBLEM.replace("sigma = 0.3", "sigma = 0.5"))

    def broken_solver(*a, **k):
        raise ValueError("solver: gave up")

    monkeypatch.setattr(runs, "solve", broken_solver)
    assert main(["solve", str(problem), "--out", str(out)]) == 2
    one_line_error(capsys)
    assert tree(out) == before  # the old problem copy beside the old solution, nothing half-new


# --- 5: cells keyed by what produced them; one process at a time ------------------------
def test_deleted_config_does_not_reuse_cells_of_another_seed(study, tmp_path, no_figures):
    import shutil
    reused = tmp_path / "reused"
    shutil.copytree(study, reused)
    (reused / "config.json").unlink()
    args = ["--sigmas", "0,0.3", "--seed", "7", *TINY]
    assert main(["reproduce", "--out", str(reused), *args]) == 0
    clean = tmp_path / "clean"
    assert main(["reproduce", "--out", str(clean), *args]) == 0
    a = json.loads((reused / "summary.json").read_text())["cells"]
    b = json.loads((clean / "summary.json").read_text())["cells"]
    from ergodic_sddp.apps.study import noise_seed
    assert [c["seed"] for c in a] == [noise_seed(7, s) for s in (0.0, 0.0, 0.3, 0.3)]
    assert [(c["ergodic_cost"], c["cost"]) for c in a] == [(c["ergodic_cost"], c["cost"]) for c in b]


def test_close_sigmas_get_their_own_cells(tmp_path, no_figures):
    out = tmp_path / "close"
    assert main(["reproduce", "--out", str(out), "--sigmas", "0.3,0.30001", *TINY]) == 0
    cells = json.loads((out / "summary.json").read_text())["cells"]
    assert [c["sigma"] for c in cells] == [0.3, 0.3, 0.30001, 0.30001]
    assert len({c["file"] for c in cells}) == 4
    assert cells[1]["nominal"] != cells[3]["nominal"]  # S-DDP solved at each sigma, not reused


def test_second_process_on_a_store_is_refused(tmp_path, capsys):
    from filelock import FileLock
    out = tmp_path / "busy"
    out.mkdir()
    with FileLock(str(out / ".lock")):
        assert main(["reproduce", "--out", str(out), "--sigmas", "0", *TINY]) == 2
    assert "in use by another" in one_line_error(capsys)


def test_start_keeps_temporary_files_of_a_live_run(study, tmp_path, no_figures):
    import shutil
    out = tmp_path / "live"
    shutil.copytree(study, out)
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    try:
        import socket
        ours = out / "cells" / f".x.abcd1234.{other.pid}@{socket.gethostname()}.ergodic-tmp.npz"
        old_style = out / "cells" / f".y.json.tmp{other.pid}"
        for p in (ours, old_style):
            p.write_text("being written")
        assert main(["reproduce", "--out", str(out), "--sigmas", "0,0.3", *TINY]) == 0
        assert ours.exists() and old_style.exists()
    finally:
        other.kill()
        other.wait()
    assert main(["reproduce", "--out", str(out), "--sigmas", "0,0.3", *TINY]) == 0
    assert not ours.exists()  # its writer is gone: now it is stale and removed


# --- 6: estimate before allocating ------------------------------------------------------
@pytest.mark.parametrize("command", ["reproduce", "solve"])
def test_huge_rollouts_are_refused_before_allocating(command, problem, tmp_path, capsys):
    args = ["reproduce", "--out", str(tmp_path / "o"), *TINY] if command == "reproduce" else \
        ["solve", str(problem), "--out", str(tmp_path / "o")]
    start = time.perf_counter()
    assert main([*args, "--rollouts", "1e9"]) == 2
    err = one_line_error(capsys)
    assert "--rollouts" in err and "memory" in err and "GiB" in err
    assert time.perf_counter() - start < 30
    assert not (tmp_path / "o").exists()


def test_solve_keeps_only_the_drawn_paths_in_memory(problem, tmp_path, monkeypatch):
    from ergodic_sddp.apps import runs
    calls = []
    real = runs.simulate

    def spy(prob, sol, n_rollouts, **kw):
        calls.append((n_rollouts, kw.get("store_states", True)))
        return real(prob, sol, n_rollouts, **kw)

    monkeypatch.setattr(runs, "simulate", spy)
    assert main(["solve", str(problem), "--out", str(tmp_path / "o"), "--rollouts", "120"]) == 0
    assert all(n <= 50 or not store for n, store in calls), calls
    with np.load(tmp_path / "o" / "rollouts.npz") as d:
        assert d["ergodic_cost"].shape == (120,) and d["paths"].shape[0] == 50


# --- 8: plain numbers in the CSV --------------------------------------------------------
def test_rollouts_csv_holds_plain_numbers(study):
    rows = (study / "rollouts.csv").read_text().strip().splitlines()
    assert rows[0] == "sigma,algorithm,rollout,ergodic_cost,cost,diverged" and len(rows) == 1 + 4 * 4
    for row in rows[1:]:
        sigma, algorithm, rollout, metric, cost, diverged = row.split(",")
        [float(v) for v in (sigma, metric, cost)]
        assert algorithm in ("ddp", "sddp") and int(diverged) in (0, 1)


# --- 10: one line, never a traceback ----------------------------------------------------
NAMED = {"out-is-file": "--out", "solve-out-is-file": "--out", "out-holds-problem": "--out", "no-toml": ".toml",
         "seed-big": "--seed", "seed-negative": "--seed", "density-var": "--density-var", "rollouts-text": "--rollouts"}


@pytest.mark.parametrize("case", sorted(NAMED))
def test_cli_errors_are_one_line(case, problem, tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("x")
    (tmp_path / "p").mkdir()
    (tmp_path / "p" / "problem.toml").write_text(TINY_PROBLEM)
    (tmp_path / "noext").write_text(TINY_PROBLEM)
    argv = {"out-is-file": ["reproduce", "--out", str(afile), *TINY],
            "solve-out-is-file": ["solve", str(problem), "--out", str(afile)],
            "out-holds-problem": ["solve", str(tmp_path / "p" / "problem.toml"), "--out", str(tmp_path / "p")],
            "no-toml": ["solve", str(tmp_path / "noext")],
            "seed-big": ["solve", str(problem), "--seed", str(2**63)],
            "seed-negative": ["reproduce", "--out", str(tmp_path / "o"), "--seed", "-1", *TINY],
            "density-var": ["reproduce", "--out", str(tmp_path / "o"), "--density-var", "-1", *TINY],
            "rollouts-text": ["solve", str(problem), "--rollouts", "many"]}[case]
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own exit, also one line
        code = exc.code
    assert code == 2
    err = one_line_error(capsys)
    assert err.startswith("error:") and NAMED[case] in err  # names the option in the user's terms
    assert afile.read_text() == "x" and (tmp_path / "noext").read_text() == TINY_PROBLEM


def test_damaged_cell_file_is_one_line(study, tmp_path, capsys):
    import shutil
    out = tmp_path / "damaged"
    shutil.copytree(study, out)
    victim = sorted((out / "cells").glob("*.npz"))[0]
    victim.write_bytes(victim.read_bytes()[:40])
    assert main(["reproduce", "--out", str(out), "--sigmas", "0,0.3", *TINY]) == 2
    assert victim.name in one_line_error(capsys)
    victim.write_bytes(b"")
    assert main(["plot", str(out)]) == 2
    assert "truncated" in one_line_error(capsys)


def test_unexpected_error_is_one_line_with_a_hint(problem, tmp_path, monkeypatch, capsys):
    from ergodic_sddp.apps import runs

    def crash(*a, **k):
        raise RuntimeError("something nobody foresaw\nsecond line")

    monkeypatch.setattr(runs, "solve_to_directory", crash)
    monkeypatch.delenv("ERGODIC_SDDP_DEBUG", raising=False)
    assert main(["solve", str(problem), "--out", str(tmp_path / "o")]) == 1
    err = one_line_error(capsys)
    assert "something nobody foresaw" in err and "ERGODIC_SDDP_DEBUG=1" in err
    monkeypatch.setenv("ERGODIC_SDDP_DEBUG", "1")
    with pytest.raises(RuntimeError):
        main(["solve", str(problem), "--out", str(tmp_path / "o")])


def test_box_stats_when_most_rollouts_diverge():
    """More than 75 % diverged: the upper quartile is infinite and there is no IQR; the
    whiskers fall back to the finite values instead of reducing an empty array."""
    from ergodic_sddp.apps.plots import box_stats
    st = box_stats(np.array([2.0, 3.0, np.inf, np.inf, np.inf, np.inf, np.inf, np.inf, np.inf]))
    assert st["whislo"] == 2.0 and st["whishi"] == 3.0 and st["diverged"] == 7 and st["q3"] == np.inf


def test_interrupted_switch_is_detected_not_mixed(tmp_path, monkeypatch, capsys):
    """A kill between the renames of a new result set must not pass for a complete set."""
    from ergodic_sddp.io import store
    with store.Folder.open(tmp_path / "f", "solve") as folder:
        with folder.staging() as stage:
            store.write_json(stage / "a.json", 1)
            folder.switch(stage)
        with folder.staging() as stage:
            for name in ("a.json", "b.json"):
                store.write_json(stage / name, 2)
            calls = []
            real = os.replace

            def dies_on_second(src, dst):
                calls.append(dst)
                if len(calls) == 2:
                    raise KeyboardInterrupt
                real(src, dst)

            monkeypatch.setattr(store.os, "replace", dies_on_second)
            with pytest.raises(KeyboardInterrupt):
                folder.switch(stage)
            monkeypatch.setattr(store.os, "replace", real)
    assert main(["plot", str(tmp_path / "f")]) == 2
    assert "incomplete result set" in one_line_error(capsys)


def test_remove_under_removes_the_stores_files_of_one_subfolder_only(tmp_path):
    """What an interrupted search keeps (unfinished/) is discarded with the files the store wrote there
    and the folders it made; a file of the user's there, and everything outside, stay."""
    from ergodic_sddp.io import store
    with store.Folder.open(tmp_path / "f", "search") as folder:
        folder.write_json("unfinished/runs/a.json", 1)
        folder.write_json("unfinished/trials/0-1.json", 1)
        folder.write_json("search.json", 1)
        (tmp_path / "f" / "unfinished" / "runs" / "mine.txt").write_text("the user's")
        folder.remove_under("unfinished")
        assert folder.files == ["search.json"] and folder.folders == ["unfinished", "unfinished/runs"]
    assert sorted(p.name for p in (tmp_path / "f" / "unfinished").rglob("*")) == ["mine.txt", "runs"]
    assert (tmp_path / "f" / "search.json").is_file()
