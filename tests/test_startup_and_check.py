"""Issue 34: the first hour of a new user: an answer within a second (no JAX for --help, init and
check; the solve's first line before JAX is imported; progress on any terminal), and `check` that
reports every error of a file at once, each naming the key."""
import io
import os
import pty
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from helpers import tiny_problem_file, toml_text

from ergodic_sddp.apps import check, progress, startup
from ergodic_sddp.io.init_template import EXAMPLE
from ergodic_sddp.io.problem_description import describe
from ergodic_sddp.io.problem_file import read_toml

SRC = str(Path(__file__).resolve().parents[1] / "src")
COMMANDS = ["reproduce", "solve", "init", "check", "plot", "animate", "sweep", "search"]

# Runs the CLI in a fresh interpreter and says on stderr when JAX is first imported, so that the
# order of the command's lines and JAX's import can be read from one stream.
WATCH_JAX = textwrap.dedent("""
    import importlib.abc, sys
    class Watch(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "jax":
                sys.stderr.write("<jax imported>\\n"); sys.stderr.flush(); sys.meta_path.remove(self)
    sys.meta_path.insert(0, Watch())
    from ergodic_sddp_entry import main
    sys.exit(main(sys.argv[1:]))
""")


def _run(args, cwd, env=None, timeout=300):
    env = {**os.environ, "PYTHONPATH": SRC, **(env or {})}
    return subprocess.run([sys.executable, "-c", WATCH_JAX, *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.parametrize("argv", [["--help"]] + [[c, "--help"] for c in COMMANDS], ids=" ".join)
def test_help_imports_no_jax(argv, tmp_path):
    """Found by trying it (issue 34): every --help imported JAX (3 s of CPU, 13-39 s on a busy machine)."""
    result = _run(argv, tmp_path)
    assert result.returncode == 0 and "usage: ergodic-sddp" in result.stdout, result.stderr
    assert "<jax imported>" not in result.stderr


def test_init_and_check_import_no_jax(tmp_path):
    made = _run(["init", "problem.toml"], tmp_path)
    assert made.returncode == 0 and (tmp_path / "problem.toml").read_text() == EXAMPLE
    checked = _run(["check", "problem.toml"], tmp_path)
    assert checked.returncode == 0 and "a valid problem file" in checked.stdout, checked.stderr
    assert "<jax imported>" not in made.stderr + checked.stderr


def test_init_names_the_file_it_wrote_and_says_it_is_not_the_study(tmp_path, capsys):
    """Found by a new user's tryout (issue 34): the header said `solve problem.toml` whatever the
    file's name, and `init --help` called it "the paper's problem" (its balanced weights and
    orthonormal basis give a cost of 10.7, not the study's 0.39)."""
    from ergodic_sddp.apps.cli import main

    assert main(["init", str(tmp_path / "mine.toml")]) == 0
    header = (tmp_path / "mine.toml").read_text().splitlines()[:3]
    assert f"#     ergodic-sddp solve {tmp_path / 'mine.toml'} --out solution/ --rollouts 200" in header
    assert "not the study's numbers" in " ".join(header)


def test_help_costs_under_half_a_second_of_cpu(tmp_path):
    """The bound of the issue (0.5 s of CPU); importing JAX alone costs over a second. The least of
    three runs: a machine shared with other work inflates a run's CPU time (caches, clock)."""
    import resource

    def cpu() -> float:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        subprocess.run([sys.executable, "-c", "from ergodic_sddp_entry import main; main(['solve', '--help'])"],
                       cwd=tmp_path, env={**os.environ, "PYTHONPATH": SRC}, capture_output=True, check=True)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)

    least = min(cpu() for _ in range(3))
    assert least <= 0.5, f"solve --help took {least:.2f} s of CPU"


def test_search_help_has_no_docstring_markup(tmp_path):
    result = _run(["search", "--help"], tmp_path)
    assert "[sensor]" in result.stdout and "``" not in result.stdout and ":class:" not in result.stdout


def _run_on_a_terminal(args, cwd, env):
    """(exit status, stderr) of the CLI with stderr on a pseudo-terminal (as a user's shell has it)."""
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-c", WATCH_JAX, *args], cwd=cwd, stdout=subprocess.PIPE, stderr=slave,
                            env={**os.environ, "PYTHONPATH": SRC, **env})
    os.close(slave)
    chunks = []
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        chunks.append(chunk)
    os.close(master)
    return proc.wait(timeout=300), b"".join(chunks).decode().replace("\r\n", "\n")


