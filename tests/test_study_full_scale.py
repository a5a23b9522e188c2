"""The paper study at full scale, end to end (marked slow: `make test-all` or `pytest -m slow`, a few
minutes on 2 cores)."""
import json

import pytest

from ergodic_sddp.apps.cli import main


@pytest.mark.slow
def test_full_default_study_reproduces_the_papers_numbers_and_claims(tmp_path):
    out = tmp_path / "full"
    assert main(["reproduce", "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["cells"]) == 16 and all(c["rollouts"] == 1000 for c in summary["cells"])
    claims = {c["claim"]: c["holds"] for c in summary["claims"]}
    high = [name for name in claims if "sigma >= 0.4" in name]
    assert len(high) == 8 and all(claims[name] for name in high)  # finite-only, capped and paired
    assert claims["the S-DDP speed (mean abs V over the horizon) shrinks as sigma grows (Fig. 6)"]
    assert all(c["nominal"]["converged"] for c in summary["cells"])
    # the paper's numbers at sigma = 0, read from Figs. 2 and 4: metric ~0.22, cost ~0.40 (within 10 %)
    at0 = {c["algorithm"]: c for c in summary["cells"] if c["sigma"] == 0.0}
    for alg in ("ddp", "sddp"):
        assert abs(at0[alg]["ergodic_cost"]["mean"] - 0.22) <= 0.022
        assert abs(at0[alg]["cost"]["mean"] - 0.40) <= 0.040
    assert at0["ddp"]["nominal"]["iterations"] < 200  # the orthonormal scale needed 646
    assert {r["quantity"] for r in summary["paper_comparison"]} == {"ergodic_cost", "cost"}
    # on the same noise S-DDP is better at high noise: paired 95 % intervals below zero
    for c in summary["comparison"]["sigmas"]:
        if c["sigma"] >= 0.4:
            assert c["paired"]["ergodic_cost"]["ci95"][1] < 0 and c["paired"]["cost"]["ci95"][1] < 0


@pytest.mark.slow
def test_receding_example_replans_beat_the_fixed_gains():
    """examples/receding_unicycle.toml: re-planning from the measured state must do better than the
    fixed gains on the same noise (with the plan's shifted inputs as the warm start its 30-iteration
    re-plans did far worse: median ergodic cost 332 against 22.3). Fast twin:
    tests/test_receding.py::test_a_replan_starts_from_the_policys_noise_free_closed_loop."""
    from pathlib import Path

    import numpy as np

    import ergodic_sddp as es
    from ergodic_sddp.io.problem_file import load
    loaded = load(Path(__file__).resolve().parents[1] / "examples" / "receding_unicycle.toml")
    prob = loaded.problem
    sol = es.solve(prob, loaded.initial_guess(), method=loaded.method, max_iterations=loaded.options.max_iterations)
    fixed = es.simulate(prob, sol, 8, seed=0)
    rh, _ = es.receding_horizon(prob, sol, loaded.receding["replan_every"], 8, seed=0, method=loaded.method,
                                max_iterations=loaded.receding["max_iterations"])
    assert np.median(rh.ergodic_cost) < np.median(fixed.ergodic_cost)
