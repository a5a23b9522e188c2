"""Search files and `ergodic-sddp search`: one-line errors naming the key, the result folder, plot."""
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from ergodic_sddp.io.search_file import parse_search

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _raw(name="search_one_target.toml"):
    return tomllib.loads((EXAMPLES / name).read_text())


def test_both_shipped_examples_parse():
    one = parse_search(_raw())
    assert one.sensor.name == "range_detector" and one.n_targets == 1 and one.decoy is None
    three = parse_search(_raw("search_three_targets.toml"))
    assert three.sensor.name == "bearing_sensor" and three.n_targets == 3
    np.testing.assert_allclose(three.decoy, [3.0, 3.0])
    assert three.settings.budget == 600 and three.settings.replan_every == 10


def test_the_scenario_examples_parse_with_the_default_K_and_a_two_mode_prior():
    from ergodic_sddp.target_search.loop import Searcher
    bearing, large, modes = (parse_search(_raw(f"search_{n}.toml")) for n in ("bearing", "large_map", "two_modes"))
    assert bearing.sensor.name == "bearing_sensor" and bearing.problem.basis.K == 5
    assert large.n_targets == 3 and large.problem.basis.K == 20
    assert modes.prior is not None and modes.problem.basis.K == 10
    searcher = Searcher(modes.problem, modes.sensor, modes.settings, prior=modes.prior, n_targets=1)
    pts = np.asarray(searcher.grid.points)
    by_hand = sum(np.exp(-np.sum((pts - m) ** 2, axis=1) / 2.0) for m in ([2.5, 2.5], [7.5, 7.5]))  # std 1
    np.testing.assert_allclose(np.exp(np.asarray(searcher.prior[0])), by_hand / by_hand.sum(), rtol=1e-9)


@pytest.mark.parametrize("name, sensor_range, lengths, K", [
    ("search_one_target.toml", 1.0, [10.0, 10.0], 10),    # 10 / 1: the finest half-wave is the range
    ("search_one_target.toml", 0.7, [20.0, 10.0], 24),    # 28.6 -> the upper limit
    ("search_three_targets.toml", 2.5, [10.0, 10.0], 4),  # 10 / 2.5
    ("search_three_targets.toml", None, [7.0, 3.0], 4),   # the bearing sensor's default range 2: 3.5 -> 4
])
def test_a_search_file_without_K_resolves_the_sensor_range(name, sensor_range, lengths, K):
    raw = _raw(name)
    raw["domain"] = {"lengths": lengths}
    raw["targets"].pop("decoy", None)
    raw["targets"]["positions"] = [[1.0, 1.0]] * len(raw["targets"]["positions"])
    raw["initial"]["x0"] = [0.5, 0.5]
    raw["sensor"].pop("range")
    if sensor_range is not None:
        raw["sensor"]["range"] = sensor_range
    assert parse_search(raw).problem.basis.K == K
    raw["domain"]["K"] = 5
    assert parse_search(raw).problem.basis.K == 5                 # the file's own K wins


