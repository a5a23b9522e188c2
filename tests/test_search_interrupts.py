"""Ctrl-C during `ergodic-sddp search`: one line saying what is kept, exit 130, and a folder that never
claims a result set it does not hold. The interrupt is raised in-process from a monkeypatched step."""
import json
from pathlib import Path

import pytest

from helpers import run_cli

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def tiny_search(tmp_path, methods=("lawnmower", "greedy")) -> Path:
    """search_one_target.toml cut to seconds: two methods that do not plan, a coarse grid, 8 s of budget."""
    raw = (EXAMPLES / "search_one_target.toml").read_text()
    raw = raw.replace('methods = ["sddp", "ddp", "fixed", "lawnmower", "greedy"]',
                      "methods = [" + ", ".join(f'"{m}"' for m in methods) + "]")
    raw = raw.replace("budget = 80.0", "budget = 8.0").replace("grid = [40, 40]", "grid = [16, 16]")
    path = tmp_path / "s.toml"
    path.write_text(raw.replace("eid_grid = [20, 20]", "eid_grid = [8, 8]"))
    return path


def _manifest(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text())


def _stop(*args, **kwargs):
    raise KeyboardInterrupt


def test_a_search_interrupted_before_its_first_result_leaves_a_folder_marked_incomplete(tmp_path, monkeypatch):
    """Before: `timeout -s INT 20 ergodic-sddp search ...` left a manifest saying complete: true over a
    folder that held only .gitignore (`plot` then said it lacked search.json)."""
    from ergodic_sddp.apps import search_run
    file, out = tiny_search(tmp_path), tmp_path / "o"
    monkeypatch.setattr(search_run, "run", _stop)  # the first method's search
    result = run_cli(["search", str(file), "--out", str(out)])
    assert result.rc == 130 and len(result.text.strip().splitlines()) == 1, result.text
    assert "no finished search" in result.text and "unchanged" not in result.text, result.text
    assert _manifest(out)["complete"] is False
    monkeypatch.undo()
    shown = run_cli(["plot", str(out)])
    assert shown.rc == 2 and len(shown.text.strip().splitlines()) == 1, shown.text
    assert "holds no finished search" in shown.text, shown.text


def test_a_search_interrupted_over_a_finished_one_leaves_that_one_as_it_was(tmp_path, monkeypatch):
    from ergodic_sddp.apps import search_run
    file, out = tiny_search(tmp_path), tmp_path / "o"
    assert run_cli(["search", str(file), "--out", str(out)]).rc == 0
    before = (out / "search.json").read_bytes()
    monkeypatch.setattr(search_run, "run", _stop)
    result = run_cli(["search", str(file), "--out", str(out)])
    assert result.rc == 130 and "the result set" in result.text and "unchanged" in result.text, result.text
    assert _manifest(out)["complete"] is True and (out / "search.json").read_bytes() == before
    monkeypatch.undo()
    assert run_cli(["plot", str(out)]).rc == 0


# The console script running `search` (its work replaced by nothing), then a Ctrl-C once the command has
# returned: from an atexit function (Python's handlers still run), or from a __del__ of a global of
# __main__, which runs while the interpreter tears its modules down, after it has put the signals back
# to the system's defaults.
AFTER_RETURN = """
import atexit, os, signal, sys, time
import ergodic_sddp_entry as entry
from ergodic_sddp.apps import search_run
search_run.run_search = lambda *args, **kwargs: {}

class Late:
    def __del__(self):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(3)

if sys.argv[1] == "teardown":
    late = Late()
status = entry.main(sys.argv[2:])
if sys.argv[1] == "atexit":
    atexit.register(lambda: (os.kill(os.getpid(), signal.SIGINT), time.sleep(3)))
sys.exit(status)
"""


@pytest.mark.parametrize("when", ["atexit", "teardown"])
def test_ctrl_c_after_results_in_is_one_line_saying_where_the_results_are(tmp_path, when):
    """Before: a Ctrl-C after "results in DIR/" ended the process without a word, with exit status 0
    while atexit functions ran, and killed by SIGINT (the shell's 130) while the interpreter tore its
    modules down (about half a second after a search)."""
    import subprocess
    import sys
    file = tiny_search(tmp_path)
    proc = subprocess.run([sys.executable, "-c", AFTER_RETURN, when, "search", str(file), "--out", "o"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert "results in o/" in proc.stdout, (proc.stdout, proc.stderr)
    assert proc.returncode == 0, (proc.returncode, proc.stderr)
    err = proc.stderr.strip().splitlines()
    if when == "atexit":
        assert err and err[-1] == "interrupted: search had finished; its results are kept in o/", proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
