"""The §IV study: DDP versus S-DDP on the stochastic unicycle, with a resumable store.

A thin layer over the library: it builds the paper's problem (defaults from §IV and
docs/decisions.md), solves DDP once and S-DDP once per noise intensity, runs closed-loop
Monte Carlo with common random numbers, and writes plain files:

    DIR/manifest.json          the files this store wrote (``--force`` removes only those)
    DIR/config.json            every parameter, the seed and package versions
    DIR/solutions/*.npz        each nominal x, u, K (+ solve info)
    DIR/cells/*.json, *.npz    one finished (sigma, algorithm) cell each
    DIR/summary.json           config, cells, claims, paper_comparison (the paper's values beside
                               ours) and comparison (every rollout: capped means, paired differences)
    DIR/rollouts.csv           one row per rollout (ergodic_cost: eq. 21 with its weights; cost: eq. 22)
    DIR/fig*.png, fig*.pdf     Figs. 2-6 and fig_paper_vs_ours

Every file is written atomically (``store``), so a run killed at any point resumes from what
was finished. Solutions and cells are named by a hash of everything that produced them (the
configuration, sigma exactly, the algorithm, the code's versions), so a changed configuration
never finds an old file, even if ``config.json`` was deleted. A different configuration in a
used DIR is refused (``force``: its files are removed first). A lock keeps a second process out.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import platform
import time
from pathlib import Path

import numpy as np

from ..core.checks import ParameterError, choice, positive_float, positive_int
from ..core.compile_cache import enable_compile_cache
from ..core.resources import check_iterations, check_seed, check_work, estimate
from . import compare
from ..problems.basis import NORMALIZATIONS, FourierBasis
from ..problems.densities import Gaussian, values_on
from ..problems.dynamics import unicycle
from ..problems.problem import ErgodicProblem
from ..simulation.montecarlo import simulate, summarize
from ..solver.driver import solve, solve_many
from ..solver.results import Solution, load_solution
from .runs import mark_untracked, read_results
from ..io.store import RECOMPUTE, Folder, StoreError, check_fits, checked_path, digest, read_json, read_npz

PAPER_SIGMAS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """Parameters of the study; defaults are the paper's (§IV, docs/decisions.md)."""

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
    # The Fourier normaliser h_k: "area" (h_k = |M|) is the scale of the paper's numbers
    # (docs/decisions.md, "The Fourier normaliser"); the library's default is "orthonormal".
    normalization: str = "area"
    noise: str = "brownian"
    boundary: float = 100.0
    substeps: int = 1
    max_iterations: int = 1000
    tolerance: float = 1e-6
    # Initial guess (docs/decisions.md: u = 0 leaves V = 0, where the gradient in u1 vanishes):
    # constant u1 = 0.05 (a slow turn) and u2 = 0.1 (a slow acceleration).
    guess: tuple = (0.05, 0.1)
    warm_start: bool = False  # start S-DDP from the DDP solution instead of the guess

    def __post_init__(self):
        if not self.sigmas:
            raise ParameterError("sigmas", "need at least one noise intensity")
        if any(not s >= 0 or not math.isfinite(s) for s in self.sigmas):
            raise ParameterError("sigmas", f"each must be a finite number >= 0, got {list(self.sigmas)}")
        repeated = sorted({s for s in self.sigmas if list(self.sigmas).count(s) > 1})
        if repeated:  # each sigma is one cell of the study and one row of its claims
            raise ParameterError("sigmas", f"each noise intensity once, got {repeated[0]:g} more than once")
        if self.rollouts < 2:
            raise ParameterError("rollouts", f"need at least 2, got {self.rollouts}")
        check_iterations(self.max_iterations)
        positive_int(self.substeps, "substeps")
        positive_float(self.boundary, "boundary", allow_zero=True)  # also hashed into the cells' names
        check_seed(self.seed)
        steps = self.duration / self.dt if math.isfinite(self.dt) and self.dt > 0 else math.nan
        if not math.isfinite(steps) or abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
            raise ParameterError(
                "dt", f"must be > 0 and divide the duration {self.duration} into whole steps, got {self.dt}"
            )
        self._check_work()
        if not self.density_std > 0:
            raise ParameterError("density_std", f"must be > 0, got {self.density_std}")
        choice(self.normalization, "normalization", NORMALIZATIONS)

    def _check_work(self) -> None:
        """Refuse a study whose solves or Monte Carlo exceed the limits before any array is made:
        the horizon names dt, the simulated steps substeps, the solver's memory dt or K."""
        solver = dict(
            horizon=self.horizon,
            sensor_states=len(self.x0),
            controls=len(self.R),
            coefficients=(self.K + 1) ** len(self.density_mean),
        )
        check_work(estimate(**solver), {"steps": "dt", "per_step": "dt", "value_hessian": "K"})
        check_work(estimate(horizon=self.horizon, substeps=self.substeps), {"steps": "substeps"})

    @property
    def horizon(self) -> int:
        return int(round(self.duration / self.dt))

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


