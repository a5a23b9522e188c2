"""Backward passes of S-DDP (§II): the Q-function expansion and the value recursion.

Column-vector form of eqs. (6)–(12) with the corrections of docs/decisions.md (typos 1, 2).
With the discrete noise columns F_i (already multiplied by sqrt(dt) or dt, so the
dt of the script-letter terms is inside them) and V' = V(x_{k+1}):

    Q_x  = l_x + A^T V'_x + S,        S = sum_i F_ix^T V'_xx F_i
    Q_u  = l_u + B^T V'_x + U,        U = sum_i F_iu^T V'_xx F_i
    Q_xx = l_xx + A^T V'_xx A + F,    F = sum_i F_ix^T V'_xx F_ix
    Q_uu = l_uu + B^T V'_xx B + Z,    Z = sum_i F_iu^T V'_xx F_iu
    Q_ux = l_ux + B^T V'_xx A + L^T,  L = sum_i F_ix^T V'_xx F_iu
    T    = sum_i F_i^T V'_xx F_i      (enters the value as 1/2 T, eq. 10)

For S-DDP, V'_xx in the script-letter terms is the noise model W(k+1) of the nominal
(:func:`with_noise_model`): the value Hessians of the Gauss–Newton recursion at mu = 0 with the
free (unclamped) gains, whose own noise terms read W. W depends on the nominal alone, so every
pass along a nominal reads the same W, and the merit M(u; W) = J(u) + 1/2 sum_k T_k is one
function of the controls for that nominal. An S-DDP answer is a point where the gradient of
M(u; W) with W held fixed vanishes (eq. 4's fixed point, self-consistent as in iLQG); W moves
with the nominal, so the local rate is linear whatever the Hessian (docs/decisions.md). For DDP
the noise columns are zero and the answer is a stationary point of J.

Regularization (Tassa, Erez & Todorov 2012): the gains use V' + mu I in place of V',

    k = -Q~_uu^-1 Q_u,  K = -Q~_uu^-1 Q~_ux,  Q~_uu = Q_uu + mu B^T B,  Q~_ux = Q_ux + mu B^T A,

and the value update runs on the unregularized Q's in the expanded form of note 2:

    V_x  = Q_x + K^T Q_uu k + K^T Q_u + Q_ux^T k
    V_xx = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K

A pass reports whether every Q~_uu was positive definite (``pd``) and every V finite
(``bounded``); the solver retries a pass that is neither with a larger mu. Beside the value
gradient the pass carries the adjoint of the open-loop merit, so it also returns dM/du_k, the
gradient the stopping rule reads (the closed-loop Q_u is smaller than it away from a solution).

``second_order`` chooses the Hessian of the step, not the answer: ``True`` ("exact") adds
V'_x . f_ww + sum_i (W F_i) . F_i,ww to Q_xx, Q_ux, Q_uu (w = (x, u); :func:`_second_order_terms`),
``False`` is Gauss–Newton (the dynamics and noise linearized, the paper's eq. 4). At a point where
the gradient vanishes both have the same fixed points; they differ in the steps that get there.
With control limits, k and K come from a box-constrained QP (:func:`box_qp`); W keeps the free
gains, a continuous function of the nominal (docs/decisions.md, "Control limits in S-DDP").
Two implementations: ``dense_backward`` for any problem, and ``structured_backward``
for problems that declare the accumulator :class:`~ergodic_sddp.problems.problem.BlockForm`.
They give the same gains (tests/test_solver.py, ``make bench``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .linalg import SMALL, SMALL_STATE, cholesky_solve, mm, mv, small_dot, tmm, vm


class BackwardResult(NamedTuple):
    k: jnp.ndarray  # (N, p) feedforward steps
    K: jnp.ndarray  # (N, p, n) feedback gains
    noise_hessian: jnp.ndarray  # (N, r, r) the value Hessian the noise terms read at k+1, on the rows the noise reaches
    descent: jnp.ndarray  # sum_k k^T Q_u (first-order change of the merit; < 0 is descent)
    curvature: jnp.ndarray  # sum_k 1/2 k^T Q_uu k: the model is a descent + a^2 curvature
    pd: jnp.ndarray  # every regularized Q_uu was positive definite
    bounded: jnp.ndarray  # every value gradient and Hessian of the recursion is finite
    gradient: jnp.ndarray  # (N, p) dM/du_k of the open-loop merit (the adjoint, not the closed-loop Q_u)


def _gains(Quu, Qu, Qux, box=None):
    """k = -Quu^-1 Q_u and K = -Quu^-1 Q_ux (eq. 7) for an already regularized Quu, and whether
    Quu is positive definite (when it is not, k and K are finite garbage).

    With ``box = (lower, upper)`` on the step du (the control limits minus the nominal input),
    k solves the box-constrained QP min 1/2 du^T Quu du + Q_u^T du and the rows of K of the
    inputs clamped at a limit are zero (Tassa, Mansard & Todorov 2014).
    """
    H = _sym(Quu)
    rhs = jnp.concatenate([Qu[:, None], Qux], axis=1)
    X, pd = cholesky_solve(H, rhs)
    if box is None:
        return -X[:, 0], -X[:, 1:], pd
    p = Quu.shape[0]
    H = jnp.where(pd, H, jnp.eye(p))  # the QP needs a convex model; a failed pass is retried anyway
    k_free = -X[:, 0]
    inside = jnp.all((k_free > box[0]) & (k_free < box[1]))
    k, free = box_qp(H, Qu, box[0], box[1], k_free)
    Hf = jnp.where(free[:, None] & free[None, :], H, jnp.eye(p))
    Kf, _ = cholesky_solve(Hf, jnp.where(free[:, None], Qux, 0.0))
    # Where no limit binds, the unconstrained gains are the QP's solution: return them exactly.
    return jnp.where(inside, k_free, k), jnp.where(inside, -X[:, 1:], -Kf), pd


BOX_QP_ITERATIONS = 20


def box_qp(H, g, lower, upper, x0):
    """min 1/2 x^T H x + g^T x subject to lower <= x <= upper, H positive definite.

    Projected Newton (Bertsekas 1982, as in Tassa et al. 2014) with Bertsekas' epsilon-active
    set: an input within eps of a limit that the gradient pushes against is held, where eps
    shrinks with the projected-gradient residual. Without it, the projection of a Newton step
    that crosses a nearby limit need not descend, and the search can stall at a non-optimal
    point. Each iteration evaluates, at once, 8 step sizes along the projected Newton arc and 8
    along the projected gradient arc (which always descends unless x is optimal) and keeps the
    best; a fixed number of iterations (enough for the few inputs of a robot; exact once the
    active set is found). Returns x and the mask of free (not clamped) inputs.
    """
    p = H.shape[0]
    Hx = lambda x: jnp.sum(H * x[..., None, :], axis=-1)  # H @ x for x of shape (..., p)
    f = lambda x: 0.5 * jnp.sum(x * Hx(x), axis=-1) + jnp.sum(g * x, axis=-1)
    alphas = 0.5 ** jnp.arange(8.0)
    # gradient steps from 1/L down: L = a bound on the largest eigenvalue of H
    betas = alphas / jnp.maximum(jnp.max(jnp.sum(jnp.abs(H), axis=1)), 1e-300)

    def clamped_set(x, eps=0.0):
        grad = g + Hx(x)
        return ((x <= lower + eps) & (grad > 0)) | ((x >= upper - eps) & (grad < 0)), grad

    def body(_, x):
        residual = jnp.linalg.norm(x - jnp.clip(x - (g + Hx(x)), lower, upper))
        clamped, grad = clamped_set(x, jnp.minimum(residual, 1e-3 * jnp.min(upper - lower)))
        free = ~clamped
        Hf = jnp.where(free[:, None] & free[None, :], H, jnp.eye(p))
        step, _ = cholesky_solve(Hf, jnp.where(free, -grad, 0.0))
        newton = jnp.clip(x[None] + alphas[:, None] * step[None], lower, upper)
        gradient = jnp.clip(x[None] - betas[:, None] * grad[None], lower, upper)
        cands = jnp.concatenate([newton, gradient])
        vals = f(cands)
        best = jnp.argmin(vals)
        return jnp.where(vals[best] < f(x), cands[best], x)

    x = jax.lax.fori_loop(0, BOX_QP_ITERATIONS, body, jnp.clip(x0, lower, upper))
    return x, ~clamped_set(x)[0]


def _box(problem, u):
    """Bounds on the step du at nominal input u, or None."""
    if problem.control_bounds is None:
        return None
    lo, hi = problem.control_bounds
    return lo - u, hi - u


def _noise_products(V, F, Fx, Fu):
    """The script-letter terms of §II for noise columns F (r, m), Fx (r, m, n), Fu (r, m, p)."""
    if V.shape[0] > SMALL:  # large: library matrix products win
        VF = V @ F
        VFx = jnp.einsum("ab,bin->ain", V, Fx)
        VFu = jnp.einsum("ab,bip->aip", V, Fu)
        return {
            "S": jnp.einsum("ain,ai->n", Fx, VF),
            "U": jnp.einsum("aip,ai->p", Fu, VF),
            "F": jnp.einsum("aim,ain->mn", Fx, VFx),
            "Z": jnp.einsum("aip,aiq->pq", Fu, VFu),
            "Lt": jnp.einsum("aip,ain->pn", Fu, VFx),
            "T": jnp.sum(F * VF),
        }
    VF = mm(V, F)  # (r, m)
    VFx = jnp.sum(V[:, :, None, None] * Fx[None], axis=1)  # (r, m, n)
    VFu = jnp.sum(V[:, :, None, None] * Fu[None], axis=1)  # (r, m, p)
    return {
        "S": jnp.sum(Fx * VF[:, :, None], axis=(0, 1)),
        "U": jnp.sum(Fu * VF[:, :, None], axis=(0, 1)),
        "F": jnp.sum(Fx[:, :, :, None] * VFx[:, :, None, :], axis=(0, 1)),
        "Z": jnp.sum(Fu[:, :, :, None] * VFu[:, :, None, :], axis=(0, 1)),
        "Lt": jnp.sum(Fu[:, :, :, None] * VFx[:, :, None, :], axis=(0, 1)),
        "T": jnp.sum(F * VF),
    }


def step_mask(problem):
    """(N,) bool, False on padding steps (``problem.step_mask``: a re-plan over a shorter horizon
    padded to a fixed length so that it reuses one compilation, receding.py), or None.

    A padding step is skipped: x_{k+1} = x_k, no cost, no noise (its input has no effect)."""
    mask = problem.step_mask
    return None if mask is None else mask > 0


def _skip_padding(mask, dyn, cost):
    """Derivatives with the padding steps made inert (identity dynamics, zero cost, Q_uu = I)."""
    if mask is None:
        return dyn, cost
    on = lambda a: jnp.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, 0.0)
    A, B, F, Fx, Fu = dyn
    lx, lu, lxx, luu, lux = cost
    eye = lambda a: jnp.broadcast_to(jnp.eye(a.shape[-1]), a.shape)
    A = jnp.where(mask[:, None, None], A, eye(A))
    luu = jnp.where(mask[:, None, None], luu, eye(luu))
    return (A, on(B), on(F), on(Fx), on(Fu)), (on(lx), on(lu), on(lxx), luu, on(lux))


def _sym(M):
    return 0.5 * (M + M.T)


def _stage_derivatives(cost, x, u, k):
    lx, lu = jax.grad(cost, argnums=(0, 1))(x, u, k)
    (lxx, _), (lux, luu) = jax.hessian(cost, argnums=(0, 1))(x, u, k)
    return lx, lu, lxx, luu, lux


def _dynamics_derivatives(step_mean, noise_columns, x, u):
    A, B = jax.jacfwd(step_mean, argnums=(0, 1))(x, u)
    F = noise_columns(x, u)
    Fx, Fu = jax.jacfwd(noise_columns, argnums=(0, 1))(x, u)
    return A, B, F, Fx, Fu


class Taylor(NamedTuple):
    """What every backward pass along one nominal reads: its derivatives and, for S-DDP, the noise
    model W (mu does not enter any of it, so a retried pass reuses all of it)."""

    dyn: tuple  # A, B, F, Fx, Fu per step (padding steps made inert)
    cost: tuple  # lx, lu, lxx, luu, lux per step
    final: tuple  # (V_x, V_xx) of the final cost
    mean_hessian: object  # (N, rows, d, d) second derivatives of the mean step in w = (x, u); None: Gauss–Newton
    noise_hessian: object  # (N, r, m, d, d) those of the noise columns; None: Gauss–Newton
    coupling: object = None  # structured pass: (N, n_z, n_x) accumulator Jacobians G_x
    accumulator_hessian: object = None  # structured, exact Hessian: (N, n_z, n_x, n_x)
    noise_model: object = None  # S-DDP: (N, r, r) W(k+1), the value Hessian the noise terms read (noise_model)
    noise_model_ok: object = True  # whether W's recursion was positive definite at every step


def gauss_newton(taylor: Taylor) -> Taylor:
    """The same derivatives without the second-order terms of the dynamics (Gauss–Newton)."""
    return taylor._replace(mean_hessian=None, noise_hessian=None, accumulator_hessian=None)


def with_noise_model(problem, xs, us, taylor: Taylor, recursion, batched=False) -> Taylor:
    """``taylor`` with S-DDP's noise model W: the value Hessians of the Gauss–Newton recursion at
    mu = 0 whose noise terms read the recursion's own value Hessian, with the free (unclamped)
    gains. W is a function of the nominal alone, so each nominal computes it once; the passes of
    every retry and the merit of every trial step read it as data (docs/decisions.md, "What the
    S-DDP answer is"). ``recursion``: :func:`dense_noise_model` or :func:`structured_noise_model`.
    """
    W, ok = recursion(problem, xs, us, gauss_newton(taylor), batched)
    return taylor._replace(noise_model=W, noise_model_ok=ok)


def dense_noise_model(problem, xs, us, taylor: Taylor, batched=False):
    """W of :func:`with_noise_model` for the dense pass: (N, n, n) and whether every Q_uu was
    positive definite and the recursion finite. The value-Hessian half of :func:`dense_backward`
    at mu = 0 with its own V in the noise terms (the Gauss–Newton V_xx does not read V_x), so
    none of the pass's vector recursions, gains k or sums are computed."""
    dot = small_dot if xs.shape[1] <= SMALL_STATE else jnp.matmul

    def step(Vxx, inputs):
        (A, B, F, Fx, Fu), (_, _, lxx, luu, lux) = inputs
        Qxx, Quu, Qux = _dense_hessians(Vxx, A, B, lxx, luu, lux, _noise_products(Vxx, F, Fx, Fu), dot)
        X, pd = cholesky_solve(_sym(Quu), Qux)
        return _dense_value_hessian(Qxx, Quu, Qux, -X, dot), _pack((Vxx, pd))

    VN = taylor.final[1]
    shapes = (VN.shape, ())
    last, packed = _scan_until_failure(
        step, VN, (taylor.dyn, taylor.cost), shapes, lambda V, _: V, batched=batched, slots=(0, 1)
    )
    W, pd = _unpack(packed, shapes)
    return W, jnp.all(pd > 0) & jnp.all(jnp.isfinite(last))


def _dense_hessians(Vxx, A, B, lxx, luu, lux, nz, dot):
    """Q_xx, Q_uu, Q_ux of the dense pass from V' = Vxx and the noise products ``nz``."""
    VA, VB = dot(Vxx, A), dot(Vxx, B)
    return (lxx + dot(_t(A), VA) + nz["F"], luu + dot(_t(B), VB) + nz["Z"], lux + dot(_t(B), VA) + nz["Lt"])


def _dense_value_hessian(Qxx, Quu, Qux, K, dot):
    """V_xx = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K (note 2's expanded form), symmetrized."""
    return _sym(Qxx + dot(_t(K), dot(Quu, K) + Qux) + dot(_t(Qux), K))


def _t(M):
    return jnp.swapaxes(M, -1, -2)


def _w_hessian(fn, x, u):
    """Second derivatives of fn(x, u) (any output shape) in w = (x, u): shape out + (d, d)."""
    n = x.shape[0]
    return jax.hessian(lambda w: fn(w[:n], w[n:]))(jnp.concatenate([x, u]))


def _inert(mask, a):
    """a with its padding steps (mask False) zeroed."""
    if mask is None or a is None:
        return a
    return jnp.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, 0.0)


