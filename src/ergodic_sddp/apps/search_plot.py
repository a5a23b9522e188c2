"""Figures of a search folder: belief, EID, path and detections; entropy and error per method; a GIF.

Everything is drawn from the folder's data files (``search.json`` and ``runs/<method>.npz``);
nothing is recomputed and no user code runs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .plots import plt, save, write_gif
from ..io.store import atomic_path

NAMES = {
    "sddp": "ergodic S-DDP",
    "ddp": "ergodic DDP",
    "fixed": "ergodic, prior EID",
    "lawnmower": "lawnmower",
    "greedy": "info-greedy",
}
COLORS = {"sddp": "#DD8452", "ddp": "#4C72B0", "fixed": "#55A868", "lawnmower": "#8172B3", "greedy": "#C44E52"}


def _image(values_flat, shape):
    """A (cells,) array over a grid (first axis x) as an image with rows y."""
    return np.asarray(values_flat).reshape(shape).T


def _belief_image(logb, shape):
    return _image(np.exp(np.asarray(logb)).sum(axis=0), shape)


def _detections(run):
    """(k, 2) sensor positions where any target was detected."""
    z, path, ex = run["measurements"], run["path"], run["explored"]
    hit = z[:, :, 0].max(axis=1) > 0.5
    return path[: z.shape[0]][hit][:, ex]


def _targets(ax, run):
    ax.plot(run["truth"][:, 0], run["truth"][:, 1], "k*", ms=13, mfc="gold", label="targets")
    if run["decoy"].size:
        ax.plot(run["decoy"][0], run["decoy"][1], "kX", ms=10, mfc="w", label="decoy")


def search_figure(info: dict, run: dict, method: str):
    """Three panels: the first EID with the path, the detections along the path, the final belief."""
    L = np.asarray(info["lengths"])
    extent = (0, L[0], 0, L[1])
    ex = run["explored"]
    fig, axes = plt.subplots(1, 3, figsize=(14.5, 4.6))
    axes[0].imshow(_image(run["eids"][0], info["eid_grid"]), origin="lower", extent=extent, cmap="Greens")
    axes[0].plot(run["path"][:, ex[0]], run["path"][:, ex[1]], color=COLORS.get(method, "k"), lw=1.4)
    axes[0].set_title("first EID and the executed path")
    axes[1].plot(run["path"][:, ex[0]], run["path"][:, ex[1]], color="0.6", lw=1)
    det = _detections(run)
    axes[1].plot(det[:, 0], det[:, 1], "o", color=COLORS.get(method, "k"), ms=4, label=f"detections ({len(det)})")
    axes[1].set_title("where the sensor detected something")
    axes[2].imshow(_belief_image(run["beliefs"][-1], info["grid"]), origin="lower", extent=extent, cmap="magma")
    est = run["estimate"][-1]
    axes[2].plot(est[:, 0], est[:, 1], "c+", ms=14, mew=2, label="estimates")
    axes[2].set_title("final belief (all targets)")
    for a in axes:
        _targets(a, run)
        a.set_xlim(0, L[0])
        a.set_ylim(0, L[1])
        a.set_aspect("equal")
        a.set_xlabel("$x_1$")
    axes[0].set_ylabel("$x_2$")
    axes[1].legend(loc="upper right", fontsize=8)
    axes[2].legend(loc="upper right", fontsize=8)
    t = "never" if run["time_to_localise"] is None else f"{run['time_to_localise']:.1f} s"
    fig.suptitle(f"{NAMES.get(method, method)}: localised {t}")
    return fig


# Each method its own line style and marker as well as its colour, so that a line drawn exactly over
# another (S-DDP and DDP plan alike under additive noise) still shows beneath it.
STYLES = {
    "sddp": ("-", "o"),
    "ddp": ("--", "s"),
    "fixed": ("-.", "^"),
    "lawnmower": (":", "v"),
    "greedy": ((0, (3, 1, 1, 1)), "D"),
}


def curves_figure(info: dict, runs: dict):
    """Total entropy and the largest estimation error over time, one line per method; a method
    whose curves equal an earlier method's is drawn thinner on top and its legend entry says so."""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    dt = info["dt"]
    curves = {m: (run["entropy"].sum(axis=1), run["error"].max(axis=1)) for m, run in runs.items()}
    same = coinciding(curves)
    for i, (m, (entropy, error)) in enumerate(curves.items()):
        t = np.arange(entropy.shape[0]) * dt
        style, marker = STYLES.get(m, ("-", "o"))
        label = NAMES.get(m, m) + (f" (same as {NAMES.get(same[m], same[m])})" if m in same else "")
        kw = dict(
            color=COLORS.get(m),
            ls=style,
            marker=marker,
            markevery=(i * 3 % 17, 17),
            ms=5,
            lw=1.3 if m in same else 2.2,
            zorder=3 if m in same else 2,
            label=label,
        )
        a1.plot(t, entropy, **kw)
        a2.plot(t, error, **kw)
    a1.set_ylabel("belief entropy, all targets (nats)")
    a2.set_ylabel("largest estimation error (domain units)")
    a2.axhline(info["success_radius"], color="0.5", ls=":", lw=1)
    for a in (a1, a2):
        a.set_xlabel("time (s)")
    a1.legend(fontsize=9)
    fig.suptitle("one search per method on the same targets and noise")
    return fig


