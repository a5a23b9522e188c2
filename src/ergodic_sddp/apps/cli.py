"""Command-line interface: ``ergodic-sddp reproduce | solve | sweep | search | ...``. A thin layer over the library."""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

from .commands import build_parser

DEBUG_ENV = "ERGODIC_SDDP_DEBUG"


def printable(text: str) -> str:
    """``core.checks.printable`` (imported when needed: this module is read before JAX is)."""
    from ..core.checks import printable as one_line_text

    return one_line_text(text)


def _flags(args) -> dict:
    """``{option dest: "--option-name"}`` for the options of ``args``: argparse names the dest of
    ``--max-iterations`` ``max_iterations``, as the config field it sets."""
    return {dest: "--" + dest.replace("_", "-") for dest in vars(args)}


def _reproduce(args) -> int:
    from ..core.checks import ParameterError
    from .study import ConfigMismatch, StudyConfig, run_study

    std = (
        args.density_std
        if args.density_std is not None
        else (args.density_var**0.5 if args.density_var is not None else 0.5)
    )
    rollouts = args.rollouts if args.rollouts is not None else (64 if args.quick else 1000)
    sigmas = args.sigmas if args.sigmas is not None else ((0.0, 0.3, 0.6) if args.quick else None)
    kw = dict(
        rollouts=rollouts,
        seed=args.seed,
        dt=args.dt,
        substeps=args.substeps,
        boundary=args.boundary,
        weights=args.weights,
        normalization=args.normalization,
        density_std=std,
        noise=args.noise,
        warm_start=args.warm_start,
        max_iterations=args.max_iterations,
    )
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


def _init(args) -> int:
    from ..io.init_template import EXAMPLE
    from ..io.store import write_text

    if args.file.exists() and not args.force:
        print(f"error: {args.file} exists (use --force to overwrite)", file=sys.stderr)
        return 2
    # the header's command names the file written (temporary name, then rename: never through a link)
    write_text(args.file, EXAMPLE.replace("ergodic-sddp solve problem.toml", f"ergodic-sddp solve {args.file}", 1))
    print(f"wrote {args.file}; run: ergodic-sddp solve {args.file}")
    return 0


def _user_command(args) -> int:
    from ..io import problem_file
    from . import runs
    from . import startup
    from .progress import CountProgress, SolveProgress

    try:
        if args.command == "solve":
            out = runs.output_folder(args.file, args.out, "problem")
            overrides = _solve_overrides(args)
            loaded = problem_file.load(args.file, overrides)
            guess = None if args.warm_start is None else runs.warm_start_guess(args.warm_start, loaded)
            record = {
                **({"overrides": overrides} if overrides else {}),
                **({"warm_start": str(args.warm_start)} if args.warm_start is not None else {}),
            }
            # a bar only on a terminal; in a log or a pipe a line now and then (a bar would bury the messages)
            mode = "lines" if args.verbose else "off" if args.no_progress else "bar" if sys.stderr.isatty() else "log"
            try:
                rollout_progress = CountProgress("Monte Carlo", "rollout", "log" if mode == "lines" else mode)
                starting = startup.bar_state(loaded.description) if mode == "bar" else "compiling"
                with SolveProgress(loaded.options.max_iterations, loaded.method, mode, starting=starting) as progress:
                    summary = runs.solve_to_directory(
                        loaded,
                        out,
                        rollouts=args.rollouts,
                        seed=args.seed,
                        callback=progress,
                        guess=guess,
                        record=record,
                        rollout_progress=rollout_progress,
                    )
            finally:
                rollout_progress.close()
            startup.remember(loaded.description, progress.start_seconds)
            if str(summary.get("status", "")).startswith("interrupted"):  # the solver kept its best iterate
                print(
                    f"interrupted: the best iterate so far is in {out}/ (`ergodic-sddp plot {out}` draws its figures)",
                    file=sys.stderr,
                )
                return 130
            if summary.get("interrupted"):  # the solve finished; its Monte Carlo did not
                print(f"interrupted: {summary['interrupted']}; the result is in {out}/", file=sys.stderr)
                return 130
            for line in runs.unconverged_warnings(summary, "solver.max_iterations"):
                print(line, file=sys.stderr)
            from .coverage import missed_region, robot_speed

            if "coverage" in summary:
                report, speed = summary["coverage"], robot_speed(loaded.description)
                missed = missed_region(report, loaded.problem.basis.lengths, report.get("mean_speed"), speed)
                if missed:
                    print(f"warning: {missed}", file=sys.stderr)
            if "prediction_warning" in summary.get("monte_carlo", {}):
                print(f"warning: {summary['monte_carlo']['prediction_warning']}", file=sys.stderr)
            from .coverage import horizon_advice

            for line in horizon_advice(loaded.description, Path(args.file).parent):  # with the coverage it explains
                print(f"warning: {line}", file=sys.stderr)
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
    except ValueError as exc:  # ProblemFileError is a ValueError: one line (per broken rule), no traceback
        from .check import report

        report(exc)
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
        raise ValueError(
            f"dir: {folder / MANIFEST} is not a valid manifest (a JSON object naming the folder's "
            f"kind and files); {LOST_MANIFEST}"
        )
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


