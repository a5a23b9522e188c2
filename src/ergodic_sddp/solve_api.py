"""Internal: the arguments :func:`solver._iteration` takes for a problem (for benchmarks)."""
from __future__ import annotations

import jax.numpy as jnp

from .solver import _check_controls, _open_loop, _structured_choice


def iteration_args(problem, u_init, method="sddp", mu=0.0, second_order=True):
    u = _check_controls(problem, u_init)
    xs, _ = _open_loop(problem, jnp.asarray(u))
    noise_gain = 1.0 if method == "sddp" else 0.0
    return {"positional": (problem, xs, jnp.asarray(u), mu, noise_gain, 1e-4, 0.5),
            "static": {"structured": _structured_choice(problem, "auto"), "second_order": second_order,
                       "max_backtracks": 30}}