def _second_order_terms(hessians, vx, VF, n):
    """The second-order terms of the exact expansion at one step, split as (xx, ux, uu):

        V'_x . f_ww + sum_i (V'_xx F_i) . F_i,ww

    the second derivatives of V'(f(w)) + 1/2 sum_i F_i(w)^T V'_xx F_i(w) that the Gauss–Newton
    products of the first-order expansion (A^T V' A, F, Z, L) leave out. ``vx`` weights the rows
    of the mean step's Hessian, ``VF`` (r, m) the noise columns' Hessian."""
    fww, Fww = hessians
    if n <= SMALL_STATE:  # a few states: fusible sums, not two library calls
        H = jnp.sum(vx[:, None, None] * fww, axis=0) + jnp.sum(VF[:, :, None, None] * Fww, axis=(0, 1))
    else:
        H = jnp.tensordot(vx, fww, axes=1) + jnp.tensordot(VF, Fww, axes=2)
    return H[:n, :n], H[n:, :n], H[n:, n:]


def dense_derivatives(problem, xs, us, noise_in_expansion, second_order=False, noisy=False, batched=False) -> Taylor:
    """The :class:`Taylor` data of the dense pass along (xs, us); ``noisy``: with S-DDP's noise model
    (``batched``: as in :func:`dense_backward`)."""
    noise = lambda x, u: noise_in_expansion * problem.noise_columns(x, u)
    steps = jnp.arange(problem.horizon)
    dyn = jax.vmap(lambda x, u: _dynamics_derivatives(problem.step_mean, noise, x, u))(xs[:-1], us)
    cost = jax.vmap(lambda x, u, k: _stage_derivatives(problem.stage_cost, x, u, k))(xs[:-1], us, steps)
    final = (jax.grad(problem.final_cost)(xs[-1]), jax.hessian(problem.final_cost)(xs[-1]))
    mask = step_mask(problem)
    dyn, cost = _skip_padding(mask, dyn, cost)
    fww = Fww = None
    if second_order:
        fww = _inert(mask, jax.vmap(lambda x, u: _w_hessian(problem.step_mean, x, u))(xs[:-1], us))
        Fww = _inert(mask, jax.vmap(lambda x, u: _w_hessian(noise, x, u))(xs[:-1], us))
    taylor = Taylor(dyn, cost, final, fww, Fww)
    return with_noise_model(problem, xs, us, taylor, dense_noise_model, batched) if noisy else taylor


