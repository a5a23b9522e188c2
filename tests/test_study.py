"""The paper study end to end through the CLI, at reduced scale, and its resumability."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from ergodic_sddp.apps.cli import main
from ergodic_sddp.apps.study import cell_values

SMALL = ["--dt", "0.05", "--rollouts", "48", "--no-progress"]
FIGURES = ["fig2_metric_low", "fig3_metric_high", "fig4_cost", "fig5_trajectories", "fig6_velocity"]


def cli(*args):
    return subprocess.Popen([sys.executable, "-m", "ergodic_sddp.apps.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def strip_timing(cells):
    for c in cells:
        c["nominal"].pop("solve_seconds")
    return cells


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("study") / "res"
    assert main(["reproduce", "--out", str(out), "--sigmas", "0,0.5", *SMALL]) == 0
    return out


def test_outputs_and_schema(finished):
    out = finished
    summary = json.loads((out / "summary.json").read_text())
    cfg = summary["config"]
    for key in ("sigmas", "rollouts", "seed", "dt", "K", "q", "qf", "R", "x0", "weights", "normalization", "noise",
                "boundary", "density_std", "substeps", "versions"):
        assert key in cfg
    assert cfg["versions"]["jax"] and cfg["sigmas"] == [0.0, 0.5] and cfg["normalization"] == "area"
    cells = summary["cells"]
    assert {(c["sigma"], c["algorithm"]) for c in cells} == {(0.0, "ddp"), (0.0, "sddp"), (0.5, "ddp"), (0.5, "sddp")}
    for c in cells:
        assert c["rollouts"] == 48 and 0 <= c["diverged"] <= 48
        for q in ("ergodic_cost", "cost"):
            assert set(c[q]) == {"mean", "std", "q1", "median", "q3"}
        assert set(c["nominal"]) >= {"ergodic_cost", "ergodic_metric", "cost", "max_speed", "mean_speed", "iterations", "converged",
                                     "solve_seconds"}
        assert isinstance(c["expected_cost"], float)
    # DDP's single solution is evaluated at every sigma
    ddp = [c for c in cells if c["algorithm"] == "ddp"]
    assert ddp[0]["nominal"]["cost"] == ddp[1]["nominal"]["cost"]
    assert summary["claims"] and all(set(c) == {"claim", "measured", "holds"} for c in summary["claims"])
    rows = (out / "rollouts.csv").read_text().strip().splitlines()
    assert rows[0] == "sigma,algorithm,rollout,ergodic_cost,cost,diverged" and len(rows) == 1 + 4 * 48
    for pattern in ("ddp_*.npz", "sddp_sigma0p0_*.npz", "sddp_sigma0p5_*.npz"):
        [path] = (out / "solutions").glob(pattern)
        with np.load(path) as d:
            assert d["x"].shape == (201, 85) and d["u"].shape == (200, 2) and d["K"].shape == (200, 2, 85)
    for fig in FIGURES:
        assert (out / f"{fig}.png").stat().st_size > 10_000 and (out / f"{fig}.pdf").exists()


def test_paper_comparison_and_unconditional_statistics(finished):
    summary = json.loads((finished / "summary.json").read_text())
    rows = {r["quantity"]: r for r in summary["paper_comparison"]}
    assert rows["ergodic_cost"]["paper"] == 0.22 and rows["cost"]["paper"] == 0.40
    for r in rows.values():
        ours = r["ours"]["sddp"]
        assert r["relative_difference"]["sddp"] == pytest.approx((ours - r["paper"]) / r["paper"])
    assert (finished / "fig_paper_vs_ours.png").stat().st_size > 10_000
    comp = {c["sigma"]: c for c in summary["comparison"]["sigmas"]}
    assert set(comp) == {0.0, 0.5} and "cap" in summary["comparison"]["note"]
    # recomputed from the per-rollout values (independently of compare.py): capped means and the paired difference
    values = cell_values(finished, summary["cells"], 0.5)
    for q in ("ergodic_cost", "cost"):
        vals = {alg: np.asarray(values[(alg, q)], float) for alg in ("ddp", "sddp")}
        finite = np.concatenate([v[np.isfinite(v)] for v in vals.values()])
        cap = finite.max()
        filled = {alg: np.where(np.isfinite(v), v, cap) for alg, v in vals.items()}
        c = comp[0.5]
        assert c["cap"][q] == pytest.approx(cap, rel=1e-12)
        for alg in ("ddp", "sddp"):
            assert c[alg][q]["mean_capped"] == pytest.approx(filled[alg].mean(), rel=1e-12)
            assert c[alg][q]["median"] == pytest.approx(np.median(np.where(np.isfinite(vals[alg]), vals[alg], np.inf)))
        d = filled["sddp"] - filled["ddp"]
        lo, hi = c["paired"][q]["ci95"]
        assert c["paired"][q]["mean"] == pytest.approx(d.mean(), rel=1e-12)
        assert hi - lo == pytest.approx(2 * 1.96 * d.std(ddof=1) / np.sqrt(d.size), rel=1e-3)
    # at sigma = 0 both algorithms run the same nominal: paired difference exactly 0
    assert comp[0.0]["paired"]["ergodic_cost"]["mean"] == 0.0


def test_adding_a_sigma_leaves_the_noise_of_the_others(finished, tmp_path, no_figures):
    """Seeds are keyed by the value of sigma: 0.5 alone (first place) sees the noise it saw second in 0,0.5."""
    out = tmp_path / "alone"
    assert main(["reproduce", "--out", str(out), "--sigmas", "0.5", *SMALL]) == 0
    alone = json.loads((out / "summary.json").read_text())["cells"]
    both = [c for c in json.loads((finished / "summary.json").read_text())["cells"] if c["sigma"] == 0.5]
    assert strip_timing(alone) == strip_timing(both)


def test_a_rerun_says_what_it_read_and_a_reduced_run_says_its_verdict_is_not_the_studys(finished, capsys, no_figures):
    """Found by new users' tryouts (issue 34): a rerun resumed silently ("says nothing about reusing
    finished results"), S-DDP at sigma = 0 had no line, and `reproduce --quick` ended with "13 of 13
    claims hold" beside the full run's 11 of 13, nothing saying that its claims are a smoke run's."""
    assert main(["reproduce", "--out", str(finished), "--sigmas", "0,0.5", *SMALL]) == 0
    out = capsys.readouterr().out
    assert "solved DDP: 26 iterations" not in out  # not solved again
    read = [line for line in out.splitlines() if "read from an earlier run" in line]
    assert [line.split(":")[0] for line in read] == ["solved DDP", "solved S-DDP sigma=0.5"], out
    assert "solved S-DDP sigma=0: " in out and "DDP's solution" in out
    verdict = next(line for line in out.splitlines() if " claims hold" in line)
    assert verdict.endswith("(this run's dt, rollouts, sigmas are not the study's: docs/paper-study.md is the full run)")


