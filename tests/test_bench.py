"""The speed benchmark's own arithmetic: the kernel count read from optimized HLO text, and the
targets' verdicts (a bound is met, missed or not measured)."""
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import bench, peers
from benchmarks.bench import TARGETS, target_lines
from benchmarks.bench_limits import _body_kernels
from helpers import stderr_of

HLO = """
HloModule m

%body.7 (p: (s64[], f64[3])) -> (s64[], f64[3]) {
  %p = (s64[], f64[3]) parameter(0)
  %i = s64[] get-tuple-element(%p), index=0
  %x = f64[3] get-tuple-element(%p), index=1
  %one = s64[] constant(1)
  %next = s64[] add(%i, %one)
  %f = f64[3] fusion(%x), kind=kLoop, calls=%fused
  %c = f64[3] custom-call(%f), custom_call_target="lapack"
  ROOT %t = (s64[], f64[3]) tuple(%next, %c)
}

%cond.8 (p: (s64[], f64[3])) -> pred[] {
  %p = (s64[], f64[3]) parameter(0)
  %i = s64[] get-tuple-element(%p), index=0
  %n = s64[] constant(5)
  ROOT %lt = pred[] compare(%i, %n), direction=LT
}

ENTRY %main (a: f64[3]) -> f64[3] {
  %a = f64[3] parameter(0)
  %w = (s64[], f64[3]) while(%t0), condition=%cond.8, body=%body.7
}
"""


def test_kernels_are_counted_in_loop_bodies_only():
    # add, fusion and custom-call run per step; parameter, constants, tuples and tuple reads are
    # free, and the loop condition is not a body
    assert _body_kernels(HLO) == [3]


def test_a_real_scan_body_counts_more_kernels_when_it_has_more_unfusable_work():
    def scan_of(body):
        f = lambda x, m: jax.lax.scan(lambda c, _: (body(c, m), None), x, None, length=10)[0]
        return _body_kernels(jax.jit(f).lower(jnp.ones(4), jnp.eye(4)).compile().as_text())
    light = scan_of(lambda c, m: c * 2.0 + 1.0)
    heavy = scan_of(lambda c, m: jnp.linalg.solve(m + jnp.outer(c, c), jnp.sin(m @ c)) @ m)
    # (the solve brings a loop of its own, a second body: the loop of the scan is the larger)
    assert len(light) == 1 and len(heavy) == 2 and max(heavy) > light[0] >= 1


def test_targets_report_met_missed_and_unmeasured():
    result = {"reproduce_seconds": 29.0, "reproduce_warm_seconds": 25.0, "mc_rollout_steps_per_s": 6e6,
              "floor_ratio": 3.0}
    lines = {line.split()[0]: line for line in target_lines(result)}
    assert "met;" in lines["reproduce_seconds"] and "NOT" not in lines["reproduce_seconds"]
    assert "NOT met" in lines["reproduce_warm_seconds"]
    assert "met;" in lines["mc_rollout_steps_per_s"] and "NOT" not in lines["mc_rollout_steps_per_s"]
    assert "not measured" in lines["sddp_iteration_ms"]
    assert "floor_ratio" in lines and len(lines) == len(TARGETS) + 1


def test_the_receding_benchmark_finds_its_example_in_the_repository():
    # it looked one folder too high after the package moved under src/ergodic_sddp/apps/ and skipped itself
    from benchmarks.bench import RECEDING_EXAMPLE
    assert RECEDING_EXAMPLE.is_file() and RECEDING_EXAMPLE.parent.name == "examples"


def test_the_new_process_script_is_runnable_as_a_top_level_program():
    """bench's compile-in-a-new-process child runs as ``python -c``: no relative import can work there
    (one slipped in once and the whole bench stopped at part 8)."""
    import ast
    from benchmarks import bench_limits
    tree = ast.parse(bench_limits._FIRST_SOLVE)
    assert not [node for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.level > 0]


