"""Paired comparisons of search methods over common-random-number trials, with 95 % intervals.

Two methods run on the same trials (same targets, same noise), so what is compared is the
per-trial difference. Times to localise count a failure at the budget (a lower bound on what a
failure costs: the search had not finished when it was stopped).

* The **paired median difference of times** gets the distribution-free interval of the median
  from order statistics: [d_(l), d_(n+1-l)] with l the largest rank such that
  P(Binomial(n, 1/2) < l) <= 2.5 %. It holds for any distribution of the differences (ties
  included, where it is conservative); below 6 trials no such l exists and the interval is
  the whole line.
* The **success difference** p_a - p_b of paired successes gets the Agresti–Min interval: the
  Wald interval of a paired difference of proportions computed after adding 1/2 to each cell
  of the 2 x 2 table (a: success, b: success), which keeps its coverage near 95 % also for
  small counts and rates near 0 or 1.
* The **best method** is the one with the smallest median time (failures at the budget), ties
  broken by the success rate; it is compared with every other method, and "separated" from one
  when an interval of the comparison excludes zero in its favour.
"""

from __future__ import annotations

from math import comb, sqrt

import numpy as np

LEVEL = 0.95
Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile
FEW_TRIALS = 30  # fewer trials than this decide little: the summary warns


def capped(times, budget: float) -> np.ndarray:
    """Times to localise with failures (inf) counted at the budget."""
    return np.minimum(np.asarray(times, dtype=float), float(budget))


def median_interval(d) -> tuple[float, float]:
    """The 95 % distribution-free interval of the median of ``d`` (module docstring)."""
    d = np.sort(np.asarray(d, dtype=float))
    n = d.size
    alpha = (1.0 - LEVEL) / 2
    cdf, l = 0.0, 0  # l: ranks 1..l below the interval have total probability <= alpha
    for k in range(n + 1):
        cdf += comb(n, k) / 2.0**n
        if cdf > alpha:
            break
        l = k + 1
    if l == 0:
        return -np.inf, np.inf
    return float(d[l - 1]), float(d[n - l])


def success_interval(a, b) -> tuple[float, float, float]:
    """(difference, low, high): p_a - p_b of paired booleans with its Agresti–Min 95 % interval."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    n = a.size
    cells = [np.sum(a & b), np.sum(a & ~b), np.sum(~a & b), np.sum(~a & ~b)]
    n11, n10, n01, n00 = (c + 0.5 for c in cells)
    m = n + 2.0
    p10, p01 = n10 / m, n01 / m
    diff = p10 - p01
    half = Z95 * sqrt(max(p10 + p01 - diff**2, 0.0) / m)
    raw = (cells[1] - cells[2]) / n if n else float("nan")
    return float(raw), float(max(diff - half, -1.0)), float(min(diff + half, 1.0))


def compare(times_a, success_a, times_b, success_b, budget: float) -> dict:
    """a against b: the paired median of b's time minus a's (positive: a is faster) with its
    interval, the success difference a - b with its interval, and the sign counts."""
    d = capped(times_b, budget) - capped(times_a, budget)
    lo, hi = median_interval(d)
    s, s_lo, s_hi = success_interval(success_a, success_b)
    # an interval's end that does not exist (fewer than 6 trials) is None: the files are strict JSON
    end = lambda v: float(v) if np.isfinite(v) else None
    return {
        "median": float(np.median(d)) if d.size else None,
        "low": end(lo),
        "high": end(hi),
        "faster": int(np.sum(d > 0)),
        "slower": int(np.sum(d < 0)),
        "n": int(d.size),
        "success": s,
        "success_low": s_lo,
        "success_high": s_hi,
    }


def separated(c: dict) -> bool:
    """Whether a comparison's intervals favour a over b: faster with the time interval above zero
    and no worse at success, or more successful with the success interval above zero."""
    return (c["low"] is not None and c["low"] > 0 and c["success_high"] >= 0) or c["success_low"] > 0


def best(times: dict, success: dict, budget: float) -> dict:
    """The best method and its comparison with every other (module docstring)."""

    def rank(m):
        return float(np.median(capped(times[m], budget))), -float(np.mean(success[m]))

    winner = min(times, key=rank)
    against = {m: compare(times[winner], success[winner], times[m], success[m], budget) for m in times if m != winner}
    trials = min(np.asarray(v).size for v in times.values())
    return {
        "method": winner,
        "tied_with": [m for m in times if m != winner and rank(m) == rank(winner)],  # the order is no verdict
        "trials": int(trials),
        "few_trials": bool(trials < FEW_TRIALS),
        "against": against,
        "separated_from": [m for m, c in against.items() if separated(c)],
    }


def _num(v, digits=1, sign=False, missing="inf"):
    if v is None:
        return missing
    return f"{v:+.{digits}f}" if sign else f"{v:.{digits}f}"


def describe(decision: dict) -> str:
    """The decision in words: the best method, each comparison's intervals, and the warning."""
    m, tied = decision["method"], decision.get("tied_with", [])
    if tied:
        lines = [
            f"best: {', '.join([m, *tied])}, tied (the same median time to localise and success rate, "
            "failures at the budget); compared with the others as the first"
        ]
    else:
        lines = [f"best: {m} (smallest median time to localise, failures at the budget)"]
    for other, c in decision["against"].items():
        verdict = "separated" if other in decision["separated_from"] else "not separated"
        lines.append(
            f"  against {other}: {other} - {m} paired median {_num(c['median'])} s "
            f"[95 % {_num(c['low'], missing='-inf')}, {_num(c['high'])}], success {m} - {other} "
            f"{_num(100 * c['success'], 0, True)} % [{_num(100 * c['success_low'], 0, True)}, "
            f"{_num(100 * c['success_high'], 0, True)}] ({verdict})"
        )
    if decision["few_trials"]:
        lines.append(
            f"warning: {decision['trials']} trials (fewer than {FEW_TRIALS}): the intervals are wide "
            "and the ranking can change with more trials; run --trials 100"
        )
    return "\n".join(lines)
