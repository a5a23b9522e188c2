"""How far from the machine's limits: compilation in a new process, kernels per scan step, and
the arithmetic floor of one S-DDP iteration (parts of ``python -m benchmarks.bench``).

- **Compilation in a new process.** JAX's persistent cache skips XLA's compilation but not
  JAX's tracing and lowering, so the time a second process spends before its first iteration is
  what a user of the command line waits for. Measured in fresh subprocesses sharing one empty
  cache folder: the first fills it, the next three read it (their median is reported: one such
  process varies by ±20 % on a small VM). Each times its first solve of one
  iteration and then the same solve again; the difference is the compilation (tracing, lowering,
  compiling or reading the cache), the repeat is the solve itself (0.35 s on the paper problem:
  its first iterate's exact pass fails, and the final policy raises mu pass by pass).
- **Kernels per scan step.** XLA on the CPU runs each instruction left after fusion in a
  ``while`` body as its own kernel, once per step, and the steps run one after the other: the
  count in the backward and forward bodies is the per-step overhead to cut.
- **The floor.** The floating-point operations of one iteration (XLA's cost analysis of one
  step of the backward pass and of the closed-loop rollout, times the horizon) divided by the
  rate this machine reaches on large batched matrix products, measured in the same run. The
  ratio ``sddp_iteration_ms / floor_ms`` says how much of an iteration is arithmetic.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ergodic_sddp.core.programs import jit

REPOSITORY = Path(__file__).resolve().parents[1]  # the child imports benchmarks/ from there

# The child of compile_in_new_process: build the paper problem, time its first solve of one
# iteration (tracing, lowering, compilation or cache reads, the run), then the same solve again
# (the run alone), and print them as JSON.
_FIRST_SOLVE = """
import json, time
t0 = time.perf_counter()
import ergodic_sddp as es
from benchmarks.bench import bench_guess, bench_problem
es.enable_compile_cache()
prob = bench_problem()
t1 = time.perf_counter()
es.solve(prob, bench_guess(prob.horizon), max_iterations=1)
t2 = time.perf_counter()
es.solve(prob, bench_guess(prob.horizon), max_iterations=1)
t3 = time.perf_counter()
print(json.dumps({"import_build_seconds": t1 - t0, "first_solve_seconds": t2 - t1, "solve_seconds": t3 - t2}))
"""


def compile_in_new_process(log, warm_children: int = 3) -> dict:
    """First solve (1 iteration) of the paper problem in a new process: empty cache, then filled.

    The filled-cache number is the median over ``warm_children`` processes: on this 2-core VM one
    process measured anywhere in 1.2-1.9 s from one minute to the next (BENCHMARKS.md)."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "ERGODIC_SDDP_CACHE": cache}
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        runs = []
        for _ in range(1 + warm_children):
            out = subprocess.run(
                [sys.executable, "-c", _FIRST_SOLVE],
                env=env,
                check=True,
                cwd=REPOSITORY,
                capture_output=True,
                text=True,
            ).stdout
            runs.append(json.loads(out.strip().splitlines()[-1]))
    compile_seconds = [run["first_solve_seconds"] - run["solve_seconds"] for run in runs]
    cold, warms = compile_seconds[0], compile_seconds[1:]
    median = int(np.argsort(warms)[len(warms) // 2])
    warm, middle = warms[median], runs[1 + median]
    log(
        f"  compilation in a new process: {cold:.2f} s with an empty cache, {warm:.2f} s with it filled "
        f"(median of {len(warms)} processes: {', '.join(f'{w:.2f}' for w in warms)}; in that one the first solve "
        f"{middle['first_solve_seconds']:.2f} s, the same solve again {middle['solve_seconds']:.2f} s; "
        f"import and problem building {middle['import_build_seconds']:.2f} s besides)"
    )
    return {
        "compile_seconds_new_process": cold,
        "compile_seconds_cached": warm,
        "compile_seconds_cached_all": warms,
        "first_solve_seconds_cached": middle["first_solve_seconds"],
        "import_build_seconds": middle["import_build_seconds"],
    }


def _body_kernels(hlo_text: str) -> list[int]:
    """Instructions that run as kernels in each ``while`` body of optimized HLO text (free ones
    excluded: parameters, constants, tuples, tuple reads, bitcasts)."""
    bodies = set()
    for line in hlo_text.splitlines():
        if " while(" in line and "body=" in line:
            bodies.add(line.split("body=")[1].split(",")[0].split(")")[0].strip().lstrip("%"))
    free = ("parameter(", "constant(", "tuple(", "get-tuple-element(", "bitcast(")
    counts, current, n = [], None, 0
    for line in hlo_text.splitlines():
        head = line.strip()
        if current is None:
            name = head.split(" ")[0].lstrip("%")
            if head.endswith("{") and name in bodies:
                current, n = name, 0
        elif head == "}":
            counts.append(n)
            current = None
        elif "=" in head and not any(f in head for f in free):
            n += 1
    return counts


def _compiled(fn, *args):
    return jit(fn).lower(*args).compile()


def _flops(compiled) -> float:
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost.get("flops", 0.0))


def _passes(prob, xs, us):
    """The backward pass (S-DDP, second-order, W recursion) and one closed-loop trial rollout."""
    import jax.numpy as jnp
    from ergodic_sddp.solver.backward import noise_rows, structured_backward
    from ergodic_sddp.solver.linesearch import trial_rollout

    backward = lambda p, x, v: structured_backward(p, x, v, 1e-6, 1.0, True, True)
    bw = backward(prob, xs, us)
    noise_fn = noise_rows(prob, True, 1.0)
    forward = lambda p, x, v: trial_rollout(p, x, v, bw.k, bw.K, bw.noise_hessian, jnp.asarray(1.0), noise_fn).merit
    return backward, forward


def kernels_and_floor(log, bench_problem, bench_guess, sddp_iteration_ms=None, repeats=5) -> dict:
    """Kernels per step of the two scans and the arithmetic floor of one iteration of the problem
    ``bench_problem(horizon=...)`` from the input ``bench_guess(horizon)``."""
    import jax.numpy as jnp
    from ergodic_sddp.solver.driver import rollout

    def along(prob):
        u = bench_guess(prob.horizon)
        xs, _ = rollout(prob, u)
        return jnp.asarray(xs), jnp.asarray(u)

    prob = bench_problem()
    xs, us = along(prob)
    backward, forward = _passes(prob, xs, us)
    kernels = {
        "backward": _body_kernels(_compiled(backward, prob, xs, us).as_text()),
        "forward": _body_kernels(_compiled(forward, prob, xs, us).as_text()),
    }
    # one step (a horizon of 1 has no loop left) times the horizon: cost analysis counts a loop body once
    one = bench_problem(horizon=1)
    xs1, us1 = along(one)
    b1, f1 = _passes(one, xs1, us1)
    flops = prob.horizon * (_flops(_compiled(b1, one, xs1, us1)) + _flops(_compiled(f1, one, xs1, us1)))
    rate = matmul_rate(repeats)
    floor_ms = flops / rate * 1e3
    res = {
        "backward_kernels_per_step": max(kernels["backward"], default=0),
        "forward_kernels_per_step": max(kernels["forward"], default=0),
        "sddp_iteration_flops": flops,
        "matmul_flops_per_s": rate,
        "floor_ms": floor_ms,
    }
    line = (
        f"  kernels per step: backward {res['backward_kernels_per_step']}, forward "
        f"{res['forward_kernels_per_step']}; one S-DDP iteration {flops / 1e6:.0f} Mflop, at the "
        f"{rate / 1e9:.1f} Gflop/s of large batched products {floor_ms:.2f} ms"
    )
    if sddp_iteration_ms:
        res["floor_ratio"] = sddp_iteration_ms / floor_ms
        line += f"; measured {sddp_iteration_ms:.1f} ms = {res['floor_ratio']:.1f}x the floor"
    log(line)
    return res


def matmul_rate(repeats=5, batch=8, size=384) -> float:
    """Flop/s of float64 batched (batch, size, size) products on this device (best of repeats)."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.PRNGKey(0), (batch, size, size), dtype=jnp.float64)
    f = jax.jit(lambda m: m @ m)
    jax.block_until_ready(f(a))
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f(a))
        best = min(best, time.perf_counter() - t)
    return 2.0 * batch * size**3 / best
