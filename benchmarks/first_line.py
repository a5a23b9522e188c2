"""How soon ``ergodic-sddp solve FILE`` prints its first line on a terminal (issue 34's bound: 1 s).

    python -m benchmarks.first_line FILE [--repeats 3]

Runs the console script with its stderr on a pseudo-terminal (as a user's shell has it) and an empty
compile cache each time, and prints the seconds from the start of the process to its first line on
stderr, and that line; the process is then stopped (the solve itself is not timed).
"""

from __future__ import annotations

import argparse
import os
import pty
import subprocess
import sys
import tempfile
import time

ENTRY = "import sys; from ergodic_sddp_entry import main; sys.exit(main(sys.argv[1:]))"


def first_line(problem: str) -> tuple[float, str]:
    """(seconds to the first line on stderr, the line) of one ``solve problem`` with an empty cache."""
    with tempfile.TemporaryDirectory() as scratch:
        env = {**os.environ, "ERGODIC_SDDP_CACHE": os.path.join(scratch, "cache")}
        master, slave = pty.openpty()
        start = time.perf_counter()
        proc = subprocess.Popen(
            [sys.executable, "-c", ENTRY, "solve", problem, "--out", os.path.join(scratch, "out")],
            stdout=subprocess.DEVNULL,
            stderr=slave,
            env=env,
        )
        os.close(slave)
        try:
            text = os.read(master, 4096)
            seconds = time.perf_counter() - start
        finally:
            proc.kill()
            proc.wait()
            os.close(master)
    return seconds, text.decode(errors="replace").splitlines()[0] if text else ""


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.first_line", description=__doc__.splitlines()[0])
    parser.add_argument("file", help="a problem file")
    parser.add_argument("--repeats", type=int, default=3, help="runs (default 3)")
    args = parser.parse_args(argv)
    for _ in range(max(1, args.repeats)):
        seconds, line = first_line(args.file)
        print(f"{seconds:.2f} s  {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
