"""Bad input is refused in the user's terms, before anything large is allocated."""
import copy
import re
import struct
import tomllib
import typing
import zlib
from pathlib import Path

import numpy as np
import pytest

import ergodic_sddp as es
from ergodic_sddp.io import problem_file
from ergodic_sddp.apps.cli import main
from helpers import one_line_error

BASE = tomllib.loads(problem_file.EXAMPLE)
PROBLEMS_PAGE = Path(__file__).resolve().parents[1] / "docs" / "problems.md"  # the site's problem-file page


def edited(**sections):
    """BASE with tables updated; a [density] with a type of its own replaces the base's Gaussian
    (whose mean and cov another type refuses)."""
    raw = copy.deepcopy(BASE)
    for section, values in sections.items():
        if section == "density" and "type" in values:
            raw[section] = {}
        raw.setdefault(section, {}).update(values)
    return raw


def refused(raw, key, base=Path(".")):
    with pytest.raises(problem_file.ProblemFileError) as info:
        problem_file.parse(raw, base)
    text = str(info.value)
    assert text.startswith(f"{key}:") and "\n" not in text, text
    return text


# --- item 6: sizes are estimated before anything is allocated -------------------------------
def test_huge_basis_is_refused_naming_domain_K_and_the_estimate(monkeypatch):
    monkeypatch.setenv("ERGODIC_SDDP_MEMORY_GB", "4")
    text = refused(edited(domain={"K": 300}), "domain.K")
    assert "GiB" in text and "limit 4" in text


def test_long_horizon_is_refused_naming_horizon_T(monkeypatch):
    monkeypatch.setenv("ERGODIC_SDDP_MEMORY_GB", "4")
    monkeypatch.setenv("ERGODIC_SDDP_MAX_STEPS", "1e8")  # past the steps limit: the memory estimate refuses it
    text = refused(edited(horizon={"T": 1e5}), "horizon.T")
    assert "GiB" in text


def test_library_constructor_refuses_before_allocating(monkeypatch):
    monkeypatch.setenv("ERGODIC_SDDP_MEMORY_GB", "4")
    monkeypatch.setenv("ERGODIC_SDDP_MAX_STEPS", "1e10")  # past the steps limit: the memory estimate refuses it
    basis = es.FourierBasis([10.0, 10.0], 4)
    with pytest.raises(ValueError, match=r"^horizon: .*GiB"):
        es.ErgodicProblem(es.unicycle(0.1), basis, es.Gaussian([5.0, 5.0], np.eye(2)), R=np.eye(2) * 0.1,
                          x0=[1.0, 1.0, 0.0, 0.0], dt=0.01, horizon=10**9)


def _png(width, height, payload=b"\x00" * 64):
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)  # 8-bit grayscale
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(payload)) + chunk(b"IEND", b"")


@pytest.mark.parametrize("side", [50000, 8000])
def test_decompression_bomb_is_refused_from_the_header(tmp_path, side):
    (tmp_path / "bomb.png").write_bytes(_png(side, side))
    assert (tmp_path / "bomb.png").stat().st_size < 3000
    raw = edited(density={"type": "image", "file": "bomb.png"})
    text = refused(raw, "density.file", tmp_path)
    from ergodic_sddp.io.images import MAX_PIXELS
    assert f"{side * side} pixels" in text or f"{side} x {side} pixels" in text
    assert f"the limit is {MAX_PIXELS} pixels" in text


# --- item 7: user models --------------------------------------------------------------------
ROBOT = """\
import jax.numpy as jnp
import ergodic_sddp as es
CALLS = []
def car(sigma=0.3, drag=0.0):
    CALLS.append((sigma, drag))
    return es.StochasticSystem(drift=lambda x, u: u - drag * x, diffusion=lambda x, u: jnp.eye(2),
                               noise_intensity=sigma)
"""


def write_toml(path, raw):
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, list):
            return "[" + ", ".join(value(e) for e in v) + "]"
        return repr(float(v)) if isinstance(v, float) else str(v)
    lines = []
    for section, table in raw.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {value(v)}" for k, v in table.items()]
    path.write_text("\n".join(lines) + "\n")


def robot_problem(tmp_path, module_text=ROBOT, name="robots_i11", func="car", **dynamics):
    (tmp_path / f"{name}.py").write_text(module_text)
    raw = edited(dynamics={"model": f"{name}:{func}", "state_dim": 2, "control_dim": 2, "explored": [0, 1],
                           **dynamics}, initial={"x0": [1.0, 1.0]}, noise={"sigma": 0.0})
    raw["noise"].pop("reading")
    raw["solver"]["guess"] = [0.1, 0.1]
    write_toml(tmp_path / "problem.toml", raw)
    return tmp_path / "problem.toml"