def test_the_solve_says_it_compiles_before_jax_is_imported(tmp_path):
    """Found by trying it (issue 34): `solve` printed nothing for 90 s. Its first line comes before
    JAX's import (which alone takes over a second); a file the build refuses still shows the order."""
    # a model module that cannot be imported: refused by the build, after the line
    text = EXAMPLE.replace('model = "unicycle"', 'model = "no_such_module_34:car"\nstate_dim = 4\ncontrol_dim = 2\n'
                           'explored = [0, 1]')
    (tmp_path / "p.toml").write_text(text)
    rc, err = _run_on_a_terminal(["solve", "p.toml"], tmp_path, {"ERGODIC_SDDP_CACHE": str(tmp_path / "cache")})
    lines = err.splitlines()
    assert rc == 2 and lines[0].startswith("compiling the solver for these shapes — first time on this machine, "
                                           "about "), err
    assert lines[1] == "<jax imported>" and lines[-1].startswith("error: dynamics.model: cannot import"), err


def test_a_noted_shape_is_announced_as_cached_and_another_shape_compiles(tmp_path, monkeypatch):
    monkeypatch.setenv("ERGODIC_SDDP_CACHE", str(tmp_path / "cache"))
    (tmp_path / "p.toml").write_text(EXAMPLE)
    paper = describe(read_toml(tmp_path / "p.toml"))
    longer = describe(read_toml(tmp_path / "p.toml") | {"horizon": {"T": 20.0, "dt": 0.01}})
    assert startup.first_line(paper).startswith("compiling") and startup.bar_state(paper) == "compiling"
    startup.remember(paper, 7.4)
    assert "cached" in startup.first_line(paper)
    # found by a new user's tryout (issue 34): with the solver compiled before, the bar still read "compiling"
    assert startup.bar_state(paper) == "starting (compiled before)" and startup.bar_state(longer) == "compiling"
    assert startup.first_line(longer) == ("compiling the solver for these shapes — first time on this machine, "
                                          "about 7 s")  # this machine's noted time, not the default


def test_the_compile_notice_says_when_the_cache_is_off(tmp_path, monkeypatch):
    monkeypatch.setenv("ERGODIC_SDDP_CACHE", "off")
    (tmp_path / "p.toml").write_text(EXAMPLE)
    paper = describe(read_toml(tmp_path / "p.toml"))
    startup.remember(paper, 3.0)  # nowhere to note it
    assert "the compile cache is off" in startup.first_line(paper)


class _Record:
    def __init__(self, i):
        self.iteration, self.cost, self.merit, self.step, self.regularization, self.accepted = i, 1.0, 1.0, 1.0, 0.0, True


def _read_all(fd, wait=0.5) -> str:
    """Everything written to the pty so far (one read may return only the first of several writes)."""
    import select
    chunks = []
    while select.select([fd], [], [], wait)[0]:
        chunks.append(os.read(fd, 4096))
    return b"".join(chunks).decode()


def test_the_bar_draws_on_a_terminal_that_reports_no_size():
    """Found by trying it (issue 34): on a pseudo-terminal of size 0 x 0 tqdm drew nothing (0 columns,
    and every bar below row 0 hidden), so a solve looked silent."""
    master, slave = pty.openpty()
    with os.fdopen(slave, "w") as stream:
        assert os.get_terminal_size(stream.fileno()).columns == 0  # a fresh pty reports no size
        with progress.SolveProgress(10, "sddp", "bar", stream=stream) as bar:
            bar(_Record(3))
            bar.bar.refresh()
            stream.flush()
            shown = _read_all(master)
    os.close(master)
    assert "3/10" in shown and "sddp" in shown


def test_the_bars_rate_and_time_left_leave_out_the_compilation(monkeypatch):
    """Found by a new user's tryout (issue 34): after 14 s of compilation the bar's first line read
    "1/1000 [00:14<3:56:04, 14.18s/it]": the compilation counted as the first iteration's time."""
    clock = [100.0]
    import tqdm.std

    monkeypatch.setattr(tqdm.std, "time", lambda: clock[0])
    stream = io.StringIO()
    with progress.SolveProgress(100, "sddp", "bar", stream=stream) as bar:
        bar.bar._time = lambda: clock[0]
        clock[0] = 114.0  # 14 s of compilation
        bar(_Record(1))
        clock[0] = 115.0  # then 4 iterations in 1 s
        bar(_Record(5))
        rate = bar.bar.format_dict["rate"] or bar.bar.n / (clock[0] - bar.bar.start_t)
        elapsed = clock[0] - bar.bar.start_t
    assert elapsed == pytest.approx(1.0) and rate > 2.0, (elapsed, rate)


