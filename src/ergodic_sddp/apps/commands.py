"""The command line's parser: every command, its options and its --help text, built without JAX.

Only light modules are imported here (argparse, the problem file's schema text, the limits), so
that ``ergodic-sddp --help``, ``COMMAND --help``, ``init`` and ``check`` answer at once; the
modules that run a command (and import JAX) are imported by :mod:`~ergodic_sddp.apps.cli` once
the command line is read.
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import re
import sys
import textwrap
from pathlib import Path

from ..core.resources import MAX_SWEEP_POINTS
from ..io.problem_schema import FILE_HELP as PROBLEM_FILE_HELP
from ..io.sweep_file import DEFAULT_POINT_TIMEOUT, DEFAULT_ROLLOUTS

HELP_WIDTH = 79  # a wrapped description's width (argparse's own for the rest)


def sigmas(text: str):
    # argparse prefixes "argument --sigmas:", so the messages do not name the flag again
    items = [v.strip() for v in text.split(",")]
    if not all(items):
        raise argparse.ArgumentTypeError(f"an empty item in {text!r}: give comma-separated numbers, e.g. 0,0.3,0.6")
    try:
        values = tuple(float(v) for v in items)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("need one or more noise intensities >= 0")
    return values


def count(text: str, least: int = 0) -> int:
    """A whole number of things (at least ``least``), also written as 1e6."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not value.is_integer() or value < least:
        raise argparse.ArgumentTypeError(f"expected a whole number >= {least}, got {text!r}")
    return int(value)


def at_least_one(text: str) -> int:
    """A whole number >= 1, also written as 1e3: an iteration limit (0 iterations would report the
    initial guess as a solve)."""
    return count(text, least=1)


