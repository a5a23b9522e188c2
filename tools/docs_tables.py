"""``make docs``: the tables of numbers in README.md, BENCHMARKS.md and the site's pages (docs/*.md),
generated from the files runs write.

Each generated block sits between two marker comments, e.g.::

    <!-- generated: study_cells (docs/study_summary.json) -->
    | σ_s | ... |
    <!-- end generated: study_cells -->

and is rewritten from ``docs/study_summary.json`` (a copy of the ``summary.json`` that
``ergodic-sddp reproduce`` writes; ``--update-from DIR`` copies DIR/summary.json there first) and
``BENCHMARKS.json`` (``make bench``), and the search pages' Monte Carlo tables from
``docs/search_tables/<scenario>.md`` (``make search-tables``). A block may appear in more than one document. ``--check``
changes nothing and exits 1 when a block differs from what the data give (tests/test_docs_tables.py
runs it on the committed files). Only text between markers is touched.

    python -m tools.docs_tables [--root .] [--update-from results] [--check]
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
from pathlib import Path

from ergodic_sddp.apps import compare
from ergodic_sddp.apps.study import claims_table, claims_verdict

ROOT = Path(__file__).resolve().parents[1]
SUMMARY = Path("docs/study_summary.json")
BENCHMARKS = Path("BENCHMARKS.json")
MARKER = re.compile(r"<!-- generated: (\w+) \(([^)]*)\) -->\n(.*?)<!-- end generated: \1 -->", re.S)
NAMES = {"ergodic_cost": "ergodic cost (21)", "cost": "closed-loop cost (22)"}


def _g(v, digits: int = 3) -> str:
    """Three significant digits, a minus sign for negatives, n/a for a missing (diverged) value."""
    if v is None:
        return "n/a"
    text = f"{v:.{digits}g}" if v != 0 else "0"
    return text.replace("-", "−")


def _signed(v) -> str:
    return "n/a" if v is None else ("0" if v == 0 else ("+" if v > 0 else "") + _g(v, 2))


def _cells(summary: dict) -> dict:
    return {(c["sigma"], c["algorithm"]): c for c in summary["cells"]}


def paper_table(summary: dict) -> str:
    lines = [
        "| quantity (σ_s = 0) | paper | ours, DDP | ours, S-DDP | relative difference (DDP / S-DDP) | source |",
        "|---|---|---|---|---|---|",
    ]
    for r in summary["paper_comparison"]:
        rel = " / ".join(
            "n/a"
            if r["relative_difference"][a] is None
            else f"{100 * r['relative_difference'][a]:+.1f} %".replace("-", "−")
            for a in compare.ALGORITHMS
        )
        lines.append(
            f"| {NAMES.get(r['quantity'], r['quantity'])} | ≈ {r['paper']:g} | {_g(r['ours']['ddp'])} | "
            f"{_g(r['ours']['sddp'])} | {rel} | {r['source']} |"
        )
    return "\n".join(lines)


def cells_table(summary: dict) -> str:
    by = _cells(summary)
    lines = [
        "| σ_s | DDP ergodic cost mean (median) | S-DDP ergodic cost mean (median) | DDP cost mean (median) "
        "| S-DDP cost mean (median) | diverged DDP / S-DDP |",
        "|---|---|---|---|---|---|",
    ]
    for s in sorted({c["sigma"] for c in summary["cells"]}):
        d, e = by[(s, "ddp")], by[(s, "sddp")]
        pair = lambda c, q: f"{_g(c[q]['mean'])} ({_g(c[q]['median'])})"
        lines.append(
            f"| {s:g} | {pair(d, 'ergodic_cost')} | {pair(e, 'ergodic_cost')} | {pair(d, 'cost')} | "
            f"{pair(e, 'cost')} | {d['diverged']} / {e['diverged']} |"
        )
    return "\n".join(lines)


def paired_table(summary: dict) -> str:
    lines = [
        "| σ_s | ergodic cost: DDP / S-DDP mean (capped) | ergodic cost: S-DDP − DDP [95 % interval] "
        "| cost: DDP / S-DDP mean (capped) | cost: S-DDP − DDP [95 % interval] |",
        "|---|---|---|---|---|",
    ]
    for c in summary["comparison"]["sigmas"]:
        cols = []
        for q in compare.QUANTITIES:
            p = c["paired"][q]
            cols.append(f"{_g(c['ddp'][q]['mean_capped'])} / {_g(c['sddp'][q]['mean_capped'])}")
            cols.append(f"{_signed(p['mean'])} [{_signed(p['ci95'][0])}, {_signed(p['ci95'][1])}]")
        lines.append(f"| {c['sigma']:g} | " + " | ".join(cols) + " |")
    return "\n".join(lines)


def solves_table(summary: dict) -> str:
    lines = ["| solve | iterations | converged | status |", "|---|---|---|---|"]
    for e in summary["solves"]:
        name = "DDP" if e["algorithm"] == "ddp" else f"S-DDP, σ_s = {e['sigma']:g}"
        lines.append(f"| {name} | {e['iterations']} | {'yes' if e['converged'] else 'NO'} | {e['status']} |")
    return "\n".join(lines)


BENCH_ROWS = (
    ("sddp_iteration_ms", "S-DDP, paper problem: ms per iteration", "{:.1f}"),
    ("sddp_iterations", "S-DDP, paper problem: iterations", "{:d}"),
    ("sddp_solve_seconds", "S-DDP, paper problem: solve (s)", "{:.1f}"),
    ("ddp_iteration_ms", "DDP, paper problem: ms per iteration", "{:.1f}"),
    ("compile_seconds", "compilation of one solver (s)", "{:.1f}"),
    (
        "compile_seconds_cached",
        "compilation in a second process, cache filled: first solve minus its repeat (s)",
        "{:.1f}",
    ),
    ("floor_ratio", "S-DDP iteration over its arithmetic floor (×)", "{:.1f}"),
    ("structured_speedup", "structured over dense backward pass, first-order expansion (×)", "{:.1f}"),
    ("mc_rollout_steps_per_s", "Monte Carlo rollout-steps per s", "{:.3g}"),
    ("receding_seconds", "`examples/receding_unicycle.toml`, 20 rollouts (s)", "{:.0f}"),
    ("unicycle_ratio_T20", "Crocoddyl's unicycle T = 20, ours / Crocoddyl's time per solve", "{:.1f}"),
    ("unicycle_iteration_ratio_T20", "Crocoddyl's unicycle T = 20, ours / Crocoddyl's time per iteration", "{:.1f}"),
    ("unicycle_ratio_T200", "Crocoddyl's unicycle T = 200, ours / Crocoddyl's time per solve", "{:.1f}"),
    ("unicycle_iteration_ratio_T200", "Crocoddyl's unicycle T = 200, ours / Crocoddyl's time per iteration", "{:.1f}"),
    ("unicycle_ratio_T1000", "Crocoddyl's unicycle T = 1000, ours / Crocoddyl's time per solve", "{:.1f}"),
    (
        "unicycle_iteration_ratio_T1000",
        "Crocoddyl's unicycle T = 1000, ours / Crocoddyl's time per iteration",
        "{:.1f}",
    ),
    ("unicycle_batch_ratio_T20", "64 unicycles T = 20, solve_many / Crocoddyl's loop", "{:.1f}"),
    ("unicycle_batch_ratio_T200", "64 unicycles T = 200, solve_many / Crocoddyl's loop", "{:.1f}"),
    ("reproduce_seconds", "`reproduce`, whole study, empty compilation cache (s)", "{:.0f}"),
    ("reproduce_warm_seconds", "`reproduce`, whole study, filled compilation cache (s)", "{:.0f}"),
)


# the rows of Crocoddyl's ratios: a run that did not record Crocoddyl on one thread gave them too small
CROCODDYL_ROWS = tuple(key for key, _, _ in BENCH_ROWS if key.startswith("unicycle_"))
CROCODDYL_CAVEAT = " (Crocoddyl on its default 2 threads: too small, see the history)"


def benchmarks_table(bench: dict) -> str:
    lines = [
        f"| measured ({bench.get('date', '?')}, {bench.get('cpus', '?')} CPUs, {bench.get('device', '?')}) | value |",
        "|---|---|",
    ]
    one_thread = bench.get("crocoddyl_nthreads") == 1
    for key, label, fmt in BENCH_ROWS:
        if isinstance(bench.get(key), (int, float)):
            caveat = CROCODDYL_CAVEAT if key in CROCODDYL_ROWS and not one_thread else ""
            lines.append(f"| {label}{caveat} | {fmt.format(bench[key])} |")
    return "\n".join(lines)


def benchmark_run(bench: dict) -> str:
    """The command, machine and date of the run BENCHMARKS.json holds."""
    return (
        f"Command: `make bench` (`python -m benchmarks.bench --json BENCHMARKS.json`), run on "
        f"{bench.get('date', '?')}. Machine: {bench.get('machine', '?')}, {bench.get('cpus', '?')} CPUs, "
        f"device {bench.get('device', '?')}, JAX {bench.get('jax', '?')}, float64."
    )


BENCH_BLOCKS = {"benchmarks": benchmarks_table, "benchmark_run": benchmark_run}

STUDY_TABLES = {
    "study_paper": paper_table,
    "study_cells": cells_table,
    "study_paired": paired_table,
    "study_claims": lambda s: claims_table(s["claims"]),
    "study_verdict": lambda s: claims_verdict(s["claims"]),
    "study_solves": solves_table,
}


# the search Monte Carlo tables: docs/search_tables/<scenario>.md, the table.md that
# `ergodic-sddp search examples/<scenario>.toml --trials N` writes (`make search-tables` copies them)
SEARCH_TABLES = Path("docs/search_tables")
SEARCH_SCENARIOS = ("search_one_target", "search_bearing", "search_two_modes", "search_large_map")


def search_table(text: str) -> str:
    """A search's table.md for a page: the table, then the best-method lines as they were printed."""
    table, _, words = text.strip("\n").partition("\n\n")
    return table if not words else f"{table}\n\n```text\n{words}\n```"