def test_user_model_gets_the_files_sigma_and_extra_keys_once(tmp_path, monkeypatch):
    import sys
    monkeypatch.chdir("/")  # the module is found next to the problem file, not in the working directory
    path = robot_problem(tmp_path, name="robots_i11a", drag=0.2)
    loaded = problem_file.load(path)
    assert float(loaded.problem.system.noise_intensity) == 0.0  # [noise] sigma = 0, not the default 0.3
    assert sys.modules["robots_i11a"].CALLS == [(0.0, 0.2)]  # called once, with drag
    drift = loaded.problem.system.drift(np.array([1.0, 2.0]), np.zeros(2))
    np.testing.assert_allclose(drift, [-0.2, -0.4])


def test_user_model_unknown_parameter_names_the_key(tmp_path):
    path = robot_problem(tmp_path, name="robots_i11b", wheels=4)
    with pytest.raises(problem_file.ProblemFileError, match=r"^dynamics.wheels: not a parameter of robots_i11b:car"):
        problem_file.load(path)


@pytest.mark.parametrize("text,what", [
    ("raise RuntimeError('no licence')\n", "RuntimeError: no licence"),
    ("def car(:\n", "SyntaxError"),
    ("def car(sigma=0.0):\n    return 1 / 0\n", "ZeroDivisionError"),
    ("def car(sigma=0.0, noise='brownian'):\n    raise TypeError('bad wheel')\n", "TypeError: bad wheel"),
])
def test_user_module_failures_are_one_line_naming_dynamics_model(tmp_path, monkeypatch, text, what):
    monkeypatch.syspath_prepend(str(tmp_path))  # also on sys.path: the failure itself must be reported
    name = f"robots_fail{abs(hash(text)) % 10**6}"
    path = robot_problem(tmp_path, module_text=text, name=name)
    with pytest.raises(problem_file.ProblemFileError) as info:
        problem_file.load(path)
    msg = str(info.value)
    assert msg.startswith("dynamics.model:") and what in msg and "\n" not in msg, msg


# --- item 9: phantom inputs, booleans, strings, transparency, mixture weights ----------------
def unicycle_problem(**kw):
    args = dict(system=es.unicycle(0.1), basis=es.FourierBasis([10.0, 10.0], 3),
                density=es.Gaussian([5.0, 5.0], np.eye(2)), R=np.eye(2), x0=[1.0, 1.0, 0.0, 0.0], dt=0.1, horizon=10)
    args.update(kw)
    return es.ErgodicProblem(**args)


def test_control_weight_for_a_phantom_input_is_refused():
    with pytest.raises(ValueError, match=r"^R: .*3 inputs.*input 2"):
        unicycle_problem(R=np.eye(3))


def test_booleans_are_not_indices_or_numbers():
    with pytest.raises((ValueError, TypeError), match="^explored:"):
        unicycle_problem(explored=(True, False))
    refused(edited(dynamics={"explored": [True, False]}), "dynamics.explored")
    refused(edited(cost={"R": [True, 0.1]}), "cost.R")


def test_strings_in_number_lists_are_refused():
    refused(edited(initial={"x0": ["8", 8.0, 0.0, 1.0]}), "initial.x0")
    refused(edited(density={"mean": ["5", "5"]}), "density.mean")
    with pytest.raises(TypeError, match="^mean:"):
        es.Gaussian(["5", "5"], np.eye(2))
    with pytest.raises(TypeError, match="^q:"):
        unicycle_problem(q="5")
    with pytest.raises(TypeError, match="^boundary:"):
        unicycle_problem(boundary=True)


def test_transparent_pixels_carry_no_information(tmp_path):
    from PIL import Image
    rgba = np.zeros((20, 40, 4), dtype=np.uint8)
    rgba[:, :20] = (255, 255, 255, 0)    # left half: white but fully transparent
    rgba[:, 20:] = (128, 128, 128, 255)  # right half: opaque grey
    Image.fromarray(rgba, "RGBA").save(tmp_path / "map.png")
    values = problem_file.load_image(tmp_path / "map.png", [4.0, 2.0])
    assert values.shape == (40, 20)
    assert values[:20].max() == 0.0 and values[20:].min() > 0


