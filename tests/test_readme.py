"""The README is short and true, and the documentation site's pages hold the rest: its Python (and
the pages') runs as it stands (at reduced size), it says how to reach the command after `make setup`,
every file it names exists, and the architecture page lists every module under its subpackage."""
import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
PAGES = sorted((ROOT / "docs").glob("*.md"))
README_LIMIT = 12 * 1024  # bytes: what a newcomer reads in five minutes; the rest is on the site
# blocks that need what a test machine does not have: (a text in the block, why)
NOT_RUN = (("SLURMCluster", "needs a Slurm cluster"),
           ("es.search(", "a whole search; tests/test_search.py runs the same calls at a size that takes seconds"))
# the same code, smaller: horizons, rollouts and modes shrink; nothing else changes
REDUCE = ((r"horizon=\d+", "horizon=40"), (r"\(\d{3,}, 1\)", "(40, 1)"), (r"n_rollouts=\d+", "n_rollouts=8"),
          (r"K=\d+", "K=3"), (r"range\(problem\.horizon\)", "range(problem.horizon)"))


def python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def reduced(code: str) -> str:
    for pattern, small in REDUCE:
        code = re.sub(pattern, small, code)
    return code


BLOCKS = [("README.md", i, code) for i, code in enumerate(python_blocks(README))] + \
    [(f"docs/{page.name}", i, code) for page in PAGES for i, code in enumerate(python_blocks(page.read_text()))]


def test_the_readme_is_short_and_has_its_example():
    assert len(README.encode()) <= README_LIMIT, f"README.md is {len(README.encode())} bytes"
    example, = python_blocks(README)
    assert len(example.strip().splitlines()) <= 16 and "es.solve(" in example and "es.simulate(" in example


@pytest.mark.parametrize("where,index,code", BLOCKS, ids=[f"{w}:{i + 1}" for w, i, _ in BLOCKS])
def test_python_block_runs_as_it_stands(where, index, code, tmp_path, monkeypatch):
    for marker, why in NOT_RUN:
        if marker in code:
            pytest.skip(why)
    monkeypatch.chdir(tmp_path)  # files a block writes (sol.npz) land here
    exec(compile(reduced(code), f"{where} python block {index + 1}", "exec"), {"__name__": "__readme__"})


def test_readme_says_how_to_run_the_command_after_setup():
    assert "make setup" in README and "source .venv/bin/activate" in README


def test_every_file_the_readme_names_or_links_exists():
    named = set(re.findall(r"\]\(([^)#]+)\)", README)) | set(re.findall(r"`((?:tests|docs|examples)/[\w./-]+)`", README))
    assert named, "the README links nothing"
    missing = sorted(n for n in named if not n.startswith("http") and not (ROOT / n).exists())
    assert not missing, f"README.md names files that do not exist: {missing}"


def test_the_readme_links_every_page_of_the_site():
    nav = set(re.findall(r":\s*([\w-]+\.md)\s*$", (ROOT / "mkdocs.yml").read_text(), flags=re.M))
    assert nav == {p.name for p in PAGES}, "mkdocs.yml's nav and docs/*.md differ"
    linked = {Path(n).name for n in re.findall(r"\]\(docs/([\w-]+\.md)\)", README)}
    assert nav - {"index.md"} <= linked, f"README.md does not link {sorted(nav - {'index.md'} - linked)}"


def tree_modules(text: str) -> set[str]:
    """``sub/module.py`` for every module line of the architecture page's package tree (``  sub/``
    opens a subpackage, ``    module.py  what it does`` lists a module in it)."""
    tree = text[text.index("```\n") + 4:]
    tree = tree[: tree.index("```")]
    listed, sub = set(), ""
    for line in tree.splitlines():
        name = line.strip().split(" ")[0]
        if line.startswith("  ") and not line.startswith("    ") and name.endswith("/"):
            sub = name
        elif name.endswith(".py") and not name.startswith("_"):  # __init__.py: the package itself
            listed.add(sub + name if line.startswith("    ") else name)
    return listed


def test_architecture_tree_lists_every_module():
    package = ROOT / "src" / "ergodic_sddp"
    modules = {p.relative_to(package).as_posix() for p in package.rglob("*.py")
               if not p.name.startswith("_") and "__pycache__" not in p.parts}
    listed = tree_modules((ROOT / "docs" / "architecture.md").read_text())
    assert not modules - listed, f"docs/architecture.md's tree lacks {sorted(modules - listed)}"
    assert not listed - modules, f"docs/architecture.md's tree lists modules that do not exist: {sorted(listed - modules)}"


NUMBER_WORDS = {"Fifteen": 15, "Sixteen": 16, "Fourteen": 14, "Twelve": 12, "Ten": 10}


def _prose(text: str) -> str:
    """The README without its code blocks and link targets: the text a reader takes as claims."""
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    # a generated block is the committed data's (tests/test_docs_tables.py checks it against them)
    text = re.sub(r"^<!-- generated: (\w+).*?^<!-- end generated: \1 -->", "", text, flags=re.S | re.M)
    return re.sub(r"\]\([^)]*\)", "]", text)


