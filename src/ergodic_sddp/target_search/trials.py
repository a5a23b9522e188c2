"""Monte Carlo over target placements and noise: every method on the same trials.

Trial t draws the target positions from the prior (and a decoy position uniformly, when the
scenario has one) with ``numpy.random.default_rng([seed, t])`` and runs every method with the
search seed ``seed * 100003 + t`` (wrapped into 64 bits, ``resources.derived_seed``): the methods
of one trial face the same targets, the same robot noise and the same random draws behind the
measurements (common random numbers), so the per-trial difference of two methods is a paired
comparison.

Statistics per method: the success rate and why the failures failed (budget spent before
localising, or an estimate outside the success radius), the quartiles of the time to localise,
failures counted as +inf (``montecarlo.summarize``), and the fraction of plans that converged;
paired against the reference method (S-DDP by default), with failures counted at the budget:
the median per-trial difference of the time to localise with its 95 % interval, the success
difference with its interval, and the numbers of trials where the reference was strictly faster
and strictly slower. ``statistics.best`` names the best method with the same intervals
against every other.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import wait as futures_wait

import numpy as np

from ..core.checks import positive_int
from ..core.resources import derived_seed
from ..simulation.montecarlo import summarize
from ..solver.results import Status
from . import statistics
from .loop import Searcher, run

SEED_STRIDE = 100003


def trial_world(searcher: Searcher, seed: int, trial: int, decoy: bool):
    """(truth, decoy or None) of one trial."""
    rng = np.random.default_rng([int(seed), int(trial)])
    truth = searcher.draw_truth(rng)
    spot = rng.uniform(size=truth.shape[1]) * np.asarray(searcher.grid.lengths) if decoy else None
    return truth, spot


FAILURES = ("success", "budget spent before localising", "estimate outside the success radius")


def monte_carlo(
    searcher: Searcher,
    methods,
    trials: int,
    seed: int = 0,
    decoy: bool = False,
    confusion: float = 0.0,
    decoy_target: int = 0,
    progress=None,
    keep=None,
    workers: int = 1,
    first: int = 0,
    finished=None,
) -> dict:
    """Run ``methods`` on the trials ``first`` to ``trials - 1`` (all of them by default).

    ``workers`` > 1: trial ``first`` first (every method's programs compiled once), then the other
    trials in that many threads sharing the compiled programs (XLA runs outside Python's lock, as
    ``solve_many``'s "threads" do). Each trial's numbers do not depend on the threads, nor on the
    trials run before it: its targets and random numbers are keyed by its index, so trials run in
    two calls (``first``) and joined (:func:`concatenate`) are those of one call. ``progress(t,
    method, result)`` is called in the calling thread, in trial order, and ``finished(t, part)``
    after each trial with :func:`one_trial`'s dict of it. Ctrl-C: the trials in progress end, the rest
    are not started, and KeyboardInterrupt propagates.

    Returns {"times": {method: (trials - first,)}, "success": ..., "failure": {method: (trials -
    first,) index into FAILURES}, "plans": {method: {"trial", "status", "iterations"}: one entry per
    plan of every trial}, "results": {method: [SearchResult of the trials below ``keep``]}}."""
    workers = positive_int(workers, "workers")
    first = positive_int(first, "first", minimum=0)
    n = max(0, trials - first)
    times = {m: np.full(n, np.inf) for m in methods}
    success = {m: np.zeros(n, bool) for m in methods}
    failure = {m: np.zeros(n, np.int64) for m in methods}
    plans: dict = {m: {"trial": [], "status": [], "iterations": []} for m in methods}
    kept = {m: [] for m in methods}
    stop = threading.Event()

    def one(t):
        if stop.is_set():
            return None
        truth, spot = trial_world(searcher, seed, t, decoy)
        return [
            run(
                searcher,
                m,
                truth,
                seed=derived_seed(seed, SEED_STRIDE, t),
                decoy=spot,
                confusion=confusion,
                decoy_target=decoy_target,
            )
            for m in methods
        ]

    def record(t, results):
        part = one_trial(methods, t, results)
        for m, r in zip(methods, results):
            times[m][t - first] = part["times"][m][0]
            success[m][t - first] = part["success"][m][0]
            failure[m][t - first] = part["failure"][m][0]
            for key, values in part["plans"][m].items():
                plans[m][key] += values.tolist()
            if keep is not None and t < keep:
                kept[m].append(r)
            if progress is not None:
                progress(t, m, r)
        if finished is not None:
            finished(t, part)

    if workers == 1 or trials - first <= 1:
        for t in range(first, trials):
            record(t, one(t))
    else:
        record(first, one(first))  # compiles every method's programs, once
        pool = ThreadPoolExecutor(max_workers=min(workers, trials - first - 1), thread_name_prefix="ergodic-sddp-trial")
        try:
            futures = [pool.submit(one, t) for t in range(first + 1, trials)]
            for t, future in enumerate(futures, start=first + 1):
                while not future.done():  # short waits, so that Ctrl-C is heard at once
                    futures_wait([future], timeout=0.05)
                record(t, future.result())
        except BaseException:
            stop.set()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
    plans = {m: {k: np.asarray(v, dtype=np.int64) for k, v in p.items()} for m, p in plans.items()}
    return {"times": times, "success": success, "failure": failure, "plans": plans, "results": kept}


def one_trial(methods, t: int, results) -> dict:
    """The :func:`monte_carlo` dict of trial ``t`` alone (``results``: its SearchResult per method),
    without "results"."""
    out: dict = {"times": {}, "success": {}, "failure": {}, "plans": {}}
    for m, r in zip(methods, results):
        out["times"][m] = np.array([r.time_to_localise if r.success else np.inf], dtype=float)
        out["success"][m] = np.array([r.success], dtype=bool)
        out["failure"][m] = np.array([FAILURES.index(r.failure or "success")], dtype=np.int64)
        out["plans"][m] = {
            "trial": np.full(r.solves, t, dtype=np.int64),
            "status": np.asarray([int(c) for c in r.plan_status], dtype=np.int64),
            "iterations": np.asarray([int(i) for i in r.plan_iterations], dtype=np.int64),
        }
    return out


def concatenate(parts, methods) -> dict:
    """The :func:`monte_carlo` dicts (without "results") of consecutive runs of trials, as one."""
    joined = lambda arrays, dtype: np.concatenate([np.asarray(a, dtype=dtype) for a in arrays] or [np.zeros(0, dtype)])
    return {
        "times": {m: joined([p["times"][m] for p in parts], float) for m in methods},
        "success": {m: joined([p["success"][m] for p in parts], bool) for m in methods},
        "failure": {m: joined([p["failure"][m] for p in parts], np.int64) for m in methods},
        "plans": {
            m: {k: joined([p["plans"][m][k] for p in parts], np.int64) for k in ("trial", "status", "iterations")}
            for m in methods
        },
    }


def plans_converged(mc: dict, method: str) -> float | None:
    """The fraction of ``method``'s plans, over every trial, that converged (None: it plans nothing)."""
    status = mc["plans"][method]["status"]
    return float(np.mean(status == int(Status.CONVERGED))) if status.size else None


def table(mc: dict, budget_seconds: float, reference: str = "sddp") -> list[dict]:
    """One row per method: success rate, failure reasons, quartiles of the time to localise, plans
    converged, and the paired comparison with ``reference`` (``statistics.compare``)."""
    rows = []
    for m, times in mc["times"].items():
        stats = summarize(times)
        reasons = np.bincount(mc["failure"][m], minlength=len(FAILURES))
        row = {
            "method": m,
            "trials": int(times.size),
            "success_rate": float(np.mean(mc["success"][m])),
            "failures": {FAILURES[i]: int(reasons[i]) for i in (1, 2)},
            "q1": stats["q1"],
            "median": stats["median"],
            "q3": stats["q3"],
            "plans": int(mc["plans"][m]["status"].size),
            "plans_converged": plans_converged(mc, m),
        }
        if reference in mc["times"] and m != reference:
            row["paired"] = statistics.compare(
                mc["times"][reference], mc["success"][reference], times, mc["success"][m], budget_seconds
            )
        rows.append(row)
    return rows


def decision(mc: dict, budget_seconds: float) -> dict:
    """The best method and its intervals against every other (``statistics.best``)."""
    return statistics.best(mc["times"], mc["success"], budget_seconds)


def _fmt(v, digits=1):
    return "inf" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def _interval(low, high, digits=1, scale=1.0, sign=""):
    """ "[low, high]"; a missing end (None: too few trials for one) is -inf or inf."""
    fmt = lambda v, missing: missing if v is None else f"{scale * v:{sign}.{digits}f}"
    return f"[{fmt(low, '-inf')}, {fmt(high, 'inf')}]"


def markdown(rows: list[dict], reference: str = "sddp") -> str:
    """The table as Markdown (times in seconds, intervals 95 %)."""
    head = (
        f"| method | success | failures: budget / radius | time to localise: median [q1, q3] (s) | "
        f"method - {reference}, paired median [95 %] (s) | success {reference} - method [95 %] | "
        f"trials {reference} faster / slower | plans converged |\n|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        p = r.get("paired")
        pair = "—" if p is None else f"{_fmt(p['median'])} {_interval(p['low'], p['high'])}"
        succ = (
            "—"
            if p is None
            else (f"{100 * p['success']:+.0f} % {_interval(p['success_low'], p['success_high'], 0, 100, '+')}")
        )
        faster = "—" if p is None else f"{p['faster']} / {p['slower']} of {p['n']}"
        fails = r["failures"]
        conv = "—" if r["plans_converged"] is None else f"{100 * r['plans_converged']:.0f} % of {r['plans']}"
        lines.append(
            f"| {r['method']} | {100 * r['success_rate']:.0f} % | {fails[FAILURES[1]]} / {fails[FAILURES[2]]} "
            f"| {_fmt(r['median'])} [{_fmt(r['q1'])}, {_fmt(r['q3'])}] | {pair} | {succ} | {faster} | "
            f"{conv} |"
        )
    return "\n".join(lines)
