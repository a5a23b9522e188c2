"""Problem files: validation messages, built-in models, images, and the user commands."""
import copy
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

import ergodic_sddp as es
from ergodic_sddp.io import problem_file
from ergodic_sddp.apps.cli import main

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
BASE = tomllib.loads(problem_file.EXAMPLE)


def broken(**changes):
    raw = copy.deepcopy(BASE)
    for dotted, value in changes.items():
        section, _, key = dotted.partition(".")
        if value is DELETE:
            raw[section].pop(key)
        else:
            raw.setdefault(section, {})[key] = value
    return raw


DELETE = object()

CASES = [
    ({"domain.colour": 3}, "domain.colour: unknown key"),
    ({"domain.K": "eight"}, "domain.K: expected int"),
    ({"domain.K": 0}, "domain.K: must be an integer >= 1"),
    ({"domain.lengths": DELETE}, "domain.lengths: missing"),
    ({"domain.weights": "flat"}, "domain.weights: must be one of"),
    ({"domain.normalization": "unit"}, "domain.normalization: must be one of"),
    ({"domain.normalization": 1}, "domain.normalization: expected str"),
    ({"density.cov": [[1.0, 2.0], [2.0, 1.0]]}, "density.cov: must be symmetric positive definite"),
    ({"density.type": "cloud"}, "density.type: must be one of"),
    ({"density.mean": [50.0, 50.0], "density.cov": [[0.01, 0], [0, 0.01]]}, "density: has no mass on the domain"),
    ({"density.type": "image", "density.mean": DELETE, "density.cov": DELETE, "density.file": "missing.png"},
     "density.file: cannot read"),
    ({"density.type": "mixture"}, "density.weights: missing"),
    ({"dynamics.model": "boat"}, "dynamics.model: must be one of"),
    ({"dynamics.model": "nosuchmodule:robot"}, "dynamics.model: cannot import"),
    ({"dynamics.dim": 3}, "dynamics.dim: not a parameter of model"),
    ({"noise.sigma": -1.0}, "noise.sigma: must be >= 0"),
    ({"noise.reading": "white"}, "noise.reading: must be"),
    ({"cost.R": [0.1, -0.1]}, "cost.R: must be symmetric positive definite"),
    ({"cost.R": [0.1, 0.1, 0.1]}, "cost.R: this robot has 2 inputs, so R takes 2 numbers (one weight per input, e.g. R = [0.1, 0.1]) or a 2 x 2 matrix; got 3 numbers"),
    ({"cost.q": -3.0}, "cost.q: must be a finite number >= 0"),
    ({"horizon.dt": 0.0}, "horizon.dt: must be in (0, T"),
    ({"horizon.dt": 0.03}, "horizon.dt: must divide T"),
    ({"initial.x0": [1.0, 2.0]}, "initial.x0: expected 4 numbers"),
    ({"solver.method": "ilqr"}, "solver.method: must be"),
    ({"solver.guess": [0.1]}, "solver.guess: expected 2 numbers"),
    ({"dynamics.explored": [0, 9]}, "dynamics.explored: indices must be distinct and in [0, 3]"),
    ({"limits.lower": [0.0, 0.0]}, "limits.upper: missing"),
    ({"limits.lower": [1.0, 0.0], "limits.upper": [0.0, 1.0]}, "limits: need lower < upper"),
    ({"limits.lower": [0.0], "limits.upper": [1.0]}, "limits: lower and upper need 2 entries"),
    ({"receding.replan_every": 5000}, "receding.replan_every: must be in [1, 999]"),
]


@pytest.mark.parametrize("changes,message", CASES, ids=[m.split(":")[0] + str(i) for i, (_, m) in enumerate(CASES)])
def test_broken_files_report_one_line_naming_the_key(changes, message):
    with pytest.raises(problem_file.ProblemFileError) as info:
        problem_file.parse(broken(**changes))
    text = str(info.value)
    assert message in text and "\n" not in text


