"""Immutable dataclasses that are also JAX pytrees.

Array-valued fields are pytree leaves (traced under ``jit``); the fields named
``static`` (functions, integers that fix shapes, option strings) form the tree
structure, so two problems that differ only in numbers share one compiled solver.
"""

from __future__ import annotations

import dataclasses
from typing import dataclass_transform

import jax


class NotCarried:
    """What a field that is not carried through JAX reads in an object JAX rebuilt from its leaves
    (inside a compiled program, or a result of ``tree_map``): any attribute is an error saying so."""

    def __init__(self, owner: str, name: str):
        object.__setattr__(self, "_where", (owner, name))

    def __getattr__(self, attribute):
        if attribute.startswith("__") or attribute == "_where":  # copy and pickle probe before _where is set
            raise AttributeError(attribute)
        raise AttributeError(self.message())

    def message(self) -> str:
        owner, name = self._where
        return (
            f"{name}: this {owner} was rebuilt by JAX (a compiled program's output or a tree_map) and does not "
            f"carry its {name} (its programs do not read it); use the {owner} you built, or pass {name}= to "
            "dataclasses.replace"
        )

    def __reduce__(self):
        return NotCarried, self._where

    def __repr__(self):
        return f"<{'.'.join(self._where)}: not carried through JAX>"


# dataclass_transform: type checkers read the decorated class's fields as its constructor's arguments
@dataclass_transform(frozen_default=True)
def pytree_dataclass(static: tuple[str, ...] = (), not_carried: tuple[str, ...] = ()):
    """Decorator: a frozen dataclass registered as a pytree.

    ``__post_init__`` validation runs only when users construct objects; JAX
    rebuilds objects from leaves without calling ``__init__`` (the leaves may be
    tracers, which cannot be validated). Fields in ``not_carried`` are neither leaves nor
    structure: values that no compiled program reads, of any kind (a user's own object), which
    must not make two otherwise equal objects compile twice; a rebuilt object holds a
    :class:`NotCarried` there.
    """

    def wrap(cls):
        cls = dataclasses.dataclass(frozen=True, eq=False)(cls)
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = (set(static) | set(not_carried)) - set(names)
        if unknown:
            raise TypeError(f"static fields {sorted(unknown)} are not fields of {cls.__name__}")
        data = [n for n in names if n not in static and n not in not_carried]
        absent = {n: NotCarried(cls.__name__, n) for n in not_carried}

        def flatten(obj):
            return [getattr(obj, n) for n in data], tuple(getattr(obj, n) for n in static)

        def unflatten(aux, children):
            return unchecked(cls, **dict(zip(data, children)), **dict(zip(static, aux)), **absent)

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
