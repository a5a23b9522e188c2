"""Coverage the user can check (issue 34): how a solve shared its time over the map against how the
map shares its information, and the rules for T and K from the map, the robot's speed and the
smallest feature."""
import json
from pathlib import Path

import numpy as np
import pytest
from helpers import tiny_problem_file

from ergodic_sddp.apps import check, coverage
from ergodic_sddp.io.init_template import EXAMPLE
from ergodic_sddp.io.problem_description import describe, read_toml

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_information_shares_follow_the_map():
    """Independent truths: a uniform map gives every cell the same share; a mixture of two equal
    blobs placed symmetrically gives each half of the map half the information."""
    import ergodic_sddp as es
    from ergodic_sddp.problems.densities import values_on
    lengths = np.array([20.0, 10.0])
    cells = coverage.coarse_cells(lengths)
    assert cells == (8, 4)
    flat = coverage.information_shares(lambda p: np.ones(p.shape[:-1]), lengths, cells)
    assert np.allclose(flat, 1 / 32)
    blobs = es.GaussianMixture([0.5, 0.5], [[5.0, 5.0], [15.0, 5.0]], [np.eye(2), np.eye(2)])
    info = coverage.information_shares(lambda p: values_on(blobs, p), lengths, cells)
    assert abs(info[:4].sum() - 0.5) < 1e-9 and info[1:3, 1:3].sum() > 0.45 and info[5:7, 1:3].sum() > 0.45


def test_time_shares_and_their_distance_from_the_information():
    lengths, cells = np.array([20.0, 10.0]), (8, 4)
    info = np.full(cells, 1 / 32)
    still = np.tile([[1.0, 1.0]], (100, 1))  # a sensor that never leaves cell (0, 0)
    time, outside = coverage.time_shares(still, lengths, cells)
    assert time[0, 0] == 1.0 and outside == 0.0
    assert abs(coverage.distance(time, info) - 31 / 32) < 1e-12
    half_out = np.concatenate([still, np.tile([[-1.0, 1.0]], (100, 1))])  # half the time outside the map
    time, outside = coverage.time_shares(half_out, lengths, cells)
    assert outside == 0.5 and abs(coverage.distance(time, info, outside) - (0.5 * (0.5 - 1 / 32 + 31 / 32) + 0.25)) < 1e-12


def test_the_coverage_line_names_the_cell_that_got_least_of_its_share():
    """Found by a new user's tryout (issue 34): a plan that never visited a region holding 25 % of
    the information (four cells of 6-7 % each) got a line naming an over-visited cell (19 % of the
    information, 28 % of the time): only cells of at least half the richest's share were read."""
    info = np.array([[0.19, 0.06], [0.19, 0.07], [0.19, 0.06], [0.18, 0.06]])
    time = np.array([[0.28, 0.0], [0.25, 0.0], [0.24, 0.0], [0.23, 0.0]])
    report = {"cells": [4, 2], "information": info.tolist(), "time": time.tolist(), "outside": 0.0,
              "distance": coverage.distance(time, info)}
    line = coverage.describe(report, [20.0, 10.0])
    assert line.endswith("the cell x 5-10, y 5-10 holds 7 % of the information and got 0 % of the time"), line


def test_a_plan_that_leaves_a_rich_region_out_is_warned():
    """Found by a new user's tryout (issue 34): a converged plan on the user's own map gave a region
    of four cells (25 % of the information) no time, and only the figure showed it."""
    info = np.array([[0.19, 0.06], [0.19, 0.07], [0.19, 0.06], [0.18, 0.06]])
    time = np.array([[0.28, 0.0], [0.25, 0.0], [0.24, 0.0], [0.23, 0.0]])
    report = {"cells": [4, 2], "information": info.tolist(), "time": time.tolist()}
    warning = coverage.missed_region(report, [20.0, 10.0])
    assert warning.startswith("coverage: 4 cells of the 4 x 2 grid holding 25 % of the information got 0 % of "
                              "the time (the richest of them: x 5-10, y 5-10, 7 % of the information)"), warning
    assert "cost.R" not in warning
    # found by the second tryout: the lever on a map the robot crossed at 0.14 m/s was a lower R
    slow = coverage.missed_region(report, [20.0, 10.0], mean_speed=0.14, speed=1.0)
    assert "the path's mean speed is 0.14 per s, under half the 1 the horizon advice assumes: a lower cost.R" in slow
    # the paper's problem's plan (sweep_base at sigma_s = 0.2): its poorest cell got 18 % of the time for
    # 25 % of the information; the cells it leaves out are nearly empty
    info = np.full((4, 4), 0.005)
    info[1:3, 1:3] = 0.2375
    time = np.zeros((4, 4))
    time[1:3, 1:3] = [[0.18, 0.30], [0.26, 0.26]]
    report = {"cells": [4, 4], "information": info.tolist(), "time": time.tolist()}
    assert coverage.missed_region(report, [10.0, 10.0]) is None


