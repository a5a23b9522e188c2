"""Built-in sensor models (besides the paper's :func:`~ergodic_sddp.unicycle`).

Each returns a :class:`StochasticSystem`; ``MODELS`` maps the names used in problem files
to (constructor, default explored indices as a function of the parameters, state names).
"""

from __future__ import annotations

from functools import partial

import jax.numpy as jnp

from ..core.checks import choice, positive_float, positive_int
from ..core.renames import renamed_keywords
from .dynamics import NOISE_READINGS, StochasticSystem, unicycle
from .model_shapes import MODEL_SHAPES


def _check_dim(dim):
    dim = positive_int(dim, "dim", minimum=2)
    if dim > 3:
        raise ValueError(f"dim: must be 2 or 3, got {dim}")
    return dim


def _single_drift(x, u):
    return u


def _single_additive(x, u):
    return jnp.eye(x.shape[0])


def _single_control(x, u):
    # control-dependent: noise on each axis proportional to the commanded speed on it
    return jnp.diag(u)


@renamed_keywords("single_integrator", noise="noise_reading")
def single_integrator(dim: int = 2, sigma: float = 0.0, kind: str = "additive", noise_reading: str = "brownian"):
    """dp = u dt + sigma F dw in ``dim`` = 2 or 3 dimensions; state p, input u (both of size dim).

    kind ``"additive"``: F = I; ``"control"``: F = diag(u) (noise grows with the commanded speed).
    """
    _check_dim(dim)
    kinds = {"additive": _single_additive, "control": _single_control}
    choice(kind, "kind", tuple(kinds))
    return StochasticSystem(
        drift=_single_drift,
        diffusion=kinds[kind],
        noise_intensity=positive_float(sigma, "sigma", True),
        noise_reading=choice(noise_reading, "noise_reading", NOISE_READINGS),
        name=f"single_integrator_{dim}d",
    )


def _double_drift(x, u):
    d = u.shape[0]
    return jnp.concatenate([x[d:], u])


def _double_additive(x, u):
    d = u.shape[0]
    return jnp.concatenate([jnp.zeros((d, d)), jnp.eye(d)])


def _double_state(x, u):
    # state-dependent, like the paper's V^2: velocity noise proportional to the squared speed
    d = u.shape[0]
    speed2 = jnp.sum(x[d:] ** 2)
    return jnp.concatenate([jnp.zeros((d, d)), speed2 * jnp.eye(d)])


@renamed_keywords("double_integrator", noise="noise_reading")
def double_integrator(dim: int = 2, sigma: float = 0.0, kind: str = "additive", noise_reading: str = "brownian"):
    """dp = v dt, dv = u dt + sigma F dw; state [p, v] (2 dim), input u (dim).

    kind ``"additive"``: unit noise on the velocity; ``"state"``: velocity noise times |v|^2.
    """
    _check_dim(dim)
    kinds = {"additive": _double_additive, "state": _double_state}
    choice(kind, "kind", tuple(kinds))
    return StochasticSystem(
        drift=_double_drift,
        diffusion=kinds[kind],
        noise_intensity=positive_float(sigma, "sigma", True),
        noise_reading=choice(noise_reading, "noise_reading", NOISE_READINGS),
        name=f"double_integrator_{dim}d",
    )


def _diff_drive_drift(x, u, radius, axle):
    v = radius * (u[0] + u[1]) / 2
    w = radius * (u[1] - u[0]) / axle
    return jnp.stack([v * jnp.cos(x[2]), v * jnp.sin(x[2]), w])


def _diff_drive_slip(x, u, radius, axle):
    # wheel slip: each wheel's noise proportional to its speed, mapped like the drift
    c, s = jnp.cos(x[2]), jnp.sin(x[2])
    col = lambda sign, w: jnp.stack([radius / 2 * c * w, radius / 2 * s * w, sign * radius / axle * w])
    return jnp.stack([col(-1.0, u[0]), col(1.0, u[1])], axis=1)


_DIFF_DRIVE_CACHE: dict = {}


@renamed_keywords("diff_drive", noise="noise_reading")
def diff_drive(radius: float = 0.1, axle: float = 0.5, sigma: float = 0.0, noise_reading: str = "brownian"):
    """A differential-drive robot: state [X, Y, theta], input the wheel speeds [w_left, w_right].

    X' = r (w_l + w_r)/2 cos(theta), Y' = r (w_l + w_r)/2 sin(theta), theta' = r (w_r - w_l)/b;
    noise: wheel slip proportional to each wheel's speed (intensity sigma).
    """
    radius, axle = positive_float(radius, "radius"), positive_float(axle, "axle")
    key = (radius, axle)  # one function object per geometry, so solves of one robot share a compile
    if key not in _DIFF_DRIVE_CACHE:
        _DIFF_DRIVE_CACHE[key] = (
            partial(_diff_drive_drift, radius=radius, axle=axle),
            partial(_diff_drive_slip, radius=radius, axle=axle),
        )
    drift, slip = _DIFF_DRIVE_CACHE[key]
    return StochasticSystem(
        drift=drift,
        diffusion=slip,
        noise_intensity=positive_float(sigma, "sigma", True),
        noise_reading=choice(noise_reading, "noise_reading", NOISE_READINGS),
        name="diff_drive",
    )


def _unicycle_model(sigma=0.0, noise_reading="brownian"):
    return unicycle(sigma, noise_reading=noise_reading)


# name -> (constructor, parameters it takes besides sigma/noise, state size(params), controls(params), explored(params))
MODEL_MAKERS = {
    "unicycle": _unicycle_model,
    "single_integrator": single_integrator,
    "double_integrator": double_integrator,
    "diff_drive": diff_drive,
}
MODELS = {name: (MODEL_MAKERS[name], *shape) for name, shape in MODEL_SHAPES.items()}