def generate(name: str, root: Path) -> str:
    """The text of block ``name`` from the committed data under ``root``."""
    if name in SEARCH_SCENARIOS:
        return search_table((root / SEARCH_TABLES / f"{name}.md").read_text())
    if name in STUDY_TABLES:
        return STUDY_TABLES[name](json.loads((root / SUMMARY).read_text()))
    if name in BENCH_BLOCKS:
        return BENCH_BLOCKS[name](json.loads((root / BENCHMARKS).read_text()))
    known = [*STUDY_TABLES, *BENCH_BLOCKS, *SEARCH_SCENARIOS]
    raise ValueError(f"unknown generated block {name!r} (known: {', '.join(known)})")


def documents(root: Path) -> list[Path]:
    """The files that may hold generated blocks: README.md, BENCHMARKS.md and the site's pages."""
    return [root / "README.md", root / "BENCHMARKS.md", *sorted((root / "docs").glob("*.md"))]


def render(text: str, root: Path) -> str:
    """``text`` (a document) with every generated block rewritten from the data."""

    def block(m):
        return (
            f"<!-- generated: {m.group(1)} ({m.group(2)}) -->\n{generate(m.group(1), root)}\n"
            f"<!-- end generated: {m.group(1)} -->"
        )

    return MARKER.sub(block, text)


