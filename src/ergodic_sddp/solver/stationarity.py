"""Certify an answer: how far a control sequence is from a fixed point of S-DDP or DDP.

The solver stops on the unregularized gradient sqrt(sum_k |Q_u|^2) of the expansion it was
told to use. :func:`stationarity` computes that number for any control sequence (a loaded
solution, another solver's answer, a hand-made guess), for either method and either
expansion, without trusting anything stored beside the controls: the states are rolled out
again and the backward pass runs at mu = 0 (or, where Q_uu is not positive definite there,
at the smallest mu that makes it so, which it reports; Q_u does not depend on mu at a
stationary point, since mu enters it only through V_x by terms that vanish with Q_u).
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..core.checks import choice, require_float64
from . import loop
from .direction import exact_direction, noise_rows
from .driver import check_controls, limited, structured_choice
from .options import EXPANSIONS, METHODS
from ..core.programs import jit

__all__ = ["Stationarity", "stationarity"]


class Stationarity(NamedTuple):
    """How far a control sequence is from a fixed point of the named method and expansion."""

    gradient: float        # sqrt(sum_k |Q_u|^2), unregularized
    relative: float        # gradient / (1 + |merit|): the number the solver compares with gradient_tolerance
    Qu: np.ndarray         # (N, p) per-step Q_u (zero where an input at a limit is pushed outward)
    merit: float           # the merit at the nominal: cost + 1/2 sum_k T_k (DDP: the cost)
    regularization: float  # the mu the backward pass needed to be positive definite (0: none)


def stationarity(problem, solution, method: str = "sddp", expansion: str = "second-order",
                 backward: str = "auto", mu_max: float = 1e10) -> Stationarity:
    """The unregularized gradient of the ``expansion`` of ``method`` at ``solution``.

    ``solution``: a :class:`~ergodic_sddp.Solution` (a loaded one too), anything with ``.u``,
    or an (N, p) array of controls. A solution counts as stationary for a solve when
    ``relative`` is at most that solve's ``gradient_tolerance``.
    """
    choice(method, "method", METHODS)
    choice(expansion, "expansion", EXPANSIONS)
    require_float64("stationarity")
    u = jnp.asarray(check_controls(problem, np.asarray(getattr(solution, "u", solution))))
    structured = structured_choice(problem, backward)
    gain = 1.0 if method == "sddp" else 0.0
    free = method == "sddp"
    d, mu, merit = _certify(problem, u, gain, float(mu_max), structured=structured,
                            second=expansion == "second-order", free=free)
    g, merit = float(d.gradient_norm), float(merit)
    return Stationarity(gradient=g, relative=g / (1.0 + abs(merit)), Qu=np.asarray(d.Qu), merit=merit,
                        regularization=float(mu))


@partial(jit, static_argnames=("structured", "second", "free"))
def _certify(problem, us, gain, mu_max, *, structured, second, free):
    xs, _ = loop.open_loop_impl(problem, us)
    d, mu = exact_direction(problem, xs, us, gain, structured, second, free, 1e-6, mu_max)
    cost, T = loop.nominal_terms(problem, xs, us, d.noise_hessian, noise_rows(problem, structured, gain))
    return d, mu, cost + T
