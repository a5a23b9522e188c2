"""Figures. Every function reads finished results (arrays or files) and recomputes nothing."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from ..simulation.montecarlo import quantile  # noqa: E402
from ..io.store import atomic_path, atomic_write  # noqa: E402

COLORS = {"ddp": "#4C72B0", "sddp": "#DD8452"}
LABELS = {"ddp": "DDP", "sddp": "S-DDP"}
GIF_DPI = 90  # an animation's resolution: a frame is drawn and quantised for each of its pixels
ERGODIC_COST_LABEL = "ergodic cost (21)"  # the weighted term; "ergodic metric" is eq. (14) only
# Why the axis is not the paper's: its Figs. 2-3 plot the weighted term and call it "ergodic metric".
ERGODIC_COST_NOTE = (
    "ergodic cost (21): the q-weighted ergodic term of the cost, which the paper's axis calls "
    "\"ergodic metric\"; the metric itself is eq. (14)"
)
plt.rcParams.update(
    {
        "font.size": 11,
        "axes.titlesize": 12,
        "axes.labelsize": 11,
        "legend.fontsize": 10,
        "figure.dpi": 110,
        "savefig.dpi": 150,
    }
)


def save(fig, out: Path, name: str) -> list[Path]:
    """Write ``out/name.png`` and ``.pdf`` atomically (a link at either name is replaced, not followed).

    Both are cropped to the figure's tight box, measured once at the saving resolution:
    ``bbox_inches="tight"`` draws the whole figure an extra time per file to measure it (4 draws
    for the pair, 3 here; drawing is most of a small solve's figures)."""
    paths = []
    dpi = plt.rcParams["savefig.dpi"]
    fig.set_dpi(dpi)
    fig.canvas.draw()
    box = fig.get_tightbbox(fig.canvas.get_renderer()).padded(plt.rcParams["savefig.pad_inches"])
    for ext in ("png", "pdf"):
        path = Path(out) / f"{name}.{ext}"
        atomic_write(path, lambda fh, ext=ext: fig.savefig(fh, format=ext, dpi=dpi, bbox_inches=box))
        paths.append(path)
    plt.close(fig)
    return paths


def colorbar(fig, ax, mappable, label: str):
    """A colorbar beside ``ax``, exactly as tall as the drawn axes (also for an equal-aspect image
    of a non-square domain, where ``fig.colorbar(ax=...)`` is as tall as the unshrunk slot)."""
    from mpl_toolkits.axes_grid1 import make_axes_locatable

    cax = make_axes_locatable(ax).append_axes("right", size="4%", pad=0.08)
    return fig.colorbar(mappable, cax=cax, label=label)


def density_grid(density_pdf, lengths, n: int = 200) -> np.ndarray:
    """The density on an n x n grid of cell centres over [0, L1] x [0, L2] (rows: y)."""
    gx, gy = np.linspace(0, lengths[0], n), np.linspace(0, lengths[1], n)
    X, Y = np.meshgrid(gx, gy, indexing="xy")
    return np.asarray(density_pdf(np.stack([X, Y], -1)))


def _grid(density, lengths, n):
    """``density`` is a pdf (called on a grid) or a grid of values already computed."""
    return density_grid(density, lengths, n) if callable(density) else np.asarray(density)


def box_stats(values: np.ndarray) -> dict:
    """Box-plot statistics counting non-finite values (diverged rollouts) as +inf.

    Whiskers: the most extreme data within 1.5 IQR of the box (Tukey); outliers are not
    drawn. The mean (over the finite values) is kept for the circle marker."""
    v = np.asarray(values, dtype=np.float64)
    ranked = np.sort(np.where(np.isfinite(v), v, np.inf))
    q1, med, q3 = (quantile(ranked, q) for q in (0.25, 0.5, 0.75))
    finite = ranked[np.isfinite(ranked)]
    with np.errstate(invalid="ignore"):  # inf - inf when both quartiles are infinite
        iqr = q3 - q1
    lo_pool = finite[finite >= q1 - 1.5 * iqr] if np.isfinite(iqr) else finite  # > 75 % diverged: no IQR
    lo = lo_pool.min() if lo_pool.size else np.nan
    hi_pool = finite[finite <= q3 + 1.5 * iqr] if np.isfinite(iqr) else finite
    hi = hi_pool.max() if hi_pool.size else np.nan
    return {
        "med": med,
        "q1": q1,
        "q3": q3,
        "whislo": lo,
        "whishi": hi,
        "mean": finite.mean() if finite.size else np.nan,
        "diverged": int(v.size - finite.size),
    }


def box_figure(
    data: dict,
    sigmas: list,
    ylabel: str,
    title: str,
    log: bool | None = None,
    labels=("DDP", "S-DDP"),
    note: str | None = None,
):
    """``data[(sigma, algorithm)]`` -> per-rollout values. DDP beside S-DDP at each sigma. A linear
    axis starts at 0 when no drawn value is negative (a cost cannot be); ``note``: a line under the
    axes saying what the quantity is."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    stats, positions, colors = [], [], []
    for i, s in enumerate(sigmas):
        for j, alg in enumerate(("ddp", "sddp")):
            st = box_stats(data[(s, alg)])
            stats.append(st)
            positions.append(i + (j - 0.5) * 0.36)
            colors.append(COLORS[alg])
    finite_tops = [x for st in stats for x in (st["whishi"], st["q3"]) if np.isfinite(x)]
    finite_bottoms = [x for st in stats for x in (st["whislo"], st["q1"]) if np.isfinite(x) and x > 0]
    top = max(finite_tops) if finite_tops else 1.0
    if log is None:
        log = bool(finite_bottoms) and top / min(finite_bottoms) > 30
    cap = top * (3.0 if log else 1.15)
    drawn = []
    for st in stats:  # an infinite quartile is drawn up to the top of the axes
        drawn.append(
            {
                k: (min(st[k], cap) if k in ("med", "q1", "q3", "whislo", "whishi") else st[k])
                for k in ("med", "q1", "q3", "whislo", "whishi", "mean")
            }
        )
    parts = ax.bxp(
        drawn,
        positions=positions,
        widths=0.3,
        showfliers=False,
        showmeans=True,
        patch_artist=True,
        meanprops={"marker": "o", "markerfacecolor": "white", "markeredgecolor": "black", "markersize": 5},
        medianprops={"color": "black"},
    )
    for patch, c in zip(parts["boxes"], colors):
        patch.set_facecolor(c)
        patch.set_alpha(0.85)
    for st, x in zip(stats, positions):
        if np.isfinite(st["mean"]) and st["mean"] > cap:  # a mean beyond the axes is written, not hidden
            ax.annotate(
                f"mean\n{st['mean']:.3g} ↑",
                (x, cap),
                xytext=(0, -3 if not st["diverged"] else -24),
                textcoords="offset points",
                ha="center",
                va="top",
                fontsize=7,
                color="0.2",
            )
        if st["diverged"]:
            ax.annotate(
                f"{st['diverged']}\ndiv.",
                (x, cap),
                xytext=(0, -3),
                textcoords="offset points",
                ha="center",
                va="top",
                fontsize=7,
                color="0.2",
                bbox={"fc": "white", "ec": "none", "alpha": 0.8, "pad": 0.5},
            )
    if labels == ("DDP", "S-DDP"):
        ax.set_xticks(range(len(sigmas)), [f"{s:g}" for s in sigmas])
        ax.set_xlabel(r"noise intensity $\sigma_s$")
    else:
        ax.set_xticks([])
    ax.set_ylabel(ylabel)
    if log:
        ax.set_yscale("log")
    nonnegative = all(st["whislo"] >= 0 for st in stats if np.isfinite(st["whislo"]))
    ax.set_ylim(bottom=0.0 if nonnegative and not log else None, top=cap)
    ax.set_title(title)
    if note:
        fig.text(0.01, 0.01, note, ha="left", va="bottom", fontsize=7, color="0.3", wrap=True)
    if any(st["diverged"] for st in stats):
        ax.text(
            1.0,
            -0.16,
            "n div.: rollouts that diverged (counted as +inf in the quartiles)",
            transform=ax.transAxes,
            ha="right",
            va="top",
            fontsize=8,
            color="0.3",
        )
    handles = [plt.Rectangle((0, 0), 1, 1, color=COLORS[a]) for a in ("ddp", "sddp")]
    handles.append(plt.Line2D([], [], marker="o", ls="", markerfacecolor="white", markeredgecolor="black"))
    ax.legend(handles, [*labels, "mean"], loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    ax.grid(axis="y", alpha=0.3)
    return fig


def path_figure(
    density_pdf, lengths, paths: dict, mean=None, std=None, title="S-DDP trajectories", axis_labels=("X (m)", "Y (m)")
):
    """Paths ``{label: (N, 2) array}`` over the density (a pdf or a grid of its values), with gray
    discs at 1 and 2 std; ``axis_labels``: the names of the two drawn coordinates."""
    fig, ax = plt.subplots(figsize=_map_size(lengths, 5.6))
    pdf = _grid(density_pdf, lengths, 200)
    im = ax.imshow(pdf, origin="lower", extent=(0, lengths[0], 0, lengths[1]), cmap="Greens", alpha=0.8)
    colorbar(fig, ax, im, r"target density $\phi$")
    if mean is not None and std is not None:
        for r, a in ((2, 0.25), (1, 0.45)):
            ax.add_patch(Circle(mean, r * std, color="0.5", alpha=a, lw=0))
    styles = ["-", "--", ":", "-."]
    # paths that nearly coincide (the study's S-DDP paths at three noise levels) stay apart: each drawn
    # thinner than the one under it, so a path on top of another leaves the wider one's edges visible
    widths = np.linspace(3.4, 1.3, len(paths)) if len(paths) > 1 else [1.6]
    for i, (label, xy) in enumerate(paths.items()):
        ax.plot(xy[:, 0], xy[:, 1], styles[i % 4], lw=widths[i], alpha=0.9, label=label)
        ax.plot(xy[0, 0], xy[0, 1], "k^", ms=6)
    ax.set_xlim(0, lengths[0])
    ax.set_ylim(0, lengths[1])
    ax.set_xlabel(axis_labels[0])
    ax.set_ylabel(axis_labels[1])
    ax.set_aspect("equal")
    ax.legend(loc="lower left", fontsize=9, framealpha=0.8)
    ax.set_title(title, fontsize=11)
    return fig


def _map_size(lengths, width: float) -> tuple:
    """A figure size for one map of the domain's aspect (the colorbar and labels fit beside it)."""
    aspect = float(lengths[1]) / float(lengths[0])
    return width, max(3.2, min(2.2 + (width - 1.6) * aspect, 9.0))


def velocity_figure(t, speeds: dict):
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    styles = ["-", "--", ":", "-."]
    for i, (label, v) in enumerate(speeds.items()):
        ax.plot(t, v, styles[i % 4], lw=1.6, label=label)
    ax.axhline(0, color="0.6", lw=0.8)
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("speed V(t) (m/s)")
    ax.set_title("S-DDP velocity profiles")
    ax.legend(frameon=False)
    ax.grid(alpha=0.3)
    return fig


def paper_figure(rows: list[dict]):
    """The values read from the paper beside ours (``summary["paper_comparison"]``)."""
    fig, axes = plt.subplots(1, len(rows), figsize=(3.2 * len(rows) + 0.6, 3.6), squeeze=False)
    for ax, r in zip(axes[0], rows):
        names = ["paper", LABELS["ddp"], LABELS["sddp"]]
        values = [r["paper"], r["ours"]["ddp"], r["ours"]["sddp"]]
        colors = ["0.55", COLORS["ddp"], COLORS["sddp"]]
        bars = ax.bar(names, [np.nan if v is None else v for v in values], color=colors, alpha=0.9)
        for bar, key in zip(bars[1:], ("ddp", "sddp")):
            rel = r["relative_difference"][key]
            if rel is not None:
                ax.annotate(
                    f"{100 * rel:+.1f} %",
                    (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                    xytext=(0, 2),
                    textcoords="offset points",
                    ha="center",
                    va="bottom",
                    fontsize=9,
                )
        ax.axhspan(r["paper"] * 0.9, r["paper"] * 1.1, color="0.85", zorder=0, lw=0)
        label = "closed-loop cost (22)" if r["quantity"] == "cost" else ERGODIC_COST_LABEL  # "metric": older files
        ax.set_title(rf"{label}, $\sigma_s$ = {r['sigma']:g}", fontsize=10)
        ax.set_ylim(0, max(v for v in values if v is not None) * 1.25)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle("The paper (read from Figs. 2 and 4) beside ours; band: paper ± 10 %", fontsize=10)
    fig.tight_layout()
    return fig


def _three(sigmas):
    sigmas = sorted(sigmas)
    if len(sigmas) <= 3:
        return sigmas
    return [sigmas[0], sigmas[len(sigmas) // 2], sigmas[-1]]


def study_figures(
    out: Path,
    ergodic_cost: dict,
    cost: dict,
    nominal_x: dict,
    t,
    density_pdf,
    lengths,
    mean,
    std,
    paper_comparison=None,
) -> list[Path]:
    """Draw Figs. 2-6 into ``out`` from the study's numbers: per-rollout ``ergodic_cost`` (eq. 21) and ``cost``
    keyed by (sigma, algorithm), the S-DDP nominal states ``nominal_x[sigma]`` at times ``t``,
    and the target density (pdf, side lengths, mean and std of the Gaussian); ``paper_comparison``
    (``summary["paper_comparison"]``) adds the paper-vs-ours figure."""
    sigmas = sorted({s for s, _ in ergodic_cost})
    written = []
    low = [s for s in sigmas if s <= 0.3 + 1e-12]
    high = [s for s in sigmas if s > 0.3 + 1e-12]
    if low:
        written += save(
            box_figure(
                ergodic_cost, low, ERGODIC_COST_LABEL, r"Ergodic cost, $\sigma_s \leq 0.3$", note=ERGODIC_COST_NOTE
            ),
            out,
            "fig2_metric_low",
        )
    if high:
        written += save(
            box_figure(
                ergodic_cost, high, ERGODIC_COST_LABEL, r"Ergodic cost, $\sigma_s \geq 0.4$", note=ERGODIC_COST_NOTE
            ),
            out,
            "fig3_metric_high",
        )
    written += save(
        box_figure(cost, sigmas, "closed-loop cost (22)", "Closed-loop cost with the input of eq. (9)"),
        out,
        "fig4_cost",
    )
    chosen = _three(sigmas)
    paths = {rf"$\sigma_s$ = {s:g}": nominal_x[s][:, :2] for s in chosen}
    written += save(
        path_figure(
            density_pdf, lengths, paths, mean=mean, std=std, title="S-DDP trajectories (discs: 1 and 2 std of $\\phi$)"
        ),
        out,
        "fig5_trajectories",
    )
    written += save(
        velocity_figure(t, {rf"$\sigma_s$ = {s:g}": nominal_x[s][:, 2] for s in chosen}), out, "fig6_velocity"
    )
    if paper_comparison:
        written += save(paper_figure(paper_comparison), out, "fig_paper_vs_ours")
    return written


def history_figure(t, x, u, state_names=None, control_names=None):
    """State and control histories of a nominal; ``state_names``/``control_names``: legend labels
    (default x_0.., u_1.. as indexed in the problem file)."""
    n, p = x.shape[1], u.shape[1]
    state_names = state_names or [f"$x_{i}$" for i in range(n)]
    control_names = control_names or [f"$u_{i + 1}$" for i in range(p)]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(6.4, 5.2), sharex=True)
    for i in range(n):
        a1.plot(t, x[:, i], lw=1.4, label=state_names[i])
    for i in range(p):
        a2.step(t[:-1], u[:, i], where="post", lw=1.4, label=control_names[i])
    a1.set_ylabel("state (model units)")
    a2.set_ylabel("input (model units)")
    a2.set_xlabel("time t (s)")
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    a1.set_title("Nominal state and control histories")
    return fig


def rollouts_figure(
    density_pdf, lengths, nominal_xy, paths_xy, ergodic_cost, axis_labels=("$x_0$", "$x_1$"), title_note=""
):
    """Sampled closed-loop paths over the density, and the distribution of their ergodic cost (21)."""
    w, h = _map_size(lengths, 5.6)
    fig, (a1, a2) = plt.subplots(
        1, 2, figsize=(w + 5.0, max(h, 4.0)), gridspec_kw={"width_ratios": [1.25, 1], "wspace": 0.55}
    )
    im = a1.imshow(
        _grid(density_pdf, lengths, 160),
        origin="lower",
        extent=(0, lengths[0], 0, lengths[1]),
        cmap="Greens",
        alpha=0.8,
    )
    colorbar(fig, a1, im, r"target density $\phi$")
    for p in paths_xy:
        a1.plot(p[:, 0], p[:, 1], color="0.3", lw=0.5, alpha=0.35)
    a1.plot(nominal_xy[:, 0], nominal_xy[:, 1], color=COLORS["sddp"], lw=1.8, label="nominal")
    a1.set_xlim(0, lengths[0])
    a1.set_ylim(0, lengths[1])
    a1.set_aspect("equal")
    a1.set_xlabel(axis_labels[0])
    a1.set_ylabel(axis_labels[1])
    a1.legend(loc="lower left", framealpha=0.8)
    a1.set_title(f"{len(paths_xy)} sampled closed-loop paths{title_note}", fontsize=11)
    finite = ergodic_cost[np.isfinite(ergodic_cost)]
    a2.hist(finite, bins=40, color=COLORS["ddp"], alpha=0.85)
    a2.yaxis.set_major_locator(MaxNLocator(integer=True))  # counts of rollouts: whole numbers only
    a2.set_xlabel(ERGODIC_COST_LABEL)
    a2.set_ylabel("rollouts")
    a2.set_title(f"over {ergodic_cost.size} rollouts ({ergodic_cost.size - finite.size} diverged)")
    return fig


def coverage_figure(basis, explored, phi, x, t, frames=60, axis_labels=("$x_0$", "$x_1$")):
    """The animation's figure and its ``update(i)`` for frame i < ``frames``: the path drawing itself
    over phi, beside sum_k c_k(t) G_k, c_k(t) = (1/t) int G_k(chi).

    ``basis``: the 2-D FourierBasis; ``explored``: per agent, the state indices of its
    explored coordinates; ``phi``: the density on a grid over the domain (rows: y)."""
    lengths = np.asarray(basis.lengths)
    chis = [x[:, list(g)] for g in explored]
    G = np.mean([np.asarray(basis.evaluate(c[:-1])) for c in chis], axis=0)  # (N, M), averaged over agents
    running = np.cumsum(G, axis=0) / np.arange(1, G.shape[0] + 1)[:, None]
    gx, gy = np.linspace(0, lengths[0], 90), np.linspace(0, lengths[1], 90)
    grid = np.stack(np.meshgrid(gx, gy, indexing="xy"), -1)
    Ggrid = np.asarray(basis.evaluate(grid))  # (90, 90, M)
    squared_norms = np.asarray(basis.squared_norms)
    phi = np.asarray(phi)
    w = 5.4
    # as tall as the maps (their width less the colorbar and labels, times the domain's aspect) plus the
    # titles: a 2:1 map in a figure sized for a square one was mostly white space
    h = float(np.clip(1.5 + (w - 1.6) * float(lengths[1]) / float(lengths[0]), 2.6, 9.0))
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(2 * w, h), gridspec_kw={"wspace": 0.45})
    fig.subplots_adjust(left=0.06, right=0.9, bottom=0.13, top=0.85)
    extent = (0, lengths[0], 0, lengths[1])
    im1 = a1.imshow(phi, origin="lower", extent=extent, cmap="Greens", vmin=0, vmax=phi.max())
    colorbar(fig, a1, im1, r"target density $\phi$")
    lines = [a1.plot([], [], lw=1.6)[0] for _ in chis]
    dots = [a1.plot([], [], "ko", ms=4)[0] for _ in chis]
    a1.set_title(r"path over the target density $\phi$", fontsize=11)
    img = a2.imshow(np.zeros(grid.shape[:2]), origin="lower", extent=extent, cmap="Greens", vmin=0, vmax=phi.max())
    colorbar(fig, a2, img, r"$\sum_k c_k(t)\, G_k$")
    a2.set_title("time average of the path", fontsize=11)
    for a in (a1, a2):
        a.set_xlabel(axis_labels[0])
        a.set_ylabel(axis_labels[1])
    steps = np.linspace(1, G.shape[0], frames).astype(int)

    def update(i):
        k = steps[i]
        for line, dot, c in zip(lines, dots, chis):
            line.set_data(c[:k, 0], c[:k, 1])
            dot.set_data([c[k - 1, 0]], [c[k - 1, 1]])
        # the reconstruction divides by int G_k^2 (one for an orthonormal basis, not for "area")
        img.set_data(np.clip(Ggrid @ (running[k - 1] / squared_norms), 0, None))
        fig.suptitle(f"t = {t[k]:.2f} s")
        return (*lines, *dots, img)

    return fig, update


def coverage_animation(basis, explored, phi, x, t, path, frames=60, fps=12, axis_labels=("$x_0$", "$x_1$")):
    """GIF of :func:`coverage_figure`, ``frames`` frames at ``fps``, written atomically to ``path``."""
    fig, update = coverage_figure(basis, explored, phi, x, t, frames, axis_labels)
    with atomic_path(path) as tmp:  # the writer wants a file name: a temporary one, then renamed
        write_gif(fig, update, frames, tmp, fps)
    plt.close(fig)
    return Path(path)


def write_gif(fig, update, frames: int, path, fps: int) -> None:
    """``frames`` frames of ``fig`` (``update(i)`` before frame i) as a GIF at ``path``, each frame
    drawn once (FuncAnimation.save draws every frame twice: a redraw, then the grab)."""
    from matplotlib.animation import PillowWriter

    writer = PillowWriter(fps=fps)
    with writer.saving(fig, path, dpi=GIF_DPI):
        for i in range(frames):
            update(i)
            writer.grab_frame()


def coverage_shares_figure(density, lengths, report: dict, axis_labels=("$x_0$", "$x_1$")):
    """How the time was shared against the information (``apps.coverage``'s report of a 2-D map):
    the map with each coarse cell's information and time shares, and every cell's time share
    against its information share (the diagonal: time shared as the information; the band: within
    a factor 1.5)."""
    info, time = np.asarray(report["information"], float), np.asarray(report["time"], float)
    cells = info.shape
    w, h = _map_size(lengths, 5.6)
    fig, (a1, a2) = plt.subplots(
        1, 2, figsize=(w + 4.0, max(h, 3.6)), gridspec_kw={"width_ratios": [1.4, 1], "wspace": 0.35}
    )
    a1.imshow(
        _grid(density, lengths, 160), origin="lower", extent=(0, lengths[0], 0, lengths[1]), cmap="Greens", alpha=0.6
    )
    size = np.asarray(lengths[:2], float) / np.asarray(cells)
    for i in range(cells[0] + 1):
        a1.axvline(i * size[0], color="0.6", lw=0.5)
    for j in range(cells[1] + 1):
        a1.axhline(j * size[1], color="0.6", lw=0.5)
    rich = info >= 0.02  # label the cells that hold information (the others read 0 / 0)
    for i, j in zip(*np.nonzero(rich | (time >= 0.02))):
        a1.text(
            (i + 0.5) * size[0],
            (j + 0.5) * size[1],
            f"{100 * info[i, j]:.0f}\n{100 * time[i, j]:.0f}",
            ha="center",
            va="center",
            fontsize=7,
            color="black" if rich[i, j] else "0.45",
        )
    a1.set_xlim(0, lengths[0])
    a1.set_ylim(0, lengths[1])
    a1.set_aspect("equal")
    a1.set_xlabel(axis_labels[0])
    a1.set_ylabel(axis_labels[1])
    a1.set_title("per cell: % of the information (top), % of the time (below)", fontsize=10)
    top = max(float(info.max()), float(time.max())) * 1.1
    line = np.linspace(0.0, top, 50)
    a2.fill_between(line, line / 1.5, np.minimum(line * 1.5, top), color="0.9", label="within a factor 1.5")
    a2.plot(line, line, color="0.4", lw=1.0, label="time = information")
    a2.scatter(info.ravel(), time.ravel(), s=18, color=COLORS["sddp"], zorder=3)
    a2.set_xlim(0, top)
    a2.set_ylim(0, top)
    a2.set_xlabel("share of the information")
    a2.set_ylabel("share of the time")
    a2.legend(loc="upper left", fontsize=8, framealpha=0.8)
    outside = f", {100 * report['outside']:.0f} % outside the map" if report.get("outside", 0) > 0.005 else ""
    a2.set_title(f"distance {report['distance']:.2f} (0: as the information, 1: none where it is){outside}", fontsize=9)
    return fig
