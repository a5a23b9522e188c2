"""``python -m benchmarks.bench --peers``: our DDP against Crocoddyl's on Crocoddyl's unicycle.

The problem is Crocoddyl's ``ActionModelUnicycle``: state (x, y, theta), input (v, w), Euler
step x' = x + (v cos theta, v sin theta, w) dt with dt = 0.1, stage cost 1/2 (10^2 |x|^2 +
1^2 |u|^2) and terminal cost 1/2 10^2 |x|^2 (Crocoddyl does not multiply costs by dt, so our
running cost is divided by it), from x0 = (-1, -1, 1) and u = 0. Both solvers reach the same
optimum (the costs are printed). Crocoddyl is the optional extra ``peers``; without it only our
numbers are reported. Ours runs with Crocoddyl's own model of the step (``hessian="gauss-newton"``:
its action model gives no second derivatives of the dynamics), so the two solvers take the same
kind of iteration.

How it is timed (issue 35): Crocoddyl on one thread (``crocoddyl_problem``); after one untimed
solve each (compilation), the two solvers alternate in one process, repeat after repeat, the order
swapped every repeat, so that load on the machine falls on both alike; each repeat records the
wall time (``time.perf_counter``) and the process's CPU time (``time.process_time``); the minimum
and the median of the repeats are reported, with the iterations each solver took, the ratio per
solve (ours / Crocoddyl's, minimum over minimum) and the ratio per iteration (the same divided by
the ratio of the iteration counts).
"""

from __future__ import annotations

import statistics
import time

import numpy as np

DT, WEIGHTS, X0 = 0.1, (10.0, 1.0), (-1.0, -1.0, 1.0)
BATCH = 64
HESSIAN = "gauss-newton"  # Crocoddyl's model of the step
# (horizon, batch size or None for one problem): one problem at T = 20, 200, 1000 and 64 at T = 20, 200
CASES = ((20, None), (200, None), (1000, None), (20, BATCH), (200, BATCH))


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


def ours(horizon, x0s=None):
    """A solve of our DDP on one problem (``x0s`` None) or ``solve_many`` over ``x0s``, as a function
    of no arguments returning (cost of the first problem, iterations summed over the problems)."""
    import ergodic_sddp as es

    points = [X0] if x0s is None else list(x0s)

    def solve():
        problems = [unicycle(x, horizon) for x in points]  # built in the timed call, as Crocoddyl's are
        guesses = [np.zeros((horizon, 2))] * len(problems)
        if x0s is None:
            return [es.solve(problems[0], guesses[0], method="ddp", hessian=HESSIAN)]
        return es.solve_many(problems, guesses, method="ddp", hessian=HESSIAN)

    def run():
        sols = solve()
        return float(sols[0].cost), sum(int(s.iterations) for s in sols)

    return run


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


def theirs(horizon, x0s=None):
    """Crocoddyl's SolverDDP (C++ model) on one problem or a Python loop over ``x0s``, as
    :func:`ours`: a function of no arguments returning (cost of the first, iterations summed).
    The problems are built in the timed call, as ours are."""
    import crocoddyl

    def one(x0):
        solver = crocoddyl.SolverDDP(crocoddyl_problem(crocoddyl, x0, horizon))
        solver.solve([], [], 1000)
        return float(solver.cost), int(solver.iter)

    points = [X0] if x0s is None else list(x0s)

    def run():
        results = [one(x) for x in points]
        return results[0][0], sum(its for _, its in results)

    return run


