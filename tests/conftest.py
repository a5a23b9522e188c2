import os
import subprocess
import sys

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

# The suite compiles ~1600 programs and runs most of them on tiny problems for milliseconds, so the
# whole suite (every worker and every CLI subprocess it starts, which inherit the variable) compiles
# without LLVM's optimizations and with XLA's older CPU emitters: XLA's compiler takes about half
# the time of the library's own options, the programs run slower, the operations are the same (no
# fast-math at any level; results differ in the last bits, e.g. 4e-16 relative in a solve's cost,
# where optimized code fuses a multiply and an add). An XLA flag this jaxlib does not know would abort every process, so the
# first process (the xdist controller, or the only one) tries them in a child before setting them.
# A user's own XLA_FLAGS are left as they are.
TEST_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0"


def _compile_fast():
    if "XLA_FLAGS" in os.environ or os.environ.get("PYTEST_XDIST_WORKER"):
        return
    probe = subprocess.run([sys.executable, "-c", "import jax; jax.jit(lambda x: x + 1)(0)"],
                           env={**os.environ, "XLA_FLAGS": TEST_XLA_FLAGS}, capture_output=True, timeout=300)
    if probe.returncode == 0:
        os.environ["XLA_FLAGS"] = TEST_XLA_FLAGS


_compile_fast()

import jax  # noqa: E402
import pytest  # noqa: E402

import ergodic_sddp  # noqa: E402  (enables float64 before any test builds arrays)

# The suite uses the persistent compilation cache as the command line does (ERGODIC_SDDP_CACHE, else
# ~/.cache/ergodic_sddp): most of its time is compiling, and the two xdist workers, the CLI
# subprocesses and a worker that dropped its programs near the map limit (below) compile many of
# the same programs; each is then compiled once and read by the others. A cold run sets
# ERGODIC_SDDP_CACHE to an empty folder (BENCHMARKS.md); ERGODIC_SDDP_CACHE=off compiles everything.
ergodic_sddp.enable_compile_cache()
# ... but only for programs that took a while to compile: the library stores every program (a second
# process then compiles nothing), and in the suite that meant writing some 2 900 entries of eager
# operations and small helpers that compile in milliseconds (474 are left); storing only those over 0.3 s made
# tests/test_solver.py + test_limits.py + test_stationarity.py 7 % faster (64.4 / 66.3 -> 59.6 / 61.6 s).
# CLI subprocesses of the suite enable the cache themselves and store everything, as users' runs do.
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.3)

# Clear JAX's compiled programs once the process holds this many memory maps (half of Linux's
# default vm.max_map_count = 65530). XLA's CPU backend maps about 950 regions per compiled solver
# (measured: 428 -> 4510 maps after four solver shapes, 641 after jax.clear_caches()); past the
# limit XLA's compiler crashes (SIGSEGV or abort). Clearing only near the limit, not after every
# module, lets modules that solve problems of the same shape share one compilation.
MAP_BUDGET = 32_000


def _memory_maps() -> int:
    """Memory regions mapped by this process (0 where /proc is absent: no such limit there)."""
    try:
        with open("/proc/self/maps", "rb") as maps:
            return maps.read().count(b"\n")
    except OSError:
        return 0


@pytest.fixture(autouse=True)
def _release_compiled_programs_near_the_map_limit():
    yield
    if _memory_maps() > MAP_BUDGET:
        jax.clear_caches()


@pytest.fixture()
def no_figures(monkeypatch):
    """``reproduce`` without drawing Figs. 2-6 (most of a small study's time once compiled), for the
    tests of cells, seeds, resumption and temporary files; tests/test_study.py checks the figures."""
    from ergodic_sddp.apps import plots
    monkeypatch.setattr(plots, "study_figures", lambda *args, **kwargs: [])


# --- where the suite's time goes: XLA compilation per test -------------------------------
# Compiling dominates the suite (a solver shape compiles for seconds, then solves in milliseconds),
# so the summary lists the tests that compiled longest beside pytest's --durations.
_COMPILE_EVENTS = ("/jax/core/compile/backend_compile_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                   "/jax/core/compile/jaxpr_trace_duration")
_compiling = {"seconds": 0.0, "programs": 0}
_by_phase = dict.fromkeys(_COMPILE_EVENTS, 0.0)  # XLA's compiler, lowering to MLIR, tracing


def _on_duration(event, duration, **_):
    if event in _COMPILE_EVENTS:
        _compiling["seconds"] += duration
        _compiling["programs"] += event == _COMPILE_EVENTS[0]
        _by_phase[event] += duration


jax.monitoring.register_event_duration_secs_listener(_on_duration)
_compile_start = pytest.StashKey[dict]()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_setup(item):
    item.stash[_compile_start] = dict(_compiling)
    yield


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_teardown(item):
    yield
    start = item.stash[_compile_start]
    item.user_properties.append(("compile", (_compiling["seconds"] - start["seconds"],
                                             _compiling["programs"] - start["programs"])))


def pytest_terminal_summary(terminalreporter):
    rows = [(dict(r.user_properties).get("compile"), r.nodeid) for r in terminalreporter.stats.get("", [])
            + terminalreporter.stats.get("passed", []) if r.when == "teardown"]
    rows = sorted(((c, n) for c, n in rows if c), reverse=True)
    if not rows:
        return
    total = sum(c[0] for c, _ in rows)
    terminalreporter.write_sep("=", f"JAX compilation: {total:.0f} s in {sum(c[1] for c, _ in rows)} programs "
                                    "(tests that compiled longest; fixtures count in their first test)")
    if sum(_by_phase.values()):  # in the controlling process of -n 2 the workers' events are not seen
        xla, lowering, tracing = _by_phase.values()
        terminalreporter.write_line(f"XLA {xla:.0f} s, lowering {lowering:.0f} s, tracing {tracing:.0f} s")
    for (seconds, programs), nodeid in rows[:15]:
        terminalreporter.write_line(f"{seconds:8.2f}s {programs:4d} programs  {nodeid}")
