"""Issue 20, item 8: the README's Python runs as it stands (at reduced size), says how to reach the
command after `make setup`, and its architecture table names every module."""
import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
# blocks that need what a test machine does not have: (a text in the block, why)
NOT_RUN = (("SLURMCluster", "needs a Slurm cluster"),)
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


def test_architecture_table_names_every_module():
    table = README[README.index("### Architecture"):]
    table = table[: table.index("\n## ")]
    package = ROOT / "src" / "ergodic_sddp"
    modules = sorted(p.relative_to(package).as_posix() for p in package.rglob("*.py")
                     if not p.name.startswith("_") and "__pycache__" not in p.parts)
    missing = [m for m in modules if f"`{m}`" not in table and f"`{Path(m).name}`" not in table]
    assert not missing, f"README architecture table lacks {missing}"
