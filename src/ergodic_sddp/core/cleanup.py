"""What a command must never leave behind, registered while it exists: locks, staging folders and
temporary files.

Each of them is removed by the code that made it (a ``finally`` block, a context manager's exit).
A process that is ended before those run cannot: the console script ends a command that has not
stopped within a second or two of Ctrl-C or SIGTERM (its main thread is inside compiled code, which
Python cannot interrupt: ``ergodic_sddp_entry``), from another thread. That thread calls
:func:`remove_all`, which removes what is registered here now, newest first, and never raises.
Nothing here removes a finished file: only what would otherwise be left half made or held.

The same thread also reads :func:`stopping_seconds`: how long a command that heard the signal
may take to stop by itself (write the iterate it keeps, close what it opened) before it is ended
that way. :data:`STOPPING_SECONDS` by default; longer while something is open that ending the
process at once would leave running (:func:`allow_stopping`: a local Dask cluster, whose worker
processes the client closes).
"""

from __future__ import annotations

import contextlib
import itertools
import os
import shutil
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

_lock = threading.Lock()
_pending: dict[int, Callable[[], None]] = {}
_numbers = itertools.count()
_allowances: dict[int, float] = {}
STOPPING_SECONDS = 2.0  # seconds from Ctrl-C or SIGTERM to the end of a command that heard it
watched = False  # whether the console script's watchdog ends this process (ergodic_sddp_entry sets it)


def register(remove: Callable[[], None]) -> int:
    """Register ``remove`` (it removes one lock, staging folder or temporary file); a number for :func:`forget`."""
    with _lock:
        number = next(_numbers)
        _pending[number] = remove
    return number


def forget(number: int) -> None:
    """The thing ``number`` stands for is gone (removed, or renamed into place): forget it."""
    with _lock:
        _pending.pop(number, None)


def remove_path(path: Path) -> None:
    """Remove the file or folder ``path`` (a link itself, never what it points to)."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(OSError):
            os.unlink(path)


@contextlib.contextmanager
def removed_on_abort(path) -> Iterator[Path]:
    """Inside the block, ``path`` (a temporary file or a staging folder) is removed by :func:`remove_all`."""
    path = Path(path)
    number = register(lambda: remove_path(path))
    try:
        yield path
    finally:
        forget(number)


def pending() -> int:
    """How many things are registered now."""
    with _lock:
        return len(_pending)


def remove_all() -> int:
    """Remove everything registered, newest first; how many there were. Never raises (the process
    is ending)."""
    with _lock:
        removers = [_pending.pop(n) for n in sorted(_pending, reverse=True)]
    for remove in removers:
        with contextlib.suppress(Exception):
            remove()
    return len(removers)


def allow_stopping(seconds: float) -> int:
    """Until :func:`end_allowance` of the number returned, a command that heard Ctrl-C may take
    ``seconds`` from the signal to stop by itself (the solver finishing an iteration whose length
    it measured and announced: ``solver.chunks.finish``)."""
    with _lock:
        number = next(_numbers)
        _allowances[number] = float(seconds)
    return number


def end_allowance(number: int) -> None:
    with _lock:
        _allowances.pop(number, None)


def stopping_seconds() -> float:
    """How long a command that heard Ctrl-C or SIGTERM may take to stop by itself, from the signal."""
    with _lock:
        return max([STOPPING_SECONDS, *_allowances.values()])
