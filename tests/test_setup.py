"""What a new user meets first: the install, where results go, the messages, the Policy."""
import copy
import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest

import ergodic_sddp as es
from ergodic_sddp.apps import cli
from ergodic_sddp.io import problem_file
from helpers import tiny_problem_file

ROOT = Path(__file__).resolve().parents[1]
TINY = tiny_problem_file(max_iterations=3)


def test_license_is_an_spdx_string_and_the_build_backend_supports_it():
    """setuptools >= 77 warns at every install about `project.license` as a table."""
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert isinstance(meta["project"]["license"], str) and meta["project"]["license"] == "MIT"
    (spec,) = [r for r in meta["build-system"]["requires"] if r.startswith("setuptools")]
    assert int(re.search(r">=\s*(\d+)", spec).group(1)) >= 77


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_a_solve_inside_a_clone_leaves_git_status_clean(tmp_path):
    git = lambda *a: subprocess.run(["git", *a], cwd=tmp_path, capture_output=True, text=True, check=True).stdout
    git("init", "-q")
    (tmp_path / "examples").mkdir()
    (tmp_path / "examples" / "tiny.toml").write_text(TINY)
    git("add", "-A")
    git("-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "problem")
    assert cli.main(["solve", str(tmp_path / "examples" / "tiny.toml"), "--no-progress"]) == 0
    assert (tmp_path / "examples" / "tiny" / "solution.npz").is_file()
    assert git("status", "--porcelain") == ""           # the default folder examples/tiny/ is ignored
    assert cli.main(["plot", str(tmp_path / "examples" / "tiny")]) == 0  # its .gitignore is one of its files
    assert git("status", "--porcelain") == ""


MODEL = ("import jax.numpy as jnp\nimport ergodic_sddp as es\n"
         "def car(sigma=0.0, noise_reading='brownian'):\n"
         "    return es.StochasticSystem(drift=lambda x, u: jnp.concatenate([x[2:] , u]),\n"
         "                               diffusion=lambda x, u: jnp.eye(4)[:, 2:], noise_intensity=sigma, noise_reading=noise_reading)\n")


@pytest.mark.parametrize("state_dim, x0, key", [(3, [1.0, 1.0, 0.0, 0.0], "dynamics.state_dim"),
                                                 (4, [1.0, 1.0, 0.0], "initial.x0")])
def test_a_wrong_state_size_is_blamed_on_the_key_that_is_wrong(tmp_path, state_dim, x0, key):
    (tmp_path / "cars_i20.py").write_text(MODEL)
    raw = copy.deepcopy(tomllib.loads(TINY))
    raw["dynamics"] = {"model": "cars_i20:car", "state_dim": state_dim, "control_dim": 2, "explored": [0, 1]}
    raw["initial"]["x0"] = x0
    with pytest.raises(problem_file.ProblemFileError) as info:
        problem_file.parse(raw, tmp_path)
    assert str(info.value).startswith(f"{key}:"), str(info.value)


def test_policy_step_index_and_z_are_both_the_current_state():
    prob = es.ErgodicProblem(es.unicycle(0.0), es.FourierBasis([10.0, 10.0], 2), es.Gaussian([5.0, 5.0], np.eye(2)),
                             R=np.eye(2) * 0.1, x0=[8.0, 8.0, 0.0, 1.57], dt=0.05, horizon=10)
    sol = es.solve(prob, np.full((10, 2), 0.1), max_iterations=2)
    policy = es.Policy(sol, prob)
    assert policy.step_index is None and policy.z.shape == (prob.basis.size,)
    policy(0, np.asarray(sol.x[0, :4]))
    policy(0.06, np.asarray(sol.x[1, :4]))       # a time: the step whose interval holds it
    assert policy.step_index == 1 and policy.index_of(0.149) == 2
    np.testing.assert_allclose(policy.z, np.asarray(sol.x[1, 4:]), atol=1e-12)
