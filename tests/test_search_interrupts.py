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
    assert "holds no finished search" in shown.text and "to continue" in shown.text, shown.text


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


def _stop_at_trial(monkeypatch, trial, methods=2):
    """Ctrl-C as the Monte Carlo's trial ``trial`` (0-based) starts (the trials run one at a time)."""
    from ergodic_sddp.target_search import trials
    real, calls = trials.run, []

    def run(*args, **kwargs):
        calls.append(1)
        if len(calls) > trial * methods:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(trials, "run", run)


def _arrays(path):
    import numpy as np
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def _same_arrays(a, b):
    import numpy as np
    one, two = _arrays(a), _arrays(b)
    assert sorted(one) == sorted(two), (sorted(one), sorted(two))
    for key in one:
        np.testing.assert_array_equal(one[key], two[key], err_msg=key)


def test_an_interrupted_monte_carlo_keeps_its_finished_trials_and_a_rerun_continues_from_them(tmp_path, monkeypatch):
    """Before: Ctrl-C during `search --trials N` kept none of the finished trials (nor the single
    searches before them) and a rerun started from zero. Now they are kept in DIR/unfinished, the
    rerun reads them, and its result set is that of a run never interrupted (trials seeded per trial)."""
    file, out, whole = tiny_search(tmp_path), tmp_path / "o", tmp_path / "whole"
    args = ["search", str(file), "--out", str(out), "--trials", "5", "--workers", "1"]
    _stop_at_trial(monkeypatch, 2)
    stopped = run_cli(args)
    assert stopped.rc == 130 and len(stopped.text.strip().splitlines()) == 1, stopped.text
    assert ("the searches of greedy and lawnmower and 2 of 5 trials are kept in " + f"{out}/unfinished"
            in stopped.text and "rerun the same command to continue" in stopped.text), stopped.text
    assert _manifest(out)["complete"] is False and not (out / "search.json").exists()
    assert (out / "unfinished" / "trials" / "000000-000002.npz").is_file()
    monkeypatch.undo()
    refused = run_cli(args[:-1] + ["2"] + ["--trials", "6"])  # other inputs: refused while work is kept
    assert refused.rc == 2 and len(refused.text.strip().splitlines()) == 1, refused.text
    assert "differs in: --trials (5 then, 6 now)" in refused.text and "--force" in refused.text, refused.text
    import contextlib
    import io
    shown = io.StringIO()
    with contextlib.redirect_stdout(shown):
        resumed = run_cli(args[:-1] + ["2"])  # any --workers: a trial's numbers are the same for any
    assert resumed.rc == 0, resumed.text
    assert "lawnmower: " in shown.getvalue() and "(kept from the interrupted search)" in shown.getvalue()
    assert "trials 1 to 2 of 5 kept from the interrupted search" in shown.getvalue(), shown.getvalue()
    assert run_cli(["search", str(file), "--out", str(whole), "--trials", "5"]).rc == 0
    _same_arrays(out / "trials.npz", whole / "trials.npz")
    for m in ("lawnmower", "greedy"):
        _same_arrays(out / "runs" / f"{m}.npz", whole / "runs" / f"{m}.npz")
    resumed_info, whole_info = (json.loads((d / "search.json").read_text()) for d in (out, whole))
    assert resumed_info["monte_carlo"]["rows"] == whole_info["monte_carlo"]["rows"]
    assert resumed_info["monte_carlo"]["kept_trials"] == 2
    assert (out / "table.md").read_text() == (whole / "table.md").read_text()
    manifest = _manifest(out)
    assert manifest["complete"] is True and not [n for n in manifest["files"] + manifest["folders"]
                                                 if n.startswith("unfinished")]
    assert not (out / "unfinished").exists()


def test_a_search_interrupted_between_methods_keeps_the_finished_ones(tmp_path, monkeypatch):
    from ergodic_sddp.apps import search_run
    file, out = tiny_search(tmp_path), tmp_path / "o"
    real, calls = search_run.run, []

    def second_stops(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(search_run, "run", second_stops)
    stopped = run_cli(["search", str(file), "--out", str(out)])
    assert stopped.rc == 130 and "the search of lawnmower is kept in" in stopped.text, stopped.text
    assert _manifest(out)["complete"] is False
    monkeypatch.undo()
    (file.parent / "edited.toml").write_text(file.read_text().replace("budget = 8.0", "budget = 6.0"))
    edited = ["search", str(file.parent / "edited.toml"), "--out", str(out)]
    refused = run_cli(edited)
    assert refused.rc == 2 and "differs in: search.budget" in refused.text, refused.text
    assert (out / "unfinished" / "runs" / "lawnmower.npz").is_file()  # nothing was touched
    assert run_cli(edited + ["--force"]).rc == 0
    info = json.loads((out / "search.json").read_text())
    assert info["budget_seconds"] == 6.0 and not (out / "unfinished").exists()


def test_trials_are_written_as_they_finish_and_a_damaged_file_is_run_again(tmp_path, monkeypatch):
    """Trials are written every CHUNK_SECONDS while the Monte Carlo runs (here after each one), so a
    process ended without a word (SIGKILL, the console script's watchdog) keeps them too."""
    from ergodic_sddp.apps import search_unfinished
    file, out = tiny_search(tmp_path), tmp_path / "o"
    args = ["search", str(file), "--out", str(out), "--trials", "4", "--workers", "1"]
    monkeypatch.setattr(search_unfinished, "CHUNK_SECONDS", 0.0)
    _stop_at_trial(monkeypatch, 3)
    assert run_cli(args).rc == 130
    kept = sorted(p.name for p in (out / "unfinished" / "trials").iterdir())
    assert kept == ["000000-000001.npz", "000001-000002.npz", "000002-000003.npz"], kept
    (out / "unfinished" / "trials" / "000001-000002.npz").write_bytes(b"damaged")
    monkeypatch.undo()
    import contextlib
    import io
    shown = io.StringIO()
    with contextlib.redirect_stdout(shown):
        assert run_cli(args).rc == 0
    assert "000001-000002.npz: damaged" in shown.getvalue() and "trials 1 to 1 of 4 kept" in shown.getvalue()
    assert json.loads((out / "search.json").read_text())["monte_carlo"]["kept_trials"] == 1


def test_a_changed_map_picture_is_a_changed_input(tmp_path):
    """The resume compares the content of the files a search file reads, not only its keys: a map
    redrawn under the same name would otherwise mix trials of two maps."""
    from types import SimpleNamespace

    from ergodic_sddp.apps.search_unfinished import differences, inputs

    (tmp_path / "map.png").write_bytes(b"first picture")
    spec = SimpleNamespace(raw={"density": {"type": "image", "file": "map.png"}}, path=tmp_path / "s.toml")
    before = inputs(spec, 4)
    (tmp_path / "map.png").write_bytes(b"another picture")
    after = inputs(spec, 4)
    assert differences(before, after) == ["the content of a file it reads (an information map, a user model)"]
    assert differences(after, inputs(spec, 4)) == []
