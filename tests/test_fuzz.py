"""Fuzzing as a test (issue 33): valid problem, search and sweep files and result folders, each
perturbed in one place (a wrong type, a huge, negative or NaN number, an empty or deeply nested
value, a missing or unknown key), must be accepted within the documented bounds or refused in one
line naming the input, never by an exception of another type (a traceback, or exit status 1 and
"unexpected" from the command line).

Hypothesis draws the perturbations. Each property runs twice: a bounded profile in ``make test``
(FAST examples, the same on every run, seconds) and a deeper one in ``make test-all`` (DEEP fresh
examples, marked slow, minutes). What the deep runs found is at the end, as named cases.
"""
import copy
import json
import math
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import ergodic_sddp as es
from ergodic_sddp.apps.cli import main
from ergodic_sddp.io import problem_description, search_file, sweep_file
from ergodic_sddp.io.problem_schema import ProblemFileErrors
from helpers import tiny_problem_file
from test_folder_readers import search_info, search_run, write_search_folder

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
FAST, DEEP = 25, 400
SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def fast(test, examples=FAST):
    """The bounded profile: the same FAST examples on every run (derandomized: `make test` stays deterministic)."""
    return settings(max_examples=examples, derandomize=True, database=None, **SETTINGS)(test)


def fast_few(test):
    """The bounded profile of a property whose example draws figures or reads a problem per point."""
    return fast(test, examples=8)


def deep(test):
    """The deep profile: DEEP fresh examples a run, failures kept in .hypothesis/ and tried first next time."""
    return pytest.mark.slow(settings(max_examples=DEEP, **SETTINGS)(test))


# --- what a perturbation puts in a file: everything TOML can hold, and a little more ---------------------------
def _nested(depth: int):
    value: object = [1.0]
    for _ in range(depth):
        value = [value]
    return value


LEAVES = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.sampled_from([0, -1, 1, 2**31, 2**53, 2**62, 2**63 - 1, -(2**63), 10**15]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, -1.0, 1e-300, 1e300, math.inf, -math.inf, math.nan, 1e-9, 2e-8]),
    st.text(max_size=8),
    st.sampled_from(["", "../victim/precious", "sddp", "nan", "gaussian"]),
)
VALUES = st.one_of(
    LEAVES,
    st.recursive(LEAVES, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                 st.dictionaries(st.text(max_size=5), inner, max_size=3)),
                 max_leaves=6),
    st.integers(min_value=50, max_value=600).map(_nested),
    st.just([]),
    st.just({}),
)


@st.composite
def perturbed(draw, raw: dict, values=VALUES):
    """``raw`` with one change: a key's value replaced, a key removed or added, a section replaced."""
    raw = copy.deepcopy(raw)
    section = draw(st.sampled_from(sorted(raw) + ["unknown_section"]))
    how = draw(st.sampled_from(["replace", "remove", "add", "section"]))
    if section not in raw or how == "section" or not isinstance(raw[section], dict) or not raw[section]:
        raw[section] = draw(values)
        return raw
    key = draw(st.sampled_from(sorted(raw[section])))
    if how == "remove":
        del raw[section][key]
    elif how == "add":
        raw[section][draw(st.text(min_size=1, max_size=6))] = draw(values)
    else:
        raw[section][key] = draw(values)
    return raw


