"""``python -m benchmarks.bench --peers``: our DDP against Crocoddyl's on Crocoddyl's unicycle.

The problem is Crocoddyl's ``ActionModelUnicycle``: state (x, y, theta), input (v, w), Euler
step x' = x + (v cos theta, v sin theta, w) dt with dt = 0.1, stage cost 1/2 (10^2 |x|^2 +
1^2 |u|^2) and terminal cost 1/2 10^2 |x|^2 (Crocoddyl does not multiply costs by dt, so our
running cost is divided by it), from x0 = (-1, -1, 1) and u = 0. Both solvers reach the same
optimum (the costs are printed). Crocoddyl is the optional extra ``peers``; without it only our
numbers are reported. Times are the minimum over repeats, after compilation. Ours runs with
Crocoddyl's own model of the step (``hessian="gauss-newton"``: its action model gives no second
derivatives of the dynamics), so the two solvers take the same kind of iteration.
"""

from __future__ import annotations

import time

import numpy as np

DT, WEIGHTS, X0 = 0.1, (10.0, 1.0), (-1.0, -1.0, 1.0)
BATCH = 64
HESSIAN = "gauss-newton"  # Crocoddyl's model of the step


def unicycle(x0=X0, horizon=200):
    """Crocoddyl's unicycle as an :class:`~ergodic_sddp.ControlProblem` (module-level functions, so
    that every problem of one horizon shares one compilation)."""
    import jax.numpy as jnp
    import ergodic_sddp as es

    system = es.StochasticSystem(drift=_drift, diffusion=None, noise_intensity=0.0, name="unicycle (Crocoddyl)")
    return es.ControlProblem(
        system, running_cost=_running, terminal_cost=_terminal, x0=jnp.asarray(x0, float), dt=DT, horizon=horizon
    )


def _drift(x, u):
    import jax.numpy as jnp

    return jnp.stack([u[0] * jnp.cos(x[2]), u[0] * jnp.sin(x[2]), u[1]])


def _running(x, u, t):
    import jax.numpy as jnp

    return 0.5 * (WEIGHTS[0] ** 2 * jnp.sum(x**2) + WEIGHTS[1] ** 2 * jnp.sum(u**2)) / DT


def _terminal(x):
    import jax.numpy as jnp

    return 0.5 * WEIGHTS[0] ** 2 * jnp.sum(x**2)


def starts(n, seed=0):
    """``n`` initial states around X0 (the batch's problems differ only in x0)."""
    return np.asarray(X0) + np.random.default_rng(seed).uniform(-0.5, 0.5, (n, 3))


def ours(horizon, repeats, x0s=None):
    """(seconds, cost) of our DDP on one problem; with ``x0s``, of ``solve_many`` over them."""
    import ergodic_sddp as es

    if x0s is None:
        run = lambda: [es.solve(unicycle(X0, horizon), np.zeros((horizon, 2)), method="ddp", hessian=HESSIAN)]
    else:
        problems = [unicycle(x, horizon) for x in x0s]
        run = lambda: es.solve_many(problems, [np.zeros((horizon, 2))] * len(problems), method="ddp", hessian=HESSIAN)
    return _best(run, repeats, lambda sols: sols[0].cost)


def crocoddyl_available() -> bool:
    try:
        import crocoddyl  # noqa: F401
    except ImportError:
        return False
    return True


def crocoddyl_problem(crocoddyl, x0, horizon):
    """Crocoddyl's ShootingProblem of its unicycle from ``x0`` over ``horizon`` nodes, on one thread.

    ``nthreads = 1``: the default is 2 even in wheels built without multithreading, and in a process
    that has run JAX it then adds a fixed delay to every Crocoddyl solve (0.3-3 s under load, issue 35),
    which made the ratio ours / Crocoddyl's look many times better than it is. Our solves run on one
    process's threads too; the comparison is of one solver against one solver."""
    model = crocoddyl.ActionModelUnicycle()
    model.costWeights = np.asarray(WEIGHTS)
    model.dt = DT
    problem = crocoddyl.ShootingProblem(np.asarray(x0, float), [model] * horizon, model)
    problem.nthreads = 1
    return problem


def theirs(horizon, repeats, x0s=None):
    """(seconds, cost) of Crocoddyl's SolverDDP (C++ model), one problem or a Python loop over ``x0s``."""
    import crocoddyl

    def one(x0):
        solver = crocoddyl.SolverDDP(crocoddyl_problem(crocoddyl, x0, horizon))
        solver.solve([], [], 1000)
        return solver.cost

    run = (lambda: [one(X0)]) if x0s is None else (lambda: [one(x) for x in x0s])
    return _best(run, repeats, lambda costs: costs[0])


def _best(run, repeats, cost_of):
    cost = cost_of(run())  # compiles
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        run()
        times.append(time.perf_counter() - t)
    return min(times), float(cost)


def bench_peers(repeats, log) -> dict:
    """Per-solve times at T = 20, 200, 1000 and a batch of 64 at T = 200; ratios ours / Crocoddyl's."""
    have = crocoddyl_available()
    if not have:
        log("  Crocoddyl not installed (pip install 'ergodic-sddp[peers]'): our numbers only")
    result = {"crocoddyl_nthreads": 1} if have else {}  # (crocoddyl_problem: the docs tables read it)
    cases = [(20, None), (200, None), (1000, None), (200, starts(BATCH))]
    for horizon, x0s in cases:
        key = f"T{horizon}" if x0s is None else f"batch_T{horizon}"
        sec, cost = ours(horizon, repeats, x0s)
        line = f"  {key}: ours {1e3 * sec:.2f} ms (cost {cost:.6g})"
        result[f"unicycle_ours_ms_{key}"] = 1e3 * sec
        if have:
            csec, ccost = theirs(horizon, repeats, x0s)
            result[f"unicycle_crocoddyl_ms_{key}"] = 1e3 * csec
            result[f"unicycle_{'batch_' if x0s is not None else ''}ratio_T{horizon}"] = sec / csec
            line += f", Crocoddyl {1e3 * csec:.2f} ms (cost {ccost:.6g}), ratio {sec / csec:.1f}"
        log(line)
    return result