# the configuration fields the problem depends on (not sigma, rollouts, seeds or solver settings)
_PROBLEM_FIELDS = (
    "K",
    "weights",
    "normalization",
    "density_mean",
    "density_std",
    "noise",
    "q",
    "qf",
    "R",
    "x0",
    "dt",
    "horizon",
    "boundary",
)


def build_problem(config: StudyConfig, sigma: float) -> ErgodicProblem:
    key = tuple((name, _hashable(getattr(config, name))) for name in _PROBLEM_FIELDS)
    return _noise_free_problem(key).with_system(unicycle(sigma, noise_reading=config.noise))


def _hashable(value):
    return tuple(value) if isinstance(value, (list, tuple)) else value


@functools.lru_cache(maxsize=4)
def _noise_free_problem(key: tuple) -> ErgodicProblem:
    """The study's problem at sigma_s = 0, built (phi by quadrature) once per configuration:
    every solve and Monte Carlo cell of a run builds its sigma's problem from it."""
    c = dict(key)
    basis = FourierBasis([10.0, 10.0], c["K"], weights=c["weights"], normalization=c["normalization"])
    density = Gaussian(list(c["density_mean"]), np.eye(2) * c["density_std"] ** 2)
    return ErgodicProblem(
        unicycle(0.0, noise_reading=c["noise"]),
        basis,
        density,
        explored=(0, 1),
        q=c["q"],
        qf=c["qf"],
        R=np.diag(c["R"]),
        x0=list(c["x0"]),
        dt=c["dt"],
        horizon=c["horizon"],
        boundary=c["boundary"],
    )


def initial_guess(config: StudyConfig) -> np.ndarray:
    return np.tile(np.asarray(config.guess, dtype=np.float64), (config.horizon, 1))


# --- the store ------------------------------------------------------------------------
def versions() -> dict:
    import jax
    import matplotlib
    from .. import __version__

    return {
        "ergodic_sddp": __version__,
        "jax": jax.__version__,
        "numpy": np.__version__,
        "matplotlib": matplotlib.__version__,
        "python": platform.python_version(),
    }


def code_versions() -> dict:
    """The versions that can change a number (not matplotlib's, not Python's)."""
    v = versions()
    return {k: v[k] for k in ("ergodic_sddp", "jax", "numpy")}


class ConfigMismatch(RuntimeError):
    pass


def prepare_directory(out: Path, config: StudyConfig, force: bool) -> Folder:
    """Open (and lock) the study store ``out``: new, empty, or one this study wrote.

    A store holding another configuration is refused, or with ``force`` emptied of the files
    its manifest lists (nothing else). A folder that is not a study store is always refused."""
    folder = Folder.open(out, "study", label="--out")
    try:
        cfg = {"study": config.to_json(), "versions": versions()}
        old = read_json(folder.path / "config.json") if folder.has("config.json") else None
        if old is not None and old.get("study") != cfg["study"]:
            if not force:
                changed = sorted(k for k in cfg["study"] if old.get("study", {}).get(k) != cfg["study"][k])
                raise ConfigMismatch(
                    f"{out} holds results of a different configuration (differs in: {', '.join(changed)}); "
                    "use another --out or pass --force to discard them"
                )
            folder.remove_all()
        folder.write_json("config.json", cfg)
        folder.subfolder("cells")  # a real folder of ours: a link in its place is refused before any work
        folder.adopt(mark_untracked(folder.path))
    except BaseException:
        folder.close()
        raise
    return folder


