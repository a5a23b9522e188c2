"""The search direction of one S-DDP/DDP iteration: one interface over the backward passes.

Whatever backward pass runs (dense, structure-exploiting, with or without the box QP of
control limits), the solver sees the same :class:`Direction`: the feedforward steps k and
gains K, the gradient of the merit, the two coefficients of the quadratic model of the
merit along the step, and the value Hessian the noise terms of the merit need. The solver
never looks inside a backward pass, so a new one only has to fill this record.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .backward import (
    Taylor,
    dense_backward,
    dense_derivatives,
    noise_rows,
    step_mask,
    structured_backward,
    structured_derivatives,
)
from . import regularization
from .options import PassShape
from .regularization import FACTOR
from ..core.programs import jit

__all__ = [
    "Direction",
    "PassShape",
    "Regularized",
    "Taylor",
    "blank_direction",
    "derivatives",
    "direction",
    "exact_direction",
    "noise_rows",
    "regularized_direction",
    "step_mask",
]


class Direction(NamedTuple):
    k: jnp.ndarray  # (N, p) feedforward steps
    K: jnp.ndarray  # (N, p, n) feedback gains
    gradient: jnp.ndarray  # (N, p) dM/du_k of the merit with the noise model held fixed, projected on
    # the control limits: zero where an input at a limit is pushed outward
    descent: jnp.ndarray  # sum_k k^T Q_u: slope of the model along the step (< 0: descent)
    curvature: jnp.ndarray  # 1/2 sum_k k^T Q_uu k with the unregularized Q_uu (BackwardResult.curvature)
    noise_hessian: jnp.ndarray  # (N, r, r) the value Hessian the noise terms read at k+1 (S-DDP: the noise model W)
    ok: jnp.ndarray  # every regularized Q_uu positive definite and every V finite: the direction exists
    exact_pd: jnp.ndarray = True  # ok, and at mu = 0 (the exact Hessian needed no regularization)

    def model(self, alpha):
        """Predicted merit change of the step alpha k: alpha descent + alpha^2 curvature (Crocoddyl's dV_exp)."""
        return alpha * (self.descent + alpha * self.curvature)

    @property
    def gradient_norm(self):
        """sqrt(sum_k |dM/du_k|^2), the stationarity measure (mu does not enter it)."""
        return jnp.sqrt(jnp.sum(self.gradient**2))


def _projected(problem, us, g):
    """The gradient with the components that push an input at its limit further out removed: at a
    solution with binding limits those stay non-zero, so the stopping rule must not read them."""
    if problem.control_bounds is None:
        return g
    lo, hi = problem.control_bounds
    scale = 1e-12 * (1.0 + jnp.abs(us))
    held = ((us <= lo + scale) & (g > 0)) | ((us >= hi - scale) & (g < 0))
    return jnp.where(held, 0.0, g)


# derivatives and direction are jitted so that JAX traces each once per process and signature and
# every program that calls them (the start, the iteration, the final policy) reuses that trace:
# the persistent compilation cache does not skip tracing. XLA inlines the calls.
@partial(jit, static_argnames=("shape",))
def derivatives(problem, xs, us, noise_in_expansion, shape: PassShape) -> Taylor:
    """The derivatives along the nominal that :func:`direction` reads (independent of mu), and
    with ``shape.noisy`` (S-DDP) the nominal's noise model W (backward.with_noise_model);
    ``shape.batched``: called under ``vmap`` (the backward passes then scan every step,
    backward._scan_until_failure)."""
    run = structured_derivatives if shape.structured else dense_derivatives
    return run(problem, xs, us, noise_in_expansion, shape.second_order, shape.noisy, shape.batched)


@partial(jit, static_argnames=("shape",))
def direction(problem, xs, us, mu, noise_in_expansion, shape: PassShape, taylor: Taylor | None = None) -> Direction:
    """One backward pass along the nominal (xs, us) with value-Hessian regularization mu.

    ``noise_in_expansion`` = 1 for S-DDP, 0 for DDP (the noise columns switched off); ``shape``:
    which pass (:class:`~ergodic_sddp.solver.options.PassShape`: structured or dense, exact or
    Gauss–Newton Hessian, the noise model read or not, under ``vmap`` or not); ``taylor``:
    :func:`derivatives` of this nominal, if known.
    """
    run = structured_backward if shape.structured else dense_backward
    bw = run(
        problem, xs, us, mu, noise_in_expansion, shape.second_order, shape.noisy, taylor=taylor, batched=shape.batched
    )
    ok = bw.pd & bw.bounded & jnp.isfinite(bw.descent)
    return Direction(
        k=bw.k,
        K=bw.K,
        gradient=_projected(problem, us, bw.gradient),
        descent=bw.descent,
        curvature=bw.curvature,
        noise_hessian=bw.noise_hessian,
        ok=ok,
        exact_pd=ok & (mu == 0.0),
    )


def blank_direction(xs, us, taylor: Taylor) -> Direction:
    """Zeros in the shapes and types :func:`direction` returns along (xs, us), built from the shapes
    (``eval_shape`` would trace a whole backward pass). K acts on the full state (n); the noise
    Hessian lives on the rows of the derivatives' A (the sensor coordinates in the structured
    pass, all n in the dense one)."""
    (N, p), n, r = us.shape, xs.shape[1], taylor.dyn[0].shape[1]
    zero, no = jnp.zeros((), xs.dtype), jnp.zeros((), bool)
    return Direction(
        k=jnp.zeros((N, p), us.dtype),
        K=jnp.zeros((N, p, n), xs.dtype),
        gradient=jnp.zeros((N, p), us.dtype),
        descent=zero,
        curvature=zero,
        noise_hessian=jnp.zeros((N, r, r), xs.dtype),
        ok=no,
        exact_pd=no,
    )


class Regularized(NamedTuple):
    """What :func:`regularized_direction` found: the direction, the mu and adaptive factor it ran
    with, and how many backward passes it took."""

    direction: Direction
    mu: jnp.ndarray
    delta: jnp.ndarray
    passes: jnp.ndarray


def regularized_direction(pass_at, mu, delta, mu_min, mu_max) -> Regularized:
    """The direction of ``pass_at(mu)`` at the given mu, or, where that pass fails (a regularized
    Q_uu not positive definite, or a value recursion that runs away), at the mu of repeated
    :func:`~ergodic_sddp.solver.regularization.raise_mu` until one succeeds or mu exceeds mu_max
    (then the last failed direction, ``ok`` False). The retries happen inside one iteration, as
    Crocoddyl's computeDirection does: a failed pass says nothing about the step."""
    first = pass_at(mu)

    def retry(c):
        d, mu, delta, passes = c
        mu, delta = regularization.raise_mu(mu, delta, mu_min)
        return Regularized(pass_at(mu), mu, delta, passes + 1)

    failing = lambda c: ~c.direction.ok & (c.mu <= mu_max)
    start = Regularized(first, jnp.asarray(mu), jnp.asarray(delta), jnp.ones((), jnp.int32))
    return jax.lax.while_loop(failing, retry, start)


def exact_direction(
    problem, xs, us, noise_in_expansion, shape: PassShape, mu_min, mu_max, taylor: Taylor | None = None
):
    """The direction at mu = 0 if that pass succeeds, else at the smallest mu_min * FACTOR^j
    (j >= 0, up to mu_max) at which it does; returns (Direction, mu). The final policy's gains."""
    if taylor is None:
        taylor = derivatives(problem, xs, us, noise_in_expansion, shape)

    def gains(mu):
        return direction(problem, xs, us, mu, noise_in_expansion, shape, taylor=taylor)  # as the iteration calls it

    def body(c):  # one traced backward pass (compile time grows with every copy)
        _, mu, _ = c
        nxt = jnp.where(mu < 0, 0.0, jnp.where(mu == 0.0, mu_min, mu * FACTOR))
        nxt = jnp.asarray(nxt, xs.dtype)  # strongly typed, as the iteration's mu: one trace of the pass serves both
        return nxt, nxt, gains(nxt)

    blank = blank_direction(xs, us, taylor)
    cond = lambda c: ~c[2].ok & (c[1] <= mu_max)
    _, mu, d = jax.lax.while_loop(cond, body, (0.0, jnp.array(-1.0), blank))
    return d, mu
