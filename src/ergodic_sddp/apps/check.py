"""``ergodic-sddp check FILE``: a problem, sweep or search file checked without solving it.

Every broken rule is reported at once, one line each naming the key (an unknown key with the
closest known one); then advice that is no error (a horizon short for the map, ``apps.coverage``).
A problem or sweep file is checked without importing JAX, so the answer comes at once; solve runs
the same checks (:func:`checked_problem`) before it imports anything slow, and sweep and search
run them when they read their file. What only the build can check (a user model's sizes, the
library's rules that need the built map or model) is left to the solve; the covariance's
definiteness, the guess's length and an x0 outside the domain (a warning) are checked here too.
"""

from __future__ import annotations

import sys
from pathlib import Path


from ..core import checks
from ..io.problem_description import build_errors, read_sections, read_toml
from ..io.problem_schema import raise_all
from ..problems.model_shapes import MODEL_SHAPES

SEARCH_SECTIONS = ("sensor", "targets", "search")  # a file with one of them is a search file


def file_kind(raw: dict) -> str:
    """ "sweep" (it names a base problem), "search" (it has a search section) or "problem"."""
    if "base" in raw or "sweep" in raw:
        return "sweep"
    return "search" if any(s in raw for s in SEARCH_SECTIONS) else "problem"


def errors_of(exc: Exception) -> list[str]:
    """The lines of a refusal: one per broken rule."""
    many = getattr(exc, "errors", None)  # ProblemFileErrors, sweep_file.SweepFileErrors: a list
    return [str(e) for e in many] if isinstance(many, list) else str(exc).splitlines() or [str(exc)]


def checked_problem(path: Path, overrides: dict | None = None):
    """The checked description of the problem file ``path`` (``overrides``: {"section.key": value}
    as solve's --method and --sigma set them), with what a built-in model's sizes and the map's
    file allow to check before the build; raises every broken rule at once."""
    raw = read_toml(path)
    for dotted, value in (overrides or {}).items():
        section, _, key = dotted.partition(".")
        raw.setdefault(section, {})[key] = value
    sections, errors = read_sections(raw)
    raise_all(errors + list(build_errors(sections, Path(path).parent)))
    return sections.description()


def outside_domain(d) -> str | None:
    """The warning line of an x0 that puts a built-in model's sensor outside the domain (the
    solve's OutsideDomainWarning, core.checks.outside_domain, in the file's terms), or None."""
    if d.team or d.models[0].is_user_model:
        return None
    model = d.models[0]
    explored = model.explored or MODEL_SHAPES[model.model][3](model.params)
    if len(explored) != len(d.domain.lengths) or max(explored) >= d.x0.size:
        return None
    text = checks.outside_domain(d.x0, tuple(explored), d.domain.lengths)
    return None if text is None else "initial." + text


def check_file(path: Path) -> tuple[str, list[str]]:
    """(kind of file, advice lines) of a file that passes; a ValueError lists what does not."""
    raw = read_toml(path)
    kind = file_kind(raw)
    if kind == "sweep":
        from ..io import sweep_file

        sweep_file.load(path, build=False)
        return kind, []
    if kind == "search":
        from ..io.search_file import describe_search

        describe_search(raw)
        return kind, []
    from .coverage import horizon_advice

    description = checked_problem(path)
    outside = outside_domain(description)
    return kind, ([outside] if outside else []) + horizon_advice(description, Path(path).parent)


def report(exc: Exception, stream=None) -> None:
    """Print a refusal as one ``error:`` line per broken rule."""
    for line in errors_of(exc):
        print(f"error: {line}", file=stream or sys.stderr)


def main(args) -> int:
    try:
        kind, advice = check_file(args.file)
    except ValueError as exc:
        report(exc)
        count = len(errors_of(exc))
        print(f"{args.file}: {count} error{'s' if count != 1 else ''}", file=sys.stderr)
        return 2
    for line in advice:
        print(f"warning: {line}", file=sys.stderr)
    print(
        f"{args.file}: a valid {kind} file"
        + (f" ({len(advice)} warning{'s' if len(advice) != 1 else ''})" if advice else "")
    )
    return 0
