"""Target information densities phi on the domain M (§III).

Each density has ``.pdf(points)`` mapping (..., N) to (...). The ergodic problem
renormalizes the density on M (docs/decisions.md: a Gaussian whose mass leaks past the
edges is renormalized on M), so ``pdf`` need not integrate to one on M.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular
import numpy as np

from ..core.checks import as_float_array, mixture_arrays, spd_matrix
from ..core.programs import jit
from ..core.pytree import pytree_dataclass


def _gaussian_pdf(points, mean, chol):
    """N(points; mean, chol chol^T) for points of shape (..., N)."""
    dim = mean.shape[0]
    diff = points - mean
    # whitened by the (dim, dim) inverse factor, one product: XLA's triangular solve with a million
    # right-hand sides (the quadrature grid) took 6x as long
    inverse = solve_triangular(chol, jnp.eye(dim, dtype=chol.dtype), lower=True)
    maha = jnp.sum((diff @ inverse.T) ** 2, axis=-1)
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diag(chol)))
    return jnp.exp(-0.5 * maha - 0.5 * (dim * jnp.log(2 * jnp.pi) + logdet))


@pytree_dataclass()
class Gaussian:
    """A normal density N(mean, cov) on the N explored coordinates.

    Args:
        mean: (N,) the mean, in the domain's units.
        cov: (N, N) the covariance, symmetric positive definite (units squared).

    Raises:
        TypeError: ``mean`` or ``cov`` is not an array of numbers.
        ValueError: a wrong shape, a non-finite entry, or a ``cov`` that is not symmetric positive definite.
    """

    mean: jnp.ndarray
    cov: jnp.ndarray

    def __post_init__(self):
        mean = as_float_array(self.mean, "mean", ndim=1)
        cov = spd_matrix(self.cov, "cov", size=mean.size)
        object.__setattr__(self, "mean", jnp.asarray(mean))
        object.__setattr__(self, "cov", jnp.asarray(cov))

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    def pdf(self, points):
        return _gaussian_pdf(jnp.asarray(points), self.mean, jnp.linalg.cholesky(self.cov))


@pytree_dataclass()
class GaussianMixture:
    """A mixture of J normal densities, sum_j w_j N(mean_j, cov_j).

    Args:
        weights: (J,) the w_j, >= 0 and summing to 1 (within 1e-6; weights that do not are refused
            rather than silently rescaled, so a typo cannot change the map).
        means: (J, N) one mean per row.
        covs: (J, N, N) one symmetric positive definite covariance per component.

    Raises:
        TypeError: an argument that is not an array of numbers.
        ValueError: weights that are negative or do not sum to 1, shapes that disagree, a non-finite
            entry, or a covariance that is not symmetric positive definite (``covs[j]`` named).
    """

    weights: jnp.ndarray
    means: jnp.ndarray
    covs: jnp.ndarray

    def __post_init__(self):
        w, means, covs = mixture_arrays(self.weights, self.means, self.covs)
        object.__setattr__(self, "weights", jnp.asarray(w))
        object.__setattr__(self, "means", jnp.asarray(means))
        object.__setattr__(self, "covs", jnp.asarray(covs))

    @property
    def dim(self) -> int:
        return int(self.means.shape[1])

    def pdf(self, points):
        points = jnp.asarray(points)
        chols = jnp.linalg.cholesky(self.covs)
        total = 0.0
        for j in range(self.weights.shape[0]):
            total = total + self.weights[j] * _gaussian_pdf(points, self.means[j], chols[j])
        return total


@pytree_dataclass()
class Uniform:
    """The uniform density on the box [0, L_1] x ... x [0, L_N].

    Args:
        lengths: (N,) the side lengths L_i, each > 0.

    Raises:
        TypeError: ``lengths`` is not an array of numbers.
        ValueError: not one dimension, a side length <= 0, or a non-finite entry.
    """

    lengths: jnp.ndarray

    def __post_init__(self):
        lengths = as_float_array(self.lengths, "lengths", ndim=1)
        if np.any(lengths <= 0):
            raise ValueError("lengths: each side length must be > 0")
        object.__setattr__(self, "lengths", jnp.asarray(lengths))

    @property
    def dim(self) -> int:
        return int(self.lengths.shape[0])

    def pdf(self, points):
        points = jnp.asarray(points)
        inside = jnp.all((points >= 0) & (points <= self.lengths), axis=-1)
        return jnp.where(inside, 1.0 / jnp.prod(self.lengths), 0.0)


@pytree_dataclass()
class GridDensity:
    """A density given as an array of cell values on a regular grid over the domain.

    ``values[i_1, ..., i_N]`` is the (relative) information in cell (i_1, ..., i_N),
    axis j spanning [0, lengths[j]] in ``values.shape[j]`` equal cells (so for an
    image shown with ``imshow(values.T, origin="lower")`` axis 0 is x). The density
    is piecewise constant and normalized on the domain; its Fourier coefficients are
    computed exactly, cell by cell (no quadrature error).

    Args:
        values: (M_1, ..., M_N) cell values, >= 0 with a positive sum (only their ratios matter).
        lengths: (N,) the domain's side lengths, each > 0 (those of the basis it is used with).

    Raises:
        TypeError: an argument that is not an array of numbers.
        ValueError: ``values`` with another number of dimensions than ``lengths`` has entries, a
            negative or non-finite value, no mass, or a side length <= 0.
    """

    values: jnp.ndarray
    lengths: jnp.ndarray

    def __post_init__(self):
        values = as_float_array(self.values, "values")
        lengths = as_float_array(self.lengths, "lengths", ndim=1)
        if values.ndim != lengths.size:
            raise ValueError(f"values: expected {lengths.size} dimensions (one per side length), got {values.ndim}")
        if np.any(lengths <= 0):
            raise ValueError("lengths: each side length must be > 0")
        if values.min() < 0:
            raise ValueError("values: a density must be >= 0 everywhere")
        if values.sum() <= 0:
            raise ValueError("values: the density has no mass (all cells are zero)")
        cell_volume = np.prod(lengths / np.array(values.shape))
        object.__setattr__(self, "values", jnp.asarray(values / (values.sum() * cell_volume)))
        object.__setattr__(self, "lengths", jnp.asarray(lengths))

    @property
    def dim(self) -> int:
        return int(self.lengths.shape[0])

    def pdf(self, points):
        points = jnp.asarray(points)
        shape = jnp.array(self.values.shape)
        cells = jnp.floor(points / self.lengths * shape).astype(int)
        inside = jnp.all((points >= 0) & (points <= self.lengths), axis=-1)
        cells = jnp.clip(cells, 0, shape - 1)
        return jnp.where(inside, self.values[tuple(jnp.moveaxis(cells, -1, 0))], 0.0)

    def coefficients_on(self, basis):
        """Exact integrals of the piecewise-constant density against each G_k."""
        lengths = np.asarray(basis.lengths)
        if not np.allclose(lengths, np.asarray(self.lengths)):
            raise ValueError(
                f"lengths: the grid covers {np.asarray(self.lengths).tolist()} but the basis "
                f"domain is {lengths.tolist()}; they must agree"
            )
        values = np.asarray(self.values)
        tensor = values
        ks = np.arange(basis.K + 1)
        for axis, L in enumerate(lengths):
            edges = np.linspace(0.0, L, values.shape[axis] + 1)
            freq = ks * np.pi / L
            with np.errstate(divide="ignore", invalid="ignore"):
                integ = (np.sin(np.outer(edges[1:], freq)) - np.sin(np.outer(edges[:-1], freq))) / freq
            integ[:, 0] = np.diff(edges)
            tensor = np.moveaxis(np.tensordot(tensor, integ, axes=([axis], [0])), -1, axis)
        mass = float(tensor[(0,) * basis.dim])
        flat = tensor[tuple(np.asarray(basis.indices).T)]
        return flat / np.asarray(basis.norms), mass


# The library's own densities are pytrees with traceable pdfs, so one compiled program evaluates
# them on many points (and forms a tensor grid from its axes itself). Op by op, each of the pdf's
# operations would write its own array and, in a new process, compile or read its own program, and
# a 3-D quadrature grid would be built on the host (docs/benchmarks-history.md, "Issue 17, sixth
# session", has the times). Any other density (a user's object, which may compute with numpy) is
# called as it is.
_COMPILED = (Gaussian, GaussianMixture, Uniform)


def _grid(axes):
    xp = jnp if isinstance(axes[0], jnp.ndarray) else np
    return xp.stack(xp.meshgrid(*axes, indexing="ij"), axis=-1)


@jit
def _compiled_values(density, points):
    return density.pdf(points)


@jit
def _compiled_grid_values(density, axes):
    return density.pdf(_grid(axes))


def values_on(density, points):
    """``density.pdf(points)`` for points (..., N), compiled for the library's densities (any other
    density gets the points as a numpy array of its own, which it may change in place)."""
    if type(density) in _COMPILED:
        return _compiled_values(density, jnp.asarray(points))
    return density.pdf(np.array(points, dtype=np.float64))


def values_on_grid(density, axes):
    """The density at every point of the tensor grid of ``axes`` (one 1-D array per axis), shape
    (len(axes[0]), ..., len(axes[-1])); the grid is formed inside the compiled program."""
    if type(density) in _COMPILED:
        return _compiled_grid_values(density, tuple(jnp.asarray(a) for a in axes))
    return density.pdf(_grid([np.asarray(a, dtype=np.float64) for a in axes]))
