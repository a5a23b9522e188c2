"""The closed-loop Monte Carlo gives the numbers it gave before, and those of an independent
plain-numpy simulation of the same rollouts.

tests/data/montecarlo_reference.npz holds six small cases (written by tests/montecarlo_cases.py
with the Monte Carlo of commit 233fec4): any change to how `simulate` computes must reproduce them
to 1e-12. The numpy reference below re-derives the closed loop from the paper's equations (the
unicycle of eqs. 24-27, G_k as a product of cosines, eq. 20 for z, the cost of eq. 22 plus the
boundary penalty), one rollout and one step at a time, with the same normal draws (rollout r:
``normal(fold_in(PRNGKey(seed), r), (N, substeps, m))``), so that the stored numbers are
themselves checked against something that shares no code with the simulator.

About 15 s on the 2-core machine, nearly all of it compiling: each case but one takes its own path
through the simulator (feedback read, noise reading, substeps, clipping), hence its own program.
"""
import dataclasses
from types import SimpleNamespace

import jax
import numpy as np
import pytest

import ergodic_sddp as es
from montecarlo_cases import CASES, OUT, ROLLOUTS, SEED, build

REFERENCE = np.load(OUT)
RTOL = 1e-12


def stored(case):
    return {key.split("/", 1)[1]: REFERENCE[key] for key in REFERENCE.files if key.startswith(case + "/")}


def basis_tables(prob):
    """Normalizers and Sobolev weights of the cosine basis, from their definitions (README)."""
    k = np.asarray(prob.basis.indices)
    L = np.asarray(prob.basis.lengths)
    if prob.basis.normalization == "area":
        norms = np.full(k.shape[0], np.prod(L))
    else:
        norms = np.sqrt(np.prod(np.where(k == 0, 1.0, 0.5) * L, axis=1))
    weights = (1.0 + np.sum(k**2, axis=1)) ** (-(k.shape[1] + 1) / 2)
    return k, L, norms, weights


def numpy_rollouts(prob, policy, n, seed, feedback="states", feedback_states=None, substeps=1, noise_reading=None,
                   divergence_bound=1e6, batch_size=None):
    """Plain loops over rollouts, control steps and substeps (Euler–Maruyama, input held)."""
    reading = noise_reading or prob.system.noise_reading
    k_idx, L, norms, w = basis_tables(prob)
    phi, R, sigma = np.asarray(prob.phi), np.asarray(prob.R), float(prob.system.noise_intensity)
    N, dt, nx = prob.horizon, prob.dt, prob.sensor_dim
    h = dt / substeps
    keep = {"none": [], "full": list(range(prob.state_dim))}.get(feedback, list(feedback_states or range(nx)))
    gains = np.zeros_like(policy.K)
    gains[:, :, keep] = policy.K[:, :, keep]
    bounds = None if prob.control_bounds is None else [np.asarray(b) for b in prob.control_bounds]
    out = {"cost": [], "ergodic_cost": [], "control": [], "boundary": [], "states": [], "controls": [], "diverged": []}
    for r in range(n):
        xi = np.asarray(jax.random.normal(jax.random.fold_in(jax.random.PRNGKey(seed), r), (N, substeps, 2)))
        s = np.concatenate([np.asarray(prob.x0), np.zeros(k_idx.shape[0])])
        acc = np.zeros(3)  # ergodic, control, boundary
        dead, states, controls = False, [], []
        for k in range(N):
            u = policy.u[k] + gains[k] @ (s - policy.x[k])
            if bounds is not None:
                u = np.minimum(np.maximum(u, bounds[0]), bounds[1])
            states.append(s[:nx].copy())
            controls.append(u)
            s_new, acc_new = s.copy(), acc.copy()
            for j in range(substeps):
                X, Y, V, theta = s_new[:nx]
                z, chi = s_new[nx:], s_new[:2]
                outside = np.maximum(-chi, 0.0) ** 2 + np.maximum(chi - L, 0.0) ** 2
                acc_new += np.array([0.5 * prob.q * np.sum(w * z**2), 0.5 * u @ R @ u,
                                     0.5 * prob.boundary * np.sum(outside)]) * dt / substeps
                G = np.prod(np.cos(k_idx * np.pi * chi / L), axis=1) / norms
                drift = np.concatenate([[V * np.cos(theta), V * np.sin(theta), u[1], 10.0 * u[0]], G - phi])
                omega = xi[k, j] * np.sqrt(h) if reading == "brownian" else xi[k, 0] * h
                s_new = s_new + drift * h
                s_new[2] += sigma * V**2 * omega[1]   # eq. (27): dV
                s_new[3] += sigma * V**2 * omega[0]   # eq. (26): d(theta)
            dead = dead or not (np.max(np.abs(s_new)) <= divergence_bound and np.isfinite(acc_new.sum()))
            if not dead:
                s, acc = s_new, acc_new
        states.append(s[:nx].copy())
        acc[0] += 0.5 * prob.qf * np.sum(w * s[nx:] ** 2)
        acc = np.full(3, np.inf) if dead else acc
        for name, value in zip(("ergodic_cost", "control", "boundary"), acc):
            out[name].append(value)
        out["cost"].append(acc.sum())
        out["states"].append(states)
        out["controls"].append(controls)
        out["diverged"].append(dead)
    return {key: np.asarray(value) for key, value in out.items()}


