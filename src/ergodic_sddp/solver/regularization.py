"""The regularization policy: how mu (added to the value Hessian, V' + mu I, as in Tassa, Erez &
Todorov 2012) follows the iterations.

A trust-region rule driven by how well the quadratic model predicted the step that was taken,
rho = (actual merit decrease) / (predicted decrease -(a descent + a^2 curvature), ``Direction.model``):

* no step size passed the acceptance test, or the accepted step was short
  (alpha < ``SHORT_STEP``) or badly predicted (rho < ``POOR``): mu is raised (:func:`raise_mu`): the next step is shorter and better predicted;
* accepted with a long step (alpha >= ``LONG_STEP``) that the model predicted well
  (rho >= ``GOOD``), or nothing left to gain: mu is lowered (:func:`lower_mu`), to 0 once
  below mu_min (the exact Newton step, whose local rate is quadratic);
* otherwise mu is kept.

The factor of a raise or a decrease adapts as in Tassa, Erez & Todorov (2012): runs of
failures or of successes accelerate, a change of direction starts again gently; this ends the
raise/lower/raise cycle of a fixed factor.

A pass that is not positive definite at mu never reaches this rule: it is retried with a raised
mu inside the iteration (``direction.regularized_direction``), so no iteration is spent on it.
Reading the step length alone (an earlier rule) never noticed a poor model that still descended,
so it never regularized one. Pure functions of arrays, so the policy runs inside
the compiled solver loop.
"""

from __future__ import annotations

import jax.numpy as jnp

FACTOR = 10.0  # the final policy's search for a PD mu (direction.exact_direction)
GROWTH = 1.6  # Tassa's Delta_0 (1.6 in his iLQG reference code): how fast the factor itself grows or shrinks
SHORT_STEP = 0.01  # Crocoddyl's th_stepinc
LONG_STEP = 0.5  # Crocoddyl's th_stepdec
POOR = 0.1  # rho below: the model over-promised by 10x
GOOD = 0.5  # rho above (with a long step): the model is trusted


def raise_mu(mu, delta, mu_min):
    """(mu, delta) after a failure: delta <- max(GROWTH, GROWTH delta), mu <- max(mu_min, mu delta):
    a run of failures raises mu ever faster."""
    delta = jnp.maximum(GROWTH, GROWTH * delta)
    return jnp.maximum(mu_min, mu * delta), delta


def lower_mu(mu, delta, mu_min):
    """(mu, delta) after a well-predicted step: delta <- min(1 / GROWTH, delta / GROWTH), mu <- mu
    delta, and 0 once below mu_min (the exact Newton step). Right after a raise the first decrease
    is gentle (mu / 2), so mu does not fall back to the value that just failed."""
    delta = jnp.minimum(1.0 / GROWTH, delta / GROWTH)
    lowered = mu * delta
    return jnp.where(lowered <= mu_min * (1 + 1e-9), 0.0, lowered), delta


def decrease_ratio(actual, predicted, scale):
    """rho = actual / predicted decrease (both > 0 for descent); 1 when the predicted decrease
    is at the rounding level of ``scale`` (the merit), where the quotient is noise."""
    tiny = predicted <= 1e-13 * (1.0 + jnp.abs(scale))
    return jnp.where(tiny, 1.0, actual / jnp.where(tiny, 1.0, predicted))


def next_mu(mu, delta, accepted, step, mu_min, ratio=1.0):
    """(mu, delta) for the next iteration after an iteration that ran with ``mu``.

    ``accepted``: a step was taken (or there was nothing to gain, ``step`` = 1 then);
    ``step``: its length alpha (ignored when not accepted); ``ratio``: rho of the step.
    """
    short = ~accepted | (step < SHORT_STEP) | ((ratio < POOR) & (step < 1.0))
    long = accepted & (step >= LONG_STEP) & (ratio >= GOOD)
    up, down = raise_mu(mu, delta, mu_min), lower_mu(mu, delta, mu_min)
    pick = lambda i: jnp.where(short, up[i], jnp.where(long, down[i], (mu, delta)[i]))
    return pick(0), pick(1)
