"""core/programs.py: the library's jit with its XLA options, nested calls, and jaxlibs without the option."""
import jax
import jax.numpy as jnp
import pytest

from ergodic_sddp.core import programs


@pytest.fixture()
def undecided(monkeypatch):
    """Forget the process's decision, so that a test decides again (and restores it afterwards)."""
    monkeypatch.setattr(programs, "_decided", {})


def test_this_jaxlib_takes_the_options(undecided, monkeypatch):
    monkeypatch.delenv(programs.ENV, raising=False)
    if programs.options() != programs.OPTIONS:
        pytest.skip(f"jax {jax.__version__} refuses {programs.OPTIONS}: the library compiles with XLA's defaults")
    # and a program compiled with them computes what the plain jit computes
    f = programs.jit(lambda x: jnp.cos(x) * jnp.exp(-x) + x**3)
    x = jnp.linspace(-2.0, 2.0, 7)
    assert jnp.allclose(f(x), jax.jit(lambda x: jnp.cos(x) * jnp.exp(-x) + x**3)(x), rtol=1e-15, atol=0)


def test_an_option_the_jaxlib_does_not_know_is_dropped(undecided, monkeypatch):
    monkeypatch.setattr(programs, "OPTIONS", {"xla_cpu_no_such_option_anywhere": False})
    assert programs.options() == {}
    assert float(programs.jit(lambda x: 2 * x)(3.0)) == 6.0


def test_a_programs_own_option_the_jaxlib_does_not_know_keeps_the_common_ones(undecided, monkeypatch):
    monkeypatch.delenv(programs.ENV, raising=False)
    common = programs.options()
    assert programs.options({"xla_cpu_no_such_option_anywhere": True}) == common
    f = programs.jit(lambda x: 2 * x, extra_options={"xla_cpu_no_such_option_anywhere": True})
    assert float(f(3.0)) == 6.0
    if common:   # a known one (the Monte Carlo's, on this jaxlib) is added to them
        wanted = {**common, "xla_cpu_experimental_ynn_fusion_type": ""}
        assert programs.options({"xla_cpu_experimental_ynn_fusion_type": ""}) == wanted


def test_the_environment_switches_them_off(undecided, monkeypatch):
    monkeypatch.setenv(programs.ENV, "default")
    assert programs.options() == {}
    assert programs.options({"xla_cpu_experimental_ynn_fusion_type": ""}) == {}


def test_a_program_called_inside_another_traced_function():
    """JAX refuses compiler options on an inner jit: the call inside a trace (with tracers, and with
    constants only, as jax.eval_shape of a closure does) must take the plain jit."""
    inner = programs.jit(lambda x, n: x * n, static_argnames=("n",))
    outer = programs.jit(lambda x: inner(x, n=3) + 1)
    assert float(outer(2.0)) == 7.0
    assert float(jax.grad(lambda x: inner(x, n=3))(2.0)) == 3.0
    const = jnp.ones(4)
    shape = jax.eval_shape(lambda: inner(const, n=2))
    assert shape.shape == (4,) and shape.dtype == const.dtype
    assert inner._cache_size() >= 1  # the jitted function's attributes are reachable


def test_an_unknown_choice_names_the_variable(undecided, monkeypatch):
    monkeypatch.setenv(programs.ENV, "Fastest")
    with pytest.raises(ValueError, match="ERGODIC_SDDP_XLA_OPTIONS='Fastest': expected 'default'"):
        programs.options()


def test_the_command_line_refuses_an_unknown_choice_before_making_a_folder(monkeypatch, tmp_path, capsys):
    from ergodic_sddp.apps.cli import main
    monkeypatch.setenv(programs.ENV, "fast")
    assert main(["reproduce", "--quick", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: ERGODIC_SDDP_XLA_OPTIONS='fast': expected 'default' (XLA's own options) or unset"
    assert not (tmp_path / "r").exists()
