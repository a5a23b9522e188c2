"""``ergodic-sddp search FILE``: one search per method, an optional Monte Carlo, files and figures.

Written into the output folder (a store folder of kind ``search``):

    problem.toml          a copy of the search file (never read back)
    search.json           settings, one summary per method, and with --trials the Monte Carlo table
    runs/<method>.npz     the search of each method: path, measurements, entropy, spread, error,
                          estimates, re-plan steps, belief and EID snapshots, truth, decoy
    trials.npz, table.md  with --trials: per-trial times to localise and success, and the table
    search_<method>.png|pdf, curves.png|pdf, and with --gif search.gif   the figures
    unfinished/           while a search runs, and after Ctrl-C: the single searches and trials it
                          finished, which a rerun of the same command reads (``search_unfinished``)

The single searches face the file's targets (or, with [targets] count, those of trial 0); the
Monte Carlo draws new placements per trial. ``plot`` redraws the figures from the data files.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..core.checks import positive_int
from ..core.resources import check_trials, cpu_cores
from ..problems.search_rules import search_work
from ..target_search import statistics, trials as mc
from ..target_search.loop import Searcher, run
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
from . import search_plot, startup
from .search_records import RUN_KEYS, check_info, check_run
from .search_unfinished import Unfinished, inputs as search_inputs, to_arrays
from .runs import mark_untracked, output_folder

# each plan's Status code and iterations, the z it started from and the whole-path metric it predicted
PLAN_KEYS = ("plan_status", "plan_iterations", "plan_z0", "plan_metric")


def _save_run(path: Path, result, explored) -> None:
    arrays = {k: getattr(result, "path" if k == "states" else k) for k in RUN_KEYS + PLAN_KEYS}
    arrays["decoy"] = np.zeros(0) if result.decoy is None else result.decoy
    write_npz(path, explored=np.asarray(explored), **arrays)


# what to do about a damaged or missing file of a search folder (``plot`` and ``animate`` say it in their words)
SEARCH_AGAIN = "run `ergodic-sddp search FILE --out DIR` again to rewrite the folder"


def _load_run(out: Path, method, info: dict) -> dict:
    """The run of ``method`` (a name search.json gives, checked against the known methods), every
    array checked against the others and ``info`` (``search_records.check_run``)."""
    path = checked_path(out, f"runs/{method}.npz", "dir")
    try:
        run = read_npz(path, RUN_KEYS + ("explored",))
    except StoreError as exc:
        raise StoreError(exc.problem, SEARCH_AGAIN) from None
    check_run(path, run, info, SEARCH_AGAIN)
    summary = info["runs"][method]
    run["explored"] = [int(i) for i in run["explored"]]
    run["path"] = run.pop("states")
    run["time_to_localise"] = summary.get("time_to_localise")
    return run


def run_search(
    spec, out: Path, trials: int = 0, gif: bool = False, log=print, workers: int = 1, force: bool = False
) -> dict:
    """Run the search file ``spec`` (``io.search_file.LoadedSearch``) into ``out``; the Monte Carlo's
    trials in ``workers`` threads (``trials.monte_carlo``). What an interrupted run of the same inputs
    finished in ``out`` is read instead of run again; ``force`` discards that of other inputs
    (``search_unfinished``)."""
    s = spec.settings
    searcher = Searcher(spec.problem, spec.sensor, s, prior=spec.prior, n_targets=spec.n_targets)
    truth, decoy = (
        (spec.truth, spec.decoy)
        if spec.truth is not None
        else mc.trial_world(searcher, spec.seed, 0, spec.decoy is not None)
    )
    if spec.truth is None and spec.decoy is not None:
        decoy = spec.decoy
    explored = list(spec.problem.agent_explored[0])
    with Folder.open(out, "search", label="--out") as folder:
        FINISHED.discard(folder.path.resolve())  # this search has not finished (an earlier one may have)
        folder.adopt(mark_untracked(folder.path))  # out of git from the start, also if the search fails
        if not finished_search(folder):  # nothing to keep as it was: incomplete until the switch below
            folder.mark_incomplete()
        unfinished = Unfinished(folder, search_inputs(spec, trials), force=force, log=log)
        with folder.staging() as stage:
            mark_untracked(stage)  # a search folder inside a clone stays out of git, as solve's does
            if spec.path is not None:
                copy_file(spec.path, stage / "problem.toml")
            (stage / "runs").mkdir()
            summaries = {}
            bare = _info(spec, {})  # what a kept run is checked against (the runs' own fields empty)
            read = {m: unfinished.run(m, bare) for m in spec.methods}
            kept_trials = unfinished.trials(spec.methods, trials) if trials else (None, 0)
            description = spec.loaded.description
            first_plan: dict = {}
            runs_now = any(v is None for v in read.values()) or kept_trials[1] < trials
            if description is not None and runs_now:  # the plans compile the solver first: say so, and how long
                log(startup.first_line(description))
            targets = "the file's targets" if spec.truth is not None else "the targets of trial 1"
            log(
                f"one search per method, on {targets} with noise seed {spec.seed}"
                + (" (each Monte Carlo trial below draws its own noise)" if trials else "")
                + ":"
            )
            for m in spec.methods:
                if (earlier := read[m]) is not None:  # finished before an interrupt: the same numbers
                    summaries[m], path = earlier
                    copy_file(path, stage / "runs" / f"{m}.npz")
                    log(_verdict(summaries[m]) + " (kept from the interrupted search)")
                    continue
                t = time.perf_counter()
                r = run(
                    searcher,
                    m,
                    truth,
                    seed=spec.seed,
                    decoy=decoy,
                    confusion=spec.confusion,
                    decoy_target=spec.decoy_target,
                    progress=_round_line(log, spec.problem.dt, first_plan),
                )
                summaries[m] = {**r.summary(), "seconds": time.perf_counter() - t}
                _save_run(stage / "runs" / f"{m}.npz", r, explored)
                unfinished.keep_run(m, summaries[m], stage / "runs" / f"{m}.npz")
                log(_verdict(summaries[m]))
                left = trials - kept_trials[1]
                if left and len(summaries) == 1 and len(spec.methods) > 1:  # the earliest a pace is known
                    seconds = summaries[m]["seconds"]
                    basis = f"{m}'s search above took {seconds:.0f} s, compilation included, for each of the {len(spec.methods)} methods"
                    if (line := trials_estimate(seconds * len(spec.methods), left, workers, basis)) is not None:
                        log(line)
                if description is not None and "seconds" in first_plan:
                    startup.remember(description, first_plan["seconds"])
            info = _info(spec, summaries)
            if trials:
                single = sum(summary["seconds"] for summary in summaries.values())
                info["monte_carlo"] = _monte_carlo(
                    stage, searcher, spec, trials, log, workers, single, unfinished, kept_trials
                )
            write_json(stage / "search.json", info)
            _draw_into(stage, info, gif)
            folder.switch(stage)  # the whole set: what unfinished/ kept is removed with the old set
            unfinished.discard()
            FINISHED.add(folder.path.resolve())
    return info


# The folders this process switched a search's whole result set into (a Ctrl-C after that, before the
# command returns, says that the search had finished: cli.search_interrupted_text).
FINISHED: set[Path] = set()


ROUND_LINE_SECONDS = 10.0  # a method's re-plan line at most this often, after its first plan's


def _round_line(log, dt: float, first_plan: dict):
    """A search's progress: a line for a method's first plan (its iterations, whether it converged
    and how long it took, compiling the solver for its shapes included: those seconds are kept in
    ``first_plan``), then one at most every ROUND_LINE_SECONDS; rounds without a plan (a method that
    does not plan) print nothing, the method's verdict line says how it ended."""
    last: dict = {}

    def line(p: dict) -> None:
        if "iterations" not in p:
            return
        now = time.perf_counter()
        if p["round"] == 1:
            first_plan.setdefault("seconds", p["seconds"])
        elif now - last.get(p["method"], -np.inf) < ROUND_LINE_SECONDS:
            return
        last[p["method"]] = now
        first = " (compiling included)" if p["round"] == 1 else ""
        log(
            f"  {p['method']} at {p['step'] * dt:.1f} of {p['budget'] * dt:.1f} s: plan {p['round']}, "
            f"{p['iterations']} iterations, {'converged' if p['converged'] else 'not converged'}, "
            f"{p['seconds']:.1f} s{first}"
        )

    return line