def test_the_solve_summary_reports_the_coverage(tmp_path, capsys):
    from ergodic_sddp.apps import cli

    (tmp_path / "tiny.toml").write_text(tiny_problem_file())
    assert cli.main(["solve", str(tmp_path / "tiny.toml"), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    report = json.loads((tmp_path / "out" / "summary.json").read_text())["coverage"]
    assert report["cells"] == [4, 4] and abs(sum(map(sum, report["time"])) + report["outside"] - 1) < 1e-12
    assert "coverage: time against information over a 4 x 4 grid of the map: distance" in capsys.readouterr().out
    assert (tmp_path / "out" / "coverage.png").is_file()  # the figure of the same report


def _two_blobs(T: float) -> dict:
    raw = read_toml(EXAMPLES / "two_blobs.toml")
    raw["horizon"]["T"] = T
    return raw


def test_the_rules_give_T_and_K_for_the_two_blob_map():
    """Found by trying it (issue 34): on a 20 x 10 map with two equal blobs, T = 30 s gave the blobs
    12.6 % and 29 % of the time; nothing said the horizon was short. The rule's numbers by hand:
    A = 2 pi (1.1774)^2 = 8.71, w = 2.3548, E = 10 + 2.3548; 4 (A / w + E) / 1 = 64.2 -> 65 s;
    K = round(20 / 2.3548) = 8."""
    d = describe(_two_blobs(30.0))
    f = coverage.map_features(d)
    assert abs(f.area - 2 * np.pi * (np.sqrt(2 * np.log(2))) ** 2) < 1e-9 and abs(f.width - 2.3548) < 1e-4
    assert abs(f.extent - 12.3548) < 1e-4
    assert coverage.suggested_T(f, 1.0) == 65.0 and coverage.suggested_K(f, d.domain.lengths) == 8
    assert coverage.suggested_T(f, 0.5) == 130.0 and coverage.suggested_T(f, 1.0, agents=2) == 35.0
    (advice,) = coverage.horizon_advice(d)
    assert advice.startswith("horizon.T = 30 s is short for this map: the rule T >= 4 (A / w + E) / v gives T = 65 s")
    assert coverage.horizon_advice(describe(_two_blobs(65.0))) == []


def test_check_says_the_horizon_is_short_and_the_template_follows_the_rule(tmp_path, capsys):
    raw = (EXAMPLES / "two_blobs.toml").read_text().replace("T = 65.0", "T = 30.0")
    (tmp_path / "short.toml").write_text(raw)
    assert check.main(type("Args", (), {"file": tmp_path / "short.toml"})) == 0
    out = capsys.readouterr()
    assert "warning: horizon.T = 30 s is short for this map" in out.err and "gives T = 65 s" in out.err
    assert "(1 warning)" in out.out
    (tmp_path / "p.toml").write_text(EXAMPLE)  # what `init` writes: its T and K follow the rules
    assert coverage.horizon_advice(describe(read_toml(tmp_path / "p.toml"))) == []


def test_a_pictures_features_have_their_own_widths(tmp_path):
    """Found by a new user's tryout (issue 34): on a picture the smallest feature was always L_max / K
    (w = 10 at K = 2 on a 20 m map holding a 2 m disc), so the K rule never spoke for a picture and the
    suggested T grew with K. The widths are the features' own now: a disc's diameter (counted along
    the picture's cells: pi / 4 of it, on the cautious side), a rectangle's 2ab / (a + b)."""
    from PIL import Image

    pixels = np.zeros((100, 200), np.uint8)  # rows are y (10 m), columns x (20 m): 0.1 m a pixel
    yy, xx = np.mgrid[0:100, 0:200]
    pixels[(xx - 50) ** 2 + (yy - 50) ** 2 <= 10**2] = 255  # a 2 m disc at (5, 5)
    pixels[20:45, 120:150] = 255  # a 3 m x 2.5 m rectangle
    Image.fromarray(pixels).save(tmp_path / "map.png")
    raw = {"domain": {"lengths": [20.0, 10.0], "K": 2}, "density": {"type": "image", "file": "map.png"},
           "dynamics": {"model": "diff_drive"}, "horizon": {"T": 200.0, "dt": 0.1},
           "initial": {"x0": [1.0, 1.0, 0.0]}}
    advice = {K: coverage.horizon_advice(describe({**raw, "domain": {"lengths": [20.0, 10.0], "K": K}}), tmp_path)
              for K in (2, 16)}
    widths = {K: coverage.map_features(describe({**raw, "domain": {"lengths": [20.0, 10.0], "K": K}}), tmp_path).width
              for K in (2, 16)}
    assert widths[2] == widths[16] and np.pi / 4 * 2.0 - 0.1 < widths[2] < 2.0, widths  # the disc's, whatever K
    (line,) = advice[2]
    assert line.startswith("domain.K = 2 resolves 10 (L_max / K), coarser than the smallest feature (1.5"), line
    assert advice[16] == []


def test_a_gaussian_centred_outside_the_map_is_warned(tmp_path, capsys):
    """Found by a new user's tryout (issue 34): mean = [15, 5] on a 10 x 10 map passed check without a
    word (an x0 outside gets a warning), and solve covered the right edge."""
    (tmp_path / "p.toml").write_text(EXAMPLE.replace("mean = [5.0, 5.0]", "mean = [15.0, 5.0]"))
    assert "mean = [15.0, 5.0]" in (tmp_path / "p.toml").read_text()
    assert check.main(type("Args", (), {"file": tmp_path / "p.toml"})) == 0
    assert ("warning: density.mean: [15.0, 5.0] is outside the domain [0, L] with L = [10.0, 10.0]"
            in capsys.readouterr().err)
    raw = _two_blobs(65.0)
    raw["density"]["means"] = [[5.0, 5.0], [25.0, 5.0]]
    assert coverage.horizon_advice(describe(raw))[0].startswith("density.means[1]: [25.0, 5.0] is outside the domain")


def test_a_thin_feature_asks_for_more_modes():
    raw = _two_blobs(200.0)
    raw["density"]["covs"] = [[[0.09, 0.0], [0.0, 0.09]]] * 2  # std 0.3: 0.71 wide, K >= 20 / 0.71 = 28
    (line,) = coverage.horizon_advice(describe(raw))
    assert line.startswith("domain.K = 8 resolves 2.5 (L_max / K), coarser than the smallest feature (0.706 wide)")
    assert line.endswith("K = 28")


@pytest.mark.slow
def test_the_two_blob_map_at_the_rules_horizon_shares_the_time_as_the_information(tmp_path):
    """The issue's measured target: examples/two_blobs.toml (T = 65 s, the rule's) gives each blob a
    share of the time within 1.5 m of it within a factor 1.5 of its share of the information there
    (measured: 26.4 % and 37.4 % against 33.8 %; T = 30 s: 27.5 % and 15.1 %)."""
    from ergodic_sddp.apps import cli

    assert cli.main(["solve", str(EXAMPLES / "two_blobs.toml"), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    xy = np.load(tmp_path / "o" / "solution.npz")["x"][:, :2]
    share = 0.5 * (1 - np.exp(-(1.5**2) / 2))  # each blob's information within 1.5 m of its centre
    for centre in ([5.0, 5.0], [15.0, 5.0]):
        time = np.mean(np.linalg.norm(xy - centre, axis=1) <= 1.5)
        assert share / 1.5 <= time <= share * 1.5, (centre, time, share)


def test_solve_ends_with_the_horizon_advice_and_a_refusal_stays_one_line(tmp_path, capsys):
    from ergodic_sddp.apps import cli

    (tmp_path / "tiny.toml").write_text(tiny_problem_file())  # T = 1 s on 10 x 10: short for its Gaussian
    assert cli.main(["solve", str(tmp_path / "tiny.toml"), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "warning: horizon.T = 1 s is short for this map" in err and "gives T = 20 s" in err
    bad = tiny_problem_file().replace("x0 = [", "x0 = [1.0, ")  # five numbers for the unicycle's four
    (tmp_path / "bad.toml").write_text(bad)
    assert cli.main(["solve", str(tmp_path / "bad.toml"), "--out", str(tmp_path / "b"), "--no-progress"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "error: initial.x0: expected 4 numbers (the state of unicycle), got 5"]


def test_the_docs_numbers_of_the_rules_are_the_codes():
    """docs/problems.md's numbers of the rules are computed here, not copied: the paper's T and K,
    the two-blob map's T and each blob's share of the information within 1.5 m."""
    text = " ".join((Path(__file__).resolve().parents[1] / "docs" / "problems.md").read_text().split())
    paper = describe(read_toml_text(EXAMPLE))
    f = coverage.map_features(paper)
    T, K = coverage.suggested_T(f, 1.0), coverage.suggested_K(f, paper.domain.lengths)
    assert f"gives T = {T:g} s and K = {K}, its own numbers" in text and (T, K) == (10.0, 8)
    blobs = coverage.map_features(describe(_two_blobs(30.0)))
    assert f"with the rule's T = {coverage.suggested_T(blobs, 1.0):g} s" in text
    assert f"each holds {100 * 0.5 * (1 - np.exp(-(1.5**2) / 2)):.1f} % of the information" in text


def read_toml_text(text: str) -> dict:
    import tomllib

    return tomllib.loads(text)