def _regularized(Quu, Qux, A, B, mu, dot=jnp.matmul):
    """Q_uu and Q_ux with the value Hessian V' + mu I in place of V' (Tassa, Erez & Todorov 2012):
    a large mu keeps the step close to the nominal's states, not only its inputs, so the gains
    stay stabilizing while the value update runs on the unregularized Q's. ``dot``: the pass's
    product (small_dot for small states: the two products fuse with the work around them, where
    ``@`` made each a library call, two of the 35 kernels of a unicycle's step)."""
    Bt = B.T
    return Quu + mu * dot(Bt, B), Qux + mu * dot(Bt, A)


def dense_backward(
    problem, xs, us, mu, noise_in_expansion, second_order=False, noisy=False, taylor=None, box=True, batched=False
) -> BackwardResult:
    """Generic S-DDP backward pass with dense (n, n) value Hessians. O(n^3) per step.

    ``second_order=True``: the exact Hessian (the terms of :func:`_second_order_terms`, weighted by
    the value gradient and by the noise model); ``False``: Gauss–Newton. ``noisy``: the noise terms
    read S-DDP's noise model W of the nominal (:func:`with_noise_model`), else the recursion's own
    value Hessian. ``mu``: the value-Hessian regularization (:func:`_regularized`). ``box=False``:
    control limits ignored. ``taylor``: from :func:`dense_derivatives` (computed here if None).
    ``batched``: the pass runs under ``vmap`` (:func:`_scan_until_failure`).
    """
    if taylor is None:
        taylor = dense_derivatives(problem, xs, us, noise_in_expansion, second_order, noisy, batched)
    n = xs.shape[1]
    curved = taylor.mean_hessian is not None
    given = taylor.noise_model is not None

    # Small systems (a robot's few states): products as fusible broadcasts, which XLA merges into
    # the elementwise work around them, instead of a library call (one kernel) each; on the CPU a
    # step's time is mostly its count of kernels (BENCHMARKS.md). Large ones: library products.
    dot = small_dot if n <= SMALL_STATE else jnp.matmul

    def step(carry, inputs):
        vx, lam, Vxx = carry
        (A, B, F, Fx, Fu), (lx, lu, lxx, luu, lux), hess, W, u = inputs
        V_noise = W if given else Vxx
        nz = _noise_products(V_noise, F, Fx, Fu)
        if curved:
            hxx, hux, huu = _second_order_terms(hess, vx, dot(V_noise, F), n)
            lxx, lux, luu = lxx + hxx, lux + hux, luu + huu
        Qx = lx + dot(vx, A) + nz["S"]
        Qu = lu + dot(vx, B) + nz["U"]
        Qxx, Quu, Qux = _dense_hessians(Vxx, A, B, lxx, luu, lux, nz, dot)
        Quu_reg, Qux_reg = _regularized(Quu, Qux, A, B, mu, dot)
        k, K, pd = _gains(Quu_reg, Qu, Qux_reg, _box(problem, u) if box else None)
        vx_new = Qx + dot(dot(Quu, k), K) + dot(Qu, K) + dot(k, Qux)
        Vxx_new = _dense_value_hessian(Qxx, Quu, Qux, K, dot)
        gradient = lu + dot(lam, B) + nz["U"]  # the adjoint of the open-loop merit
        lam_new = lx + dot(lam, A) + nz["S"]
        out = (k, K, V_noise, jnp.sum(k * Qu), 0.5 * jnp.sum(k * mv(Quu, k)), pd, gradient)
        return (vx_new, lam_new, Vxx_new), _pack(out)

    vx, Vxx = taylor.final
    N = problem.horizon
    hess = (taylor.mean_hessian, taylor.noise_hessian) if curved else (jnp.zeros(N),) * 2
    W = taylor.noise_model if given else jnp.zeros(N)
    p, r = us.shape[1], Vxx.shape[0]
    shapes = ((p,), (p, n), (r, r), (), (), (), (p,))
    held_noise = lambda carry, inputs: inputs[3] if given else carry[2]
    last, packed = _scan_until_failure(
        step, (vx, vx, Vxx), (taylor.dyn, taylor.cost, hess, W, us), shapes, held_noise, batched=batched
    )
    return _result(_unpack(packed, shapes), last)


