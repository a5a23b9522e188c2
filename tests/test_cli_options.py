"""The conveniences of `solve FILE`: `solve FILE --method --sigma --warm-start DIR`, and [[agents]]
with the user's own models as [dynamics] takes them."""
import copy
import json
import tomllib

import numpy as np
import pytest

from ergodic_sddp.apps import cli, runs
from ergodic_sddp.io import problem_file
from helpers import tiny_problem_file

TINY = tiny_problem_file(sigma=0.3, max_iterations=4, method='sddp', guess=(0.05, 0.3))


@pytest.fixture
def spy(monkeypatch):
    """The problem and the initial input each solve of `solve` starts from."""
    calls = []
    real = runs.solve

    def solve(prob, u0, **kw):
        calls.append({"problem": prob, "u0": np.array(u0), **kw})
        return real(prob, u0, **kw)

    monkeypatch.setattr(runs, "solve", solve)
    return calls


def test_method_and_sigma_override_the_file_and_are_recorded(tmp_path, spy):
    (tmp_path / "p.toml").write_text(TINY)
    assert cli.main(["solve", str(tmp_path / "p.toml"), "--method", "ddp", "--sigma", "0.05", "--no-progress"]) == 0
    summary = json.loads((tmp_path / "p" / "summary.json").read_text())
    assert summary["method"] == "ddp" and spy[0]["method"] == "ddp"
    assert summary["overrides"] == {"solver.method": "ddp", "noise.sigma": 0.05}
    assert float(spy[0]["problem"].system.noise_intensity) == 0.05
    assert "sigma = 0.3" in (tmp_path / "p" / "problem.toml").read_text()  # the file itself is kept as it was


def test_warm_start_starts_from_the_earlier_solution(tmp_path, spy, capsys):
    (tmp_path / "p.toml").write_text(TINY)
    assert cli.main(["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "first"), "--no-progress"]) == 0
    first = np.load(tmp_path / "first" / "solution.npz")["u"]
    assert not np.allclose(first, spy[0]["u0"])                   # the solve moved away from the guess
    assert cli.main(["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "second"), "--warm-start",
                     str(tmp_path / "first"), "--no-progress"]) == 0
    np.testing.assert_array_equal(spy[1]["u0"], first)
    assert json.loads((tmp_path / "second" / "summary.json").read_text())["warm_start"] == str(tmp_path / "first")
    longer = TINY.replace("T = 1.0", "T = 2.0")
    (tmp_path / "q.toml").write_text(longer)
    capsys.readouterr()
    assert cli.main(["solve", str(tmp_path / "q.toml"), "--warm-start", str(tmp_path / "first"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --warm-start: ") and "(20, 2)" in err and "(40, 2)" in err and err.count("\n") == 1
    with pytest.raises(SystemExit) as info:                      # a usage mistake: argparse's one line
        cli.main(["solve", str(tmp_path / "p.toml"), "--sigma", "-1"])
    assert info.value.code == 2 and "--sigma: must be a finite number >= 0" in capsys.readouterr().err


ROBOTS = ("import jax.numpy as jnp\nimport ergodic_sddp as es\n"
          "def glider(sigma=0.0, noise_reading='brownian', drag=0.0):\n"
          "    return es.StochasticSystem(drift=lambda x, u: u - drag * x, diffusion=lambda x, u: jnp.eye(2),\n"
          "                               noise_intensity=sigma, noise_reading=noise_reading)\n")


def test_agents_take_user_models_as_dynamics_does(tmp_path):
    (tmp_path / "robots_i20.py").write_text(ROBOTS)
    raw = copy.deepcopy(tomllib.loads(TINY))
    raw.pop("dynamics"), raw.pop("initial")
    raw["agents"] = [{"model": "unicycle", "x0": [2.0, 2.0, 0.0, 0.0]},
                     {"model": "robots_i20:glider", "state_dim": 2, "control_dim": 2, "explored": [0, 1],
                      "drag": 0.5, "x0": [7.0, 7.0]}]
    raw["solver"]["guess"] = [0.05, 0.3, 0.1, 0.1]
    raw["cost"] = {"R": [0.1] * 4}
    loaded = problem_file.parse(copy.deepcopy(raw), tmp_path)
    prob = loaded.problem
    assert prob.sensor_dim == 6 and prob.control_dim == 4 and prob.agent_explored == ((0, 1), (4, 5))
    x = np.array([2.0, 2.0, 0.0, 0.0, 7.0, 7.0])
    np.testing.assert_allclose(np.asarray(prob.system.drift(x, np.array([0.0, 0.0, 1.0, -1.0])))[4:],
                               [1.0 - 3.5, -1.0 - 3.5])        # u - drag x for the second agent
    assert loaded.state_names[4:] == ("$x_{0}$ [2]", "$x_{1}$ [2]")
    raw["agents"][1]["mass"] = 2.0
    with pytest.raises(problem_file.ProblemFileError, match=r"^agents\[1\]\.mass: not a parameter of"):
        problem_file.parse(copy.deepcopy(raw), tmp_path)
    raw["agents"][1].pop("mass"), raw["agents"][1].pop("state_dim")
    with pytest.raises(problem_file.ProblemFileError, match=r"^agents\[1\]\.state_dim: missing"):
        problem_file.parse(raw, tmp_path)
