"""``ergodic-sddp bench``: speed benchmarks (see BENCHMARKS.md)."""
from __future__ import annotations


def add_parser(sub):
    p = sub.add_parser("bench", help="speed benchmarks: solver, backward passes, Monte Carlo, scaling")
    p.add_argument("--json", default=None, help="write the numbers to this JSON file")
    p.add_argument("--repeats", type=int, default=5, help="repetitions per timing (median, min-max)")
    p.add_argument("--skip-reproduce", action="store_true", help="do not time the full default reproduce")


def main(args) -> int:
    raise SystemExit("bench: not implemented yet")
