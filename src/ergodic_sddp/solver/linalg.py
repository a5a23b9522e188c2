"""Tiny-matrix algebra for the bodies of ``lax.scan`` loops.

On the CPU, XLA runs each ``dot`` as a separate library call (~0.6 us each, whatever
its size), while broadcast-multiply-reduce expressions fuse into one compiled loop.
The per-step matrices of DDP are tiny (n_x = 4, p = 2), so writing their products
as broadcasts makes a backward step several times faster. Results are identical up to
rounding order.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax.scipy.linalg import cho_solve

SMALL = 6  # unrolled Cholesky up to this size; LAPACK beyond


SMALL_STATE = 12  # state sizes up to which the passes write their products as broadcasts (small_dot)


def small_dot(a, b):
    """a @ b for 1-D or 2-D a and b as a broadcast and a sum: XLA fuses it into the elementwise
    work around it, where a library product is a kernel of its own (for small sizes only)."""
    if a.ndim == 1:
        return vm(a, b) if b.ndim == 2 else jnp.sum(a * b)
    return mm(a, b) if b.ndim == 2 else mv(a, b)


def mm(a, b):
    """a @ b for 2-D arrays, as a fusible broadcast."""
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


def mv(a, x):
    """a @ x for a 2-D ``a`` and 1-D ``x``."""
    return jnp.sum(a * x[None, :], axis=1)


def vm(x, a):
    """x @ a (= a.T @ x)."""
    return jnp.sum(x[:, None] * a, axis=0)


def tmm(a, b):
    """a.T @ b."""
    return jnp.sum(a[:, :, None] * b[:, None, :], axis=0)


def cholesky_solve(M, rhs):
    """Solve M X = rhs for a symmetric positive definite (p, p) M; rhs is (p,) or (p, r).

    Returns (X, ok) where ok is False if M is not positive definite (X is then garbage
    but finite). Unrolled for p <= SMALL, LAPACK otherwise.
    """
    p = M.shape[0]
    vec = rhs.ndim == 1
    B = rhs[:, None] if vec else rhs
    if p > SMALL:
        L = jnp.linalg.cholesky(M)
        ok = jnp.all(jnp.isfinite(L))
        X = cho_solve((jnp.where(ok, L, jnp.eye(p)), True), B)
        return (X[:, 0] if vec else X), ok
    L = [[None] * p for _ in range(p)]
    ok = jnp.array(True)
    for i in range(p):
        for j in range(i + 1):
            s = M[i, j] - sum((L[i][t] * L[j][t] for t in range(j)), jnp.zeros(()))
            if i == j:
                ok = ok & (s > 0) & jnp.isfinite(s)
                L[i][i] = jnp.sqrt(jnp.where(s > 0, s, 1.0))
            else:
                L[i][j] = s / L[j][j]
    y = [None] * p
    for i in range(p):
        y[i] = (B[i] - sum((L[i][t] * y[t] for t in range(i)), jnp.zeros_like(B[0]))) / L[i][i]
    x = [None] * p
    for i in reversed(range(p)):
        x[i] = (y[i] - sum((L[t][i] * x[t] for t in range(i + 1, p)), jnp.zeros_like(B[0]))) / L[i][i]
    X = jnp.stack(x)
    return (X[:, 0] if vec else X), ok
