"""The figures of a solve folder on a 2:1 domain, a 3-D problem and two agents.

Every figure is rendered and its text boxes (titles, labels, drawn tick labels, legends, colorbar
labels) are measured with matplotlib's renderer: none may overlap another, each colorbar is as
tall as its image, a 3-D problem's maps say they are a projection, built-in models' states are
named, and the maps of one folder label their axes alike."""
import copy

import matplotlib
import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.text import Text

import ergodic_sddp as es
from ergodic_sddp import FourierBasis
from ergodic_sddp.apps import plots, runs
from ergodic_sddp.io import problem_file
from ergodic_sddp.io.store import read_json, read_npz
from helpers import SMALL_RUN

BASE = {"domain": {"lengths": [20.0, 10.0], "K": 3},
        "density": {"type": "mixture", "weights": [0.6, 0.4], "means": [[5.0, 5.0], [15.0, 6.0]],
                    "covs": [[[1.0, 0.0], [0.0, 1.0]], [[0.5, 0.0], [0.0, 0.5]]]},
        "dynamics": {"model": "unicycle"}, **SMALL_RUN, "solver": {"max_iterations": 3, "guess": [0.05, 0.5]}}


def _variant(name):
    raw = copy.deepcopy(BASE)
    if name == "3d":
        raw["domain"]["lengths"] = [10.0, 10.0, 5.0]
        raw["density"] = {"type": "gaussian", "mean": [5.0, 5.0, 2.5], "cov": np.eye(3).tolist()}
        raw["dynamics"] = {"model": "single_integrator", "dim": 3}
        raw["initial"]["x0"] = [8.0, 8.0, 1.0]
        raw["solver"]["guess"] = [0.1, 0.1, 0.1]
    if name == "agents":
        raw.pop("dynamics"), raw.pop("initial")
        raw["agents"] = [{"model": "unicycle", "x0": [4.0, 1.0, 0.0, 1.57]},
                         {"model": "unicycle", "x0": [16.0, 1.0, 0.0, 1.57]}]
        raw["cost"] = {"R": [0.1] * 4}
        raw["solver"]["guess"] = [0.05, 0.5, -0.05, 0.5]
    return raw


def _renderer(fig):
    if not hasattr(fig.canvas, "get_renderer"):  # a closed figure: attach a fresh Agg canvas
        FigureCanvasAgg(fig)
    fig.canvas.draw()
    return fig.canvas.get_renderer()


def text_boxes(fig):
    """(label, box) of every drawn, non-empty text; tick labels only of ticks inside the view."""
    renderer = _renderer(fig)
    items = []
    for ax in fig.axes:
        for axis, view in ((ax.xaxis, ax.get_xlim()), (ax.yaxis, ax.get_ylim())):
            lo, hi = sorted(view)
            for tick, loc in zip(axis.get_major_ticks(), axis.get_majorticklocs()):
                if lo - 1e-9 * abs(hi - lo) <= loc <= hi + 1e-9 * abs(hi - lo):
                    for label in (tick.label1, tick.label2):
                        items.append((label, f"tick {axis.axis_name} {ax.get_label()!r}", id(ax), axis.axis_name))
        texts = [ax.title, ax._left_title, ax._right_title, ax.xaxis.label, ax.yaxis.label, *ax.texts]
        if ax.get_legend() is not None:
            texts += list(ax.get_legend().get_texts())
        items += [(t, "text", id(ax), None) for t in texts]
    items += [(t, "figure text", None, None) for t in fig.texts]  # the suptitle is one of them
    boxes = []
    for t, kind, owner, axis in items:
        if isinstance(t, Text) and t.get_visible() and t.get_text().strip():
            boxes.append((f"{kind}: {t.get_text()!r}", t.get_window_extent(renderer).shrunk(0.98, 0.9), owner, axis))
    return boxes


def overlaps(fig) -> list:
    boxes = text_boxes(fig)
    found = []
    for i, (a, ba, oa, xa) in enumerate(boxes):
        for b, bb, ob, xb in boxes[i + 1:]:
            if oa is not None and oa == ob and xa and xb and xa != xb:
                continue  # the x and y tick labels meeting at one axes' corner
            if ba.overlaps(bb):
                found.append((a, b))
    return found


def colorbar_mismatch(fig) -> list:
    """Images whose colorbar is not as tall as the drawn image (pixels)."""
    r = _renderer(fig)
    bad = []
    for ax in fig.axes:
        for im in ax.images:
            cb = getattr(im, "colorbar", None)
            if cb is not None:
                h_img, h_bar = ax.get_window_extent(r).height, cb.ax.get_window_extent(r).height
                if abs(h_img - h_bar) > 2.0:
                    bad.append((ax.get_title(), h_img, h_bar))
    return bad