def _result(arrays, last) -> BackwardResult:
    """The pass's record from its per-step outputs and its last carry (v, lambda, V at step 0).

    ``bounded`` reads that last carry only: each step's V and v are the next one's plus further
    terms (sums of products), and a non-finite number never turns finite in a sum or a product
    (inf * 0 is NaN), so one that appears at any step is still in the last carry. Checking every
    step's V in the scan cost four kernels a step (issue 35)."""
    k, K, Vn, descent, curvature, pd, gradient = arrays
    v, _, V = last
    bounded = jnp.all(jnp.isfinite(v)) & jnp.all(jnp.isfinite(V))
    return BackwardResult(k, K, Vn, jnp.sum(descent), jnp.sum(curvature), jnp.all(pd > 0), bounded, gradient)


def structured_derivatives(
    problem, xs, us, noise_in_expansion, second_order=False, noisy=False, batched=False
) -> Taylor:
    """The :class:`Taylor` data of the structured pass (sensor coordinates only) along (xs, us)."""
    bf = problem.block_form()
    nx = bf.n_sensor
    noise = lambda x, u: noise_in_expansion * bf.sensor_noise_columns(x, u)
    steps = jnp.arange(problem.horizon)
    x_nom, z_nom = xs[:, :nx], xs[:, nx:]
    dyn = jax.vmap(lambda x, u: _dynamics_derivatives(bf.sensor_step_mean, noise, x, u))(x_nom[:-1], us)
    cost = jax.vmap(lambda x, u, k: _stage_derivatives(bf.sensor_stage_cost, x, u, k))(x_nom[:-1], us, steps)
    Gx = jax.vmap(jax.jacfwd(bf.accumulator_step))(x_nom[:-1])
    mask = step_mask(problem)
    dyn, cost = _skip_padding(mask, dyn, cost)
    n = xs.shape[1]
    vN = jnp.concatenate([jax.grad(bf.sensor_final_cost)(x_nom[-1]), bf.z_final_weight * z_nom[-1]])
    VN = jnp.zeros((n, n)).at[:nx, :nx].set(jax.hessian(bf.sensor_final_cost)(x_nom[-1]))
    VN = _sym(VN + jnp.diag(jnp.concatenate([jnp.zeros(nx), bf.z_final_weight])))
    fww = Fww = Gxx = None
    if second_order:
        fww = _inert(mask, jax.vmap(lambda x, u: _w_hessian(bf.sensor_step_mean, x, u))(x_nom[:-1], us))
        Fww = _inert(mask, jax.vmap(lambda x, u: _w_hessian(noise, x, u))(x_nom[:-1], us))
        # forward over forward: the accumulator has few inputs (the sensor state) and many outputs
        # (one per basis function); jax.hessian's reverse pass per output is far slower here
        Gxx = _inert(mask, jax.vmap(jax.jacfwd(jax.jacfwd(bf.accumulator_step)))(x_nom[:-1]))
    taylor = Taylor(dyn, cost, (vN, VN), fww, Fww, _inert(mask, Gx), Gxx)
    return with_noise_model(problem, xs, us, taylor, structured_noise_model, batched) if noisy else taylor