def _tag(sigma: float) -> str:
    """A readable, exact name for sigma: 0.3 -> 0p3, 0.30001 -> 0p30001 (repr round-trips)."""
    return repr(float(sigma)).replace(".", "p").replace("-", "m").replace("+", "")


# Configuration fields that only the Monte Carlo reads: a solve does not depend on them.
_MONTE_CARLO_FIELDS = ("sigmas", "rollouts", "seed", "substeps")


def _solution_key(config: StudyConfig, algorithm: str, sigma: float | None) -> str:
    fields = {k: v for k, v in config.to_json().items() if k not in _MONTE_CARLO_FIELDS}
    return digest({"config": fields, "algorithm": algorithm, "sigma": sigma, "versions": code_versions()})


def _solution_name(config: StudyConfig, algorithm: str, sigma: float | None) -> str:
    """Named by what produced it, so a changed configuration never finds an old file."""
    stem = "ddp" if algorithm == "ddp" else f"sddp_sigma{_tag(sigma)}"
    return f"solutions/{stem}_{_solution_key(config, algorithm, sigma)}.npz"


# --- solves ---------------------------------------------------------------------------
# What a solution file keeps of a Solution (the iteration history stays out).
def _load_solution(path: Path) -> Solution:
    """A stored solution; a damaged file is a one-line StoreError (advice: delete it to recompute)."""
    try:
        return load_solution(path)
    except ValueError as exc:
        raise StoreError(str(exc), RECOMPUTE) from None


def solve_or_load(
    folder: Folder, config: StudyConfig, algorithm: str, sigma: float, u_init, log=print, callback=None
) -> Solution:
    name = _solution_name(config, algorithm, sigma if algorithm == "sddp" else None)
    if folder.has(name):
        sol = _load_solution(folder.path / name)
        log(_solved_line("DDP" if algorithm == "ddp" else f"S-DDP sigma={sigma:g}", sol, "read from an earlier run"))
        return sol
    problem = build_problem(config, sigma)
    sol = solve(
        problem,
        u_init,
        method=algorithm,
        max_iterations=config.max_iterations,
        tolerance=config.tolerance,
        callback=callback,
    )
    sol.save(folder.file(name))
    log(_solved_line("DDP" if algorithm == "ddp" else f"S-DDP sigma={sigma:g}", sol))
    return sol


def _solved_line(label: str, sol: Solution, source: str | None = None) -> str:
    """``solved LABEL: ...``; ``source``: where a solution that was not solved now came from."""
    how = (
        f"{sol.iterations} iterations, {sol.solve_seconds:.1f} s"
        if source is None
        else f"{sol.iterations} iterations, {source}"
    )
    return f"solved {label}: {how}, cost {sol.cost:.4f}, expected {sol.expected_cost:.4f} ({sol.status})"


def _sddp_solves(folder: Folder, config: StudyConfig, sigmas: list, u_init, log, done=lambda: None) -> dict:
    """The S-DDP solution of each sigma: read where the folder has it, else solved (all together,
    :func:`~ergodic_sddp.solve_many`) and saved as each one ends; ``done()`` after each."""
    names = {s: _solution_name(config, "sddp", s) for s in sigmas}
    found = {s: _load_solution(folder.path / names[s]) for s in sigmas if folder.has(names[s])}
    todo = [s for s in sigmas if s not in found]
    for s, sol in found.items():
        done()
        log(_solved_line(f"S-DDP sigma={s:g}", sol, "read from an earlier run"))

    def save(i, sol):
        found[todo[i]] = sol
        sol.save(folder.file(names[todo[i]]))
        done()
        log(_solved_line(f"S-DDP sigma={todo[i]:g}", sol))

    if todo:
        solve_many(
            [build_problem(config, s) for s in todo],
            [u_init] * len(todo),
            method="sddp",
            on_solved=save,
            max_iterations=config.max_iterations,
            tolerance=config.tolerance,
        )
    return found


