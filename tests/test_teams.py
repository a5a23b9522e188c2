"""Several agents on one density (es.team): they split the work, cover better than one, and a
second team of the same agents compiles nothing."""
import jax.numpy as jnp
import numpy as np
import pytest

import ergodic_sddp as es
from helpers import compiled_programs, ergodic_cost_eq21

BASIS = es.FourierBasis([10.0, 10.0], 6)
TWO_PEAKS = es.GaussianMixture([0.5, 0.5], [[3.0, 6.0], [7.0, 6.0]], [np.eye(2) * 0.4] * 2)


def team_problem(starts, sigma=0.1):
    agents = [es.models.double_integrator(2, sigma) for _ in starts]
    system = es.team(agents, [4] * len(starts), [2] * len(starts))
    explored = tuple((4 * j, 4 * j + 1) for j in range(len(starts))) if len(starts) > 1 else (0, 1)
    x0 = np.concatenate([[x, y, 0.0, 0.0] for x, y in starts])
    return es.ErgodicProblem(system, BASIS, TWO_PEAKS, explored=explored, q=100.0, qf=1000.0,
                             R=np.eye(2 * len(starts)) * 0.05, x0=x0, dt=0.05, horizon=160)


@pytest.fixture(scope="module")
def team_solution():
    prob = team_problem([(4.0, 1.0), (6.0, 1.0)])
    u0 = np.tile([-0.05, 0.1, 0.05, 0.1], (160, 1))   # mirror-symmetric guess
    return prob, es.solve(prob, u0, max_iterations=300)


def test_two_agents_split_the_work(team_solution):
    prob, sol = team_solution
    assert sol.converged, sol.status
    left, right = sol.x[:, 0], sol.x[:, 4]
    # each agent spends most of its time on its own side of the symmetry line x = 5
    assert np.mean(left < 5.0) > 0.8 and np.mean(right > 5.0) > 0.8
    # the mirror symmetry of the problem is kept by the solution
    np.testing.assert_allclose(left, 10.0 - right, atol=1e-4)
    np.testing.assert_allclose(sol.x[:, 1], sol.x[:, 5], atol=1e-4)


def test_team_covers_better_than_one_agent(team_solution):
    prob, sol = team_solution
    single = team_problem([(5.0, 1.0)])
    one = es.solve(single, np.tile([0.05, 0.1], (160, 1)), max_iterations=300)
    assert ergodic_cost_eq21(prob, sol.x) < ergodic_cost_eq21(single, one.x)


def test_team_monte_carlo_runs(team_solution):
    prob, sol = team_solution
    mc = es.simulate(prob, sol, 32, seed=1)
    assert mc.states.shape == (32, 161, 8) and np.all(np.isfinite(mc.ergodic_cost))


def test_team_validation():
    with pytest.raises(ValueError, match="state_dims"):
        es.team([es.unicycle(0.1)], [4, 4], [2])
    with pytest.raises(ValueError, match="noise reading"):
        es.team([es.unicycle(0.1), es.unicycle(0.1, noise_reading="per-step")], [4, 4], [2, 2])
    with pytest.raises(ValueError, match="explored"):
        es.ErgodicProblem(es.team([es.unicycle(0.1)] * 2, [4, 4], [2, 2]), BASIS, TWO_PEAKS,
                          explored=((0, 1), (0, 5)), R=np.eye(4), x0=np.zeros(8))


def test_second_team_of_the_same_agents_does_not_recompile():
    def agent(sigma):
        return es.models.double_integrator(2, sigma)

    def build(sigmas):
        system = es.team([agent(s) for s in sigmas], [4, 4], [2, 2])
        return es.ErgodicProblem(system, BASIS, TWO_PEAKS, explored=((0, 1), (4, 5)), R=np.eye(4),
                                 x0=[3.0, 6.0, 0.0, 0.0, 7.0, 6.0, 0.0, 0.0], dt=0.05, horizon=20)

    u = np.zeros((20, 4))
    with compiled_programs() as first:
        es.rollout(build([0.1, 0.2]), u)
    assert any("open_loop" in name for name in first), first
    with compiled_programs() as again:
        es.rollout(build([0.1, 0.2]), u)
        es.rollout(build([0.3, 0.0]), u)   # other noise intensities: numbers, not a new program
    assert not any("open_loop" in name for name in again), again
    # each agent's own scale still acts on its own noise columns only
    F = np.asarray(build([0.3, 0.0]).system.diffusion_matrix(jnp.ones(8), jnp.ones(4)))
    own = 0.3 * np.asarray(agent(1.0).diffusion(jnp.ones(4), jnp.ones(2)))
    m = own.shape[1]
    assert np.any(own != 0) and np.all(F[:4, :m] == own)
    assert np.all(F[:4, m:] == 0.0) and np.all(F[4:] == 0.0)

