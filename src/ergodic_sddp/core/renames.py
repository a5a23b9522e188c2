"""Public names that were renamed: the old spelling keeps working, with a DeprecationWarning.

:func:`renamed_keywords` lets a function (or a class's ``__init__``) accept the old keyword
and pass it on under the new one; :func:`renamed_attribute` is a read-only property under the
old name. Both say which name to use instead, so a user's code tells them what to change.

The old names go in version :data:`REMOVED_IN` (tests/test_deprecated_names.py fails once the
package's version reaches it while this module is still imported).
"""

from __future__ import annotations

import functools
import warnings

REMOVED_IN = "0.2.0"  # the first release after the renames; the old spellings end there


def _warn(old: str, new: str, where: str) -> None:
    warnings.warn(
        f"{where}: {old!r} is now called {new!r}; the old name will be removed in {REMOVED_IN}",
        DeprecationWarning,
        stacklevel=3,
    )


def renamed_keywords(where: str, **renames: str):
    """Decorator: a call with an old keyword (``old="new"`` in ``renames``) is made with the new one."""

    def wrap(func):
        @functools.wraps(func)
        def call(*args, **kwargs):
            for old, new in renames.items():
                if old in kwargs:
                    if new in kwargs:
                        raise TypeError(f"{where}: give {new!r} (or the older {old!r}), not both")
                    _warn(old, new, where)
                    kwargs[new] = kwargs.pop(old)
            return func(*args, **kwargs)

        return call

    return wrap


def renamed_attribute(old: str, new: str, where: str) -> property:
    """A property ``old`` that reads attribute ``new``."""

    def read(self):
        _warn(old, new, where)
        return getattr(self, new)

    read.__doc__ = f"Deprecated name of :attr:`{new}`."
    return property(read)
