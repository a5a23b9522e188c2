"""One user problem end to end: solve, optional Monte Carlo, files and figures in a folder.

Written by ``ergodic-sddp solve FILE --out DIR``:

    DIR/manifest.json     the files of the current result set (see ``store``)
    DIR/problem.toml      a copy of the problem file, for the record (never read back)
    DIR/solution.npz      every field of the Solution (es.load_solution reads it) and t (N+1,)
    DIR/summary.json      cost, expected cost, metric, iterations, status, timings (+ Monte Carlo)
    DIR/figure.json, DIR/density.npz   what the figures need, as data: domain, explored
                          coordinates, and the density on a grid over the first two of them
    DIR/path.png|pdf      the path over the density
    DIR/histories.png|pdf the state and control histories
    DIR/rollouts.npz, DIR/rollouts.png|pdf   with --rollouts: per-rollout metric/cost and sampled paths

``solve`` builds the problem from the file, and so imports and calls a ``dynamics.model =
"module:function"`` it names. ``plot`` and ``animate`` read only the data files above: opening
a results folder never imports or runs user code. A new solve writes its whole result set into
a staging folder and then switches to it, so a failed solve leaves the previous set intact and
no file of an earlier run (rollouts, re-planning) survives beside a new solution.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from . import plots
from ..problems.basis import FourierBasis
from ..simulation.montecarlo import simulate
from ..solver.driver import SolveInterrupted, solve
from ..io.store import Folder, StoreError, check_fits, copy_file, read_json, read_npz, write_json, write_npz

N_PATHS = 50  # sampled closed-loop paths kept for the figure


def check_resources(loaded, rollouts: int) -> None:
    """Refuse, before any work, a Monte Carlo that would not fit in memory.

    Per rollout ~250 bytes (metric, cost terms and their statistics), plus one batch of up to
    1000 rollouts' states inside the simulation; a receding-horizon run also keeps every
    rollout's states and inputs (twice, while they are stacked)."""
    if not rollouts:
        return
    prob = loaded.problem
    N, n, p = prob.horizon, prob.state_dim, prob.control_dim
    need = rollouts * 250.0 + min(rollouts, 1000) * (N + 1) * (n + p) * 8 * 2 + N_PATHS * (N + 1) * n * 8
    if loaded.receding and "replan_every" in loaded.receding:
        need += rollouts * ((N + 1) * prob.sensor_dim + N * p) * 8 * 2
    check_fits("--rollouts", memory=need)


def metric_line(stats) -> str:
    """The metric statistics of a Monte Carlo (``summarize``) in words: the mean is over the finite
    rollouts, the median counts diverged ones as +inf (None when more than half diverged)."""
    show = lambda v, missing: missing if v is None else f"{v:.4g}"
    return (f"metric mean {show(stats['mean'], 'n/a (none finite)')} (finite rollouts), "
            f"median {show(stats['median'], 'inf')} (diverged as +inf)")


def solve_to_directory(loaded, out: Path, rollouts: int = 0, seed: int = 0, log=print, callback=None) -> dict:
    """Solve ``loaded`` and replace the result set in ``out`` with the new one, completely."""
    check_resources(loaded, rollouts)
    with Folder.open(out, "solve", label="--out") as folder:
        with folder.staging() as stage:
            summary = _solve_into(stage, loaded, rollouts, seed, log, callback)
            folder.switch(stage)
    return summary


def _solve_into(stage: Path, loaded, rollouts: int, seed: int, log, callback) -> dict:
    if loaded.path is not None:
        copy_file(loaded.path, stage / "problem.toml")
    prob, s = loaded.problem, loaded.solver
    t = time.perf_counter()
    try:
        sol = solve(prob, loaded.initial_guess(), method=s.method, max_iterations=s.max_iterations,
                    tolerance=s.tolerance, second_order=s.second_order, callback=callback)
    except SolveInterrupted as exc:  # Ctrl-C: the best iterate so far becomes the (partial) result
        sol = exc.solution
        rollouts = 0  # no Monte Carlo of a partial solution
    wall = time.perf_counter() - t
    times = np.arange(prob.horizon + 1) * prob.dt
    sol.save(stage / "solution.npz", t=times)  # every field of the Solution, plus the time grid
    _write_figure_data(stage, prob, s.method)
    summary = {"method": s.method, "cost": sol.cost, "expected_cost": sol.expected_cost,
               "metric": prob.metric_along(sol.x), "iterations": sol.iterations, "converged": sol.converged,
               "status": sol.status, "solve_seconds": wall,
               "history": [{"iteration": r.iteration, "cost": r.cost, "merit": r.merit, "step": r.step,
                            "regularization": r.regularization, "accepted": r.accepted, "note": r.note}
                           for r in sol.history]}
    log(f"{s.method}: {sol.iterations} iterations in {wall:.1f} s, cost {sol.cost:.5g}, "
        f"expected {sol.expected_cost:.5g}, metric {summary['metric']:.5g} ({sol.status})")
    if rollouts:
        t = time.perf_counter()
        # Per-rollout numbers for all rollouts; states only for the few paths that are drawn
        # (rollout r uses the same random numbers in both calls).
        mc = simulate(prob, sol, rollouts, seed=seed, store_states=False)
        paths = simulate(prob, sol, min(rollouts, N_PATHS), seed=seed).states
        summary["monte_carlo"] = _record_runs(stage / "rollouts.npz", mc, paths, time.perf_counter() - t, seed=seed)
        m = summary["monte_carlo"]["metric"]
        log(f"Monte Carlo: {rollouts} rollouts, {metric_line(m)}, diverged {summary['monte_carlo']['diverged']}")
        if loaded.receding and "replan_every" in loaded.receding:
            from ..simulation.receding import receding_horizon
            t = time.perf_counter()
            rh, info = receding_horizon(prob, sol, loaded.receding["replan_every"], rollouts, seed=seed,
                                        method=s.method, max_iterations=loaded.receding.get("max_iterations", 30))
            summary["receding_horizon"] = _record_runs(stage / "receding.npz", rh, rh.states[:N_PATHS],
                                                       time.perf_counter() - t, **info)
            r = summary["receding_horizon"]["metric"]
            log(f"receding horizon (re-plan every {info['replan_every']} steps): {metric_line(r)}, "
                f"{info['replans']} re-plans in {info['solve_seconds']:.1f} s")
    write_json(stage / "summary.json", summary)
    _draw_into(stage, set(p.name for p in stage.iterdir()))
    return summary