def seed_value(text: str) -> int:
    """A seed in the one range of every file and flag (resources.check_seed)."""
    from ..core.resources import SEED_RANGE, check_seed

    try:
        return check_seed(int(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer in {SEED_RANGE}, got {text!r:.60}") from None


def number(text: str, zero_allowed: bool) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value >= 0 if zero_allowed else value > 0) or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number {'>=' if zero_allowed else '>'} 0, got {text}")
    return value


def positive(text: str) -> float:
    return number(text, zero_allowed=False)


def nonnegative(text: str) -> float:
    return number(text, zero_allowed=True)


class Parser(argparse.ArgumentParser):
    """Usage mistakes as one line (argparse would print the whole usage first)."""

    def error(self, message):
        # "argument --dt: ..." -> "--dt: ...", the form every other refusal of a flag takes
        message = message[len("argument ") :] if message.startswith("argument --") else message
        print(f"error: {message} (see `{self.prog} --help`)", file=sys.stderr)
        sys.exit(2)


def add_reproduce(sub):
    p = sub.add_parser(
        "reproduce",
        help="run the paper's §IV study (DDP vs S-DDP, Figs. 2-6, claims table)",
        description="Run the study of §IV end to end. Defaults are the paper's; where the paper "
        "is silent or has typos, docs/decisions.md in the repository says what we chose "
        "and why. Results are resumable: rerun with the same --out to continue "
        "(also after Ctrl-C).",
    )
    p.add_argument("--out", type=Path, default=Path("results"), help="results directory (default: results/)")
    p.add_argument(
        "--rollouts", type=count, default=None, help="Monte Carlo rollouts per (sigma, algorithm) (default 1000)"
    )
    p.add_argument(
        "--sigmas", type=sigmas, default=None, help="comma-separated noise intensities (default 0,0.1,...,0.7)"
    )
    p.add_argument(
        "--seed", type=seed_value, default=0, help="random seed of the Monte Carlo, in [0, 2^53) (default 0)"
    )
    p.add_argument("--dt", type=float, default=0.01, help="time step in s (default 0.01, T = 10 s)")
    p.add_argument(
        "--substeps",
        type=count,
        default=1,  # >= 1: StudyConfig says so, naming the flag
        help="Euler-Maruyama steps per control step in the Monte Carlo, input held (default 1)",
    )
    p.add_argument(
        "--boundary",
        type=float,
        default=100.0,
        help="weight of the penalty on leaving the domain; 0 gives the paper's cost exactly (default 100)",
    )
    p.add_argument(
        "--weights",
        choices=["sobolev", "paper"],
        default="sobolev",
        help="Lambda_k: Sobolev (1+|k|^2)^-s of ref. [5] (default) or the printed 1/(1+|k|^s)",
    )
    p.add_argument(
        "--normalization",
        choices=["area", "orthonormal"],
        default="area",
        help="Fourier normaliser h_k: 'area' (h_k = |M|, coefficients are domain averages: the scale "
        "of the paper's numbers, default) or 'orthonormal' (the library's default for your own "
        "problems); docs/decisions.md",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--density-std", type=positive, default=None, help="standard deviation of the Gaussian (default 0.5)"
    )
    g.add_argument(
        "--density-var", type=positive, default=None, help="variance of the Gaussian (the text's literal 0.5)"
    )
    p.add_argument(
        "--noise",
        choices=["brownian", "per-step"],
        default="brownian",
        help="noise reading: Brownian intensity sigma (eq. 1, default) or the literal per-step "
        "omega ~ N(0, sigma^2) multiplying dt (§IV)",
    )
    p.add_argument("--warm-start", action="store_true", help="start every S-DDP solve from the DDP solution")
    p.add_argument(
        "--max-iterations", type=at_least_one, default=1000, help="solver iteration limit, at least 1 (default 1000)"
    )
    p.add_argument("--quick", action="store_true", help="smoke run: 64 rollouts, sigmas 0, 0.3, 0.6")
    p.add_argument(
        "--force",
        action="store_true",
        help="discard results of a different configuration in --out (only files the store wrote)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def add_user_commands(sub):
    p = add_file_command(
        sub,
        "solve",
        "problem",
        help="solve one ergodic problem described by a TOML file",
        epilog=PROBLEM_FILE_HELP,
        description="Solve the problem in FILE and write the solution, a summary and figures to "
        "--out. Sections: [domain] [density] [dynamics] [noise] [cost] [horizon] "
        "[initial] [solver]; `ergodic-sddp init` writes a commented example. A "
        "dynamics.model = \"module:function\" is imported and called: run only files "
        "you trust. --out must be new, empty or an earlier solve folder. Ctrl-C stops "
        "the solve and keeps the best iterate so far.",
    )
    p.add_argument("--rollouts", type=count, default=0, help="closed-loop Monte Carlo rollouts (default 0: none)")
    p.add_argument("--seed", type=seed_value, default=0, help="Monte Carlo seed, in [0, 2^53) (default 0)")
    p.add_argument(
        "--method", choices=["ddp", "sddp"], default=None, help="solver, instead of the file's solver.method"
    )
    p.add_argument("--sigma", type=nonnegative, default=None, help="noise intensity, instead of the file's noise.sigma")
    p.add_argument(
        "--warm-start",
        type=Path,
        default=None,
        metavar="DIR",
        help="start from the nominal input of an earlier solve folder (DIR/solution.npz) instead of solver.guess",
    )
    p.add_argument("--verbose", action="store_true", help="one line per solver iteration (cost, merit, step, mu)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p = sub.add_parser(
        "init",
        help="write problem.toml, a commented example (the paper's robot, noise and map)",
        description="Write a commented problem file to start from: the robot, noise and map of the paper's "
        "section IV, with the weights balanced for the map (not the study's numbers: `ergodic-sddp reproduce` "
        "runs the paper's study).",
    )
    p.add_argument("file", type=Path, nargs="?", default=Path("problem.toml"), help="where (default problem.toml)")
    p.add_argument("--force", action="store_true", help="overwrite an existing file")
    plot_help = "redraw the figures of a finished `solve`, `reproduce`, `sweep` or `search` folder"
    p = sub.add_parser(
        "plot",
        help=plot_help,
        description="Redraw the figures (PNG and PDF) of the folder DIR that `solve`, `reproduce`, `sweep` or "
        "`search` wrote, from its data files alone: no solve runs and no code of the problem file (a "
        "user model) is imported. Figures an interrupted run did not draw are drawn.",
    )
    p.add_argument("dir", type=Path, help="a folder written by solve, reproduce, sweep or search")
    animate_help = (
        "write DIR/coverage.gif: the path and the coverage building up "
        "(a search folder: DIR/search.gif, the belief and EID over time)"
    )
    p = sub.add_parser(
        "animate",
        help=animate_help,
        description="Write DIR/coverage.gif from a `solve` folder (the path and its coverage building up "
        "against the map) or DIR/search.gif from a `search` folder (the belief and the EID over time), "
        "from the folder's data files alone, as `plot` does.",
    )
    p.add_argument("dir", type=Path, help="a folder written by solve or search")
    # the bounds: resources.check_frames
    p.add_argument("--frames", type=count, default=60, help="number of frames (default 60)")


def add_file_command(sub, name: str, what: str, help: str, description: str, epilog: str):
    """The subparser of command ``name``: FILE (a TOML ``what`` file) and ``--out`` (default: FILE's
    name without .toml); the caller adds its own options."""
    # the raw formatter keeps the epilog's layout (the file's sections); the description is wrapped here
    description = "\n\n".join(textwrap.fill(part, HELP_WIDTH) for part in description.split("\n\n"))
    p = sub.add_parser(
        name, help=help, formatter_class=argparse.RawDescriptionHelpFormatter, epilog=epilog, description=description
    )
    p.add_argument("file", type=Path, help=f"{what} file (TOML)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: FILE's name without .toml)")
    return p


def add_check(sub):
    p = sub.add_parser(
        "check",
        help="check a problem, sweep or search file without solving it (every error at once)",
        description="Read FILE (a problem, sweep or search file) and report every unknown key "
        "(with the closest known one), wrong type and out-of-range value at once, one "
        "line each, and advice on the horizon for the map; solves nothing. The same "
        "check runs before solve, sweep and search.",
    )
    p.add_argument("file", type=Path, help="problem, sweep or search file (TOML)")


def add_sweep(sub):
    p = sub.add_parser(
        "sweep",
        help="solve every point of a sweep file on Dask (a LocalCluster or a scheduler)",
        description="Solve the points of the sweep FILE (a base problem file and axes over its "
        "keys) on Dask distributed and write DIR/table.csv and DIR/points/. "
        f"A sweep file may have at most {MAX_SWEEP_POINTS} points (a grid: the "
        "product of its axes' lengths); split a larger one into several files. "
        "Resumable: rerun the same command to finish an interrupted sweep.",
    )
    p.add_argument("file", type=Path, help="sweep file (TOML: base, mode, [montecarlo], [sweep])")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--workers", type=int, default=None, help="worker processes of the local cluster (default: the number of cores)"
    )
    g.add_argument("--scheduler", default=None, help="address of a running Dask scheduler (tcp://host:8786)")
    p.add_argument(
        "--rollouts",
        type=int,
        default=None,
        help=f"Monte Carlo rollouts per point (default: the file's [montecarlo] rollouts, else {DEFAULT_ROLLOUTS})",
    )
    p.add_argument(
        "--batch",
        type=int,
        default=None,
        help="problems per task solved together by es.solve_many (default 1: one by one; e.g. 8)",
    )
    p.add_argument(
        "--point-timeout",
        type=float,
        default=DEFAULT_POINT_TIMEOUT,
        metavar="SECONDS",
        help=f"a point still running after this is recorded as timed out and its worker restarted "
        f"(default {DEFAULT_POINT_TIMEOUT:g})",
    )
    p.add_argument("--retry-failed", action="store_true", help="run again the points recorded with an error")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_search(sub):
    p = add_file_command(
        sub,
        "search",
        "search",
        help="search for hidden targets by ergodic exploration of the EID",
        epilog=search_file_help(module_docstring("ergodic_sddp.io.search_file")),
        description="Run the search in FILE (a problem file with [sensor], [targets] and [search] "
        "sections, no [density]) with every method of search.methods on the same "
        "targets and noise; with --trials also a Monte Carlo over target placements and "
        "noise. Writes data, a table and figures to --out. Resumable: after Ctrl-C, rerun "
        "the same command to continue from the searches and trials that had finished.",
    )
    p.add_argument("--trials", type=int, default=0, help="Monte Carlo trials (default 0: none)")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="trials run at once, in threads sharing the compiled programs (default: one per CPU core); "
        "each trial's numbers are the same for any count",
    )
    p.add_argument("--gif", action="store_true", help="also write search.gif (the first method's search)")
    p.add_argument(
        "--force",
        action="store_true",
        help="discard what an interrupted search of other inputs left in --out (only files the store wrote)",
    )