def test_a_log_gets_the_first_iteration_then_a_line_now_and_then(capsys, monkeypatch):
    clock = iter([0.0, 1.0, 2.0, 3.0, 20.0])
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    p = progress.SolveProgress(100, "sddp", "log", stream=sys.stderr)  # t = 0
    for i in (1, 2, 3, 4):  # at t = 1, 2, 3, 20: logged at 1 (the first) and 20 (LOG_SECONDS later)
        p(_Record(i))
    lines = capsys.readouterr().err.splitlines()
    assert [line.split()[1] for line in lines] == ["1", "4"] and p.start_seconds == 1.0


def test_a_long_monte_carlo_says_how_far_it_is_and_how_long_is_left(capsys, monkeypatch):
    """solve --rollouts 1000000 ran minutes without a word; a log now gets a line every LOG_SECONDS
    with the rollouts done and the time left (batches may finish out of order: the largest counts)."""
    clock = iter([0.0, 0.0, 10.0, 12.0, 13.0, 30.0])
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    p = progress.CountProgress("Monte Carlo", "rollout", "log", stream=sys.stderr)  # t = 0
    p(1000, 100_000)  # t = 10: the first batch, compilation included: no rate yet
    p(3000, 100_000)  # t = 12: too soon after the last line
    p(2000, 100_000)  # t = 13: an earlier batch finishing late
    p(9000, 100_000)  # t = 30: 8000 in the 20 s after the first batch, 91 000 left: about 228 s
    lines = capsys.readouterr().err.splitlines()
    assert lines == ["Monte Carlo: 1000 of 100000 rollouts (10 s)",
                     "Monte Carlo: 9000 of 100000 rollouts (30 s; about 228 s left)"], lines