def test_bench_refuses_repeat_counts_below_one_and_a_missing_sweep_file(tmp_path):
    """--solve-repeats 0 crashed (UnboundLocalError), --repeats 0 or -1 started benchmarking, and a
    missing --sweep file printed two header lines then an 'unexpected' error."""
    for flag in ("--repeats", "--solve-repeats"):
        for value in ("0", "-1", "1.5"):
            result = stderr_of(bench.main, [flag, value, "--json", str(tmp_path / "b.json")])
            assert result.rc == 2 and flag in result.text and ">= 1" in result.text, result.text
    result = stderr_of(bench.main, ["--sweep", str(tmp_path / "none.toml")])
    assert result.rc == 2 and result.text.startswith("error: --sweep:") and "unexpected" not in result.text
    assert len(result.text.strip().splitlines()) == 1, result.text
    assert not (tmp_path / "b.json").exists()



def test_the_peer_benchmark_runs_crocoddyl_on_one_thread(monkeypatch):
    """Crocoddyl's ShootingProblem defaults to nthreads = 2 (also where the wheel has no threads), which
    in a process that has run JAX adds seconds to each of its solves and made the ratio look many
    times better than it is (issue 35). Checked on a stand-in for crocoddyl (it need not be installed):
    the problem the benchmark builds, and what the benchmark's solver is given."""
    class ShootingProblem:
        def __init__(self, x0, running, terminal):
            self.x0, self.running, self.terminal, self.nthreads = x0, running, terminal, 2

    class SolverDDP:
        solved = []

        def __init__(self, problem):
            self.problem, self.cost, self.iter = problem, 0.0, 0

        def solve(self, xs, us, iterations):
            SolverDDP.solved.append(self.problem)
            self.iter = 3

    stand_in = types.SimpleNamespace(ActionModelUnicycle=types.SimpleNamespace, ShootingProblem=ShootingProblem,
                                     SolverDDP=SolverDDP)
    problem = peers.crocoddyl_problem(stand_in, peers.X0, 5)
    assert problem.nthreads == 1 and len(problem.running) == 5
    np.testing.assert_array_equal(problem.x0, peers.X0)
    assert problem.running[0].dt == peers.DT and list(problem.running[0].costWeights) == list(peers.WEIGHTS)
    monkeypatch.setitem(sys.modules, "crocoddyl", stand_in)
    assert peers.theirs(5, [peers.X0, peers.X0])() == (0.0, 6)  # (cost of the first, iterations summed)
    assert len(SolverDDP.solved) == 2 and all(p.nthreads == 1 for p in SolverDDP.solved)


def test_the_peer_benchmark_alternates_the_solvers_and_reads_ratios_per_solve_and_per_iteration():
    """Both solvers run in turns, the order reversed each round (load falls on both alike), after one
    untimed call each (compilation); the ratio per iteration divides out the iteration counts."""
    calls = []

    def run_of(name, iterations):
        def run():
            calls.append(name)
            return 1.0, iterations
        return run

    timings = peers.alternate({"ours": run_of("ours", 5), "crocoddyl": run_of("crocoddyl", 10)}, 3)
    assert calls == ["ours", "crocoddyl"] + ["ours", "crocoddyl", "crocoddyl", "ours", "ours", "crocoddyl"]
    assert len(timings["ours"]["wall"]) == len(timings["ours"]["cpu"]) == 3
    timings = {"ours": {"cost": 1.0, "iterations": 5, "wall": [0.004, 0.002, 0.003], "cpu": [0.004, 0.003, 0.005]},
               "crocoddyl": {"cost": 1.0, "iterations": 10, "wall": [0.001, 0.002, 0.004], "cpu": [0.001] * 3}}
    fields = peers.summarize("T20", timings)
    assert fields["unicycle_ratio_T20"] == 2.0 and fields["unicycle_median_ratio_T20"] == 1.5
    assert fields["unicycle_iteration_ratio_T20"] == 4.0 and fields["unicycle_cpu_ratio_T20"] == 3.0
    assert fields["unicycle_ours_ms_T20"] == 2.0 and fields["unicycle_ours_median_ms_T20"] == 3.0
    assert fields["unicycle_ours_iterations_T20"] == 5 and fields["unicycle_crocoddyl_iterations_T20"] == 10
    assert "unicycle_batch_ratio_T200" in peers.summarize("batch_T200", timings)
    assert "unicycle_ratio_T20" not in peers.summarize("T20", {"ours": timings["ours"]})
