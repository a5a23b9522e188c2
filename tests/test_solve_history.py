"""The history of a solve: what a chunk carries on the device does not grow with max_iterations,
a history longer than the device ring is kept whole, and what a rejected iteration records."""
from pathlib import Path


from helpers import tiny_problem_file

ROOT = Path(__file__).resolve().parents[1]


def _tiny_loaded(tmp_path, max_iterations=1000):
    from ergodic_sddp.io import problem_file
    path = tmp_path / "p.toml"
    path.write_text(tiny_problem_file(max_iterations=max_iterations))
    return problem_file.load(path)


def _state_bytes(loaded, max_iterations):
    """Bytes of the loop state a chunk takes in and gives back (traced, not compiled)."""
    import jax
    import numpy as np
    from ergodic_sddp.solver import loop
    from ergodic_sddp.solver.options import SolverOptions, compile_settings
    settings, program = compile_settings(SolverOptions.build(None, {"max_iterations": max_iterations}), "sddp",
                                         structured=True, limited=False)
    shapes = jax.eval_shape(lambda p, u, s: loop.start(p, u, s, program=program), loaded.problem,
                            np.asarray(loaded.initial_guess()), settings)
    return sum(np.prod(a.shape) * a.dtype.itemsize for a in jax.tree_util.tree_leaves(shapes))


def test_the_state_a_chunk_carries_does_not_grow_with_max_iterations(tmp_path):
    """Before: the history was preallocated for max_iterations on the device and copied with every
    chunk (a chunk per iteration while a callback listens): at max_iterations = 1e6, 72 MB an
    iteration, each iteration ~40x slower."""
    loaded = _tiny_loaded(tmp_path)
    assert _state_bytes(loaded, 10) == _state_bytes(loaded, 10**6)


def test_a_history_longer_than_the_device_ring_is_kept_whole(tmp_path, monkeypatch):
    """With a ring of 8 entries the solve's history (and what a callback hears) is the history of
    the same solve with a ring longer than it: every entry copied to the host between chunks.
    (About 15 s on a busy 2-core machine: a ring of 8 is a program shape of its own, compiled here.)"""
    import dataclasses
    import ergodic_sddp as es
    from ergodic_sddp.solver import options
    loaded = _tiny_loaded(tmp_path)
    run = lambda callback=None: es.solve(loaded.problem, loaded.initial_guess(), max_iterations=40,
                                         callback=callback)
    whole = run()
    assert whole.iterations > 20
    monkeypatch.setattr(options, "HISTORY_LENGTH", 8)
    heard = []
    as_text = lambda records: [repr(dataclasses.astuple(r)) for r in records]  # NaN equals NaN here
    for sol in (run(), run(heard.append)):
        assert sol.iterations == whole.iterations and sol.status == whole.status
        assert as_text(sol.history) == as_text(whole.history)
    assert as_text(heard) == as_text(whole.history)


def test_a_rejected_iteration_records_no_gradient_of_its_failed_model(tmp_path):
    """Before: rejected iterations recorded the gradient of their failed pass, ~1e18 (tryout 2), at a
    nominal whose accepted neighbours measured ~1. Now NaN (IterationRecord says why). A strict
    Armijo constant (0.9: 90 % of the model's decrease) makes the line search reject some steps."""
    import math
    import ergodic_sddp as es
    loaded = _tiny_loaded(tmp_path)
    sol = es.solve(loaded.problem, loaded.initial_guess(), max_iterations=40, armijo=0.9)
    rejected = [r for r in sol.history if not r.accepted]
    accepted = [r for r in sol.history if r.accepted]
    assert rejected and accepted
    assert all(math.isnan(r.gradient) for r in rejected), [r.gradient for r in rejected]
    assert all(math.isfinite(r.gradient) for r in accepted)
    assert all(r.merit == r.merit_before and r.step == 0 for r in rejected)  # the nominal did not move

