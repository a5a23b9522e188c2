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
    """
    chi = jnp.asarray(chi)
    if chi.ndim != 2 or chi.shape[1] != basis.dim:
        raise ValueError(f"chi: expected shape (N, {basis.dim}), got {tuple(chi.shape)}")
    coeffs = basis.coefficients(phi) if hasattr(phi, "pdf") else jnp.asarray(phi)
    if coeffs.shape != (basis.size,):
        raise ValueError(f"phi: expected {basis.size} coefficients, got shape {tuple(np.shape(coeffs))}")
    c = jnp.mean(basis.evaluate(chi), axis=0)
    return float(jnp.sum(basis.weights * (c - coeffs) ** 2))