def one_line_or_accepted(call):
    """``call()`` returns, or raises a ValueError (ParameterError, StoreError, the files' errors) of one
    line that names the input (``name: why``; a problem file's several broken keys: a line each); any
    other exception fails the property."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return call()
        except ValueError as exc:
            for one in exc.errors if isinstance(exc, ProblemFileErrors) else [exc]:  # every broken key: a line each
                text = str(one)
                assert text and "\n" not in text and ": " in text, repr(text)
                assert "Traceback" not in text


# --- problem files ---------------------------------------------------------------------------------------------
PROBLEM = tomllib.loads(tiny_problem_file())


def _problem_property(raw):
    one_line_or_accepted(lambda: problem_description.describe(raw))


@fast
@given(perturbed(PROBLEM))
def test_fuzz_problem_files(raw):
    _problem_property(raw)


@deep
@given(perturbed(PROBLEM))
def test_fuzz_problem_files_deep(raw):
    _problem_property(raw)


# --- search files ----------------------------------------------------------------------------------------------
SEARCH = tomllib.loads((EXAMPLES / "search_one_target.toml").read_text())


def _search_property(raw):
    one_line_or_accepted(lambda: search_file.describe_search(raw))


@fast
@given(perturbed(SEARCH))
def test_fuzz_search_files(raw):
    _search_property(raw)


@deep
@given(perturbed(SEARCH))
def test_fuzz_search_files_deep(raw):
    _search_property(raw)


# --- sweep files (their base problem on disk) ------------------------------------------------------------------
SWEEP = {"base": "base.toml", "montecarlo": {"rollouts": 4, "seed": 0},
         "sweep": {"noise.sigma": [0.1, 0.2], "solver.method": ["ddp", "sddp"]}}


def _sweep_property(raw, folder: Path):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "base.toml").write_text(tiny_problem_file(sigma=0.1))
    one_line_or_accepted(lambda: sweep_file.parse(raw, folder))


@fast_few
@given(perturbed(SWEEP))
def test_fuzz_sweep_files(tmp_path, raw):
    _sweep_property(raw, tmp_path / "f")


@deep
@given(perturbed(SWEEP))
def test_fuzz_sweep_files_deep(tmp_path, raw):
    _sweep_property(raw, tmp_path / "f")


# --- search folders: plot and animate read search.json and runs/*.npz ------------------------------------------
JSON_VALUES = st.one_of(VALUES, st.none(), st.integers(min_value=-(10**30), max_value=10**30))


@st.composite
def damaged_search_folder(draw):
    info, run = search_info(), search_run()
    if draw(st.booleans()):
        key = draw(st.sampled_from(sorted(info) + ["runs.lawnmower.time_to_localise"]))
        value = draw(JSON_VALUES)
        if key.startswith("runs."):
            info["runs"]["lawnmower"]["time_to_localise"] = value
        elif draw(st.booleans()):
            info[key] = value
        else:
            del info[key]
    else:
        key = draw(st.sampled_from(sorted(run)))
        shape = draw(st.lists(st.integers(min_value=0, max_value=6), max_size=3))
        fill = draw(st.sampled_from([0.0, -1.0, 1e300, math.nan, math.inf, 7.0]))
        kind = draw(st.sampled_from(["float", "int", "bool", "str"]))
        array = np.full(shape, fill)
        if kind == "int":
            array = np.nan_to_num(array).clip(-1e6, 1e6).astype(np.int64)
        elif kind != "float":
            array = array.astype(bool if kind == "bool" else str)
        run[key] = array
    return info, run


def _folder_property(info, run, folder: Path, capsys, command: str):
    try:
        write_search_folder(folder, info=info, runs={"lawnmower": run})
    except ValueError:  # a value JSON cannot hold (NaN): the folder cannot be written that way
        return
    rc = main([command, str(folder)])
    err = capsys.readouterr().err.strip()
    assert rc in (0, 2), (rc, err)
    if rc == 2:
        assert len(err.splitlines()) == 1 and err.startswith("error: ") and "unexpected" not in err, err


@fast_few
@given(damaged_search_folder(), st.just("plot"))  # animate's 60 frames a sound folder: in the deep profile
def test_fuzz_search_folders(tmp_path_factory, capsys, damaged, command):
    _folder_property(*damaged, tmp_path_factory.mktemp("s") / "s", capsys, command)


@deep
@given(damaged_search_folder(), st.sampled_from(["plot", "animate"]))
def test_fuzz_search_folders_deep(tmp_path_factory, capsys, damaged, command):
    _folder_property(*damaged, tmp_path_factory.mktemp("s") / "s", capsys, command)


# --- solution files: es.load_solution ---------------------------------------------------------------------------
def _solution_arrays():
    N, n, p = 5, 3, 2
    return {"x": np.zeros((N + 1, n)), "u": np.zeros((N, p)), "K": np.zeros((N, p, n)), "iterations": np.array(3),
            "history.length": np.array(3), "history.cost": np.ones(3), "cost": np.array(1.0)}


@st.composite
def damaged_solution(draw):
    arrays = _solution_arrays()
    key = draw(st.sampled_from(sorted(arrays) + ["history.iteration", "method", "format"]))
    shape = draw(st.lists(st.integers(min_value=0, max_value=7), max_size=3))
    fill = draw(st.sampled_from([0.0, -1.0, 1e300, math.nan, math.inf, 3.0, 1e9, 2**62]))
    array = np.full(shape, fill)
    if draw(st.booleans()):
        array = np.nan_to_num(array).clip(-(2**62), 2**62).astype(np.int64)
    arrays[key] = array
    return arrays


def _solution_property(arrays, path: Path):
    np.savez(path, **arrays)
    one_line_or_accepted(lambda: es.load_solution(path))


@fast
@given(damaged_solution())
def test_fuzz_solution_files(tmp_path_factory, arrays):
    _solution_property(arrays, tmp_path_factory.mktemp("sol") / "solution.npz")


@deep
@given(damaged_solution())
def test_fuzz_solution_files_deep(tmp_path_factory, arrays):
    _solution_property(arrays, tmp_path_factory.mktemp("sol") / "solution.npz")


def test_the_fuzzed_bases_are_valid(tmp_path):
    """A property over perturbations of an invalid file could not fail: the bases are accepted."""
    problem_description.describe(PROBLEM)
    search_file.describe_search(SEARCH)
    (tmp_path / "base.toml").write_text(tiny_problem_file(sigma=0.1))
    assert len(sweep_file.parse(SWEEP, tmp_path).points) == 4
    np.savez(tmp_path / "s.npz", **_solution_arrays())
    assert es.load_solution(tmp_path / "s.npz").iterations == 3
    assert json.loads(json.dumps(search_info()))["methods"] == ["lawnmower"]


# --- what the deep profile found, each a named regression case (they failed before) -------------------------
def test_a_key_holding_a_line_break_is_refused_in_one_line():
    raw = copy.deepcopy(SEARCH)
    raw["cost"]["\n"] = False  # printed "cost.", then ": unknown key ..." on a second line
    with pytest.raises(ValueError) as caught:
        search_file.describe_search(raw)
    assert str(caught.value) == "cost.\\n: unknown key (allowed: q, qf, R, boundary)"


def test_a_search_json_value_holding_a_carriage_return_is_one_line(tmp_path, capsys):
    info = search_info()
    info["budget_seconds"] = "\r"  # the terminal showed the advice over the error
    write_search_folder(tmp_path / "s", info=info)
    assert main(["plot", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "budget_seconds: expected a finite number > 0, got \\r" in err, err


def test_a_solution_file_field_of_the_wrong_shape_is_one_line(tmp_path):
    arrays = _solution_arrays()
    arrays["format"] = np.zeros((2, 1))  # numpy's repr of it spans two lines
    np.savez(tmp_path / "s.npz", **arrays)
    with pytest.raises(ValueError, match=r"format: expected 'ergodic_sddp.solution/1', got array\(\[\[0.\], \[0.\]\]\)"):
        es.load_solution(tmp_path / "s.npz")


def test_a_sensor_type_that_is_a_list_is_one_line():
    """Found by the deep profile once every broken rule was reported at once: `type = [[1.0]]`
    reached the sensor lookup and raised "TypeError: unhashable type: 'list'"."""
    raw = copy.deepcopy(SEARCH)
    raw["sensor"]["type"] = [[1.0]]
    with pytest.raises(ValueError) as caught:
        search_file.describe_search(raw)
    errors = caught.value.errors if isinstance(caught.value, ProblemFileErrors) else [caught.value]
    assert any(str(e).startswith("sensor.type: must be one of") for e in errors), caught.value
