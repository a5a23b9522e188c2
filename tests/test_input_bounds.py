"""Inputs past what can run (iteration counts, flags, rollout counts, times, trials, grids) are refused
before any work, in one line naming the parameter; extreme values that can run keep their result."""
import tomllib
from pathlib import Path

import pytest

from helpers import run_cli, tiny_problem_file

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("value", ["0", "-1"])
def test_reproduce_needs_at_least_one_iteration(tmp_path, value):
    result = run_cli(["reproduce", "--out", str(tmp_path / "r"), "--max-iterations", value, "--quick"])
    assert result.rc == 2 and "--max-iterations" in result.text and ">= 1" in result.text, result.text
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("argv,flag", [
    (["reproduce", "--substeps", "1.5"], "--substeps"),
    (["animate", "nowhere", "--frames", "2.5"], "--frames"),
])
def test_whole_number_flags_say_so_in_one_style(argv, flag):
    """Found by trying it (ux3): `--substeps 1.5` gave argparse's "invalid int value"."""
    result = run_cli(argv)
    assert result.rc == 2 and f"{flag}: expected a whole number" in result.text, result.text


def test_whole_number_flags_take_the_e_notation(tmp_path):
    from ergodic_sddp.apps import commands
    assert commands.at_least_one("1e3") == 1000 and commands.count("2e1") == 20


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


def test_the_first_policy_call_is_told_to_be_step_zero():
    import ergodic_sddp as es
    from helpers import paper_guess, paper_problem
    problem = paper_problem(sigma=0.3, horizon=6, dt=0.1, K=2)
    policy = es.Policy(es.solve(problem, paper_guess(6), max_iterations=1), problem)
    with pytest.raises(ValueError) as refused:
        policy(3, problem.x0[:problem.sensor_dim])
    assert "as the first call (the first is step 0" in str(refused.value) and "None" not in str(refused.value)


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
    result = run_cli(["search", str(examples / "search_one_target.toml"), "--out", str(tmp_path / "s"),
                   "--trials", "100000000000"])
    assert result.rc == 2 and "--trials" in result.text and "unexpected" not in result.text, result.text
    assert not (tmp_path / "s" / "search.json").exists()


def test_reproduce_refuses_a_repeated_sigma(tmp_path):
    result = run_cli(["reproduce", "--out", str(tmp_path / "r"), "--sigmas", "0,0.3,0", "--quick"])
    assert result.rc == 2 and "--sigmas" in result.text and "more than once" in result.text, result.text


def test_a_solve_with_a_nan_expected_cost_writes_null_not_a_json_error(tmp_path):
    """Found by trying it (ux3): `--sigma 1e308` ended in "error: Out of range float values are not
    JSON compliant: nan" after the solve; the result (the nominal, its status) is now kept with
    null where a number is not finite."""
    import json
    (tmp_path / "p.toml").write_text(tiny_problem_file())
    result = run_cli(["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "R"), "--sigma", "1e308",
                   "--no-progress"])
    assert result.rc == 0 and "JSON" not in result.text, result.text
    assert "did not converge" in result.text and "raise solver.max_iterations" not in result.text  # it failed
    summary = json.loads((tmp_path / "R" / "summary.json").read_text())
    assert summary["expected_cost"] is None and summary["cost"] > 0 and not summary["converged"]

