"""What the repository tells its users: the decisions document ships with it and is the one cited,
and the documentation site builds from its pages."""
import ast
import dataclasses
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_code_readme_and_site_cite_the_shipped_decisions_document():
    decisions = (ROOT / "docs" / "decisions.md").read_text()
    pages = [p for p in sorted((ROOT / "docs").glob("*.md")) if p.name != "decisions.md"]
    sources = [ROOT / "README.md", *pages, *sorted((ROOT / "src" / "ergodic_sddp").rglob("*.py"))]
    for path in sources:
        assert "paper-notes" not in path.read_text(), f"{path.name} cites a file users do not have"
    headings = {h.strip().lower() for h in re.findall(r"^#{2,3} (.+)$", decisions, flags=re.M)}
    cited = set()
    for path in sources:
        cited |= {" ".join(m.lower().split()) for m in re.findall(r'decisions\.md, "([^"]+)"', path.read_text())}
    assert cited, "no section of docs/decisions.md is cited by name"
    for name in cited:
        assert any(h.startswith(name) for h in headings), f'docs/decisions.md has no section "{name}"'


PACKAGE = ROOT / "src" / "ergodic_sddp"
# A measurement in a docstring: a date, a session of work, a time in seconds or milliseconds, a speed-up.
# (A duration that is a setting is written in words: "timeout in seconds".)
MEASUREMENT = re.compile(r"\b20\d\d-\d\d-\d\d\b|\bsession\b|\b\d+(\.\d+)? ?(s|ms|µs)\b(?![_(=])|\b\d+(\.\d+)?x (as|faster)")
# Modules whose docstrings still hold measurements, each to leave this list once they are rewritten
# (the solver is being rewritten in issue 31; its docstrings follow it).
MEASUREMENTS_PENDING: set[str] = set()
# Modules whose public docstrings do not yet list every argument and what they raise: the solver
# (rewritten in issue 31), the problem classes and the compile cache (being edited in issue 34).
REFERENCE_PENDING = ("ergodic_sddp.solver.", "ergodic_sddp.problems.problem", "ergodic_sddp.core.compile_cache")


