"""The built-in models' names, parameters and sizes, apart from the models themselves.

A problem file is checked against this table (``io.problem_description``) without importing JAX,
which the models need; :data:`~ergodic_sddp.problems.models.MODELS` pairs each entry with its
constructor.
"""

from __future__ import annotations

# name -> (parameters it takes besides sigma/noise, state size(params), inputs(params), explored(params))
MODEL_SHAPES = {
    "unicycle": ((), lambda p: 4, lambda p: 2, lambda p: (0, 1)),
    "single_integrator": (
        ("dim", "kind"),
        lambda p: p.get("dim", 2),
        lambda p: p.get("dim", 2),
        lambda p: tuple(range(p.get("dim", 2))),
    ),
    "double_integrator": (
        ("dim", "kind"),
        lambda p: 2 * p.get("dim", 2),
        lambda p: p.get("dim", 2),
        lambda p: tuple(range(p.get("dim", 2))),
    ),
    "diff_drive": (("radius", "axle"), lambda p: 3, lambda p: 2, lambda p: (0, 1)),
}
