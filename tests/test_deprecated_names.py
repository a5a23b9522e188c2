"""Renamed public names: the noise intensity, the noise reading and the increment factor under
their names, the older spellings still working with a DeprecationWarning that names the new one, until
the release the warning announces."""
import tomllib

import jax.numpy as jnp
import numpy as np
import pytest

import ergodic_sddp as es
from ergodic_sddp.io import problem_file


def _diffusion(x, u):
    return jnp.eye(2)


def test_old_system_keywords_and_attributes_still_work_and_warn():
    new = es.StochasticSystem(drift=lambda x, u: u, diffusion=_diffusion, noise_intensity=0.3, noise_reading="per-step")
    with pytest.warns(DeprecationWarning, match="'noise_scale' is now called 'noise_intensity'"):
        old = es.StochasticSystem(drift=new.drift, diffusion=_diffusion, noise_scale=0.3, noise_reading="per-step")
    assert (old.noise_intensity, old.noise_reading) == (0.3, "per-step")
    with pytest.warns(DeprecationWarning, match="'noise' is now called 'noise_reading'"):
        old = es.StochasticSystem(drift=new.drift, diffusion=_diffusion, noise_intensity=0.3, noise="per-step")
    assert (old.noise_intensity, old.noise_reading) == (0.3, "per-step")
    with pytest.warns(DeprecationWarning, match="'noise' is now called 'noise_reading'"):
        assert new.noise == "per-step"
    with pytest.warns(DeprecationWarning, match="'noise_scale' is now called 'noise_intensity'"):
        assert new.noise_scale == 0.3
    with pytest.warns(DeprecationWarning, match="'noise_factor' is now called 'increment_factor'"):
        assert new.noise_factor(0.25) == new.increment_factor(0.25) == 0.25   # per-step: c = dt
    assert es.unicycle(0.1).increment_factor(0.25) == 0.5                     # Brownian: c = sqrt(dt)
    with pytest.raises(TypeError, match="give 'noise_reading' \\(or the older 'noise'\\), not both"):
        es.StochasticSystem(drift=new.drift, noise="brownian", noise_reading="brownian")


@pytest.mark.parametrize("build", [es.unicycle, lambda **kw: es.models.single_integrator(2, **kw),
                                   lambda **kw: es.models.double_integrator(2, **kw), lambda **kw: es.models.diff_drive(**kw)])
def test_model_builders_take_the_old_noise_keyword(build):
    with pytest.warns(DeprecationWarning, match="'noise' is now called 'noise_reading'"):
        assert build(sigma=0.2, noise="per-step").noise_reading == "per-step"
    assert build(sigma=0.2, noise_reading="per-step").noise_reading == "per-step"


def test_simulate_takes_the_old_noise_keyword_and_gives_the_same_rollouts():
    basis = es.FourierBasis((4.0, 4.0), 2)
    prob = es.ErgodicProblem(es.unicycle(0.3), basis, es.Uniform((4.0, 4.0)), q=1.0, qf=1.0, R=np.eye(2) * 0.1,
                             x0=[2.0, 2.0, 0.5, 0.0], dt=0.1, horizon=8, boundary=0.0)
    sol = es.solve(prob, np.full((8, 2), 0.05), method="ddp", max_iterations=2)
    new = es.simulate(prob, sol, 4, seed=1, noise_reading="per-step", store_states=False)
    with pytest.warns(DeprecationWarning, match="simulate: 'noise' is now called 'noise_reading'"):
        old = es.simulate(prob, sol, 4, seed=1, noise="per-step", store_states=False)
    np.testing.assert_array_equal(old.cost, new.cost)
    assert not np.allclose(es.simulate(prob, sol, 4, seed=1, store_states=False).cost, new.cost)  # the reading acts
    with pytest.warns(DeprecationWarning):
        assert new.noise == new.noise_reading == "per-step"


@pytest.mark.parametrize("parameter", ["noise_reading", "noise"])
def test_a_user_model_receives_the_reading_under_either_name(tmp_path, parameter):
    (tmp_path / f"robots_{parameter}.py").write_text(
        "import ergodic_sddp as es\n"
        f"def car(sigma=0.0, {parameter}='brownian'):\n"
        f"    return es.unicycle(sigma, noise_reading={parameter})\n")
    raw = tomllib.loads(problem_file.EXAMPLE)
    raw["dynamics"] = {"model": f"robots_{parameter}:car", "state_dim": 4, "control_dim": 2, "explored": [0, 1]}
    raw["noise"] = {"sigma": 0.2, "reading": "per-step"}
    raw["horizon"] = {"T": 1.0, "dt": 0.5}
    assert problem_file.parse(raw, tmp_path).problem.system.noise_reading == "per-step"


def _release(text: str) -> tuple:
    """(major, minor, patch) of a version string such as "0.1.0" or "0.2.0.dev1"."""
    return tuple(int(part) for part in text.split("+")[0].split(".")[:3])


def test_the_old_names_end_at_the_announced_release():
    """The warnings promise removal in renames.REMOVED_IN: a package of that version (or later) that
    still carries the shims breaks the promise; remove core/renames.py and its uses then."""
    from ergodic_sddp.core import renames
    assert _release(es.__version__) < _release(renames.REMOVED_IN), \
        f"version {es.__version__} still carries the renames announced for removal in {renames.REMOVED_IN}"
    with pytest.warns(DeprecationWarning, match=f"removed in {renames.REMOVED_IN}"):
        es.StochasticSystem(drift=lambda x, u: u, noise_scale=0.3)


def test_the_version_is_pyprojects_read_from_the_package_metadata():
    """One version: pyproject.toml's, as installed, not a second copy written in the package."""
    from importlib.metadata import version
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    declared = tomllib.loads((root / "pyproject.toml").read_text())["project"]["version"]
    assert es.__version__ == version("ergodic_sddp") == declared
    assert f'"{declared}"' not in (root / "src" / "ergodic_sddp" / "__init__.py").read_text()


def test_the_older_expansion_option_is_read_as_the_hessian_with_a_warning():
    with pytest.warns(DeprecationWarning, match="expansion is now called hessian"):
        assert es.SolverOptions(expansion="first-order").hessian == "gauss-newton"
    with pytest.warns(DeprecationWarning, match="expansion is now called hessian"):
        assert es.SolverOptions(expansion="second-order").hessian == "exact"
    with pytest.raises(ValueError, match="expansion"):
        es.SolverOptions(expansion="third-order")
    with pytest.raises(ValueError, match="hessian"):
        es.SolverOptions(hessian="newton")
