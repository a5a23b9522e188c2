"""Runs the compiled loop from Python in chunks timed to about CHUNK_SECONDS each.

Between chunks Python reads the new history entries (the progress callback's records) and can
stop; while a chunk runs it waits in short sleeps, so Ctrl-C is heard at once. XLA cannot drop
a running program, so Ctrl-C takes effect when the chunk in progress ends: chunks are short
(one iteration when an iteration takes longer than CHUNK_SECONDS, and while a callback listens,
so that the callback's last record is the iterate kept), and the time one iteration takes is
printed when it exceeds SLOW_ITERATION seconds. The chunk's length is a traced number: every
size reuses one compilation.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from ..core import cleanup
from . import loop
from .results import Status

CHUNK_SECONDS = 0.5  # target wall time of one compiled chunk: how long Ctrl-C may wait for its end
KEEP_SECONDS = 20.0  # seconds from Ctrl-C that keeping the last iterate may take (Stopped)
SLOW_ITERATION = 5.0  # seconds per iteration from which a solve says how long one takes
SPIN = 0.002  # seconds a wait yields before it sleeps
SHORT_WAIT = 0.05  # expected seconds below which a wait blocks (a sleep would cost more than it saves)
MIN_PAUSE, MAX_PAUSE = 1e-4, 0.02  # seconds of one sleep of a wait (next_pause)
OVERSHOOT = 0.05  # a sleep of a wait at most this share of the time waited so far
START_SHARE = 30  # an iteration over the start program's time, at most (for the first chunk's length)
MAX_SHAPES = 16  # compiled solver shapes a process keeps (bound_compiled)

_LOOPS = (loop.advance, loop.advance_many)  # one compilation per problem shape (and Program)
_PROGRAMS = (loop.open_loop, loop.start, loop.final_policy, loop.start_many, loop.final_many) + _LOOPS


class Stopped(Exception):
    """Ctrl-C was heard; ``state`` is the last completed state of the loop.

    Made, it gives the console script's watchdog (``core.cleanup``) KEEP_SECONDS more for what
    keeping that state takes: the final gains' program (compiled on first use) and the result's
    files; a second Ctrl-C still ends the process at once."""

    def __init__(self, state):
        super().__init__("stopped by Ctrl-C")
        self.state = state
        cleanup.allow_stopping(KEEP_SECONDS)


def drive(advance, state, deliver=None, one_at_a_time=None, longest=1 << 30, stop=None):
    """``state = advance(state, stop_at)`` in chunks until no problem is RUNNING; the last state.

    ``deliver(state, done, now)`` receives each chunk's iterations ``done + 1 .. now``; chunks are
    one iteration long with ``one_at_a_time`` (default: when there is a ``deliver``), and never
    longer than ``longest`` iterations (the history the loop holds). Ctrl-C raises
    :class:`Stopped` with the last completed state, after the chunk in progress ends and its
    iterations are delivered; a second Ctrl-C during that wait is a plain KeyboardInterrupt.
    ``stop``: a ``threading.Event`` that, once set, does what Ctrl-C does at the end of the chunk
    in progress (a solve in a worker thread, where Python delivers no KeyboardInterrupt).
    """
    pace = _Pace(one_at_a_time=deliver is not None if one_at_a_time is None else one_at_a_time, longest=longest)
    began = time.perf_counter()
    try:
        wait(state.status, 0.0)
    except KeyboardInterrupt:
        raise Stopped(finish(state, 0.0)) from None
    pace.started(time.perf_counter() - began)
    while (done := _iterations_of_running(state)) is not None:
        if (
            stop is not None and stop.is_set()
        ):  # only a solve still running is stopped: a finished one is kept as it ended
            raise Stopped(state)
        try:
            pending = advance(state, np.int64(done + pace.size))  # compiles on the first call
        except KeyboardInterrupt:
            raise Stopped(state) from None
        began = time.perf_counter()
        try:
            wait(pending.status, pace.expected(began))
        except KeyboardInterrupt:
            raise Stopped(_delivered(finish(pending, pace.expected(began)), done, deliver)) from None
        state = pending
        now = int(np.max(np.asarray(state.iteration)))
        pace.measured(time.perf_counter() - began, now - done)
        try:
            if deliver is not None:
                deliver(state, done, now)
        except KeyboardInterrupt:
            raise Stopped(state) from None
    return state


def _delivered(state, done, deliver):
    """``state``, its iterations after ``done`` handed to ``deliver`` first: the chunk finished after
    Ctrl-C is kept, so its records are the last ones delivered (a second Ctrl-C skips them)."""
    if deliver is not None:
        try:
            deliver(state, done, int(np.max(np.asarray(state.iteration))))
        except KeyboardInterrupt:
            pass
    return state


def _iterations_of_running(state):
    """Iterations done by the problems still RUNNING (they advance together), None when none is."""
    status, iterations = np.asarray(state.status), np.asarray(state.iteration)
    running = status == Status.RUNNING
    return int(np.max(iterations[running])) if np.any(running) else None


def wait(array, expected=None):
    """Block until ``array`` is computed. Expected to take over SHORT_WAIT seconds (or unknown,
    None): checking in a loop, so that Python hears Ctrl-C while XLA works; the first SPIN
    seconds only yield (a sleep on a busy machine lasts far longer than a small solve)."""
    if expected is not None and expected < SHORT_WAIT:
        array.block_until_ready()
        return
    began, pause = time.perf_counter(), 1e-3
    while not array.is_ready():
        elapsed = time.perf_counter() - began
        if elapsed < SPIN:
            time.sleep(0)
            continue
        pause = next_pause(pause, elapsed)
        time.sleep(pause)


def next_pause(pause, elapsed):
    """The next sleep of a wait that has lasted ``elapsed`` seconds: doubling from ``pause``, at most
    MAX_PAUSE and at most OVERSHOOT times the time waited so far. A wait ends up to one sleep
    after the result is ready, so that sleep is bounded by a share of the wait (doubling alone can
    sleep nearly as long again as a short chunk takes; docs/benchmarks-history.md)."""
    return max(MIN_PAUSE, min(2 * pause, MAX_PAUSE, OVERSHOOT * elapsed))


def finish(pending, seconds_left):
    """After Ctrl-C: wait for the chunk in progress, ``seconds_left`` by the last measurement (None:
    unknown, the first chunk); a second Ctrl-C stops at once, losing it."""
    if seconds_left is not None:  # the console script waits that long before it ends the process (core.cleanup)
        cleanup.allow_stopping(seconds_left * 1.5 + KEEP_SECONDS)
    if seconds_left is None or seconds_left > 2.0:
        more = "" if seconds_left is None else f" (about {seconds_left:.0f} s more)"
        if seconds_left is None and cleanup.watched:
            more = f" (its length is not known yet: if it ends within {cleanup.STOPPING_SECONDS:g} s)"
        print(
            f"Ctrl-C: finishing the iteration in progress{more} to keep it; "
            "Ctrl-C again stops at once without a result",
            file=sys.stderr,
            flush=True,
        )
    wait(pending.status)
    return pending


class _Pace:
    """Iterations per chunk from the measured time per iteration (about CHUNK_SECONDS a chunk)."""

    def __init__(self, one_at_a_time, longest):
        self.size, self.one_at_a_time, self.per_iteration, self.longest = 1, one_at_a_time, None, longest

    def started(self, seconds):
        """Size the first chunk from the start program's ``seconds`` (a rollout and the derivatives;
        an iteration costs at most about START_SHARE times as much: a backward pass and up to its
        line search's trial rollouts). Without it the first chunk is one iteration long, which for a
        small problem is a dispatch and a wait that cost more than its iterations."""
        if not self.one_at_a_time:
            guess = START_SHARE * max(seconds, 1e-6)
            self.size = int(min(max(CHUNK_SECONDS / guess, 1), self.longest))

    def measured(self, seconds, iterations):
        if iterations <= 0:
            return
        first, self.per_iteration = self.per_iteration is None, seconds / iterations
        if first and self.per_iteration > SLOW_ITERATION:
            print(
                f"solve: one iteration takes about {self.per_iteration:.0f} s at this size "
                "(Ctrl-C keeps the last finished one)",
                file=sys.stderr,
                flush=True,
            )
        if not self.one_at_a_time:
            self.size = int(min(max(CHUNK_SECONDS / max(self.per_iteration, 1e-9), 1), self.longest))

    def expected(self, began):
        """Seconds the chunk started at ``began`` still needs by the last measurement (None: unknown)."""
        if self.per_iteration is None:
            return None
        return max(self.per_iteration * self.size - (time.perf_counter() - began), 0.0)


def bound_compiled():
    """Drop the compiled solver programs once they serve MAX_SHAPES problem shapes.

    XLA's CPU backend maps about 900 memory regions per compiled solver shape (its code, section
    by section) and Linux refuses new maps past vm.max_map_count (65 530 by default): a process
    that solves many shapes in turn (a sweep worker, a notebook, a test suite) crashed inside
    XLA after ~60. Dropping the programs unmaps them; the next solve of a dropped shape compiles
    again, or loads from the persistent cache (:mod:`~ergodic_sddp.core.compile_cache`)."""
    if sum(program._cache_size() for program in _LOOPS) >= MAX_SHAPES:
        for program in _PROGRAMS:
            program.clear_cache()
