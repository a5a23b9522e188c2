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
from ..io.images import unreadable
from ..io.problem_description import control_weight, read_sections, read_toml
from ..io.problem_schema import ProblemFileError, err, raise_all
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
    raise_all(errors + list(_sizes_errors(sections, Path(path).parent)))
    return sections.description()


def _sizes_errors(d, base: Path):
    """The errors the build would raise that a built-in model's table (sizes), numpy and the file
    system show already: x0's length, R's shape, the limits' and the guess's lengths, a covariance
    that is not positive definite, a map file that cannot be read. ``d``: the sections that could
    be read (``problem_description.Sections``; None where broken), so that these errors come
    together with the others of the file."""
    if d.density is not None:
        if d.density.type == "image" and (problem := unreadable((base / d.density.file).expanduser())) is not None:
            yield err("density.file", problem)
        yield from _covariance_errors(d.density)
    if d.models is None or d.team or d.models[0].is_user_model:
        return
    model = d.models[0]
    _, n_state, n_control, _ = MODEL_SHAPES[model.model]
    n_state, n_control = n_state(model.params), n_control(model.params)
    if d.x0 is not None and d.x0.size != n_state:
        yield err("initial.x0", f"expected {n_state} numbers (the state of {model.model}), got {d.x0.size}")
    if d.cost is not None:
        try:
            control_weight(d.cost, n_control)
        except ProblemFileError as exc:
            yield exc
    if d.limits is not None and (d.limits[0].size != n_control or d.limits[1].size != n_control):
        yield err("limits", f"lower and upper need {n_control} entries (one per input)")
    guess = None if d.solver is None else d.solver[2]
    if guess is not None and guess.size != n_control:
        yield err("solver.guess", f"expected {n_control} numbers (one per input), got {guess.size}")


def _covariance_errors(density):
    """The solve's own rules of a Gaussian (density.cov symmetric positive definite) or a mixture
    (weights, means and covariances: core.checks.mixture_arrays), in numpy."""
    try:
        if density.type == "gaussian" and density.cov is not None:
            checks.spd_matrix(density.cov, "cov")
        elif density.type == "mixture" and all(v is not None for v in (density.weights, density.means, density.covs)):
            checks.mixture_arrays(density.weights, density.means, density.covs)
    except (TypeError, ValueError) as exc:
        name, _, why = str(exc).partition(": ")
        yield err(f"density.{name}", why)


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