def test_agents_tables_are_checked():
    raw = copy.deepcopy(BASE)
    raw.pop("dynamics")
    raw.pop("initial")
    raw["agents"] = [{"model": "unicycle", "x0": [1.0, 1.0, 0.0, 0.0]}, {"model": "unicycle", "x0": [1.0, 2.0]}]
    with pytest.raises(problem_file.ProblemFileError, match=r"agents\[1\].x0: expected 4 numbers"):
        problem_file.parse(raw)
    raw["agents"][1] = {"model": "unicycle", "x0": [9.0, 1.0, 0.0, 0.0], "speed": 3}
    with pytest.raises(problem_file.ProblemFileError, match=r"agents\[1\].speed: unknown key"):
        problem_file.parse(raw)
    raw["agents"][1].pop("speed")
    raw["solver"]["guess"] = [0.05, 0.1, 0.05, 0.1]
    raw["cost"]["R"] = [0.1] * 4
    loaded = problem_file.parse(raw)
    assert loaded.problem.agent_explored == ((0, 1), (4, 5)) and loaded.problem.control_dim == 4
    with_dyn = copy.deepcopy(raw)
    with_dyn["dynamics"] = {"model": "unicycle"}
    with pytest.raises(problem_file.ProblemFileError, match="dynamics: not allowed together"):
        problem_file.parse(with_dyn)