def structured_backward(
    problem, xs, us, mu, noise_in_expansion, second_order=False, noisy=False, taylor=None, box=True, batched=False
) -> BackwardResult:
    """S-DDP backward pass exploiting the accumulator block form (problem.BlockForm).

    With s = [x; z]: A = I + D with D = [[A_x - I, 0], [G_x, 0]] non-zero only in the n_x
    sensor columns, B = [[B_x], [0]], noise only on x, and a cost separable in z with a
    diagonal weight. Then A^T V A = V + C E^T + E C^T + E (D_c^T C) E^T with C = V D_c
    (n, n_x) and E the embedding of the sensor coordinates, and the value update is a
    rank-p correction, so a step costs O(n^2 (n_x + p)) with n = n_x + n_z instead of the
    O(n^3) of :func:`dense_backward`, and a handful of matrix products instead of dozens.
    The second-order terms touch only the sensor block (G depends on x alone), and so does the
    regularization (B is zero on the accumulator rows). Gains equal those of
    :func:`dense_backward` (to rounding). Arguments as there (``taylor`` from
    :func:`structured_derivatives`).
    """
    if taylor is None:
        taylor = structured_derivatives(problem, xs, us, noise_in_expansion, second_order, noisy, batched)
    bf = problem.block_form()
    nx = bf.n_sensor
    mask = step_mask(problem)
    wz = bf.z_stage_weight
    n = xs.shape[1]
    eye_x = jnp.eye(nx)
    w_full = jnp.concatenate([jnp.zeros(nx), wz])
    on_steps = jnp.ones(problem.horizon) if mask is None else mask.astype(w_full.dtype)
    curved = taylor.mean_hessian is not None
    given = taylor.noise_model is not None
    pad = lambda M: jnp.pad(M, ((0, 0), (0, n - nx)))  # sensor columns to all n columns

    def step(carry, inputs):
        v, lam, V = carry
        (A, B, F, Fx, Fu), (lx, lu, lxx, luu, lux), G, hess, W, s, u, on = inputs
        w_step = w_full * on
        V_noise = W if given else V[:nx, :nx]
        nz = _noise_products(V_noise, F, Fx, Fu)
        if curved:
            fww, Fww, Gxx = hess
            hxx, hux, huu = _second_order_terms((fww, Fww), v[:nx], mm(V_noise, F), nx)
            lxx, lux, luu = lxx + hxx + jnp.tensordot(v[nx:], Gxx, axes=1), lux + hux, luu + huu
        Dc = jnp.concatenate([A - eye_x, G])  # (n, nx): the non-trivial columns of A
        Qs = v + w_step * s + jnp.pad(lx + vm(v, Dc) + nz["S"], (0, n - nx))
        Qu = lu + vm(v[:nx], B) + nz["U"]
        C, block, Qus, Quu = _structured_hessians(V, Dc, B, lxx, luu, lux, nz)
        # V' + mu I: B is zero on the accumulator rows, and A's sensor rows are [A_x, 0]
        k, K, pd = _gains(Quu + mu * tmm(B, B), Qu, Qus + mu * pad(tmm(B, A)), _box(problem, u) if box else None)
        v_new = Qs + vm(mv(Quu, k), K) + vm(Qu, K) + vm(k, Qus)
        # V_new = Q_ss + K^T Q_uu K + K^T Q_us + Q_us^T K, Q_ss = V + diag(w) + C E^T + E C^T
        # + E block E^T (E embeds the sensor coordinates): _value_update
        V_new = _value_update(V, w_step, K, 0.5 * mm(Quu, K) + Qus, C, _sym(block))
        gradient = lu + vm(lam[:nx], B) + nz["U"]  # the adjoint of the open-loop merit
        lam_new = lam + w_step * s + jnp.pad(lx + vm(lam, Dc) + nz["S"], (0, n - nx))
        out = (k, K, V_noise, jnp.sum(k * Qu), 0.5 * jnp.sum(k * mv(Quu, k)), pd, gradient)
        return (v_new, lam_new, V_new), _pack(out)

    vN, VN = taylor.final
    N = problem.horizon
    hess = (taylor.mean_hessian, taylor.noise_hessian, taylor.accumulator_hessian) if curved else (jnp.zeros(N),) * 3
    W = taylor.noise_model if given else jnp.zeros(N)
    inputs = (taylor.dyn, taylor.cost, taylor.coupling, hess, W, xs[:-1], us, on_steps)
    p = us.shape[1]
    shapes = ((p,), (p, n), (nx, nx), (), (), (), (p,))
    held_noise = lambda carry, inputs: inputs[4] if given else carry[2][:nx, :nx]
    padding = None if mask is None else (lambda inputs: inputs[-1] <= 0)
    last, packed = _scan_until_failure(step, (vN, vN, VN), inputs, shapes, held_noise, padding, batched)
    return _result(_unpack(packed, shapes), last)