def test_every_number_in_the_readme_is_checked():
    """Each number the README states outside its code is checked here against what it describes, and a
    number this test does not know fails it (a new claim gets its check, or is generated)."""
    import tomllib

    import jax

    import ergodic_sddp  # noqa: F401  (the import is what turns float64 on)

    requires = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["requires-python"]
    checks = {"3.11": requires == ">=3.11" and "Python ≥ 3.11" in README,
              "64": bool(jax.config.read("jax_enable_x64")) and _prose(README).count("64") == _prose(README).count("float64")}
    found = set(re.findall(r"\d+(?:\.\d+)?", _prose(README)))
    assert found <= set(checks), f"numbers in README.md that no test checks: {sorted(found - set(checks))}"
    assert all(checks[n] for n in found), {n: checks[n] for n in found}
    example, = python_blocks(README)
    heading, = re.findall(r"^## (\w+) lines of Python$", README, flags=re.M)
    assert NUMBER_WORDS[heading] == len(example.strip().splitlines()), "the example's heading counts its lines"


def test_the_readme_example_says_its_domain_and_shapes_truly():
    """The comments of the example: the domain's size, and the shapes of x, u and K (run at reduced size)."""
    example, = python_blocks(README)
    sides = re.search(r"FourierBasis\(\[([\d.]+), ([\d.]+)\].*# cosine basis on a (\d+) m x (\d+) m domain", example)
    assert sides and float(sides[1]) == float(sides[3]) and float(sides[2]) == float(sides[4])
    assert "sol.x (N+1, n), sol.u (N, p), sol.K (N, p, n)" in example
    scope: dict = {"__name__": "__readme__"}
    exec(compile(reduced(example), "README.md python block", "exec"), scope)
    problem, sol = scope["problem"], scope["sol"]
    N, n, p = problem.horizon, problem.state_dim, 2  # n: the unicycle's 4 states and the basis's z; p: u1, u2
    assert (sol.x.shape, sol.u.shape, sol.K.shape) == ((N + 1, n), (N, p), (N, p, n))


def test_the_readme_example_is_the_papers_problem():
    """Found by a new user's tryout (issue 34): the example left out the basis's "area" normalization
    that the paper's weights q = 100, qf = 1000 are for, and gave a cost of 15.5 against the paper's
    0.39. Its problem is the study's at sigma_s = 0.5, field for field (the study reproduces the paper)."""
    from ergodic_sddp.apps.study import StudyConfig, build_problem

    example, = python_blocks(README)
    scope: dict = {"__name__": "__readme__"}
    exec(compile(example.split("\nsol = ")[0], "README.md python block", "exec"), scope)
    ours, paper = scope["problem"], build_problem(StudyConfig(), 0.5)
    for field in ("q", "qf", "R", "dt", "horizon", "x0", "boundary"):
        assert np.allclose(getattr(ours, field), getattr(paper, field)), field
    assert (ours.basis.K, ours.basis.normalization) == (paper.basis.K, paper.basis.normalization)
    assert np.allclose(ours.basis.coefficients(ours.density), paper.basis.coefficients(paper.density))


TOML_BLOCKS = [(f"docs/{page.name}", i, code) for page in PAGES
               for i, code in enumerate(re.findall(r"^```toml\n(.*?)^```", page.read_text(), flags=re.S | re.M))]


@pytest.mark.parametrize("where,index,code", TOML_BLOCKS, ids=[f"{w}:{i + 1}" for w, i, _ in TOML_BLOCKS])
def test_a_pages_toml_block_is_the_file_it_shows(where, index, code):
    """A file shown on a page is, key for key, the example the paragraph before it names (the tests
    solve every example at reduced size), and a problem file shown builds as it stands."""
    import tomllib

    from ergodic_sddp.io import problem_file

    raw = tomllib.loads(code)
    text = (ROOT / where).read_text()
    before = text[: text.index(code)].rsplit("\n\n", 2)[-2]  # the paragraph that introduces the block
    named = re.findall(r"`(examples/[\w/]+\.toml)`", before)
    assert named, f"{where}: the paragraph before TOML block {index + 1} names the example it shows"
    assert raw == tomllib.loads((ROOT / named[0]).read_text()), f"{where}: block {index + 1} differs from {named[0]}"
    if "sweep" in raw:
        return
    loaded = problem_file.parse(raw, ROOT / "examples")
    horizon = raw["horizon"]
    assert loaded.problem.horizon == round(horizon["T"] / horizon["dt"])
    assert loaded.method == raw.get("solver", {}).get("method", "sddp")


def test_each_beyond_the_paper_row_is_checked_by_the_test_file_it_names():
    """The README's table says which test checks each feature: that file exists and exercises it
    (calls one of the row's Python names, or uses its command-line section or command)."""
    table = README[README.index("## Beyond the paper"):]
    rows = [line.split("|")[1:-1] for line in table.splitlines()[4:] if line.startswith("| ")]
    assert len(rows) >= 5
    for what, python, command, checked in rows:
        path, = re.findall(r"`(tests/[\w.]+)`", checked)
        text = (ROOT / path).read_text()
        names = {n.split("(")[0].split("=")[0].removeprefix("es.").strip("[]") for n in re.findall(r"`([^`]+)`", python)}
        names |= {c.split()[-1].strip("[]") for c in re.findall(r"`([^`]+)`", command)}
        names.discard("")
        assert any(re.search(rf"\b{re.escape(n)}\b", text) for n in names), f"{path} does not exercise {what.strip()}: {names}"
