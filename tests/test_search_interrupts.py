"""Ctrl-C during `ergodic-sddp search`: one line saying what is kept, exit 130, and a folder that never
claims a result set it does not hold. The interrupt is raised in-process from a monkeypatched step."""
import json
from pathlib import Path

import pytest

from helpers import run_cli

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def tiny_search(tmp_path, methods=("lawnmower", "greedy")) -> Path:
    """search_one_target.toml cut to seconds: two methods that do not plan, a coarse grid, 8 s of budget."""
    raw = (EXAMPLES / "search_one_target.toml").read_text()
    raw = raw.replace('methods = ["sddp", "ddp", "fixed", "lawnmower", "greedy"]',
                      "methods = [" + ", ".join(f'"{m}"' for m in methods) + "]")
    raw = raw.replace("budget = 80.0", "budget = 8.0").replace("grid = [40, 40]", "grid = [16, 16]")
    path = tmp_path / "s.toml"
    path.write_text(raw.replace("eid_grid = [20, 20]", "eid_grid = [8, 8]"))
    return path


def _manifest(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text())


def _stop(*args, **kwargs):
    raise KeyboardInterrupt


def test_a_search_interrupted_before_its_first_result_leaves_a_folder_marked_incomplete(tmp_path, monkeypatch):
    """Before: `timeout -s INT 20 ergodic-sddp search ...` left a manifest saying complete: true over a
    folder that held only .gitignore (`plot` then said it lacked search.json)."""
    from ergodic_sddp.apps import search_run
    file, out = tiny_search(tmp_path), tmp_path / "o"
    monkeypatch.setattr(search_run, "run", _stop)  # the first method's search
    result = run_cli(["search", str(file), "--out", str(out)])
    assert result.rc == 130 and len(result.text.strip().splitlines()) == 1, result.text
    assert "no finished search" in result.text and "unchanged" not in result.text, result.text
    assert _manifest(out)["complete"] is False
    monkeypatch.undo()
    shown = run_cli(["plot", str(out)])
    assert shown.rc == 2 and len(shown.text.strip().splitlines()) == 1, shown.text
    assert "holds no finished search" in shown.text, shown.text


def test_a_search_interrupted_over_a_finished_one_leaves_that_one_as_it_was(tmp_path, monkeypatch):
    from ergodic_sddp.apps import search_run
    file, out = tiny_search(tmp_path), tmp_path / "o"
    assert run_cli(["search", str(file), "--out", str(out)]).rc == 0
    before = (out / "search.json").read_bytes()
    monkeypatch.setattr(search_run, "run", _stop)
    result = run_cli(["search", str(file), "--out", str(out)])
    assert result.rc == 130 and "the result set" in result.text and "unchanged" in result.text, result.text
    assert _manifest(out)["complete"] is True and (out / "search.json").read_bytes() == before
    monkeypatch.undo()
    assert run_cli(["plot", str(out)]).rc == 0