def _structured_hessians(V, Dc, B, lxx, luu, lux, nz):
    """The pieces of the structured step's second-order Q's from V' = V: C = V D_c (n, n_x), the
    sensor block D_c^T C + l_xx + F (n_x, n_x), Q_us (p, n) and Q_uu (p, p)."""
    n, nx = V.shape[0], Dc.shape[1]
    pad = lambda M: jnp.pad(M, ((0, 0), (0, n - nx)))  # sensor columns to all n columns
    C = V @ Dc  # the O(n^2 nx) product
    VA_x = V[:nx] + pad(C)[:nx]  # the sensor rows of V A
    block = tmm(Dc, C) + lxx + nz["F"]
    Qus = tmm(B, VA_x) + pad(lux + nz["Lt"])
    Quu = luu + tmm(B, mm(V[:nx, :nx], B)) + nz["Z"]
    return C, block, Qus, Quu


def structured_noise_model(problem, xs, us, taylor: Taylor, batched=False):
    """W of :func:`with_noise_model` for the structured pass: (N, n_x, n_x) and whether every Q_uu
    was positive definite and the recursion finite. The value-Hessian half of
    :func:`structured_backward` at mu = 0 with its own V in the noise terms (the Gauss–Newton V
    does not read the value gradient), so none of the pass's vector recursions, gains k or sums
    are computed."""
    bf = problem.block_form()
    nx = bf.n_sensor
    mask = step_mask(problem)
    w_full = jnp.concatenate([jnp.zeros(nx), bf.z_stage_weight])
    on_steps = jnp.ones(problem.horizon) if mask is None else mask.astype(w_full.dtype)
    eye_x = jnp.eye(nx)

    def step(V, inputs):
        (A, B, F, Fx, Fu), (_, _, lxx, luu, lux), G, on = inputs
        Dc = jnp.concatenate([A - eye_x, G])
        C, block, Qus, Quu = _structured_hessians(V, Dc, B, lxx, luu, lux, _noise_products(V[:nx, :nx], F, Fx, Fu))
        X, pd = cholesky_solve(_sym(Quu), Qus)
        V_new = _value_update(V, w_full * on, -X, 0.5 * mm(Quu, -X) + Qus, C, _sym(block))
        return V_new, _pack((V[:nx, :nx], pd))

    shapes = ((nx, nx), ())
    padding = None if mask is None else (lambda inputs: inputs[-1] <= 0)
    last, packed = _scan_until_failure(
        step,
        taylor.final[1],
        (taylor.dyn, taylor.cost, taylor.coupling, on_steps),
        shapes,
        lambda V, _: V[:nx, :nx],
        padding,
        batched,
        slots=(0, 1),
    )
    W, pd = _unpack(packed, shapes)
    return W, jnp.all(pd > 0) & jnp.all(jnp.isfinite(last))


