"""Certify an answer with code of its own: the merit's gradient and Hessian by automatic differentiation.

:func:`stationarity` shares no numerical code with the solver. For any control sequence (a
loaded solution, another solver's answer, a hand-made guess) it rolls the states out again and

* **DDP**: differentiates the noise-free rollout cost J(U) in reverse mode (an adjoint, as trajax's);
* **S-DDP**: first computes the noise model W(k+1) along the rollout by a short dense recursion
  written here (the Gauss–Newton value Hessians at mu = 0, free gains, noise terms reading the
  recursion's own W), then differentiates M(U; W) = J(U) + 1/2 sum_k sum_i F_i^T W(k+1) F_i with
  W held fixed: the function whose stationary points are S-DDP's answers (docs/decisions.md).

Then it forms the Hessian of the same function in the inputs that are not held at a control
limit, by forward-over-reverse differentiation, and reports its smallest eigenvalue. An answer
is ``certified`` when the gradient is small relative to the merit (``tolerance``) *and* that
Hessian is positive definite: a saddle or a maximum with a zero gradient is not an answer.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..core.checks import choice, positive_float, require_float64
from ..core.programs import jit
from .driver import check_controls
from .options import METHODS

__all__ = ["Stationarity", "stationarity", "total_merit"]

# Hessian columns formed per batch: bounds the memory of the forward-over-reverse products.
HESSIAN_BATCH = 64


class Stationarity(NamedTuple):
    """How far a control sequence is from an answer of the named method."""

    gradient: float  # sqrt(sum_k |dM/du_k|^2), inputs held at a limit and pushed outward excluded
    relative: float  # gradient / (1 + |merit|): compared with ``tolerance``
    per_step: np.ndarray  # (N, p) dM/du_k (zero where an input at a limit is pushed outward)
    merit: float  # M at the controls: cost + 1/2 sum_k T_k (DDP: the cost)
    min_curvature: float  # smallest eigenvalue of the merit's Hessian in the free inputs
    regularization: float  # the shift that Hessian needs to be positive definite (0: none)
    certified: bool  # relative <= tolerance and the Hessian positive definite


def stationarity(problem, solution, method: str = "sddp", tolerance: float = 1e-6) -> Stationarity:
    """Certify ``solution`` as an answer of ``method`` ("sddp" or "ddp") for ``problem``.

    ``solution``: a :class:`~ergodic_sddp.Solution` (a loaded one too), anything with ``.u``, or
    an (N, p) array of controls. ``tolerance``: the largest ``relative`` gradient that counts
    as zero (the solver's default ``gradient_tolerance``).

    Raises ValueError naming the argument for an unknown method, a tolerance that is not a
    positive finite number, or controls of the wrong shape.
    """
    choice(method, "method", METHODS)
    positive_float(tolerance, "tolerance")
    require_float64("stationarity")
    u = jnp.asarray(check_controls(problem, np.asarray(getattr(solution, "u", solution))))
    merit, g, eigenvalues = _certify(problem, u, noisy=method == "sddp")
    g, merit, eigenvalues = np.asarray(g), float(merit), np.asarray(eigenvalues)
    norm = float(np.sqrt(np.sum(g**2)))
    relative = norm / (1.0 + abs(merit))
    lowest = float(eigenvalues.min())
    positive = lowest > 1e-12 * float(np.abs(eigenvalues).max())
    return Stationarity(
        gradient=norm,
        relative=relative,
        per_step=g,
        merit=merit,
        min_curvature=lowest,
        regularization=0.0 if positive else float(-lowest + 1e-12 * np.abs(eigenvalues).max()),
        certified=bool(relative <= tolerance and positive),
    )


def total_merit(problem):
    """The function us (N, p) -> M(us; W(us)): S-DDP's merit with its noise model recomputed from
    ``us`` and differentiated through (not held fixed as in :func:`stationarity`).

    Its stationary points are not S-DDP's answers (those are eq. (4)'s self-consistent points, a
    zero gradient with W held fixed); ``benchmarks/total_merit.py`` minimizes it from them and
    compares the two in the study (docs/decisions.md, "S-DDP on the total merit"). Jittable.
    """

    def merit(us):
        return _merit_fn(problem, _noise_model(problem, _rollout(problem, us), us))(us.reshape(-1))

    return merit


def _steps_on(problem):
    mask = problem.step_mask
    return jnp.ones(problem.horizon, bool) if mask is None else jnp.asarray(mask) > 0


def _rollout(problem, us):
    """(N+1, n) noise-free states of ``us`` (padding steps keep the state)."""

    def step(x, inp):
        u, on = inp
        return jnp.where(on, problem.step_mean(x, u), x), x

    xN, xs = jax.lax.scan(step, problem.initial_state, (us, _steps_on(problem)))
    return jnp.concatenate([xs, xN[None]])


def _cost(problem, xs, us):
    on = _steps_on(problem)
    stage = jax.vmap(problem.stage_cost)(xs[:-1], us, jnp.arange(problem.horizon))
    return jnp.sum(jnp.where(on, stage, 0.0)) + problem.final_cost(xs[-1])


def _noise_model(problem, xs, us):
    """(N, n, n) W(k+1) along (xs, us): the Riccati recursion of the linearized dynamics with
    multiplicative noise, free gains, mu = 0. Dense and direct: the certificate's own code."""
    on = _steps_on(problem)
    A, B = jax.vmap(jax.jacfwd(problem.step_mean, argnums=(0, 1)))(xs[:-1], us)
    F = jax.vmap(problem.noise_columns)(xs[:-1], us)  # (N, n, m)
    Fx, Fu = jax.vmap(jax.jacfwd(problem.noise_columns, argnums=(0, 1)))(xs[:-1], us)  # (N, n, m, n|p)
    hess = jax.vmap(jax.hessian(problem.stage_cost, argnums=(0, 1)), in_axes=(0, 0, 0))
    (lxx, _), (lux, luu) = hess(xs[:-1], us, jnp.arange(problem.horizon))

    def step(W, inp):
        A, B, Fx, Fu, lxx, luu, lux, on = inp
        Qxx = lxx + A.T @ W @ A + jnp.einsum("aix,ab,biy->xy", Fx, W, Fx)
        Quu = luu + B.T @ W @ B + jnp.einsum("aiu,ab,biv->uv", Fu, W, Fu)
        Qux = lux + B.T @ W @ A + jnp.einsum("aiu,ab,bix->ux", Fu, W, Fx)
        W_new = Qxx - Qux.T @ jnp.linalg.solve(Quu, Qux)
        return jnp.where(on, 0.5 * (W_new + W_new.T), W), W

    WN = jax.hessian(problem.final_cost)(xs[-1])
    _, W_next = jax.lax.scan(step, WN, (A, B, Fx, Fu, lxx, luu, lux, on), reverse=True)
    del F
    return W_next


