"""Per-trial time and compilations of a search Monte Carlo, per method; and the EID choice.

``python -m benchmarks.search_speed FILE --trials N [--eid fisher|entropy] [--methods a,b] [--json OUT]``
runs trials 0..N-1 of the search file's Monte Carlo (the same targets and noise as
``ergodic-sddp search FILE --trials N``), one trial of every method after the other, and reports
for every method the wall time of each trial, the XLA compilations during each trial (JAX's
``backend_compile`` events), the plans' iterations and convergence, and each trial's time to
localise and success. The first trial of a method compiles its programs; the issue's target is
none after it. ``--eid`` overrides the file's EID (docs/search.md, "Which EID").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import jax
import numpy as np


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.search_speed", description=__doc__.splitlines()[0])
    parser.add_argument("file")
    parser.add_argument("--trials", type=int, default=3)
    parser.add_argument("--first", type=int, default=0, help="the first trial's index (default 0)")
    parser.add_argument("--eid", choices=("fisher", "entropy"), default=None)
    parser.add_argument("--methods", default=None, help="comma-separated (default the file's)")
    parser.add_argument("--json", default=None, help="write the numbers here (after every trial)")
    parser.add_argument("--minutes", type=float, default=None, help="start no trial after this many minutes")
    args = parser.parse_args(argv)

    from ergodic_sddp.core.resources import derived_seed
    from ergodic_sddp.io.search_file import load_search
    from ergodic_sddp.target_search import trials as mc
    from ergodic_sddp.target_search.loop import Searcher, run

    spec = load_search(args.file)
    settings = spec.settings if args.eid is None else dataclasses.replace(spec.settings, eid=args.eid)
    methods = spec.methods if args.methods is None else tuple(args.methods.split(","))
    compiles: list = []

    def listener(event, duration, **kw):
        if "backend_compile" in event:
            compiles.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listener)
    t0 = time.perf_counter()
    searcher = Searcher(spec.problem, spec.sensor, settings, prior=spec.prior, n_targets=spec.n_targets)
    setup = {"seconds": time.perf_counter() - t0, "compiles": len(compiles)}
    out = {
        m: {
            k: []
            for k in (
                "seconds",
                "cpu_seconds",
                "solve_seconds",
                "compiles",
                "compile_seconds",
                "time",
                "success",
                "failure",
                "iterations",
                "converged",
            )
        }
        for m in methods
    }
    done = 0
    for t in range(args.first, args.first + args.trials):
        if args.minutes is not None and time.perf_counter() - t0 > 60 * args.minutes:
            break
        truth, spot = mc.trial_world(searcher, spec.seed, t, spec.decoy is not None)
        for m in methods:
            before, t1, c1 = len(compiles), time.perf_counter(), time.process_time()
            r = run(
                searcher,
                m,
                truth,
                seed=derived_seed(spec.seed, mc.SEED_STRIDE, t),
                decoy=spot,
                confusion=spec.confusion,
                decoy_target=spec.decoy_target,
            )
            row = out[m]
            row["seconds"].append(time.perf_counter() - t1)
            row["cpu_seconds"].append(time.process_time() - c1)
            row["solve_seconds"].append(float(r.solve_seconds))
            row["compiles"].append(len(compiles) - before)
            row["compile_seconds"].append(float(sum(compiles[before:])))
            row["time"].append(r.time_to_localise if r.success else None)
            row["success"].append(bool(r.success))
            row["failure"].append(r.failure)
            row["iterations"].append([int(i) for i in r.plan_iterations])
            row["converged"].append(r.plans_converged)
            print(
                f"trial {t} {m}: {row['seconds'][-1]:.1f} s (CPU {row['cpu_seconds'][-1]:.1f} s, plans "
                f"{r.solve_seconds:.1f} s), {row['compiles'][-1]} compilations, "
                f"{'success %.1f s' % r.time_to_localise if r.success else r.failure}, "
                f"plans {r.solves} converged {r.plans_converged}",
                flush=True,
            )
        done += 1
        if args.json:
            _write(
                args.json,
                {
                    "file": args.file,
                    "eid": settings.eid,
                    "first": args.first,
                    "trials": done,
                    "budget_seconds": settings.budget * spec.problem.dt,
                    "setup": setup,
                    "methods": out,
                },
            )
    jax.monitoring.clear_event_listeners()
    summary = {}
    for m, row in out.items():
        later, cpu = row["seconds"][1:], row["cpu_seconds"][1:]
        summary[m] = {
            "first_trial_seconds": row["seconds"][0],
            "later_trial_seconds_median": float(np.median(later)) if later else None,
            "later_trial_seconds_mean": float(np.mean(later)) if later else None,
            "later_trial_cpu_seconds_mean": float(np.mean(cpu)) if cpu else None,
            "compiles_first": row["compiles"][0],
            "compiles_later": int(sum(row["compiles"][1:])),
        }
        print(
            f"{m}: first trial {summary[m]['first_trial_seconds']:.1f} s "
            f"({summary[m]['compiles_first']} compilations); later trials median "
            f"{summary[m]['later_trial_seconds_median'] or float('nan'):.1f} s, "
            f"{summary[m]['compiles_later']} compilations"
        )
    per_trial = sum(s["later_trial_seconds_mean"] or s["first_trial_seconds"] for s in summary.values())
    print(
        f"all methods: {per_trial:.1f} s a trial after the first; 100 trials ~ {100 * per_trial / 60:.1f} min "
        f"(+ setup {setup['seconds']:.1f} s and the first trial's compilations)"
    )
    if args.json:
        _write(
            args.json,
            {
                "file": args.file,
                "eid": settings.eid,
                "first": args.first,
                "trials": done,
                "budget_seconds": settings.budget * spec.problem.dt,
                "setup": setup,
                "methods": out,
                "summary": summary,
            },
        )
    return 0


def _write(path, data) -> None:
    with open(path, "w") as fh:
        json.dump(data, fh, indent=1)


if __name__ == "__main__":
    sys.exit(main())