@pytest.mark.parametrize("edit, message", [
    (lambda r: r["sensor"].update(type="sonar"), "sensor.type: must be one of"),
    (lambda r: r["sensor"].update(std=0.1), "sensor.std: not a parameter of range_detector"),
    (lambda r: r["sensor"].update(p_max=1.5), "sensor.p_max: must be a probability"),
    (lambda r: r["targets"].update(positions=[[11.0, 2.0]]), "targets.positions: every position must lie"),
    (lambda r: r["targets"].update(count=2), "targets: give either positions"),
    (lambda r: r["targets"].update(decoy_target=3), "targets.decoy_target: must be a target index"),
    (lambda r: r["search"].update(replan_every=51), "search.replan_every: must be in [1, 50]"),
    (lambda r: r["search"].update(methods=["sddp", "random"]), "search.methods: each must be one of"),
    (lambda r: r["search"].update(grid=[40]), "search.grid: expected 2 whole numbers"),
    (lambda r: r["search"].update(eid="kl"), "search.eid: must be"),
    (lambda r: r["search"].update(budget="80"), "search.budget: expected float"),
    (lambda r: r["search"].update(speed=1.0), "search.speed: unknown key"),
    (lambda r: r.update(density={"type": "uniform"}), "density: not used by a search"),
    (lambda r: r.pop("sensor"), "sensor: missing"),
    (lambda r: r["targets"].update(mode_std=1.0), "targets.mode_std: given without modes"),
    (lambda r: r["targets"].update(modes=[[2.0, 12.0]]), "targets.modes: every position must lie"),
    (lambda r: r["targets"].update(modes=[[2.0, 2.0]], mode_std=-1.0), "targets.mode_std: must be > 0"),
])
def test_bad_search_files_are_one_line_naming_the_key(edit, message):
    raw = _raw()
    edit(raw)
    with pytest.raises(ValueError) as info:
        parse_search(raw)
    assert str(info.value).startswith(message) and "\n" not in str(info.value)


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "ergodic_sddp.apps.cli", *args], capture_output=True, text=True, cwd=cwd)


def test_cli_search_writes_the_folder_and_plot_redraws_it(tmp_path):
    raw = (EXAMPLES / "search_one_target.toml").read_text()
    raw = raw.replace('methods = ["sddp", "ddp", "fixed", "lawnmower", "greedy"]', 'methods = ["lawnmower", "greedy"]')
    raw = raw.replace("budget = 80.0", "budget = 8.0").replace("grid = [40, 40]", "grid = [16, 16]")
    (tmp_path / "s.toml").write_text(raw.replace("eid_grid = [20, 20]", "eid_grid = [8, 8]"))
    refused = _cli("search", "s.toml", "--out", "out", "--trials", "2", "--workers", "0", cwd=tmp_path)
    assert refused.returncode == 2 and refused.stderr.startswith("error: --workers") and "Traceback" not in refused.stderr
    done = _cli("search", "s.toml", "--out", "out", "--trials", "2", "--workers", "2", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    info = json.loads((tmp_path / "out" / "search.json").read_text())
    assert info["runs"]["lawnmower"]["steps"] == 40 and info["monte_carlo"]["trials"] == 2
    assert info["monte_carlo"]["workers"] == 2
    # 8 s cannot localise: the reason printed is the budget, and the table decides with a warning
    assert "lawnmower: not localised, failure (budget spent before localising)" in done.stdout
    assert "| plans converged |" in done.stdout and "best: " in done.stdout
    assert "warning: 2 trials (fewer than 30)" in done.stdout
    assert info["monte_carlo"]["best"]["few_trials"] and info["runs"]["greedy"]["failure"].startswith("budget")
    for name in ("runs/lawnmower.npz", "trials.npz", "table.md", "search_lawnmower.png", "curves.png"):
        assert (tmp_path / "out" / name).is_file()
    assert (tmp_path / "out" / ".gitignore").read_text().splitlines()[-1] == "*"  # stays out of a clone's git
    (tmp_path / "out" / "curves.png").unlink()
    again = _cli("plot", "out", cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert (tmp_path / "out" / "curves.png").is_file()
    gif = _cli("animate", "out", "--frames", "3", cwd=tmp_path)
    assert gif.returncode == 0, gif.stderr
    assert (tmp_path / "out" / "search.gif").stat().st_size > 0
    bad = _cli("search", "s.toml", "--out", "out", "--trials", "-1", cwd=tmp_path)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--trials" in bad.stderr


def test_search_help_names_every_key_without_markup(tmp_path):
    from ergodic_sddp.io.search_file import SEARCH_SCHEMA
    shown = _cli("search", "--help", cwd=tmp_path)
    assert shown.returncode == 0, shown.stderr
    text = shown.stdout
    assert "``" not in text and ":class:" not in text and "problem_description" not in text
    for section, keys in SEARCH_SCHEMA.items():
        for key in keys:
            assert key in text, f"search --help does not name {section}.{key}"
