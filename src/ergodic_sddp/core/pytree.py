"""Immutable dataclasses that are also JAX pytrees.

Array-valued fields are pytree leaves (traced under ``jit``); the fields named
``static`` (functions, integers that fix shapes, option strings) form the tree
structure, so two problems that differ only in numbers share one compiled solver.
"""
from __future__ import annotations

import dataclasses

import jax


def pytree_dataclass(static: tuple[str, ...] = ()):
    """Decorator: a frozen dataclass registered as a pytree.

    ``__post_init__`` validation runs only when users construct objects; JAX
    rebuilds objects from leaves without calling ``__init__`` (the leaves may be
    tracers, which cannot be validated).
    """

    def wrap(cls):
        cls = dataclasses.dataclass(frozen=True, eq=False)(cls)
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = set(static) - set(names)
        if unknown:
            raise TypeError(f"static fields {sorted(unknown)} are not fields of {cls.__name__}")
        data = [n for n in names if n not in static]

        def flatten(obj):
            return [getattr(obj, n) for n in data], tuple(getattr(obj, n) for n in static)

        def unflatten(aux, children):
            return unchecked(cls, **dict(zip(data, children)), **dict(zip(static, aux)))

        jax.tree_util.register_pytree_node(cls, flatten, unflatten)
        return cls

    return wrap


def unchecked(cls, **fields):
    """An instance of the pytree dataclass ``cls`` with ``fields`` set, without ``__post_init__``.

    For values that were validated already (JAX rebuilding an object from its leaves, a re-plan
    built from a checked problem): their leaves may be tracers, which cannot be validated."""
    obj = object.__new__(cls)
    for name, value in fields.items():
        object.__setattr__(obj, name, value)
    return obj
