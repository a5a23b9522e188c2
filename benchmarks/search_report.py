"""Tables from the files ``benchmarks.search_speed --json`` writes.

``python -m benchmarks.search_report table RUN.json [RUN2.json ...] [OUT.md]``: the Monte Carlo table and the best
method, exactly as ``ergodic-sddp search FILE --trials N`` prints them (the same trials, seeds and
functions: ``trials.table``, ``trials.markdown``, ``statistics.describe``), from the trials the
run finished (several files: consecutive runs, ``--first``, merged in trial order).

``python -m benchmarks.search_report eid FISHER.json [...] ENTROPY.json [...]`` (the entropy runs'
names contain "entropy"): per method that both runs
have, the EID "entropy" against "fisher" on the same trials: success rates, median times, and the
paired comparison (``statistics.compare``: the paired median of fisher's time minus entropy's,
positive when the entropy EID was faster, failures at the budget, and the success difference),
with 95 % intervals.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from ergodic_sddp.solver.results import Status
from ergodic_sddp.target_search import statistics
from ergodic_sddp.target_search import trials as mc


def load(*paths: str) -> dict:
    """One run from the files of consecutive runs (``--first``): their trials in order."""
    runs = []
    for path in paths:
        with open(path) as fh:
            runs.append(json.load(fh))
    runs.sort(key=lambda r: r["first"])
    merged = dict(runs[0])
    merged["methods"] = {m: {k: [] for k in row} for m, row in runs[0]["methods"].items()}
    expected = runs[0]["first"]
    for r in runs:
        if r["first"] != expected or r["file"] != runs[0]["file"] or r["eid"] != runs[0]["eid"]:
            raise SystemExit(f"error: {paths}: not consecutive runs of one file and EID")
        n = r["trials"]
        for m, row in r["methods"].items():
            for k, v in row.items():
                merged["methods"][m][k] += v[:n]
        expected += n
    merged["trials"] = expected - runs[0]["first"]
    return merged


def as_monte_carlo(run: dict) -> dict:
    """The ``trials.monte_carlo`` dictionary of a search_speed run (plan statuses as converged or not)."""
    out: dict = {"times": {}, "success": {}, "failure": {}, "plans": {}}
    for m, row in run["methods"].items():
        n = len(row["success"])
        out["times"][m] = np.array([np.inf if t is None else t for t in row["time"][:n]], dtype=float)
        out["success"][m] = np.array(row["success"][:n], dtype=bool)
        out["failure"][m] = np.array([mc.FAILURES.index(f or "success") for f in row["failure"][:n]], dtype=np.int64)
        status: list = []
        for its, conv in zip(row["iterations"][:n], row["converged"][:n]):
            done = 0 if conv is None else int(round(conv * len(its)))
            status += [int(Status.CONVERGED)] * done + [int(Status.MAX_ITERATIONS)] * (len(its) - done)
        out["plans"][m] = {"status": np.asarray(status, dtype=np.int64)}
    return out


def table(run: dict) -> str:
    out = as_monte_carlo(run)
    budget = float(run["budget_seconds"])
    reference = "sddp" if "sddp" in out["times"] else next(iter(out["times"]))
    rows = mc.table(out, budget, reference)
    return mc.markdown(rows, reference) + "\n\n" + statistics.describe(mc.decision(out, budget))


def _f(v, digits=1):
    return "inf" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def eid(fisher: dict, entropy: dict) -> str:
    a, b = as_monte_carlo(fisher), as_monte_carlo(entropy)
    budget = float(fisher["budget_seconds"])
    lines = [
        "| method | trials | success fisher / entropy | median time fisher / entropy (s) | "
        "fisher - entropy, paired median [95 %] (s) | success entropy - fisher [95 %] | "
        "trials entropy faster / slower |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in b["times"]:
        if m not in a["times"]:
            continue
        n = min(a["times"][m].size, b["times"][m].size)
        ta, sa, tb, sb = a["times"][m][:n], a["success"][m][:n], b["times"][m][:n], b["success"][m][:n]
        c = statistics.compare(tb, sb, ta, sa, budget)
        lines.append(
            f"| {m} | {n} | {100 * sa.mean():.0f} % / {100 * sb.mean():.0f} % | "
            f"{_f(np.median(ta))} / {_f(np.median(tb))} | {_f(c['median'])} [{'-inf' if c['low'] is None else _f(c['low'])}, {_f(c['high'])}] | "
            f"{100 * c['success']:+.0f} % [{100 * c['success_low']:+.0f}, {100 * c['success_high']:+.0f}] | "
            f"{c['faster']} / {c['slower']} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) >= 2 and argv[0] == "table":
        inputs = [a for a in argv[1:] if a.endswith(".json")]
        text = table(load(*inputs))
        for out in [a for a in argv[1:] if not a.endswith(".json")]:
            with open(out, "w") as fh:
                fh.write(text + "\n")
        print(text)
        return 0
    if len(argv) >= 3 and argv[0] == "eid":
        fisher = [a for a in argv[1:] if "entropy" not in a]
        entropy = [a for a in argv[1:] if "entropy" in a]
        print(eid(load(*fisher), load(*entropy)))
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
