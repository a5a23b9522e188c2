"""Reading result folders and files back (plot, --warm-start, load_solution): damaged folders and
files are refused in the words of the command that reads them, with what to run."""
from pathlib import Path

import pytest

from helpers import run_cli, tiny_problem_file

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    """A finished `solve` folder of the tiny problem (3 iterations), copied by each test that tampers."""
    from ergodic_sddp.apps import cli
    root = tmp_path_factory.mktemp("solved")
    (root / "p.toml").write_text(tiny_problem_file())
    assert cli.main([
        "solve", str(root / "p.toml"), "--out", str(root / "R"), "--no-progress"]) == 0
    return root


def _copy(solved, tmp_path, name="D"):
    import shutil
    return Path(shutil.copytree(solved / "R", tmp_path / name))


def _tamper(path, **changes):
    """Rewrite the .npz ``path`` with some arrays changed (``f(array) -> array``)."""
    import numpy as np
    with np.load(path) as d:
        arrays = {k: d[k] for k in d.files}
    arrays.update({k: f(arrays[k]) for k, f in changes.items()})
    np.savez(path, **arrays)


def test_plot_without_density_npz_says_what_to_run(solved, tmp_path):
    """Before: "D/density.npz does not exist" and nothing about what to do."""
    d = _copy(solved, tmp_path)
    (d / "density.npz").unlink()
    result = run_cli(["plot", str(d)])
    assert result.rc == 2 and "density.npz" in result.text
    assert f"ergodic-sddp solve FILE --out {d}` again" in result.text, result.text


def test_plot_calls_a_manifest_that_is_not_an_object_invalid(solved, tmp_path):
    """Before: "D has no manifest.json" for a manifest.json that is there but is `[1, 2]`."""
    d = _copy(solved, tmp_path)
    (d / "manifest.json").write_text("[1, 2]")
    result = run_cli(["plot", str(d)])
    assert result.rc == 2 and "not a valid manifest" in result.text and "has no" not in result.text, result.text


def test_plot_of_a_path_that_does_not_exist_says_so(tmp_path):
    result = run_cli(["plot", str(tmp_path / "nowhere")])
    assert result.rc == 2 and "does not exist" in result.text, result.text


@pytest.mark.parametrize("damage,says", [
    ({"x": lambda x: x * float("nan")}, "x: holds NaN"),
    ({"x": lambda x: x[:10]}, "expected"),
    ({"x": lambda x: x * 1e300}, "x: holds values as large as"),
    ({"u": lambda u: u * float("nan")}, "u: holds NaN"),
    ("truncate", "cannot read"),
])
def test_a_warm_start_is_checked_as_plot_checks_it(solved, tmp_path, damage, says):
    """Before: a solution.npz whose x is broken was accepted as a warm start (only u was read); a NaN
    u was reported as a shape mismatch; a truncated file got "delete it to recompute"."""
    d = _copy(solved, tmp_path)
    if damage == "truncate":
        data = (d / "solution.npz").read_bytes()
        (d / "solution.npz").write_bytes(data[: len(data) // 2])
    else:
        _tamper(d / "solution.npz", **damage)
    (tmp_path / "p.toml").write_text(tiny_problem_file())
    result = run_cli(["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "W"), "--warm-start", str(d),
                   "--no-progress"])
    assert result.rc == 2 and result.text.startswith("error: --warm-start:"), result.text
    assert says in result.text and "delete it" not in result.text, result.text
    assert not (tmp_path / "W" / "solution.npz").exists()
    assert run_cli(["plot", str(d)]).rc == 2  # the same file, refused by plot too


def test_load_solution_of_a_missing_file_is_file_not_found(tmp_path):
    """Before: ValueError only. Now a FileNotFoundError, still a ValueError (the documented type)."""
    import ergodic_sddp as es
    with pytest.raises(FileNotFoundError) as caught:
        es.load_solution(tmp_path / "missing.npz")
    assert isinstance(caught.value, ValueError) and "does not exist" in str(caught.value)


def test_load_solution_and_plot_refuse_huge_values_alike(solved, tmp_path):
    """Before: x * 1e300 loaded through the API while `plot` refused it (past 1e150)."""
    import ergodic_sddp as es
    d = _copy(solved, tmp_path)
    _tamper(d / "solution.npz", x=lambda x: x * 1e300)
    with pytest.raises(ValueError, match="x: holds values as large as"):
        es.load_solution(d / "solution.npz")
    result = run_cli(["plot", str(d)])
    assert result.rc == 2 and "x: holds values as large as" in result.text


def test_a_warm_start_that_is_a_file_is_named(tmp_path):
    """Found by trying it (ux3): `--warm-start problem.toml` said "problem.toml/solution.npz: Not a directory"."""
    (tmp_path / "p.toml").write_text(tiny_problem_file())
    result = run_cli(["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "R"), "--warm-start",
                   str(tmp_path / "p.toml"), "--no-progress"])
    assert result.rc == 2 and result.text.startswith("error: --warm-start:") and "not a folder" in result.text


def test_plot_of_a_sweep_without_sweep_json_says_what_to_run(tmp_path):
    """Found by trying it (ux3): "error: S/sweep.json does not exist", no advice."""
    (tmp_path / "S").mkdir()
    (tmp_path / "S" / "manifest.json").write_text('{"kind": "sweep", "files": [], "complete": true}')
    result = run_cli(["plot", str(tmp_path / "S")])
    assert result.rc == 2 and "lacks sweep.json" in result.text and "ergodic-sddp sweep FILE --out" in result.text, \
        result.text


@pytest.mark.parametrize("method", ["sddp", "../../outside"])
def test_plot_of_a_search_reads_its_runs_inside_the_folder_and_says_what_to_run(tmp_path, method):
    """Found by trying it (ux3): a deleted runs/sddp.npz was "does not exist" with no advice, and a method
    name in search.json was joined to the folder's path unchecked."""
    from ergodic_sddp.apps import search_run
    (tmp_path / "outside.npz").write_bytes(b"")
    with pytest.raises(ValueError) as caught:
        search_run._runs(tmp_path, {"methods": [method], "runs": {method: {}}})
    text = str(caught.value)
    assert ("ergodic-sddp search FILE --out DIR` again" in text) if method == "sddp" else ("not a name inside" in text)