# --- cells ----------------------------------------------------------------------------
# Format 2: the weighted term of eq. (21) is stored as "ergodic_cost" (format 1 called it "metric");
# a format-1 cell is recomputed rather than read, so a cell never holds a number under the wrong name.
CELL_FORMAT = 2


def _cell_names(config: StudyConfig, sigma: float, seed: int, algorithm: str):
    """A cell is named by a hash of everything that produced it: the configuration, sigma
    exactly, the seed it used, the algorithm, the code's versions and the cell format."""
    fields = {k: v for k, v in config.to_json().items() if k != "sigmas"}
    key = digest(
        {
            "config": fields,
            "sigma": sigma,
            "seed": seed,
            "algorithm": algorithm,
            "versions": code_versions(),
            "format": CELL_FORMAT,
        }
    )
    stem = f"cells/sigma{_tag(sigma)}_{algorithm}_{key}"
    return f"{stem}.json", f"{stem}.npz"


def nominal_stats(problem: ErgodicProblem, nominal: Solution) -> dict:
    ergodic = problem.ergodic_cost_along(nominal.x)
    control = 0.5 * problem.dt * np.einsum("ki,ij,kj->", nominal.u, np.asarray(problem.R), nominal.u)
    speed = np.abs(nominal.x[:, 2])
    return {
        "ergodic_cost": float(ergodic),
        "ergodic_metric": problem.ergodic_metric_along(nominal.x),
        "cost": float(ergodic + control),
        "max_speed": float(speed.max()),
        "mean_speed": float(speed.mean()),
        "iterations": nominal.iterations,
        "converged": nominal.converged,
        "status": nominal.status,
        "solve_seconds": nominal.solve_seconds,
    }


def noise_seed(seed: int, sigma: float) -> int:
    """The Monte Carlo seed of one noise intensity, keyed by the value of sigma (its float64
    bits), not by its place in ``sigmas``: adding or reordering intensities leaves the noise
    of the others unchanged. Both algorithms at one sigma share it (common random numbers)."""
    bits = int(np.float64(float(sigma) + 0.0).view(np.uint64))  # + 0.0 turns -0.0 into 0.0
    state = np.random.SeedSequence([int(seed), bits & 0xFFFFFFFF, bits >> 32]).generate_state(1)[0]
    return int(state) & 0x7FFFFFFF


def run_cell(
    folder: Folder, config: StudyConfig, sigma: float, algorithm: str, nominal: Solution, progress=None
) -> dict:
    seed = noise_seed(config.seed, sigma)
    json_name, npz_name = _cell_names(config, sigma, seed, algorithm)
    if folder.has(json_name) and folder.has(npz_name):
        read_npz(folder.path / npz_name, ("ergodic_cost", "cost", "diverged"))  # a damaged file is reported here
        return read_json(folder.path / json_name)
    problem = build_problem(config, sigma)
    mc = simulate(
        problem,
        nominal,
        config.rollouts,
        seed=seed,
        feedback="states",
        substeps=config.substeps,
        store_states=False,
        batch_size=min(config.rollouts, 1000),
        progress=progress,
    )
    ergodic = mc.terms["ergodic_cost"]
    cost = ergodic + mc.terms["control"]  # eq. (22): ergodic cost (21) + control cost
    folder.write_npz(npz_name, ergodic_cost=ergodic, cost=cost, diverged=mc.diverged)
    cell = {
        "sigma": sigma,
        "algorithm": algorithm,
        "rollouts": config.rollouts,
        "seed": seed,
        "file": npz_name,
        "diverged": int(mc.diverged.sum()),
        "ergodic_cost": _stats(ergodic),
        "cost": _stats(cost),
        "expected_cost": nominal.expected_cost,
        "nominal": nominal_stats(problem, nominal),
    }
    folder.write_json(json_name, cell)
    return cell


def _stats(values) -> dict:
    s = summarize(values)
    return {k: s[k] for k in ("mean", "std", "q1", "median", "q3")}


# --- claims ---------------------------------------------------------------------------
SIMILAR_LOW_NOISE = 0.25  # "similar": S-DDP and DDP mean ergodic costs within 25 % of each other


