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
  once with the command's exit status, instead of a traceback from inside that clean-up; after a
  command that succeeded it first prints one line saying where its results are (the command's
  ``finished`` text, :func:`ergodic_sddp.apps.cli.finished_text`: nothing it wrote is undone). The
  last ``atexit`` function ends the process (:func:`end_now`): Python would go on tearing its
  modules down (half a second after a search) with the signals back at the system's defaults, and
  a Ctrl-C then killed the process without a word.

SIGTERM (``kill``, ``timeout``, a batch scheduler ending a job) is handled the same way, so that a
terminated solve also keeps its last accepted iterate and leaves no lock or temporary file behind;
such a command ends with exit status 143 (128 + SIGTERM). A SIGINT handler that is not Python's
default (SIGINT ignored, as for a background job, or one a host program set), and a SIGTERM
handler other than the default, are left alone.

Python runs a signal handler only between two steps of Python code: a main thread inside compiled
code (XLA compiling or running a program, a long allocation, a C library's loop) hears nothing
until that call returns, which can be minutes. So a :class:`Watchdog` thread is woken by every
signal (``signal.set_wakeup_fd``): when the command has not heard it within
:data:`UNHEARD_SECONDS`, or a second Ctrl-C comes, or a command that heard it is still stopping
after :data:`STOPPING_SECONDS` (longer while a local Dask cluster closes its workers, or while
the solver finishes an iteration whose length it announced: ``ergodic_sddp.core.cleanup``), it
removes the locks, staging folders and temporary files the command holds, prints one line and
ends the process with the same exit status. Files the command had finished are kept; what it
was writing is not.

A second signal within :data:`DUPLICATE_SECONDS` of the first is taken for the same one delivered
twice (GNU ``timeout -s INT`` signals the command and then its process group): it neither raises
again nor counts as a second Ctrl-C.

The handlers are installed by the first lines of :func:`main`, with the C module ``_signal``
(and ``time``, also built into the interpreter) alone: ``signal`` and ``threading`` import about 30 ms of Python modules, and a Ctrl-C during
those imports would print a traceback. Only the interpreter's own start before that (``site``,
other packages' ``.pth`` files, finding this module: tens of milliseconds) is Python's.
"""

from __future__ import annotations

import _signal  # the C module: the handlers go in before any Python module is imported
import os
import sys
import time  # a built-in module too (no Python file to import)

INTERRUPTED = 130  # exit status of a command stopped by Ctrl-C (128 + SIGINT)
TERMINATED = 128 + _signal.SIGTERM  # ... and by SIGTERM (143)
REDELIVER_SECONDS = 0.05  # how soon a Ctrl-C heard inside a finalizer is delivered again
UNHEARD_SECONDS = 1.5  # a signal the command has not heard by then: it is inside compiled code
# One signal delivered twice: GNU ``timeout -s INT`` signals the command and then its whole process
# group, so the command gets two SIGINTs microseconds apart. A second signal this soon after the first
# is that one again, not a second Ctrl-C (a person's two presses are further apart).
DUPLICATE_SECONDS = 0.2
STOPPING_SECONDS = 2.0  # a command that heard it and is still stopping (core.cleanup may allow more)


class Interrupts:
    """The SIGINT handler of the console script: exit at once while starting, KeyboardInterrupt
    while working, exit at once (silently, with the command's status) once it has returned."""

    def __init__(self):
        self.starting, self.finished_with, self.signum = True, None, None
        self.finished_text: str | None = None  # what a signal after the command returned prints
        self.heard = 0  # KeyboardInterrupts this handler raised (the command heard them)
        self.redelivered = 0  # signals it sent itself again (a Watchdog counts them as no new one)
        self.last: tuple | None = None  # (signal number, time.monotonic()) of the last one raised

    def __call__(self, signum, frame):
        self.signum = signum
        if self.starting:
            name = "SIGTERM" if signum == _signal.SIGTERM else "Ctrl-C"
            sys.stderr.write(f"interrupted: stopped while starting ({name}); nothing was read or written\n")
            sys.stderr.flush()
            os._exit(128 + signum)
        if self.finished_with is not None:
            self.say_finished()
            os._exit(self.finished_with)
        if in_finalizer(frame):  # Python would print "Exception ignored" and go on
            import threading

            self.redelivered += 1
            timer = threading.Timer(REDELIVER_SECONDS, os.kill, (os.getpid(), signum))
            timer.daemon = True
            timer.start()
            return
        now = time.monotonic()
        if self.last is not None and self.last[0] == signum and now - self.last[1] < DUPLICATE_SECONDS:
            return  # the same signal delivered twice: the command is already stopping
        self.last = (signum, now)
        self.heard += 1
        raise KeyboardInterrupt

    def started(self) -> None:
        """The command's work begins: from now on Ctrl-C raises KeyboardInterrupt."""
        self.starting = False

    def finished(self, status: int) -> None:
        """The command returned ``status``: from now on Ctrl-C ends the process with it."""
        self.finished_with = status if isinstance(status, int) else INTERRUPTED

    def ending(self, text: str | None) -> None:
        """The command is returning; ``text`` (one line, or None: its own last line says it all) is
        what a signal from then on prints before the process ends."""
        self.finished_text = text

    def say_finished(self) -> None:
        """Print the command's finished text (if any), after what it printed itself."""
        flush_output()
        if self.finished_text:
            try:
                os.write(2, f"{self.finished_text}\n".encode())
            except OSError:
                pass

    def status(self, signum: int) -> int:
        """The exit status of a process ended after ``signum``."""
        return self.finished_with if self.finished_with is not None else 128 + signum


def in_finalizer(frame) -> bool:
    """Whether ``frame`` runs inside a garbage-collection callback or a ``__del__`` method, where an
    exception is reported as ignored instead of propagating."""
    import gc

    callbacks = {getattr(cb, "__code__", None) for cb in gc.callbacks}
    while frame is not None:
        if frame.f_code in callbacks or frame.f_code.co_name == "__del__":
            return True
        frame = frame.f_back
    return False


class Watchdog:
    """Ends a command that does not stop in time after SIGINT or SIGTERM (module docstring).

    Python's C-level signal handler writes each signal's number to the socket given to
    ``signal.set_wakeup_fd``, from whichever thread the signal interrupted, even while the main
    thread is inside compiled code; this thread reads it."""

    def __init__(self, handler: Interrupts):
        import socket
        import threading

        self.handler = handler
        self._read, self._write = socket.socketpair()
        self._write.setblocking(False)
        _signal.set_wakeup_fd(self._write.fileno(), warn_on_full_buffer=False)
        threading.Thread(target=self._watch, name="ergodic-sddp signals", daemon=True).start()

    def _signals(self, timeout: float | None) -> list[int]:
        """The numbers of the SIGINTs and SIGTERMs that came within ``timeout`` seconds (None: wait)."""
        self._read.settimeout(timeout)
        try:
            data = self._read.recv(64)
        except TimeoutError:
            return []
        return [n for n in data if n in (_signal.SIGINT, _signal.SIGTERM)]

    def _watch(self) -> None:
        while not (came := self._signals(None)):
            pass
        # the signals within DUPLICATE_SECONDS of the first are that one delivered again
        signum, since, count = came[0], time.monotonic(), 1
        while True:
            if count - self.handler.redelivered > 1:
                self.end(signum, "a second signal")
            # heard: the command is stopping (its handler ran); unheard: it is inside compiled code
            heard = self.handler.heard > 0
            limit = stopping_seconds() if heard else UNHEARD_SECONDS
            wait = limit - (time.monotonic() - since)
            if wait <= 0:
                self.end(
                    signum,
                    f"still stopping after {limit:g} s"
                    if heard
                    else f"not heard within {limit:g} s: inside compiled code",
                )
            more = self._signals(min(wait, 0.1))
            if time.monotonic() - since >= DUPLICATE_SECONDS:
                count += len(more)

    def end(self, signum: int, why: str) -> None:
        """Remove what the command holds, say so in one line (unless it has returned), exit."""
        cleanup = sys.modules.get("ergodic_sddp.core.cleanup")
        removed = cleanup.remove_all() if cleanup is not None else 0
        if self.handler.finished_with is not None:
            self.handler.say_finished()
        else:
            name = "SIGTERM" if signum == _signal.SIGTERM else "Ctrl-C"
            held = (
                f"the {removed} lock, staging and temporary files it held were removed"
                if removed
                else "it held no lock, staging or temporary file"
            )
            os.write(2, f"interrupted: ended ({name}, {why}); {held}, files it had finished are kept\n".encode())
        os._exit(self.handler.status(signum))


def stopping_seconds() -> float:
    """How long a command that heard the signal may take to stop (``core.cleanup``, once imported)."""
    cleanup = sys.modules.get("ergodic_sddp.core.cleanup")
    return STOPPING_SECONDS if cleanup is None else cleanup.stopping_seconds()


def install() -> Interrupts | None:
    """Install :class:`Interrupts` as the handler of SIGINT where it is Python's default and of
    SIGTERM where it is the system's default; None when neither is. Imports nothing."""
    handler, installed = Interrupts(), False
    if _signal.getsignal(_signal.SIGINT) is _signal.default_int_handler:
        _signal.signal(_signal.SIGINT, handler)
        installed = True
    if _signal.getsignal(_signal.SIGTERM) == _signal.SIG_DFL:
        _signal.signal(_signal.SIGTERM, handler)
        installed = True
    return handler if installed else None


def watch(handler: Interrupts) -> Watchdog | None:
    """Start the :class:`Watchdog` of ``handler``; None where it cannot run (not the main thread)."""
    try:
        return Watchdog(handler)
    except (ValueError, OSError):
        return None


def end_now(handler: Interrupts) -> None:
    """The last ``atexit`` function (registered first): once every other one has run, end the process
    with the command's status. What Python does after it (collect garbage, tear the modules down) it
    does with SIGINT and SIGTERM back at the system's defaults, where a signal kills the process
    without a word; nothing of it matters to a command that has returned (its files are closed and
    written, :meth:`Interrupts.say_finished` flushes what it printed)."""
    if handler.finished_with is None:  # main did not return: Python ends the process as it would
        return
    flush_output()
    os._exit(handler.finished_with)


def flush_output() -> None:
    """Flush stdout and stderr (a closed pipe: what it would have taken is dropped)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001
            pass


def exit_status(code) -> int:
    """The exit status of ``SystemExit(code)``, as Python gives it (None: 0; a message: 1)."""
    if code is None:
        return 0
    return code if isinstance(code, int) else 1


def main(argv=None) -> int:
    """``ergodic-sddp``: the command line of :mod:`ergodic_sddp.apps.cli`, with :func:`install` first."""
    handler = install()
    watched = handler is not None and watch(handler) is not None
    if handler is not None:
        import atexit  # built into the interpreter, as _signal is

        atexit.register(end_now, handler)  # before the heavy import's: the last to run
    from ergodic_sddp.apps import cli  # the heavy import (JAX), under the handler
    from ergodic_sddp.core import cleanup

    cleanup.watched = watched

    status = INTERRUPTED
    try:
        status = cli.main(
            argv,
            started=None if handler is None else handler.started,
            ending=None if handler is None else handler.ending,
        )
        if status == INTERRUPTED and handler is not None and handler.signum == _signal.SIGTERM:
            status = TERMINATED
        return status
    except SystemExit as exc:  # argparse: --help, --version, a usage mistake (its own line printed)
        status = exit_status(exc.code)
        raise
    finally:
        if handler is not None:
            handler.finished(status)


if __name__ == "__main__":
    sys.exit(main())
