"""The ``ergodic-sddp`` console script: Ctrl-C is safe from the first instant.

This module lives outside the ``ergodic_sddp`` package on purpose: importing anything inside the
package runs ``ergodic_sddp/__init__.py``, which imports JAX, and that takes about two seconds.
A KeyboardInterrupt raised during that import either prints a traceback from inside JAX or,
when it lands in JAX's garbage-collection callback, is ignored by Python, and the command then
runs to its end. So :func:`main` installs its SIGINT handler (:class:`Interrupts`) before any
heavy import:

* while the command starts (imports, parsing the command line) a Ctrl-C prints one line and ends
  the process with exit status 130 at once: nothing has been read or written yet;
* once the command's work begins it raises KeyboardInterrupt as Python's own handler does (the
  commands turn it into their own one-line message and exit status 130), except inside a
  garbage-collection callback or a ``__del__``, where Python would ignore it: there it is
  delivered again a moment later, outside them;
* once the command has returned (it has printed its last line), a Ctrl-C during the interpreter's
  clean-up (libraries' ``atexit`` functions, such as Dask closing a cluster) ends the process at
  once with the command's exit status, instead of a traceback from inside that clean-up.

SIGTERM (``kill``, ``timeout``, a batch scheduler ending a job) is handled the same way, so that a
terminated solve also keeps its last accepted iterate and leaves no lock or temporary file behind;
such a command ends with exit status 143 (128 + SIGTERM). A SIGINT handler that is not Python's
default (SIGINT ignored, as for a background job, or one a host program set), and a SIGTERM
handler other than the default, are left alone.
"""
from __future__ import annotations

import gc
import os
import signal
import sys
import threading

INTERRUPTED = 130  # exit status of a command stopped by Ctrl-C (128 + SIGINT)
TERMINATED = 128 + signal.SIGTERM  # ... and by SIGTERM (143)
REDELIVER_SECONDS = 0.05  # how soon a Ctrl-C heard inside a finalizer is delivered again


class Interrupts:
    """The SIGINT handler of the console script: exit at once while starting, KeyboardInterrupt
    while working, exit at once (silently, with the command's status) once it has returned."""

    def __init__(self):
        self.starting, self.finished_with, self.signum = True, None, None

    def __call__(self, signum, frame):
        self.signum = signum
        if self.starting:
            name = "SIGTERM" if signum == signal.SIGTERM else "Ctrl-C"
            sys.stderr.write(f"interrupted: stopped while starting ({name}); nothing was read or written\n")
            sys.stderr.flush()
            os._exit(128 + signum)
        if self.finished_with is not None:
            sys.stderr.flush()
            os._exit(self.finished_with)
        if in_finalizer(frame):  # Python would print "Exception ignored" and go on
            timer = threading.Timer(REDELIVER_SECONDS, os.kill, (os.getpid(), signum))
            timer.daemon = True
            timer.start()
            return
        raise KeyboardInterrupt

    def started(self) -> None:
        """The command's work begins: from now on Ctrl-C raises KeyboardInterrupt."""
        self.starting = False

    def finished(self, status: int) -> None:
        """The command returned ``status``: from now on Ctrl-C ends the process with it."""
        self.finished_with = status if isinstance(status, int) else INTERRUPTED


def in_finalizer(frame) -> bool:
    """Whether ``frame`` runs inside a garbage-collection callback or a ``__del__`` method, where an
    exception is reported as ignored instead of propagating."""
    callbacks = {getattr(cb, "__code__", None) for cb in gc.callbacks}
    while frame is not None:
        if frame.f_code in callbacks or frame.f_code.co_name == "__del__":
            return True
        frame = frame.f_back
    return False


def install() -> Interrupts | None:
    """Install :class:`Interrupts` as the handler of SIGINT where it is Python's default and of
    SIGTERM where it is the system's default; None when neither is."""
    handler, installed = Interrupts(), False
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, handler)
        installed = True
    if signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
        signal.signal(signal.SIGTERM, handler)
        installed = True
    return handler if installed else None


def main(argv=None) -> int:
    """``ergodic-sddp``: the command line of :mod:`ergodic_sddp.apps.cli`, with :func:`install` first."""
    handler = install()
    from ergodic_sddp.apps import cli  # the heavy import (JAX), under the handler
    status = INTERRUPTED
    try:
        status = cli.main(argv, started=None if handler is None else handler.started)
        if status == INTERRUPTED and handler is not None and handler.signum == signal.SIGTERM:
            status = TERMINATED
        return status
    finally:
        if handler is not None:
            handler.finished(status)


if __name__ == "__main__":
    sys.exit(main())