def evaluate_claims(
    cells: list[dict], config: StudyConfig, comparisons: list[dict] = (), paper: list[dict] = ()
) -> list[dict]:
    by = {(c["sigma"], c["algorithm"]): c for c in cells}
    sigmas = sorted(config.sigmas)
    claims = []
    for row in paper:
        claims.append(
            {
                "claim": f"the {row['quantity']} at sigma = {row['sigma']:g} is the paper's ≈ {row['paper']:g} "
                f"({row['source']}) within {compare.PAPER_TOLERANCE:.0%}",
                "measured": f"DDP {_fmt(row['ours']['ddp'])}, S-DDP {_fmt(row['ours']['sddp'])}",
                "holds": row["within_tolerance"],
            }
        )
    low = [s for s in sigmas if s <= 0.1 + 1e-12]
    # the median's claim is reported beside (not instead of) the mean's: a few rollouts that nearly
    # diverge dominate the means of heavy-tailed costs
    for stat in ("mean", "median") if low else ():
        diffs = [_rel_diff(by[(s, "sddp")]["ergodic_cost"][stat], by[(s, "ddp")]["ergodic_cost"][stat]) for s in low]
        claims.append(
            {
                "claim": f"similar DDP and S-DDP {stat} ergodic cost at sigma <= 0.1 (within {SIMILAR_LOW_NOISE:.0%})",
                "measured": ", ".join(f"sigma={s:g}: {_pct(d)}" for s, d in zip(low, diffs)),
                "holds": all(d is not None and d <= SIMILAR_LOW_NOISE for d in diffs),
            }
        )
    high = [s for s in sigmas if s >= 0.4 - 1e-12]
    for quantity in compare.QUANTITIES:
        for stat, word in (("mean", "mean"), ("std", "variance")):
            if not high:
                continue
            pairs = [(s, by[(s, "sddp")][quantity][stat], by[(s, "ddp")][quantity][stat]) for s in high]
            holds = all(a is not None and b is not None and a < b for _, a, b in pairs)
            name = compare.QUANTITY_NAMES[quantity]
            claims.append(
                {
                    "claim": f"S-DDP has a lower {word} of the {name} at sigma >= 0.4",
                    # the variance's order is the standard deviation's, which the cells table prints
                    "measured": "; ".join(
                        f"sigma={s:g}: {'' if stat == 'mean' else 'std '}S-DDP {_fmt(a)} vs DDP {_fmt(b)}"
                        for s, a, b in pairs
                    ),
                    "holds": holds,
                }
            )
    claims += _unconditional_claims([c for c in comparisons if c["sigma"] >= 0.4 - 1e-12])
    if len(sigmas) >= 2:
        speeds = [by[(s, "sddp")]["nominal"]["mean_speed"] for s in sigmas]
        steps = np.diff(speeds)
        holds = bool(speeds[-1] < speeds[0] and np.mean(steps <= 0) >= 0.75)
        claims.append(
            {
                "claim": "the S-DDP speed (mean abs V over the horizon) shrinks as sigma grows (Fig. 6)",
                "measured": "mean abs V: " + ", ".join(f"{s:g}: {v:.3f}" for s, v in zip(sigmas, speeds)),
                "holds": holds,
            }
        )
    return claims


def _unconditional_claims(high: list[dict]) -> list[dict]:
    """The high-noise claims on every rollout (compare.py): capped means and paired differences."""
    claims = []
    for quantity in compare.QUANTITIES if high else ():
        name = compare.QUANTITY_NAMES[quantity]
        pairs = [(c["sigma"], c["sddp"][quantity]["mean_capped"], c["ddp"][quantity]["mean_capped"]) for c in high]
        claims.append(
            {
                "claim": f"S-DDP has a lower mean of the {name} at sigma >= 0.4, diverged rollouts counted at the cap",
                "measured": "; ".join(f"sigma={s:g}: S-DDP {_fmt(a)} vs DDP {_fmt(b)}" for s, a, b in pairs),
                "holds": all(a is not None and b is not None and a < b for _, a, b in pairs),
            }
        )
        paired = [(c["sigma"], c["paired"][quantity]) for c in high]
        claims.append(
            {
                "claim": f"paired on the same noise, S-DDP - DDP of the {name} is < 0 at sigma >= 0.4 "
                "(95 % interval below 0)",
                "measured": "; ".join(
                    f"sigma={s:g}: {_fmt(p['mean'])} [{_fmt(p['ci95'][0])}, {_fmt(p['ci95'][1])}]" for s, p in paired
                ),
                "holds": all(p["ci95"][1] is not None and p["ci95"][1] < 0 for _, p in paired),
            }
        )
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
    return f"{v:.4g}" if abs(v) < 1e3 else f"{v:.3e}"


