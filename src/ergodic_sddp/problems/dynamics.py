"""Stochastic sensor dynamics: dx = f(x, u) dt + sum_i F_i(x, u) dw_i  (eq. 1).

A :class:`StochasticSystem` holds the drift ``f(x, u) -> (n,)`` and the diffusion
``F(x, u) -> (n, m)`` whose columns are the F_i of eq. (1), written as plain
``jax.numpy`` functions. ``noise_intensity`` multiplies every F_i (it is a pytree leaf,
so systems that differ only in noise intensity share one compiled solver).

Discretization (docs/decisions.md, "Discretization"), Euler–Maruyama as in eq. (4):

    x_{k+1} = x_k + f(x_k, u_k) dt + sum_i F_i(x_k, u_k) xi_i * c,   xi ~ N(0, I_m)

with ``c = sqrt(dt)`` for ``noise_reading="brownian"`` (Brownian motions of intensity F,
consistent with eqs. (1) and (4)) and ``c = dt`` for ``noise_reading="per-step"`` (the
literal reading of §IV: a fresh omega ~ N(0, sigma^2) each step multiplying dt;
see docs/decisions.md, typo 5).
"""

from __future__ import annotations

from typing import Callable

import warnings

import jax
import jax.numpy as jnp

from ..core.checks import choice, positive_float
from ..core.pytree import pytree_dataclass
from ..core.renames import renamed_attribute, renamed_keywords

NOISE_READINGS = ("brownian", "per-step")


@pytree_dataclass(static=("drift", "diffusion", "noise_reading", "name"))
class StochasticSystem:
    """A controlled SDE, eq. (1).

    Args:
        drift: ``f(x, u) -> (n,)``.
        diffusion: ``F(x, u) -> (n, m)``; column i is F_i. ``None`` means deterministic.
        noise_intensity: scalar multiplying F (e.g. the sigma_s of §IV); >= 0. A vector of
            length m scales each column of F (a :func:`team`: one entry per agent's column).
        noise_reading: ``"brownian"`` or ``"per-step"``: how a step's noise scales with dt
            (see the module docstring and :meth:`increment_factor`).
        name: a label used in reports.

    Raises:
        TypeError: ``drift`` or ``diffusion`` is not a function, or ``noise_intensity`` not a number.
        ValueError: a negative or non-finite ``noise_intensity``, or an unknown ``noise_reading``
            (each message names the parameter).

    The older keywords ``noise_scale`` and ``noise`` (and attributes of those names) still work
    and warn (DeprecationWarning).
    """

    drift: Callable
    diffusion: Callable | None = None
    noise_intensity: float = 1.0
    noise_reading: str = "brownian"
    name: str = "system"

    noise_scale = renamed_attribute("noise_scale", "noise_intensity", "StochasticSystem")
    noise = renamed_attribute("noise", "noise_reading", "StochasticSystem")

    def __post_init__(self):
        if not callable(self.drift):
            raise TypeError("drift: expected a function f(x, u) -> (n,)")
        if self.diffusion is not None and not callable(self.diffusion):
            raise TypeError("diffusion: expected a function F(x, u) -> (n, m) or None")
        if jnp.ndim(self.noise_intensity) == 0:
            positive_float(self.noise_intensity, "noise_intensity", allow_zero=True)
        elif not bool(jnp.all(jnp.asarray(self.noise_intensity) >= 0)):  # a team: one intensity per noise column
            raise ValueError("noise_intensity: every entry must be >= 0")
        choice(self.noise_reading, "noise_reading", NOISE_READINGS)

    def diffusion_matrix(self, x, u):
        """``noise_intensity * F(x, u)``, shape (n, m); a zero (n, 1) column if deterministic."""
        if self.diffusion is None:
            return jnp.zeros((x.shape[0], 1))
        return self.noise_intensity * jnp.asarray(self.diffusion(x, u))

    def increment_factor(self, dt):
        """The factor c of the module docstring that multiplies a step's standard normal draw:
        sqrt(dt) for the Brownian reading, dt for the per-step one."""
        return jnp.sqrt(dt) if self.noise_reading == "brownian" else dt

    def noise_factor(self, dt):
        """Deprecated name of :meth:`increment_factor`."""
        warnings.warn(
            "StochasticSystem: 'noise_factor' is now called 'increment_factor'; the old name will be removed",
            DeprecationWarning,
            stacklevel=2,
        )
        return self.increment_factor(dt)


StochasticSystem.__init__ = renamed_keywords("StochasticSystem", noise_scale="noise_intensity", noise="noise_reading")(
    StochasticSystem.__init__
)


# --- the §IV sensor, eqs. (24)-(27) -------------------------------------------------
# State x = [X, Y, V, theta], input u = [u1, u2] (docs/decisions.md, "The §IV example").
_TURN_GAIN = 10.0  # eq. (26): d(theta) = 10 u1 dt + ...


def _unicycle_drift(x, u):
    _, _, v, th = x
    return jnp.stack([v * jnp.cos(th), v * jnp.sin(th), u[1], _TURN_GAIN * u[0]])


def _unicycle_diffusion(x, u):
    # F_1 = V^2 e_theta (eq. 26, with d(omega) read as d(theta), typo 3); F_2 = V^2 e_V (eq. 27).
    v2 = x[2] ** 2
    zero = jnp.zeros_like(v2)
    return jnp.stack(
        [
            jnp.stack([zero, zero]),
            jnp.stack([zero, zero]),
            jnp.stack([zero, v2]),
            jnp.stack([v2, zero]),
        ]
    )


