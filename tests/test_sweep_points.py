"""The cap on a sweep's number of points: what it suggests, and where it is written for users."""
from pathlib import Path

import pytest


ROOT = Path(__file__).resolve().parents[1]


def test_the_point_cap_suggests_list_mode_only_to_a_grid():
    from ergodic_sddp.core.resources import MAX_SWEEP_POINTS, check_sweep_points
    with pytest.raises(ValueError) as grid:
        check_sweep_points(MAX_SWEEP_POINTS + 1, "a grid", mode="grid")
    with pytest.raises(ValueError) as listed:
        check_sweep_points(MAX_SWEEP_POINTS + 1, "a list", mode="list")
    assert 'mode = "list"' in str(grid.value) and 'mode = "list"' not in str(listed.value)


def test_the_point_cap_is_in_sweep_help_and_the_sweeps_page():
    from ergodic_sddp.apps import cli
    from ergodic_sddp.core.resources import MAX_SWEEP_POINTS
    import contextlib
    import io
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        cli.main(["sweep", "--help"])
    assert f"at most {MAX_SWEEP_POINTS} points" in " ".join(out.getvalue().split())
    section = (ROOT / "docs" / "sweeps.md").read_text()
    assert f"{MAX_SWEEP_POINTS:,}".replace(",", " ") + " points" in section


def test_a_list_mode_sweep_file_past_the_cap_is_not_told_to_use_list_mode():
    from ergodic_sddp.core.resources import MAX_SWEEP_POINTS
    from ergodic_sddp.io import sweep_file
    examples = Path(__file__).resolve().parents[1] / "examples"
    data = {"base": "sweep_base.toml", "mode": "list",
            "sweep": {"noise.sigma": [0.01 * i for i in range(MAX_SWEEP_POINTS + 1)]}}
    with pytest.raises(ValueError) as refused:
        sweep_file.parse(data, examples)
    assert "points" in str(refused.value) and 'mode = "list"' not in str(refused.value)

