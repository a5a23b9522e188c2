"""The §IV study: DDP versus S-DDP on the stochastic unicycle, with a resumable store.

A thin layer over the library: it builds the paper's problem (defaults from §IV and
paper-notes.md), solves DDP once and S-DDP once per noise intensity, runs closed-loop
Monte Carlo with common random numbers, and writes plain files:

    DIR/config.json            every parameter, the seed and package versions
    DIR/solutions/*.npz        each nominal x, u, K (+ solve info)
    DIR/cells/*.json, *.npz    one finished (sigma, algorithm) cell each
    DIR/summary.json           config, cells and claims
    DIR/rollouts.csv           one row per rollout
    DIR/fig*.png, fig*.pdf     Figs. 2-6

Every file is written atomically (temporary file, then rename), so a run killed at any
point resumes from what was finished: rerunning with the same DIR and configuration skips
finished solves and cells. A different configuration in a used DIR is refused.
"""
from __future__ import annotations

import dataclasses
import json
import os
import platform
import shutil
import time
from pathlib import Path

import numpy as np

from .basis import FourierBasis
from .densities import Gaussian
from .dynamics import unicycle
from .problem import ErgodicProblem
from .simulate import simulate, summarize
from .solver import Solution, solve, solve_many

PAPER_SIGMAS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """Parameters of the study; defaults are the paper's (§IV, paper-notes.md)."""

    sigmas: tuple = PAPER_SIGMAS
    rollouts: int = 1000
    seed: int = 0
    dt: float = 0.01
    duration: float = 10.0
    K: int = 8
    q: float = 100.0
    qf: float = 1000.0
    R: tuple = (0.1, 0.1)
    x0: tuple = (8.0, 8.0, 0.0, float(np.pi / 2))
    density_mean: tuple = (5.0, 5.0)
    density_std: float = 0.5
    weights: str = "sobolev"
    noise: str = "brownian"
    boundary: float = 100.0
    substeps: int = 1
    max_iterations: int = 1000
    tolerance: float = 1e-6
    # Initial guess (paper-notes.md: u = 0 leaves V = 0, where the gradient in u1 vanishes):
    # constant u1 = 0.05 (a slow turn) and u2 = 0.1 (a slow acceleration).
    guess: tuple = (0.05, 0.1)
    warm_start: bool = False  # start S-DDP from the DDP solution instead of the guess

    def __post_init__(self):
        if not self.sigmas:
            raise ValueError("sigmas: need at least one noise intensity")
        if any(s < 0 for s in self.sigmas):
            raise ValueError(f"sigmas: each must be >= 0, got {self.sigmas}")
        if self.rollouts < 2:
            raise ValueError(f"rollouts: need at least 2, got {self.rollouts}")
        steps = self.duration / self.dt
        if self.dt <= 0 or abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
            raise ValueError(f"dt: must be > 0 and divide the duration {self.duration} into whole steps, got {self.dt}")
        if self.density_std <= 0:
            raise ValueError(f"density_std: must be > 0, got {self.density_std}")

    @property
    def horizon(self) -> int:
        return int(round(self.duration / self.dt))

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def build_problem(config: StudyConfig, sigma: float) -> ErgodicProblem:
    basis = FourierBasis([10.0, 10.0], config.K, weights=config.weights)
    density = Gaussian(list(config.density_mean), np.eye(2) * config.density_std**2)
    return ErgodicProblem(unicycle(sigma, noise=config.noise), basis, density, explored=(0, 1), q=config.q,
                          qf=config.qf, R=np.diag(config.R), x0=list(config.x0), dt=config.dt,
                          horizon=config.horizon, boundary=config.boundary)


def initial_guess(config: StudyConfig) -> np.ndarray:
    return np.tile(np.asarray(config.guess, dtype=np.float64), (config.horizon, 1))


