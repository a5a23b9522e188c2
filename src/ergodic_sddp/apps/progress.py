"""Per-iteration progress of a solve, as a ``solve(..., callback=...)`` callback.

The callback receives each :class:`~ergodic_sddp.IterationRecord` (the solver may call it
for accepted iterations only, or for every iteration); it only reads the record's fields, so
it works whichever way the solver loop is written.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any

LOG_SECONDS = 10.0  # a "log" progress line at most this often (a log file stays readable)
# A terminal that reports no size (a bare pseudo-terminal reports 0 x 0): tqdm would draw nothing in
# 0 columns and hide every bar below row 0, so it is given this size instead.
FALLBACK_SIZE = {"ncols": 100, "nrows": 24}


def describe(record) -> str:
    """One line: iteration, cost, merit, step size and regularization mu."""
    return (
        f"iter {int(record.iteration):4d}  cost {float(record.cost):.6e}  merit {float(record.merit):.6e}  "
        f"step {float(record.step):.3g}  mu {float(record.regularization):.2e}"
        + ("" if bool(record.accepted) else f"  rejected ({record.note})")
    )


def terminal_size(stream) -> dict:
    """tqdm's size options for ``stream``: {} (tqdm asks the terminal) unless the terminal reports
    no size, then FALLBACK_SIZE."""
    try:
        size = os.get_terminal_size(stream.fileno())
    except (OSError, AttributeError, ValueError):
        return {}
    return {} if size.columns > 0 and size.lines > 0 else dict(FALLBACK_SIZE)


class SolveProgress:
    """``mode="bar"``: a tqdm bar over ``total`` iterations with cost/mu/step (it reads ``starting``,
    "compiling" or "starting (compiled before)", until the first iteration, and its clock starts
    there, so that its rate and time left are the iterations'); ``"lines"``: one line per iteration
    on ``stream`` (``--verbose``);
    ``"log"``: the first iteration's line, then one every LOG_SECONDS (not a terminal);
    ``"off"``: nothing. ``start_seconds``: from creation to the first iteration's record (the
    compilation and one iteration), None before it."""

    def __init__(self, total: int, desc: str = "solve", mode: str = "bar", stream=None, starting: str = "compiling"):
        self.mode, self.stream = mode, stream or sys.stderr
        self.bar, self.began = None, time.perf_counter()
        self.start_seconds: float | None = None
        self.logged: float | None = None
        if mode == "bar":
            from tqdm.auto import tqdm

            self.bar = tqdm(
                total=int(total),
                desc=desc,
                unit="it",
                file=self.stream,
                leave=False,
                postfix=starting,
                **terminal_size(self.stream),
            )

    def __call__(self, record) -> None:
        now = time.perf_counter()
        if self.start_seconds is None:
            self.start_seconds = now - self.began
            if self.bar is not None:  # the rate and the time left count iterations, not the compilation
                self.bar.reset(total=self.bar.total)
        if self.mode == "lines" or (self.mode == "log" and (self.logged is None or now - self.logged >= LOG_SECONDS)):
            self.logged = now
            print(describe(record), file=self.stream, flush=True)
        elif self.bar is not None:
            self.bar.set_postfix(
                cost=f"{float(record.cost):.5g}",
                mu=f"{float(record.regularization):.1e}",
                step=f"{float(record.step):.3g}",
                refresh=False,
            )
            self.bar.update(max(int(record.iteration) - self.bar.n, 0))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


class CountProgress:
    """Progress of a count of work items (a Monte Carlo's rollouts), as ``callable(done, total)``:
    ``mode="bar"`` a tqdm bar (its time left on a terminal), ``"log"`` a line at most every
    LOG_SECONDS with the time left, after the first LOG_SECONDS (a short run prints nothing),
    ``"off"`` nothing. ``done`` may come out of order (batches finishing in threads): the
    largest seen counts. The time left is read from the batches after the first (which carries
    the compilation)."""

    def __init__(self, desc: str, unit: str, mode: str = "log", stream=None):
        self.desc, self.unit, self.mode, self.stream = desc, unit, mode, stream or sys.stderr
        self.began, self.logged, self.done = time.perf_counter(), time.perf_counter(), 0
        self.bar: Any = None
        self.first: tuple | None = None  # (time, done) at the first finished batch

    def __call__(self, done: int, total: int) -> None:
        self.done = max(self.done, int(done))
        if self.mode == "bar":
            if self.bar is None:
                from tqdm.auto import tqdm

                self.bar = tqdm(
                    total=int(total), desc=self.desc, unit=self.unit, file=self.stream, leave=False,
                    **terminal_size(self.stream),
                )  # fmt: skip
            self.bar.update(self.done - self.bar.n)
        elif self.mode == "log":
            now = time.perf_counter()
            if self.first is None:  # the first batch carries the compilation: the rate starts after it
                self.first = (now, self.done)
            if now - self.logged < LOG_SECONDS or self.done >= total:
                return
            self.logged = now
            (t0, done0), rate = self.first, ""
            if self.done > done0 and now > t0:
                rate = f"; about {(now - t0) * (total - self.done) / (self.done - done0):.0f} s left"
            print(
                f"{self.desc}: {self.done} of {total} {self.unit}s ({now - self.began:.0f} s{rate})",
                file=self.stream,
                flush=True,
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
