"""The user API: --version, Solution.save / load_solution, the step-by-step Policy, progress, Ctrl-C."""
import dataclasses

import numpy as np
import pytest

import ergodic_sddp as es
from ergodic_sddp.io import problem_file
from ergodic_sddp.apps.cli import main

from helpers import paper_guess, paper_problem


@pytest.fixture(scope="module")
def solved():
    problem = paper_problem(sigma=0.3, horizon=60, dt=0.05, K=4)
    sol = es.solve(problem, paper_guess(60), max_iterations=8)
    assert len(sol.history) >= 2
    return problem, sol


def test_version(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"ergodic-sddp {es.__version__}"


def test_solution_round_trips_every_field(solved, tmp_path):
    _, sol = solved
    sol.save(tmp_path / "sol.npz")
    back = es.load_solution(tmp_path / "sol.npz")
    for f in dataclasses.fields(sol):
        a, b = getattr(sol, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b)
        elif f.name == "history":   # records of failed passes carry gradient = nan, which == cannot compare
            assert [type(r) for r in a] == [type(r) for r in b]
            np.testing.assert_equal([dataclasses.astuple(r) for r in a], [dataclasses.astuple(r) for r in b])
        else:
            assert a == b and type(a) is type(b), f.name
    with np.load(tmp_path / "sol.npz", allow_pickle=False) as d:  # readable without pickle
        assert {"x", "u", "K", "history.cost"} <= set(d.files)


def test_load_solution_reads_the_cli_folder(tmp_path):
    text = problem_file.EXAMPLE.replace("dt = 0.01 ", "dt = 0.2 ").replace("K = 8 ", "K = 3 ").replace(
        "max_iterations = 1000", "max_iterations = 3")
    (tmp_path / "p.toml").write_text(text)
    assert main(["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    sol = es.load_solution(tmp_path / "out" / "solution.npz")
    assert sol.x.shape == (51, 4 + 16) and sol.method == "sddp" and len(sol.history) == sol.iterations >= 1
    assert all(isinstance(r, es.IterationRecord) for r in sol.history)


def test_load_solution_refuses_other_files(tmp_path):
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match="not a solution file"):
        es.load_solution(tmp_path / "other.npz")
    (tmp_path / "empty.npz").write_bytes(b"")
    with pytest.raises(ValueError, match="cannot read"):
        es.load_solution(tmp_path / "empty.npz")


@pytest.mark.parametrize("feedback", ["states", "full"])
def test_policy_reproduces_simulated_closed_loop_controls(solved, feedback):
    """Feeding simulate's own noisy states to the policy step by step gives simulate's inputs
    (for "full" the policy's own z bookkeeping must match the simulated z)."""
    problem, sol = solved
    run = es.simulate(problem, sol, 1, seed=4, feedback=feedback)
    policy = es.Policy(sol, problem, feedback=feedback)
    x = run.states[0]
    us = np.array([policy(k, x[k]) for k in range(problem.horizon)])
    np.testing.assert_allclose(us, run.controls[0], rtol=0, atol=1e-10)
    if feedback == "full":  # the z gains change u, so matching simulate checks the policy's own z
        sensor_only = es.Policy(sol, problem, feedback="states")
        plain = np.array([sensor_only(k, x[k]) for k in range(problem.horizon)])
        assert np.abs(us - plain).max() > 1e-6


def test_policy_honours_limits_and_times(solved):
    problem, sol = solved
    limited = dataclasses.replace(problem, control_bounds=([-0.01, -0.01], [0.01, 0.01]))
    run = es.simulate(limited, sol, 1, seed=1)
    policy = es.Policy(sol, limited)
    us = np.array([policy(k * limited.dt, run.states[0, k]) for k in range(limited.horizon)])  # float times
    np.testing.assert_allclose(us, run.controls[0], atol=1e-10)
    assert np.abs(us).max() == pytest.approx(0.01)
    with pytest.raises(ValueError, match="^t: steps must come in order"):
        policy(3, run.states[0, 3])
    policy.reset()
    assert np.allclose(policy(0, run.states[0, 0]), us[0])
    with pytest.raises(ValueError, match="^x_measured:"):
        policy(0, np.zeros(limited.state_dim))


def test_solve_verbose_prints_each_iteration(tmp_path, capsys):
    text = problem_file.EXAMPLE.replace("dt = 0.01 ", "dt = 0.2 ").replace("K = 8 ", "K = 3 ").replace(
        "max_iterations = 1000", "max_iterations = 3")
    (tmp_path / "p.toml").write_text(text)
    assert main(["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "out"), "--verbose"]) == 0
    lines = [l for l in capsys.readouterr().err.splitlines() if l.startswith("iter ")]
    assert len(lines) >= 1 and all("cost" in l and "step" in l and "mu" in l for l in lines)


@pytest.mark.parametrize("argv", [["solve", "PROBLEM"], ["reproduce", "--quick", "--out", "OUT"]])
def test_ctrl_c_is_one_line_and_non_zero(tmp_path, capsys, monkeypatch, argv):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr("ergodic_sddp.apps.runs.solve_to_directory", interrupted)
    monkeypatch.setattr("ergodic_sddp.apps.study.run_study", interrupted)
    (tmp_path / "p.toml").write_text(problem_file.EXAMPLE)
    argv = [{"PROBLEM": str(tmp_path / "p.toml"), "OUT": str(tmp_path / "out")}.get(a, a) for a in argv]
    argv.append("--no-progress")
    assert main(argv) == 130
    err = capsys.readouterr().err.strip()
    assert err.startswith("interrupted") and "\n" not in err


def test_a_problem_without_the_solver_view_is_refused_by_name():
    """The solver reads problems through solver.problem_view.SolverProblem; its member list is the Protocol's."""
    import typing
    from ergodic_sddp.solver.problem_view import MEMBERS, SolverProblem
    declared = set(typing.get_type_hints(SolverProblem)) | {
        k for k, v in vars(SolverProblem).items() if not k.startswith("_") and (callable(v) or isinstance(v, property))}
    assert declared == set(MEMBERS)

    class Partial:   # a user's problem class that forgot two members
        def __init__(self, problem):
            self._p = problem

        def __getattr__(self, name):
            if name in ("step_mask", "clip_control"):
                raise AttributeError(name)
            return getattr(self._p, name)

    problem = paper_problem(sigma=0.3, horizon=20, dt=0.1, K=3)
    with pytest.raises(TypeError, match="lacks step_mask, clip_control"):
        es.solve(Partial(problem), paper_guess(20))


def test_every_public_name_is_the_object_its_module_defines():
    """The names load lazily; es.stationarity (a function in a module of the same name) resolved to
    the module, so every call of it failed with "'module' object is not callable"."""
    import subprocess
    import sys
    code = ("import types, ergodic_sddp as es; "
            "bad = [n for n in es.__all__ if isinstance(getattr(es, n), types.ModuleType) != (n == 'models')]; "
            "assert not bad, bad; assert callable(es.stationarity) and callable(es.solve)")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-600:]