# --- atomic files ---------------------------------------------------------------------
def _atomic(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        write(fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_json(path: Path, data) -> None:
    _atomic(Path(path), lambda fh: fh.write(json.dumps(data, indent=2, allow_nan=False).encode()))


def write_npz(path: Path, **arrays) -> None:
    _atomic(Path(path), lambda fh: np.savez(fh, **arrays))


def versions() -> dict:
    import jax
    import matplotlib
    from . import __version__
    return {"ergodic_sddp": __version__, "jax": jax.__version__, "numpy": np.__version__,
            "matplotlib": matplotlib.__version__, "python": platform.python_version()}


class ConfigMismatch(RuntimeError):
    pass


def prepare_directory(out: Path, config: StudyConfig, force: bool) -> None:
    """Create DIR or check that it holds a run of the same configuration."""
    out = Path(out)
    cfg_path = out / "config.json"
    if cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        if old.get("study") != config.to_json():
            if not force:
                changed = sorted(k for k in config.to_json() if old.get("study", {}).get(k) != config.to_json()[k])
                raise ConfigMismatch(
                    f"{out} holds results of a different configuration (differs in: {', '.join(changed)}); "
                    "use another --out or pass --force to discard them")
            shutil.rmtree(out)
    if not cfg_path.exists():
        write_json(cfg_path, {"study": config.to_json(), "versions": versions()})
    for stale in out.rglob(".*.tmp*"):  # left by a run killed while writing
        stale.unlink()


def _tag(sigma: float) -> str:
    return f"{sigma:.4f}".rstrip("0").rstrip(".").replace(".", "p")


# --- solves ---------------------------------------------------------------------------
# What a solution file keeps of a Solution (the iteration history stays out).
_SOLUTION_FIELDS = ("x", "u", "K", "cost", "expected_cost", "iterations", "converged", "status", "method",
                    "solve_seconds")


def save_solution(path: Path, sol: Solution) -> None:
    write_npz(path, **{k: np.asarray(getattr(sol, k)) for k in _SOLUTION_FIELDS})


def _solution_path(out: Path, algorithm: str, sigma: float | None) -> Path:
    name = "ddp.npz" if algorithm == "ddp" else f"sddp_sigma{_tag(sigma)}.npz"
    return Path(out) / "solutions" / name


def load_solution(path: Path) -> Solution:
    with np.load(path) as d:
        return Solution(x=d["x"], u=d["u"], K=d["K"], cost=float(d["cost"]), expected_cost=float(d["expected_cost"]),
                        iterations=int(d["iterations"]), converged=bool(d["converged"]), status=str(d["status"]),
                        history=[], method=str(d["method"]), solve_seconds=float(d["solve_seconds"]))


def solve_or_load(out: Path, config: StudyConfig, algorithm: str, sigma: float, u_init, log=print) -> Solution:
    path = _solution_path(out, algorithm, sigma if algorithm == "sddp" else None)
    if path.exists():
        return load_solution(path)
    problem = build_problem(config, sigma)
    sol = solve(problem, u_init, method=algorithm, max_iterations=config.max_iterations, tolerance=config.tolerance)
    save_solution(path, sol)
    label = "DDP" if algorithm == "ddp" else f"S-DDP sigma={sigma:g}"
    log(f"solved {label}: {sol.iterations} iterations, {sol.solve_seconds:.1f} s, cost {sol.cost:.4f}, "
        f"expected {sol.expected_cost:.4f} ({sol.status})")
    return sol


def solve_sweep_or_load(out: Path, config: StudyConfig, sigmas, u_init, log=print) -> dict:
    """S-DDP for every sigma in ``sigmas``: stored ones are loaded, the rest solved as one batch."""
    paths = {s: _solution_path(out, "sddp", s) for s in sigmas}
    found = {s: load_solution(paths[s]) for s in sigmas if paths[s].exists()}
    todo = [s for s in sigmas if s not in found]
    if todo:
        sols = solve_many([build_problem(config, s) for s in todo], [u_init] * len(todo), method="sddp",
                          max_iterations=config.max_iterations, tolerance=config.tolerance)
        for s, sol in zip(todo, sols):
            save_solution(paths[s], sol)
            log(f"solved S-DDP sigma={s:g} (batch of {len(todo)}): {sol.iterations} iterations, "
                f"{sol.solve_seconds:.1f} s, cost {sol.cost:.4f}, expected {sol.expected_cost:.4f} ({sol.status})")
        found.update(zip(todo, sols))
    return {s: found[s] for s in sigmas}


# --- cells ----------------------------------------------------------------------------
def _cell_paths(out: Path, sigma: float, algorithm: str):
    stem = Path(out) / "cells" / f"sigma{_tag(sigma)}_{algorithm}"
    return stem.with_suffix(".json"), stem.with_suffix(".npz")


def nominal_stats(problem: ErgodicProblem, nominal: Solution) -> dict:
    metric = problem.metric_along(nominal.x)
    control = 0.5 * problem.dt * np.einsum("ki,ij,kj->", nominal.u, np.asarray(problem.R), nominal.u)
    speed = np.abs(nominal.x[:, 2])
    return {"metric": float(metric), "cost": float(metric + control), "max_speed": float(speed.max()),
            "mean_speed": float(speed.mean()), "iterations": nominal.iterations, "converged": nominal.converged,
            "status": nominal.status, "solve_seconds": nominal.solve_seconds}


def run_cell(out: Path, config: StudyConfig, sigma: float, sigma_index: int, algorithm: str, nominal: Solution,
             progress=None) -> dict:
    json_path, npz_path = _cell_paths(out, sigma, algorithm)
    if json_path.exists() and npz_path.exists():
        return json.loads(json_path.read_text())
    problem = build_problem(config, sigma)
    # Common random numbers: both algorithms at the same sigma use the same seed.
    seed = int(config.seed) * 1000 + sigma_index
    mc = simulate(problem, nominal, config.rollouts, seed=seed, feedback="states", substeps=config.substeps,
                  store_states=False, batch_size=min(config.rollouts, 1000), progress=progress)
    metric = mc.terms["metric"]
    cost = mc.terms["metric"] + mc.terms["control"]  # eq. (22): metric (21) + control cost
    write_npz(npz_path, metric=metric, cost=cost, diverged=mc.diverged)
    cell = {"sigma": sigma, "algorithm": algorithm, "rollouts": config.rollouts, "seed": seed,
            "diverged": int(mc.diverged.sum()),
            "metric": _stats(metric), "cost": _stats(cost), "expected_cost": nominal.expected_cost,
            "nominal": nominal_stats(problem, nominal)}
    write_json(json_path, cell)
    return cell


def _stats(values) -> dict:
    s = summarize(values)
    return {k: s[k] for k in ("mean", "std", "q1", "median", "q3")}


# --- claims ---------------------------------------------------------------------------
SIMILAR_LOW_NOISE = 0.25  # "similar": S-DDP and DDP mean metrics within 25 % of each other


def evaluate_claims(cells: list[dict], config: StudyConfig) -> list[dict]:
    by = {(c["sigma"], c["algorithm"]): c for c in cells}
    sigmas = sorted(config.sigmas)
    claims = []
    low = [s for s in sigmas if s <= 0.1 + 1e-12]
    if low:
        diffs = [_rel_diff(by[(s, "sddp")]["metric"]["mean"], by[(s, "ddp")]["metric"]["mean"]) for s in low]
        claims.append({"claim": f"similar DDP and S-DDP mean metric at sigma <= 0.1 (within {SIMILAR_LOW_NOISE:.0%})",
                       "measured": ", ".join(f"sigma={s:g}: {_pct(d)}" for s, d in zip(low, diffs)),
                       "holds": all(d is not None and d <= SIMILAR_LOW_NOISE for d in diffs)})
        # The same claim on the median, reported beside (not instead of) the mean: a few
        # rollouts that nearly diverge dominate the means of heavy-tailed metrics.
        diffs = [_rel_diff(by[(s, "sddp")]["metric"]["median"], by[(s, "ddp")]["metric"]["median"]) for s in low]
        claims.append({"claim": f"similar DDP and S-DDP median metric at sigma <= 0.1 (within {SIMILAR_LOW_NOISE:.0%})",
                       "measured": ", ".join(f"sigma={s:g}: {_pct(d)}" for s, d in zip(low, diffs)),
                       "holds": all(d is not None and d <= SIMILAR_LOW_NOISE for d in diffs)})
    high = [s for s in sigmas if s >= 0.4 - 1e-12]
    for quantity in ("metric", "cost"):
        for stat, word in (("mean", "mean"), ("std", "variance")):
            if not high:
                continue
            pairs = [(s, by[(s, "sddp")][quantity][stat], by[(s, "ddp")][quantity][stat]) for s in high]
            holds = all(a is not None and b is not None and a < b for _, a, b in pairs)
            name = "metric (21)" if quantity == "metric" else "closed-loop cost (22)"
            claims.append({"claim": f"S-DDP has a lower {word} of the {name} at sigma >= 0.4",
                           "measured": "; ".join(f"sigma={s:g}: S-DDP {_fmt(a)} vs DDP {_fmt(b)}" for s, a, b in pairs),
                           "holds": holds})
    if len(sigmas) >= 2:
        speeds = [by[(s, "sddp")]["nominal"]["mean_speed"] for s in sigmas]
        steps = np.diff(speeds)
        holds = bool(speeds[-1] < speeds[0] and np.mean(steps <= 0) >= 0.75)
        claims.append({"claim": "the S-DDP speed (mean abs V over the horizon) shrinks as sigma grows (Fig. 6)",
                       "measured": "mean abs V: " + ", ".join(f"{s:g}: {v:.3f}" for s, v in zip(sigmas, speeds)),
                       "holds": holds})
    return claims


def _rel_diff(a, b):
    if a is None or b is None:
        return None
    return abs(a - b) / max(abs(b), 1e-300)


def _pct(d):
    return "n/a (diverged)" if d is None else f"{100 * d:.1f} % apart"


def _fmt(v):
    if v is None:
        return "n/a"
    return f"{v:.4g}" if v < 1e3 else f"{v:.3e}"


def claims_table(claims: list[dict]) -> str:
    lines = ["| claim | measured | holds |", "|---|---|---|"]
    lines += [f"| {c['claim']} | {c['measured']} | {'yes' if c['holds'] else 'NO'} |" for c in claims]
    return "\n".join(lines)


# --- the run --------------------------------------------------------------------------
def run_study(config: StudyConfig, out: Path, force: bool = False, progress: bool = True, figures: bool = True,
              log=print) -> dict:
    """Run (or resume) the study in ``out``; returns the summary dictionary."""
    from tqdm.auto import tqdm

    out = Path(out)
    start = time.perf_counter()
    prepare_directory(out, config, force)
    sigmas = list(config.sigmas)
    guess = initial_guess(config)
    bar = tqdm(total=1 + len(sigmas), desc="solves", unit="solve", disable=not progress)
    write = bar.write if progress else log
    ddp = solve_or_load(out, config, "ddp", 0.0, guess, log=write)
    bar.update()
    nominals = {}
    if 0.0 in sigmas:
        # With sigma = 0 the S-DDP iteration is the DDP iteration, step for step (the noise
        # columns vanish), so the DDP solution is reused instead of recomputed.
        nominals[0.0] = ddp
        save_solution(_solution_path(out, "sddp", 0.0), ddp)
    noisy = [s for s in sigmas if s != 0.0]
    nominals.update(solve_sweep_or_load(out, config, noisy, ddp.u if config.warm_start else guess, log=write))
    bar.update(len(sigmas))
    bar.close()
    cells = []
    total = 2 * len(sigmas) * config.rollouts
    bar = tqdm(total=total, desc="rollouts", unit="rollout", disable=not progress)
    for i, s in enumerate(sigmas):
        for algorithm, nominal in (("ddp", ddp), ("sddp", nominals[s])):
            done = [0]

            def tick(d, n, done=done):
                bar.update(d - done[0])
                done[0] = d

            cell = run_cell(out, config, s, i, algorithm, nominal, progress=tick)
            bar.update(config.rollouts - done[0])
            cells.append(cell)
            m, c = cell["metric"], cell["cost"]
            write(f"sigma={s:<4g} {algorithm:>4}: metric mean {_fmt(m['mean'])} std {_fmt(m['std'])} "
                  f"median {_fmt(m['median'])} | cost mean {_fmt(c['mean'])} | diverged {cell['diverged']}/{cell['rollouts']}")
    bar.close()
    claims = evaluate_claims(cells, config)
    config_json = json.loads((out / "config.json").read_text())
    summary = {"config": {**config_json["study"], "versions": config_json["versions"],
                          "horizon": config.horizon, "machine": platform.platform()},
               "cells": cells, "claims": claims}
    write_json(out / "summary.json", summary)
    write_rollouts_csv(out, cells)
    if figures:
        from . import plots
        plots.study_figures(out)
    summary["wall_seconds"] = time.perf_counter() - start
    log("\n" + claims_table(claims))
    return summary


def write_rollouts_csv(out: Path, cells: list[dict]) -> None:
    rows = ["sigma,algorithm,rollout,metric,cost,diverged"]
    for cell in cells:
        _, npz = _cell_paths(out, cell["sigma"], cell["algorithm"])
        with np.load(npz) as d:
            for r, (m, c, dv) in enumerate(zip(d["metric"], d["cost"], d["diverged"])):
                rows.append(f"{cell['sigma']:g},{cell['algorithm']},{r},{m!r},{c!r},{int(dv)}")
    _atomic(Path(out) / "rollouts.csv", lambda fh: fh.write(("\n".join(rows) + "\n").encode()))
