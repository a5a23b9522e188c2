"""Every numeric input has a range: work that would run for hours or exhaust memory is refused
from its inputs alone, before anything is allocated, in one line naming the input and the limit
(issue 33's cases, each a named regression test)."""
import tomllib
import warnings
from types import SimpleNamespace
from pathlib import Path

import jax
import numpy as np
import pytest

import ergodic_sddp as es
from ergodic_sddp.apps.cli import main
from ergodic_sddp.apps.study import StudyConfig
from ergodic_sddp.core import resources
from ergodic_sddp.io import problem_file
from ergodic_sddp.io.problem_description import describe
from ergodic_sddp.io.search_file import describe_search
from ergodic_sddp.problems.problem import OutsideDomainWarning
from ergodic_sddp.target_search.loop import Searcher, SearchSettings
from ergodic_sddp.target_search.trials import SEED_STRIDE
from helpers import paper_problem, tiny_problem_file

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def _search_raw():
    return tomllib.loads((EXAMPLES / "search_one_target.toml").read_text())


# --- reproduce: --dt and --substeps -------------------------------------------------------
@pytest.mark.parametrize("case, argv, named", [
    ("dt-2e-8", ["--dt", "2e-8"], "--dt: 500,000,000 time steps"),       # past 4 GiB in 36 s before
    ("dt-1e-9", ["--dt", "1e-9"], "--dt: 10,000,000,000 time steps"),    # MemoryError 149 GiB before
    ("substeps-1e9", ["--substeps", "1000000000"], "--substeps: 1,000,000,000,000 time steps"),
])
def test_reproduce_refuses_unbounded_steps_before_any_folder(case, argv, named, tmp_path, capsys):
    out = tmp_path / "study"
    assert main(["reproduce", "--out", str(out), "--no-progress", *argv]) == 2
    err = _one_line(capsys)
    assert named in err and "100,000 allowed" in err and resources.STEPS_VARIABLE in err
    assert not out.exists()  # refused before the folder (and its lock) was made


