"""The README's tables of numbers are generated from committed data files
(docs/study_summary.json, BENCHMARKS.json) by `make docs`, and agree with them."""
import json
import shutil
from pathlib import Path

from tools import docs_tables

ROOT = Path(__file__).resolve().parents[1]
EXPECTED = {*docs_tables.STUDY_TABLES, "benchmarks"}


def test_readme_has_every_generated_block():
    assert set(docs_tables.blocks((ROOT / "README.md").read_text())) == EXPECTED


def test_readme_tables_agree_with_the_committed_data():
    assert docs_tables.main(["--root", str(ROOT), "--check"]) == 0


def test_the_check_fails_when_a_number_changes(tmp_path, capsys):
    (tmp_path / "docs").mkdir()
    for name in ("README.md", "BENCHMARKS.json", "docs/study_summary.json"):
        shutil.copyfile(ROOT / name, tmp_path / name)
    summary = json.loads((tmp_path / "docs/study_summary.json").read_text())
    cell = summary["cells"][0]
    cell["ergodic_cost"]["mean"] = cell["ergodic_cost"]["mean"] * 1.5
    (tmp_path / "docs/study_summary.json").write_text(json.dumps(summary))
    assert docs_tables.main(["--root", str(tmp_path), "--check"]) == 1
    assert "study_cells" in capsys.readouterr().err
    mean = f"{cell['ergodic_cost']['mean']:.3g}"
    assert docs_tables.main(["--root", str(tmp_path)]) == 0                # make docs rewrites the block
    assert mean in docs_tables.blocks((tmp_path / "README.md").read_text())["study_cells"]
    assert docs_tables.main(["--root", str(tmp_path), "--check"]) == 0
