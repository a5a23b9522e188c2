"""S-DDP on the total merit against eq. (4)'s fixed point, in the paper's study (issue 31, item 6).

    python -m benchmarks.total_merit [--sigmas 0.2 0.4 0.6] [--rollouts 1000] [--dt 0.05 --K 4]

For each sigma_s: the study's S-DDP answer (eq. (4)'s self-consistent point, ``es.solve`` with the
study's settings from its guess), then the total merit M(U; W(U)) — the noise model differentiated
through, :func:`ergodic_sddp.solver.stationarity.total_merit` — minimized from that answer by
L-BFGS (scipy's, on the jitted value and gradient; one gradient of the study's problem takes
about 4 s on two cores, hence ``--dt``/``--K`` for a coarser copy of the study); the feedback gains at the new nominal from the
solver's backward pass there (``max_iterations=0``). Both policies are simulated on the same noise
(the study's seed for that sigma, its 1000 rollouts, feedback on the sensor states) and compared as
the study compares S-DDP with DDP: per-rollout paired differences (total - eq. 4) with 95 % intervals.
docs/decisions.md ("S-DDP on the total merit") has a run's table.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import minimize

import ergodic_sddp as es
from ergodic_sddp.apps.compare import paired_difference, worst_finite
from ergodic_sddp.apps.study import PAPER_SIGMAS, StudyConfig, build_problem, initial_guess, noise_seed
from ergodic_sddp.solver.stationarity import total_merit


def minimized(problem, u0, max_iterations: int):
    """L-BFGS on the total merit from ``u0``: (controls, iterations, merit before, merit after, |grad| after)."""
    shape = u0.shape
    value_and_grad = jax.jit(jax.value_and_grad(total_merit(problem)))

    def fun(flat):
        v, g = value_and_grad(jnp.asarray(flat.reshape(shape)))
        return float(v), np.asarray(g, np.float64).reshape(-1)

    before = fun(u0.reshape(-1))[0]
    # ftol 0: stop on the projected gradient (gtol) or the iteration cap, not on a small decrease
    out = minimize(
        fun,
        u0.reshape(-1),
        jac=True,
        method="L-BFGS-B",
        options=dict(maxiter=max_iterations, gtol=1e-9, ftol=0.0, maxcor=30),
    )
    return out.x.reshape(shape), int(out.nit), before, float(out.fun), float(np.linalg.norm(out.jac))


def closed_loop(problem, sol, config: StudyConfig, sigma: float):
    mc = es.simulate(
        problem,
        sol,
        config.rollouts,
        seed=noise_seed(config.seed, sigma),
        feedback="states",
        store_states=False,
        batch_size=min(config.rollouts, 1000),
    )
    ergodic = mc.terms["ergodic_cost"]
    return {"ergodic_cost": ergodic, "cost": ergodic + mc.terms["control"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.total_merit", description=__doc__.split("\n\n")[0])
    p.add_argument("--sigmas", type=float, nargs="+", default=[s for s in PAPER_SIGMAS if s > 0])
    p.add_argument("--rollouts", type=int, default=1000)
    p.add_argument("--max-iterations", type=int, default=3000, help="L-BFGS iterations (default 3000)")
    p.add_argument("--dt", type=float, default=StudyConfig.dt, help="the study's step (default 0.01)")
    p.add_argument("--K", type=int, default=StudyConfig.K, help="the study's coefficients per axis (default 8)")
    args = p.parse_args(argv)
    config = StudyConfig(rollouts=args.rollouts, dt=args.dt, K=args.K)
    guess = initial_guess(config)
    for sigma in args.sigmas:
        problem = build_problem(config, sigma)
        t0 = time.perf_counter()
        fixed = es.solve(problem, guess, "sddp", max_iterations=config.max_iterations, tolerance=config.tolerance)
        u, nit, before, after, grad = minimized(problem, fixed.u, args.max_iterations)
        total = es.solve(problem, u, "sddp", max_iterations=0)  # its gains at the new nominal
        cert = es.stationarity(problem, total)
        print(
            f"sigma {sigma:g}: eq. (4) answer {fixed.iterations} it., total merit {before:.6f} -> {after:.6f} "
            f"by {nit} L-BFGS it. (|grad| {grad:.2e}); at the new nominal the fixed-W gradient is "
            f"{cert.gradient:.2e}; max |du| {np.abs(u - fixed.u).max():.3f} ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
        a, b = closed_loop(problem, total, config, sigma), closed_loop(problem, fixed, config, sigma)
        for q in ("ergodic_cost", "cost"):
            cap = worst_finite(a[q], b[q])
            d = paired_difference(a[q], b[q], cap)
            med_a, med_b = (
                np.median(np.where(np.isfinite(a[q]), a[q], np.inf)),
                np.median(np.where(np.isfinite(b[q]), b[q], np.inf)),
            )
            print(
                f"  {q:12s} median total {med_a:.4f} eq.(4) {med_b:.4f}; paired total - eq.(4) "
                f"{d['mean']:+.4f} [{d['ci95'][0]:+.4f}, {d['ci95'][1]:+.4f}], total lower in "
                f"{100 * d['a_better']:.0f} %; diverged {int(np.sum(~np.isfinite(a[q])))} / "
                f"{int(np.sum(~np.isfinite(b[q])))}",
                flush=True,
            )
        print(
            f"  expected cost (solver's prediction): total {total.expected_cost:.4f}, eq.(4) {fixed.expected_cost:.4f}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