def test_a_variance_claim_says_that_its_numbers_are_standard_deviations(finished):
    """Found by a new user's tryout (issue 34): "S-DDP has a lower variance of the ergodic cost" showed
    "S-DDP 0.166 vs DDP 0.9804", the standard deviations of the cells table, under the word variance."""
    claims = json.loads((finished / "summary.json").read_text())["claims"]
    cells = {(c["sigma"], c["algorithm"]): c for c in json.loads((finished / "summary.json").read_text())["cells"]}
    variance = [c for c in claims if "lower variance" in c["claim"]]
    assert variance and all(c["measured"].startswith("sigma=0.5: std S-DDP ") for c in variance), variance
    std = cells[(0.5, "sddp")]["ergodic_cost"]["std"]
    assert f"std S-DDP {std:.4g} vs" in next(c["measured"] for c in variance if "ergodic cost" in c["claim"])


def test_different_configuration_is_refused(finished, capsys):
    assert main(["reproduce", "--out", str(finished), "--sigmas", "0,0.5", "--seed", "3", *SMALL]) == 2
    assert "different configuration" in capsys.readouterr().err


def test_sigkill_then_resume_gives_identical_results(tmp_path, no_figures):
    args = ["--sigmas", "0,0.3,0.6", *SMALL]
    killed = tmp_path / "killed"
    proc = cli("reproduce", "--out", str(killed), *args)
    deadline = time.time() + 300
    while time.time() < deadline:  # kill once some but not all work is on disk
        if len(list((killed / "cells").glob("*.json"))) >= 1 if (killed / "cells").exists() else False:
            break
        if proc.poll() is not None:
            pytest.fail("the run finished before it could be killed:\n" + proc.stdout.read())
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (killed / "summary.json").exists()
    assert len(list((killed / "cells").glob("*.json"))) < 6
    assert main(["reproduce", "--out", str(killed), *args]) == 0
    clean = tmp_path / "clean"
    assert main(["reproduce", "--out", str(clean), *args]) == 0
    a = json.loads((killed / "summary.json").read_text())
    b = json.loads((clean / "summary.json").read_text())
    assert strip_timing(a["cells"]) == strip_timing(b["cells"])
    assert a["claims"] == b["claims"]
    assert (killed / "rollouts.csv").read_text() == (clean / "rollouts.csv").read_text()
    assert not list(killed.rglob("*tmp*"))  # no half-written file is left behind


def test_help_explains_options(capsys):
    # in this process: the module entry point itself runs in the SIGKILL test above
    with pytest.raises(SystemExit):
        main(["reproduce", "--help"])
    out = capsys.readouterr().out
    for flag in ("--out", "--rollouts", "--sigmas", "--seed", "--dt", "--quick", "--substeps", "--boundary",
                 "--weights", "--normalization", "--density-std", "--density-var", "--noise", "--force"):
        assert flag in out