def as_arrays(mc):
    return {"cost": mc.cost, "states": mc.states, "controls": mc.controls, "diverged": mc.diverged,
            **{f"term_{name}": value for name, value in mc.terms.items()}}


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request):
    """One case: its problem, the stored policy and results, what simulate returns now and the numpy loop."""
    prob, _, options = build(request.param)
    ref = stored(request.param)
    policy = SimpleNamespace(x=ref["x"], u=ref["u"], K=ref["K"])
    now = as_arrays(es.simulate(prob, policy, ROLLOUTS, seed=SEED, **options))
    slow = numpy_rollouts(prob, policy, ROLLOUTS, SEED, **options)
    return request.param, ref, now, slow


def test_simulate_reproduces_the_stored_results(case):
    name, ref, now, _ = case
    for key, value in now.items():
        if key == "diverged":
            np.testing.assert_array_equal(value, ref[key], err_msg=f"{name}: {key}")
        else:
            np.testing.assert_allclose(value, ref[key], rtol=RTOL, atol=RTOL, err_msg=f"{name}: {key}")


def test_numpy_loop_reproduces_the_stored_results(case):
    name, ref, _, slow = case
    np.testing.assert_array_equal(slow["diverged"], ref["diverged"], err_msg=name)
    for key in ("cost", "states", "controls"):
        np.testing.assert_allclose(slow[key], ref[key], rtol=RTOL, atol=RTOL, err_msg=f"{name}: {key}")
    for term in ("ergodic_cost", "control", "boundary"):
        np.testing.assert_allclose(slow[term], ref[f"term_{term}"], rtol=RTOL, atol=RTOL, err_msg=f"{name}: {term}")


def test_the_cases_exercise_what_they_name():
    """Guards the reference data itself: a case that no longer diverges, clips or feeds back
    would make its comparison weaker without failing it."""
    diverged = stored("diverging")["diverged"]
    assert 0 < diverged.sum() < diverged.size
    assert np.mean(np.abs(stored("bounded")["controls"]) >= 0.3 - 1e-12) > 0.5
    for other in ("none", "some_states"):
        assert not np.allclose(stored(other)["cost"], stored("states")["cost"], rtol=1e-9), other


# --- the two paths of the simulator -------------------------------------------------------------
# With gains on the sensor states only, a batch moves the sensor alone and integrates z after it
# (montecarlo.coverage_after); otherwise the whole augmented state steps. The stored cases must
# exercise both, or the comparison above would not check the one they skip.

def test_the_stored_cases_exercise_both_paths():
    from ergodic_sddp.simulation import montecarlo
    from ergodic_sddp.simulation.feedback import acting_states
    taken = {}
    for case in CASES:
        prob, _, opts = build(case)
        keep = acting_states(prob, opts.get("feedback", "states"), opts.get("feedback_states"))
        taken[case] = montecarlo.coverage_after(prob, keep, opts.get("substeps", 1),
                                                opts.get("divergence_bound", 1e6), ROLLOUTS)
    assert taken == {"states": True, "none": True, "per_step": True, "some_states": False, "diverging": True,
                     "bounded": True}


