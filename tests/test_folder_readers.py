"""Every folder reader validates before it draws (issue 33): a search folder's search.json and
runs/*.npz, a folder of another command under a study's manifest, a solution file whose history
disagrees with its iterations. Each tampered field is one line naming the file and the field, exit
status 2; the folders are built here from their documented layout (no search or solve runs)."""
import json
import time

import numpy as np
import pytest

import ergodic_sddp as es
from ergodic_sddp.apps.cli import main
from ergodic_sddp.io.store import Folder

STEPS, TARGETS, GRID, EID_GRID, REPLANS = 4, 1, (3, 3), (2, 2), (0, 2)


def search_info(methods=("lawnmower",)) -> dict:
    summary = {"method": "lawnmower", "success": False, "time_to_localise": None, "localised_step": None}
    return {"lengths": [10.0, 10.0], "grid": list(GRID), "eid_grid": list(EID_GRID), "dt": 0.2, "threshold": 0.3,
            "success_radius": 0.6, "budget_seconds": 0.8, "replan_every": 2, "eid": "fisher",
            "sensor": "range_detector", "seed": 0, "methods": list(methods), "runs": {m: summary for m in methods}}


def search_run() -> dict:
    """The arrays of one runs/<method>.npz: a sensor moving diagonally, a uniform belief."""
    cells, rng = int(np.prod(GRID)), np.random.default_rng(0)
    path = np.linspace([1.0, 1.0], [3.0, 3.0], STEPS + 1)
    return {"states": path, "controls": np.ones((STEPS, 2)), "measurements": rng.uniform(size=(STEPS, TARGETS, 1)),
            "entropy": np.full((STEPS + 1, TARGETS), np.log(cells)), "spread": np.full((STEPS + 1, TARGETS), 3.0),
            "error": np.ones((STEPS + 1, TARGETS)), "estimate": np.full((STEPS + 1, TARGETS, 2), 5.0),
            "replan_steps": np.array(REPLANS), "beliefs": np.full((len(REPLANS) + 1, TARGETS, cells), -np.log(cells)),
            "eids": np.ones((len(REPLANS), int(np.prod(EID_GRID)))), "truth": np.array([[6.5, 7.0]]),
            "decoy": np.zeros(0), "explored": np.array([0, 1])}


def write_search_folder(path, info=None, runs=None):
    info = search_info() if info is None else info
    runs = {"lawnmower": search_run()} if runs is None else runs
    with Folder.open(path, "search") as folder:
        folder.write_json("search.json", info)
        for method, arrays in runs.items():
            folder.write_npz(f"runs/{method}.npz", **arrays)
    return path


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_a_sound_search_folder_is_drawn(tmp_path, capsys):
    out = write_search_folder(tmp_path / "s")
    assert main(["plot", str(out)]) == 0
    assert (out / "search_lawnmower.png").is_file() and (out / "curves.png").is_file()


def _edit_info(**fields):
    return lambda info, runs: info.update(fields)


def _edit_array(name, value):
    return lambda info, runs: runs["lawnmower"].update({name: value})


# each case: (name, how the folder is damaged, what the one line must name); every one exited 0
# (drawing meaningless data) or 1 (KeyError/IndexError) before
SEARCH_CASES = [
    ("lengths-negative", _edit_info(lengths=[-10, 0]), "search.json: lengths"),
    ("dt-zero", _edit_info(dt=0), "search.json: dt"),
    ("dt-missing", lambda info, runs: info.pop("dt"), "search.json: dt: missing"),
    ("grid-text", _edit_info(grid=["3", 3]), "search.json: grid"),
    ("methods-traversal", _edit_info(methods=["../victim/precious"]), "search.json: methods"),
    ("methods-empty", _edit_info(methods=[]), "search.json: methods"),
    ("methods-repeated", _edit_info(methods=["lawnmower", "lawnmower"]), "search.json: methods"),
    ("runs-empty", _edit_info(runs={}), "search.json: runs"),
    ("time-to-localise-text", lambda info, runs: info["runs"]["lawnmower"].update(time_to_localise="soon"),
     "search.json: runs.lawnmower.time_to_localise"),
    ("states-nan", _edit_array("states", np.full((STEPS + 1, 2), np.nan)), "lawnmower.npz: states: all entries"),
    ("explored-out-of-range", _edit_array("explored", np.array([0, 99])), "lawnmower.npz: explored"),
    ("beliefs-shape", _edit_array("beliefs", np.zeros((3, TARGETS, 5))), "lawnmower.npz: beliefs: expected shape"),
    ("eids-shape", _edit_array("eids", np.ones((2, 7))), "lawnmower.npz: eids: expected shape"),
    ("measurements-steps", _edit_array("measurements", np.zeros((STEPS + 3, TARGETS, 1))),
     "lawnmower.npz: measurements"),
    ("replan-steps-backwards", _edit_array("replan_steps", np.array([2, 0])), "lawnmower.npz: replan_steps"),
    ("truth-text", _edit_array("truth", np.array([["a", "b"]])), "lawnmower.npz: truth: expected numbers"),
]


