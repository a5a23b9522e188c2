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

k = -(Q_uu + mu I)^-1 Q_u and K = -(Q_uu + mu I)^-1 Q_ux (eq. 7), and the value update in
the expanded form of note 2, which stays right when Q_uu is regularized:

    V_x  = Q_x + K^T Q_uu k + K^T Q_u + Q_ux^T k
    V_xx = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K   (symmetrized)

Two expansions (``second_order``), each defining its own fixed point:

* ``True``, "second-order" (the solver's default): the exact second-order expansion of
  l + V'(f(x, u)) + 1/2 sum_i F_i(x, u)^T V'_xx F_i(x, u) with V' the quadratic value model of
  this recursion, i.e. the terms above plus V'_x . f_ww + sum_i (V'_xx F_i) . F_i,ww in Q_xx,
  Q_ux, Q_uu (w = (x, u); :func:`_second_order_terms`). These are indefinite in general; the solver
  regularizes the step (mu), it does not change the model.
* ``False``, "first-order": the dynamics and noise columns linearized, exactly eq. (4).

For DDP both have the fixed points of the cost (Q_u = 0 there is the cost's gradient); for
S-DDP the noise terms read V_xx, which the second-order terms change, so the two expansions
have different S-DDP answers.
With control limits, k and K come from a box-constrained QP (:func:`box_qp`).

S-DDP with control limits (``free_noise_hessian=True``): the noise terms (S, U, F, Z, L and
the 1/2 T of the merit) read a second value Hessian, the one of the policy whose gains are
not clamped, K_f = -(Q_uu + mu I)^-1 Q_ux, carried beside V_xx through the same recursion.
The clamped-gain V_xx jumps whenever an input enters or leaves a limit, so an S-DDP whose
noise terms read it changes its own merit from one iteration to the next and cycles (on
examples/limits_unicycle.toml, 1000 iterations without converging); the free-gain Hessian is
a continuous function of the nominal, and equals V_xx wherever no limit binds (then the two
recursions are the same arithmetic, so the result is bitwise the one without limits). Of the
two pictures of the noise, the clamped one assumes a saturated input cannot respond at all
and the free one that it responds both ways; a saturated input can still move back inside,
so the truth lies between. docs/decisions.md ("Control limits in S-DDP") has the measurements.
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
    k: jnp.ndarray          # (N, p) feedforward steps
    K: jnp.ndarray          # (N, p, n) feedback gains
    noise_hessian: jnp.ndarray  # (N, r, r) V_xx(k+1) on the rows the noise can reach
    descent: jnp.ndarray    # sum_k k^T Q_u (first-order change of the merit; < 0 is descent)
    curvature: jnp.ndarray  # sum_k 1/2 k^T Q_uu k: the model is a descent + a^2 curvature
    ok: jnp.ndarray         # True when every step's system (|Q_uu| + mu I) could be solved
    Qu: jnp.ndarray         # (N, p) Q_u, the gradient of the expansion in u (mu enters only through V_x)
    exact_pd: jnp.ndarray = True  # every exact Q_uu + mu I was positive definite (a Newton step)


def _gains(Quu, Qu, Qux, mu, box=None):
    """k = -(|Q_uu| + mu I)^-1 Q_u and K = -(|Q_uu| + mu I)^-1 Q_ux (eq. 7), whether that system
    was solvable, and whether the exact Q_uu + mu I is positive definite.

    |Q_uu| is Q_uu with its eigenvalues by their absolute values (floored at rounding level): where
    Q_uu + mu I is positive definite it changes nothing (the Newton step); where the exact
    expansion's Q_uu is indefinite far from a minimum, it turns the step into a descent step that
    still follows the curvature's size (saddle-free Newton, Dauphin et al. 2014) instead of a
    rejected iteration. Only the step changes: Q_u, which defines the answer, does not contain it.
    With ``box = (lower, upper)`` on the step du (the control limits minus the nominal input),
    k solves the box-constrained QP min 1/2 du^T H du + Q_u^T du and the rows of K of the
    inputs clamped at a limit are zero (Tassa, Mansard & Todorov 2014).
    """
    p = Quu.shape[0]
    rhs = jnp.concatenate([Qu[:, None], Qux], axis=1)
    H_exact = _sym(Quu) + mu * jnp.eye(p)
    X_exact, exact_pd = cholesky_solve(H_exact, rhs)
    # An eigendecomposition per step costs more than the whole Cholesky solve, and it is
    # needed only where the exact system is indefinite: a branch, not a select.
    H, X, ok = jax.lax.cond(exact_pd, lambda: (H_exact, X_exact, exact_pd), lambda: _saddle_free(Quu, mu, rhs))
    if box is None:
        return -X[:, 0], -X[:, 1:], ok, exact_pd
    k_free = -X[:, 0]
    inside = jnp.all((k_free > box[0]) & (k_free < box[1]))
    k, free = box_qp(H, Qu, box[0], box[1], k_free)
    Hf = jnp.where(free[:, None] & free[None, :], H, jnp.eye(p))
    Kf, _ = cholesky_solve(Hf, jnp.where(free[:, None], Qux, 0.0))
    # Where no limit binds, the unconstrained gains are the QP's solution: return them exactly.
    return jnp.where(inside, k_free, k), jnp.where(inside, -X[:, 1:], -Kf), ok, exact_pd


def _saddle_free(Quu, mu, rhs):
    """(H, X, ok) with H = |Q_uu| + mu I (eigenvalues by their absolute values, floored at rounding
    level) and X = H^-1 rhs: the step where the exact Q_uu + mu I is not positive definite."""
    w, Q = jnp.linalg.eigh(_sym(Quu))
    w = jnp.maximum(jnp.abs(w), 1e-12 * (1.0 + jnp.max(jnp.abs(w))))
    H = (Q * w) @ Q.T + mu * jnp.eye(Quu.shape[0])
    return (H, *cholesky_solve(H, rhs))


def _stacked_gains(Quu, Qu, Qux, mus):
    """:func:`_gains` without control limits for a stack of systems sharing Q_u: Quu (b, p, p),
    Qux (b, p, n), mus (b,). Returns K (b, p, n), k (b, p), ok (b,), exact_pd (b,). One Cholesky
    solve for the stack and one branch to the eigendecompositions, taken when any system is
    indefinite (each system's answer is the one :func:`_gains` gives it alone)."""
    b, p = Quu.shape[:2]
    rhs = jnp.concatenate([jnp.broadcast_to(Qu[None, :, None], (b, p, 1)), Qux], axis=2)
    H = jax.vmap(_sym)(Quu) + mus[:, None, None] * jnp.eye(p)
    X_exact, exact_pd = jax.vmap(cholesky_solve)(H, rhs)

    def saddle_free():
        _, X_sf, ok_sf = jax.vmap(_saddle_free)(Quu, mus, rhs)
        return jnp.where(exact_pd[:, None, None], X_exact, X_sf), exact_pd | ok_sf

    X, ok = jax.lax.cond(jnp.all(exact_pd), lambda: (X_exact, exact_pd), saddle_free)
    return -X[:, :, 0], -X[:, :, 1:], ok, exact_pd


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
    Hx = lambda x: jnp.sum(H * x[..., None, :], axis=-1)       # H @ x for x of shape (..., p)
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
    VF = mm(V, F)                                              # (r, m)
    VFx = jnp.sum(V[:, :, None, None] * Fx[None], axis=1)      # (r, m, n)
    VFu = jnp.sum(V[:, :, None, None] * Fu[None], axis=1)      # (r, m, p)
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
    """The derivatives of one nominal that every backward pass along it reads (mu does not enter).

    Kept by the solver after a rejected iteration (the nominal did not change), so that a retry
    with a larger mu costs one recursion, not a new differentiation."""

    dyn: tuple                 # A, B, F, Fx, Fu per step (padding steps made inert)
    cost: tuple                # lx, lu, lxx, luu, lux per step
    final: tuple               # (V_x, V_xx) of the final cost
    mean_hessian: object       # (N, rows, d, d) second derivatives of the mean step in w = (x, u); None: first order
    noise_hessian: object      # (N, r, m, d, d) those of the noise columns; None: first order
    coupling: object = None    # structured pass: (N, n_z, n_x) accumulator Jacobians G_x
    accumulator_hessian: object = None  # structured, second order: (N, n_z, n_x, n_x)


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
    if n <= SMALL_STATE:   # a few states: fusible sums, not two library calls
        H = jnp.sum(vx[:, None, None] * fww, axis=0) + jnp.sum(VF[:, :, None, None] * Fww, axis=(0, 1))
    else:
        H = jnp.tensordot(vx, fww, axes=1) + jnp.tensordot(VF, Fww, axes=2)
    return H[:n, :n], H[n:, :n], H[n:, n:]


def dense_derivatives(problem, xs, us, noise_in_expansion, second_order=False) -> Taylor:
    """The :class:`Taylor` data of the dense pass along (xs, us)."""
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
    return Taylor(dyn, cost, final, fww, Fww)


def dense_backward(problem, xs, us, mu, noise_in_expansion, second_order=False, free_noise_hessian=False,
                   taylor=None) -> BackwardResult:
    """Generic S-DDP backward pass with dense (n, n) value Hessians. O(n^3) per step.

    ``second_order=True``: the exact second-order expansion (the terms of :func:`_second_order_terms`,
    weighted by the value gradient and Hessian of this recursion); ``False``: the first-order
    linearization of eq. (4). ``free_noise_hessian``: the noise terms use the free-gain value
    Hessian (module docstring). ``taylor``: the derivatives from :func:`dense_derivatives`
    (computed here when not given).
    """
    if taylor is None:
        taylor = dense_derivatives(problem, xs, us, noise_in_expansion, second_order)
    n = xs.shape[1]
    curved = taylor.mean_hessian is not None

    # Small systems (a robot's few states): products as fusible broadcasts, which XLA merges into
    # the elementwise work around them, instead of a library call (one kernel) each; on the CPU a
    # step's time is mostly its count of kernels (BENCHMARKS.md). Large ones: library products.
    dot = small_dot if n <= SMALL_STATE else jnp.matmul
    T = lambda M: jnp.swapaxes(M, -1, -2)

    def second_order_part(V, A, B, nz, lxx, luu, lux):
        VA, VB = dot(V, A), dot(V, B)
        return lxx + dot(T(A), VA) + nz["F"], luu + dot(T(B), VB) + nz["Z"], lux + dot(T(B), VA) + nz["Lt"]

    def value_hessian(Qxx, Quu, Qux, K):
        return _sym(Qxx + dot(T(K), dot(Quu, K) + Qux) + dot(T(Qux), K))

    def step(carry, inputs):
        vx, Vxx, V_free = carry
        (A, B, F, Fx, Fu), (lx, lu, lxx, luu, lux), hess, x, u = inputs
        V_noise = Vxx if V_free is None else V_free
        nz = _noise_products(V_noise, F, Fx, Fu)
        linear = (lxx, luu, lux)     # the first-order expansion's costs, for the model recursion
        if curved:
            hxx, hux, huu = _second_order_terms(hess, vx, dot(V_noise, F), n)
            lxx, lux, luu = lxx + hxx, lux + hux, luu + huu
        Qx = lx + dot(vx, A) + nz["S"]
        Qu = lu + dot(vx, B) + nz["U"]
        Qxx, Quu, Qux = second_order_part(Vxx, A, B, nz, lxx, luu, lux)
        k, K, ok, pd = _gains(Quu, Qu, Qux, mu, _box(problem, u))
        vx_new = Qx + dot(dot(Quu, k), K) + dot(Qu, K) + dot(k, Qux)
        Vxx_new = value_hessian(Qxx, Quu, Qux, K)
        if V_free is not None:
            Qxx_f, Quu_f, Qux_f = second_order_part(V_free, A, B, nz, *linear)
            _, K_f, ok_f, _ = _gains(Quu_f, Qu, Qux_f, 0.0)
            V_free, ok = value_hessian(Qxx_f, Quu_f, Qux_f, K_f), ok & ok_f   # both must be PD
        out = (k, K, V_noise, jnp.sum(k * Qu), 0.5 * jnp.sum(k * mv(Quu, k)), ok, pd, Qu)
        return (vx_new, Vxx_new, V_free), _pack(out)

    vx, Vxx = taylor.final
    hess = (taylor.mean_hessian, taylor.noise_hessian) if curved else (jnp.zeros(problem.horizon),) * 2
    start = (vx, Vxx, Vxx if free_noise_hessian else None)
    p, r = us.shape[1], Vxx.shape[0]
    shapes = ((p,), (p, n), (r, r), (), (), (), (), (p,))
    (_, _, _), packed = jax.lax.scan(step, start, (taylor.dyn, taylor.cost, hess, xs[:-1], us), reverse=True)
    k, K, Vn, descent, curvature, ok, pd, Qu = _unpack(packed, shapes)
    return BackwardResult(k, K, Vn, jnp.sum(descent), jnp.sum(curvature), jnp.all(ok > 0), Qu, jnp.all(pd > 0))


def structured_derivatives(problem, xs, us, noise_in_expansion, second_order=False) -> Taylor:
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
        # (one per basis function); jax.hessian's reverse pass per output took 155 ms of a 214 ms
        # iteration on the paper problem (81 functions, N = 1000), this takes 3.5 ms
        Gxx = _inert(mask, jax.vmap(jax.jacfwd(jax.jacfwd(bf.accumulator_step)))(x_nom[:-1]))
    return Taylor(dyn, cost, (vN, VN), fww, Fww, _inert(mask, Gx), Gxx)


def structured_backward(problem, xs, us, mu, noise_in_expansion, second_order=False,
                        free_noise_hessian=False, taylor=None) -> BackwardResult:
    """S-DDP backward pass exploiting the accumulator block form (problem.BlockForm).

    With s = [x; z]: A = I + D with D = [[A_x - I, 0], [G_x, 0]] non-zero only in the n_x
    sensor columns, B = [[B_x], [0]], noise only on x, and a cost separable in z with a
    diagonal weight. Then A^T V A = V + C E^T + E C^T + E (D_c^T C) E^T with C = V D_c
    (n, n_x) and E the embedding of the sensor coordinates, and the value update is a
    rank-p correction, so a step costs O(n^2 (n_x + p)) with n = n_x + n_z instead of the
    O(n^3) of :func:`dense_backward`, and a handful of matrix products instead of dozens.
    The second-order terms touch only the sensor block (G depends on x alone).
    Gains equal those of :func:`dense_backward` (to rounding). Arguments as there
    (``taylor`` from :func:`structured_derivatives`).
    """
    if taylor is None:
        taylor = structured_derivatives(problem, xs, us, noise_in_expansion, second_order)
    bf = problem.block_form()
    nx = bf.n_sensor
    mask = step_mask(problem)
    wz = bf.z_stage_weight
    n = xs.shape[1]
    eye_x = jnp.eye(nx)
    w_full = jnp.concatenate([jnp.zeros(nx), wz])
    on_steps = jnp.ones(problem.horizon) if mask is None else mask.astype(w_full.dtype)
    curved = taylor.mean_hessian is not None

    def second_order_part(V, Dc, B, nz, lxx, luu, lux):
        """C = V D_c, the sensor block of Q_ss (less V and diag(w)), Q_us and Q_uu for value Hessian V."""
        C = V @ Dc                                       # (n, nx): the O(n^2 nx) product
        pad_c = jnp.pad(C, ((0, 0), (0, n - nx)))        # C E^T
        VA_x = V[:nx] + pad_c[:nx]                       # the sensor rows of V A
        block = tmm(Dc, C) + lxx + nz["F"]
        Qus = tmm(B, VA_x) + jnp.pad(lux + nz["Lt"], ((0, 0), (0, n - nx)))   # (p, n)
        Quu = luu + tmm(B, mm(V[:nx, :nx], B)) + nz["Z"]
        return C, block, Qus, Quu

    # The value Hessians the recursion carries, stacked as one (b, n, n) array: V_xx, and with
    # ``free_noise_hessian`` the model's W beside it. Both go through the same products with the
    # same D_c, B and noise terms, so each product runs once on the stack: on the CPU every
    # operation of a scan step is a kernel of its own, and a second recursion written out again
    # cost a third of the pass. The gains stay apart (W's are unregularized and unclamped).
    stacked = jax.vmap(second_order_part, in_axes=(0, None, None, None, 0, 0, 0))
    update = jax.vmap(_value_update, in_axes=(0, None, 0, 0, 0, 0))

    def step(carry, inputs):
        v, Vs = carry
        (A, B, F, Fx, Fu), (lx, lu, lxx, luu, lux), G, hess, s, u, on = inputs
        w_step = w_full * on
        V_noise = Vs[-1, :nx, :nx]   # W when carried, else V itself
        nz = _noise_products(V_noise, F, Fx, Fu)
        linear = (lxx, luu, lux)     # the first-order expansion's costs, for the model recursion
        if curved:
            fww, Fww, Gxx = hess
            hxx, hux, huu = _second_order_terms((fww, Fww), v[:nx], mm(V_noise, F), nx)
            lxx, lux, luu = lxx + hxx + jnp.tensordot(v[nx:], Gxx, axes=1), lux + hux, luu + huu
        Dc = jnp.concatenate([A - eye_x, G])            # (n, nx): the non-trivial columns of A
        Qs = v + w_step * s + jnp.pad(lx + vm(v, Dc) + nz["S"], (0, n - nx))
        Qu = lu + vm(v[:nx], B) + nz["U"]
        costs = [(lxx, luu, lux)] + ([linear] if free_noise_hessian else [])
        C, block, Qus, Quu = stacked(Vs, Dc, B, nz, *(jnp.stack(c) for c in zip(*costs)))
        box = _box(problem, u)
        if free_noise_hessian and box is None:   # W's gains: unregularized and unclamped
            ks, Ks, oks, pds = _stacked_gains(Quu, Qu, Qus, jnp.stack([mu, jnp.zeros_like(mu)]))
            k, K, ok, pd = ks[0], Ks[0], jnp.all(oks), pds[0]   # both must be solvable, or mu is raised
        else:
            k, K, ok, pd = _gains(Quu[0], Qu, Qus[0], mu, box)
            Ks = K[None]
            if free_noise_hessian:
                _, K_f, ok_f, _ = _gains(Quu[1], Qu, Qus[1], 0.0)
                Ks, ok = jnp.stack([K, K_f]), ok & ok_f
        v_new = Qs + vm(mv(Quu[0], k), K) + vm(Qu, K) + vm(k, Qus[0])
        # V_new = Q_ss + K^T Q_uu K + K^T Q_us + Q_us^T K, Q_ss = V + diag(w) + C E^T + E C^T
        # + E block E^T (E embeds the sensor coordinates). The C and block terms touch only the
        # n_x sensor rows and columns; the rest is a rank-2p update K^T W + Q_us^T K with
        # W = Q_uu K + Q_us, written as fused outer products (XLA runs it as one loop).
        half = jax.vmap(lambda Q, G, S: 0.5 * mm(Q, G) + S)(Quu, Ks, Qus)
        Vs_new = update(Vs, w_step, Ks, half, C, jax.vmap(_sym)(block))
        out = (k, K, V_noise, jnp.sum(k * Qu), 0.5 * jnp.sum(k * mv(Quu[0], k)), ok, pd, Qu)
        return (v_new, Vs_new), _pack(out)

    vN, VN = taylor.final
    hess = ((taylor.mean_hessian, taylor.noise_hessian, taylor.accumulator_hessian) if curved
            else (jnp.zeros(problem.horizon),) * 3)
    start = (vN, jnp.stack([VN] * (2 if free_noise_hessian else 1)))
    inputs = (taylor.dyn, taylor.cost, taylor.coupling, hess, xs[:-1], us, on_steps)
    p = us.shape[1]
    shapes = ((p,), (p, n), (nx, nx), (), (), (), (), (p,))
    if mask is not None:
        step = _skipping_padding(step, shapes, nx)
    (_, _), packed = jax.lax.scan(step, start, inputs, reverse=True)
    k, K, Vn, descent, curvature, ok, pd, Qu = _unpack(packed, shapes)
    return BackwardResult(k, K, Vn, jnp.sum(descent), jnp.sum(curvature), jnp.all(ok > 0), Qu, jnp.all(pd > 0))


def _skipping_padding(step, shapes, nx):
    """The scan step with its padding steps (the last input, 0) branched past: a padding step is
    inert (identity dynamics, no cost, no noise, Q_uu = I), so the full step would return v and the
    value Hessians unchanged with k = 0 and K = 0. A re-plan padded to the full horizon spends
    most of its steps there (receding.py), and a branch is a few kernels where the step is dozens."""
    def hold(carry, inputs):
        zeros = [jnp.zeros(shape) for shape in shapes]
        zeros[2], zeros[5], zeros[6] = carry[1][-1, :nx, :nx], jnp.ones(()), jnp.ones(())  # V_noise, ok, pd
        return carry, _pack(zeros)

    return lambda carry, inputs: jax.lax.cond(inputs[-1] > 0, step, hold, carry, inputs)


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
        out.append(packed[:, start:start + size].reshape((packed.shape[0],) + shape))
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
    sensor = jnp.concatenate([jnp.concatenate([corner, C[nx:].T], axis=1),
                              jnp.concatenate([C[nx:], jnp.zeros((n - nx, n - nx), V.dtype)], axis=1)])
    return V + jnp.where(on_diagonal, w[:, None], 0.0) + low_rank + sensor


def noise_rows(problem, structured: bool, noise_in_expansion):
    """The noise columns on the rows that ``noise_hessian`` covers (for the merit)."""
    if structured:
        bf = problem.block_form()
        return lambda x, u: noise_in_expansion * bf.sensor_noise_columns(x[: bf.n_sensor], u)
    return lambda x, u: noise_in_expansion * problem.noise_columns(x, u)
