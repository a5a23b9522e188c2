"""One user problem end to end: solve, optional Monte Carlo, files and figures in a folder.

Written by ``ergodic-sddp solve FILE --out DIR``:

    DIR/problem.toml      a copy of the problem file (so ``plot`` and ``animate`` need nothing else)
    DIR/solution.npz      x (N+1, n), u (N, p), K (N, p, n), t (N+1,)
    DIR/summary.json      cost, expected cost, metric, iterations, status, timings (+ Monte Carlo)
    DIR/path.png|pdf      the path over the density
    DIR/histories.png|pdf the state and control histories
    DIR/rollouts.npz, DIR/rollouts.png|pdf   with --rollouts: per-rollout metric/cost and sampled paths
"""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from . import plots, problem_file
from .montecarlo import simulate
from .solver import solve
from .study import write_json, write_npz


def solve_to_directory(loaded, out: Path, rollouts: int = 0, seed: int = 0, log=print) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if loaded.path is not None:
        shutil.copyfile(loaded.path, out / "problem.toml")
    prob, s = loaded.problem, loaded.solver
    t = time.perf_counter()
    sol = solve(prob, loaded.initial_guess(), method=s.method, max_iterations=s.max_iterations,
                tolerance=s.tolerance, second_order=s.second_order)
    wall = time.perf_counter() - t
    times = np.arange(prob.horizon + 1) * prob.dt
    write_npz(out / "solution.npz", x=sol.x, u=sol.u, K=sol.K, t=times)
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
        mc = simulate(prob, sol, rollouts, seed=seed)
        summary["monte_carlo"] = _record_runs(out / "rollouts.npz", mc, time.perf_counter() - t, seed=seed)
        m = summary["monte_carlo"]["metric"]
        log(f"Monte Carlo: {rollouts} rollouts, metric mean {m['mean']:.4g}, median {m['median']}, "
            f"diverged {summary['monte_carlo']['diverged']}")
        if loaded.receding and "replan_every" in loaded.receding:
            from .receding import receding_horizon
            t = time.perf_counter()
            rh, info = receding_horizon(prob, sol, loaded.receding["replan_every"], rollouts, seed=seed,
                                        method=s.method, max_iterations=loaded.receding.get("max_iterations", 30))
            summary["receding_horizon"] = _record_runs(out / "receding.npz", rh, time.perf_counter() - t, **info)
            r = summary["receding_horizon"]["metric"]
            log(f"receding horizon (re-plan every {info['replan_every']} steps): metric mean {r['mean']:.4g}, "
                f"median {r['median']}, {info['replans']} re-plans in {info['solve_seconds']:.1f} s")
    write_json(out / "summary.json", summary)
    draw(out, loaded)
    return summary


def _record_runs(path: Path, result, seconds: float, **extra) -> dict:
    """Store a Monte Carlo result (per-rollout metric and cost, up to 50 paths) and summarize it."""
    write_npz(path, metric=result.metric, cost=result.cost, diverged=result.diverged,
              paths=result.states[: min(result.n_rollouts, 50)])
    return {**extra, "rollouts": result.n_rollouts, "diverged": int(result.diverged.sum()),
            "metric": result.summary(result.metric), "cost": result.summary(result.cost), "seconds": seconds}


def _load_dir(out: Path):
    loaded = problem_file.load(out / "problem.toml")
    with np.load(out / "solution.npz") as d:
        sol = {k: d[k] for k in d.files}
    return loaded, sol


def draw(out: Path, loaded=None) -> list[Path]:
    """(Re)draw the figures of a solve directory from its files."""
    out = Path(out)
    if loaded is None:
        loaded, _ = _load_dir(out)
    with np.load(out / "solution.npz") as d:
        x, u, t = d["x"], d["u"], d["t"]
    prob = loaded.problem
    lengths = np.asarray(prob.basis.lengths)
    groups = [list(g[:2]) for g in prob.agent_explored]
    ex = groups[0]
    written = []
    if prob.basis.dim >= 2:
        pdf = _pdf_2d(prob)
        named = {"nominal path": x[:, ex]} if len(groups) == 1 else \
            {f"agent {j + 1}": x[:, g] for j, g in enumerate(groups)}
        written += plots.save(plots.path_figure(pdf, lengths[:2], named,
                                                title=f"{ {'sddp': 'S-DDP', 'ddp': 'DDP'}[loaded.solver.method]} path over the density"),
                              out, "path")
    written += plots.save(plots.history_figure(t, x[:, : prob.sensor_dim], u), out, "histories")
    if (out / "rollouts.npz").exists() and prob.basis.dim >= 2:
        with np.load(out / "rollouts.npz") as d:
            paths, metric = d["paths"], d["metric"]
        written += plots.save(plots.rollouts_figure(_pdf_2d(prob), lengths[:2], x[:, ex], paths[:, :, ex],
                                                    metric), out, "rollouts")
    if (out / "receding.npz").exists() and (out / "rollouts.npz").exists():
        with np.load(out / "rollouts.npz") as a, np.load(out / "receding.npz") as b:
            data = {(0, "ddp"): a["metric"], (0, "sddp"): b["metric"]}
        fig = plots.box_figure(data, [0], "ergodic metric (21)", "Fixed gains vs receding-horizon re-planning",
                               labels=("fixed gains", "re-planning"))
        written += plots.save(fig, out, "receding")
    return written


def _pdf_2d(prob):
    """The density on the first two explored coordinates (other coordinates at mid-domain)."""
    lengths = np.asarray(prob.basis.lengths)

    def pdf(points):
        if prob.basis.dim == 2:
            return prob.density.pdf(points)
        rest = np.broadcast_to(lengths[2:] / 2, points.shape[:-1] + (lengths.size - 2,))
        return prob.density.pdf(jnp.concatenate([jnp.asarray(points), jnp.asarray(rest)], -1))

    return pdf


def animate(out: Path, frames: int = 60, fps: int = 12) -> Path:
    """A GIF of the path drawing itself beside the time-averaged distribution from c_k(t)."""
    out = Path(out)
    loaded, sol = _load_dir(out)
    prob = loaded.problem
    if prob.basis.dim != 2:
        raise ValueError("animate: only 2-D domains can be animated")
    path = plots.coverage_animation(prob, sol["x"], sol["t"], out / "coverage.gif", frames=frames, fps=fps)
    return path


def summary_line(out: Path) -> str:
    s = json.loads((Path(out) / "summary.json").read_text())
    return f"cost {s['cost']:.5g}, metric {s['metric']:.5g}, {s['iterations']} iterations ({s['status']})"
