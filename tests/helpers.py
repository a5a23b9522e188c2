"""Shared problem builders for the tests."""
import contextlib
import json
import logging
import re

import jax
import jax.numpy as jnp
import numpy as np

import ergodic_sddp as es


def paper_problem(sigma=0.3, horizon=1000, dt=0.01, K=8, boundary=100.0, noise_reading="brownian",
                  normalization="orthonormal"):
    basis = es.FourierBasis([10.0, 10.0], K, normalization=normalization)
    density = es.Gaussian([5.0, 5.0], np.eye(2) * 0.25)
    return es.ErgodicProblem(es.unicycle(sigma, noise_reading=noise_reading), basis, density, explored=(0, 1), q=100.0, qf=1000.0,
                             R=np.diag([0.1, 0.1]), x0=[8.0, 8.0, 0.0, np.pi / 2], dt=dt, horizon=horizon,
                             boundary=boundary)


# The noise, horizon and start of the small unicycle problems the file tests solve (20 steps of 0.05 s).
SMALL_RUN = {"noise": {"sigma": 0.2}, "horizon": {"T": 1.0, "dt": 0.05}, "initial": {"x0": [8.0, 8.0, 0.0, 1.57]}}


def toml_text(tables: dict) -> str:
    """The TOML text of {section: {key: value}} (numbers, strings, booleans and lists of them:
    their JSON spelling is TOML's)."""
    return "".join(f"[{section}]\n" + "".join(f"{key} = {json.dumps(value)}\n" for key, value in table.items())
                   for section, table in tables.items())


def paper_guess(horizon=1000):
    u = np.zeros((horizon, 2))
    u[:, 0], u[:, 1] = 0.05, 0.1
    return u


@contextlib.contextmanager
def compiled_programs():
    """Collect the names of the jitted functions XLA compiles inside the block (JAX's own log)."""
    names = []

    class Catch(logging.Handler):
        def emit(self, record):
            match = re.match(r"Compiling jit\((\w+)\)", record.getMessage())
            if match:
                names.append(match.group(1))

    handler = Catch()
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    try:
        with jax.log_compiles(True):
            yield names
    finally:
        logger.removeHandler(handler)


def tiny_problem_file(sigma=None, dt=0.05, max_iterations=3, method=None, guess=None) -> str:
    """The text of a problem file small enough for CLI tests: a unicycle on a Gaussian, K = 3, T = 1 s.

    ``sigma=None`` leaves out the [noise] section, ``method``/``guess`` their [solver] keys."""
    noise = "" if sigma is None else f"[noise]\nsigma = {sigma}\n"
    solver = (f'method = "{method}"\n' if method else "") + f"max_iterations = {max_iterations}\n" + \
        (f"guess = [{guess[0]}, {guess[1]}]\n" if guess else "")
    return ("\n[domain]\nlengths = [10.0, 10.0]\nK = 3\n[density]\ntype = \"gaussian\"\nmean = [5.0, 5.0]\n"
            "cov = [[1.0, 0.0], [0.0, 1.0]]\n[dynamics]\nmodel = \"unicycle\"\n" + noise +
            f"[horizon]\nT = 1.0\ndt = {dt}\n[initial]\nx0 = [8.0, 8.0, 0.0, 1.57]\n[solver]\n" + solver)


def open_loop_gradient(problem, u):
    """dJ/du of the noise-free rollout cost, by autodiff through the rollout (independent of the solver)."""
    def cost(v):
        def step(x, inp):
            uk, k = inp
            return problem.step_mean(x, uk), problem.stage_cost(x, uk, k)
        xN, c = jax.lax.scan(step, problem.initial_state, (v, jnp.arange(problem.horizon)))
        return jnp.sum(c) + problem.final_cost(xN)
    value, grad = jax.jit(jax.value_and_grad(cost))(jnp.asarray(u))
    return np.asarray(grad), float(value)


class CommandResult:
    """A command's exit status ``rc`` and what it wrote to stderr, ``text``."""

    def __init__(self, rc, text):
        self.rc, self.text = rc, text


def stderr_of(function, argv) -> CommandResult:
    """Run ``function(argv)`` (a command's ``main``) with its stderr captured; a usage mistake's
    SystemExit (argparse) gives its code."""
    import io
    buffer = io.StringIO()
    with contextlib.redirect_stderr(buffer):
        try:
            rc = function(argv)
        except SystemExit as exc:
            rc = exc.code
    return CommandResult(rc, buffer.getvalue())


def run_cli(argv) -> CommandResult:
    """``ergodic-sddp ARGV`` in this process: its exit status and its stderr."""
    from ergodic_sddp.apps import cli
    return stderr_of(cli.main, argv)


def ergodic_cost_eq21(prob, x):
    """Eq. (21) along a nominal: qf/2 z_N^T Lambda z_N + q/2 sum_k z_k^T Lambda z_k dt."""
    w = np.asarray(prob.basis.weights)
    z = x[:, prob.sensor_dim:]
    return 0.5 * prob.qf * np.sum(w * z[-1] ** 2) + 0.5 * prob.q * prob.dt * np.sum(w * z[:-1] ** 2)


# A solve's compile notice (apps.startup), its first line: progress, not an error.
NOTICE = re.compile(r"^(compiling the solver for these shapes|\w+: the solver for these shapes is compiled)")


def one_line_error(capsys) -> str:
    """The one error line of a refused command (a compile notice before it is progress, not part of
    the error)."""
    err = "\n".join(line for line in capsys.readouterr().err.strip().splitlines() if not NOTICE.match(line))
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err