def test_mixture_weights_must_sum_to_one():
    with pytest.raises(ValueError, match=r"^weights: must sum to 1"):
        es.GaussianMixture([0.6, 0.6], [[1.0, 1.0], [2.0, 2.0]], [np.eye(2), np.eye(2)])
    raw = edited(density={"type": "mixture", "weights": [1.0, 2.0], "means": [[3.0, 3.0], [6.0, 6.0]],
                          "covs": [np.eye(2).tolist()] * 2})
    refused(raw, "density.weights")


# --- item 11: messages in the user's terms ----------------------------------------------------
def test_drift_of_wrong_shape_reports_the_users_sizes():
    bad = es.StochasticSystem(drift=lambda x, u: x[:3], diffusion=lambda x, u: np.eye(4)[:, :2])
    with pytest.raises(ValueError) as info:
        unicycle_problem(system=bad)
    msg = str(info.value)
    assert msg.startswith("drift:") and "(3,)" in msg and "4" in msg and "20" not in msg, msg


def test_diffusion_of_wrong_shape_reports_the_users_sizes():
    bad = es.StochasticSystem(drift=lambda x, u: es.unicycle().drift(x, u), diffusion=lambda x, u: np.ones((3, 2)))
    with pytest.raises(ValueError, match=r"^diffusion: .*\(3, 2\).*4 rows"):
        unicycle_problem(system=bad)


def test_x0_of_wrong_length_fails_in_the_constructor():
    with pytest.raises(ValueError, match="^x0:"):
        unicycle_problem(x0=[1.0, 1.0, 0.0])


def test_density_dimension_must_match_the_basis():
    with pytest.raises(ValueError, match=r"^density: .*3-D.*2-D"):
        unicycle_problem(density=es.Gaussian([1.0, 1.0, 1.0], np.eye(3)))


def test_file_errors_name_the_files_keys():
    refused(edited(noise={"sigma": float("inf")}), "noise.sigma")
    refused(edited(noise={"sigma": float("nan")}), "noise.sigma")
    refused(edited(density={"mean": [50.0, 50.0], "cov": [[0.01, 0.0], [0.0, 0.01]]}), "density")
    refused(edited(density={"mean": [5.0, 5.0, 5.0], "cov": np.eye(3).tolist()}), "density")
    refused(edited(horizon={"T": float("inf")}), "horizon.T")
    refused(edited(horizon={"dt": float("nan")}), "horizon.dt")


def test_cli_reports_user_module_errors_in_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    path = robot_problem(tmp_path, module_text="raise RuntimeError('broken')\n", name="robots_cli_i11")
    assert main(["solve", str(path), "--out", str(tmp_path / "out")]) == 2
    # the compile notice comes first (progress, printed before the build imports the module)
    assert one_line_error(capsys).startswith("error: dynamics.model:")


# --- item 15: the init file, --help and docs/problems.md agree with the schema ----------------
def commented_assignments(text):
    """(section, key) of every `key = value` shown in a comment of the init file."""
    found, section = [], None
    for line in text.splitlines():
        head = re.match(r"^\[(\w+)\]", line)
        if head:
            section = head.group(1)
        code, _, comment = line.partition("#")
        for part in comment.split(";"):
            m = re.match(r"\s*(\w+)\s*=\s*\S", part)
            if m and section:
                found.append((section, m.group(1)))
    return found


def test_init_file_parses_and_every_documented_key_is_accepted():
    from ergodic_sddp.io.problem_schema import SCHEMA
    assert problem_file.parse(tomllib.loads(problem_file.EXAMPLE)).problem.horizon == 1000
    shown = commented_assignments(problem_file.EXAMPLE)
    assert ("density", "file") in shown and ("dynamics", "dim") in shown
    for section, key in shown:
        assert key in SCHEMA[section], f"the init file documents {section}.{key}, which the schema refuses"


def test_the_problems_page_and_help_name_only_accepted_keys(capsys):
    from ergodic_sddp.io.problem_schema import SCHEMA
    part = PROBLEMS_PAGE.read_text()
    for section, key in re.findall(r"`\[?(\w+)\]?\.(\w+)", part):
        if section in SCHEMA and key not in ("npz", "json", "toml", "png", "csv"):  # file names, not keys
            assert key in SCHEMA[section] or section == "dynamics", f"docs/problems.md names {section}.{key}"
    with pytest.raises(SystemExit):
        main(["solve", "--help"])
    help_text = capsys.readouterr().out
    for section, keys in SCHEMA.items():
        assert f"[{section}]" in help_text, f"solve --help does not mention [{section}]"
        for key in keys:
            assert re.search(rf"\b{key}\b", help_text), f"solve --help does not document {section}.{key}"