@renamed_keywords("unicycle", noise="noise_reading")
def unicycle(sigma: float = 0.0, noise_reading: str = "brownian") -> StochasticSystem:
    """The stochastic unicycle of §IV, eqs. (24)–(27), with noise intensity ``sigma``.

    dX = V cos(theta) dt, dY = V sin(theta) dt, d(theta) = 10 u1 dt + sigma V^2 dw1,
    dV = u2 dt + sigma V^2 dw2. State [X, Y, V, theta] (metres, metres per second, radians),
    input [u1, u2].

    Args:
        sigma: the noise intensity sigma_s of §IV (>= 0; 0 is the deterministic unicycle).
        noise_reading: ``"brownian"`` or ``"per-step"``, the reading of the noise (module docstring;
            docs/decisions.md typo 5).

    Returns:
        a :class:`StochasticSystem` with n = 4 states, p = 2 inputs and m = 2 noise columns.

    Raises:
        TypeError: ``sigma`` is not a number.
        ValueError: a negative or non-finite ``sigma``, or an unknown ``noise_reading``.
    """
    return StochasticSystem(
        drift=_unicycle_drift,
        diffusion=_unicycle_diffusion,
        noise_intensity=positive_float(sigma, "sigma", allow_zero=True),
        noise_reading=choice(noise_reading, "noise_reading", NOISE_READINGS),
        name="unicycle",
    )


class _TeamDrift:
    """Stacked drift of a team; equal (same hash) for equal agents and sizes, so that a second
    ``team()`` of the same agents reuses every compiled function (the drift is a static field)."""

    def __init__(self, drifts, x_offsets, u_offsets):
        self.key = (tuple(drifts), tuple(x_offsets), tuple(u_offsets))

    def __eq__(self, other):
        return type(other) is type(self) and other.key == self.key

    def __hash__(self):
        return hash((type(self), self.key))

    def pieces(self, x, u):
        xo, uo = self.key[1], self.key[2]
        return [(x[xo[j] : xo[j + 1]], u[uo[j] : uo[j + 1]]) for j in range(len(xo) - 1)]

    def __call__(self, x, u):
        return jnp.concatenate([f(*xu) for f, xu in zip(self.key[0], self.pieces(x, u))])


class _TeamDiffusion(_TeamDrift):
    """Block-diagonal diffusion of a team, *unscaled*: the agents' noise intensities are the team's
    ``noise_intensity`` vector (one entry per noise column), a pytree leaf, so teams that differ only
    in their agents' noise intensities share one compiled solver."""

    def __init__(self, diffusions, x_offsets, u_offsets, widths):
        super().__init__(diffusions, x_offsets, u_offsets)
        self.key = self.key + (tuple(widths),)

    def __call__(self, x, u):
        diffusions, xo, _, widths = self.key
        out = jnp.zeros((xo[-1], sum(widths)))
        col = 0
        for j, (F, xu) in enumerate(zip(diffusions, self.pieces(x, u))):
            block = jnp.zeros((xo[j + 1] - xo[j], 1)) if F is None else jnp.asarray(F(*xu))
            out = out.at[xo[j] : xo[j + 1], col : col + widths[j]].set(block)
            col += widths[j]
        return out


def team(systems, state_dims, control_dims) -> StochasticSystem:
    """Several agents as one system: stacked states and inputs, block-diagonal noise.

    Use it with :class:`~ergodic_sddp.ErgodicProblem` and ``explored`` given per agent
    (indices into the stacked state), so that the time average covers all agents together.

    Args:
        systems: the agents' :class:`StochasticSystem` s, each with its own dynamics and noise
            (its own ``noise_intensity``); all must share one noise reading.
        state_dims: agent j's state size n_j, one entry per system.
        control_dims: agent j's input size p_j, one entry per system.

    Returns:
        one :class:`StochasticSystem` on the stacked state (sum n_j,) and input (sum p_j,), whose
        ``noise_intensity`` is the vector of the agents' intensities, one per noise column.

    Raises:
        ValueError: ``systems``, ``state_dims`` and ``control_dims`` differ in length or are empty,
            or the agents use different noise readings.
    """
    systems = list(systems)
    if not systems or len(systems) != len(state_dims) or len(systems) != len(control_dims):
        raise ValueError("systems: need one state_dims and one control_dims entry per system (at least one system)")
    readings = {s.noise_reading for s in systems}
    if len(readings) != 1:
        raise ValueError(f"systems: all agents must use one noise reading, got {sorted(readings)}")
    xs = [0]
    us = [0]
    for n, p in zip(state_dims, control_dims):
        xs.append(xs[-1] + int(n))
        us.append(us[-1] + int(p))
    widths = [
        jax.eval_shape(s.diffusion_matrix, jnp.zeros(xs[j + 1] - xs[j]), jnp.zeros(us[j + 1] - us[j])).shape[1]
        for j, s in enumerate(systems)
    ]
    intensities = jnp.concatenate(
        [jnp.full(w, s.noise_intensity if s.diffusion is not None else 0.0) for w, s in zip(widths, systems)]
    )
    return StochasticSystem(
        drift=_TeamDrift([s.drift for s in systems], xs, us),
        diffusion=_TeamDiffusion([s.diffusion for s in systems], xs, us, widths),
        noise_intensity=intensities,
        noise_reading=readings.pop(),
        name="team(" + ", ".join(s.name for s in systems) + ")",
    )
