"""The README's Python runs as it stands (at reduced size), it says how to reach the command after
`make setup`, and its architecture tree lists every module under its subpackage."""
import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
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


BLOCKS = python_blocks(README)


def test_the_readme_has_python_blocks():
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_python_block_runs_as_it_stands(index, tmp_path, monkeypatch):
    code = BLOCKS[index]
    for marker, why in NOT_RUN:
        if marker in code:
            pytest.skip(why)
    monkeypatch.chdir(tmp_path)  # files a block writes (sol.npz) land here
    exec(compile(reduced(code), f"README.md python block {index + 1}", "exec"), {"__name__": "__readme__"})


def test_readme_says_how_to_run_the_command_after_setup():
    assert "make setup" in README and "source .venv/bin/activate" in README


def tree_modules(text: str) -> set[str]:
    """``sub/module.py`` for every module line of the README's package tree (``  sub/`` opens a
    subpackage, ``    module.py  what it does`` lists a module in it)."""
    tree = text[text.index("### Architecture"):]
    tree = tree[tree.index("```\n") + 4:]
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
    listed = tree_modules(README)
    assert not modules - listed, f"README architecture tree lacks {sorted(modules - listed)}"
    assert not listed - modules, f"README architecture tree lists modules that do not exist: {sorted(listed - modules)}"