def test_cli_reports_errors_without_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(problem_file.EXAMPLE.replace("K = 8", "K = -2"))
    assert main(["solve", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "error: domain.K: must be an integer >= 1, got -2"
    notoml = tmp_path / "x.toml"
    notoml.write_text("[domain\n")
    assert main(["solve", str(notoml)]) == 2
    assert "not valid TOML" in capsys.readouterr().err
    garbage = tmp_path / "garbage.png"
    garbage.write_bytes(b"not a png")
    img = tmp_path / "img.toml"
    img.write_text(re.sub(r"^(mean|cov) = .*\n", "", problem_file.EXAMPLE.replace('type = "gaussian"', 'type = "image"\nfile = "garbage.png"'), flags=re.M))
    assert main(["solve", str(img)]) == 2
    assert "density.file: cannot read" in capsys.readouterr().err


def test_image_density_orientation(tmp_path):
    """A bright spot in the top-left of a picture is high density at small x, large y."""
    import matplotlib.pyplot as plt
    pic = np.zeros((40, 60))
    pic[2:8, 3:9] = 1.0  # rows from the top, columns from the left
    plt.imsave(tmp_path / "map.png", pic, cmap="gray")
    values = problem_file.load_image(tmp_path / "map.png", [6.0, 4.0])
    dens = es.GridDensity(values, [6.0, 4.0])
    assert float(dens.pdf(np.array([0.6, 3.5]))) > 10 * float(dens.pdf(np.array([5.0, 0.5])))
    pic = np.zeros((40, 60))
    pic[15:21, 25:31] = 1.0
    plt.imsave(tmp_path / "center.png", pic, cmap="gray")
    blurred = problem_file.load_image(tmp_path / "center.png", [6.0, 4.0], blur=0.5)
    assert blurred.max() < 0.5  # spread out
    assert np.unravel_index(blurred.argmax(), blurred.shape) == pytest.approx((27.5, 21.5), abs=1)


def test_user_model_from_module(tmp_path, monkeypatch):
    (tmp_path / "my_robot.py").write_text(
        "import jax.numpy as jnp\nimport ergodic_sddp as es\n"
        "def robot(sigma=0.0, noise_reading='brownian'):\n"
        "    return es.StochasticSystem(drift=lambda x, u: u, diffusion=lambda x, u: jnp.eye(2), noise_intensity=sigma,"
        " noise_reading=noise_reading)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    raw = broken(**{"dynamics.model": "my_robot:robot", "initial.x0": [1.0, 1.0]})
    with pytest.raises(problem_file.ProblemFileError, match="dynamics.state_dim: missing"):
        problem_file.parse(raw)
    raw["dynamics"].update(state_dim=2, control_dim=2, explored=[0, 1])
    loaded = problem_file.parse(raw)
    assert loaded.problem.sensor_dim == 2


def reduced(path: Path) -> dict:
    raw = tomllib.loads(path.read_text())
    raw["horizon"]["T"] = raw["horizon"]["dt"] * 80
    raw.setdefault("solver", {})["max_iterations"] = 15
    if "receding" in raw:
        raw["receding"].update(replan_every=40, max_iterations=5)
    return raw


# search files (search_*.toml) are `ergodic-sddp search` files: tests/test_search_file.py runs them
@pytest.mark.parametrize("example", sorted(p.name for p in EXAMPLES.glob("*.toml") if not p.name.startswith("search_")))
def test_examples_run_at_reduced_size(example, tmp_path):
    from ergodic_sddp.apps import runs
    loaded = problem_file.parse(reduced(EXAMPLES / example), EXAMPLES)
    summary = runs.solve_to_directory(loaded, tmp_path / "out", rollouts=16, log=lambda m: None)
    assert np.isfinite(summary["cost"]) and summary["iterations"] >= 1
    assert summary["monte_carlo"]["rollouts"] == 16
    for name in ("solution.npz", "summary.json", "path.png", "histories.png", "rollouts.png"):
        assert (tmp_path / "out" / name).exists()


def test_init_solve_plot_animate(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["init"]) == 0
    assert main(["init"]) == 2  # refuses to overwrite
    text = Path("problem.toml").read_text().replace("dt = 0.01 ", "dt = 0.1 ").replace("max_iterations = 1000",
                                                                                      "max_iterations = 20")
    Path("problem.toml").write_text(text)
    assert main(["solve", "problem.toml", "--rollouts", "8"]) == 0
    out = tmp_path / "problem"
    with np.load(out / "solution.npz") as d:
        assert d["x"].shape == (101, 85) and d["K"].shape == (100, 2, 85)
    (out / "path.png").unlink()
    assert main(["plot", str(out)]) == 0 and (out / "path.png").exists()
    assert main(["animate", str(out), "--frames", "5"]) == 0 and (out / "coverage.gif").stat().st_size > 1000


def test_init_leaves_the_weights_to_the_rule_and_the_normaliser_defaults_to_orthonormal():
    loaded = problem_file.parse(copy.deepcopy(BASE))
    assert loaded.problem.basis.normalization == "orthonormal"
    assert "q" not in BASE["cost"] and "qf" not in BASE["cost"]
    assert "docs/decisions.md" in problem_file.EXAMPLE.split("normalization =")[0].split("\n[domain]\n")[1]
    raw = copy.deepcopy(BASE)
    raw["domain"]["normalization"] = "area"
    assert problem_file.parse(raw).problem.basis.normalization == "area"


def test_describe_checks_the_file_without_building_or_importing_anything(tmp_path):
    """The description is the whole checked file; the user's module is imported and the picture
    read only by the build."""
    import sys
    raw = copy.deepcopy(BASE)
    raw["dynamics"] = {"model": "robots_never_imported:car", "state_dim": 4, "control_dim": 2, "explored": [0, 1],
                       "drag": 0.2}
    raw["density"] = {"type": "image", "file": "missing.png", "blur": 0.5}
    raw["solver"]["hessian"] = "gauss-newton"
    d = problem_file.describe(raw)
    assert "robots_never_imported" not in sys.modules
    assert d.models[0].params == {"drag": 0.2} and d.models[0].explored == (0, 1)
    assert d.density.file == "missing.png" and d.horizon.steps == 1000 and d.method == "sddp"
    assert d.options == es.SolverOptions(max_iterations=1000, tolerance=1e-6, hessian="gauss-newton")
    with pytest.raises(problem_file.ProblemFileError, match=r"^density\.file: "):
        problem_file.build(d, tmp_path)
    with pytest.raises(problem_file.ProblemFileError, match=r"^solver\.tolerance: must be in \(0, 1\)"):
        problem_file.describe(broken(**{"solver.tolerance": 2.0}))


def test_a_file_gives_one_solver_options_object_shared_by_solve():
    loaded = problem_file.parse(broken(**{"solver.max_iterations": 7, "solver.method": "ddp"}))
    assert loaded.method == "ddp" and isinstance(loaded.options, es.SolverOptions)
    assert loaded.options == es.SolverOptions(max_iterations=7)
    assert not hasattr(problem_file, "SolverSettings")
