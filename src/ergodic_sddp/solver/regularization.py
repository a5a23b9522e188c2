"""The regularization policy: how mu (Levenberg–Marquardt on Q_uu) follows the iterations.

Driven by what the last iteration achieved, as in Crocoddyl's ``ddp.cpp``:

* Q_uu + mu I not positive definite, or no step size passed the acceptance test:
  mu <- max(mu_min, factor * mu) (the nominal is kept);
* accepted with a short step (alpha < ``SHORT_STEP``): the quadratic model is poor far from
  the nominal, so mu is raised the same way: the next step is shorter but better predicted;
* accepted with a long step (alpha >= ``LONG_STEP``) or nothing left to gain:
  mu <- mu / factor, and 0 once it reaches mu_min (the exact Newton step).

mu is never lowered after a short step (the old policy lowered it after any accepted step,
even alpha = 2^-29, which kept the model wrong for many iterations). Pure functions of arrays,
so the policy runs inside the compiled solver loop.
"""
from __future__ import annotations

import jax.numpy as jnp

FACTOR = 10.0
SHORT_STEP = 0.01   # Crocoddyl's th_stepinc
LONG_STEP = 0.5     # Crocoddyl's th_stepdec


def raise_mu(mu, mu_min):
    return jnp.maximum(mu_min, mu * FACTOR)


def lower_mu(mu, mu_min):
    lowered = mu / FACTOR
    return jnp.where(lowered <= mu_min * (1 + 1e-9), 0.0, lowered)  # 1e-5 / 10 rounds above 1e-6


def next_mu(mu, accepted, step, mu_min):
    """mu for the next iteration after an iteration that ran with ``mu``.

    ``accepted``: a step was taken (or there was nothing to gain, ``step`` = 1 then);
    ``step``: its length alpha (ignored when not accepted).
    """
    short = ~accepted | (step < SHORT_STEP)
    long = accepted & (step >= LONG_STEP)
    return jnp.where(short, raise_mu(mu, mu_min), jnp.where(long, lower_mu(mu, mu_min), mu))