def _record_runs(path: Path, result, paths, seconds: float, **extra) -> dict:
    """Store a Monte Carlo result (per-rollout metric and cost, a few paths) and summarize it."""
    write_npz(path, metric=result.metric, cost=result.cost, diverged=result.diverged, paths=paths)
    return {**extra, "rollouts": result.n_rollouts, "diverged": int(result.diverged.sum()),
            "metric": result.summary(result.metric), "cost": result.summary(result.cost), "seconds": seconds}


def _write_figure_data(stage: Path, prob, method: str) -> None:
    """What drawing needs, as plain data, so that ``plot``/``animate`` never rebuild the problem
    (which would import a user's model module) and need no image file beside the folder."""
    lengths = np.asarray(prob.basis.lengths)
    info = {"method": method, "lengths": lengths.tolist(), "K": int(prob.basis.K), "dim": int(prob.basis.dim),
            "normalization": str(prob.basis.normalization),
            "explored": [list(map(int, g)) for g in prob.agent_explored], "sensor_dim": int(prob.sensor_dim)}
    write_json(stage / "figure.json", info)
    if prob.basis.dim >= 2:
        write_npz(stage / "density.npz", grid=plots.density_grid(_pdf_2d(prob), lengths[:2]))


def _pdf_2d(prob):
    """The density on the first two explored coordinates (other coordinates at mid-domain)."""
    import jax.numpy as jnp
    lengths = np.asarray(prob.basis.lengths)

    def pdf(points):
        if prob.basis.dim == 2:
            return prob.density.pdf(points)
        rest = np.broadcast_to(lengths[2:] / 2, points.shape[:-1] + (lengths.size - 2,))
        return prob.density.pdf(jnp.concatenate([jnp.asarray(points), jnp.asarray(rest)], -1))

    return pdf


def _open(out: Path) -> Folder:
    folder = Folder.open(out, "solve", label="dir", create=False)
    try:
        folder.require_complete()
        for name in ("solution.npz", "figure.json"):
            if not folder.has(name):
                raise StoreError(f"dir: {folder.path} lacks {name}; run solve again")
    except BaseException:
        folder.close()
        raise
    return folder


def draw(out: Path) -> list[Path]:
    """(Re)draw the figures of a solve folder from its data files (no user code runs)."""
    with _open(out) as folder:
        written = _draw_into(folder.path, set(folder.files))
        folder.adopt(*written)
    return written


def _draw_into(out: Path, files: set) -> list[Path]:
    info = read_json(out / "figure.json")
    sol = read_npz(out / "solution.npz", ("x", "u", "t"))
    x, u, t = sol["x"], sol["u"], sol["t"]
    lengths = np.asarray(info["lengths"])
    groups = [g[:2] for g in info["explored"]]
    ex = groups[0]
    density = read_npz(out / "density.npz", ("grid",))["grid"] if info["dim"] >= 2 else None
    written = []
    if density is not None:
        named = {"nominal path": x[:, ex]} if len(groups) == 1 else \
            {f"agent {j + 1}": x[:, g] for j, g in enumerate(groups)}
        title = f"{ {'sddp': 'S-DDP', 'ddp': 'DDP'}.get(info['method'], info['method'])} path over the density"
        written += plots.save(plots.path_figure(density, lengths[:2], named, title=title), out, "path")
    written += plots.save(plots.history_figure(t, x[:, : info["sensor_dim"]], u), out, "histories")
    if "rollouts.npz" in files and density is not None:
        d = read_npz(out / "rollouts.npz", ("paths", "metric"))
        written += plots.save(plots.rollouts_figure(density, lengths[:2], x[:, ex], d["paths"][:, :, ex],
                                                    d["metric"]), out, "rollouts")
    if "receding.npz" in files and "rollouts.npz" in files:
        data = {(0, "ddp"): read_npz(out / "rollouts.npz", ("metric",))["metric"],
                (0, "sddp"): read_npz(out / "receding.npz", ("metric",))["metric"]}
        fig = plots.box_figure(data, [0], "ergodic metric (21)", "Fixed gains vs receding-horizon re-planning",
                               labels=("fixed gains", "re-planning"))
        written += plots.save(fig, out, "receding")
    return written


def animate(out: Path, frames: int = 60, fps: int = 12) -> Path:
    """A GIF of the path drawing itself beside the time-averaged distribution from c_k(t)."""
    with _open(out) as folder:
        info = read_json(folder.path / "figure.json")
        if info["dim"] != 2:
            raise ValueError("animate: only 2-D domains can be animated")
        sol = read_npz(folder.path / "solution.npz", ("x", "t"))
        density = read_npz(folder.path / "density.npz", ("grid",))["grid"]
        # figure.json of an older run has no normalization: those were all orthonormal
        basis = FourierBasis(info["lengths"], info["K"], normalization=info.get("normalization", "orthonormal"))
        path = plots.coverage_animation(basis, info["explored"], density, sol["x"], sol["t"],
                                        folder.file("coverage.gif"), frames=frames, fps=fps)
    return path