def module_docstring(name: str) -> str:
    """The docstring of module ``name``, read from its source: importing it would load JAX."""
    spec = importlib.util.find_spec(name)
    assert spec is not None and spec.origin is not None, name  # a module of this package
    source = Path(spec.origin).read_text()
    return ast.get_docstring(ast.parse(source)) or ""


def search_file_help(doc: str) -> str:
    """--help's words on search files: the sections list of ``doc`` (the search_file module's
    docstring, from its first "  [section]" line) without reST markup (:class:`~a.B` as B, no ``)."""
    lines = doc.splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith("  [")), len(lines))
    text = "\n".join(lines[start:]).rstrip()
    text = re.sub(r":\w+:`~?([^`]+)`", lambda m: m.group(1).rsplit(".", 1)[-1], text).replace("``", "")
    return (
        "A search file is a problem file (see ergodic-sddp solve --help) without [density], with these "
        "sections:\n\n" + text
    )


def build_parser() -> Parser:
    """The whole command line (every command's options and --help), built without importing JAX."""
    parser = Parser(
        prog="ergodic-sddp", description="Ergodic exploration under stochastic sensor dynamics (S-DDP / DDP)."
    )
    parser.add_argument("--version", action=VersionAction)
    sub = parser.add_subparsers(dest="command", required=True)
    add_reproduce(sub)
    add_user_commands(sub)
    add_check(sub)
    add_sweep(sub)
    add_search(sub)
    return parser


def version() -> str:
    from .. import __version__

    return __version__


class VersionAction(argparse.Action):
    """``--version``: the package's version, read only when asked (reading it costs a tenth of a second)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest, nargs=0, default=default, help="show program's version number and exit")

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"{parser.prog} {version()}")
        parser.exit()