def timed(run):
    """(wall seconds, CPU seconds of this process, what ``run()`` returned)."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = run()
    return time.perf_counter() - wall, time.process_time() - cpu, out


def alternate(runs: dict, repeats: int) -> dict:
    """Each of ``runs`` (name -> function of no arguments returning (cost, iterations)) once untimed
    (compilation), then ``repeats`` rounds of one timed call each, the order reversed every round.
    Returns, per name: the cost and iterations of its last call and its lists of wall and CPU
    seconds."""
    out = {}
    for name, run in runs.items():
        cost, iterations = run()
        out[name] = {"cost": cost, "iterations": iterations, "wall": [], "cpu": []}
    names = list(runs)
    for r in range(repeats):
        for name in names if r % 2 == 0 else names[::-1]:
            wall, cpu, (cost, iterations) = timed(runs[name])
            rec = out[name]
            rec["wall"].append(wall)
            rec["cpu"].append(cpu)
            rec["cost"], rec["iterations"] = cost, iterations
    return out


def case_key(horizon, batch):
    return f"T{horizon}" if batch is None else f"batch_T{horizon}"


def summarize(key, timings: dict) -> dict:
    """The BENCHMARKS.json fields of one case from :func:`alternate`'s record (``ours`` and, where
    Crocoddyl ran, ``crocoddyl``): per solver the minimum and median wall and CPU milliseconds and
    the iterations; the ratios ours / Crocoddyl's per solve (minimum wall over minimum wall, and
    median over median, and the same of CPU time) and per iteration."""
    fields = {}
    for name, rec in timings.items():
        fields[f"unicycle_{name}_ms_{key}"] = 1e3 * min(rec["wall"])
        fields[f"unicycle_{name}_median_ms_{key}"] = 1e3 * statistics.median(rec["wall"])
        fields[f"unicycle_{name}_cpu_ms_{key}"] = 1e3 * min(rec["cpu"])
        fields[f"unicycle_{name}_iterations_{key}"] = rec["iterations"]
    if "crocoddyl" in timings:
        a, b = timings["ours"], timings["crocoddyl"]
        prefix = "unicycle_batch_" if key.startswith("batch_") else "unicycle_"
        horizon = key.removeprefix("batch_")
        per_solve = min(a["wall"]) / min(b["wall"])
        fields[f"{prefix}ratio_{horizon}"] = per_solve
        fields[f"{prefix}median_ratio_{horizon}"] = statistics.median(a["wall"]) / statistics.median(b["wall"])
        fields[f"{prefix}cpu_ratio_{horizon}"] = min(a["cpu"]) / max(min(b["cpu"]), 1e-9)
        fields[f"{prefix}iteration_ratio_{horizon}"] = per_solve * b["iterations"] / max(a["iterations"], 1)
    return fields


def case_line(key, timings: dict, fields: dict) -> str:
    parts = []
    for name, rec in timings.items():
        parts.append(
            f"{name} {fields[f'unicycle_{name}_ms_{key}']:.2f} / {fields[f'unicycle_{name}_median_ms_{key}']:.2f} ms"
            f" (min / median wall; CPU {fields[f'unicycle_{name}_cpu_ms_{key}']:.2f} ms), "
            f"{rec['iterations']} iterations, cost {rec['cost']:.6g}"
        )
    line = f"  {key}: " + "; ".join(parts)
    if "crocoddyl" in timings:
        prefix = "unicycle_batch_" if key.startswith("batch_") else "unicycle_"
        horizon = key.removeprefix("batch_")
        line += (
            f"; ours / Crocoddyl's: {fields[f'{prefix}ratio_{horizon}']:.2f} per solve (median"
            f" {fields[f'{prefix}median_ratio_{horizon}']:.2f}, CPU {fields[f'{prefix}cpu_ratio_{horizon}']:.2f}),"
            f" {fields[f'{prefix}iteration_ratio_{horizon}']:.2f} per iteration"
        )
    return line


def bench_peers(repeats, log, cases=CASES) -> dict:
    """Both solvers alternated on every case of ``cases``; the fields of :func:`summarize`."""
    have = crocoddyl_available()
    if not have:
        log("  Crocoddyl not installed (pip install 'ergodic-sddp[peers]'): our numbers only")
    result: dict = {"crocoddyl_nthreads": 1, "peers_repeats": repeats} if have else {"peers_repeats": repeats}
    for horizon, batch in cases:
        key = case_key(horizon, batch)
        x0s = None if batch is None else starts(batch)
        runs = {"ours": ours(horizon, x0s)}
        if have:
            runs["crocoddyl"] = theirs(horizon, x0s)
        timings = alternate(runs, repeats)
        fields = summarize(key, timings)
        result.update(fields)
        log(case_line(key, timings, fields))
    return result