def coinciding(curves: dict) -> dict:
    """``{method: earlier method}`` for each method whose curves equal an earlier one's exactly."""
    same = {}
    for i, (m, mine) in enumerate(curves.items()):
        for earlier, theirs in list(curves.items())[:i]:
            if earlier not in same and all(np.array_equal(a, b) for a, b in zip(mine, theirs)):
                same[m] = earlier
                break
    return same


def draw(out: Path, info: dict, runs: dict) -> list[Path]:
    written = []
    for m, run in runs.items():
        written += save(search_figure(info, run, m), out, f"search_{m}")
    written += save(curves_figure(info, runs), out, "curves")
    return written


def animation(info: dict, run: dict, method: str, path: Path, frames: int = 60, fps: int = 10) -> Path:
    """GIF: the belief sharpening as the robot moves, with its detections and the current EID."""

    L = np.asarray(info["lengths"])
    extent = (0, L[0], 0, L[1])
    ex = run["explored"]
    xy = run["path"][:, ex]
    hits = run["measurements"][:, :, 0].max(axis=1) > 0.5
    replans = np.asarray(run["replan_steps"])
    steps = np.unique(np.linspace(1, run["measurements"].shape[0], frames).astype(int))
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10.4, 4.6))
    im_eid = a1.imshow(_image(run["eids"][0], info["eid_grid"]), origin="lower", extent=extent, cmap="Greens")
    im_bel = a2.imshow(_belief_image(run["beliefs"][0], info["grid"]), origin="lower", extent=extent, cmap="magma")
    lines = [a.plot([], [], color="w" if a is a2 else COLORS.get(method, "k"), lw=1.2)[0] for a in (a1, a2)]
    dots = [a.plot([], [], "o", color="c", ms=3)[0] for a in (a1, a2)]
    for a, title in ((a1, "EID of the current plan"), (a2, "belief")):
        _targets(a, run)
        a.set_title(title)
        a.set_xlim(0, L[0])
        a.set_ylim(0, L[1])

    def update(i):
        k = steps[i]
        r = int(np.searchsorted(replans, k, side="right")) - 1
        im_eid.set_data(_image(run["eids"][max(r, 0)], info["eid_grid"]))
        im_eid.autoscale()
        # beliefs are stored at each re-plan and at the end: the latest one at step k
        last = k >= steps[-1]
        im_bel.set_data(_belief_image(run["beliefs"][-1 if last else max(r, 0)], info["grid"]))
        im_bel.autoscale()
        det = xy[:k][hits[:k]]
        for line, dot in zip(lines, dots):
            line.set_data(xy[: k + 1, 0], xy[: k + 1, 1])
            dot.set_data(det[:, 0], det[:, 1])
        fig.suptitle(f"{NAMES.get(method, method)}   t = {k * info['dt']:.1f} s")
        return (im_eid, im_bel, *lines, *dots)

    with atomic_path(path) as tmp:
        write_gif(fig, update, len(steps), tmp, fps)
    plt.close(fig)
    return Path(path)