def main(argv=None, started=None, ending=None) -> int:
    """The CLI: every failure is one line on stderr and a non-zero exit, never a traceback
    (set ERGODIC_SDDP_DEBUG=1 to see the traceback of an unexpected error). Ctrl-C is exit status
    130 and one line saying what it left (:data:`INTERRUPTED_TEXT`). ``started()``, when given, is
    called once the command line is read and before the command does anything (the console
    script's :mod:`ergodic_sddp_entry` then lets Ctrl-C raise KeyboardInterrupt); ``ending(text)``
    once the command has returned, with the line a Ctrl-C from then on prints (:func:`finished_text`)."""
    try:
        return _main(argv, started, ending)
    except KeyboardInterrupt:
        print("interrupted: stopped before the command started; nothing was read or written", file=sys.stderr)
        return 130
    except OSError as exc:  # a folder or file the system refuses: say which and why
        print(printable(f"error: {exc.filename or ''}: {exc.strerror or exc}"), file=sys.stderr)
        return 2
    except Exception as exc:  # the catch-all: anything unforeseen is still one line
        if os.environ.get(DEBUG_ENV):
            raise
        raised = _raised_in_callback(exc)
        if raised:  # the user's own code (a model's host callback) raised inside a compiled program
            print(
                printable(
                    f"error: the problem's model raised while the command ran: {raised}; fix the model "
                    f"(rerun with {DEBUG_ENV}=1 for its traceback)"
                ),
                file=sys.stderr,
            )
            return 2
        text = str(exc).splitlines()[0] if str(exc) else ""
        print(
            f"error: {type(exc).__name__}: {text} (unexpected; rerun with {DEBUG_ENV}=1 for the traceback)",
            file=sys.stderr,
        )
        return 1


def _raised_in_callback(exc: BaseException) -> str | None:
    """``Type: message`` of the exception a Python callback raised inside a compiled program (JAX
    reports it as a JaxRuntimeError whose message ends with that callback's traceback), else None."""
    if type(exc).__name__ != "JaxRuntimeError" or "allback" not in str(exc):
        return None
    import re

    lines = [line for line in str(exc).splitlines() if re.match(r"[A-Za-z_][\w.]*: ", line)]
    return lines[-1].strip() if lines else None


def _quiet_callbacks() -> None:
    """JAX logs a failing callback's traceback before it raises; the one line above says it instead."""
    import logging

    if not os.environ.get(DEBUG_ENV):
        for name in ("jax._src.debugging", "jax._src.callback"):
            logging.getLogger(name).setLevel(logging.CRITICAL)


def _warning_line(message, category, filename, lineno, file=None, line=None) -> None:
    text = str(message).splitlines()[0] if str(message) else category.__name__
    print(f"warning: {text}", file=sys.stderr if file is None else file)


