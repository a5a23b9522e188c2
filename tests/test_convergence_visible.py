"""A solve that did not converge says so: in `solve`'s output and summary.json,
in `reproduce`'s summary and output, and in a sweep's last lines and its figure."""
import json
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest

from ergodic_sddp.apps import cli, runs, study, sweep_plot, sweep_worker
from ergodic_sddp.io import sweep_records
from ergodic_sddp.io import sweep_file
from ergodic_sddp.io.store import Folder
from helpers import tiny_problem_file

BASE = tiny_problem_file(sigma=0.1, max_iterations=2, guess=(0.05, 0.1))
SWEEP = """
base = "base.toml"
[montecarlo]
rollouts = 4
[sweep]
"noise.sigma" = [0.0, 0.2]
"solver.max_iterations" = [2, 300]
"""


def test_solve_warns_and_records_when_the_solve_did_not_converge(tmp_path, capsys):
    (tmp_path / "p.toml").write_text(BASE)
    assert cli.main(["solve", str(tmp_path / "p.toml"), "--no-progress"]) == 0
    err = capsys.readouterr().err
    summary = json.loads((tmp_path / "p" / "summary.json").read_text())
    assert summary["converged"] is False and summary["iterations"] == 2
    assert "warning: the S-DDP solve did not converge (max_iterations" in err
    assert "solver.max_iterations" in err


def test_study_records_every_solve_and_warns_for_the_unconverged():
    class Sol:
        def __init__(self, converged, status, iterations):
            self.converged, self.status, self.iterations = converged, status, iterations
    records = study.solve_records(Sol(True, "converged", 65), {0.0: Sol(True, "converged", 65),
                                                                0.3: Sol(False, "max_iterations", 1000)})
    assert [(r["algorithm"], r["sigma"], r["converged"]) for r in records] == \
        [("ddp", None, True), ("sddp", 0.0, True), ("sddp", 0.3, False)]
    lines = runs.unconverged_warnings({"solves": records}, "--max-iterations")
    assert lines == [lines[0]] and lines[0].startswith("warning: S-DDP at sigma = 0.3 did not converge "
                                                       "(max_iterations, 1000 iterations)")


def test_a_closed_loop_far_from_its_prediction_is_flagged():
    """Found by a new user's tryout (issue 34): examples/sweep_base.toml at sigma_s = 0.2 printed
    "converged ... expected 10.494" and a Monte Carlo median of 99.8, and nothing said that the closed
    loop was ten times its prediction. The paper's problem at sigma_s = 0.4 (a mean 4.3 times the
    prediction from 3 far rollouts of 1000, a median 1.03 times) is no such case."""
    sweep_case = {"mean": 94.1, "median": 105.9, "finite": 197, "diverged": 3}
    ratios, warning = runs.prediction_check("sddp", 10.494, sweep_case)
    assert ratios["median_over_expected"] == pytest.approx(10.09, abs=0.01)
    assert warning.startswith("the closed loop disagrees with the solve's prediction: its median cost is 105.9, "
                              "10.1 times the expected cost 10.49, 3 of 200 rollouts diverged; "), warning
    assert "horizon.dt" in warning
    paper = {"mean": 2.1783, "median": 0.5186, "finite": 997, "diverged": 3}
    assert runs.prediction_check("sddp", 0.5043, paper)[1] is None
    many_diverged = {"mean": 0.6, "median": 0.6, "finite": 90, "diverged": 10}  # 10 % of the rollouts
    assert "10 of 100 rollouts diverged" in runs.prediction_check("sddp", 0.5, many_diverged)[1]
    half = {"mean": 1.0, "median": None, "finite": 40, "diverged": 60}
    assert "--method sddp" in runs.prediction_check("ddp", 0.5, half)[1]


def test_solve_says_when_its_closed_loop_disagrees_with_the_prediction(tmp_path, capsys):
    (tmp_path / "p.toml").write_text(tiny_problem_file(sigma=1.0, max_iterations=50, method="ddp", guess=(0.5, 1.0)))
    assert cli.main(["solve", str(tmp_path / "p.toml"), "--no-progress", "--rollouts", "16"]) == 0
    err = capsys.readouterr().err
    assert "warning: the closed loop disagrees with the solve's prediction" in err and "--method sddp" in err, err
    summary = json.loads((tmp_path / "p" / "summary.json").read_text())
    assert "disagrees" in summary["monte_carlo"]["prediction_warning"]