def test_monte_carlo_log_line_is_rounded_and_says_what_it_averages():
    """The Monte Carlo line is rounded (no 635.2122289852791), says n/a rather than 'None' when
    over half the rollouts diverged, and says that the mean skips diverged rollouts."""
    from ergodic_sddp.simulation.montecarlo import summarize
    from ergodic_sddp.apps.runs import metric_line
    line = metric_line(summarize([1.0, 635.2122289852791, 2.5]))
    assert "median 2.5 " in line and "mean 212.9 (finite rollouts)" in line and "diverged as +inf" in line
    assert "median inf" in metric_line(summarize([1.0, np.inf, np.inf]))
    assert "mean n/a" in metric_line(summarize([np.inf, np.inf]))


class _NumpyGaussian:
    """A user's own information map: a plain object whose pdf computes with numpy (not a JAX pytree)."""

    def __init__(self, mean, var):
        self.mean, self.var = np.asarray(mean, float), float(var)

    def pdf(self, points):
        d = np.asarray(points) - self.mean
        return np.exp(-0.5 * np.sum(d * d, axis=-1) / self.var) / (2 * np.pi * self.var)


class _GaussianSubclass(es.Gaussian):
    """A subclass of the library's Gaussian (JAX registers pytrees by exact class, not by subclass)."""


def _small_problem(density):
    system = es.unicycle(sigma=0.2)
    return es.ErgodicProblem(system, es.FourierBasis([10.0, 10.0], 2), density, x0=[7.0, 7.0, 0.0, 1.57],
                             R=np.eye(2) * 0.1, dt=0.1, horizon=12)


@pytest.mark.parametrize("density", [_NumpyGaussian([5.0, 5.0], 0.25), _GaussianSubclass([5.0, 5.0], np.eye(2) * 0.25)],
                         ids=["numpy-object", "subclass"])
def test_a_users_own_density_object_solves_like_the_librarys(density):
    """Old code: ErgodicProblem accepted the object and the solver failed inside JAX ("Error interpreting
    argument to start_impl as an abstract array ... at path problem[2]")."""
    guess = np.tile([0.05, 0.1], (12, 1))
    ours = es.solve(_small_problem(es.Gaussian([5.0, 5.0], np.eye(2) * 0.25)), guess, max_iterations=3)
    problem = _small_problem(density)
    theirs = es.solve(problem, guess, max_iterations=3)
    assert problem.density is density and np.isfinite(theirs.cost)
    assert theirs.cost == pytest.approx(ours.cost, rel=1e-9)
    np.testing.assert_allclose(theirs.u, ours.u, rtol=1e-7, atol=1e-9)


class _BadShapeDensity:
    def __init__(self, out):
        self.out = out

    def pdf(self, points):
        return self.out(np.asarray(points))


@pytest.mark.parametrize("out", [lambda p: np.ones(p.shape[:-1]).ravel(), lambda p: np.ones(p.shape[:-1] + (2,)),
                                 lambda p: 1.0, lambda p: np.ones(p.shape[:-1]) * (1 + 1j)],
                         ids=["flattened", "extra-axis", "scalar", "complex"])
def test_a_density_whose_pdf_gives_the_wrong_shape_or_kind_is_named(out):
    """Old code: 'shape-mismatch for sum', 'only 0-dimensional arrays ...', 'tuple index out of range', or a
    complex pdf accepted with its imaginary part dropped."""
    with pytest.raises(ValueError, match=r"^density: pdf\(points\) must return"):
        es.FourierBasis([10.0, 10.0], 2).coefficients(_BadShapeDensity(out))


def test_problems_that_differ_only_in_their_density_objects_share_one_compiled_solver():
    """Old code (the density a pytree leaf, or held by identity): a new density object traced and
    compiled the solver again (0.8-1.2 s a solve), solve_many refused two such problems ('differs from
    problems[0] in shapes or functions'), and a density with a string field failed inside JAX."""
    from ergodic_sddp.solver import loop
    guess = np.tile([0.05, 0.1], (12, 1))
    first = es.solve(_small_problem(_NumpyGaussian([5.0, 5.0], 0.25)), guess, max_iterations=2)
    compiled = loop.advance._cache_size()
    others = [_small_problem(_NumpyGaussian([5.0, 5.0], 0.25)), _small_problem(_NumpyGaussian([4.0, 6.0], 0.3))]
    many = es.solve_many(others, [guess, guess], max_iterations=2, strategy="loop")
    assert loop.advance._cache_size() == compiled
    assert many[0].cost == first.cost and many[1].cost != first.cost

    named = _NamedDensity("my map", 0.25)  # a pytree (a NamedTuple) with a leaf that is no array
    assert es.solve(_small_problem(named), guess, max_iterations=2).cost == first.cost