def claims_table(claims: list[dict]) -> str:
    lines = ["| claim | measured | holds |", "|---|---|---|"]
    lines += [f"| {c['claim']} | {c['measured']} | {'yes' if c['holds'] else 'NO'} |" for c in claims]
    return "\n".join(lines)


def claims_verdict(claims: list[dict]) -> str:
    """One line under the claims table: how many hold, and the ones that do not."""
    failed = [c["claim"] for c in claims if not c["holds"]]
    line = f"{len(claims) - len(failed)} of {len(claims)} claims hold"
    if not failed:
        return line
    return line + "; not: " + "; ".join(failed) + ' (docs/paper-study.md says why)'


# --- the run --------------------------------------------------------------------------
def check_resources(config: StudyConfig, out: Path) -> None:
    """Refuse, before any work, a study whose rollouts would not fit in memory or on disk.

    Per rollout and cell: ~250 bytes of memory while a cell runs (per-rollout terms, their
    concatenation and the sorted copies of the statistics), 16 bytes per cell kept for the
    figures, and ~80 bytes of disk (17 in the cell file, ~60 in rollouts.csv)."""
    cells = 2 * len(config.sigmas)
    check_fits(
        "--rollouts", memory=config.rollouts * (250 + 16 * cells) + 200e6, disk=config.rollouts * cells * 80, folder=out
    )


def run_study(
    config: StudyConfig, out: Path, force: bool = False, progress: bool = True, figures: bool = True, log=print
) -> dict:
    """Run (or resume) the study in ``out``; returns the summary dictionary (with the persistent
    compilation cache on, :mod:`~ergodic_sddp.core.compile_cache`)."""
    enable_compile_cache()
    check_resources(config, out)
    with prepare_directory(out, config, force) as folder:
        return _run(folder, config, progress, figures, log)


