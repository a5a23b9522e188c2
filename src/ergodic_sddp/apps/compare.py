"""DDP against S-DDP on the same rollouts, and our numbers against the paper's.

Statistics over finite rollouts only (``simulate.summarize``) condition on survival: an
algorithm whose bad rollouts diverge looks better than one whose bad rollouts merely end
badly. The statistics here use every rollout:

* **capped**: a diverged rollout counts as the *cap*, the worst finite value of the same
  quantity over both algorithms' rollouts at the same sigma (a lower bound on what a
  divergence costs, so the capped means are optimistic for the algorithm that diverges
  more); the median counts diverged rollouts as +inf and needs no cap;
* **paired**: both algorithms are simulated on the same noise (common random numbers), so
  rollout r of S-DDP and rollout r of DDP differ only by the policy; the mean of the
  per-rollout difference S-DDP - DDP (capped values) with a 95 % interval (normal
  approximation, mean +- 1.96 std / sqrt(n)) says whether S-DDP is better on the same noise.
"""

from __future__ import annotations

import numpy as np

from ..simulation.montecarlo import summarize

Z95 = 1.959963984540054  # two-sided 95 % quantile of the standard normal
ALGORITHMS = ("ddp", "sddp")
QUANTITIES = ("ergodic_cost", "cost")
QUANTITY_NAMES = {"ergodic_cost": "ergodic cost (21)", "cost": "closed-loop cost (22)"}

# Values read off the paper's figures (no number is printed in its text), at sigma_s = 0,
# where every rollout is the nominal: the boxes of Fig. 2 (the paper's "ergodic metric" axis shows
# the weighted term of eq. 21, our ergodic cost) and Fig. 4
# (closed-loop cost, eq. 22) sit at about these values for both algorithms.
PAPER_READINGS = (
    {"quantity": "ergodic_cost", "sigma": 0.0, "paper": 0.22, "source": "Fig. 2, read from the plot"},
    {"quantity": "cost", "sigma": 0.0, "paper": 0.40, "source": "Fig. 4, read from the plot"},
)
PAPER_TOLERANCE = 0.10  # "reproduces the paper's number": within 10 % of the value read from the figure


def _json(v):
    return float(v) if v is not None and np.isfinite(v) else None


def worst_finite(*arrays) -> float | None:
    """The largest finite value in any of ``arrays`` (None if there is none)."""
    finite = np.concatenate([np.asarray(a, np.float64)[np.isfinite(a)] for a in arrays])
    return float(finite.max()) if finite.size else None


def capped(values, cap) -> np.ndarray:
    """``values`` with every non-finite entry (a diverged rollout) replaced by ``cap``."""
    v = np.asarray(values, np.float64)
    return np.where(np.isfinite(v), v, cap)


def capped_stats(values, cap) -> dict:
    """Mean and std over all rollouts, diverged ones counted at ``cap``; the median counting
    them as +inf; the finite-only mean beside them for reference."""
    plain = summarize(values)
    out = {
        "mean_finite": plain["mean"],
        "std_finite": plain["std"],
        "median": plain["median"],
        "diverged": plain["diverged"],
        "mean_capped": None,
        "std_capped": None,
    }
    if cap is not None:
        v = capped(values, cap)
        out.update(mean_capped=_json(v.mean()), std_capped=_json(v.std(ddof=1)))
    return out


def paired_difference(a, b, cap) -> dict:
    """Per-rollout a - b on common random numbers (capped values): mean and 95 % interval."""
    if cap is None:
        return {"mean": None, "ci95": [None, None], "n": int(np.size(a)), "a_better": None}
    d = capped(a, cap) - capped(b, cap)
    half = Z95 * d.std(ddof=1) / np.sqrt(d.size)
    return {
        "mean": _json(d.mean()),
        "ci95": [_json(d.mean() - half), _json(d.mean() + half)],
        "n": int(d.size),
        "a_better": float(np.mean(d < 0)),
    }


def compare_sigma(sigma: float, values: dict) -> dict:
    """``values[(algorithm, quantity)]`` -> per-rollout arrays on common random numbers."""
    out = {"sigma": sigma, "cap": {}, "paired": {}, **{alg: {} for alg in ALGORITHMS}}
    for q in QUANTITIES:
        cap = worst_finite(values[("ddp", q)], values[("sddp", q)])
        out["cap"][q] = cap
        for alg in ALGORITHMS:
            out[alg][q] = capped_stats(values[(alg, q)], cap)
        out["paired"][q] = paired_difference(values[("sddp", q)], values[("ddp", q)], cap)
    return out


def paper_comparison(cells: list[dict]) -> list[dict]:
    """Our mean at each reading's sigma beside the value read from the paper (empty if that
    sigma was not run)."""
    by = {(c["sigma"], c["algorithm"]): c for c in cells}
    rows = []
    for reading in PAPER_READINGS:
        s, q = reading["sigma"], reading["quantity"]
        if (s, "ddp") not in by:
            continue
        ours = {alg: by[(s, alg)][q]["mean"] for alg in ALGORITHMS}
        rel = {alg: None if v is None else (v - reading["paper"]) / reading["paper"] for alg, v in ours.items()}
        rows.append(
            {
                **reading,
                "ours": ours,
                "relative_difference": rel,
                "within_tolerance": all(r is not None and abs(r) <= PAPER_TOLERANCE for r in rel.values()),
            }
        )
    return rows


def _g(v, digits=3):
    return "n/a" if v is None else f"{v:.{digits}g}"


def paper_table(rows: list[dict]) -> str:
    lines = [
        "| quantity (sigma_s) | paper | ours DDP | ours S-DDP | relative difference (DDP / S-DDP) | source |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        rel = " / ".join(
            "n/a" if r["relative_difference"][a] is None else f"{100 * r['relative_difference'][a]:+.1f} %"
            for a in ALGORITHMS
        )
        lines.append(
            f"| {QUANTITY_NAMES.get(r['quantity'], r['quantity'])} ({r['sigma']:g}) | ≈ {r['paper']:g} | {_g(r['ours']['ddp'])} | "
            f"{_g(r['ours']['sddp'])} | {rel} | {r['source']} |"
        )
    return "\n".join(lines)


def paired_table(comparisons: list[dict]) -> str:
    """Per sigma: the capped means and the paired difference S-DDP - DDP, ergodic cost and cost."""
    lines = [
        "| sigma_s | quantity | DDP mean (capped) | S-DDP mean (capped) | DDP / S-DDP median | diverged DDP / S-DDP "
        "| cap | S-DDP - DDP mean [95 % interval] | S-DDP better in |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in comparisons:
        for q in QUANTITIES:
            d, s, p = c["ddp"][q], c["sddp"][q], c["paired"][q]
            lo, hi = p["ci95"]
            better = "n/a" if p["a_better"] is None else f"{100 * p['a_better']:.0f} %"
            lines.append(
                f"| {c['sigma']:g} | {QUANTITY_NAMES[q]} | {_g(d['mean_capped'])} | {_g(s['mean_capped'])} | "
                f"{_g(d['median'])} / {_g(s['median'])} | {d['diverged']} / {s['diverged']} | "
                f"{_g(c['cap'][q])} | {_g(p['mean'])} [{_g(lo)}, {_g(hi)}] | {better} |"
            )
    return "\n".join(lines)