# Commands that compute nothing: they never import JAX (they answer at once).
LIGHT_COMMANDS = ("init", "check")


def _main(argv=None, started=None, ending=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    warnings.showwarning = _warning_line  # a library's warning is one line too
    _quiet_callbacks()
    if args.command == "solve" and not _announced_solve(args):
        return 2
    if args.command not in LIGHT_COMMANDS:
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
        status = _dispatch(parser, args)
        if ending is not None:
            ending(finished_text(args, status))
        return status
    except KeyboardInterrupt:  # Ctrl-C: one line saying what this command leaves behind
        print(interrupted_text(args), file=sys.stderr)
        return 130


def _solve_overrides(args) -> dict:
    """The file's keys that solve's flags set: {"section.key": value}."""
    return {k: v for k, v in (("solver.method", args.method), ("noise.sigma", args.sigma)) if v is not None}


def _announced_solve(args) -> bool:
    """Check solve's problem file (every error, no JAX) and print the solve's first line (the
    compile notice, :mod:`~ergodic_sddp.apps.startup`; in a log too, unless --no-progress); False
    when the file is refused (its errors printed). A refusal only the build finds (a user model's,
    a rule of the library) comes after the notice. The horizon advice comes after the solve,
    beside the coverage it explains."""
    from .check import checked_problem, report
    from .startup import announce

    try:
        description = checked_problem(args.file, _solve_overrides(args))
    except ValueError as exc:
        report(exc)
        return False
    if sys.stderr.isatty() or not args.no_progress:  # a log too: its first line within a second
        announce(description)
    return True


# What a Ctrl-C leaves, per command (a sweep says it itself: it knows whether its folder exists yet;
# a solve stopped while it iterates keeps its best iterate and says so where it writes it).
INTERRUPTED_TEXT = {
    "reproduce": "interrupted: finished cells are kept in {out}/; rerun the same command to resume",
    "solve": "interrupted: solve stopped before its result set was written; any result set {out} held before is unchanged",
    "plot": "interrupted: plot stopped; every figure in {dir} is whole (old or redrawn), the data files are as they were",
    "animate": "interrupted: animate stopped; {dir} is as it was (a GIF is written whole or not at all)",
    "init": "interrupted: init stopped; {file} is written whole or not at all",
}


# What a Ctrl-C after a command succeeded prints (it has returned: nothing it wrote is undone, and the
# process ends with the command's status).
FINISHED_TEXT = {
    "reproduce": "interrupted: reproduce had finished; its results are kept in {out}/",
    "solve": "interrupted: solve had finished; its results are kept in {out}/",
    "sweep": "interrupted: sweep had finished; its results are kept in {out}/",
    "search": "interrupted: search had finished; its results are kept in {out}/",
    "plot": "interrupted: plot had finished; the figures it named are written",
    "animate": "interrupted: animate had finished; the GIF it named is written",
    "init": "interrupted: init had finished; {file} is written",
    "check": "interrupted: check had finished (it writes nothing)",
}


def finished_text(args, status: int) -> str | None:
    """The one line a Ctrl-C prints once the command of ``args`` has returned ``status``; None when it
    failed or was interrupted (its own last line says what it left)."""
    if status != 0 or args.command not in FINISHED_TEXT:
        return None
    return FINISHED_TEXT[args.command].format(out=_out_of(args), file=getattr(args, "file", None))


def _out_of(args):
    """The folder the command of ``args`` writes: --out, else (solve, search) FILE without .toml."""
    fields = vars(args)
    out = fields.get("out")
    if out is None and fields.get("file") is not None:
        out = Path(fields["file"]).with_suffix("")
    return out


def interrupted_text(args) -> str:
    """The one line a Ctrl-C prints for the command of ``args`` (true of what it leaves)."""
    fields = vars(args)
    out = _out_of(args)  # solve and search default to FILE without .toml
    text = INTERRUPTED_TEXT.get(args.command, "interrupted: {command} stopped (Ctrl-C)")
    study = Path(out or "results")
    if args.command == "search":
        text = search_interrupted_text(Path(out), fields.get("trials"))
    if args.command == "reproduce" and not _has_files(study / "cells"):
        text = (
            "interrupted: no cell of the study had finished, its finished solves are kept in {out}/solutions; "
            "rerun the same command to resume"
            if _has_files(study / "solutions")
            else "interrupted: no cell of the study had finished; rerun the same command to start"
        )
    return text.format(out=out, dir=fields.get("dir"), file=fields.get("file"), command=args.command)


def search_interrupted_text(out: Path, trials: int | None = None) -> str:
    """What a stopped search leaves in ``out``, read from its manifest (never raises): what it had
    finished (kept in unfinished/ for the rerun: ``search_unfinished``), and the result set the
    folder held before, or none (the folder is marked incomplete until a search finishes)."""
    from ..io.store import MANIFEST, read_json

    search_run = sys.modules.get("ergodic_sddp.apps.search_run")
    if search_run is not None and out.resolve() in search_run.FINISHED:  # stopped on its way out
        return FINISHED_TEXT["search"]
    try:
        manifest = read_json(out / MANIFEST)
        files = [n for n in manifest["files"] if isinstance(n, str)]
    except (ValueError, OSError, KeyError, TypeError):  # no folder yet, or not one of ours
        manifest, files = None, []
    whole = (
        isinstance(manifest, dict)
        and manifest.get("complete", True) is not False
        and "search.json" in files
        and (out / "search.json").is_file()
    )
    before = "the result set {out} held before is unchanged" if whole else "{out} holds no finished search"
    kept = _search_kept(out, files, trials)
    if not kept:
        return (
            f"interrupted: search stopped before its result set was written; {before}; rerun the same command to start"
        )
    verb = "is" if len(kept) == 1 and kept[0].startswith("the search of") else "are"
    return (
        f"interrupted: search stopped before its result set was written; {' and '.join(kept)} {verb} kept in "
        f"{{out}}/unfinished ({before}); rerun the same command to continue"
    )


def _search_kept(out: Path, files: list, trials: int | None) -> list[str]:
    """The single searches and the trials (from trial 1 on) that ``out/unfinished`` keeps, in words
    (none: an empty list)."""
    import re

    methods = [
        n[len("unfinished/runs/") : -len(".json")]
        for n in files
        if re.fullmatch(r"unfinished/runs/\w+\.json", n) and (out / n).is_file()
    ]
    ends: dict[int, int] = {}
    for n in files:
        match = re.fullmatch(r"unfinished/trials/(\d+)-(\d+)\.npz", n)
        if match and (out / n).is_file():
            ends[int(match.group(1))] = max(ends.get(int(match.group(1)), 0), int(match.group(2)))
    done = 0
    while done in ends and ends[done] > done:
        done = ends[done]
    said = []
    if methods:
        names = sorted(methods)
        said.append(
            f"the search of {names[0]}"
            if len(names) == 1
            else f"the searches of {', '.join(names[:-1])} and {names[-1]}"
        )
    if done:
        said.append(f"{done} of {trials} trials" if trials else f"{done} trials")
    return said


def _has_files(folder: Path) -> bool:
    """Whether ``folder`` is a real folder holding at least one file (never through a link)."""
    return folder.is_dir() and not folder.is_symlink() and any(p.is_file() for p in folder.iterdir())


def _dispatch(parser, args) -> int:
    if args.command == "reproduce":
        return _reproduce(args)
    if args.command == "sweep":
        from . import sweep

        return sweep.main(args)
    if args.command == "search":
        from . import search_run

        return search_run.main(args)
    if args.command == "init":
        return _init(args)
    if args.command == "check":
        from . import check

        return check.main(args)
    if args.command in ("solve", "plot", "animate"):
        return _user_command(args)
    parser.error(f"unknown command {args.command}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