def _planned(prob, u0, **_):
    """A stand-in for the solver (the figures only draw what a solve wrote): the guess's rollout."""
    x, cost = es.rollout(prob, u0)
    x = np.asarray(x)
    return es.Solution(x=x, u=np.asarray(u0), K=np.zeros((prob.horizon, prob.control_dim, prob.state_dim)),
                       cost=float(cost), expected_cost=float(cost), iterations=1, converged=False, status="stand-in",
                       history=[], method="sddp", solve_seconds=0.0)


def _sampled(prob, sol, n, seed=0, store_states=True, **_):
    """A stand-in for the Monte Carlo: the nominal's sensor path, jittered."""
    rng = np.random.default_rng(seed)
    xs = sol.x[None, :, : prob.sensor_dim] + 0.3 * rng.standard_normal((n, *sol.x[:, : prob.sensor_dim].shape))
    values = np.abs(rng.standard_normal(n)) + 1.0
    return es.SimulationResult(states=xs if store_states else None, controls=None, cost=2 * values,
                               terms={"ergodic_cost": values}, ergodic_cost=values, diverged=np.zeros(n, bool),
                               seed=seed, noise_reading="brownian", substeps=1, feedback_states=())


@pytest.fixture(scope="module", params=["2to1", "3d", "agents"])
def drawn(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(request.param) / "run"
    loaded = problem_file.parse(_variant(request.param))
    figures = {}
    original = plots.save

    def keep(fig, where, name):
        figures[name] = fig
        return original(fig, where, name)

    mp = pytest.MonkeyPatch()
    mp.setattr(plots, "save", keep)
    mp.setattr(runs, "solve", _planned)
    mp.setattr(runs, "simulate", _sampled)
    try:
        runs.solve_to_directory(loaded, out, rollouts=6, log=lambda *_: None)
    finally:
        mp.undo()
    return request.param, out, figures


def test_no_text_overlaps_and_colorbars_fit(drawn):
    name, out, figures = drawn
    assert {"path", "histories", "rollouts"} <= set(figures)
    for fig_name, fig in figures.items():
        assert overlaps(fig) == [], (name, fig_name)
        assert colorbar_mismatch(fig) == [], (name, fig_name)


def test_maps_label_their_axes_alike_and_say_when_projected(drawn):
    name, out, figures = drawn
    map_axes = [figures["path"].axes[0], figures["rollouts"].axes[0]]
    labels = {(ax.get_xlabel(), ax.get_ylabel()) for ax in map_axes}
    assert len(labels) == 1
    expected = {"2to1": ("$X$", "$Y$"), "3d": ("$x$", "$y$"), "agents": ("$X$", "$Y$")}[name]
    assert labels == {expected}
    titles = [ax.get_title() for ax in map_axes]
    assert all(("projection" in t) == (name == "3d") for t in titles), titles
    legend = [t.get_text() for t in figures["histories"].axes[0].get_legend().get_texts()]
    assert {"2to1": r"$\theta$", "3d": "$z$", "agents": r"$\theta$ [2]"}[name] in legend


def test_the_animation_frame_fits(drawn):
    name, out, _ = drawn
    if name == "3d":
        pytest.skip("only 2-D domains are animated")
    info = read_json(out / "figure.json")
    sol = read_npz(out / "solution.npz", ("x", "t"))
    fig, update = plots.coverage_figure(FourierBasis(info["lengths"], info["K"]), info["explored"],
                                        read_npz(out / "density.npz", ("grid",))["grid"], sol["x"], sol["t"],
                                        frames=3, axis_labels=runs.map_labels(info)[0])
    update(2)
    assert overlaps(fig) == [] and colorbar_mismatch(fig) == []
    assert fig.axes[0].get_xlabel() == "$X$"
    matplotlib.pyplot.close(fig)


def test_the_rollout_histogram_counts_in_whole_numbers(drawn):
    """6 rollouts: the histogram's count axis read 0, 0.25, 0.5, ..."""
    _, _, figures = drawn
    (hist,) = [ax for ax in figures["rollouts"].axes if ax.get_ylabel() == "rollouts"]
    low, high = hist.get_ylim()
    ticks = [v for v in hist.get_yticks() if low <= v <= high]
    assert len(ticks) >= 2 and all(float(v).is_integer() for v in ticks), ticks


def test_a_search_curve_equal_to_another_stays_visible_and_is_named():
    """S-DDP's line hid under DDP's identical one, drawn alike in width and style."""
    from ergodic_sddp.apps import search_plot
    rng = np.random.default_rng(0)
    entropy, error = np.cumsum(rng.random((30, 2)), 0)[::-1], np.abs(rng.standard_normal((30, 2)))
    runs_ = {"sddp": {"entropy": entropy, "error": error}, "ddp": {"entropy": entropy.copy(), "error": error.copy()},
             "lawnmower": {"entropy": entropy + 1, "error": error}}
    fig = search_plot.curves_figure({"dt": 0.5, "success_radius": 1.0}, runs_)
    lines = {line.get_label(): line for line in fig.axes[0].get_lines()}
    sddp, ddp = lines["ergodic S-DDP"], lines["ergodic DDP (same as ergodic S-DDP)"]
    assert "ergodic lawnmower" not in lines and "lawnmower" in lines  # not equal: no note
    assert (sddp.get_linestyle(), sddp.get_marker()) != (ddp.get_linestyle(), ddp.get_marker())
    assert ddp.get_linewidth() < sddp.get_linewidth() and ddp.get_zorder() > sddp.get_zorder()  # on top, thinner
    assert overlaps(fig) == []
    matplotlib.pyplot.close(fig)


def test_a_cost_that_cannot_be_negative_is_drawn_from_zero_and_fig2_says_what_it_plots():
    """Found by trying it (issue 34): fig4's axis ran below zero for a cost that cannot be negative,
    and "ergodic cost (21)" stood where the paper's axis says "ergodic metric" without saying why."""
    import matplotlib.pyplot as plt
    rng = np.random.default_rng(0)
    data = {(0.0, "ddp"): 0.4 + 0.01 * rng.standard_normal(50), (0.0, "sddp"): 0.4 + 0.01 * rng.standard_normal(50)}
    fig = plots.box_figure(data, [0.0], "closed-loop cost (22)", "t")
    assert fig.axes[0].get_ylim()[0] == 0.0
    plt.close(fig)
    fig = plots.box_figure(data, [0.0], plots.ERGODIC_COST_LABEL, "t", note=plots.ERGODIC_COST_NOTE)
    assert any("the paper's axis calls \"ergodic metric\"" in t.get_text() for t in fig.texts)
    plt.close(fig)


def test_the_animation_of_a_wide_map_is_as_tall_as_its_maps():
    """Found by trying it (issue 34): the GIF of a 2:1 map was mostly white space (a figure sized for
    a square map) and drawn at the print resolution."""
    import matplotlib.pyplot as plt
    basis = FourierBasis([20.0, 10.0], 3)
    x = np.stack([np.linspace(1, 19, 41), np.full(41, 5.0)], axis=1)
    fig, _ = plots.coverage_figure(basis, [(0, 1)], np.ones((90, 90)), x, np.linspace(0, 4, 41), frames=4)
    width, height = fig.get_size_inches()
    assert height / width < 0.33 and plots.GIF_DPI < 100  # was 4.4 / 10.8 = 0.41; two 2:1 maps and titles: 0.31
    plt.close(fig)


def test_paths_that_coincide_stay_visible():
    """Found by trying it (issue 34): fig5's three S-DDP paths overlapped into one line. Each is drawn
    thinner than the one beneath it, so the one on top leaves the others' edges showing."""
    import matplotlib.pyplot as plt
    xy = np.stack([np.linspace(1, 9, 50), np.linspace(1, 9, 50)], axis=1)
    fig = plots.path_figure(lambda p: np.ones(p.shape[:-1]), [10.0, 10.0], {"a": xy, "b": xy, "c": xy})
    widths = [line.get_linewidth() for line in fig.axes[0].get_lines() if line.get_label() in "abc"]
    assert len(widths) == 3 and widths[0] > widths[1] > widths[2]
    plt.close(fig)


def test_a_gif_draws_each_frame_once(tmp_path, monkeypatch):
    """Found by trying it (issue 34): a GIF took minutes; FuncAnimation.save drew every frame twice
    (a redraw, then the grab), and drawing is most of the time."""
    import matplotlib.pyplot as plt
    draws = []
    real = FigureCanvasAgg.draw
    monkeypatch.setattr(FigureCanvasAgg, "draw", lambda self, *a, **k: draws.append(1) or real(self, *a, **k))
    fig, ax = plt.subplots()
    line, = ax.plot([], [])
    plots.write_gif(fig, lambda i: line.set_data([0, i], [0, i]), 3, tmp_path / "a.gif", fps=5)
    plt.close(fig)
    assert len(draws) == 3 and (tmp_path / "a.gif").stat().st_size > 0
