"""What a solve says before it imports JAX: its first line, within a second of the start.

Importing JAX and compiling the solver take seconds to minutes; a user who sees nothing for that
long cannot tell a slow start from a hung one. So ``ergodic-sddp solve`` reads and checks the
problem file first (no JAX needed), then prints one line: that the solver will be compiled for
these shapes, the first time on this machine, and about how long that takes, or that the compiled
solver is cached. A solve that has compiled notes its shape in the compile cache
(``core.compile_cache.note_compiled``), with the seconds its start took.
"""

from __future__ import annotations

import hashlib
import json
import sys
from importlib import metadata

from ..core import compile_cache

# Seconds the notice says before this machine noted any compile (docs/getting-started.md has measured ones).
DEFAULT_COMPILE_SECONDS = 20


def shape_key(description) -> str:
    """A digest of what the compiled solver depends on in a checked problem description: the
    models and their parameters (they are traced into the program), the sizes (state, inputs,
    horizon steps, modes), the method and expansion, limits or none, noise or none; and the
    versions of JAX and this package. Numbers the solver reads as data (x0, the map, the weights)
    are left out."""
    d = description
    models = [
        (m.model, sorted(m.params.items()), m.state_dim, m.control_dim, m.explored, None if m.x0 is None else len(m.x0))
        for m in d.models
    ]
    fields = {
        "models": models,
        "x0": None if d.x0 is None else len(d.x0),
        "dims": len(d.domain.lengths),
        "K": d.domain.K,
        "steps": d.horizon.steps,
        "method": d.method,
        "expansion": d.options.expansion,
        "limits": d.limits is not None,
        "noisy": d.noise.sigma > 0,
        "reading": d.noise.reading,
        "versions": [_version("jax"), _version("jaxlib"), _version("ergodic_sddp")],
    }
    return hashlib.sha256(json.dumps(fields, sort_keys=True, default=str).encode()).hexdigest()[:32]


def _version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "?"


def bar_state(description) -> str:
    """What a solve's bar reads before its first iteration: "compiling", or "starting (compiled
    before)" where this machine has compiled its shapes."""
    return "starting (compiled before)" if compile_cache.compiled_before(shape_key(description)) else "compiling"


def first_line(description) -> str:
    """The line a solve of ``description`` prints before anything slow."""
    if compile_cache.compiled_before(shape_key(description)):
        return f"{description.method}: the solver for these shapes is compiled on this machine (cached); starting"
    seconds = compile_cache.typical_compile_seconds() or DEFAULT_COMPILE_SECONDS
    why = (
        "first time on this machine"
        if compile_cache.cache_folder() is not None
        else "the compile cache is off (ERGODIC_SDDP_CACHE=off)"
    )
    return f"compiling the solver for these shapes — {why}, about {seconds:.0f} s"


def announce(description, stream=None) -> None:
    print(first_line(description), file=stream or sys.stderr, flush=True)


def remember(description, start_seconds: float | None) -> None:
    """After a solve started: note its shape as compiled (``start_seconds``: compile and first
    iteration, None when no iteration was seen)."""
    if start_seconds is not None:
        compile_cache.note_compiled(shape_key(description), start_seconds)
