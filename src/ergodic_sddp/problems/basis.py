"""The cosine Fourier basis of §III-A and the Fourier coefficients phi_k (eq. 16).

G_k(chi) = (1/h_k) prod_i cos(k_i pi chi_i / L_i) on M = [0, L_1] x ... x [0, L_N].
The paper leaves the normaliser h_k open; two are offered (docs/decisions.md, "The Fourier
normaliser"):

* ``"orthonormal"`` (the default): h_k^2 = prod_i L_i * (1 if k_i = 0 else 1/2), which
  makes {G_k} orthonormal on M;
* ``"area"``: h_k = |M| = prod_i L_i for every k, so that phi_k and c_k are averages over
  the domain. This is the scale at which the paper's §IV numbers come out.

The choice rescales every coefficient, hence the weight of the ergodic metric against the
control cost: it changes the optimal trajectory, not only the printed numbers.
Multi-indices 0 <= k_j <= K in every dimension (eq. 15): (K+1)^N functions, ordered
lexicographically with the last dimension fastest.

Weights Lambda_k (eq. 14): ``"sobolev"`` (default) is (1 + |k|^2)^(-s) of Mathew & Mezić
(the paper's reference [5]); ``"paper"`` is the printed 1 / (1 + |k|^s); s = (N+1)/2.
"""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import numpy as np

from ..core.checks import as_float_array, choice, positive_int
from ..core.pytree import pytree_dataclass
from ..core.resources import check_solver_memory
from .densities import values_on_grid

WEIGHT_KINDS = ("sobolev", "paper")
NORMALIZATIONS = ("orthonormal", "area")

# Composite Gauss–Legendre quadrature used for phi_k when no closed form is used:
# QUADRATURE_ORDER nodes on each of `panels` equal sub-intervals per axis.
QUADRATURE_ORDER = 16
QUADRATURE_PANELS = {1: 256, 2: 64, 3: 16}  # N >= 4: 6 panels


def _weights(indices: np.ndarray, kind: str) -> np.ndarray:
    dim = indices.shape[1]
    s = (dim + 1) / 2.0
    norm2 = np.sum(indices.astype(np.float64) ** 2, axis=1)
    if kind == "sobolev":
        return (1.0 + norm2) ** (-s)
    return 1.0 / (1.0 + np.sqrt(norm2) ** s)


def _normalizers(indices: np.ndarray, lengths: np.ndarray, kind: str) -> np.ndarray:
    """h_k for every multi-index (module docstring)."""
    if kind == "area":
        return np.full(indices.shape[0], float(np.prod(lengths)))
    return np.sqrt(np.prod(np.where(indices == 0, 1.0, 0.5) * lengths, axis=1))