# --- check ------------------------------------------------------------------------------------
def test_a_log_gets_the_compile_notice_first(tmp_path, capsys, monkeypatch):
    """Found by new users' tryouts (issue 34): piped into a log, solve was silent for 15 s on an empty
    cache (the notice went to terminals only); then, with the notice 2 s after the build, for 4-6 s.
    A log gets it first, as a terminal does, before JAX is imported."""
    from ergodic_sddp.apps.cli import main
    from ergodic_sddp.io import problem_file

    built = problem_file.load

    def solve_then(*args, **kwargs):  # the notice is out before the problem is built
        assert "compiling the solver" in capsys.readouterr().err
        return built(*args, **kwargs)

    monkeypatch.setattr(problem_file, "load", solve_then)
    monkeypatch.setenv("ERGODIC_SDDP_CACHE", str(tmp_path / "cache"))
    (tmp_path / "p.toml").write_text(tiny_problem_file(max_iterations=1))
    assert main(["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "o"), "--rollouts", "0"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("iter    1 "), err  # after the notice, which solve_then read


def test_check_reports_every_error_at_once_with_the_closest_key(tmp_path, capsys):
    """Found by trying it (issue 34): a typo cost a full start-up, one error at a time, and an
    unknown key got no "did you mean"."""
    text = (EXAMPLE.replace("lengths = [10.0, 10.0]", "lenghts = [10.0, 10.0]").replace("[noise]", "[nosie]")
            .replace('model = "unicycle"', 'model = "unicycel"').replace("T = 10.0", 'T = "10"'))
    (tmp_path / "bad.toml").write_text(text)
    assert check.main(type("Args", (), {"file": tmp_path / "bad.toml"})) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [
        "error: domain.lenghts: unknown key; did you mean 'lengths'? (allowed: lengths, K, weights, normalization)",
        "error: nosie: unknown section; did you mean 'noise'? (allowed: domain, density, dynamics, noise, cost, "
        "horizon, initial, solver, limits, receding)",
        "error: horizon.T: expected float, got str ('10')",
        'error: dynamics.model: must be one of unicycle, single_integrator, double_integrator, diff_drive or '
        '"module:function", got \'unicycel\'',
        f"{tmp_path / 'bad.toml'}: 4 errors"]


def test_check_reports_sizes_and_a_missing_map_with_its_resolved_path(tmp_path, capsys):
    """Found by trying it (issue 34): a missing picture said "cannot read two_blob.png does not exist",
    and R = [a, b, c] for a 2-input robot "got shape (3, 3)"."""
    tables = {"domain": {"lengths": [20.0, 10.0], "K": 8}, "density": {"type": "image", "file": "two_blob.png"},
              "dynamics": {"model": "diff_drive"}, "cost": {"R": [0.1, 0.1, 0.1]}, "horizon": {"T": 30.0, "dt": 0.05},
              "initial": {"x0": [1.0, 1.0, 0.0, 0.0]}}
    (tmp_path / "maps").mkdir()
    (tmp_path / "maps" / "p.toml").write_text(toml_text(tables))
    assert check.main(type("Args", (), {"file": tmp_path / "maps" / "p.toml"})) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[:3] == [
        f"error: density.file: cannot read two_blob.png: there is no file {tmp_path / 'maps' / 'two_blob.png'} "
        "(a relative path starts from the problem file's folder)",
        "error: initial.x0: expected 3 numbers (the state of diff_drive), got 4",
        "error: cost.R: this robot has 2 inputs, so R takes 2 numbers (one weight per input, e.g. R = [0.1, 0.1]) "
        "or a 2 x 2 matrix; got 3 numbers"]


def test_check_refuses_what_solve_refuses_and_warns_what_solve_warns(tmp_path, capsys):
    """Found by a new user's tryout (issue 34): a covariance that is not positive definite crashed
    check with a ZeroDivisionError (the horizon advice divided by its zero width), a guess of the
    wrong size and an x0 outside the domain passed check, and solve then refused or warned."""
    bad = (EXAMPLE.replace("cov = [[0.25, 0.0], [0.0, 0.25]]", "cov = [[0.25, 0.3], [0.3, 0.25]]")
           .replace("guess = [0.05, 0.1]", "guess = [0.05]"))
    assert bad.count("[0.3, 0.25]") == 1 and "guess = [0.05] " in bad
    (tmp_path / "bad.toml").write_text(bad)
    assert check.main(type("Args", (), {"file": tmp_path / "bad.toml"})) == 2
    assert capsys.readouterr().err.splitlines() == [
        "error: density.cov: must be symmetric positive definite (smallest eigenvalue <= 0)",
        "error: solver.guess: expected 2 numbers (one per input), got 1",
        f"{tmp_path / 'bad.toml'}: 2 errors"]
    x0 = next(line for line in EXAMPLE.splitlines() if line.startswith("x0 = ["))
    (tmp_path / "out.toml").write_text(EXAMPLE.replace(x0, "x0 = [80.0, 8.0, 0.0, 0.0]"))
    assert check.main(type("Args", (), {"file": tmp_path / "out.toml"})) == 0
    assert capsys.readouterr().err.splitlines()[0] == (
        "warning: initial.x0: puts the sensor at [80.0, 8.0], outside the domain [0, L] with L = [10.0, 10.0]; "
        "the solve may stop where it starts (its coverage counts only time inside): start it inside")


def test_a_misspelt_key_hides_no_other_rule_of_the_file(tmp_path, capsys):
    """Found by a new user's tryout (issue 34): with the typos cost.bondary and
    solver.max_iteration, an R of three numbers for a 2-input robot was reported only once the
    typos were fixed; an x0 of three numbers only once the other sections' errors were."""
    R_line = next(line for line in EXAMPLE.splitlines() if line.startswith("R = "))
    bad = (EXAMPLE.replace(R_line, "R = [0.1, 0.1, 0.1]\nbondary = 10.0")
           .replace("max_iterations =", "max_iteration ="))
    (tmp_path / "typos.toml").write_text(bad)
    assert check.main(type("Args", (), {"file": tmp_path / "typos.toml"})) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("error: cost.bondary: unknown key; did you mean 'boundary'?"), err
    assert err[1].startswith("error: solver.max_iteration: unknown key; did you mean 'max_iterations'?"), err
    assert err[2:] == [
        "error: cost.R: this robot has 2 inputs, so R takes 2 numbers (one weight per input, e.g. R = [0.1, 0.1]) "
        "or a 2 x 2 matrix; got 3 numbers",
        f"{tmp_path / 'typos.toml'}: 3 errors"]
    x0 = next(line for line in EXAMPLE.splitlines() if line.startswith("x0 = ["))
    bad = (EXAMPLE.replace(x0, "x0 = [8.0, 8.0, 0.0]").replace("K = 8 ", 'K = "8" ')
           .replace("dt = 0.01", "dt = 0.03").replace("sigma = 0.3 ", "sigma = -0.3 "))
    assert 'K = "8"' in bad and "dt = 0.03" in bad and "sigma = -0.3" in bad
    (tmp_path / "sizes.toml").write_text(bad)
    assert check.main(type("Args", (), {"file": tmp_path / "sizes.toml"})) == 2
    err = capsys.readouterr().err.splitlines()
    assert "error: initial.x0: expected 4 numbers (the state of unicycle), got 3" in err, err
    assert err[-1] == f"{tmp_path / 'sizes.toml'}: 4 errors", err


def test_check_refuses_a_mixture_and_a_search_as_their_commands_do(tmp_path, capsys):
    """Found by a new user's tryout (issue 34): mixture weights summing to 1.1 (or 3 weights for 2
    means), and a search's p_max = 1.9 and threshold = -0.3, passed check; solve and search refused
    them (the rules lived in the constructors, behind JAX). Both search errors come at once."""
    examples = Path(__file__).resolve().parents[1] / "examples"
    blobs = (examples / "two_blobs.toml").read_text()
    assert blobs.count("weights = [0.5, 0.5]") == 1
    (tmp_path / "w.toml").write_text(blobs.replace("weights = [0.5, 0.5]", "weights = [0.5, 0.6]"))
    assert check.main(type("Args", (), {"file": tmp_path / "w.toml"})) == 2
    assert capsys.readouterr().err.splitlines()[0] == "error: density.weights: must sum to 1, got 1.1; divide them by their sum"
    (tmp_path / "w3.toml").write_text(blobs.replace("weights = [0.5, 0.5]", "weights = [0.3, 0.3, 0.4]"))
    assert check.main(type("Args", (), {"file": tmp_path / "w3.toml"})) == 2
    assert "error: density.means: expected 3 rows (one per weight), got shape (2, 2)" in capsys.readouterr().err
    search = (examples / "search_one_target.toml").read_text()
    p_max = next(line for line in search.splitlines() if line.startswith("p_max = "))
    threshold = next(line for line in search.splitlines() if line.startswith("threshold = "))
    (tmp_path / "s.toml").write_text(search.replace(p_max, "p_max = 1.9").replace(threshold, "threshold = -0.3"))
    assert check.main(type("Args", (), {"file": tmp_path / "s.toml"})) == 2
    assert capsys.readouterr().err.splitlines() == [
        "error: sensor.p_max: must be a probability in [0, 1), got 1.9",
        "error: search.threshold: must be a finite number > 0, got -0.3",
        f"{tmp_path / 's.toml'}: 2 errors"]


def test_every_broken_solver_key_is_reported_at_once_in_one_words(tmp_path, capsys):
    """Found by a new user's tryout (issue 34): method = "sdp", max_iterations = -5 and tolerance = -1
    gave only the method's line; and -5 said "must be an integer >= 0" where 0 says "must be >= 1"."""
    bad = (EXAMPLE.replace('method = "sddp"', 'method = "sdp"').replace("max_iterations = 1000", "max_iterations = -5")
           .replace("tolerance = 1e-6 ", "tolerance = -1.0 "))
    assert 'method = "sdp"' in bad and "max_iterations = -5" in bad and "tolerance = -1.0" in bad
    (tmp_path / "s.toml").write_text(bad)
    assert check.main(type("Args", (), {"file": tmp_path / "s.toml"})) == 2
    assert capsys.readouterr().err.splitlines() == [
        'error: solver.method: must be "sddp" or "ddp", got \'sdp\'',
        "error: solver.max_iterations: must be >= 1, got -5",
        "error: solver.tolerance: must be in (0, 1), got -1.0",
        f"{tmp_path / 's.toml'}: 3 errors"]
    (tmp_path / "z.toml").write_text(EXAMPLE.replace("max_iterations = 1000", "max_iterations = 0"))
    assert check.main(type("Args", (), {"file": tmp_path / "z.toml"})) == 2
    assert "error: solver.max_iterations: must be >= 1, got 0" in capsys.readouterr().err


def test_every_shipped_example_follows_checks_advice_or_says_why_not():
    """Found by a new user's tryout (issue 34): check warned a short horizon (or a coarse K) for 5 of
    the 11 example problem files, and only one said why: whom to trust, the examples or the advice?"""
    examples = Path(__file__).resolve().parents[1] / "examples"
    silent = []
    for path in sorted(examples.glob("*.toml")):
        kind, advice = check.check_file(path)
        header = "".join(line for line in path.read_text().splitlines(keepends=True) if line.startswith("#"))
        if kind == "problem" and advice and "`ergodic-sddp check` warns" not in header:
            silent.append(f"{path.name}: {advice[0][:60]}")
    assert silent == []


def test_a_sweep_points_broken_rules_are_a_line_each_and_counted(tmp_path, capsys):
    """Found by a new user's tryout (issue 34): two typos in a sweep's keys were one error line with
    a literal \\n between them ("1 error"), and a missing base said "cannot read nope.toml does not
    exist"."""
    (tmp_path / "base.toml").write_text(EXAMPLE)
    (tmp_path / "s.toml").write_text('base = "base.toml"\n[sweep]\n"cost.RR" = [[0.1, 0.1]]\n'
                                     '"solver.metod" = ["ddp"]\n')
    assert check.main(type("Args", (), {"file": tmp_path / "s.toml"})) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("error: sweep.\"cost.RR\": cost.RR: unknown key; did you mean 'R'?")
    assert err[1].startswith("error: sweep.\"solver.metod\": solver.metod: unknown key; did you mean "
                             "'method'?")
    assert err[2:] == [f"{tmp_path / 's.toml'}: 2 errors"]
    (tmp_path / "s.toml").write_text('base = "nope.toml"\n[sweep]\n"noise.sigma" = [0.1]\n')
    assert check.main(type("Args", (), {"file": tmp_path / "s.toml"})) == 2
    assert capsys.readouterr().err.splitlines()[0] == (
        f"error: base: cannot read nope.toml: there is no file {tmp_path / 'nope.toml'}")


def test_a_sweeps_broken_points_are_all_reported_with_the_builds_size_rules(tmp_path, capsys):
    """Found by a new user's tryout (issue 34): a list sweep whose point 0 had a misspelt axis and an R
    of 3 numbers, and whose point 1 had sigma = -0.5, reported only the misspelt key: the first broken
    point stopped the check, and R's size (a build rule) was never looked at."""
    (tmp_path / "base.toml").write_text(tiny_problem_file())
    (tmp_path / "s.toml").write_text('base = "base.toml"\nmode = "list"\n[sweep]\n'
                                     '"noise.sigma" = [0.0, -0.5]\n"noise.sigmaa" = [0.0, 0.2]\n'
                                     '"cost.R" = [[0.1, 0.1, 0.1], [0.1, 0.1]]\n')
    assert check.main(type("Args", (), {"file": tmp_path / "s.toml"})) == 2
    err = capsys.readouterr().err
    assert err.count('error: sweep."noise.sigmaa": noise.sigmaa: unknown key') == 1, err  # once, not per value
    assert 'error: sweep."cost.R" = [0.1, 0.1, 0.1]: cost.R: this robot has 2 inputs' in err, err
    assert 'error: sweep."noise.sigma" = -0.5: noise.sigma: must be >= 0, got -0.5' in err, err


def test_check_tells_a_sweep_file_and_its_typos(tmp_path, capsys):
    (tmp_path / "base.toml").write_text(EXAMPLE)
    (tmp_path / "s.toml").write_text('base = "base.toml"\nmodes = "grid"\n[sweep]\n"noise.sigma" = [0.1, 0.2]\n')
    assert check.main(type("Args", (), {"file": tmp_path / "s.toml"})) == 2
    assert "modes: unknown key; did you mean 'mode'?" in capsys.readouterr().err
    (tmp_path / "s.toml").write_text('base = "base.toml"\n[sweep]\n"noise.sigma" = [0.1, 0.2]\n')
    assert check.main(type("Args", (), {"file": tmp_path / "s.toml"})) == 0
    assert "a valid sweep file" in capsys.readouterr().out


def test_solve_runs_the_same_check_first(tmp_path):
    (tmp_path / "bad.toml").write_text(EXAMPLE.replace("K = 8", "k = 8").replace("[noise]", "[nosie]"))
    result = _run(["solve", "bad.toml"], tmp_path)
    assert result.returncode == 2 and "<jax imported>" not in result.stderr
    assert result.stderr.splitlines() == [
        "error: domain.k: unknown key; did you mean 'K'? (allowed: lengths, K, weights, normalization)",
        "error: nosie: unknown section; did you mean 'noise'? (allowed: domain, density, dynamics, noise, cost, "
        "horizon, initial, solver, limits, receding)"]


# --- one problem from the API and the CLI -------------------------------------------------------
def test_the_api_builds_the_problem_the_cli_solves(tmp_path):
    """Found by trying it (issue 34): ErgodicProblem defaulted to q = 100, qf = 1000 while the CLI
    balanced the weights for the map, so the same problem gave different answers."""
    import json

    import numpy as np

    import ergodic_sddp as es
    from ergodic_sddp.apps import cli
    path = tmp_path / "tiny.toml"
    path.write_text(tiny_problem_file())  # the CLI tests' problem: its programs are compiled once for all
    loaded = es.load_problem(path)
    by_hand = es.ErgodicProblem(es.unicycle(), es.FourierBasis([10.0, 10.0], 3), es.Gaussian([5.0, 5.0], np.eye(2)),
                                explored=(0, 1), R=np.eye(2) * 0.1, x0=[8.0, 8.0, 0.0, 1.57], dt=0.05,
                                horizon=20)  # q, qf left out, as in the file
    assert (float(by_hand.q), float(by_hand.qf)) == (float(loaded.problem.q), float(loaded.problem.qf))
    assert float(by_hand.q) != 100.0  # the old default
    assert cli.main(["solve", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert loaded.solve().cost == summary["cost"]
    assert es.solve(by_hand, loaded.initial_guess(), method=loaded.method, options=loaded.options).cost == summary["cost"]


def test_check_reads_a_search_file_without_jax(tmp_path):
    """Found by trying it (issue 34): checking a search file imported JAX (2 s of CPU); the rules its
    check needs (problems/search_rules.py) are the search's own objects."""
    examples = Path(__file__).resolve().parents[1] / "examples"
    result = _run(["check", str(examples / "search_one_target.toml")], tmp_path)
    assert result.returncode == 0 and "a valid search file" in result.stdout, result.stderr
    assert "<jax imported>" not in result.stderr
    text = (examples / "search_one_target.toml").read_text().replace("[search]", "[search]\nreplan_evry = 3")
    (tmp_path / "s.toml").write_text(text)
    result = _run(["check", str(tmp_path / "s.toml")], tmp_path)
    assert result.returncode == 2 and "search.replan_evry: unknown key; did you mean 'replan_every'?" in result.stderr


def test_the_search_rules_are_the_searchs_own():
    import inspect

    from ergodic_sddp.problems import search_rules
    from ergodic_sddp.target_search import eid, loop, sensors
    assert loop.METHODS is search_rules.METHODS and eid.default_K is search_rules.default_K
    for kind, default in search_rules.SENSOR_RANGES.items():
        assert inspect.signature(sensors.SENSORS[kind]).parameters["range"].default == default



def test_a_sweep_says_its_workers_compile_first(tmp_path, monkeypatch):
    """Found by trying it (issue 34): a sweep's bar sat at 0/4 for six minutes while the workers
    compiled. It now says so first, per shape the machine has not compiled (two horizons: two)."""
    from ergodic_sddp.apps import sweep
    from ergodic_sddp.io import sweep_file

    monkeypatch.setenv("ERGODIC_SDDP_CACHE", str(tmp_path / "cache"))
    (tmp_path / "base.toml").write_text(tiny_problem_file())
    (tmp_path / "s.toml").write_text('base = "base.toml"\n[sweep]\n"noise.sigma" = [0.1, 0.2]\n"horizon.T" = [1.0, 2.0]\n')
    points = sweep_file.load(tmp_path / "s.toml", build=False).points
    notice = sweep.compile_notice(points)
    assert notice is not None and notice.startswith("compiling the solver for 2 shapes — first time on this machine")
    assert "per worker, before its first point finishes" in notice
    for d in sweep.point_shapes(points).values():
        startup.remember(d, 5.0)
    assert sweep.compile_notice(points) is None  # every shape compiled: nothing to wait for
