"""Monte Carlo over target placements and noise: every method on the same trials.

Trial t draws the target positions from the prior (and a decoy position uniformly, when the
scenario has one) with ``numpy.random.default_rng([seed, t])`` and runs every method with the
search seed ``seed * 100003 + t``: the methods of one trial face the same targets, the same robot
noise and the same random draws behind the measurements (common random numbers), so the
per-trial difference of two methods is a paired comparison.

Statistics per method: the success rate and the quartiles of the time to localise, failures
counted as +inf (``montecarlo.summarize``); paired against the reference method (S-DDP by
default): the mean per-trial difference of the time to localise with failures counted at the
budget (a lower bound on what a failure costs): its median, and the numbers of trials where the
reference was strictly faster and strictly slower (a sign test's counts; ties are trials where
both failed or both took the same time).
"""
from __future__ import annotations

import numpy as np

from ..simulation.montecarlo import summarize
from .loop import Searcher, run

SEED_STRIDE = 100003


def trial_world(searcher: Searcher, seed: int, trial: int, decoy: bool):
    """(truth, decoy or None) of one trial."""
    rng = np.random.default_rng([int(seed), int(trial)])
    truth = searcher.draw_truth(rng)
    spot = rng.uniform(size=truth.shape[1]) * np.asarray(searcher.grid.lengths) if decoy else None
    return truth, spot


def monte_carlo(searcher: Searcher, methods, trials: int, seed: int = 0, decoy: bool = False,
                confusion: float = 0.0, decoy_target: int = 0, progress=None, keep=None) -> dict:
    """Run ``methods`` on ``trials`` trials; returns {"times": {method: (trials,)}, "success": ...,
    "results": {method: [SearchResult of the first ``keep`` trials]}}."""
    times = {m: np.full(trials, np.inf) for m in methods}
    success = {m: np.zeros(trials, bool) for m in methods}
    kept = {m: [] for m in methods}
    for t in range(trials):
        truth, spot = trial_world(searcher, seed, t, decoy)
        for m in methods:
            r = run(searcher, m, truth, seed=int(seed) * SEED_STRIDE + t, decoy=spot, confusion=confusion,
                    decoy_target=decoy_target)
            times[m][t] = r.time_to_localise if r.success else np.inf
            success[m][t] = r.success
            if keep is not None and t < keep:
                kept[m].append(r)
            if progress is not None:
                progress(t, m, r)
    return {"times": times, "success": success, "results": kept}


def table(mc: dict, budget_seconds: float, reference: str = "sddp") -> list[dict]:
    """One row per method: success rate, quartiles of the time to localise and the paired difference."""
    rows = []
    ref = mc["times"].get(reference)
    for m, times in mc["times"].items():
        stats = summarize(times)
        row = {"method": m, "trials": int(times.size), "success_rate": float(np.mean(mc["success"][m])),
               "q1": stats["q1"], "median": stats["median"], "q3": stats["q3"]}
        if ref is not None and m != reference:
            d = np.minimum(ref, budget_seconds) - np.minimum(times, budget_seconds)
            row["paired"] = {"median": float(np.median(d)), "reference_faster": int(np.sum(d < 0)),
                             "reference_slower": int(np.sum(d > 0)), "n": int(d.size)}
        rows.append(row)
    return rows


def _fmt(v, digits=1):
    return "inf" if v is None else f"{v:.{digits}f}"


def markdown(rows: list[dict], reference: str = "sddp") -> str:
    """The table as Markdown (times in seconds)."""
    head = (f"| method | success | time to localise: median [q1, q3] (s) | {reference} - method, paired "
            f"median (s) | trials {reference} faster / slower |\n|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        p = r.get("paired")
        pair = "—" if p is None else _fmt(p["median"])
        faster = "—" if p is None else f"{p['reference_faster']} / {p['reference_slower']} of {p['n']}"
        lines.append(f"| {r['method']} | {100 * r['success_rate']:.0f} % | {_fmt(r['median'])} "
                     f"[{_fmt(r['q1'])}, {_fmt(r['q3'])}] | {pair} | {faster} |")
    return "\n".join(lines)
