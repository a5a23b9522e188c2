"""Small closed-loop Monte Carlo cases, and the script that wrote tests/data/montecarlo_reference.npz:
what ``es.simulate`` returned for them, so that a change to how the Monte Carlo computes can be
checked against the numbers it gave before (tests/test_montecarlo_reference.py).

The policies are fixed arrays (a noise-free rollout of a constant input and seeded random
gains), not solver output, so the file does not depend on the solver. The stored results
were computed by an independent earlier implementation of the Monte Carlo (commit 233fec4); running
this script again overwrites them with the current code's numbers, which is only right after
a deliberate change of results.

    PYTHONPATH=src python tests/montecarlo_cases.py
"""
from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ergodic_sddp as es  # noqa: E402
from helpers import paper_problem  # noqa: E402

OUT = Path(__file__).resolve().parent / "data" / "montecarlo_reference.npz"
SEED = 7
HORIZON, DT, BASIS_K, ROLLOUTS = 30, 0.05, 4, 20

# name: (problem options, simulate options, input u, gain scale). Cases that differ only in
# numbers (states, diverging) share one compiled program; each other case compiles its own.
CASES = {
    "states": ({"sigma": 0.3}, {}, (0.3, 0.8), 0.5),
    "none": ({"sigma": 0.3}, {"feedback": "none", "batch_size": 16}, (0.3, 0.8), 0.5),
    "per_step": ({"sigma": 0.3}, {"noise_reading": "per-step", "substeps": 2}, (0.3, 0.8), 0.5),
    "some_states": ({"sigma": 0.3}, {"feedback_states": (0, 2, 5)}, (0.3, 0.8), 0.5),
    "diverging": ({"sigma": 3.0}, {"divergence_bound": 1e3}, (0.05, 2.0), 0.2),
    "bounded": ({"sigma": 0.5, "bounds": 0.3}, {"substeps": 3}, (0.3, 0.8), 2.0),
}


def build(case):
    """The problem, the policy (an object with x, u, K) and the simulate options of a case."""
    popts, sopts, u_const, gain = CASES[case]
    popts = dict(popts)
    bound = popts.pop("bounds", None)
    prob = paper_problem(horizon=HORIZON, dt=DT, K=BASIS_K, **popts)
    if bound is not None:
        prob = es.ErgodicProblem(prob.system, prob.basis, prob.density, explored=prob.explored, q=prob.q,
                                 qf=prob.qf, R=prob.R, x0=prob.x0, dt=prob.dt, horizon=prob.horizon,
                                 boundary=prob.boundary, control_bounds=([-bound, -bound], [bound, bound]))
    u = np.tile(np.asarray(u_const, dtype=np.float64), (HORIZON, 1))
    x = [np.asarray(prob.initial_state)]
    for k in range(HORIZON):
        x.append(np.asarray(prob.step_mean(x[-1], u[k])))
    rng = np.random.default_rng(sum(map(ord, case)))
    K = gain * rng.normal(size=(HORIZON, 2, prob.state_dim))
    return prob, SimpleNamespace(x=np.stack(x), u=u, K=K), sopts


def main():
    data = {}
    for case in CASES:
        prob, pol, sopts = build(case)
        mc = es.simulate(prob, pol, ROLLOUTS, seed=SEED, **sopts)
        data.update({f"{case}/x": pol.x, f"{case}/u": pol.u, f"{case}/K": pol.K, f"{case}/cost": mc.cost,
                     f"{case}/states": mc.states, f"{case}/controls": mc.controls, f"{case}/diverged": mc.diverged})
        data.update({f"{case}/term_{name}": value for name, value in mc.terms.items()})
        clipped = 0 if prob.control_bounds is None else float(np.mean(np.abs(mc.controls) >= 0.3 - 1e-12))
        print(f"{case}: diverged {int(mc.diverged.sum())}, cost median {np.median(mc.cost):.4g} "
              f"std {np.std(mc.cost[~mc.diverged]):.3g}, clipped {clipped:.2f}")
    np.savez_compressed(OUT, **data)
    print("wrote", OUT)


if __name__ == "__main__":
    main()