@pytree_dataclass(static=("K", "weight_kind", "normalization"))
class FourierBasis:
    """Cosine basis on a box; see the module docstring.

    Args:
        lengths: (N,) side lengths L_i of the domain [0, L_i].
        K: highest index per dimension (K >= 1).
        weights: ``"sobolev"`` (default) or ``"paper"``, see the module docstring.
        normalization: the normaliser h_k, ``"orthonormal"`` (default) or ``"area"``
            (module docstring; the study of §IV uses ``"area"``).

    Attributes:
        weight_kind: the weight formula's name.
        indices: ((K+1)^N, N) integer multi-indices k.
        weights: ((K+1)^N,) the Lambda_k of eq. (14).
        norms: ((K+1)^N,) the normalizers h_k.
        squared_norms: ((K+1)^N,) int_M G_k^2 (all ones when orthonormal).

    Raises:
        TypeError: ``lengths`` is not an array of numbers, or ``K`` not an integer.
        ValueError: no side length or one <= 0, ``K`` < 1, an unknown ``weights`` or
            ``normalization``, or (K+1)^N coefficients whose solver would not fit in this machine's
            memory (the message gives the estimate).
    """

    lengths: jnp.ndarray
    K: int
    weights: object = "sobolev"  # the kind at construction; the (K+1)^N array afterwards
    normalization: str = "orthonormal"
    weight_kind: str | None = None
    indices: jnp.ndarray | None = None
    norms: jnp.ndarray | None = None

    def __post_init__(self):
        lengths = as_float_array(self.lengths, "lengths", ndim=1)
        if lengths.size < 1 or np.any(lengths <= 0):
            raise ValueError("lengths: need at least one side length, each > 0")
        K = positive_int(self.K, "K", minimum=1)
        # (K+1)^N coefficients enter the solver's state: refuse before enumerating them
        check_solver_memory(0, 0, (K + 1) ** lengths.size, 1)
        kind = self.weights if isinstance(self.weights, str) else self.weight_kind
        object.__setattr__(self, "weight_kind", choice(kind, "weights", WEIGHT_KINDS))
        object.__setattr__(self, "normalization", choice(self.normalization, "normalization", NORMALIZATIONS))
        idx = np.array(list(itertools.product(range(K + 1), repeat=lengths.size)), dtype=np.int64)
        object.__setattr__(self, "lengths", jnp.asarray(lengths))
        object.__setattr__(self, "indices", jnp.asarray(idx))
        object.__setattr__(self, "weights", jnp.asarray(_weights(idx, self.weight_kind)))
        object.__setattr__(self, "norms", jnp.asarray(_normalizers(idx, lengths, self.normalization)))

    @property
    def dim(self) -> int:
        return int(self.indices.shape[1])

    @property
    def size(self) -> int:
        return int(self.indices.shape[0])

    def evaluate(self, points):
        """G_k at ``points`` of shape (..., N); returns (..., (K+1)^N)."""
        return self.from_tables(self.cosine_tables(points))

    def cosine_tables(self, points):
        """cos(k pi x_i / L_i) for k = 0..K at ``points`` (..., N); returns (..., N, K+1).
        :meth:`from_tables` turns them into G; the two are split so that a caller can build the
        tables of many points in one batched operation and combine them one point set at a time
        (the Monte Carlo does)."""
        points = jnp.asarray(points)
        # cos(k t) for k = 0..K by the Chebyshev recurrence cos(k t) = 2 cos(t) cos((k-1) t) - cos((k-2) t):
        # one cosine per coordinate instead of K+1 (float64 cosines dominate the cost of the
        # Monte Carlo); the recurrence's rounding error grows like k * eps (< 1e-14 for K <= 64).
        # The product with the identity leaves c1 as it is; it stops XLA from fusing (recomputing) the
        # cosine into each term of the recurrence below, 8 cosines per coordinate at K = 8 otherwise.
        c1 = jnp.cos(points * (jnp.pi / self.lengths)) @ jnp.eye(self.dim)
        terms = [jnp.ones_like(c1), c1]
        for _ in range(2, self.K + 1):
            terms.append(2.0 * c1 * terms[-1] - terms[-2])
        return jnp.stack(terms[: self.K + 1], axis=-1)

    def from_tables(self, cos, flat: bool = True):
        """G_k from :meth:`cosine_tables`' (..., N, K+1) tables; returns (..., (K+1)^N), or with
        ``flat=False`` the same numbers as a grid (..., K+1, ..., K+1) indexed by k_1, ..., k_N."""
        # Outer products axis by axis (first axis slowest) give the lexicographic order of
        # ``indices`` without gathers, which are slow on the CPU.
        out = cos[..., 0, :]
        for axis in range(1, self.dim):
            # the new axis's table against every axis before it (one of them once flattened)
            table = cos[(Ellipsis, axis) + (None,) * (1 if flat else axis) + (slice(None),)]
            out = out[..., None] * table
            if flat:
                out = out.reshape(out.shape[:-2] + (-1,))
        return out / (self.norms if flat else self.as_grid(self.norms))

    def as_grid(self, values):
        """(..., (K+1)^N) coefficient values as a grid (..., K+1, ..., K+1) (the order of ``indices``)."""
        return jnp.reshape(values, jnp.shape(values)[:-1] + (self.K + 1,) * self.dim)

    @property
    def max_abs(self) -> float:
        """An upper bound of |G_k| on the whole real line: 1 / min_k h_k (|cos| <= 1)."""
        return float(1.0 / np.min(np.asarray(self.norms)))

    @property
    def squared_norms(self) -> jnp.ndarray:
        """int_M G_k^2 = prod_i L_i (1 if k_i = 0 else 1/2) / h_k^2: one for every k when
        orthonormal, prod_i (1 or 1/2) / |M| for ``"area"``."""
        lengths = np.asarray(self.lengths)
        cos2 = np.prod(np.where(np.asarray(self.indices) == 0, 1.0, 0.5) * lengths, axis=1)
        return jnp.asarray(cos2 / np.asarray(self.norms) ** 2)

    def reconstruct(self, coefficients, points):
        """The function whose coefficients int_M f G_k are ``a`` (shape (..., (K+1)^N)), at ``points``:
        sum_k a_k G_k / int_M G_k^2 (the division is by one when orthonormal)."""
        return jnp.sum(self.evaluate(points) * (coefficients / self.squared_norms), axis=-1)

    def coefficients(self, density) -> jnp.ndarray:
        """phi_k of eq. (16) for ``density`` renormalized on the domain (docs/decisions.md).

        A density may supply exact coefficients through a ``coefficients_on(basis)``
        method (``GridDensity`` does); otherwise composite Gauss–Legendre quadrature is
        used: 16 nodes on each of 64 panels per axis in 2-D (256 in 1-D, 16 in 3-D,
        6 beyond). For Gaussians whose standard deviations are at least L/100 the
        error is below 1e-10 relative to max |phi_k| (tests/test_ergodic.py checks
        1e-8 against the closed form).

        Raises:
            ValueError: if the density is negative somewhere on the quadrature grid or
                has no mass on the domain.
        """
        raw = getattr(density, "coefficients_on", None)
        if raw is not None:
            unnormalized, mass = raw(self)
            unnormalized = np.asarray(unnormalized)
            if unnormalized.shape != (self.size,) or not np.all(np.isfinite(unnormalized)):
                raise ValueError(
                    f"density: coefficients_on(basis) must return {self.size} finite coefficients (one "
                    f"per basis function) and the mass; got shape {unnormalized.shape}"
                    + ("" if unnormalized.shape != (self.size,) else " with non-finite entries")
                )
        else:
            unnormalized, mass = self._quadrature(density)
        if not np.isfinite(mass) or mass <= 1e-300:
            raise ValueError(
                f"density: has no mass on the domain [0, L] with L = {np.asarray(self.lengths).tolist()}; "
                "move it inside the domain or enlarge the domain"
            )
        return jnp.asarray(unnormalized / mass)

    def _quadrature(self, density):
        panels = QUADRATURE_PANELS.get(self.dim, 6)
        g, w = np.polynomial.legendre.leggauss(QUADRATURE_ORDER)
        axes_nodes, axes_weights = [], []
        for L in np.asarray(self.lengths):
            edges = np.linspace(0.0, L, panels + 1)
            half = np.diff(edges)[:, None] / 2.0
            axes_nodes.append(((edges[:-1, None] + half) + half * g).ravel())
            axes_weights.append((half * w).ravel())
        values = _real_values(values_on_grid(density, axes_nodes), tuple(a.size for a in axes_nodes))
        if not np.all(np.isfinite(values)) or values.min() < 0:
            raise ValueError("density: pdf must be finite and >= 0 everywhere on the domain")
        return self._contract(values, axes_nodes, axes_weights)

    def _contract(self, values, axes_nodes, axes_weights):
        """Separable integral of values * prod_i cos(k_i pi x_i / L_i) over the tensor grid."""
        tensor = values
        for axis, (nodes, wts, L) in enumerate(zip(axes_nodes, axes_weights, np.asarray(self.lengths))):
            cos = np.cos(np.outer(nodes, np.arange(self.K + 1)) * np.pi / L) * wts[:, None]
            tensor = np.tensordot(tensor, cos, axes=([axis], [0]))
            tensor = np.moveaxis(tensor, -1, axis)
        mass = float(tensor[(0,) * self.dim])
        flat = tensor[tuple(np.asarray(self.indices).T)]
        return flat / np.asarray(self.norms), mass


def _real_values(values, shape):
    """A pdf's values on the quadrature grid as float64, refused in the user's terms unless there is one
    real number per point (a flattened, scalar, complex or extra-axis result failed later with numpy's
    words, or lost its imaginary part silently)."""
    values = np.asarray(values)
    real = any(np.issubdtype(values.dtype, kind) for kind in (np.floating, np.integer, np.bool_))
    if values.shape != shape or not real:
        raise ValueError(
            f"density: pdf(points) must return one real value per point: shape {shape} for points of "
            f"shape {shape + (len(shape),)}; it returned shape {values.shape} of {values.dtype}"
        )
    return values.astype(np.float64)
