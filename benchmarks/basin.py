"""Which minimum of the paper's problem at sigma_s = 0 DDP reaches, from which start (issue 31, item 5).

    python -m benchmarks.basin [--starts 20]

Solves the study's problem (``apps.study``'s configuration at sigma_s = 0) with DDP from the study's
guess, under other initial regularizations, after a continuation in K or in the weights, and from
``--starts`` constant inputs drawn around the guess; prints each start's nominal cost and iterations,
then the costs sorted. docs/decisions.md ("Which minimum of the paper's problem") has a run's table.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

import ergodic_sddp as es
from ergodic_sddp.apps.study import StudyConfig, build_problem, initial_guess
from ergodic_sddp.solver.options import SolverOptions


def solved(problem, guess, **options):
    return es.solve(problem, guess, method="ddp", options=SolverOptions(max_iterations=1000, **options))


def report(label: str, sol) -> float:
    print(f"{label:48s} cost {sol.cost:.6f}  iterations {sol.iterations:4d}  converged {sol.converged}", flush=True)
    return sol.cost


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.basin", description=__doc__.split("\n\n")[0])
    p.add_argument("--starts", type=int, default=20, help="constant inputs drawn around the guess (default 20)")
    args = p.parse_args(argv)
    config = StudyConfig()
    problem, guess = build_problem(config, 0.0), initial_guess(config)
    costs = [report("the study's guess", solved(problem, guess))]
    for mu in (1.0, 10.0, 100.0, 1e3, 1e4):
        costs.append(report(f"the study's guess, mu_init {mu:g}", solved(problem, guess, mu_init=mu)))
    for K in (2, 4):
        coarse = solved(build_problem(dataclasses.replace(config, K=K), 0.0), guess)
        costs.append(report(f"K = {K} first, then K = {config.K} from it", solved(problem, coarse.u)))
    for scale in (0.1, 0.01):
        light = build_problem(dataclasses.replace(config, q=config.q * scale, qf=config.qf * scale), 0.0)
        first = solved(light, guess)
        costs.append(report(f"weights x {scale:g} first, then the paper's", solved(problem, first.u)))
    rng = np.random.default_rng(0)
    for j in range(args.starts):
        start = guess + rng.normal(0.0, 0.3, size=(1, guess.shape[1]))
        costs.append(report(f"start {j}: constant {np.round(start[0], 3)}", solved(problem, start)))
    print("sorted:", " ".join(f"{c:.6f}" for c in sorted(costs)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