@pytest.fixture(scope="module")
def finished_sweep(tmp_path_factory):
    """A sweep folder whose every point was solved here (no cluster): half of them stop at 2 iterations."""
    d = tmp_path_factory.mktemp("sweep")
    (d / "base.toml").write_text(BASE)
    (d / "sweep.toml").write_text(SWEEP)
    sw = sweep_file.load(d / "sweep.toml")
    out = d / "out"
    with Folder.open(out, "sweep", label="--out") as folder:
        folder.subfolder("points")
        results = sweep_worker.solve_points([{"key": p.key, "raw": p.raw, "rollouts": p.rollouts, "seed": p.seed}
                                      for p in sw.points], str(d))
        for p, r in zip(sw.points, results):
            sweep_records.store_result(folder, p, r)
    return d, out, sw


def test_sweep_ends_with_a_warning_line_for_unconverged_points(finished_sweep, capsys):
    d, out, sw = finished_sweep
    rows = {(json.loads((out / "points" / f"{p.key}.json").read_text())["row"]["converged"])
            for p in sw.points}
    assert rows == {True, False}
    assert cli.main(["sweep", str(d / "sweep.toml"), "--out", str(out), "--no-progress"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("warning: 2 of 4 points did not converge (max_iterations=2 reached")


def test_sweep_figure_marks_the_unconverged_points(finished_sweep, monkeypatch):
    d, out, sw = finished_sweep
    figures = []
    monkeypatch.setattr(sweep_plot.plots, "save", lambda fig, o, name: figures.append(fig) or [])
    sweep_plot.sweep_figure(out)
    fig = figures[0]
    axes = np.array(fig.axes[: 4]).reshape(2, 2)  # rows: ergodic cost, cost; columns: max_iterations 2, 300
    assert [ax.get_title() for ax in axes[0]] == ["solver.max_iterations = 2", "solver.max_iterations = 300"]
    for row in axes:
        crossed = [sorted(line.get_xdata()) for ax in row for line in ax.get_lines()
                   if line.get_marker() == "x" and len(line.get_xdata())]
        assert crossed == [[0.0, 0.2]]  # both sigmas in the first column, nothing in the second
    assert "x: a solve did not converge" in fig._suptitle.get_text()
    plt.close(fig)


def test_a_sweep_over_q_compares_the_unweighted_metric(tmp_path, monkeypatch):
    """Found by trying it (issue 34): across q the sweep figure compared the weighted ergodic cost
    (21), which grows with q by construction; there the top row is the nominal ergodic metric (14)."""
    (tmp_path / "base.toml").write_text(tiny_problem_file(max_iterations=2))
    (tmp_path / "sweep.toml").write_text('base = "base.toml"\n[sweep]\n"cost.q" = [1.0, 1000.0]\n')
    sw = sweep_file.load(tmp_path / "sweep.toml")
    out = tmp_path / "out"
    with Folder.open(out, "sweep", label="--out") as folder:
        folder.subfolder("points")
        results = sweep_worker.solve_points([{"key": p.key, "raw": p.raw, "rollouts": 0, "seed": p.seed}
                                             for p in sw.points], str(tmp_path))
        for p, r in zip(sw.points, results):
            sweep_records.store_result(folder, p, r)
        sweep_records.write_manifest(folder, sw)
    figures = []
    monkeypatch.setattr(sweep_plot.plots, "save", lambda fig, o, name: figures.append(fig) or [])
    sweep_plot.sweep_figure(out)
    top = figures[0].axes[0]
    assert top.get_ylabel() == sweep_plot.METRIC_LABEL
    drawn = sorted(top.get_lines()[0].get_ydata())
    rows = sorted(r["row"]["nominal_ergodic_metric"] for r in (sweep_records.load_record(out, p.key) for p in sw.points))
    assert np.allclose(drawn, rows)
    plt.close(figures[0])