def _run(folder: Folder, config: StudyConfig, progress: bool, figures: bool, log) -> dict:
    from tqdm.auto import tqdm

    start = time.perf_counter()
    sigmas = list(config.sigmas)
    guess = initial_guess(config)
    bar = tqdm(total=1 + len(sigmas), desc="solves", unit="solve", disable=not progress)
    write = bar.write if progress else log
    # per-iteration progress on the solves bar: iteration, cost, mu, step of the solve under way
    iteration = (
        (
            lambda r: bar.set_postfix(
                it=int(r.iteration),
                cost=f"{float(r.cost):.5g}",
                mu=f"{float(r.regularization):.1e}",
                step=f"{float(r.step):.3g}",
            )
        )
        if progress
        else None
    )
    ddp = solve_or_load(folder, config, "ddp", 0.0, guess, log=write, callback=iteration)
    bar.update()
    nominals = {}
    if 0.0 in sigmas:
        # With sigma = 0 the S-DDP iteration is the DDP iteration, step for step (the noise
        # columns vanish), so the DDP solution is reused instead of recomputed.
        nominals[0.0] = ddp
        ddp.save(folder.file(_solution_name(config, "sddp", 0.0)))
        write(_solved_line("S-DDP sigma=0", ddp, "DDP's solution (at sigma = 0 S-DDP iterates as DDP does)"))
    # One solve per sigma, each saved in its own file as soon as it ends (solve_many solves them on
    # every CPU core at once: docs/decisions.md, "A batch of solves on the CPU runs in threads").
    bar.update(1 if 0.0 in sigmas else 0)
    if progress:  # the S-DDP solves run together (no one iteration to show): say what runs
        bar.set_postfix_str(f"S-DDP for sigma_s = {', '.join(f'{x:g}' for x in sigmas if x != 0.0)}")
    nominals.update(
        _sddp_solves(
            folder,
            config,
            [s for s in sigmas if s != 0.0],
            ddp.u if config.warm_start else guess,
            write,
            done=bar.update,
        )
    )
    bar.close()
    cells = []
    total = 2 * len(sigmas) * config.rollouts
    bar = tqdm(total=total, desc="rollouts", unit="rollout", disable=not progress)
    for s in sigmas:
        for algorithm, nominal in (("ddp", ddp), ("sddp", nominals[s])):
            done = [0]

            def tick(d, n, done=done):
                bar.update(d - done[0])
                done[0] = d

            cell = run_cell(folder, config, s, algorithm, nominal, progress=tick)
            bar.update(config.rollouts - done[0])
            cells.append(cell)
            m, c = cell["ergodic_cost"], cell["cost"]
            write(
                f"sigma={s:<4g} {algorithm:>4}: ergodic cost mean {_fmt(m['mean'])} std {_fmt(m['std'])} "
                f"median {_fmt(m['median'])} | cost mean {_fmt(c['mean'])} | diverged {cell['diverged']}/{cell['rollouts']}"
            )
    bar.close()
    comparisons = [compare.compare_sigma(s, cell_values(folder.path, cells, s)) for s in sigmas]
    paper = compare.paper_comparison(cells)
    claims = evaluate_claims(cells, config, comparisons, paper)
    config_json = read_json(folder.path / "config.json")
    summary = {
        "config": {
            **config_json["study"],
            "versions": config_json["versions"],
            "horizon": config.horizon,
            "machine": platform.platform(),
        },
        "cells": cells,
        "claims": claims,
        "paper_comparison": paper,
        "comparison": {"note": CAP_NOTE, "sigmas": comparisons},
        "nominals": {repr(float(s)): _solution_name(config, "sddp", s) for s in sigmas},
        "solves": solve_records(ddp, nominals),
    }
    folder.write_json("summary.json", summary)
    write_rollouts_csv(folder, cells)
    if figures:
        _draw(folder)
    summary["wall_seconds"] = time.perf_counter() - start
    log(
        "\nThe paper's numbers beside ours (docs/decisions.md, \"The Fourier normaliser\"):\n"
        + (compare.paper_table(paper) if paper else "(sigma_s = 0 was not run: nothing to compare)")
    )
    log(f"\nDDP and S-DDP on the same rollouts ({CAP_NOTE}):\n" + compare.paired_table(comparisons))
    differs = sorted(f.name for f in dataclasses.fields(config) if getattr(config, f.name) != f.default)
    note = f" (this run's {', '.join(differs)} are not the study's: docs/paper-study.md is the full run)"
    log("\n" + claims_table(claims) + "\n" + claims_verdict(claims) + (note if differs else ""))
    return summary


def solve_records(ddp: Solution, nominals: dict) -> list[dict]:
    """One entry per solve (DDP, then S-DDP per sigma): did it converge, and why it stopped."""
    entries = [("ddp", None, ddp)] + [("sddp", s, sol) for s, sol in sorted(nominals.items())]
    return [
        {
            "algorithm": a,
            "sigma": s,
            "converged": bool(sol.converged),
            "status": str(sol.status),
            "iterations": int(sol.iterations),
        }
        for a, s, sol in entries
    ]


CAP_NOTE = (
    "means over all rollouts, a diverged rollout counted at the cap = the worst finite value at that "
    "sigma_s (either algorithm); medians count diverged rollouts as +inf; S-DDP - DDP is paired per "
    "rollout on common random numbers, 95 % interval by the normal approximation"
)


def cell_values(out: Path, cells: list[dict], sigma: float) -> dict:
    """Per-rollout ergodic cost and cost of both algorithms at ``sigma``, read from the cell files of
    the study store ``out`` (``cells``: the summary's cells)."""
    values = {}
    for cell in cells:
        if cell["sigma"] == sigma and cell["algorithm"] in compare.ALGORITHMS:
            d = read_results(checked_path(out, cell["file"], "dir"), compare.QUANTITIES)
            for q in compare.QUANTITIES:
                values[(cell["algorithm"], q)] = d[q]
    return values