def blocks(text: str) -> dict:
    """{name: text} of the generated blocks of the document ``text``."""
    return {m.group(1): m.group(3).rstrip("\n") for m in MARKER.finditer(text)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.docs_tables", description=__doc__.split("\n\n")[0])
    p.add_argument("--root", type=Path, default=ROOT, help="the repository (default: this checkout)")
    p.add_argument(
        "--update-from",
        type=Path,
        default=None,
        metavar="DIR",
        help="copy DIR/summary.json (a finished reproduce folder) to docs/study_summary.json first",
    )
    p.add_argument("--check", action="store_true", help="change nothing; exit 1 if a block differs from the data")
    args = p.parse_args(argv)
    if args.update_from is not None:
        shutil.copyfile(args.update_from / "summary.json", args.root / SUMMARY)
    stale, written = [], 0
    for path in documents(args.root):
        try:
            old = path.read_text() if path.exists() else ""
            new = render(old, args.root)
        except (OSError, ValueError, KeyError) as exc:
            print(f"error: {path.name}: {exc}", file=sys.stderr)
            return 2
        changed = [n for n, text in blocks(new).items() if blocks(old).get(n) != text]
        stale += [f"{path.relative_to(args.root)}: {name}" for name in changed]
        written += len(blocks(new))
        if new != old and not args.check:
            path.write_text(new)
    if args.check:
        if stale:
            print(f"generated blocks differ from the data: {', '.join(stale)} (run `make docs`)", file=sys.stderr)
            return 1
        return 0
    print(f"{written} generated blocks in {len(documents(args.root))} documents")
    return 0


if __name__ == "__main__":
    sys.exit(main())
