"""Command-line interface: ``ergodic-sddp reproduce | solve | sweep | search | ...``. A thin layer over the library."""
from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

DEBUG_ENV = "ERGODIC_SDDP_DEBUG"


def _sigmas(text: str):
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


def _count(text: str, least: int = 0) -> int:
    """A whole number of things (at least ``least``), also written as 1e6."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not value.is_integer() or value < least:
        raise argparse.ArgumentTypeError(f"expected a whole number >= {least}, got {text!r}")
    return int(value)


def _at_least_one(text: str) -> int:
    """A whole number >= 1, also written as 1e3: an iteration limit (0 iterations would report the
    initial guess as a solve)."""
    return _count(text, least=1)


def _seed(text: str) -> int:
    """A seed in the one range of every file and flag (resources.check_seed)."""
    from ..core.resources import SEED_RANGE, check_seed
    try:
        return check_seed(int(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer in {SEED_RANGE}, got {text!r:.60}") from None


def _number(text: str, zero_allowed: bool) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value >= 0 if zero_allowed else value > 0) or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number {'>=' if zero_allowed else '>'} 0, got {text}")
    return value


def _positive(text: str) -> float:
    return _number(text, zero_allowed=False)


def _nonnegative(text: str) -> float:
    return _number(text, zero_allowed=True)


class _Parser(argparse.ArgumentParser):
    """Usage mistakes as one line (argparse would print the whole usage first)."""

    def error(self, message):
        # "argument --dt: ..." -> "--dt: ...", the form every other refusal of a flag takes
        message = message[len("argument "):] if message.startswith("argument --") else message
        print(f"error: {message} (see `{self.prog} --help`)", file=sys.stderr)
        sys.exit(2)


def _add_reproduce(sub):
    p = sub.add_parser("reproduce", help="run the paper's §IV study (DDP vs S-DDP, Figs. 2-6, claims table)",
                       description="Run the study of §IV end to end. Defaults are the paper's; where the paper "
                                   "is silent or has typos, docs/decisions.md in the repository says what we chose "
                                   "and why. Results are resumable: rerun with the same --out to continue "
                                   "(also after Ctrl-C).")
    p.add_argument("--out", type=Path, default=Path("results"), help="results directory (default: results/)")
    p.add_argument("--rollouts", type=_count, default=None, help="Monte Carlo rollouts per (sigma, algorithm) (default 1000)")
    p.add_argument("--sigmas", type=_sigmas, default=None, help="comma-separated noise intensities (default 0,0.1,...,0.7)")
    p.add_argument("--seed", type=_seed, default=0, help="random seed of the Monte Carlo, in [0, 2^53) (default 0)")
    p.add_argument("--dt", type=float, default=0.01, help="time step in s (default 0.01, T = 10 s)")
    p.add_argument("--substeps", type=_count, default=1,  # >= 1: StudyConfig says so, naming the flag
                   help="Euler-Maruyama steps per control step in the Monte Carlo, input held (default 1)")
    p.add_argument("--boundary", type=float, default=100.0,
                   help="weight of the penalty on leaving the domain; 0 gives the paper's cost exactly (default 100)")
    p.add_argument("--weights", choices=["sobolev", "paper"], default="sobolev",
                   help="Lambda_k: Sobolev (1+|k|^2)^-s of ref. [5] (default) or the printed 1/(1+|k|^s)")
    p.add_argument("--normalization", choices=["area", "orthonormal"], default="area",
                   help="Fourier normaliser h_k: 'area' (h_k = |M|, coefficients are domain averages: the scale "
                        "of the paper's numbers, default) or 'orthonormal' (the library's default for your own "
                        "problems); docs/decisions.md")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--density-std", type=_positive, default=None, help="standard deviation of the Gaussian (default 0.5)")
    g.add_argument("--density-var", type=_positive, default=None, help="variance of the Gaussian (the text's literal 0.5)")
    p.add_argument("--noise", choices=["brownian", "per-step"], default="brownian",
                   help="noise reading: Brownian intensity sigma (eq. 1, default) or the literal per-step "
                        "omega ~ N(0, sigma^2) multiplying dt (§IV)")
    p.add_argument("--warm-start", action="store_true", help="start every S-DDP solve from the DDP solution")
    p.add_argument("--max-iterations", type=_at_least_one, default=1000,
                   help="solver iteration limit, at least 1 (default 1000)")
    p.add_argument("--quick", action="store_true", help="smoke run: 64 rollouts, sigmas 0, 0.3, 0.6")
    p.add_argument("--force", action="store_true",
                   help="discard results of a different configuration in --out (only files the store wrote)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _flags(args) -> dict:
    """``{option dest: "--option-name"}`` for the options of ``args``: argparse names the dest of
    ``--max-iterations`` ``max_iterations``, as the config field it sets."""
    return {dest: "--" + dest.replace("_", "-") for dest in vars(args)}


def _reproduce(args) -> int:
    from ..core.checks import ParameterError
    from .study import ConfigMismatch, StudyConfig, run_study

    std = args.density_std if args.density_std is not None else (
        args.density_var**0.5 if args.density_var is not None else 0.5)
    rollouts = args.rollouts if args.rollouts is not None else (64 if args.quick else 1000)
    sigmas = args.sigmas if args.sigmas is not None else ((0.0, 0.3, 0.6) if args.quick else None)
    kw = dict(rollouts=rollouts, seed=args.seed, dt=args.dt, substeps=args.substeps, boundary=args.boundary,
              weights=args.weights, normalization=args.normalization, density_std=std, noise=args.noise, warm_start=args.warm_start,
              max_iterations=args.max_iterations)
    if sigmas is not None:
        kw["sigmas"] = sigmas
    try:
        config = StudyConfig(**kw)
        summary = run_study(config, args.out, force=args.force, progress=not args.no_progress)
    except ParameterError as exc:  # a StudyConfig field, named by the flag that set it
        print(f"error: {exc.named(_flags(args))}", file=sys.stderr)
        return 2
    except (ValueError, ConfigMismatch) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from .runs import unconverged_warnings
    for line in unconverged_warnings(summary, "--max-iterations"):
        print(line, file=sys.stderr)
    print(f"\nresults in {args.out}/ ({summary['wall_seconds']:.1f} s)")
    return 0


def _add_user_commands(sub):
    from ..io.problem_schema import FILE_HELP
    from .runs import add_file_command
    p = add_file_command(sub, "solve", "problem", help="solve one ergodic problem described by a TOML file",
                         epilog=FILE_HELP,
                         description="Solve the problem in FILE and write the solution, a summary and figures to "
                                     "--out. Sections: [domain] [density] [dynamics] [noise] [cost] [horizon] "
                                     "[initial] [solver]; `ergodic-sddp init` writes a commented example. A "
                                     "dynamics.model = \"module:function\" is imported and called: run only files "
                                     "you trust. --out must be new, empty or an earlier solve folder. Ctrl-C stops "
                                     "the solve and keeps the best iterate so far.")
    p.add_argument("--rollouts", type=_count, default=0, help="closed-loop Monte Carlo rollouts (default 0: none)")
    p.add_argument("--seed", type=_seed, default=0, help="Monte Carlo seed, in [0, 2^53) (default 0)")
    p.add_argument("--method", choices=["ddp", "sddp"], default=None, help="solver, instead of the file's solver.method")
    p.add_argument("--sigma", type=_nonnegative, default=None, help="noise intensity, instead of the file's noise.sigma")
    p.add_argument("--warm-start", type=Path, default=None, metavar="DIR",
                   help="start from the nominal input of an earlier solve folder (DIR/solution.npz) instead of "
                        "solver.guess")
    p.add_argument("--verbose", action="store_true", help="one line per solver iteration (cost, merit, step, mu)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p = sub.add_parser("init", help="write problem.toml, a commented example (the paper's problem)")
    p.add_argument("file", type=Path, nargs="?", default=Path("problem.toml"), help="where (default problem.toml)")
    p.add_argument("--force", action="store_true", help="overwrite an existing file")
    p = sub.add_parser("plot", help="redraw the figures of a finished `solve`, `reproduce`, `sweep` or `search` folder")
    p.add_argument("dir", type=Path)
    p = sub.add_parser("animate", help="write DIR/coverage.gif: the path and the coverage building up "
                                            "(a search folder: DIR/search.gif, the belief and EID over time)")
    p.add_argument("dir", type=Path)
    # the bounds: resources.check_frames
    p.add_argument("--frames", type=_count, default=60, help="number of frames (default 60)")


def _user_command(args) -> int:
    from ..io import problem_file
    from . import runs
    from .progress import SolveProgress
    try:
        if args.command == "init":
            if args.file.exists() and not args.force:
                print(f"error: {args.file} exists (use --force to overwrite)", file=sys.stderr)
                return 2
            from ..io.store import write_text
            write_text(args.file, problem_file.EXAMPLE)  # temporary name, then rename: never through a link
            print(f"wrote {args.file}; run: ergodic-sddp solve {args.file}")
            return 0
        if args.command == "solve":
            out = runs.output_folder(args.file, args.out, "problem")
            overrides = {k: v for k, v in (("solver.method", args.method), ("noise.sigma", args.sigma))
                         if v is not None}
            loaded = problem_file.load(args.file, overrides)
            guess = None if args.warm_start is None else runs.warm_start_guess(args.warm_start, loaded)
            record = {**({"overrides": overrides} if overrides else {}),
                      **({"warm_start": str(args.warm_start)} if args.warm_start is not None else {})}
            # the bar only on a terminal: in a log or a pipe it would bury the one-line messages
            bar = not args.no_progress and sys.stderr.isatty()
            mode = "lines" if args.verbose else ("bar" if bar else "off")
            with SolveProgress(loaded.options.max_iterations, loaded.method, mode) as progress:
                summary = runs.solve_to_directory(loaded, out, rollouts=args.rollouts, seed=args.seed,
                                                  callback=progress, guess=guess, record=record)
            if str(summary.get("status", "")).startswith("interrupted"):  # the solver kept its best iterate
                print(f"interrupted: the best iterate so far is in {out}/ (`ergodic-sddp plot {out}` draws its "
                      "figures)", file=sys.stderr)
                return 130
            if summary.get("interrupted"):  # the solve finished; its Monte Carlo did not
                print(f"interrupted: {summary['interrupted']}; the result is in {out}/", file=sys.stderr)
                return 130
            for line in runs.unconverged_warnings(summary, "solver.max_iterations"):
                print(line, file=sys.stderr)
            print(f"results in {out}/")
            return 0
        if args.command == "plot":
            from ..io.store import advising
            kind = _result_kind(args.dir)
            with advising(REDRAW_ADVICE[kind].format(dir=args.dir)):
                written = _redraw(kind, args.dir)
            print("\n".join(str(w) for w in written))
            return 0
        if args.command == "animate":
            from ..core.resources import check_frames
            from ..io.store import advising
            check_frames(args.frames)  # before the folder is looked at: bounds come first
            kind = _result_kind(args.dir, ("solve", "search"))
            with advising(REDRAW_ADVICE[kind].format(dir=args.dir)):
                if kind == "search":
                    from .search_run import animate as animate_search
                    print(animate_search(args.dir, frames=args.frames))
                else:
                    print(runs.animate(args.dir, frames=args.frames))
            return 0
    except ValueError as exc:  # ProblemFileError is a ValueError: one line, no traceback
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 2


# What to run about a damaged file of each kind of result folder (plot and animate cannot recompute).
REDRAW_ADVICE = {
    "solve": "run `ergodic-sddp solve FILE --out {dir}` again to rewrite the folder",
    "study": "delete it, then rerun `ergodic-sddp reproduce --out {dir}` with the same options to recompute it",
    "sweep": "rerun `ergodic-sddp sweep FILE --out {dir}`: it recomputes damaged and missing points",
    "search": "run `ergodic-sddp search FILE --out {dir}` again to rewrite the folder",
}
WRITTEN_BY = {"solve": "solve", "study": "reproduce", "sweep": "sweep", "search": "search"}


def _result_kind(folder: Path, kinds=tuple(WRITTEN_BY)) -> str:
    """The kind of result ``folder`` holds, one of ``kinds``; else a one-line ValueError naming
    every command whose folders are accepted."""
    from ..io.store import LOST_MANIFEST, MANIFEST, folder_kind
    kind = "sweep" if (folder / "sweep.json").is_file() else folder_kind(folder)
    if kind in kinds:
        return kind
    commands = [f"`{WRITTEN_BY[k]}`" for k in kinds]
    accepted = ", ".join(commands[:-1]) + f" or {commands[-1]}"
    if not os.path.lexists(folder):
        raise ValueError(f"dir: {folder} does not exist; give a result folder of {accepted}")
    if not folder.is_dir():
        raise ValueError(f"dir: {folder} is not a folder; give a result folder of {accepted}")
    if kind is None and (folder / MANIFEST).is_file():
        raise ValueError(f"dir: {folder / MANIFEST} is not a valid manifest (a JSON object naming the folder's "
                         f"kind and files); {LOST_MANIFEST}")
    if kind is None:
        raise ValueError(f"dir: {folder} is not a result folder of {accepted} (it has no {MANIFEST} of one)")
    raise ValueError(f"dir: {folder} holds a `{WRITTEN_BY.get(kind, kind)}` result; give a result folder of {accepted}")


def _redraw(kind: str, folder: Path) -> list:
    if kind == "sweep":
        from ..io.store import StoreError
        from .sweep_plot import sweep_figure
        if not (folder / "sweep.json").is_file():  # the manifest says sweep, its record of the points is gone
            raise StoreError(f"dir: {folder} lacks sweep.json", "rerun the sweep")  # advice: REDRAW_ADVICE
        return sweep_figure(folder)
    if kind == "study":
        from .study import draw_figures
        return draw_figures(folder)
    if kind == "search":
        from .search_run import draw as draw_search
        return draw_search(folder)
    from . import runs
    return runs.draw(folder)


def main(argv=None, started=None) -> int:
    """The CLI: every failure is one line on stderr and a non-zero exit, never a traceback
    (set ERGODIC_SDDP_DEBUG=1 to see the traceback of an unexpected error). Ctrl-C is exit status
    130 and one line saying what it left (:data:`INTERRUPTED_TEXT`). ``started()``, when given, is
    called once the command line is read and before the command does anything (the console
    script's :mod:`ergodic_sddp_entry` then lets Ctrl-C raise KeyboardInterrupt)."""
    try:
        return _main(argv, started)
    except KeyboardInterrupt:
        print("interrupted: stopped before the command started; nothing was read or written", file=sys.stderr)
        return 130
    except OSError as exc:  # a folder or file the system refuses: say which and why
        print(f"error: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # the catch-all: anything unforeseen is still one line
        if os.environ.get(DEBUG_ENV):
            raise
        text = str(exc).splitlines()[0] if str(exc) else ""
        print(f"error: {type(exc).__name__}: {text} (unexpected; rerun with {DEBUG_ENV}=1 for the traceback)",
              file=sys.stderr)
        return 1


def _warning_line(message, category, filename, lineno, file=None, line=None) -> None:
    text = str(message).splitlines()[0] if str(message) else category.__name__
    print(f"warning: {text}", file=sys.stderr if file is None else file)


def _main(argv=None, started=None) -> int:
    parser = _Parser(prog="ergodic-sddp",
                                     description="Ergodic exploration under stochastic sensor dynamics (S-DDP / DDP).")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_reproduce(sub)
    _add_user_commands(sub)
    from . import sweep
    sweep.add_parser(sub)
    from . import search_run
    search_run.add_parser(sub)
    args = parser.parse_args(argv)
    warnings.showwarning = _warning_line  # a library's warning is one line too
    from ..core import programs
    try:
        programs.choice()  # before any folder is made
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from ..core.compile_cache import enable_compile_cache
    enable_compile_cache()  # compile once per machine (ERGODIC_SDDP_CACHE=off disables it)
    if started is not None:
        started()
    try:
        return _dispatch(parser, args)
    except KeyboardInterrupt:  # Ctrl-C: one line saying what this command leaves behind
        print(interrupted_text(args), file=sys.stderr)
        return 130


# What a Ctrl-C leaves, per command (a sweep says it itself: it knows whether its folder exists yet;
# a solve stopped while it iterates keeps its best iterate and says so where it writes it).
INTERRUPTED_TEXT = {
    "reproduce": "interrupted: finished cells are kept in {out}/; rerun the same command to resume",
    "solve": "interrupted: solve stopped before its result set was written; any result set {out} held before is unchanged",
    "search": "interrupted: search stopped before its result set was written; any result set {out} held before is unchanged",
    "plot": "interrupted: plot stopped; every figure in {dir} is whole (old or redrawn), the data files are as they were",
    "animate": "interrupted: animate stopped; {dir} is as it was (a GIF is written whole or not at all)",
    "init": "interrupted: init stopped; {file} is written whole or not at all",
}


def interrupted_text(args) -> str:
    """The one line a Ctrl-C prints for the command of ``args`` (true of what it leaves)."""
    fields = vars(args)
    out = fields.get("out")
    if out is None and fields.get("file") is not None:  # solve and search default to FILE without .toml
        out = Path(fields["file"]).with_suffix("")
    text = INTERRUPTED_TEXT.get(args.command, "interrupted: {command} stopped (Ctrl-C)")
    study = Path(out or "results")
    if args.command == "reproduce" and not _has_files(study / "cells"):
        text = ("interrupted: no cell of the study had finished, its finished solves are kept in {out}/solutions; "
                "rerun the same command to resume" if _has_files(study / "solutions") else
                "interrupted: no cell of the study had finished; rerun the same command to start")
    return text.format(out=out, dir=fields.get("dir"), file=fields.get("file"), command=args.command)


def _has_files(folder: Path) -> bool:
    """Whether ``folder`` is a real folder holding at least one file (never through a link)."""
    return folder.is_dir() and not folder.is_symlink() and any(p.is_file() for p in folder.iterdir())


def _version() -> str:
    from .. import __version__
    return __version__


def _dispatch(parser, args) -> int:
    if args.command == "reproduce":
        return _reproduce(args)
    if args.command == "sweep":
        from . import sweep
        return sweep.main(args)
    if args.command == "search":
        from . import search_run
        return search_run.main(args)
    if args.command in ("solve", "init", "plot", "animate"):
        return _user_command(args)
    parser.error(f"unknown command {args.command}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
