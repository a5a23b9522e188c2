"""``[dynamics]`` and ``[[agents]]``: a built-in model by name, or the user's own ``module:function``.

A user model is imported with the problem file's folder first on the import path (so a
``robots.py`` next to ``problem.toml`` is found wherever ``ergodic-sddp`` runs) and called
exactly once, with keyword arguments: ``sigma`` ([noise] sigma) and ``noise_reading`` ([noise]
reading; ``noise`` for a function that takes that older name instead) if the function takes them,
and every other key of ``[dynamics]`` (besides model, state_dim,
control_dim, explored), e.g. ``drag = 0.2``. A key the function does not take, a required
parameter the file does not give, or a noise setting the function could not receive is an
error naming the key; anything the function raises is reported as one line naming
``dynamics.model``. Running a problem file therefore runs the named function (``solve``
does; opening a results folder does not).
"""

from __future__ import annotations

import importlib
import inspect
import sys
from pathlib import Path

import numpy as np

from ..problems.dynamics import StochasticSystem, team
from ..problems.models import MODELS
from .problem_schema import err, library

_AXES, _SPEEDS, _ACCELS = ("$x$", "$y$", "$z$"), ("$v_x$", "$v_y$", "$v_z$"), ("$a_x$", "$a_y$", "$a_z$")
# built-in model -> (state names, input names) as functions of its parameters, for the figures
NAMES = {
    "unicycle": lambda p: (["$X$", "$Y$", "$V$", r"$\theta$"], ["$u_1$", "$u_2$"]),
    "single_integrator": lambda p: (list(_AXES[: p.get("dim", 2)]), list(_SPEEDS[: p.get("dim", 2)])),
    "double_integrator": lambda p: (
        list(_AXES[: p.get("dim", 2)] + _SPEEDS[: p.get("dim", 2)]),
        list(_ACCELS[: p.get("dim", 2)]),
    ),
    "diff_drive": lambda p: (["$X$", "$Y$", r"$\theta$"], [r"$\omega_l$", r"$\omega_r$"]),
}


def names(model, n_state: int, n_control: int) -> tuple[list, list]:
    """State and input names of a [dynamics] or [[agents]] table (a ``problem_description.Model``):
    the built-in model's own, else x_i and u_i indexed as in the file (explored = [0, 1] are x_0 and x_1)."""
    if model.model in NAMES:
        return NAMES[model.model](model.params)
    return [f"$x_{{{i}}}$" for i in range(n_state)], [f"$u_{{{i}}}$" for i in range(n_control)]


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


def _exit_or_line(exc: BaseException) -> str:
    if isinstance(exc, SystemExit):  # sys.exit() in a model would end ergodic-sddp without a word
        return f"SystemExit (it called sys.exit({exc.code!r}); a model must return a system, not exit)"
    return _first_line(exc)


def builtin(m, sigma: float, reading: str):
    """A built-in model from its description ``m`` (its parameters were checked against the model).

    Returns (system, state size, input size, default explored indices)."""
    make, _, n_state, n_control, explored = MODELS[m.model]
    system = library(m.key, lambda: make(sigma=sigma, noise_reading=reading, **m.params))
    return system, n_state(m.params), n_control(m.params), explored(m.params)


def agents_team(models, noise, base: Path = Path(".")):
    """Stack the models of [[agents]] (built-in, or ``module:function`` as in [dynamics]) into one
    team system; ``noise``: the file's ``problem_description.Noise``.

    Returns (system, state size, input size, explored indices per agent, stacked x0)."""
    systems, ns, ps, explored, x0s = [], [], [], [], []
    offset = 0
    for m in models:
        system, n, p, expl = table_system(m, noise, base)
        if m.x0.size != n:
            raise err(f"{m.key}.x0", f"expected {n} numbers (the state of {m.model}), got {m.x0.size}")
        systems.append(system)
        ns.append(n)
        ps.append(p)
        x0s.append(m.x0)
        explored.append(tuple(offset + i for i in expl))
        offset += n
    return team(systems, ns, ps), offset, sum(ps), tuple(explored), np.concatenate(x0s)