def _verdict(summary: dict) -> str:
    """One line of a method's summary (``SearchResult.summary`` and its seconds): the time to localise,
    success or the failure's reason, and the plans' convergence."""
    r = summary
    ttl = "not localised" if r["localised_step"] is None else f"localised in {r['time_to_localise']:.1f} s"
    verdict = "success" if r["success"] else f"failure ({r['failure']})"
    plans = "" if not r["solves"] else f", plans converged: {100 * r['plans_converged']:.0f} % of {r['solves']}"
    metric = float("nan") if r["ergodic_metric"] is None else r["ergodic_metric"]
    return f"{r['method']}: {ttl}, {verdict} ({r['seconds']:.1f} s{plans}; whole-path ergodic metric {metric:.3g})"


def _info(spec, summaries) -> dict:
    s, prob = spec.settings, spec.problem
    return {
        "lengths": np.asarray(prob.basis.lengths).tolist(),
        "grid": list(s.grid),
        "eid_grid": list(s.eid_grid),
        "dt": prob.dt,
        "threshold": s.threshold,
        "success_radius": s.radius,
        "budget_seconds": s.budget * prob.dt,
        "replan_every": s.replan_every,
        "eid": s.eid,
        "sensor": spec.sensor.name,
        "seed": spec.seed,
        "methods": list(spec.methods),
        "runs": summaries,
    }