def write_rollouts_csv(folder: Folder, cells: list[dict]) -> None:
    """One row per rollout, plain decimal numbers (``repr`` of a Python float reads back exactly),
    written cell by cell so that memory does not grow with the number of rows."""

    def write(fh):
        fh.write(b"sigma,algorithm,rollout,ergodic_cost,cost,diverged\n")
        for cell in cells:
            d = read_results(folder.path_of(cell["file"]), ("ergodic_cost", "cost", "diverged"))
            label = f"{float(cell['sigma']):g},{cell['algorithm']}"
            fh.write(
                "".join(
                    f"{label},{r},{float(m)!r},{float(c)!r},{int(dv)}\n"
                    for r, (m, c, dv) in enumerate(
                        zip(d["ergodic_cost"].tolist(), d["cost"].tolist(), d["diverged"].tolist())
                    )
                ).encode()
            )

    folder.write_with("rollouts.csv", write)


# --- figures --------------------------------------------------------------------------
REDO_STUDY = "delete the folder, then rerun `ergodic-sddp reproduce` with the same options to recompute it"


def _study_summary(path: Path) -> tuple[dict, StudyConfig]:
    """A study's summary.json and its configuration, checked before anything is drawn: a folder of
    another command under a study's manifest, or an edited summary, is one line naming the field."""
    summary = read_json(path)
    bad = lambda field, why: StoreError(f"{path}: {field}: {why}", REDO_STUDY)
    if not isinstance(summary, dict) or not isinstance(summary.get("config"), dict):
        raise bad("config", "missing: not the summary of a study (the folder's manifest says `reproduce` wrote it)")
    cells, nominals = summary.get("cells"), summary.get("nominals")
    if not isinstance(cells, list) or not all(
        isinstance(c, dict)
        and isinstance(c.get("file"), str)
        and c.get("algorithm") in ("ddp", "sddp")
        and isinstance(c.get("sigma"), (int, float))
        and not isinstance(c.get("sigma"), bool)
        for c in cells
    ):
        raise bad("cells", "expected a list of cells, each with its file, sigma and algorithm")
    if not isinstance(nominals, dict) or not all(isinstance(v, str) for v in nominals.values()):
        raise bad("nominals", "expected {sigma: solution file}")
    fields = set(StudyConfig.__dataclass_fields__)
    try:
        [float(s) for s in nominals]
        config = StudyConfig(
            **{k: tuple(v) if isinstance(v, list) else v for k, v in summary["config"].items() if k in fields}
        )
    except (TypeError, ValueError) as exc:
        raise bad("config", str(exc).splitlines()[0] if str(exc) else type(exc).__name__) from None
    return summary, config


def draw_figures(out: Path) -> list[Path]:
    """Redraw Figs. 2-6 of a finished study store from its files (``ergodic-sddp plot``)."""
    with Folder.open(out, "study", label="dir", create=False) as folder:
        return _draw(folder)


def _draw(folder: Folder) -> list[Path]:
    from . import plots

    if not folder.has("summary.json"):
        raise StoreError(f"dir: {folder.path} holds no finished study (no summary.json); run reproduce first")
    summary, config = _study_summary(folder.path / "summary.json")
    ergodic, cost = {}, {}
    for c in summary["cells"]:
        d = read_results(folder.path_of(c["file"]), ("ergodic_cost", "cost"))
        ergodic[(c["sigma"], c["algorithm"])], cost[(c["sigma"], c["algorithm"])] = d["ergodic_cost"], d["cost"]
    nominal_x = {float(s): _load_solution(folder.path_of(name)).x for s, name in summary["nominals"].items()}
    problem = build_problem(config, 0.0)
    t = np.arange(config.horizon + 1) * config.dt
    written = plots.study_figures(
        folder.path,
        ergodic,
        cost,
        nominal_x,
        t,
        lambda points: values_on(problem.density, points),
        np.asarray(problem.basis.lengths),
        config.density_mean,
        config.density_std,
        paper_comparison=summary.get("paper_comparison"),
    )
    folder.adopt(*written)
    return written
