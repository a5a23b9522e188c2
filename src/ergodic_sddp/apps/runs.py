"""One user problem end to end: solve, optional Monte Carlo, files and figures in a folder.

Written by ``ergodic-sddp solve FILE --out DIR``:

    DIR/manifest.json     the files of the current result set (see ``store``)
    DIR/problem.toml      a copy of the problem file, for the record (never read back)
    DIR/solution.npz      every field of the Solution (es.load_solution reads it) and t (N+1,)
    DIR/summary.json      (numbers that are not finite are null) cost, expected cost, ergodic_cost (eq. 21),
                          ergodic_metric (eq. 14), iterations,
                          converged, status, timings (+ Monte Carlo)
    DIR/figure.json, DIR/density.npz   what the figures need, as data: domain, explored
                          coordinates, and the density on a grid over the first two of them
    DIR/path.png|pdf      the path over the density
    DIR/histories.png|pdf the state and control histories
    DIR/rollouts.npz, DIR/rollouts.png|pdf   with --rollouts: per-rollout ergodic_cost/cost and sampled paths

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

from . import coverage, plots
from ..problems.basis import FourierBasis
from ..problems.densities import values_on
from ..simulation.montecarlo import simulate
from ..solver.driver import SolveInterrupted, solve
from ..solver.results import Status
from ..core.checks import ParameterError
from ..core.resources import check_frames, check_rollouts
from ..io.store import (
    Folder,
    StoreError,
    checked_path,
    copy_file,
    read_json,
    read_npz,
    write_json,
    write_npz,
    write_text,
)

N_PATHS = 50  # sampled closed-loop paths kept for the figure
MAX_COVERAGE_DIM = 3  # the coverage report's grid is 4^d cells and more: a 2-D or 3-D map
# Files written before issue 20 called the weighted ergodic term of eq. (21) "metric".
OLD_NAMES = {"ergodic_cost": "metric"}


# Every results folder carries this .gitignore, so git leaves a folder written inside a clone alone.
GITIGNORE = "# written by ergodic-sddp: results are not for version control (delete this file to track them)\n*\n"


# --- the commands that read one TOML file and write a folder (solve, search) ----------------
def output_folder(file: Path, out: Path | None, what: str) -> Path:
    """The folder a command writes for ``file``: ``out``, or FILE's name without .toml. Refused (one
    line): a file not ending in .toml, and a folder that holds the file (writing it would replace
    the user's input)."""
    if file.suffix != ".toml":
        raise ValueError(f"file: expected a {what} file ending in .toml, got {file}")
    out = out or file.with_suffix("")
    if file.resolve().parent == out.resolve() or out.resolve() in file.resolve().parents:
        raise ValueError(f"--out: {out} holds the {what} file {file}; choose a folder beside it")
    return out


def mark_untracked(folder: Path) -> Path:
    """Write ``folder/.gitignore`` (``GITIGNORE``); returns its path."""
    path = Path(folder) / ".gitignore"
    write_text(path, GITIGNORE)
    return path


def read_results(path: Path, keys) -> dict:
    """``keys`` of a results ``.npz`` (``read_npz``), also from a file that has a key's old name."""
    try:
        return read_npz(path, keys)
    except StoreError as first:
        old = [OLD_NAMES.get(k, k) for k in keys]
        if old == list(keys):
            raise
        try:
            d = read_npz(path, old)
        except StoreError:
            raise first from None  # damaged, or lacking under both names: the first message says which
    return {k: d[o] for k, o in zip(keys, old)}


def renamed_summary(summary: dict) -> dict:
    """A solve's summary.json under today's names (older ones: "metric" for the ergodic cost)."""
    s = dict(summary)
    for old_holder in [s] + [s[k] for k in ("monte_carlo", "receding_horizon") if isinstance(s.get(k), dict)]:
        if "metric" in old_holder and "ergodic_cost" not in old_holder:
            old_holder["ergodic_cost"] = old_holder.pop("metric")
    return s


def check_resources(loaded, rollouts: int) -> None:
    """Refuse, before any work, a Monte Carlo that would not fit in memory (:func:`sizes.check_rollouts`:
    the drawn paths' states are kept, and a receding-horizon run keeps every rollout's)."""
    if not rollouts:
        return
    prob = loaded.problem
    receding = bool(loaded.receding and "replan_every" in loaded.receding)
    check_rollouts(
        rollouts, prob.horizon, prob.state_dim, prob.control_dim, keep_states=N_PATHS + (rollouts if receding else 0)
    )


def unconverged_warnings(summary: dict, limit: str) -> list[str]:
    """A warning line per solve in ``summary`` (a study's ``solves``, or one solve's summary) that
    did not converge; ``limit``: the setting that raises its iteration limit, in the user's terms."""
    solves = summary.get("solves", [summary] if "converged" in summary else [])
    # more iterations help only a solve that ran out of them (the status then starts with the limit)
    advice = lambda e: (
        (f"raise {limit}, or " if str(e["status"]).startswith("max_iterations=") else "")
        + "see docs/getting-started.md, \"How a solve ends\""
    )
    return [
        f"warning: {_solve_label(e)} did not converge ({e['status']}, {e['iterations']} iterations): its "
        f"numbers are those of its last iterate ({advice(e)})"
        for e in solves
        if not e["converged"]
    ]


def _solve_label(entry: dict) -> str:
    if "algorithm" not in entry:
        return f"the {plots.LABELS.get(entry.get('method'), '')} solve".replace("  ", " ")
    return "DDP" if entry["algorithm"] == "ddp" else f"S-DDP at sigma = {entry['sigma']:g}"


# The closed loop "disagrees with the prediction" when its median cost is this many times the solve's
# expected cost, or when more than this share of rollouts diverged. The median, because the prediction
# is local: a few rollouts far out (the paper's problem at sigma_s = 0.4: mean 4.3x, median 1.03x) say
# less about the plan than the middle of the distribution does.
FAR_FROM_PREDICTION = 2.0
DIVERGED_SHARE = 0.05


def prediction_check(method: str, expected: float, stats: dict) -> tuple[dict, str | None]:
    """The closed loop's cost against the solve's expected cost: ({"mean_over_expected",
    "median_over_expected"}, the warning (without "warning: ") or None). ``stats``: summary.json's monte_carlo "cost"
    (``summarize``: the mean over finite rollouts, the median counting diverged ones as +inf)."""
    ratio = lambda v: None if v is None or not np.isfinite(expected) or expected <= 0 else v / expected
    ratios = {"mean_over_expected": ratio(stats["mean"]), "median_over_expected": ratio(stats["median"])}
    total = stats["finite"] + stats["diverged"]
    median = ratios["median_over_expected"]
    far = stats["median"] is None or (median is not None and median > FAR_FROM_PREDICTION)
    if not far and stats["diverged"] <= DIVERGED_SHARE * total:
        return ratios, None
    how = (
        f"infinite (more than half of the rollouts diverged) against the expected cost {expected:.4g}"
        if stats["median"] is None
        else f"{stats['median']:.4g}, {median:.3g} times the expected cost {expected:.4g}"
    )
    why = (
        "DDP plans without the noise (its expected cost is the noise-free one): --method sddp plans for it"
        if method == "ddp"
        else "the expected cost is the plan's local, second-order model of the noise, and the noisy paths "
        "leave the region where it holds: a smaller horizon.dt (the gains then act more often) or a lower "
        "noise.sigma brings them closer"
    )
    return ratios, (
        f"the closed loop disagrees with the solve's prediction: its median cost is {how}, "
        f"{stats['diverged']} of {total} rollouts diverged; {why} "
        '(docs/getting-started.md, "When the closed loop disagrees with the prediction")'
    )


def metric_line(stats) -> str:
    """The ergodic-cost statistics of a Monte Carlo (``summarize``) in words: the mean is over the
    finite rollouts, the median counts diverged ones as +inf (None when more than half diverged)."""
    show = lambda v, missing: missing if v is None else f"{v:.4g}"
    return (
        f"ergodic cost mean {show(stats['mean'], 'n/a (none finite)')} (finite rollouts), "
        f"median {show(stats['median'], 'inf')} (diverged as +inf)"
    )


def solve_to_directory(
    loaded,
    out: Path,
    rollouts: int = 0,
    seed: int = 0,
    log=print,
    callback=None,
    guess=None,
    record=None,
    rollout_progress=None,
) -> dict:
    """Solve ``loaded`` and replace the result set in ``out`` with the new one, completely.
    ``guess``: (N, p) initial input (default: the file's ``solver.guess``); ``record``: entries
    added to summary.json (how the run was started: overrides, warm start); ``rollout_progress``:
    ``callable(done, total)`` as the Monte Carlo's batches finish."""
    check_resources(loaded, rollouts)
    source = "solver.guess" if guess is None else "--warm-start"  # where the initial input came from
    guess = loaded.initial_guess() if guess is None else guess
    with Folder.open(out, "solve", label="--out") as folder:
        folder.adopt(mark_untracked(folder.path))  # out of git from the start, also if the solve fails
        with folder.staging() as stage:
            summary = _solve_into(
                stage, loaded, rollouts, seed, log, callback, (guess, source), record or {}, rollout_progress
            )
            folder.switch(stage)
    return summary


def warm_start_guess(folder: Path, loaded) -> np.ndarray:
    """The nominal input u of an earlier solve folder's solution.npz, checked against ``loaded``:
    the whole file as :func:`~ergodic_sddp.load_solution` checks it (as ``plot`` does), then u's
    shape against the problem."""
    from ..solver.results import load_solution

    if not Path(folder).is_dir():
        what = "does not exist" if not Path(folder).exists() else "is not a folder"
        raise StoreError(f"--warm-start: {folder} {what} (give a folder written by `solve`)")
    path = checked_path(folder, "solution.npz", "--warm-start")
    try:
        u = load_solution(path).u
    except FileNotFoundError:
        raise StoreError(f"--warm-start: {path} does not exist (give a folder written by `solve`)") from None
    except ValueError as exc:  # it names the file and the field
        raise StoreError(f"--warm-start: {exc}") from None
    want = (loaded.problem.horizon, loaded.problem.control_dim)
    if u.shape != want:
        raise StoreError(
            f"--warm-start: the input u in {path} has shape {u.shape}; this problem needs {want} "
            "(horizon T / dt steps, one column per input)"
        )
    return u


def _solve_into(
    stage: Path, loaded, rollouts: int, seed: int, log, callback, start, record, rollout_progress=None
) -> dict:
    """The result set of one solve in ``stage``; ``start``: (initial input, the setting it came from)."""
    guess, source = start
    mark_untracked(stage)
    if loaded.path is not None:
        copy_file(loaded.path, stage / "problem.toml")
    prob, method = loaded.problem, loaded.method
    t = time.perf_counter()
    try:
        sol = solve(prob, guess, method=method, options=loaded.options, callback=callback)
    except SolveInterrupted as exc:  # Ctrl-C: the best iterate so far becomes the (partial) result
        sol = exc.solution
        rollouts = 0  # no Monte Carlo of a partial solution
        draw = False  # nor figures: a stop must end within seconds (ergodic_sddp_entry); `plot` draws them
    else:
        draw = True
    _refuse_unusable(sol, source)
    wall = time.perf_counter() - t
    times = np.arange(prob.horizon + 1) * prob.dt
    sol.save(stage / "solution.npz", t=times)  # every field of the Solution, plus the time grid
    _write_figure_data(stage, loaded, method)
    summary = {
        **record,
        "method": method,
        "cost": sol.cost,
        "expected_cost": sol.expected_cost,
        "ergodic_cost": prob.ergodic_cost_along(sol.x),
        "ergodic_metric": prob.ergodic_metric_along(sol.x),
        "iterations": sol.iterations,
        "converged": sol.converged,
        "status": sol.status,
        "solve_seconds": wall,
        "history": [
            {
                "iteration": r.iteration,
                "cost": r.cost,
                "merit": r.merit,
                "step": r.step,
                "regularization": r.regularization,
                "accepted": r.accepted,
                "note": r.note,
            }
            for r in sol.history
        ],
    }
    log(
        f"{method}: {sol.iterations} iterations in {wall:.1f} s, cost {sol.cost:.5g}, "
        f"expected {sol.expected_cost:.5g}, ergodic cost (21) {summary['ergodic_cost']:.5g}, "
        f"ergodic metric (14) {summary['ergodic_metric']:.3g} ({sol.status})"
    )
    if prob.basis.dim <= MAX_COVERAGE_DIM:  # how the time was shared over the map, in the user's terms
        summary["coverage"] = coverage.coverage(prob, sol.x)
        log(coverage.describe(summary["coverage"], prob.basis.lengths))
    if rollouts:
        try:
            _monte_carlo(stage, loaded, sol, rollouts, seed, log, summary, rollout_progress)
        except KeyboardInterrupt:  # the solve is done: keep it, and the simulations that finished
            for key, name in (("monte_carlo", "rollouts.npz"), ("receding_horizon", "receding.npz")):
                if key not in summary:  # set once its file is whole
                    (stage / name).unlink(missing_ok=True)
            summary["interrupted"] = MONTE_CARLO_STOPPED
            draw = False  # a stop must end within seconds (ergodic_sddp_entry): `plot` draws them
    summary = json_numbers(summary)
    if not draw:
        summary["figures"] = FIGURES_LEFT
    write_json(stage / "summary.json", summary)
    try:
        if draw:
            _draw_into(stage, set(p.name for p in stage.iterdir()))
    except KeyboardInterrupt:  # the results are whole: keep them, and say how to draw what is missing
        summary["interrupted"] = FIGURES_STOPPED
        write_json(stage / "summary.json", summary)
    return summary


def json_numbers(value):
    """``value`` with every NaN or infinite float as None (JSON's null: JSON has no NaN), e.g. the
    expected cost of a solve whose gains failed, or a merit that overflowed."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_numbers(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_numbers(v) for v in value]
    return value


# summary.json's "interrupted" of a solve whose figures Ctrl-C stopped (every result file is whole)
FIGURES_STOPPED = (
    "an interrupt (Ctrl-C or SIGTERM) stopped the figures: the solve (and its Monte Carlo, if it ran) is kept; "
    "`ergodic-sddp plot DIR` draws the figures"
)

# summary.json's "figures" of a solve that Ctrl-C stopped while it iterated (its best iterate is kept)
FIGURES_LEFT = "not drawn: an interrupt (Ctrl-C or SIGTERM) stopped the solve or its Monte Carlo; `ergodic-sddp plot DIR` draws them"

# summary.json's "interrupted" of a solve whose Monte Carlo Ctrl-C stopped
MONTE_CARLO_STOPPED = (
    "an interrupt (Ctrl-C or SIGTERM) stopped the Monte Carlo: the finished solve is kept, "
    "without any of its rollouts and without figures (`ergodic-sddp plot DIR` draws them)"
)


def _monte_carlo(stage: Path, loaded, sol, rollouts: int, seed: int, log, summary: dict, progress=None) -> None:
    """The closed-loop Monte Carlo of ``sol`` (and the receding-horizon one the file asks for) into
    ``stage`` and ``summary``."""
    prob = loaded.problem
    t = time.perf_counter()
    # Per-rollout numbers for all rollouts; states only for the few paths that are drawn
    # (rollout r uses the same random numbers in both calls).
    mc = simulate(prob, sol, rollouts, seed=seed, store_states=False, progress=progress)
    paths = simulate(prob, sol, min(rollouts, N_PATHS), seed=seed).states
    summary["monte_carlo"] = _record_runs(stage / "rollouts.npz", mc, paths, time.perf_counter() - t, seed=seed)
    m = summary["monte_carlo"]["ergodic_cost"]
    log(f"Monte Carlo: {rollouts} rollouts, {metric_line(m)}, diverged {summary['monte_carlo']['diverged']}")
    ratios, warning = prediction_check(sol.method, sol.expected_cost, summary["monte_carlo"]["cost"])
    summary["monte_carlo"].update(ratios, **({"prediction_warning": warning} if warning else {}))
    if loaded.receding and "replan_every" in loaded.receding:
        from ..simulation.receding import receding_horizon

        t = time.perf_counter()
        rh, info = receding_horizon(
            prob,
            sol,
            loaded.receding["replan_every"],
            rollouts,
            seed=seed,
            method=loaded.method,
            max_iterations=loaded.receding.get("max_iterations", 30),
        )
        summary["receding_horizon"] = _record_runs(
            stage / "receding.npz", rh, rh.states[:N_PATHS], time.perf_counter() - t, **info
        )
        r = summary["receding_horizon"]["ergodic_cost"]
        log(
            f"receding horizon (re-plan every {info['replan_every']} steps): {metric_line(r)}, "
            f"{info['replans']} re-plans in {info['solve_seconds']:.1f} s"
        )


def _refuse_unusable(sol, source: str) -> None:
    """A solve without a finite cost has nothing to keep (and JSON has no NaN): one line instead of a
    result, naming the initial input when its own rollout was not finite."""
    if np.isfinite(sol.cost):
        return
    if sol.result == Status.NONFINITE_START:
        raise ParameterError(
            source,
            "the rollout of this initial input is not finite (the states overflow or "
            "become NaN); give a smaller input; no result was written",
        )
    raise ValueError(f"solve: {sol.status}; no result was written")


def _record_runs(path: Path, result, paths, seconds: float, **extra) -> dict:
    """Store a Monte Carlo result (per-rollout ergodic cost and cost, a few paths) and summarize it."""
    write_npz(path, ergodic_cost=result.ergodic_cost, cost=result.cost, diverged=result.diverged, paths=paths)
    return {
        **extra,
        "rollouts": result.n_rollouts,
        "diverged": int(result.diverged.sum()),
        "ergodic_cost": result.summary(result.ergodic_cost),
        "cost": result.summary(result.cost),
        "seconds": seconds,
    }


def _write_figure_data(stage: Path, loaded, method: str) -> None:
    """What drawing needs, as plain data, so that ``plot``/``animate`` never rebuild the problem
    (which would import a user's model module) and need no image file beside the folder."""
    prob = loaded.problem
    lengths = np.asarray(prob.basis.lengths)
    first = prob.agent_explored[0]
    own = [loaded.state_names[i].split(" [")[0] for i in first] if loaded.state_names else []
    info = {
        "method": method,
        "lengths": lengths.tolist(),
        "K": int(prob.basis.K),
        "dim": int(prob.basis.dim),
        "normalization": str(prob.basis.normalization),
        "explored": [list(map(int, g)) for g in prob.agent_explored],
        "sensor_dim": int(prob.sensor_dim),
        "state_names": list(loaded.state_names),
        "control_names": list(loaded.control_names),
        "coordinate_names": own or [f"$x_{{{i}}}$" for i in first],
    }
    write_json(stage / "figure.json", info)
    if prob.basis.dim >= 2:
        write_npz(stage / "density.npz", grid=plots.density_grid(_pdf_2d(prob), lengths[:2]))


def _pdf_2d(prob):
    """The density on the first two explored coordinates (other coordinates at mid-domain)."""
    import jax.numpy as jnp

    lengths = np.asarray(prob.basis.lengths)

    def pdf(points):
        if prob.basis.dim == 2:
            return values_on(prob.density, points)
        rest = np.broadcast_to(lengths[2:] / 2, points.shape[:-1] + (lengths.size - 2,))
        return values_on(prob.density, jnp.concatenate([jnp.asarray(points), jnp.asarray(rest)], -1))

    return pdf


def _open(out: Path) -> Folder:
    folder = Folder.open(out, "solve", label="dir", create=False)
    try:
        folder.require_complete()
        for name in ("solution.npz", "figure.json"):
            if not folder.has(name):
                raise StoreError(f"dir: {folder.path} lacks {name}", SOLVE_AGAIN)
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


SOLVE_AGAIN = "run `ergodic-sddp solve FILE --out DIR` again to rewrite the folder"


def _figure_data(out: Path):
    """figure.json and the solution's x, u and t, checked: a tampered or damaged folder is one line
    naming the file at fault and its field, never a figure of meaningless data. The solution is
    checked on its own first (every field, as :func:`load_solution` does, and t), so that
    figure.json is blamed only for what disagrees with a sound solution."""
    sol = _solution_data(out)
    path = checked_path(out, "figure.json", "dir")
    info = read_json(path)
    bad = lambda field, why: StoreError(f"{path}: {field}: {why}", SOLVE_AGAIN)
    if not isinstance(info, dict) or any(k not in info for k in ("lengths", "K", "dim", "explored", "sensor_dim")):
        raise bad("keys", "needs lengths, K, dim, explored and sensor_dim")
    n, p = sol["x"].shape[1], sol["u"].shape[1]
    ints = lambda v: isinstance(v, int) and not isinstance(v, bool)
    lengths = info["lengths"]
    if (
        not isinstance(lengths, list)
        or not lengths
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v < float("inf") for v in lengths)
    ):
        raise bad("lengths", f"expected positive finite side lengths, got {str(lengths)[:60]}")
    if not ints(info["dim"]) or info["dim"] != len(lengths):
        raise bad("dim", f"expected {len(lengths)} (one per side length), got {info['dim']!r}")
    if not ints(info["sensor_dim"]) or not 1 <= info["sensor_dim"] <= n:
        raise bad(
            "sensor_dim",
            f"expected an integer in [1, {n}] (x in solution.npz has {n} states), got {info['sensor_dim']!r}",
        )
    groups = info["explored"]
    if (
        not isinstance(groups, list)
        or not groups
        or not all(isinstance(g, list) and g and all(ints(i) and 0 <= i < n for i in g) for g in groups)
    ):
        raise bad("explored", f"expected lists of state indices in [0, {n - 1}] (x in solution.npz has {n} states)")
    for field, least in (("state_names", info["sensor_dim"]), ("control_names", p), ("coordinate_names", 2)):
        names = info.get(field)
        if names and (not isinstance(names, list) or len(names) < least or not all(isinstance(v, str) for v in names)):
            raise bad(field, f"expected a list of at least {least} names, got {str(names)[:60]}")
    return info, sol


def _solution_data(out: Path) -> dict:
    """x, u and t of ``out/solution.npz``, every field checked (:func:`load_solution`: also the
    bound on values that matplotlib's transforms need) and t increasing; refused in one line
    naming the field."""
    from ..solver.results import load_solution

    path = checked_path(out, "solution.npz", "dir")
    try:
        sol = load_solution(path)
    except StoreError as exc:
        raise exc.advised(SOLVE_AGAIN) from None
    except ValueError as exc:  # it names the file and the field
        raise StoreError(str(exc), SOLVE_AGAIN) from None
    t = read_npz(path, ("t",))["t"]
    bad = lambda field, why: StoreError(f"{path}: {field}: {why}", SOLVE_AGAIN)
    if t.dtype.kind not in "iuf" or t.shape != (sol.x.shape[0],):
        raise bad("t", f"expected {sol.x.shape[0]} times (one per row of x), got {t.dtype} of shape {t.shape}")
    if not np.isfinite(t).all() or not np.all(np.diff(t) > 0):
        raise bad("t", "the times must be finite and increase from each row of x to the next")
    return {"x": sol.x, "u": sol.u, "t": t.astype(np.float64)}


def _data(out: Path, name: str, keys) -> dict:
    """``keys`` of the folder's data file ``name``; missing or damaged, one line saying what to run."""
    path = checked_path(out, name, "dir")
    try:
        return read_results(path, keys)
    except StoreError as exc:
        raise StoreError(exc.problem, SOLVE_AGAIN) from None


def _density_grid(out: Path) -> np.ndarray:
    grid = _data(out, "density.npz", ("grid",))["grid"]
    if grid.ndim != 2 or grid.dtype.kind != "f" or not np.isfinite(grid).all() or grid.min() < 0 or not grid.max() > 0:
        raise StoreError(
            f"{out / 'density.npz'}: grid must be a 2-D array of finite numbers >= 0 with some mass", SOLVE_AGAIN
        )
    return grid


def _draw_into(out: Path, files: set) -> list[Path]:
    info, sol = _figure_data(out)
    x, u, t = sol["x"], sol["u"], sol["t"]
    lengths = np.asarray(info["lengths"])
    groups = [g[:2] for g in info["explored"]]
    ex = groups[0]
    density = _density_grid(out) if info["dim"] >= 2 else None
    labels, note = map_labels(info)
    written = []
    if density is not None:
        named = (
            {"nominal path": x[:, ex]}
            if len(groups) == 1
            else {f"agent {j + 1}": x[:, g] for j, g in enumerate(groups)}
        )
        title = f"{plots.LABELS.get(info['method'], info['method'])} path over the density{note}"
        written += plots.save(
            plots.path_figure(density, lengths[:2], named, title=title, axis_labels=labels), out, "path"
        )
    report = _coverage_report(out, files, lengths) if density is not None and info["dim"] == 2 else None
    if report is not None:
        written += plots.save(
            plots.coverage_shares_figure(density, lengths[:2], report, axis_labels=labels), out, "coverage"
        )
    written += plots.save(
        plots.history_figure(
            t, x[:, : info["sensor_dim"]], u, info.get("state_names") or None, info.get("control_names") or None
        ),
        out,
        "histories",
    )
    if "rollouts.npz" in files and density is not None:
        d = _data(out, "rollouts.npz", ("paths", "ergodic_cost"))
        written += plots.save(
            plots.rollouts_figure(
                density,
                lengths[:2],
                x[:, ex],
                d["paths"][:, :, ex],
                d["ergodic_cost"],
                axis_labels=labels,
                title_note=note,
            ),
            out,
            "rollouts",
        )
    if "receding.npz" in files and "rollouts.npz" in files:
        data = {
            (0, "ddp"): _data(out, "rollouts.npz", ("ergodic_cost",))["ergodic_cost"],
            (0, "sddp"): _data(out, "receding.npz", ("ergodic_cost",))["ergodic_cost"],
        }
        fig = plots.box_figure(
            data,
            [0],
            plots.ERGODIC_COST_LABEL,
            "Fixed gains vs receding-horizon re-planning",
            labels=("fixed gains", "re-planning"),
        )
        written += plots.save(fig, out, "receding")
    return written


def _coverage_report(out: Path, files: set, lengths) -> dict | None:
    """summary.json's coverage report of a 2-D map, checked (None in a folder written before it)."""
    if "summary.json" not in files:
        return None
    path = checked_path(out, "summary.json", "dir")
    report = read_json(path).get("coverage") if isinstance(read_json(path), dict) else None
    if report is None:
        return None
    try:
        info, time = np.asarray(report["information"], float), np.asarray(report["time"], float)
        ok = (
            info.ndim == 2
            and info.shape == time.shape
            and list(info.shape) == list(report["cells"])
            and np.all(np.isfinite(info))
            and np.all(np.isfinite(time))
            and np.isfinite(float(report["distance"]))
        )
    except (KeyError, TypeError, ValueError):
        ok = False
    if not ok:
        raise StoreError(
            f"{path}: coverage: expected cells, information and time shares of one shape and a distance", SOLVE_AGAIN
        )
    return report


def map_labels(info: dict) -> tuple[tuple, str]:
    """The two drawn coordinates' axis labels, and a title note when the domain has more than two
    dimensions (the maps are then a projection, the density a slice at mid-domain)."""
    names = info.get("coordinate_names") or [f"$x_{{{i}}}$" for i in info["explored"][0]]  # older folders
    note = ""
    if info["dim"] > 2:
        rest = ", ".join(names[2:])
        note = f"\n({names[0]}-{names[1]} projection; " + r"$\phi$" + f" at mid-{rest})"
    return (names[0], names[1]), note


def animate(out: Path, frames: int = 60, fps: int = 12) -> Path:
    """A GIF of the path drawing itself beside the time-averaged distribution from c_k(t)."""
    check_frames(frames)
    with _open(out) as folder:
        info, sol = _figure_data(folder.path)
        if info["dim"] != 2:
            raise ValueError("animate: only 2-D domains can be animated")
        density = _density_grid(folder.path)
        # figure.json of an older run has no normalization: those were all orthonormal
        basis = FourierBasis(info["lengths"], info["K"], normalization=info.get("normalization", "orthonormal"))
        path = plots.coverage_animation(
            basis,
            info["explored"],
            density,
            sol["x"],
            sol["t"],
            folder.file("coverage.gif"),
            frames=frames,
            fps=fps,
            axis_labels=map_labels(info)[0],
        )
    return path
