"""Per-iteration progress of a solve, as a ``solve(..., callback=...)`` callback.

The callback receives each :class:`~ergodic_sddp.IterationRecord` (the solver may call it
for accepted iterations only, or for every iteration); it only reads the record's fields, so
it works whichever way the solver loop is written.
"""
from __future__ import annotations

import sys


def describe(record) -> str:
    """One line: iteration, cost, merit, step size and regularization mu."""
    return (f"iter {int(record.iteration):4d}  cost {float(record.cost):.6e}  merit {float(record.merit):.6e}  "
            f"step {float(record.step):.3g}  mu {float(record.regularization):.2e}"
            + ("" if bool(record.accepted) else f"  rejected ({record.note})"))


class SolveProgress:
    """``mode="bar"``: a tqdm bar over ``total`` iterations with cost/mu/step; ``"lines"``: one
    line per iteration on ``stream`` (``--verbose``); ``"off"``: nothing."""

    def __init__(self, total: int, desc: str = "solve", mode: str = "bar", stream=None):
        self.mode, self.stream = mode, stream or sys.stderr
        self.bar = None
        if mode == "bar":
            from tqdm.auto import tqdm
            self.bar = tqdm(total=int(total), desc=desc, unit="it", file=self.stream, leave=False)

    def __call__(self, record) -> None:
        if self.mode == "lines":
            print(describe(record), file=self.stream, flush=True)
        elif self.bar is not None:
            self.bar.update(max(int(record.iteration) - self.bar.n, 0))
            self.bar.set_postfix(cost=f"{float(record.cost):.5g}", mu=f"{float(record.regularization):.1e}",
                                 step=f"{float(record.step):.3g}", refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
