"""How the library's programs are compiled: ``jax.jit`` with the XLA options of :data:`OPTIONS`.

XLA's CPU backend has two code generators for fused operations. The newer one (MLIR "fusion
emitters", XLA's default) compiles the solver's programs about twice as slowly as the older one,
for the same run time and the same numbers to rounding (a solve stopped far from its solution can
end at another iterate). Compilation is most of a first solve, of a cold ``reproduce`` and of the
test suite, so the library's own programs ask for the older generator (the measurements are on
the site's benchmark history page, docs/benchmarks-history.md). It is a per-program option, not a process-wide flag: a user's own
programs in the same process compile as they would without us. GPU backends ignore it.

An option this jaxlib does not know would make every compilation fail, so :func:`options` asks
once, by compiling a one-line program with them, and uses none if that fails (older or newer
jaxlib). ``ERGODIC_SDDP_XLA_OPTIONS=default`` switches them off (XLA's defaults).
"""

from __future__ import annotations

import os
import threading

import jax

ENV = "ERGODIC_SDDP_XLA_OPTIONS"
OPTIONS = {"xla_cpu_use_fusion_emitters": False}
_decided: dict = {}
_BUILDING = threading.RLock()  # one thread builds a program's jit (and decides the options) at a time


def choice() -> str:
    """``ERGODIC_SDDP_XLA_OPTIONS`` as given: "" (unset or empty) or "default"; anything else is a
    ValueError naming the variable (the command line checks it before any work)."""
    raw = os.environ.get(ENV, "")
    if raw.strip().lower() not in ("", "default"):
        raise ValueError(f"{ENV}={raw!r}: expected 'default' (XLA's own options) or unset")
    return raw.strip().lower()


def options(extra: dict | None = None) -> dict:
    """The options our programs compile with: :data:`OPTIONS` and a program's own ``extra`` if this
    jaxlib accepts them; else :data:`OPTIONS` alone if it accepts those, else {} (and {} with
    ``ERGODIC_SDDP_XLA_OPTIONS=default``)."""
    wanted = {**OPTIONS, **(extra or {})}
    key = tuple(sorted(wanted.items()))
    if key not in _decided:
        if choice():
            _decided[key] = {}
        else:
            _decided[key] = _accepted(wanted) or (options() if extra else {})
    return _decided[key]


def _accepted(opts: dict) -> dict:
    try:
        jax.jit(lambda x: x + 1, compiler_options=opts)(0)
    except Exception:  # noqa: BLE001  (an unknown option, or a jax.jit without compiler_options)
        return {}
    return dict(opts)


class Program:
    """``jax.jit(fun, **kwargs)`` with :func:`options`, built at the first call: deciding the options
    compiles a program, which importing the library must not do. JAX takes compiler options only
    on the outermost jit, so a call inside another traced function (a tracer among the arguments,
    or JAX's refusal where all arguments are constants) goes to the plain jit, which XLA inlines
    into the caller's program. Attributes (``lower``, ``clear_cache``, ``_cache_size``, ...) are the
    top-level jitted function's."""

    def __init__(self, fun, extra_options=None, **jit_kwargs):
        self.__wrapped__ = fun
        self._extra = dict(extra_options or {})
        self.__name__ = getattr(fun, "__name__", "program")
        self.__doc__ = getattr(fun, "__doc__", None)
        self._kwargs = jit_kwargs
        self._top = self._nested = None

    def _get(self):
        if self._top is None:
            with _BUILDING:  # solve_many's worker threads may make the first call together
                self._build()
        return self._top

    def _build(self):
        if self._top is None:
            chosen = options(self._extra)
            extra = {"compiler_options": chosen} if chosen else {}
            self._top = jax.jit(self.__wrapped__, **self._kwargs, **extra)
            self._nested = jax.jit(self.__wrapped__, **self._kwargs) if extra else self._top

    def __call__(self, *args, **kwargs):
        top = self._get()
        traced = any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves((args, kwargs)))
        if traced or top is self._nested:
            return self._nested(*args, **kwargs)
        try:
            return top(*args, **kwargs)
        except ValueError as exc:  # traced with constant arguments only (jax.eval_shape of a closure)
            if "top-level" not in str(exc):
                raise
            return self._nested(*args, **kwargs)

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self._get(), name)


def jit(fun=None, *, extra_options=None, **jit_kwargs):
    """``jax.jit`` for the library's programs (same arguments; usable as ``@partial(jit, ...)``);
    ``extra_options``: XLA options of this program on top of :data:`OPTIONS`."""
    if fun is None:
        return lambda f: Program(f, extra_options, **jit_kwargs)
    return Program(fun, extra_options, **jit_kwargs)