class _NamedDensity(typing.NamedTuple):
    name: str
    var: float

    def pdf(self, points):
        return _NumpyGaussian([5.0, 5.0], self.var).pdf(points)


class _Coefficients:
    def __init__(self, values):
        self.values = values

    def pdf(self, points):
        return np.ones(np.shape(points)[:-1])

    def coefficients_on(self, basis):
        return self.values, 1.0


@pytest.mark.parametrize("density, message", [
    (_Coefficients(np.zeros(3)), r"density: coefficients_on\(basis\) must return 9 finite coefficients"),
    (_Coefficients(np.full(9, np.nan)), r"density: coefficients_on\(basis\) must return 9 .* non-finite"),
    (type("NotAFunction", (), {"pdf": 5})(), r"density: expected a density with a \.pdf\(points\) method"),
], ids=["wrong-length", "nan", "pdf-not-callable"])
def test_a_densitys_own_coefficients_and_pdf_are_checked(density, message):
    """Old code: a wrong-length coefficients_on built and failed inside the solve ('incompatible shapes for
    broadcasting'), NaN coefficients solved to a NaN cost, and pdf = 5 failed with "'int' object is not callable"."""
    with pytest.raises((ValueError, TypeError), match=message):
        _small_problem(density)


def test_an_indicator_pdf_may_return_booleans():
    """Old code: refused as not real, while the same values as integers were accepted."""
    inside = type("Disc", (), {"pdf": lambda self, p: np.sum((np.asarray(p) - 5.0) ** 2, -1) < 4.0})()
    disc = es.FourierBasis([10.0, 10.0], 2).coefficients(inside)
    as_ints = type("Disc", (), {"pdf": lambda self, p: (np.sum((np.asarray(p) - 5.0) ** 2, -1) < 4.0).astype(int)})()
    np.testing.assert_array_equal(disc, es.FourierBasis([10.0, 10.0], 2).coefficients(as_ints))


def test_a_problem_jax_rebuilt_copies_pickles_and_says_what_it_lacks():
    """Old code (the placeholder of the uncarried density): pickle.loads and copy.deepcopy of a rebuilt
    problem raised RecursionError, and dataclasses.replace(rebuilt, q=...) said 'density: expected a
    density with a .pdf(points) method' though the user passed no density."""
    import copy
    import dataclasses
    import pickle
    import jax
    problem = _small_problem(_NumpyGaussian([5.0, 5.0], 0.25))
    rebuilt = jax.tree_util.tree_map(lambda a: a, problem)
    for twin in (pickle.loads(pickle.dumps(rebuilt)), copy.deepcopy(rebuilt)):
        np.testing.assert_array_equal(twin.phi, problem.phi)
        with pytest.raises(AttributeError, match="density: this ErgodicProblem was rebuilt by JAX"):
            twin.density.pdf
    with pytest.raises(TypeError, match=r"pass density= to dataclasses.replace"):
        dataclasses.replace(rebuilt, q=50.0)
    again = dataclasses.replace(rebuilt, density=problem.density)
    np.testing.assert_allclose(again.phi, problem.phi, rtol=0, atol=1e-15)


@pytest.mark.parametrize("density, key", [
    ({"type": "gaussian", "mean": [5.0, 5.0], "cov": [[0.25, 0.0], [0.0, 0.25]], "file": "map.png"}, "density.file"),
    ({"type": "gaussian", "mean": [5.0, 5.0], "cov": [[0.25, 0.0], [0.0, 0.25]], "blur": 0.5}, "density.blur"),
    ({"type": "uniform", "mean": [5.0, 5.0]}, "density.mean"),
], ids=["gaussian-with-file", "gaussian-with-blur", "uniform-with-mean"])
def test_a_density_key_of_another_type_is_refused_not_ignored(density, key):
    """Old code: solved the Gaussian (or the uniform map) and ignored the key, so a sweep over density.file on a
    Gaussian base labelled its rows by images it never used."""
    raw = copy.deepcopy(BASE)
    raw["density"] = density
    assert key + ": not used by type" in refused(raw, key)
