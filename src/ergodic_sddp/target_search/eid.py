"""The expected information density (EID) and its projection onto the problem's phi_k.

Two densities over sensor positions x, computed on a grid of sensor positions (docs/search.md):

* ``"fisher"`` (Miller, Silverman, MacIver & Murphey): per target, the determinant of the
  expected Fisher information under the belief, phi_j(x) = det( sum_c b_j(c) I(x, theta_c) ).
  Its scale depends on the sensor and the belief, so each target's map is normalized to unit
  mass before the targets are added: every unresolved target pulls with the same weight.
* ``"entropy"``: the expected entropy reduction of one measurement, the mutual information
  I(z; theta) between the measurement and the target. The detection part is exact,
  h(pbar) - sum_c b(c) h(q(x, theta_c)) with h the binary entropy and pbar = sum_c b(c) q; a
  reading adds, linearized, sum_c b(c) q(x, theta_c) 1/2 log det(I + S_y^-1 J Sigma J^T) with
  Sigma the belief's covariance. Measurements of different targets are independent, so the
  targets' maps add in nats, without normalization.

Targets whose spread is already below the localisation threshold are left out (they no longer
attract the sensor); when all are resolved, all count. A small floor (1e-3 of the mean) keeps
phi positive everywhere.

Projection: the EID on the grid becomes a :class:`~ergodic_sddp.GridDensity` (piecewise
constant, exact Fourier coefficients) and a copy of the problem gets the new density, phi_k and
start state. The copy has the same shapes and the same functions, so the solver compiled for
the first plan serves every re-plan (the fields are pytree leaves; see ``_pytree``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..problems.densities import GridDensity
from ..problems.search_rules import K_LIMITS, default_K  # noqa: F401 (the search reads them here)
from . import belief as bel

KINDS = ("fisher", "entropy")
FLOOR = 1e-3


def _binary_entropy(p):
    p = jnp.clip(p, 1e-12, 1 - 1e-12)
    return -p * jnp.log(p) - (1 - p) * jnp.log1p(-p)


def fisher_map(sensor, positions, points, probs):
    """(positions,) det of the expected Fisher information for one target's cell probabilities."""

    def at(x):
        info = jnp.einsum("c,cij->ij", probs, jax.vmap(lambda t: sensor.fisher(x, t))(points))
        return jnp.linalg.det(info)

    return jax.lax.map(at, positions)


def entropy_map(sensor, positions, points, probs, cov):
    """(positions,) mutual information I(z; theta) of one measurement (module docstring)."""

    def at(x):
        q = jax.vmap(lambda t: sensor.probability(x, t))(points)
        gain = _binary_entropy(probs @ q) - probs @ _binary_entropy(q)
        if sensor.mean is None:
            return gain

        def reading(t):
            J = jax.jacfwd(lambda th: sensor.mean(sensor.params, x, th))(t)
            S = (J @ cov @ J.T) / jnp.outer(sensor.std, sensor.std)
            return 0.5 * jnp.linalg.slogdet(jnp.eye(sensor.readings) + S)[1]

        return gain + probs @ (q * jax.vmap(reading)(points))

    return jax.lax.map(at, positions)


def eid(logb, sensor, grid: bel.Grid, positions, kind: str = "fisher", active=None):
    """(positions,) the EID at sensor ``positions`` (P, dim) for beliefs ``logb`` (targets, cells).

    ``active``: (targets,) booleans, the targets that count (default all)."""
    probs = jnp.exp(logb)
    T = logb.shape[0]
    active = jnp.ones(T, bool) if active is None else jnp.asarray(active)
    active = jnp.where(jnp.any(active), active, True)
    if kind == "fisher":
        maps = jnp.stack([fisher_map(sensor, positions, grid.points, probs[j]) for j in range(T)])
        maps = jnp.maximum(maps, 0.0)
        maps = maps / jnp.maximum(jnp.sum(maps, axis=-1, keepdims=True), 1e-300)
    elif kind == "entropy":
        _, cov = bel.mean_and_cov(logb, grid)
        maps = jnp.stack([entropy_map(sensor, positions, grid.points, probs[j], cov[j]) for j in range(T)])
        maps = jnp.maximum(maps, 0.0)
    else:
        raise ValueError(f"eid: must be one of {list(KINDS)}, got {kind!r}")
    total = jnp.sum(jnp.where(active[:, None], maps, 0.0), axis=0)
    return total + FLOOR * jnp.maximum(jnp.mean(total), 1e-300)


def with_density(problem, values, x0):
    """A copy of the ergodic ``problem`` with the grid density ``values`` (phi_k recomputed exactly)
    and the sensor starting at ``x0``; no other field changes, so no recompilation follows."""
    density = GridDensity(np.asarray(values), np.asarray(problem.basis.lengths))
    new = object.__new__(type(problem))
    for field in dataclasses.fields(problem):
        object.__setattr__(new, field.name, getattr(problem, field.name))
    object.__setattr__(new, "density", density)
    object.__setattr__(new, "phi", jnp.asarray(problem.basis.coefficients(density)))
    object.__setattr__(new, "x0", jnp.asarray(x0, dtype=float))
    return new
