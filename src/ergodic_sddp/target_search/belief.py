"""The belief over target positions: one grid Bayes filter per target.

Each target j has a log-probability array log b_j over the cells of a regular grid on the
domain (cell centers theta_c, equal cells). A measurement z_j taken at sensor position x updates

    log b_j(c) <- log b_j(c) + log p(z_j | x, theta_c) - log sum_c' b_j(c') p(z_j | x, theta_c').

Why independent grids and not a joint particle filter (docs/search.md): our measurements are
labelled per target (each target has its own signature), so the likelihood factorizes over
targets and the joint posterior is the product of the per-target ones: the grids are then the
exact filter on the grid, with cost O(targets x cells) per measurement and no resampling noise
(the same seeds give the same beliefs). A joint particle filter is needed when measurements are
not labelled (data association), which these sensors do not model. A 2-D grid of 40 x 40 cells
per target is cheap; the grid spacing sets the resolution below which a posterior cannot shrink
(the covariance of one cell is spacing^2 / 12 per axis).

Summaries (all per target): the entropy of the cell probabilities (nats; the differential
entropy of the piecewise-constant density is this plus log(cell area)), the MAP cell center,
the mean and the covariance.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..core.checks import as_float_array, positive_int
from ..core.pytree import pytree_dataclass
from ..problems.densities import values_on


@pytree_dataclass(static=("shape",))
class Grid:
    """Cell centers of ``shape`` equal cells over [0, L_1] x ... x [0, L_N]."""

    lengths: jnp.ndarray
    shape: tuple

    def __post_init__(self):
        lengths = as_float_array(self.lengths, "lengths", ndim=1)
        shape = tuple(positive_int(s, "grid", minimum=2) for s in np.atleast_1d(self.shape))
        if len(shape) != lengths.size:
            raise ValueError(f"grid: expected {lengths.size} cell counts (one per side), got {len(shape)}")
        object.__setattr__(self, "lengths", jnp.asarray(lengths))
        object.__setattr__(self, "shape", shape)

    @property
    def spacing(self):
        return self.lengths / jnp.array(self.shape)

    @property
    def cell_area(self):
        return jnp.prod(self.spacing)

    @property
    def points(self):
        """(cells, dim) cell centers, the first axis slowest (``reshape(shape)`` gives the grid)."""
        axes = [(jnp.arange(n) + 0.5) * (L / n) for n, L in zip(self.shape, self.lengths)]
        return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(self.shape))


def normalize(logb):
    """Log-probabilities (..., cells) normalized over the last axis."""
    return logb - jax.scipy.special.logsumexp(logb, axis=-1, keepdims=True)


def uniform(grid: Grid, targets: int):
    """(targets, cells) log-probabilities of a uniform belief."""
    cells = int(np.prod(grid.shape))
    return jnp.full((targets, cells), -jnp.log(cells))


def from_density(grid: Grid, pdfs):
    """(targets, cells) beliefs from one density per target (anything with ``.pdf``), by cell-center values."""
    rows = []
    for j, density in enumerate(pdfs):
        values = np.asarray(values_on(density, grid.points), dtype=np.float64)
        if not np.all(np.isfinite(values)) or values.min() < 0 or values.sum() <= 0:
            raise ValueError(f"prior[{j}]: must be finite, >= 0 and have mass on the domain")
        rows.append(np.log(np.maximum(values / values.sum(), 1e-300)))
    return jnp.asarray(np.stack(rows))


def likelihoods(sensor, grid: Grid, z, x):
    """(cells,) log p(z | x, theta_c) over the grid."""
    return jax.vmap(lambda t: sensor.loglik(z, x, t))(grid.points)


def update(logb, sensor, grid: Grid, z, x):
    """Bayes' rule for every target: ``logb`` (targets, cells), ``z`` (targets, 1 + m), x (dim,)."""
    return normalize(logb + jax.vmap(lambda zj: likelihoods(sensor, grid, zj, x))(z))


def entropy(logb):
    """(targets,) entropy of the cell probabilities in nats."""
    p = jnp.exp(logb)
    return -jnp.sum(jnp.where(p > 0, p * logb, 0.0), axis=-1)


def mean_and_cov(logb, grid: Grid):
    """(targets, dim) means and (targets, dim, dim) covariances of the grid beliefs (cell centers)."""
    p = jnp.exp(logb)
    pts = grid.points
    mean = p @ pts
    d = pts[None] - mean[:, None]
    cov = jnp.einsum("tc,tci,tcj->tij", p, d, d)
    return mean, cov


def map_estimate(logb, grid: Grid):
    """(targets, dim) the cell centers of highest probability."""
    return grid.points[jnp.argmax(logb, axis=-1)]


def spread(logb, grid: Grid):
    """(targets,) the largest posterior standard deviation: sqrt of the covariance's top eigenvalue."""
    _, cov = mean_and_cov(logb, grid)
    return jnp.sqrt(jnp.maximum(jnp.linalg.eigvalsh(cov)[:, -1], 0.0))