# --- problem files: T / dt ------------------------------------------------------------------
def test_problem_file_with_milliseconds_as_seconds_is_refused(tmp_path, capsys):
    """T = 30000 with dt = 0.05 was accepted, grew to 12.9 GB and ignored Ctrl-C for minutes."""
    path = tmp_path / "ms.toml"
    path.write_text(tiny_problem_file().replace("T = 1.0", "T = 30000.0"))
    assert main(["solve", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = _one_line(capsys)
    assert err.startswith("error: horizon.T: T / dt = 30000 / 0.05 gives 600,000 time steps") and \
        resources.STEPS_VARIABLE in err
    assert not (tmp_path / "out").exists()


def test_the_steps_limit_is_raised_by_its_variable(monkeypatch):
    raw = tomllib.loads(tiny_problem_file().replace("T = 1.0", "T = 30000.0"))
    with pytest.raises(ValueError, match="600,000 time steps"):
        describe(raw)
    monkeypatch.setenv(resources.STEPS_VARIABLE, "1e6")
    assert describe(raw).horizon.steps == 600_000


def test_library_problem_refuses_a_horizon_past_the_limit():
    with pytest.raises(ValueError, match=r"^horizon: 600,000 time steps"):
        paper_problem(horizon=600_000)


def test_simulate_refuses_substeps_past_the_limit():
    prob = paper_problem(horizon=10, dt=0.01, K=2)
    n = prob.state_dim
    sol = SimpleNamespace(x=np.zeros((11, n)), u=np.zeros((10, 2)), K=np.zeros((10, 2, n)))
    with pytest.raises(ValueError, match=r"^substeps: 1,000,000 time steps"):
        es.simulate(prob, sol, 2, substeps=10**5)


# --- search files: targets x cells ----------------------------------------------------------
@pytest.mark.parametrize("case, edit, named", [
    ("count-1e6", lambda r: r["targets"].update(count=10**6), "targets.count: 1,000,000 targets"),
    ("count-2**62", lambda r: r["targets"].update(count=2**62), "targets.count: 4,611,686,018,427,387,904"),
    ("positions-5000", lambda r: r["targets"].update(positions=[[5.0, 5.0]] * 5000),
     "targets.positions: 5,000 targets"),
    ("grid-4096", lambda r: r["search"].update(grid=[4096, 4096], budget=4.0), "search.grid: 1.38e+10 cell"),
    ("budget-1e300", lambda r: r["search"].update(budget=1e300), "search.budget: 1e+300 s"),
])
def test_search_files_bound_targets_cells_and_steps(case, edit, named):
    raw = _search_raw()
    if case.startswith("count"):
        del raw["targets"]["positions"]
    edit(raw)
    with pytest.raises(ValueError) as caught:
        describe_search(raw)
    assert str(caught.value).startswith(named), caught.value


def test_search_count_of_2_to_the_62_is_one_line_from_the_cli(tmp_path, capsys):
    """It aborted the process inside XLA (SIGABRT, "overflow in static extent product")."""
    text = (EXAMPLES / "search_one_target.toml").read_text().replace("positions = [[6.5, 7.0]]", f"count = {2**62}")
    (tmp_path / "s.toml").write_text(text)
    assert main(["search", str(tmp_path / "s.toml"), "--out", str(tmp_path / "out")]) == 2
    assert "targets.count" in _one_line(capsys)


def test_searcher_bounds_the_library_search_too():
    raw = _search_raw()
    raw["domain"].setdefault("K", 10)  # a search file may leave K to the sensor's range; a problem file may not
    loaded = problem_file.parse({k: v for k, v in raw.items() if k not in ("sensor", "targets", "search")}
                                | {"density": {"type": "uniform"}})
    settings = SearchSettings(replan_every=10, budget=20, grid=(4096, 4096))
    with pytest.raises(ValueError, match=r"^grid: .* cell evaluations"):
        Searcher(loaded.problem, es.range_detector(1.0), settings)


# --- seeds: one range everywhere ------------------------------------------------------------
def test_seeds_have_one_range_in_every_file_and_flag(tmp_path, capsys):
    raw = _search_raw()
    raw["search"]["seed"] = 2**63 - 1  # failed with OverflowError after the first method before
    with pytest.raises(ValueError, match=r"^search.seed: must be an integer in \[0, 2\^53\)"):
        describe_search(raw)
    raw["search"]["seed"] = resources.MAX_SEED
    assert describe_search(raw).seed == 2**53 - 1
    problem = tmp_path / "p.toml"
    problem.write_text(tiny_problem_file())
    for argv in (["solve", str(problem), "--seed", str(2**53)],
                 ["reproduce", "--out", str(tmp_path / "r"), "--seed", str(2**53)]):
        with pytest.raises(SystemExit) as code:
            main(argv)
        assert code.value.code == 2 and "--seed: expected an integer in [0, 2^53)" in _one_line(capsys)
    with pytest.raises(ValueError, match=r"^seed: must be an integer in \[0, 2\^53\)"):
        StudyConfig(seed=2**53)


def test_derived_search_seeds_stay_in_64_bits():
    """The trials' seeds seed * 100003 + t overflowed numpy's int64 for large seeds."""
    seed = resources.derived_seed(resources.MAX_SEED, SEED_STRIDE, 7)
    assert 0 <= seed < 2**63
    jax.random.PRNGKey(seed)  # what search.run makes of it (raised OverflowError)
    assert resources.derived_seed(12, SEED_STRIDE, 7) == 12 * SEED_STRIDE + 7  # earlier runs' seeds hold


# --- x0 outside the domain: a warning, one line from the CLI ---------------------------------
def test_x0_outside_the_domain_warns_in_the_files_terms(tmp_path, capsys):
    raw = tomllib.loads(tiny_problem_file().replace("x0 = [8.0, 8.0", "x0 = [12.0, 8.0"))
    with pytest.warns(OutsideDomainWarning, match=r"^initial.x0: puts the sensor at \[12.0, 8.0\], outside"):
        problem_file.parse(raw)
    with warnings.catch_warnings():
        warnings.simplefilter("error", OutsideDomainWarning)
        problem_file.parse(tomllib.loads(tiny_problem_file()))  # inside: no warning


def test_x0_warning_is_one_line_from_the_cli(tmp_path, capsys):
    path = tmp_path / "p.toml"
    path.write_text(tiny_problem_file(max_iterations=1).replace("x0 = [8.0, 8.0", "x0 = [-3.0, 8.0"))
    with warnings.catch_warnings():
        warnings.simplefilter("default")
        main(["solve", str(path), "--out", str(tmp_path / "out"), "--no-progress"])
    lines = [line for line in capsys.readouterr().err.splitlines() if "outside the domain" in line]
    assert lines and lines[0].startswith("warning: initial.x0: puts the sensor at [-3.0, 8.0]"), lines


# --- values nested deeper than any key takes, and a model that raises inside the solve ---------------------
@pytest.mark.parametrize("depth, says", [
    (500, "lists nested too deeply to read"),      # RecursionError from the TOML reader, "rerun" advice, exit 1
    (30, 'sweep.noise.sigma: nested more than 16 levels deep'),
])
def test_a_sweep_axis_nested_hundreds_of_levels_deep_is_one_line(tmp_path, capsys, depth, says):
    (tmp_path / "base.toml").write_text(tiny_problem_file(sigma=0.1))
    value = "[" * depth + "0.1" + "]" * depth
    (tmp_path / "s.toml").write_text(f'base = "base.toml"\n[sweep]\n"noise.sigma" = [{value}]\n')
    assert main(["sweep", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    assert says in _one_line(capsys)


def test_a_problem_file_nested_hundreds_of_levels_deep_is_one_line(tmp_path, capsys):
    path = tmp_path / "p.toml"
    path.write_text(tiny_problem_file().replace("x0 = [8.0, 8.0, 0.0, 1.57]", "x0 = " + "[" * 500 + "]" * 500))
    assert main(["solve", str(path), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    assert "lists nested too deeply to read" in _one_line(capsys)


RAISING_MODEL = '''
import dataclasses
import jax
import ergodic_sddp as es

calls = [0]


def _host(x):
    calls[0] += 1
    if calls[0] > 200:
        raise ValueError("raising_model: no drift here")


def model(sigma=0.0):
    base = es.unicycle(sigma)
    f = base.drift

    def drift(x, u):
        jax.debug.callback(_host, x)
        return f(x, u)
    return dataclasses.replace(base, drift=drift)
'''


def test_a_model_that_raises_inside_the_solve_is_one_line(tmp_path, monkeypatch, capsys):
    """Ended in "JaxRuntimeError: INTERNAL: CpuCallback error ... (unexpected)", exit 1, after JAX
    printed the model's traceback."""
    (tmp_path / "raising_model.py").write_text(RAISING_MODEL)
    monkeypatch.syspath_prepend(str(tmp_path))
    text = tiny_problem_file(max_iterations=20).replace(
        'model = "unicycle"', 'model = "raising_model:model"\nstate_dim = 4\ncontrol_dim = 2\nexplored = [0, 1]')
    (tmp_path / "p.toml").write_text(text)
    assert main(["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = _one_line(capsys)
    assert "the problem's model raised while the command ran: ValueError: raising_model: no drift here" in err
    assert not (tmp_path / "o" / "solution.npz").exists()


def test_one_reading_of_the_available_memory_serves_for_a_second_then_is_read_again(monkeypatch):
    """A small solve checked /proc/meminfo two or three times (options, problem); one reading now
    serves MEMINFO_SECONDS (issue 35). The limit variable is still read at every check."""
    reads, clock = [], [100.0]

    class Meminfo:
        def __init__(self, path):
            pass

        def read_text(self):
            reads.append(1)
            return f"MemTotal: 1 kB\nMemAvailable: {len(reads)} kB\n"

    monkeypatch.setattr(resources, "Path", Meminfo)
    monkeypatch.setattr(resources.time, "monotonic", lambda: clock[0])
    monkeypatch.setattr(resources, "_MEMINFO", [None, -float("inf")])
    monkeypatch.delenv(resources.MEMORY_VARIABLE, raising=False)
    assert resources.memory_limit_bytes() == 1024 and resources.memory_limit_bytes() == 1024 and len(reads) == 1
    clock[0] += resources.MEMINFO_SECONDS
    assert resources.memory_limit_bytes() == 2048 and len(reads) == 2
    monkeypatch.setenv(resources.MEMORY_VARIABLE, "3")
    assert resources.memory_limit_bytes() == 3 * resources.GIB
