"""``[dynamics]`` and ``[[agents]]``: a built-in model by name, or the user's own ``module:function``.

A user model is imported with the problem file's folder first on the import path (so a
``robots.py`` next to ``problem.toml`` is found wherever ``ergodic-sddp`` runs) and called
exactly once, with keyword arguments: ``sigma`` ([noise] sigma) and ``noise`` ([noise] reading)
if the function takes them, and every other key of ``[dynamics]`` (besides model, state_dim,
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
from .problem_schema import USER_MODEL_KEYS, err, integers, library, numbers

BUILTIN_PARAMETERS = ("dim", "kind", "radius", "axle")


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


def builtin(d: dict, key: str, sigma: float, reading: str):
    """A built-in model from its table ``d`` (``key``: where the table is, for messages).

    Returns (system, state size, input size, default explored indices)."""
    model = d["model"]
    make, accepted, n_state, n_control, explored = MODELS[model]
    params = {k: d[k] for k in BUILTIN_PARAMETERS if k in d}
    for k in params:
        if k not in accepted:
            raise err(f"{key}.{k}", f"not a parameter of model \"{model}\" (it takes: {', '.join(accepted) or 'none'})")
    system = library(key, lambda: make(sigma=sigma, noise=reading, **params))
    return system, n_state(params), n_control(params), explored(params)


def agents_team(agents: list, sigma: float, reading: str):
    """Stack the built-in models of [[agents]] into one team system.

    Returns (system, state size, input size, explored indices per agent, stacked x0)."""
    systems, ns, ps, explored, x0s = [], [], [], [], []
    offset = 0
    for j, agent in enumerate(agents):
        if agent["model"] not in MODELS:
            raise err(f"agents[{j}].model", f"must be one of {', '.join(MODELS)}, got {agent['model']!r}")
        system, n, p, expl = builtin(agent, f"agents[{j}]", sigma, reading)
        x0 = numbers(f"agents[{j}].x0", agent["x0"], 1)
        if x0.size != n:
            raise err(f"agents[{j}].x0", f"expected {n} numbers (the state of {agent['model']}), got {x0.size}")
        systems.append(system)
        ns.append(n)
        ps.append(p)
        x0s.append(x0)
        explored.append(tuple(offset + i for i in expl))
        offset += n
    return team(systems, ns, ps), offset, sum(ps), tuple(explored), np.concatenate(x0s)


def import_function(model: str, base: Path):
    """``module:function`` imported with ``base`` (the problem file's folder) first on sys.path."""
    module_name, _, func_name = model.partition(":")
    folder = str(Path(base).resolve())
    added = folder not in sys.path
    if added:
        sys.path.insert(0, folder)
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # ImportError, SyntaxError, or whatever the module raises at import
        raise err("dynamics.model", f"cannot import {module_name!r} for {model!r} ({_first_line(exc)})") from None
    finally:
        if added:
            sys.path.remove(folder)
    func = getattr(module, func_name, None)
    if not callable(func):
        raise err("dynamics.model", f"module {module_name!r} has no function {func_name!r}")
    return func


def _arguments(func, model: str, d: dict, sigma: float, reading: str, noise_table: dict) -> dict:
    """The keyword arguments of the one call: checked against the function's signature first."""
    extras = {k: v for k, v in d.items() if k not in USER_MODEL_KEYS}
    try:
        params = inspect.signature(func).parameters
    except (TypeError, ValueError):  # no signature to check (a C function): pass everything
        return {"sigma": sigma, "noise": reading, **extras}
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    takes = lambda name: takes_any or (name in params and params[name].kind is not inspect.Parameter.POSITIONAL_ONLY)
    names = [n for n, p in params.items() if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
    for k in extras:
        if not takes(k):
            raise err(f"dynamics.{k}", f"not a parameter of {model} (it takes: {', '.join(names) or 'none'})")
    kwargs = dict(extras)
    for name, file_key in (("sigma", "sigma"), ("noise", "reading")):
        if takes(name):
            kwargs[name] = sigma if name == "sigma" else reading
        elif file_key in noise_table:
            raise err(f"noise.{file_key}", f"{model} has no parameter {name!r}, so this setting would be ignored; "
                                           f"remove it or add the parameter")
    missing = [n for n, p in params.items() if p.default is p.empty and p.kind in (p.POSITIONAL_OR_KEYWORD,
                                                                                    p.KEYWORD_ONLY)
               and n not in kwargs]
    if missing:
        raise err("dynamics.model", f"{model} needs {', '.join(missing)}: give them in [dynamics]")
    return kwargs


def user_model(d: dict, sigma: float, reading: str, noise_table: dict, base: Path):
    """The user's ``module:function`` model. Returns (system, state size, input size, explored)."""
    model = d["model"]
    func = import_function(model, base)
    kwargs = _arguments(func, model, d, sigma, reading, noise_table)
    try:
        system = func(**kwargs)
    except Exception as exc:  # the user's code: one line, no traceback, and never a second call
        raise err("dynamics.model", f"{model}({', '.join(kwargs)}) raised {_first_line(exc)}") from None
    if not isinstance(system, StochasticSystem):
        raise err("dynamics.model", f"{model} must return an ergodic_sddp.StochasticSystem, got {type(system).__name__}")
    for key in ("state_dim", "control_dim", "explored"):
        if key not in d:
            raise err(f"dynamics.{key}", f"missing (required for a user model {model})")
    return system, d["state_dim"], d["control_dim"], integers("dynamics.explored", d["explored"])


def system_from_table(d: dict, sigma: float, reading: str, noise_table: dict, base: Path):
    """[dynamics]: a built-in model or a user's ``module:function``."""
    model = d["model"]
    if model in MODELS:
        return builtin(d, "dynamics", sigma, reading)
    if ":" not in model:
        raise err("dynamics.model", f"must be one of {', '.join(MODELS)} or \"module:function\", got {model!r}")
    return user_model(d, sigma, reading, noise_table, base)
