"""Search with memory: every re-plan carries the executed path in its time average.

Mavrommati et al. (IEEE T-RO 2018) plan each receding-horizon step of an ergodic search on the
time average of the *whole* trajectory, the executed part [0, t] and the planned part
[t, t + T], normalised by t + T: c_k = (1 / (t + T)) int_0^{t+T} G_k(chi(s)) ds, against the
current phi. In our Bolza form (eqs. 20-22) the state carries z, the running integral of
G_k - phi_k, so the equivalent is

* z at the start of a re-plan at time t is the executed path's coverage against the current
  phi: z_0 = sum_{j<k} G(chi_j) dt - t phi (what z would be had the whole search been one plan
  on this phi), and z at the plan's end is (t + T)(c - phi) with c the whole path's average;
* the weights carry the metric's normalisation over the whole search: the terminal term
  qf/2 |z_N|^2_Lambda with qf balanced for T (qf ~ 1/T^2, ``metric.balanced_weights``) is
  qf T^2/2 times the metric of a T-long path; the same term over a (t + T)-long path needs
  qf (T / (t + T))^2 to stay that multiple of the metric, and the running term q is scaled by
  the same factor (it integrates the same |z|^2). A first plan (t = 0) is the problem as given.

The metric of the whole path, eq. (14) with c over every executed step, is what a search
reports (:func:`path_metric`). The coverage of the executed path is sum_j G(chi_j) dt over its
steps (:func:`basis_values`), each position held for one step as z integrates it.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..core.pytree import unchecked
from ..problems.densities import GridDensity


def basis_values(basis, chi) -> np.ndarray:
    """(steps, (K+1)^N) G(chi_j) at the explored positions ``chi`` (steps, dim) of executed steps.

    The search calls it once per segment (a fixed number of steps), so it compiles once."""
    chi = np.asarray(chi, dtype=float).reshape(-1, basis.dim)
    return np.asarray(basis.evaluate(jnp.asarray(chi)))


def with_memory(problem, executed_coverage, elapsed: float):
    """A copy of the ergodic ``problem`` (its phi the current EID's) whose z starts from the
    executed path's coverage after ``elapsed`` seconds, with q and qf scaled by (T / (elapsed + T))^2
    (module docstring). Only leaves change, so no recompilation follows."""
    T = problem.horizon * problem.dt
    scale = (T / (float(elapsed) + T)) ** 2
    z0 = jnp.asarray(np.asarray(executed_coverage, dtype=float) - float(elapsed) * np.asarray(problem.phi))
    fields = {name: getattr(problem, name) for name in problem.__dataclass_fields__}
    return unchecked(
        type(problem), **{**fields, "z0": z0, "q": float(problem.q) * scale, "qf": float(problem.qf) * scale}
    )


def planned_metric(problem, final_state, elapsed: float) -> float:
    """The metric of the whole path a plan predicts (executed, then planned): sum_k Lambda_k z_N^2 /
    (elapsed + T)^2, from the plan's final augmented state."""
    z = np.asarray(final_state)[problem.sensor_dim :]
    total = float(elapsed) + problem.horizon * problem.dt
    return float(np.sum(np.asarray(problem.basis.weights) * z**2) / total**2)


def phi_of(basis, values) -> np.ndarray:
    """((K+1)^N,) the coefficients of a grid density ``values`` (an EID on its grid)."""
    return np.asarray(basis.coefficients(GridDensity(np.asarray(values), np.asarray(basis.lengths))))


def path_metric(basis, values, phi) -> float:
    """Eq. (14) of the whole executed path: sum_k Lambda_k (c_k - phi_k)^2 with c the average of
    the executed steps' :func:`basis_values` ``values`` (steps, (K+1)^N); NaN for an empty path."""
    values = np.asarray(values, dtype=float).reshape(-1, basis.size)
    if values.shape[0] == 0:
        return float("nan")
    return float(np.sum(np.asarray(basis.weights) * (values.mean(axis=0) - np.asarray(phi)) ** 2))
