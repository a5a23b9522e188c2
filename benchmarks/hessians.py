"""The exact Hessian against Gauss–Newton's, in iterations, on the cases of issue 31.

    python -m benchmarks.hessians [--skip-examples]

Solves, with ``hessian="exact"`` (the default) and ``hessian="gauss-newton"``: the coarse problem
(the study's at sigma_s = 0.5 with dt = 0.1, N = 100, K = 4, the orthonormal basis, from the study's
guess; DDP and S-DDP, at most 1000 iterations), Crocoddyl's unicycle at T = 20 / 200 / 1000 from u = 0
(``benchmarks.peers.unicycle``, DDP) and each ergodic example's problem file with its own options.
Prints iterations, backward passes, the final cost and the status of each. docs/decisions.md ("The
unicycle is slower with the exact Hessian") has a run's table.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

import ergodic_sddp as es
from ergodic_sddp.apps.study import StudyConfig, build_problem, initial_guess

from .peers import unicycle

EXAMPLES = ("image_diff_drive", "two_agents", "single_integrator_3d", "limits_unicycle")
HESSIANS = ("exact", "gauss-newton")


def line(label: str, problem, guess, method: str, options: es.SolverOptions) -> None:
    cells = []
    for hessian in HESSIANS:
        start = time.perf_counter()
        sol = es.solve(problem, guess, method, options=dataclasses.replace(options, hessian=hessian))
        passes = sum(r.passes for r in sol.history)
        cells.append(
            f"{hessian}: {sol.iterations} it. ({passes} passes) cost {sol.cost:.6f} {sol.result.name} "
            f"{time.perf_counter() - start:.0f} s"
        )
    print(f"{label:28s} " + " | ".join(cells), flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.hessians", description=__doc__.split("\n\n")[0])
    p.add_argument("--skip-examples", action="store_true", help="only the coarse problem and the unicycle")
    args = p.parse_args(argv)
    coarse_config = StudyConfig(dt=0.1, duration=10.0, K=4, normalization="orthonormal")
    coarse = build_problem(coarse_config, 0.5)
    capped = es.SolverOptions(max_iterations=1000)
    for method in ("ddp", "sddp"):
        line(f"coarse problem, {method}", coarse, initial_guess(coarse_config), method, capped)
    for T in (20, 200, 1000):
        line(f"unicycle T = {T}", unicycle(horizon=T), np.zeros((T, 2)), "ddp", es.SolverOptions())
    if not args.skip_examples:
        for name in EXAMPLES:
            loaded = es.load_problem(f"examples/{name}.toml")
            line(name, loaded.problem, loaded.initial_guess(), loaded.method, loaded.options)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
