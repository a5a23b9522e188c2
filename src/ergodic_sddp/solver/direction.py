"""The search direction of one S-DDP/DDP iteration: one interface over the backward passes.

Whatever backward pass runs (dense, structure-exploiting, with or without the box QP of
control limits), the solver sees the same :class:`Direction`: the feedforward steps k and
gains K, the unregularized gradient Q_u, the two coefficients of the quadratic model of the
merit along the step, and the value Hessian the noise terms of the merit need. The solver
never looks inside a backward pass, so a new one only has to fill this record.
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .backward import (Taylor, dense_backward, dense_derivatives, noise_rows, step_mask, structured_backward,
                       structured_derivatives)
from .regularization import FACTOR
from ..core.programs import jit

__all__ = ["Direction", "Taylor", "blank_direction", "derivatives", "direction", "exact_direction", "noise_rows", "step_mask"]



class Direction(NamedTuple):
    k: jnp.ndarray              # (N, p) feedforward steps
    K: jnp.ndarray              # (N, p, n) feedback gains
    Qu: jnp.ndarray             # (N, p) gradient of the Q-functions in u (not regularized), projected on
                                # the control limits: zero where an input at a limit is pushed outward
    descent: jnp.ndarray        # sum_k k^T Q_u: slope of the model along the step (< 0: descent)
    curvature: jnp.ndarray      # 1/2 sum_k k^T Q_uu k with the unregularized Q_uu (BackwardResult.curvature)
    noise_hessian: jnp.ndarray  # (N, r, r) V_xx(k+1) on the rows the noise reaches
    ok: jnp.ndarray             # every step's system could be solved (the direction exists)
    exact_pd: jnp.ndarray = True  # every exact Q_uu + mu I was positive definite (a Newton step)

    def model(self, alpha):
        """Predicted merit change of the step alpha k: alpha descent + alpha^2 curvature (Crocoddyl's dV_exp)."""
        return alpha * (self.descent + alpha * self.curvature)

    @property
    def gradient_norm(self):
        """sqrt(sum_k |Q_u|^2), the stationarity measure (independent of mu at a stationary point)."""
        return jnp.sqrt(jnp.sum(self.Qu**2))


def _projected(problem, us, Qu):
    """The gradient with the components that push an input at its limit further out removed: at a
    solution with binding limits those stay non-zero, so the stopping rule must not read them."""
    if problem.control_bounds is None:
        return Qu
    lo, hi = problem.control_bounds
    scale = 1e-12 * (1.0 + jnp.abs(us))
    held = ((us <= lo + scale) & (Qu > 0)) | ((us >= hi - scale) & (Qu < 0))
    return jnp.where(held, 0.0, Qu)


# derivatives and direction are jitted so that JAX traces each once per process and signature and
# every program that calls them (the start, the iteration, the final policy) reuses that trace:
# tracing them again in each program was about half of a second process's first solve, which the
# persistent compilation cache does not skip (BENCHMARKS.md). XLA inlines the calls.
@partial(jit, static_argnames=("structured", "second_order"))
def derivatives(problem, xs, us, noise_in_expansion, structured: bool, second_order: bool) -> Taylor:
    """The derivatives along the nominal that :func:`direction` reads (independent of mu)."""
    run = structured_derivatives if structured else dense_derivatives
    return run(problem, xs, us, noise_in_expansion, second_order)


@partial(jit, static_argnames=("structured", "second_order", "free_noise_hessian"))
def direction(problem, xs, us, mu, noise_in_expansion, structured: bool, second_order: bool,
              free_noise_hessian: bool = False, taylor: Taylor | None = None) -> Direction:
    """Backward pass along the nominal (xs, us) with Levenberg–Marquardt regularization mu.

    ``noise_in_expansion`` = 1 for S-DDP, 0 for DDP (the noise columns switched off);
    ``second_order``: the exact second-order expansion, else the first-order one of eq. (4);
    ``free_noise_hessian``: S-DDP with control limits (backward.py's docstring);
    ``taylor``: :func:`derivatives` of this nominal, if already known.
    """
    run = structured_backward if structured else dense_backward
    bw = run(problem, xs, us, mu, noise_in_expansion, second_order, free_noise_hessian, taylor=taylor)
    return Direction(k=bw.k, K=bw.K, Qu=_projected(problem, us, bw.Qu), descent=bw.descent, curvature=bw.curvature,
                     noise_hessian=bw.noise_hessian, ok=bw.ok,
                     exact_pd=bw.exact_pd)


def blank_direction(xs, us, taylor: Taylor) -> Direction:
    """Zeros in the shapes and types :func:`direction` returns along (xs, us): the placeholder of
    the solver's state before its first pass. Built from the shapes, because asking JAX for them
    (``eval_shape``) traces a whole backward pass, about a tenth of a new process's first solve.
    K acts on the full state (n); V_xx(k+1) lives on the rows of the derivatives' A (the sensor
    coordinates in the structured pass, all n in the dense one)."""
    (N, p), n, r = us.shape, xs.shape[1], taylor.dyn[0].shape[1]
    zero, no = jnp.zeros((), xs.dtype), jnp.zeros((), bool)
    return Direction(k=jnp.zeros((N, p), us.dtype), K=jnp.zeros((N, p, n), xs.dtype), Qu=jnp.zeros((N, p), us.dtype),
                     descent=zero, curvature=zero, noise_hessian=jnp.zeros((N, r, r), xs.dtype), ok=no, exact_pd=no)


def exact_direction(problem, xs, us, noise_in_expansion, structured: bool, second_order: bool, free_noise_hessian: bool,
                    mu_min, mu_max, taylor: Taylor | None = None, known=None):
    """The direction at mu = 0 if every Q_uu is positive definite there, else at the smallest
    mu_min * FACTOR^j (j >= 0, up to mu_max) that makes them so; returns (Direction, mu).

    Its Q_u is the unregularized gradient of the expansion whatever mu it needed (mu enters Q_u
    only through V_x, by terms that vanish with Q_u). ``known = (direction, valid)``: a direction
    already computed at mu = 0 on this nominal, used as it is where ``valid``."""
    if taylor is None:
        taylor = derivatives(problem, xs, us, noise_in_expansion, structured, second_order)

    def gains(mu):
        return direction(problem, xs, us, mu, noise_in_expansion, structured, second_order, free_noise_hessian,
                         taylor=taylor)  # called as the iteration calls it (a keyword is another trace)

    def body(c):  # one traced backward pass (compile time grows with every copy)
        _, mu, _ = c
        nxt = jnp.where(mu < 0, 0.0, jnp.where(mu == 0.0, mu_min, mu * FACTOR))
        nxt = jnp.asarray(nxt, xs.dtype)  # strongly typed, as the iteration's mu: one trace of the pass serves both
        return nxt, nxt, gains(nxt)

    blank = blank_direction(xs, us, taylor)  # from the shapes: eval_shape would trace a whole pass
    cond = lambda c: ~(c[2].ok & c[2].exact_pd) & (c[1] <= mu_max)
    start = (0.0, jnp.array(-1.0), blank)
    if known is not None:
        d0, valid = known
        start = (0.0, jnp.where(valid, 0.0, -1.0), jax.tree_util.tree_map(lambda a, b: jnp.where(valid, a, b), d0, blank))
    _, mu, d = jax.lax.while_loop(cond, body, start)
    return d, mu
