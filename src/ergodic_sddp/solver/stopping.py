"""The stopping rule: when may the solver say "converged"?

All three must hold at the current nominal (each scaled by 1 + |M|, M the merit):

1. **stationary**: the unregularized gradient sqrt(sum_k |Q_u|^2) <= ``gradient_tolerance``.
   Q_u does not contain mu (mu enters the backward pass only through the value gradient,
   by terms that vanish with Q_u), so a large mu cannot fake it; a rule that read the
   regularized step k, which mu shrinks to zero, would say "converged" after one iteration at
   mu = 1e6 with u unchanged;
2. **unregularized**: mu <= mu_min, so the step the model proposes is the Newton step;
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
