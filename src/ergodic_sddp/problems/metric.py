"""The ergodic metric of eq. (14) for a sampled trajectory."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def ergodic_metric(chi, basis, phi):
    """Eq. (14): sum_k Lambda_k (c_k - phi_k)^2 with c_k = (1/N) sum_j G_k(chi_j).

    Args:
        chi: (N, dim) samples of the explored coordinates at equal time steps
            (the discrete form of eq. 17, docs/decisions.md "Discretization").
        basis: a :class:`~ergodic_sddp.FourierBasis`.
        phi: a density (with ``.pdf``) or its coefficient vector ((K+1)^dim,).

    Returns:
        the metric, a float >= 0 (0 when the path's time average matches phi in every coefficient).

    Raises:
        ValueError: ``chi`` not of shape (N, dim) for the basis's dim, or ``phi``'s coefficients
            not (K+1)^dim of them.
    """
    chi = jnp.asarray(chi)
    if chi.ndim != 2 or chi.shape[1] != basis.dim:
        raise ValueError(f"chi: expected shape (N, {basis.dim}), got {tuple(chi.shape)}")
    coeffs = basis.coefficients(phi) if hasattr(phi, "pdf") else jnp.asarray(phi)
    if coeffs.shape != (basis.size,):
        raise ValueError(f"phi: expected {basis.size} coefficients, got shape {tuple(np.shape(coeffs))}")
    c = jnp.mean(basis.evaluate(chi), axis=0)
    return float(jnp.sum(basis.weights * (c - coeffs) ** 2))


# The relative weight of the balanced defaults (docs/problems.md, "Weights that cover your map"): about the
# balance of the shipped examples (1900-3300: q = 100, qf = 1000 with the orthonormal normaliser);
# the paper's weights on its own problem are 9.1 in these units, too weak to reach a second blob.
RELATIVE_WEIGHT = 2000.0


def still_sensor_metric(basis, phi) -> float:
    """The metric (14) of a sensor that never moves, averaged over where it stands in the domain:
    sum_{k != 0} Lambda_k (int_M G_k^2 / |M| + phi_k^2) (the k = 0 term is zero: G_0 = phi_0).

    It scales like the metric itself (1/h_k^2), so weights divided by it do not depend on the
    normaliser or the size of the domain. ``phi``: a density (with ``.pdf``) or its coefficients."""
    coeffs = np.asarray(basis.coefficients(phi) if hasattr(phi, "pdf") else phi)
    area = float(np.prod(np.asarray(basis.lengths)))
    terms = np.asarray(basis.weights) * (np.asarray(basis.squared_norms) / area + coeffs**2)
    return float(np.sum(terms[1:]))


def balanced_weights(basis, phi, duration: float, relative: float = RELATIVE_WEIGHT) -> tuple[float, float]:
    """Default (q, qf) of eq. (21) for a map and a horizon T = ``duration``: q = relative /
    (eps0 T^3), qf = relative / (eps0 T^2) with eps0 = :func:`still_sensor_metric`, so that a
    sensor that stays put pays the same ergodic cost (relative * (1/6 + 1/2)) on every map, with
    either normaliser and for every horizon."""
    eps0 = still_sensor_metric(basis, phi)
    T = float(duration)
    if not (eps0 > 0 and T > 0):
        raise ValueError(f"duration: need T > 0 and a density that is not the still sensor's, got T = {T}")
    return relative / (eps0 * T**3), relative / (eps0 * T**2)