@pytest.mark.parametrize("case, damage, named", SEARCH_CASES, ids=[c[0] for c in SEARCH_CASES])
@pytest.mark.parametrize("command", ["plot", "animate"])
def test_damaged_search_folders_are_one_line(case, damage, named, command, tmp_path, capsys):
    info, runs = search_info(), {"lawnmower": search_run()}
    damage(info, runs)
    out = write_search_folder(tmp_path / "s", info, runs)
    argv = [command, str(out)] + (["--frames", "2"] if command == "animate" else [])
    assert main(argv) == 2
    err = _one_line(capsys)
    assert named in err and "ergodic-sddp search" in err, err
    assert not (out / "search_lawnmower.png").exists() and not (out / "search.gif").exists()


def test_a_solve_summary_under_a_study_manifest_is_one_line(tmp_path, capsys):
    """plot gave "KeyError: 'config'" (exit 1) for a solve folder whose manifest says kind = "study"."""
    with Folder.open(tmp_path / "f", "study") as folder:
        folder.write_json("summary.json", {"status": "converged", "cost": 1.0, "iterations": 3})
    assert main(["plot", str(tmp_path / "f")]) == 2
    err = _one_line(capsys)
    assert "summary.json: config: missing: not the summary of a study" in err


@pytest.mark.parametrize("edit, named", [
    (lambda s: s.update(cells=[{"file": 3}]), "summary.json: cells"),
    (lambda s: s.update(nominals=["a"]), "summary.json: nominals"),
    (lambda s: s["config"].update(dt=-1.0), "summary.json: config: dt"),
])
def test_a_tampered_study_summary_is_one_line(edit, named, tmp_path, capsys):
    summary = {"config": {"dt": 0.01}, "cells": [], "nominals": {}}
    edit(summary)
    with Folder.open(tmp_path / "f", "study") as folder:
        folder.write_json("summary.json", summary)
    assert main(["plot", str(tmp_path / "f")]) == 2
    assert named in _one_line(capsys)


def _solution_file(path, length, iterations=30, columns=False):
    N, n, p = 5, 3, 2
    history = {"history.cost": np.zeros(length)} if columns else {}
    np.savez(path, x=np.zeros((N + 1, n)), u=np.zeros((N, p)), K=np.zeros((N, p, n)),
             iterations=np.array(iterations), **{"history.length": np.array(length)}, **history)
    return path


@pytest.mark.parametrize("length, named", [
    (10**9, "history.length: must be in [0, 31] (iterations is 30), got 1000000000"),  # 1.4 GB after 300 s before
    (10**6, "history.length: must be in [0, 31]"),                                    # 1e6 invented records before
    (3, "history.length: declares 3 records, but the file holds no history column"),
])
def test_load_solution_checks_history_against_iterations_before_allocating(length, named, tmp_path):
    path = _solution_file(tmp_path / "s.npz", length)
    start = time.perf_counter()
    with pytest.raises(ValueError, match=named.replace("[", r"\[").replace("(", r"\(").replace(")", r"\)")):
        es.load_solution(path)
    assert time.perf_counter() - start < 1.0


def test_load_solution_keeps_a_history_within_its_iterations(tmp_path):
    sol = es.load_solution(_solution_file(tmp_path / "s.npz", 30, columns=True))
    assert len(sol.history) == 30 and sol.iterations == 30