def test_z_above_the_divergence_bound_still_stops_a_rollout():
    """The divergence rule reads the whole state, z included: a z that starts above the bound marks
    every rollout diverged at its first step, as the rule says, though the sensor stays inside."""
    prob = dataclasses.replace(build("states")[0], z0=np.r_[0.0, 50.0, np.zeros(23)])
    _, policy, _ = build("states")
    mc = es.simulate(prob, policy, 8, seed=SEED, divergence_bound=20.0)
    assert mc.diverged.all() and np.isinf(mc.cost).all()
    # the frozen state is the first one: every stored state is x0
    np.testing.assert_array_equal(mc.states, np.broadcast_to(np.asarray(prob.x0), mc.states.shape))
    # and with the bound above z the same rollouts finish
    assert not es.simulate(prob, policy, 8, seed=SEED, divergence_bound=100.0).diverged.any()


@pytest.mark.parametrize("substeps, reading", [(1, "brownian"), (2, "per-step")])
def test_two_agents_give_the_general_paths_numbers(monkeypatch, substeps, reading):
    """A team (the mean of G over agents), substeps and both noise readings: the sensor-alone path
    gives the numbers of the whole-state path (forced by switching the choice off) to 1e-12."""
    from ergodic_sddp.simulation import montecarlo
    basis = es.FourierBasis([10.0, 10.0], 3)
    density = es.Gaussian([4.0, 6.5], np.diag([1.0, 2.0]))   # no symmetry that would hide a transposed grid
    system = es.team([es.unicycle(0.3, noise_reading=reading)] * 2, [4, 4], [2, 2])
    prob = es.ErgodicProblem(system, basis, density, explored=((0, 1), (4, 5)), R=np.eye(4) * 0.1,
                             x0=[3.0, 4.0, 0.4, 0.5, 6.0, 5.0, 0.4, 2.0], dt=0.05, horizon=25)
    rng = np.random.default_rng(3)
    policy = SimpleNamespace(u=np.full((25, 4), 0.2), K=rng.normal(size=(25, 4, prob.state_dim)) * 0.3,
                             x=np.tile(np.asarray(prob.initial_state), (26, 1)))
    fast = es.simulate(prob, policy, 12, seed=2, substeps=substeps)
    assert montecarlo.coverage_after(prob, fast.feedback_states, substeps, 1e6, 16)
    monkeypatch.setattr(montecarlo, "coverage_after", lambda *args: False)
    whole = es.simulate(prob, policy, 12, seed=2, substeps=substeps)
    assert not whole.diverged.any()
    for name in whole.terms:
        np.testing.assert_allclose(fast.terms[name], whole.terms[name], rtol=RTOL, atol=RTOL, err_msg=name)
    np.testing.assert_allclose(fast.states, whole.states, rtol=RTOL, atol=RTOL)
    np.testing.assert_allclose(fast.controls, whole.controls, rtol=RTOL, atol=RTOL)


def test_a_three_dimensional_domain_gives_the_general_paths_numbers(monkeypatch):
    """The coverage grid in 3-D (z as (rollouts, K+1, K+1, K+1)): same numbers as the whole-state path."""
    from ergodic_sddp.simulation import montecarlo
    basis = es.FourierBasis([4.0, 4.0, 2.0], 2)
    density = es.Gaussian([2.0, 2.5, 1.0], np.eye(3) * 0.5)
    prob = es.ErgodicProblem(es.models.single_integrator(3, 0.2), basis, density, explored=(0, 1, 2),
                             R=np.eye(3) * 0.1, x0=[1.0, 1.0, 0.5], dt=0.05, horizon=30)
    rng = np.random.default_rng(5)
    policy = SimpleNamespace(u=rng.normal(size=(30, 3)) * 0.5, K=rng.normal(size=(30, 3, prob.state_dim)) * 0.3,
                             x=np.tile(np.asarray(prob.initial_state), (31, 1)))
    fast = es.simulate(prob, policy, 10, seed=1)
    monkeypatch.setattr(montecarlo, "coverage_after", lambda *args: False)
    whole = es.simulate(prob, policy, 10, seed=1)
    assert not whole.diverged.any()
    np.testing.assert_allclose(fast.cost, whole.cost, rtol=RTOL, atol=RTOL)
    np.testing.assert_allclose(fast.ergodic_cost, whole.ergodic_cost, rtol=RTOL, atol=RTOL)