def _merit_fn(problem, W):
    """U (flat) -> M(U; W): the rollout cost plus the 1/2 T terms with W held fixed (None: DDP)."""
    N = problem.horizon

    def merit(flat):
        us = flat.reshape(N, -1)
        xs = _rollout(problem, us)
        cost = _cost(problem, xs, us)
        if W is None:
            return cost
        F = jax.vmap(problem.noise_columns)(xs[:-1], us)
        T = jnp.einsum("kai,kab,kbi->k", F, W, F)
        return cost + 0.5 * jnp.sum(jnp.where(_steps_on(problem), T, 0.0))

    return merit


def _free_inputs(problem, us, g):
    """(N, p) bool: inputs not held at a control limit by a gradient pushing outward."""
    if problem.control_bounds is None:
        return jnp.ones(us.shape, bool)
    lo, hi = problem.control_bounds
    scale = 1e-12 * (1.0 + jnp.abs(us))
    return ~(((us <= lo + scale) & (g > 0)) | ((us >= hi - scale) & (g < 0)))


@partial(jit, static_argnames=("noisy",))
def _certify(problem, us, *, noisy):
    """(merit, (N, p) projected gradient, eigenvalues of the free-input Hessian)."""
    W = jax.lax.stop_gradient(_noise_model(problem, _rollout(problem, us), us)) if noisy else None
    merit_fn = _merit_fn(problem, W)
    flat = us.reshape(-1)
    merit, g = jax.value_and_grad(merit_fn)(flat)
    free = _free_inputs(problem, us, g.reshape(us.shape)).reshape(-1)
    hvp = lambda v: jax.jvp(jax.grad(merit_fn), (flat,), (v,))[1]
    H = jax.lax.map(hvp, jnp.eye(flat.size), batch_size=HESSIAN_BATCH)
    H = 0.5 * (H + H.T)
    # held inputs: rows and columns replaced by the largest curvature, so they never set the minimum
    big = jnp.max(jnp.abs(jnp.diag(H))) + 1.0
    both = free[:, None] & free[None, :]
    H = jnp.where(both, H, jnp.where(jnp.eye(flat.size, dtype=bool), big, 0.0))
    return merit, jnp.where(free, g, 0.0).reshape(us.shape), jnp.linalg.eigvalsh(H)