def import_function(model: str, base: Path, key: str = "dynamics"):
    """``module:function`` imported with ``base`` (the problem file's folder) first on sys.path;
    ``key``: the table it is named in, for messages."""
    module_name, _, func_name = model.partition(":")
    folder = str(Path(base).resolve())
    top = module_name.split(".")[0]
    if top in sys.stdlib_module_names or top in sys.builtin_module_names:
        # Python imports its own module of that name (often already loaded), never the user's file
        mine = [p.name for p in (Path(folder) / f"{top}.py", Path(folder) / top) if p.exists()]
        raise err(
            "dynamics.model",
            f"{top!r} is the name of a Python standard module, which is what would be "
            f"imported{' instead of your ' + mine[0] if mine else ''}; rename your module",
        )
    added = folder not in sys.path
    if added:
        sys.path.insert(0, folder)
    try:
        module = importlib.import_module(module_name)
    except (Exception, SystemExit) as exc:  # ImportError, SyntaxError, sys.exit(), whatever the module raises
        raise err(f"{key}.model", f"cannot import {module_name!r} for {model!r} ({_exit_or_line(exc)})") from None
    finally:
        if added:
            sys.path.remove(folder)
    func = getattr(module, func_name, None)
    if not callable(func):
        raise err(f"{key}.model", f"module {module_name!r} has no function {func_name!r}")
    return func


def _arguments(func, m, noise) -> dict:
    """The keyword arguments of the one call: checked against the function's signature first."""
    extras = dict(m.params)
    try:
        params = inspect.signature(func).parameters
    except (TypeError, ValueError):  # no signature to check (a C function): pass everything
        return {"sigma": noise.sigma, "noise_reading": noise.reading, **extras}
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    takes = lambda name: takes_any or (name in params and params[name].kind is not inspect.Parameter.POSITIONAL_ONLY)
    names = [n for n, p in params.items() if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
    for k in extras:
        if not takes(k):
            raise err(f"{m.key}.{k}", f"not a parameter of {m.model} (it takes: {', '.join(names) or 'none'})")
    kwargs = dict(extras)
    # the reading under its name, else under the older name "noise" that user models were written with
    reading_name = "noise" if takes("noise") and not takes("noise_reading") else "noise_reading"
    for name, file_key, value in (("sigma", "sigma", noise.sigma), (reading_name, "reading", noise.reading)):
        if takes(name):
            kwargs[name] = value
        elif file_key in noise.given:
            raise err(
                f"noise.{file_key}",
                f"{m.model} has no parameter {name!r}, so this setting would be ignored; "
                f"remove it or add the parameter",
            )
    missing = [
        n
        for n, p in params.items()
        if p.default is p.empty and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and n not in kwargs
    ]
    if missing:
        raise err(f"{m.key}.model", f"{m.model} needs {', '.join(missing)}: give them in [{m.key}]")
    return kwargs


def user_model(m, noise, base: Path):
    """The user's ``module:function`` model described by ``m``. Returns (system, state size,
    input size, explored)."""
    func = import_function(m.model, base, m.key)
    kwargs = _arguments(func, m, noise)
    try:
        system = func(**kwargs)
    except (Exception, SystemExit) as exc:  # the user's code: one line, no traceback, never a second call
        raise err(f"{m.key}.model", f"{m.model}({', '.join(kwargs)}) raised {_exit_or_line(exc)}") from None
    if not isinstance(system, StochasticSystem):
        raise err(
            f"{m.key}.model", f"{m.model} must return an ergodic_sddp.StochasticSystem, got {type(system).__name__}"
        )
    for name in ("state_dim", "control_dim", "explored"):
        if getattr(m, name) is None:
            raise err(f"{m.key}.{name}", f"missing (required for a user model {m.model})")
    return system, m.state_dim, m.control_dim, m.explored


def table_system(m, noise, base: Path):
    """[dynamics] or one [[agents]] table (a ``problem_description.Model``): a built-in model or
    a user's ``module:function``; ``noise``: the file's ``problem_description.Noise``."""
    if m.is_user_model:
        return user_model(m, noise, base)
    return builtin(m, noise.sigma, noise.reading)
