"""``ergodic-sddp plot DIR`` on a sweep folder: the headline figure of the sweep.

Top row: the closed-loop Monte Carlo ergodic cost (21) (across a swept cost.q or cost.qf, which scale
it by construction, the unweighted ergodic metric (14) of the nominal paths); bottom row: the Monte
Carlo cost; both against the
first swept axis (``solver.method`` and ``montecarlo.*`` are not plotted axes), one line per method,
one column per value of the second axis. At each x the rollouts of every point that has this x, this
facet and this method are pooled (over seeds and any further axis): the line is their median and the
band their interquartile range, a diverged rollout counting as +inf. Without rollouts the nominal
ergodic cost and cost are drawn instead (line: mean over the points, band: min to max). Only the files of
DIR are read; nothing is recomputed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import plots
from ..io.store import StoreError, checked_path, read_json, read_npz
from ..io.sweep_records import load_record

NOT_PLOTTED = ("solver.method",)
ROLLOUT_ARRAYS = ("ergodic_cost", "cost")  # what a point's npz holds per rollout (the metric only for the nominal)
# Axes that scale the weighted ergodic cost (21) by construction: across them the top row compares the
# unweighted ergodic metric (14) of the nominal paths instead, the fair comparison.
WEIGHT_AXES = ("cost.q", "cost.qf")
METRIC_LABEL = "nominal ergodic metric (14), unweighted"
NOT_CONVERGED = "not converged (table.csv: converged)"


def _plotted_axes(axes: dict) -> list[str]:
    return [a for a in axes if a not in NOT_PLOTTED and not a.startswith("montecarlo.")]


def _label(value) -> str:
    return (
        json.dumps(value)
        if isinstance(value, (list, dict))
        else f"{value:g}"
        if isinstance(value, float)
        else str(value)
    )


def _gather(out: Path, manifest: dict, x_axis: str, facet: str | None) -> dict:
    """{(facet value label, method): {x label: [records]}} over the finished, non-failed points."""
    groups: dict = {}
    for p in manifest["points"]:
        rec = load_record(out, p["key"])
        if rec is None or rec["row"]["status"] == "error":
            continue
        method = rec["problem"].get("solver", {}).get("method", "sddp")
        f = _label(p["values"][facet]) if facet else ""
        groups.setdefault((f, method), {}).setdefault(_label(p["values"][x_axis]), []).append(rec)
    return groups


def _band(out: Path, records: list, which: str):
    """(line, low, high, from rollouts?, any solve not converged?) of the pooled rollouts, or of
    the nominal values without rollouts."""
    unconverged = any(not rec["row"].get("converged", True) for rec in records)
    pooled = []
    for rec in records:
        path = checked_path(out, f"points/{rec['key']}.npz", "dir")
        if which in ROLLOUT_ARRAYS and rec["row"]["rollouts"] and path.exists():
            try:
                pooled.append(read_npz(path, (f"mc_{which}",))[f"mc_{which}"])
            except StoreError:  # points written before the rename call the ergodic cost mc_metric
                pooled.append(read_npz(path, ("mc_metric",))["mc_metric"])
    if pooled:
        s = plots.box_stats(np.concatenate(pooled))
        return s["med"], s["q1"], s["q3"], True, unconverged
    nominal = np.array([rec["row"][f"nominal_{which}"] for rec in records], dtype=float)
    return nominal.mean(), nominal.min(), nominal.max(), False, unconverged


def sweep_figure(out) -> list[Path]:
    """Draw DIR/sweep.png|pdf from the sweep folder ``out``."""
    import matplotlib.pyplot as plt

    out = Path(out)
    manifest = read_json(checked_path(out, "sweep.json", "dir"))
    if (
        not isinstance(manifest, dict)
        or not isinstance(manifest.get("axes"), dict)
        or not isinstance(manifest.get("points"), list)
    ):
        raise ValueError(f"dir: {out / 'sweep.json'} is not a sweep manifest (it needs axes and points)")
    plotted = _plotted_axes(manifest["axes"])
    if not plotted:
        raise ValueError(f"dir: the sweep in {out} has no axis to plot against (only solver.method / montecarlo.*)")
    x_axis, facet = plotted[0], (plotted[1] if len(plotted) > 1 else None)
    x_values = [_label(v) for v in manifest["axes"][x_axis]]
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in manifest["axes"][x_axis])
    xs = {lab: (float(v) if numeric else i) for i, (lab, v) in enumerate(zip(x_values, manifest["axes"][x_axis]))}
    facets = [_label(v) for v in manifest["axes"][facet]] if facet else [""]
    groups = _gather(out, manifest, x_axis, facet)
    if not groups:
        raise ValueError(f"dir: {out} has no finished point to plot yet")
    fig, axs = plt.subplots(2, len(facets), figsize=(4.2 * len(facets) + 0.8, 6.4), squeeze=False, sharex=True)
    from_rollouts = any_unconverged = False
    top_row = "ergodic_metric" if any(a in WEIGHT_AXES for a in (x_axis, facet)) else "ergodic_cost"
    for col, f in enumerate(facets):
        for row, which in enumerate((top_row, "cost")):
            ax = axs[row, col]
            series = {
                method: [
                    np.array(c) for c in zip(*sorted((xs[lab], *_band(out, recs, which)) for lab, recs in by_x.items()))
                ]
                for (gf, method), by_x in sorted(groups.items())
                if gf == f
            }
            if not series:  # every point of this facet failed or is not done yet
                ax.text(0.5, 0.5, "no finished point", ha="center", va="center", transform=ax.transAxes)
                continue
            finite = np.concatenate([np.concatenate(v[1:4]) for v in series.values()])
            finite = finite[np.isfinite(finite)]
            top = 2.0 * finite.max() if finite.size else 1.0  # where +inf (diverged rollouts) is drawn
            for method, (x, mid, lo, hi, mc, unconverged) in series.items():
                from_rollouts = from_rollouts or bool(mc.any())
                color = plots.COLORS.get(method)
                gone = ~np.isfinite(mid)
                ax.plot(x, np.where(gone, top, mid), "o-", color=color, label=plots.LABELS.get(method, method))
                ax.plot(x[gone], np.full(gone.sum(), top), "^", color=color, markersize=11, markerfacecolor="white")
                bad = unconverged.astype(bool)
                ax.plot(
                    x[bad],
                    np.where(gone, top, mid)[bad],
                    "x",
                    color="black",
                    markersize=9,
                    mew=1.8,
                    label=NOT_CONVERGED if (bad.any() and row == 0 and col == 0) else None,
                )
                any_unconverged = any_unconverged or bool(bad.any())
                ax.fill_between(x, lo, np.where(np.isfinite(hi), hi, top), color=color, alpha=0.25, linewidth=0)
            _log_if_wide(ax)
            if row == 0 and facet:
                ax.set_title(f"{facet} = {f}")
            if row == 1:
                ax.set_xlabel(x_axis)
                if not numeric:
                    ax.set_xticks(range(len(x_values)), x_values, rotation=20, fontsize=8)
            if col == 0 and which == "ergodic_metric":
                ax.set_ylabel(METRIC_LABEL)
            elif col == 0:
                ax.set_ylabel(
                    f"{'Monte Carlo' if from_rollouts else 'nominal'} "
                    f"{plots.ERGODIC_COST_LABEL if which == 'ergodic_cost' else 'cost (22)'}"
                )
    axs[0, 0].legend()
    band = "median, band: quartiles of the pooled rollouts" if from_rollouts else "mean, band: min-max of the points"
    over = f"{x_axis} and {facet}" if facet else x_axis
    marks = "open triangle: median diverged" + ("; x: a solve did not converge" if any_unconverged else "")
    fig.suptitle(f"Sweep over {over} (line: {band}; {marks})", fontsize=11)
    fig.tight_layout()
    return plots.save(fig, out, "sweep")


def _log_if_wide(ax) -> None:
    data = [line.get_ydata() for line in ax.get_lines()]
    values = np.concatenate(data) if data else np.array([])
    values = values[np.isfinite(values) & (values > 0)]
    if values.size and values.max() / values.min() > 30:
        ax.set_yscale("log")
