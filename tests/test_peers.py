"""A peer's problem: Crocoddyl's unicycle (its ActionModelUnicycle, written here as our ControlProblem).
With Crocoddyl's own model of the step (Gauss–Newton: the dynamics' second derivatives left out) our DDP
reaches the optimum in no more than Crocoddyl's iteration count; with the exact Hessian (the default),
in more iterations far from it but with Newton's local rate near it."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ergodic_sddp as es
from helpers import open_loop_gradient

jax.config.update("jax_enable_x64", True)

DT = 0.1
WX, WU = 10.0, 1.0      # Crocoddyl's cost weights: residual r = (10 x, 1 u), cost 1/2 |r|^2 per node
CROCODDYL_ITERATIONS = {20: 7, 200: 8}   # Crocoddyl's DDP from u = 0; T = 1000 (9) in the bench


def crocoddyl_unicycle(T):
    """x = (x, y, theta), u = (v, omega); x' = x + (cos(theta) v, sin(theta) v, omega) dt.
    Crocoddyl's node cost is not multiplied by dt; ours is (stage_cost = running_cost * dt), hence / DT.
    Its terminal node is the same model with u = 0: 1/2 |10 x|^2."""
    drift = lambda x, u: jnp.array([jnp.cos(x[2]) * u[0], jnp.sin(x[2]) * u[0], u[1]])
    running = lambda x, u, t: 0.5 * (WX**2 * x @ x + WU**2 * u @ u) / DT
    return es.ControlProblem(system=es.StochasticSystem(drift=drift), running_cost=running,
                             terminal_cost=lambda x: 0.5 * WX**2 * x @ x, x0=[-1.0, -1.0, 1.0], dt=DT, horizon=T)


@pytest.mark.parametrize("T", [20, 200])
def test_crocoddyl_unicycle_in_crocoddyls_iterations(T):
    prob = crocoddyl_unicycle(T)
    sol = es.solve(prob, np.zeros((T, 2)), method="ddp", hessian="gauss-newton")
    assert sol.result == es.Status.CONVERGED, sol.status
    assert sol.iterations <= CROCODDYL_ITERATIONS[T], [h.gradient for h in sol.history]
    # the optimum: the gradient of the cost itself vanishes (relative to the cost, as the stopping rule)
    assert np.linalg.norm(open_loop_gradient(prob, sol.u)[0]) <= 1e-5 * (1 + sol.cost)
    assert es.stationarity(prob, sol, method="ddp").certified


def test_superlinear_rate_near_the_solution():
    """Below a gradient of 1 the contraction factor g_{i+1} / g_i falls at every iteration, to <= 1e-3
    (the exact Hessian, with mu falling to 0: Newton's rate; a linearly converging solver, as the
    earlier |H|-convexified one was here with 28 iterations at T = 20, keeps a constant factor).
    Gradients at the rounding level (<= 1e-13) are left out: they measure rounding, not the rate."""
    prob = crocoddyl_unicycle(20)
    sol = es.solve(prob, np.zeros((20, 2)), method="ddp", gradient_tolerance=1e-12, tolerance=1e-14)
    g = [h.gradient for h in sol.history if np.isfinite(h.gradient)]
    g.append(es.stationarity(prob, sol, method="ddp").gradient)   # the certificate's, at the answer
    factors = [b / a for a, b in zip(g, g[1:]) if a < 1.0 and b > 1e-13]
    assert len(factors) >= 2, g
    assert all(later < earlier for earlier, later in zip(factors, factors[1:])), g
    assert factors[-1] <= 1e-3, g