_SLOTS = (2, 5)  # where a pass's step puts V_noise and pd among (k, K, V_noise, descent, curvature, pd, gradient)


def _scan_until_failure(step, carry, inputs, shapes, held_noise, padding=None, batched=False, slots=_SLOTS):
    """``lax.scan(step, carry, inputs, reverse=True)``, (last carry, packed outputs), stopped after the
    first step whose regularized Q_uu is not positive definite.

    Once one step fails the pass has failed, whatever follows: the solver retries it at a larger
    mu, and the value recursion past an indefinite Q_uu means nothing. A failing pass usually
    fails within its first steps backward, so a retried pass costs a fraction of a full one. The
    steps not run keep zero outputs (pd = 0). The loop is a ``lax.while_loop`` over the steps,
    which costs what the scan does per step (a branch in every step of a scan cost more).

    ``slots``: the places of the noise-model output and of pd among the step's outputs.
    ``batched``: the pass runs under ``vmap``, where a while loop whose end differs between the
    problems selects its whole carry, output buffer included, at every step; there it is the
    plain scan. ``padding(inputs)``: True on a padding step (a re-plan padded to a fixed horizon,
    receding.py), branched past with k = 0, K = 0, pd = 1 and ``held_noise(carry, inputs)`` as its
    noise-model output: a padding step is inert (identity dynamics, no cost, no noise, Q_uu = I),
    and a branch is a few kernels where the step is dozens.
    """
    sizes = [int(np.prod(shape, dtype=int)) for shape in shapes]
    if padding is not None:
        step = _skipping_padding(step, shapes, held_noise, padding, slots)
    if batched:
        return jax.lax.scan(step, carry, inputs, reverse=True)
    slot, length = sum(sizes[: slots[1]]), jax.tree_util.tree_leaves(inputs)[0].shape[0]

    def body(c):  # lax's dynamic indexing: ``a[k]`` adds a wrap-around of negative k per input, per step
        k, inner, out, _ = c
        new, o = step(inner, jax.tree_util.tree_map(lambda a: jax.lax.dynamic_index_in_dim(a, k, 0, False), inputs))
        return k - 1, new, jax.lax.dynamic_update_index_in_dim(out, o, k, 0), o[slot] > 0

    dtype = jax.tree_util.tree_leaves(carry)[0].dtype
    start = (jnp.asarray(length - 1), carry, jnp.zeros((length, sum(sizes)), dtype), jnp.ones((), bool))
    _, last, packed, _ = jax.lax.while_loop(lambda c: (c[0] >= 0) & c[3], body, start)
    return last, packed