LONG_RUN_SECONDS = 60.0  # a Monte Carlo expected to take longer says how long first


def duration_text(seconds: float) -> str:
    """A duration in words: in seconds below 90 of them, in minutes below 90 of them, else in hours."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.0f} min" if seconds < 5400 else f"{seconds / 3600:.1f} h"


def trials_estimate(single_seconds: float, trials: int, workers: int, basis: str | None = None) -> str | None:
    """The line that says how long ``trials`` trials will take, from the single searches of every
    method (``single_seconds`` in all, compilation included: an upper estimate; ``basis`` says where
    the number came from when it is not those searches), on ``workers`` threads; None when that is
    under LONG_RUN_SECONDS."""
    at_once = max(1, min(workers, cpu_cores(), trials))
    seconds = single_seconds * trials / at_once
    if seconds < LONG_RUN_SECONDS:
        return None
    basis = basis or f"the single searches above took {single_seconds:.0f} s, compilation included"
    return (
        f"Monte Carlo: {trials} trials, about {duration_text(seconds)} on this machine ({basis}; {at_once} at a time)"
    )


def _monte_carlo(
    stage: Path,
    searcher,
    spec,
    trials: int,
    log,
    workers: int = 1,
    single_seconds: float = 0.0,
    unfinished: Unfinished | None = None,
    kept: tuple = (None, 0),
) -> dict:
    """The Monte Carlo's table, trials.npz and table.md in ``stage``: the trials an interrupted run of
    the same inputs finished (``kept``: their monte_carlo dict and count, from ``unfinished``) and
    the rest, each written to ``unfinished`` as it finishes (also when Ctrl-C stops the rest)."""
    earlier, first = kept
    if first:
        log(f"Monte Carlo: trials 1 to {first} of {trials} kept from the interrupted search")
    if first < trials and (line := trials_estimate(single_seconds, trials - first, workers)) is not None:
        log(line)
    t = time.perf_counter()

    def progress(i, m, r):
        if m == spec.methods[-1] and (i + 1) % max(1, trials // 10) == 0:
            log(f"  trial {i + 1}/{trials} ({time.perf_counter() - t:.0f} s)")

    try:
        new = mc.monte_carlo(
            searcher,
            spec.methods,
            trials,
            seed=spec.seed,
            decoy=spec.decoy is not None,
            confusion=spec.confusion,
            decoy_target=spec.decoy_target,
            progress=progress,
            workers=workers,
            first=first,
            finished=None if unfinished is None else unfinished.trial_done,
        )
    finally:  # finished trials are kept, interrupted or not, until the result set is switched in
        if unfinished is not None:
            unfinished.write_trials()
    out = mc.concatenate([p for p in (earlier, new) if p is not None], spec.methods)
    budget = spec.settings.budget * spec.problem.dt
    reference = "sddp" if "sddp" in spec.methods else spec.methods[0]
    rows = mc.table(out, budget, reference)
    decision = mc.decision(out, budget)
    text = mc.markdown(rows, reference) + "\n\n" + statistics.describe(decision)
    write_npz(stage / "trials.npz", **to_arrays(out))
    write_text(stage / "table.md", text + "\n")
    log(f"Monte Carlo, {trials} trials ({time.perf_counter() - t:.0f} s):\n{text}")
    return {
        "trials": trials,
        "rows": rows,
        "reference": reference,
        "best": decision,
        "failure_codes": list(mc.FAILURES),
        "seconds": time.perf_counter() - t,
        "workers": workers,
        **({"kept_trials": first} if first else {}),
    }


def _runs(out: Path, info: dict) -> dict:
    return {m: _load_run(out, m, info) for m in info["methods"]}


def _draw_into(out: Path, info: dict, gif: bool) -> list[Path]:
    runs = _runs(out, info)
    written = search_plot.draw(out, info, runs)
    if gif:
        first = info["methods"][0]
        written.append(search_plot.animation(info, runs[first], first, out / "search.gif"))
    return written


def finished_search(folder: Folder) -> bool:
    """Whether ``folder`` holds the whole result set of a search (a search into it that is interrupted
    leaves that set as it was)."""
    return folder.complete and folder.has("search.json")


def _open(out: Path) -> tuple:
    """The search folder ``out``, open, and its search.json checked (``search_records.check_info``)."""
    folder = Folder.open(out, "search", label="dir", create=False)
    try:
        if not folder.complete:
            raise StoreError(  # no advice to replace (cli's): this one is the only one that helps
                f"dir: {folder.path} holds no finished search (a search into it was interrupted before its "
                f"result set was written); rerun it, `ergodic-sddp search FILE --out {folder.path}`, to continue "
                "from what it had finished"
            )
        if not folder.has("search.json"):
            raise StoreError(f"dir: {folder.path} lacks search.json", SEARCH_AGAIN)
        path = folder.path / "search.json"
        return folder, check_info(path, read_json(path), SEARCH_AGAIN)
    except BaseException:
        folder.close()
        raise


def draw(out: Path) -> list[Path]:
    """Redraw the figures of a search folder from its data files."""
    folder, info = _open(out)
    with folder:
        written = _draw_into(folder.path, info, gif=False)
        folder.adopt(*written)
    return written


def animate(out: Path, frames: int = 60) -> Path:
    """Write DIR/search.gif: the first method's search (belief, EID, path, detections over time)."""
    folder, info = _open(out)
    with folder:
        first = info["methods"][0]
        run_data = _load_run(folder.path, first, info)
        return search_plot.animation(info, run_data, first, folder.file("search.gif"), frames=frames)


def main(args) -> int:
    from ..io.search_file import load_search

    try:
        out = output_folder(args.file, args.out, "search")
        spec = load_search(args.file)
        s = spec.settings
        one = search_work(s.grid, s.eid_grid, s.budget, s.replan_every, spec.n_targets).search
        trials = check_trials(args.trials, len(spec.methods), search_work=one)  # before any method runs
        workers = cpu_cores() if args.workers is None else positive_int(args.workers, "--workers")
        run_search(spec, out, trials=trials, gif=args.gif, workers=workers, force=args.force)
    except ValueError as exc:  # file errors are one line naming the key (one per broken rule)
        from .check import report

        report(exc)
        return 2
    print(f"results in {out}/")
    return 0
