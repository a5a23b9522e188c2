"""The stopping rule: when may the solver say "converged"?

All three must hold at the current nominal (each scaled by 1 + |M|, M the merit):

1. **stationary**: the gradient of the merit with the noise model held fixed,
   sqrt(sum_k |dM/du_k|^2) <= ``gradient_tolerance`` (for DDP, of the cost). The backward pass
   carries the open-loop adjoint beside the value gradient for it; mu does not enter it, so a
   large mu cannot fake it (the closed-loop Q_u, which mu shrinks, is not read);
2. **a Newton step exists**: the pass at mu = 0 is positive definite and bounded, and mu <=
   mu_min: a zero gradient with an indefinite Q_uu (a saddle of the model) is not an answer;
3. **settled**: the merit has stopped moving: the last accepted step changed it by at most
   ``tolerance`` (relative), or the model predicts a full step would change it by at most
   ``decrease_tolerance``.

Pure functions of arrays, evaluated inside the compiled loop.
"""

from __future__ import annotations

import jax.numpy as jnp


def nothing_to_gain(direction, merit, decrease_tolerance):
    """The model's full-step decrease is negligible (below rounding of the merit, in practice)."""
    return direction.ok & (-direction.model(1.0) <= decrease_tolerance * (1.0 + jnp.abs(merit)))


def stationary(direction, merit, settings):
    return direction.ok & (direction.gradient_norm <= settings.gradient_tolerance * (1.0 + jnp.abs(merit)))


def converged(direction, merit, mu, last_change, settings):
    settled = (last_change <= settings.tolerance) | nothing_to_gain(direction, merit, settings.decrease_tolerance)
    # a saddle of the model (Q_u = 0 with an indefinite Q_uu) is not an answer
    return stationary(direction, merit, settings) & direction.exact_pd & (mu <= settings.mu_min) & settled
