"""``python -m benchmarks.bench`` (``make bench``): speed benchmarks (the numbers in BENCHMARKS.md).

Every timing is the median of ``--repeats`` runs in this process, with min and max;
compilation is timed separately. Parts: (1) the paper problem at sigma = 0.5, S-DDP and
DDP to convergence; (2) structured versus dense backward pass on one iterate; (3) closed-
loop Monte Carlo throughput; (3b) one line-search candidate versus a batch of them; (4) scaling of the iteration time in K and N with fitted
exponents; (5) wall time of the full default ``ergodic-sddp reproduce`` (a subprocess, with an
empty and a filled compilation cache); (8) compilation in a new process, kernels per scan step
and the arithmetic floor (bench_limits.py); (9) Crocoddyl's unicycle when Crocoddyl is installed;
and at the end every speed target with its number, met or not.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from ergodic_sddp.core.programs import jit


class _OneLineParser(argparse.ArgumentParser):
    """Usage mistakes as one line naming the flag, exit 2 (the command line's convention)."""

    def error(self, message):
        message = message[len("argument ") :] if message.startswith("argument --") else message
        print(f"error: {message} (see `{self.prog} --help`)", file=sys.stderr)
        sys.exit(2)


def _at_least_one(text: str) -> int:
    """A whole number >= 1, also written as 1e3."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if not value.is_integer() or value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return int(value)


def parser() -> argparse.ArgumentParser:
    p = _OneLineParser(
        prog="python -m benchmarks.bench",
        description="speed benchmarks: solver, backward passes, Monte Carlo, scaling, reproduce",
    )
    p.add_argument("--json", default=None, help="write the numbers to this JSON file")
    p.add_argument(
        "--repeats", type=_at_least_one, default=5, help="repetitions per timing (median, min-max; default 5)"
    )
    p.add_argument("--solve-repeats", type=_at_least_one, default=2, help="repetitions of the full solves (default 2)")
    p.add_argument("--skip-reproduce", action="store_true", help="do not time the full default reproduce")
    p.add_argument(
        "--peers",
        action="store_true",
        help="instead: our DDP against Crocoddyl's on Crocoddyl's unicycle (Crocoddyl: the extra 'peers')",
    )
    p.add_argument(
        "--sweep",
        nargs="?",
        const="examples/sweeps/noise_spread.toml",
        default=None,
        metavar="FILE",
        help="instead: throughput of `ergodic-sddp sweep` on FILE (default: the example sweep)",
    )
    return p


def main(argv=None) -> int:
    """Run the benchmarks of ``argv``: a refused flag is one line and exit 2, Ctrl-C one line and 130."""
    args = parser().parse_args(argv)
    from ergodic_sddp.core import programs
    from ergodic_sddp.core.checks import ParameterError
    from ergodic_sddp.core.compile_cache import enable_compile_cache

    try:
        programs.choice()  # the XLA options variable, checked before any work
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    enable_compile_cache()  # as the command line does: what its users' second runs read
    try:
        return run(args)
    except ParameterError as exc:  # a flag's value refused before any benchmark ran
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: bench stopped; a --json file is written whole or not at all", file=sys.stderr)
        return 130


def iteration_seconds(problem, u_init, method="sddp", iterations=10):
    """Time of one solver iteration: (solve of 1 + n iterations - solve of 1) / n, both compiled,
    so the rollout of u_init and the final gains cancel out."""
    from ergodic_sddp.solver.driver import solve

    run = lambda n: solve(problem, u_init, method=method, max_iterations=n).solve_seconds
    run(1)
    return (run(1 + iterations) - run(1)) / iterations


def _stats(samples):
    a = np.asarray(samples, dtype=float)
    return {"median": float(np.median(a)), "min": float(a.min()), "max": float(a.max()), "n": int(a.size)}


def _time(fn, repeats):
    import jax

    jax.block_until_ready(fn())  # warm (compiled)
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t)
    return _stats(out)


# The paper problem of the benchmarks (sigma = 0.5, K = 8, N = 1000) and its initial input.


def bench_problem(sigma=0.5, K=8, horizon=1000, dt=0.01):
    from ergodic_sddp.apps.study import StudyConfig, build_problem

    cfg = StudyConfig(K=K, dt=dt, duration=horizon * dt)
    return build_problem(cfg, sigma)


def bench_guess(horizon):
    u = np.zeros((horizon, 2))
    u[:, 0], u[:, 1] = 0.05, 0.1
    return u


def bench_solves(repeats, log):
    from ergodic_sddp.solver import driver as solver

    prob = bench_problem()
    res = {}
    first = solver.solve(prob, bench_guess(prob.horizon), max_iterations=1).solve_seconds
    res["compile_seconds"] = first - solver.solve(prob, bench_guess(prob.horizon), max_iterations=1).solve_seconds
    for method in ("sddp", "ddp"):
        # warm the cache: max_iterations up to 1024 share one compilation (the history length), so
        # the timed solves below are not compiled again (with 2000 they were, and the compilation
        # was counted in the iteration time)
        solver.solve(prob, bench_guess(prob.horizon), method=method, max_iterations=3)
        walls, per_it, its = [], [], []
        for _ in range(repeats):
            sol = solver.solve(prob, bench_guess(prob.horizon), method=method, max_iterations=1000)
            walls.append(sol.solve_seconds)
            its.append(sol.iterations)
            per_it.append(sol.solve_seconds / max(sol.iterations, 1))
        res[f"{method}_history"] = sol.history
        res[method] = {
            "wall_seconds": _stats(walls),
            "iteration_ms": _stats(np.array(per_it) * 1e3),
            "iterations": int(np.median(its)),
            "converged": bool(sol.converged),
            "status": sol.status,
            "cost": sol.cost,
            "expected_cost": sol.expected_cost,
        }
        log(
            f"  {method}: {res[method]['iterations']} iterations, {res[method]['wall_seconds']['median']:.2f} s, "
            f"{res[method]['iteration_ms']['median']:.1f} ms/iteration, cost {sol.cost:.4f}, "
            f"expected {sol.expected_cost:.4f}"
        )
    return res


def bench_backward(repeats, log):
    import jax.numpy as jnp
    from ergodic_sddp.solver.backward import dense_backward, structured_backward
    from ergodic_sddp.solver.driver import rollout

    prob = bench_problem()
    u = bench_guess(prob.horizon)
    xs, _ = rollout(prob, u)
    xs, us = jnp.asarray(xs), jnp.asarray(u)
    # The first-order expansion: the dense pass's exact second-order data would hold the (n, n + p,
    # n + p) Hessian of every state row at every step, 10 GB at n = 85, N = 1000 (the structured pass
    # keeps only the sensor rows'), so the dense one is compared where it can run.
    fast = jit(lambda p, x, v: structured_backward(p, x, v, 0.0, 1.0, False))
    slow = jit(lambda p, x, v: dense_backward(p, x, v, 0.0, 1.0, False))
    tf = _time(lambda: fast(prob, xs, us), repeats)
    ts = _time(lambda: slow(prob, xs, us), max(2, repeats // 2))
    a, b = fast(prob, xs, us), slow(prob, xs, us)
    diff = float(jnp.max(jnp.abs(a.K - b.K)) / jnp.max(jnp.abs(b.K)))
    log(
        f"  structured {tf['median'] * 1e3:.1f} ms, dense {ts['median'] * 1e3:.1f} ms, "
        f"ratio {ts['median'] / tf['median']:.1f}x, max rel gain difference {diff:.1e}"
    )
    return {
        "structured_ms": {k: (v * 1e3 if k != "n" else v) for k, v in tf.items()},
        "dense_ms": {k: (v * 1e3 if k != "n" else v) for k, v in ts.items()},
        "ratio": ts["median"] / tf["median"],
        "gain_rel_diff": diff,
    }


MC_TARGET = 5e6  # rollout-steps/s (issue 17)


def bench_monte_carlo(repeats, log):
    """1000 rollouts x N steps of the paper problem (gains on the sensor states), and in the same
    run two of its pieces alone: the normal draws and the coverage (z and its cost integrated
    from a path of chi, in blocks of steps, as the Monte Carlo does after moving the sensor)."""
    from ergodic_sddp.simulation.montecarlo import simulate
    from ergodic_sddp.solver.driver import solve

    prob = bench_problem()
    sol = solve(prob, bench_guess(prob.horizon), max_iterations=5)
    simulate(prob, sol, 1000, seed=0, store_states=False)
    times = []
    for r in range(repeats):
        t = time.perf_counter()
        simulate(prob, sol, 1000, seed=r, store_states=False)
        times.append(time.perf_counter() - t)
    st = _stats(times)
    steps = 1000 * prob.horizon
    rate = steps / st["median"]
    pieces = _monte_carlo_pieces(prob, np.asarray(sol.x), repeats)
    log(
        f"  1000 rollouts x {prob.horizon} steps: {st['median']:.2f} s ({rate:.3g} rollout-steps/s; "
        f"best {steps / st['min']:.3g}; target {MC_TARGET:.0e} = {steps / MC_TARGET:.2f} s)"
    )
    log(
        f"  alone, same run: normal draws {pieces['draws_seconds']:.3f} s, coverage z and its cost "
        f"{pieces['coverage_seconds']:.3f} s (min of {repeats})"
    )
    return {"seconds": st, "rollout_steps_per_s": rate, "best_rollout_steps_per_s": steps / st["min"], **pieces}


def _monte_carlo_pieces(prob, x_nominal, repeats, rollouts=1000):
    """Seconds (min of repeats) of the Monte Carlo's normal draws and of its coverage integration
    (at the nominal sensor path, the same for every rollout) for ``rollouts`` x N steps."""
    import jax.numpy as jnp
    from ergodic_sddp.simulation.montecarlo import coverage_terms, normal_draws, rollout_keys

    keys = rollout_keys(0, 0, rollouts)
    m = prob.diffusion(jnp.asarray(x_nominal[0]), jnp.zeros(prob.control_dim)).shape[1]
    draws = jit(lambda k: normal_draws(prob, k, 1, m))
    chis = prob.chi(jnp.asarray(x_nominal[:-1, : prob.sensor_dim]))
    chis = jnp.broadcast_to(chis[:, None], (prob.horizon, rollouts) + chis.shape[1:])
    coverage = jit(lambda p, c: coverage_terms(p, c, 1))
    return {
        "draws_seconds": _time(lambda: draws(keys), repeats)["min"],
        "coverage_seconds": _time(lambda: coverage(prob, chis), repeats)["min"],
    }


def bench_linesearch(repeats, log, history=None):
    """One trial rollout versus the batched candidates of linesearch.py (4 and 8 step sizes),
    and the mean number of trials a sequential backtrack made per iteration of a solve."""
    import jax.numpy as jnp
    from ergodic_sddp.solver.backward import noise_rows, structured_backward
    from ergodic_sddp.solver.linesearch import trial_rollout, trial_rollouts
    from ergodic_sddp.solver.driver import rollout

    prob = bench_problem()
    u = bench_guess(prob.horizon)
    xs, _ = rollout(prob, u)
    xs, us = jnp.asarray(xs), jnp.asarray(u)
    bw = jit(lambda p, x, v: structured_backward(p, x, v, 0.0, 1.0, True))(prob, xs, us)
    noise_fn = noise_rows(prob, True, 1.0)
    one = jit(lambda p, a: trial_rollout(p, xs, us, bw.k, bw.K, bw.noise_hessian, a, noise_fn).merit)
    many = jit(lambda p, a: trial_rollouts(p, xs, us, bw.k, bw.K, bw.noise_hessian, a, noise_fn).merit)
    res = {"one_ms": _time(lambda: one(prob, 1.0), repeats)["median"] * 1e3}
    for count in (4, 8):
        res[f"batch{count}_ms"] = _time(lambda: many(prob, 0.5 ** jnp.arange(float(count))), repeats)["median"] * 1e3
    if history:
        trials = [1 - np.log2(r.step) if r.accepted else 30 for r in history]
        res["mean_sequential_trials"] = float(np.mean(trials))
    log(
        f"  one trial rollout {res['one_ms']:.2f} ms; 4 candidates at once {res['batch4_ms']:.2f} ms, "
        f"8 at once {res['batch8_ms']:.2f} ms; sequential trials per iteration {res.get('mean_sequential_trials', 0):.2f}"
    )
    return res


def bench_scaling(repeats, log):
    table = []

    def iteration_time(K, N):
        prob = bench_problem(K=K, horizon=N, dt=10.0 / N)
        return _stats([iteration_seconds(prob, bench_guess(N)) for _ in range(repeats)])

    for K in (4, 8, 12, 16):
        st = iteration_time(K, 1000)
        table.append({"K": K, "N": 1000, "n": 4 + (K + 1) ** 2, "iteration_ms": st["median"] * 1e3})
        log(f"  K={K:2d} N=1000: {st['median'] * 1e3:.1f} ms")
    for N in (500, 2000, 4000):
        st = iteration_time(8, N)
        table.append({"K": 8, "N": N, "n": 85, "iteration_ms": st["median"] * 1e3})
        log(f"  K= 8 N={N}: {st['median'] * 1e3:.1f} ms")
    byN = sorted((r["N"], r["iteration_ms"]) for r in table if r["K"] == 8)
    byK = sorted((r["n"], r["iteration_ms"]) for r in table if r["N"] == 1000)
    exp_N = float(np.polyfit(np.log([a for a, _ in byN]), np.log([b for _, b in byN]), 1)[0])
    exp_n = float(np.polyfit(np.log([a for a, _ in byK]), np.log([b for _, b in byK]), 1)[0])
    log(f"  fitted growth: time ~ N^{exp_N:.2f}, time ~ n^{exp_n:.2f} (n = 4 + (K+1)^2)")
    return {"table": table, "exponent_N": exp_N, "exponent_state_dim": exp_n}


def bench_batch(log, strategies=("loop", "threads", "vmap")):
    """8 S-DDP solves of the paper problem (sigma = 0 ... 0.7): solve_many against one by one."""
    from ergodic_sddp.solver.driver import solve, solve_many

    sigmas = [0.1 * i for i in range(8)]
    probs = [bench_problem(sigma=s) for s in sigmas]
    guesses = [bench_guess(probs[0].horizon)] * len(probs)
    solve(probs[0], guesses[0], max_iterations=1)
    t = time.perf_counter()
    singles = [solve(p, g, max_iterations=1000) for p, g in zip(probs, guesses)]
    one_by_one = time.perf_counter() - t
    res = {"one_by_one_seconds": one_by_one, "iterations": [s.iterations for s in singles]}
    for strategy in strategies:
        solve_many(probs, guesses, max_iterations=1, strategy=strategy)  # compiled before timing
        t = time.perf_counter()
        batch = solve_many(probs, guesses, max_iterations=1000, strategy=strategy)
        wall = time.perf_counter() - t
        same = max(float(np.max(np.abs(a.u - b.u))) for a, b in zip(singles, batch))
        res[strategy] = {"seconds": wall, "speedup": one_by_one / wall, "max_u_difference": same}
        log(
            f"  one by one {one_by_one:.1f} s, solve_many strategy={strategy} {wall:.1f} s: "
            f"{one_by_one / wall:.2f}x (max |u difference| {same:.1e})"
        )
    log(
        f"  iterations {res['iterations']}: a batch that iterates together costs at least the slowest member's "
        f"{max(res['iterations'])} iterations against {sum(res['iterations'])} in turn"
    )
    from ergodic_sddp.solver.driver import auto_strategy

    default = auto_strategy()
    res["speedup"] = res[default]["speedup"] if default in res else None
    res["default_strategy"] = default
    return res


# benchmarks/bench.py -> the repository's examples/
RECEDING_EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "receding_unicycle.toml"


def bench_receding(log):
    """examples/receding_unicycle.toml end to end (solve, Monte Carlo, receding horizon) as the CLI runs it."""
    example = RECEDING_EXAMPLE
    if not example.exists():
        log("  examples/receding_unicycle.toml not found (installed package): skipped")
        return None
    from ergodic_sddp.io.problem_file import load
    from ergodic_sddp.simulation.receding import receding_horizon
    from ergodic_sddp.solver.driver import solve

    loaded = load(example)
    prob = loaded.problem
    sol = solve(prob, loaded.initial_guess(), method=loaded.method, max_iterations=loaded.options.max_iterations)
    t = time.perf_counter()
    _, info = receding_horizon(
        prob,
        sol,
        loaded.receding["replan_every"],
        20,
        seed=0,
        method=loaded.method,
        max_iterations=loaded.receding.get("max_iterations", 30),
    )
    wall = time.perf_counter() - t
    log(f"  20 rollouts, {info['replans']} re-plans: {wall:.1f} s (compilation included)")
    return wall


def bench_reproduce(log):
    """The full default ``reproduce`` in a subprocess, twice with one new cache folder: first empty
    (every program compiled), then filled (what a second run on the same machine waits for)."""
    walls = []
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "ERGODIC_SDDP_CACHE": os.path.join(tmp, "cache")}
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        for run in ("cold", "warm"):
            t = time.perf_counter()
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "ergodic_sddp.apps.cli",
                    "reproduce",
                    "--out",
                    os.path.join(tmp, run),
                    "--no-progress",
                ],
                check=True,
                stdout=subprocess.DEVNULL,
                env=env,
            )
            walls.append(time.perf_counter() - t)
    log(f"  full default reproduce: {walls[0]:.1f} s with an empty compilation cache, {walls[1]:.1f} s with it filled")
    return walls


# (JSON key, bound, "max" or "min", what it measures): the targets of the speed work, checked at the end of a run
TARGETS = [
    ("reproduce_seconds", 30.0, "max", "default reproduce, empty cache"),
    ("reproduce_warm_seconds", 20.0, "max", "default reproduce, filled cache"),
    (
        "compile_seconds_cached",
        1.5,
        "max",
        "paper solver's compilation in a second process (first solve minus its repeat)",
    ),
    ("sddp_iteration_ms", 15.0, "max", "one S-DDP iteration of the paper problem"),
    ("mc_rollout_steps_per_s", MC_TARGET, "min", "closed-loop Monte Carlo, 1000 x 1000"),
    ("receding_seconds", 30.0, "max", "examples/receding_unicycle.toml"),
    # issue 35's table: Crocoddyl on one thread, both solvers alternated in one process (peers.py)
    ("unicycle_ratio_T20", 5.0, "max", "per solve, ours / Crocoddyl's, T = 20"),
    ("unicycle_ratio_T200", 3.0, "max", "per solve, ours / Crocoddyl's, T = 200"),
    ("unicycle_ratio_T1000", 2.0, "max", "per solve, ours / Crocoddyl's, T = 1000"),
    ("unicycle_batch_ratio_T20", 2.0, "max", "solve_many of 64 / Crocoddyl's loop, T = 20"),
    ("unicycle_batch_ratio_T200", 1.5, "max", "solve_many of 64 / Crocoddyl's loop, T = 200"),
]


def target_lines(result) -> list[str]:
    """One line per target: the measured number, the bound, met or not (or not measured)."""
    lines = []
    for key, bound, kind, what in TARGETS:
        value = result.get(key)
        if value is None:
            verdict, shown = "not measured", "-"
        else:
            met = value <= bound if kind == "max" else value >= bound
            verdict, shown = ("met" if met else "NOT met"), f"{value:.4g}"
        sign = "<=" if kind == "max" else ">="
        lines.append(f"  {key:28s} {shown:>10s}  (target {sign} {bound:g}: {verdict}; {what})")
    if result.get("floor_ratio") is not None:
        lines.append(f"  {'floor_ratio':28s} {result['floor_ratio']:10.3g}  (reported: sddp_iteration_ms / floor_ms)")
    return lines


def run(args) -> int:
    """The benchmarks ``args`` (parsed by :func:`parser`) choose; the numbers printed, and written to ``--json``."""
    if args.sweep:
        from .sweep_bench import main as sweep_bench

        return sweep_bench(args)
    import jax

    log = lambda m: print(m, flush=True)
    if args.peers:
        return _peers(args, log)
    info = {
        "date": time.strftime("%Y-%m-%d"),
        "machine": platform.platform(),
        "processor": platform.processor(),
        "cpus": os.cpu_count(),
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
    }
    log(f"machine: {info['machine']}, {info['cpus']} cpus, device {info['device']}")
    log("1. paper problem, sigma = 0.5 (n = 85, p = 2, N = 1000)")
    solves = bench_solves(args.solve_repeats, log)
    log(f"  compile (one iteration function): {solves['compile_seconds']:.2f} s")
    log("2. structured vs dense backward pass")
    bw = bench_backward(args.repeats, log)
    log("3. closed-loop Monte Carlo")
    mc = bench_monte_carlo(args.repeats, log)
    log("3b. line search: one candidate versus a batch of candidates")
    ls = bench_linesearch(args.repeats, log, solves.pop("sddp_history"))
    solves.pop("ddp_history")
    log("4. scaling (time of one S-DDP iteration)")
    sc = bench_scaling(args.repeats, log)
    log("6. batched solves: 8 S-DDP sigmas, solve_many vs one by one")
    batch = bench_batch(log)
    log("7. receding horizon example")
    receding = bench_receding(log)
    log("8. compilation in a new process; kernels per scan step; the arithmetic floor")
    from .bench_limits import compile_in_new_process, kernels_and_floor

    limits = {
        **compile_in_new_process(log),
        **kernels_and_floor(log, bench_problem, bench_guess, solves["sddp"]["iteration_ms"]["median"], args.repeats),
    }
    peers = {}
    from .peers import crocoddyl_available

    if crocoddyl_available():
        log("9. Crocoddyl's unicycle, DDP, both solvers in this process")
        from .peers import bench_peers

        peers = bench_peers(args.repeats, log)
    else:
        log("9. Crocoddyl's unicycle: skipped (install the extra 'peers' to compare)")
    reproduce = [None, None]
    if not args.skip_reproduce:
        log("5. full default reproduce (subprocess, compilation included)")
        reproduce = bench_reproduce(log)
    result = {
        **info,
        "sddp_iteration_ms": solves["sddp"]["iteration_ms"]["median"],
        "ddp_iteration_ms": solves["ddp"]["iteration_ms"]["median"],
        "sddp_iterations": solves["sddp"]["iterations"],
        "ddp_iterations": solves["ddp"]["iterations"],
        "sddp_solve_seconds": solves["sddp"]["wall_seconds"]["median"],
        "ddp_solve_seconds": solves["ddp"]["wall_seconds"]["median"],
        "compile_seconds": solves["compile_seconds"],
        "structured_speedup": bw["ratio"],
        "gain_rel_diff": bw["gain_rel_diff"],
        "mc_rollout_steps_per_s": mc["rollout_steps_per_s"],
        "mc_best_rollout_steps_per_s": mc["best_rollout_steps_per_s"],
        "reproduce_seconds": reproduce[0],
        "reproduce_warm_seconds": reproduce[1],
        **limits,
        **peers,
        "batch_speedup": batch["speedup"],
        "batch_speedup_vmap": batch.get("vmap", {}).get("speedup"),
        "receding_seconds": receding,
        "scaling": sc,
        "linesearch": ls,
        "details": {"solves": solves, "backward": bw, "mc": mc, "batch": batch},
    }
    log("targets (this run):")
    for line in target_lines(result):
        log(line)
    if args.json:
        from ergodic_sddp.io.store import write_text

        write_text(args.json, json.dumps(result, indent=2))  # atomic: never half a file, never through a link
        log(f"wrote {args.json}")
    return 0


def _peers(args, log) -> int:
    from .peers import bench_peers

    log(
        "unicycle (Crocoddyl's ActionModelUnicycle), DDP, Crocoddyl on one thread; after compilation the two"
        " solvers alternate, min / median of repeats"
    )
    result = {
        "date": time.strftime("%Y-%m-%d"),
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        **bench_peers(args.repeats, log),
    }
    log("targets (this run):")
    for line in target_lines(result):
        if line.split()[0].startswith("unicycle_"):
            log(line)
    if args.json:
        from ergodic_sddp.io.store import write_text

        write_text(args.json, json.dumps(result, indent=2))
        log(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