def _skipping_padding(step, shapes, held_noise, padding, slots):
    """The step with its padding steps branched past (:func:`_scan_until_failure`)."""

    def hold(carry, inputs):
        outputs = [jnp.zeros(shape) for shape in shapes]
        outputs[slots[0]] = held_noise(carry, inputs)
        outputs[slots[1]] = jnp.ones(())
        return carry, _pack(outputs)

    return lambda carry, inputs: jax.lax.cond(padding(inputs), hold, step, carry, inputs)


def _pack(arrays):
    """One step's outputs as one flat float vector (booleans as 0/1): a scan writes each output
    array of every step with a kernel of its own, so eight outputs cost eight kernels a step."""
    dtype = jnp.result_type(arrays[0])
    return jnp.concatenate([jnp.ravel(jnp.asarray(a, dtype)) for a in arrays])


def _unpack(packed, shapes):
    """The arrays of :func:`_pack` back, stacked over the steps: packed (N, total) -> (N,) + shape each."""
    out, start = [], 0
    for shape in shapes:
        size = int(np.prod(shape, dtype=int))
        out.append(packed[:, start : start + size].reshape((packed.shape[0],) + shape))
        start += size
    return out


def _value_update(V, w, K, W, C, block):
    """V_new = V + diag(w) + K^T W + W^T K + C E^T + E C^T + E block E^T for the structured pass.

    W = 1/2 Q_uu K + Q_us, so that K^T W + W^T K = K^T Q_uu K + K^T Q_us + Q_us^T K; E embeds
    the n_x sensor coordinates. Every term is exactly symmetric as computed (element (j, i) adds
    the same products in the same order as (i, j)), so V stays exactly symmetric without a
    symmetrizing pass (a transposed read of all of V, the slowest pass of a step on the CPU).
    The C and block terms live in the n_x sensor rows and columns; they are laid out as one
    (n, n) matrix that is zero elsewhere (built from the small pieces inside the same loop), so
    the whole update is one elementwise pass over V instead of a pass plus three in-place
    additions (under ``vmap`` those became scatters).
    """
    nx = C.shape[1]
    n = V.shape[0]
    on_diagonal = jnp.arange(n)[:, None] == jnp.arange(n)[None, :]
    low_rank = sum(K[a][:, None] * W[a][None, :] + W[a][:, None] * K[a][None, :] for a in range(K.shape[0]))
    corner = C[:nx] + C[:nx].T + block
    sensor = jnp.concatenate(
        [
            jnp.concatenate([corner, C[nx:].T], axis=1),
            jnp.concatenate([C[nx:], jnp.zeros((n - nx, n - nx), V.dtype)], axis=1),
        ]
    )
    return V + jnp.where(on_diagonal, w[:, None], 0.0) + low_rank + sensor


def noise_rows(problem, structured: bool, noise_in_expansion):
    """The noise columns on the rows that ``noise_hessian`` covers (for the merit)."""
    if structured:
        bf = problem.block_form()
        return lambda x, u: noise_in_expansion * bf.sensor_noise_columns(x[: bf.n_sensor], u)
    return lambda x, u: noise_in_expansion * problem.noise_columns(x, u)
