"""The tables of numbers in BENCHMARKS.md and the site's pages are generated from committed data files
(docs/study_summary.json, BENCHMARKS.json) by `make docs`, and agree with them."""
import json
import shutil
from pathlib import Path

from tools import docs_tables

ROOT = Path(__file__).resolve().parents[1]
# where each generated block lives now that the README is short: the study's page, the benchmarks
WHERE = {**dict.fromkeys(docs_tables.STUDY_TABLES, {"docs/paper-study.md"}),
         **dict.fromkeys(docs_tables.SEARCH_SCENARIOS, {"docs/searching.md"}),
         "benchmarks": {"BENCHMARKS.md", "docs/benchmarks.md"}, "benchmark_run": {"BENCHMARKS.md"},
         "study_verdict": {"README.md", "docs/paper-study.md"}}  # the README's count of claims that hold


def _blocks_by_document(root):
    return {path.relative_to(root).as_posix(): docs_tables.blocks(path.read_text())
            for path in docs_tables.documents(root) if path.exists()}


def test_every_generated_block_is_where_its_readers_look():
    found = {}
    for document, blocks in _blocks_by_document(ROOT).items():
        for name in blocks:
            found.setdefault(name, set()).add(document)
    assert found == WHERE


def test_the_tables_agree_with_the_committed_data():
    assert docs_tables.main(["--root", str(ROOT), "--check"]) == 0


def _copy_documents(tmp_path):
    (tmp_path / "docs").mkdir()
    for name in ("README.md", "BENCHMARKS.md", "BENCHMARKS.json", "docs/study_summary.json", "docs/paper-study.md",
                 "docs/benchmarks.md"):
        shutil.copyfile(ROOT / name, tmp_path / name)


def test_the_check_fails_when_a_number_changes(tmp_path, capsys):
    _copy_documents(tmp_path)
    summary = json.loads((tmp_path / "docs/study_summary.json").read_text())
    cell = summary["cells"][0]
    cell["ergodic_cost"]["mean"] = cell["ergodic_cost"]["mean"] * 1.5
    (tmp_path / "docs/study_summary.json").write_text(json.dumps(summary))
    assert docs_tables.main(["--root", str(tmp_path), "--check"]) == 1
    assert "docs/paper-study.md: study_cells" in capsys.readouterr().err
    mean = f"{cell['ergodic_cost']['mean']:.3g}"
    assert docs_tables.main(["--root", str(tmp_path)]) == 0                # make docs rewrites the block
    assert mean in docs_tables.blocks((tmp_path / "docs/paper-study.md").read_text())["study_cells"]
    assert docs_tables.main(["--root", str(tmp_path), "--check"]) == 0


def test_benchmarks_md_is_todays_run_with_its_command_and_machine(tmp_path):
    """BENCHMARKS.md carries the run in BENCHMARKS.json: its date, machine and command, and its numbers;
    another run's JSON gives another page."""
    _copy_documents(tmp_path)
    bench = json.loads((ROOT / "BENCHMARKS.json").read_text())
    page = (ROOT / "BENCHMARKS.md").read_text()
    assert bench["date"] in page and bench["machine"] in page and "make bench" in page
    assert f"| {bench['sddp_iteration_ms']:.1f} |" in page
    bench.update(date="2031-01-02", machine="another machine", sddp_iteration_ms=12.25)
    (tmp_path / "BENCHMARKS.json").write_text(json.dumps(bench))
    assert docs_tables.main(["--root", str(tmp_path)]) == 0
    page = (tmp_path / "BENCHMARKS.md").read_text()
    assert "2031-01-02" in page and "another machine" in page and "| 12.2 |" in page


def test_crocoddyl_ratios_are_marked_unless_the_run_put_crocoddyl_on_one_thread():
    """Issue 35: with Crocoddyl's default 2 threads per problem its solves slow down in a process that
    ran JAX, and the ratios ours / Crocoddyl's come out too small."""
    bench = {"unicycle_ratio_T200": 2.9, "sddp_iteration_ms": 40.0}
    assert docs_tables.CROCODDYL_CAVEAT in docs_tables.benchmarks_table(bench)
    one_thread = docs_tables.benchmarks_table({**bench, "crocoddyl_nthreads": 1})
    assert docs_tables.CROCODDYL_CAVEAT not in one_thread and "| 2.9 |" in one_thread


def test_a_search_table_keeps_its_best_method_lines_as_printed():
    """table.md is the table, a blank line, then lines a page would run together into one paragraph."""
    text = "| method |\n|---|\n| sddp |\n\nbest: sddp (...)\n  against ddp: ...\n"
    assert docs_tables.search_table(text) == "| method |\n|---|\n| sddp |\n\n```text\nbest: sddp (...)\n  against ddp: ...\n```"
    assert docs_tables.search_table("Not measured yet.\n") == "Not measured yet."