def _docstrings(path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            text = ast.get_docstring(node, clean=False)
            if text:
                yield node.body[0].lineno, text


def test_docstrings_are_reference_text_without_measurements():
    """What a function does, its shapes, units and errors: the API reference is built from them. The
    numbers that justified a choice, with their dates, are on the site's pages (decisions, benchmark
    history), where they can be dated and rerun."""
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        name = path.relative_to(PACKAGE).as_posix()
        if name not in MEASUREMENTS_PENDING:
            found += [f"{name}:{line + text[: m.start()].count(chr(10))}: {m.group(0)!r}"
                      for line, text in _docstrings(path) for m in MEASUREMENT.finditer(text)]
    assert not found, "measurements in docstrings (move them to a docs/ page): " + "; ".join(found)


def _documented(doc: str, section: str) -> set[str]:
    """The names a Google-style section (``Args:``, ``Attributes:``) of ``doc`` documents; an entry
    may name several (``n_rollouts, seed: ...``)."""
    parts = re.split(rf"^{section}:\n", doc, flags=re.M)
    if len(parts) < 2:
        return set()
    body = re.split(r"\n(?=\S)", parts[1])[0]
    entries = re.findall(r"^ {4}(\w+(?:, \w+)*)(?: \([^)]*\))?:", body, flags=re.M)
    return {name for entry in entries for name in entry.split(", ")}


def test_the_public_api_documents_every_argument_and_what_it_raises():
    """The API reference is these docstrings: each public function and each class a user builds lists
    every argument (under Args:, or Attributes: for a computed field) and says what it raises; each
    result the library builds lists its fields under Attributes:."""
    import inspect

    import ergodic_sddp as es

    lacking = []
    for name in sorted(es.__all__):
        obj = getattr(es, name)
        if inspect.ismodule(obj) or obj.__module__.startswith(REFERENCE_PENDING):
            continue
        doc = inspect.getdoc(obj) or ""
        if inspect.isclass(obj) and "Args:" not in doc:  # a result the library builds: its fields are attributes
            fields = [f.name for f in dataclasses.fields(obj)] if dataclasses.is_dataclass(obj) else []
            missing = [f for f in fields if f not in _documented(doc, "Attributes")]
            lacking += [f"{name}: no Attributes entry for {missing}"] if missing else []
            continue
        params = [p.name for p in inspect.signature(obj).parameters.values() if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
        missing = [p for p in params if p not in _documented(doc, "Args") | _documented(doc, "Attributes")]
        if missing:
            lacking.append(f"{name}: no Args entry for {missing}")
        if params and "Raises:" not in doc:
            lacking.append(f"{name}: no Raises: section")
    assert not lacking, lacking


def test_the_code_cites_pages_and_sections_that_exist():
    """A comment or docstring that sends the reader to a page's section ('docs/decisions.md, "Leaving
    the domain"') names a page the repository has and a heading (or a bold paragraph opening) of it. BENCHMARKS.md is today's
    table only: the sessions of past attempts are sections of docs/benchmarks-history.md."""
    cite = re.compile(r'\b((?:docs/)?[A-Za-z_-]+\.md),? "([^"]+)"')
    missing = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for page, section in cite.findall(path.read_text()):
            where = ROOT / page if (ROOT / page).exists() or page.startswith("docs/") else ROOT / "docs" / page
            if not where.exists():
                missing.append(f"{path.name}: {page} does not exist")
                continue
            # a section: a heading, or a paragraph's bold opening ("**Weights that cover your map.** ...")
            titles = re.findall(r"^#+ (.+)$|^\*\*(.+?)\*\*", where.read_text(), flags=re.M)
            headings = [" ".join((h or b).lower().split()) for h, b in titles]
            want = " ".join(section.replace("#", " ").lower().split())  # a citation may wrap across comment lines
            if not any(h.startswith(want) for h in headings):
                missing.append(f'{path.name}: {page} has no section "{section}"')
    assert not missing, missing


def test_the_api_reference_shows_roles_as_links_or_code():
    """mkdocstrings renders docstrings as Markdown, where ``:class:`Solution``` stays as written: the
    Griffe extension of mkdocs.yml (tools/griffe_roles.py) links the names the API page renders and
    writes the others as code."""
    from tools.griffe_roles import api_names, convert

    linked = api_names()
    assert {"solve", "Solution", "simulate", "ErgodicProblem"} <= linked
    assert convert("a :class:`~ergodic_sddp.Solution` and :func:`solve`", linked) == \
        "a [`Solution`][ergodic_sddp.Solution] and [`solve`][ergodic_sddp.solve]"
    assert convert(":func:`~ergodic_sddp.core.compile_cache.enable_compile_cache`", linked) == "`enable_compile_cache`"
    assert convert(":mod:`ergodic_sddp.io.sweep_records` :meth:`Solution.save` :data:`OPTIONS`", linked) == \
        "`ergodic_sddp.io.sweep_records` `Solution.save` `OPTIONS`"
    assert convert(":py:func:`batch_shape()`", linked) == "`batch_shape()`"
    assert "tools/griffe_roles.py:ReSTRoles" in (ROOT / "mkdocs.yml").read_text()
    every = "".join(text for path in sorted(PACKAGE.rglob("*.py")) for _, text in _docstrings(path))
    assert not re.search(r":\w+:`", convert(every, linked)), "a role the extension does not rewrite"


def test_the_pages_name_modules_that_exist():
    """A page that names a module by its path (`target_search/sensors.py`, `core/checks.py`,
    `tests/test_sweep.py`) names one the repository has, under its root or the package (the history
    page names the files of its day, and is left as it was)."""
    missing = []
    for page in sorted((ROOT / "docs").glob("*.md")):
        if page.name == "benchmarks-history.md":
            continue
        for path in sorted(set(re.findall(r"`((?:[\w-]+/)+[\w-]+\.py)`", page.read_text()))):
            if not any((base / path).exists() for base in (ROOT, PACKAGE, ROOT / "src")):
                missing.append(f"{page.name}: {path}")
    assert not missing, missing
