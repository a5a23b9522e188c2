"""Problem assembly: the discrete-time Bolza problems that the solver accepts.

Discretization (docs/decisions.md): x_{k+1} = x_k + f(x_k, u_k) dt + F(x_k, u_k) xi c with
xi ~ N(0, I_m) and c = sqrt(dt) (Brownian) or dt (per-step reading), and cost

    J = sum_{k<N} l(x_k, u_k, k dt) dt + h(x_N).

Every problem exposes the same small interface to the solver and the simulator:
``step_mean``, ``noise_columns``, ``stage_cost``, ``final_cost``, ``stage_terms``,
``final_terms``, ``initial_state``, ``horizon``, ``dt`` and ``block_form()``.
"""

from __future__ import annotations

import dataclasses
import warnings
from functools import partial
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..core.checks import as_float_array, outside_domain, positive_float, positive_int, spd_matrix
from ..core.checks import OutsideDomainWarning  # noqa: F401 (defined with the checks: read without JAX)
from ..core.pytree import NotCarried, pytree_dataclass, unchecked
from .basis import FourierBasis
from .dynamics import StochasticSystem
from .metric import balanced_weights
from ..core.resources import check_solver_memory, check_work, estimate
from ..core.programs import jit


@dataclasses.dataclass(frozen=True)
class BlockForm:
    """The block structure of an accumulator-augmented problem (state s = [x; z]).

    A problem declares this form when (i) z enters neither the dynamics nor the noise
    of x, (ii) z_{k+1} = z_k + a(x_k) with a depending on x only, and (iii) the cost is
    separable: stage c(x, u, k) + 1/2 z^T diag(w_stage) z, final c_f(x) + 1/2 z^T diag(w_final) z.
    The ergodic problem of eqs. (20)-(23) has exactly this form, with a(x) = dt (G(chi) - phi).
    The structured backward pass (solver.py) then costs O(n_z^2 (n_x + p)) per step.
    """

    n_sensor: int
    sensor_step_mean: Callable  # (x, u) -> (n_x,)
    sensor_noise_columns: Callable  # (x, u) -> (n_x, m), already scaled by the increment factor
    sensor_stage_cost: Callable  # (x, u, k) -> scalar, already multiplied by dt
    sensor_final_cost: Callable  # x -> scalar
    accumulator_step: Callable  # x -> (n_z,)
    z_stage_weight: jnp.ndarray  # (n_z,), already multiplied by dt
    z_final_weight: jnp.ndarray  # (n_z,)


class _ProblemInterface:
    """Shared discrete-time interface; subclasses supply the continuous-time pieces."""

    step_mask = None  # (N,) 0 on the padding steps of a re-plan problem (PaddedProblem); None: every step

    def noise_columns(self, x, u):
        """The discrete noise columns F(x, u) c, shape (n, m) (module docstring)."""
        return self.diffusion(x, u) * self.system.increment_factor(self.dt)

    def step_mean(self, x, u):
        return x + self.drift(x, u) * self.dt

    def stage_cost(self, x, u, k):
        return sum(self.stage_terms(x, u, k).values())

    def final_cost(self, x):
        return sum(self.final_terms(x).values())

    @property
    def duration(self) -> float:
        return float(self.horizon * self.dt)

    def block_form(self) -> BlockForm | None:
        return None

    def clip_control(self, u):
        """The input the actuator applies: u clipped to ``control_bounds`` (if any)."""
        if self.control_bounds is None:
            return u
        lo, hi = self.control_bounds
        return jnp.clip(u, lo, hi)


def _check_bounds(bounds, p=None):
    """(lower, upper) arrays with lower < upper (entries may be -inf / inf), or None."""
    if bounds is None:
        return None
    try:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds)
    except (TypeError, ValueError):
        raise ValueError("control_bounds: expected (lower, upper), two arrays of length p") from None
    if lo.ndim != 1 or lo.shape != hi.shape or (p is not None and lo.size != p):
        want = f"length {p}" if p is not None else "equal length"
        raise ValueError(f"control_bounds: lower and upper must be 1-D of {want}, got {lo.shape} and {hi.shape}")
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo >= hi):
        raise ValueError("control_bounds: need lower < upper in every entry (use -inf/inf for no limit)")
    return (jnp.asarray(lo), jnp.asarray(hi))


def _check_explored(explored, dim, n):
    """A tuple of ``dim`` state indices, or (several agents) a tuple of such tuples."""
    multi = len(explored) > 0 and all(isinstance(e, (tuple, list, np.ndarray)) for e in explored)
    leaves = [i for e in explored for i in np.atleast_1d(e)] if multi else list(np.atleast_1d(explored))
    if any(isinstance(i, (bool, np.bool_)) or not float(i).is_integer() for i in leaves):
        raise ValueError(f"explored: expected integer state indices (not booleans or fractions), got {explored}")
    groups = (
        [tuple(int(i) for i in np.atleast_1d(e)) for e in explored]
        if multi
        else [tuple(int(i) for i in np.atleast_1d(explored))]
    )
    flat = [i for g in groups for i in g]
    if any(len(g) != dim for g in groups):
        raise ValueError(f"explored: need {dim} state indices (one per basis dimension) per agent, got {explored}")
    if any(i < 0 or i >= n for i in flat) or len(set(flat)) != len(flat):
        raise ValueError(f"explored: indices must be distinct and in [0, {n - 1}], got {explored}")
    return tuple(groups) if multi else groups[0]


def _warn_outside(x0, explored, lengths) -> None:
    text = outside_domain(x0, explored, lengths)
    if text is not None:
        warnings.warn(text, OutsideDomainWarning, stacklevel=4)


@partial(jit, static_argnums=(0, 1))
def _inputs_moved(drift, diffusion, xs, us):
    """(points, p): which inputs change f or F at each (x, u); compiled once per pair of functions."""

    def moves(x, u):
        jf = jax.jacfwd(drift, argnums=1)(x, u)
        if diffusion is None:
            return jnp.any(jf != 0, axis=0)
        jF = jax.jacfwd(lambda x, u: jnp.asarray(diffusion(x, u)), argnums=1)(x, u)
        return jnp.any(jf != 0, axis=0) | jnp.any(jF.reshape(-1, u.shape[0]) != 0, axis=0)

    return jax.vmap(moves)(xs, us)


def _check_sensor_system(system, x0, n_controls):
    """Shapes of f and F in the user's sizes (sensor state x0, inputs = size of R), and no phantom input.

    An input that moves neither the drift nor the diffusion at x0 and at two random points would
    only be penalized by R: it is almost surely an R larger than the model's input."""
    n = x0.size
    u0 = jnp.zeros(n_controls)
    try:
        f = jax.eval_shape(system.drift, jnp.asarray(x0), u0)
        F = jax.eval_shape(system.diffusion_matrix, jnp.asarray(x0), u0)
    except Exception as exc:  # user functions: name the sizes they were given
        raise ValueError(
            f"x0: the system could not be evaluated at x0 of length {n} and u of length {n_controls} "
            f"(the size of R): {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        ) from None
    if f.shape != (n,):
        raise ValueError(
            f"drift: f(x, u) returned shape {f.shape}; it must be ({n},), the length of x0 (u has {n_controls} entries)"
        )
    if len(F.shape) != 2 or F.shape[0] != n:
        raise ValueError(
            f"diffusion: F(x, u) returned shape {F.shape}; it needs {n} rows (one per entry of x0) "
            "and one column per noise input"
        )
    rng = np.random.default_rng(0)
    xs = np.stack([x0, x0 + rng.normal(size=n), x0 + rng.normal(size=n)])
    us = np.stack([np.full(n_controls, 0.1), rng.normal(size=n_controls), rng.normal(size=n_controls)])
    moved = np.asarray(_inputs_moved(system.drift, system.diffusion, jnp.asarray(xs), jnp.asarray(us))).any(axis=0)
    if not moved.all():
        idle = [int(j) for j in np.flatnonzero(~moved)]
        raise ValueError(
            f"R: is {n_controls}x{n_controls}, so the system would have {n_controls} inputs, but "
            f"input {', '.join(map(str, idle))} (counting from 0) moves neither the drift nor the "
            "diffusion; give R the size of the model's input"
        )


def _check_dt_horizon(dt, horizon):
    positive_float(dt, "dt")
    positive_int(horizon, "horizon", minimum=1)
    check_work(estimate(horizon=horizon), {"steps": "horizon"})  # before any per-step array is made


@pytree_dataclass(static=("running_cost", "terminal_cost", "horizon"))
class ControlProblem(_ProblemInterface):
    """A stochastic optimal control problem, eq. (2), in discrete time.

    Args:
        system: the :class:`StochasticSystem`.
        running_cost: ``l(x, u, t) -> scalar``.
        terminal_cost: ``h(x) -> scalar``.
        x0: (n,) initial state.
        dt: time step (> 0).
        horizon: number of steps N (>= 1).
        control_bounds: optional (lower, upper) box on u, handled inside the solver.
    """

    system: StochasticSystem
    running_cost: Callable
    terminal_cost: Callable
    x0: jnp.ndarray
    dt: float
    horizon: int
    control_bounds: tuple | None = None

    def __post_init__(self):
        if not isinstance(self.system, StochasticSystem):
            raise TypeError("system: expected an ergodic_sddp.StochasticSystem")
        for name in ("running_cost", "terminal_cost"):
            if not callable(getattr(self, name)):
                raise TypeError(f"{name}: expected a function")
        x0 = as_float_array(self.x0, "x0", ndim=1)
        _check_dt_horizon(self.dt, self.horizon)
        object.__setattr__(self, "x0", jnp.asarray(x0))
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "control_bounds", _check_bounds(self.control_bounds))

    @property
    def state_dim(self) -> int:
        return int(self.x0.shape[0])

    @property
    def initial_state(self):
        return self.x0

    def drift(self, x, u):
        return self.system.drift(x, u)

    def diffusion(self, x, u):
        return self.system.diffusion_matrix(x, u)

    def stage_terms(self, x, u, k):
        return {"cost": self.running_cost(x, u, k * self.dt) * self.dt}

    def final_terms(self, x):
        return {"cost": self.terminal_cost(x)}

    @property
    def default_feedback_states(self):
        return tuple(range(self.state_dim))


@pytree_dataclass(static=("explored", "horizon"), not_carried=("density",))
class ErgodicProblem(_ProblemInterface):
    """The ergodic exploration problem of eqs. (18)–(23) on the augmented state [x; z].

    Cost (eq. 22 discretized, docs/decisions.md):
        sum_{k<N} [q/2 z_k^T Lambda z_k + 1/2 u_k^T R u_k + b(chi_k)] dt + qf/2 z_N^T Lambda z_N
    with z_{k+1} = z_k + (G(chi_k) - phi) dt, z_0 = 0 (eq. 20), so that with q = 0,
    qf = 2/T^2 the metric equals eq. (14) with c_k = (1/N) sum_k G_k(chi_k) exactly.

    Boundary penalty b (docs/decisions.md, "Leaving the domain"): the cosine basis cannot
    tell a point outside M from its mirror image inside, so we add
        b(chi) = boundary/2 * sum_i [max(0, -chi_i)^2 + max(0, chi_i - L_i)^2],
    zero inside M and quadratic outside; ``boundary = 0`` gives the paper's cost exactly.

    Args:
        system: the sensor's :class:`StochasticSystem` (state x of size n_x).
        basis: a :class:`FourierBasis` on the domain.
        density: a density with ``.pdf``: one of the library's or your own object (numpy or JAX);
            renormalized on the domain. The compiled programs read only its coefficients phi, so
            the density is not carried into them: problems that differ only in their density
            objects share one compiled solver (a problem JAX rebuilds from its leaves holds a
            placeholder there).
        explored: indices of x that form chi (one per basis dimension); for a team of agents
            (:func:`~ergodic_sddp.problems.dynamics.team`) one such tuple per agent.
        q, qf: running and terminal weights of eq. (21), >= 0. Left out (None, the default), each
            is the balanced weight for this map and horizon T
            (:func:`~ergodic_sddp.problems.metric.balanced_weights`: q = 2000 / (e0 T^3),
            qf = 2000 / (e0 T^2), e0 the metric of a sensor that never moves), the rule a problem file's left-out [cost] q, qf follow too, so the
            API and ``ergodic-sddp solve`` build the same problem. The paper's own weights are
            q = 100, qf = 1000 with ``FourierBasis(..., normalization="area")``.
        R: (p, p) symmetric positive definite control weight.
        x0: (n_x,) initial sensor state (z starts at 0).
        dt, horizon: step and number of steps (T = horizon * dt).
        boundary: weight of the boundary penalty (>= 0; default 100).
        control_bounds: optional (lower, upper) box on u, handled inside the solver.
        z0: optional initial auxiliary state (default 0, eq. 20); a re-plan from a measured state
            mid-run starts from the z accumulated so far.
    """

    system: StochasticSystem
    basis: FourierBasis
    density: object
    explored: tuple = (0, 1)  # or, for several agents, one such tuple per agent
    q: float | None = None  # None: balanced for the map and horizon (docstring)
    qf: float | None = None
    R: jnp.ndarray = None
    x0: jnp.ndarray = None
    dt: float = 0.01
    horizon: int = 1000
    boundary: float = 100.0
    control_bounds: tuple | None = None
    z0: jnp.ndarray | None = None
    phi: jnp.ndarray = None

    def __post_init__(self):
        if not isinstance(self.system, StochasticSystem):
            raise TypeError("system: expected an ergodic_sddp.StochasticSystem")
        if not isinstance(self.basis, FourierBasis):
            raise TypeError("basis: expected an ergodic_sddp.FourierBasis")
        if isinstance(self.density, NotCarried):
            raise TypeError(self.density.message())
        if not callable(getattr(self.density, "pdf", None)):
            raise TypeError("density: expected a density with a .pdf(points) method")
        if self.x0 is None:
            raise ValueError("x0: the initial sensor state is required")
        x0 = as_float_array(self.x0, "x0", ndim=1)
        explored = _check_explored(self.explored, self.basis.dim, x0.size)
        _warn_outside(x0, explored, np.asarray(self.basis.lengths))
        if self.R is None:
            raise ValueError("R: the control weight matrix is required")
        R = spd_matrix(self.R, "R")
        density_dim = getattr(self.density, "dim", self.basis.dim)
        if density_dim != self.basis.dim:
            raise ValueError(f"density: is {density_dim}-D but the basis (the domain) is {self.basis.dim}-D")
        _check_dt_horizon(self.dt, self.horizon)
        check_solver_memory(x0.size, R.shape[0], self.basis.size, self.horizon)
        _check_sensor_system(self.system, x0, R.shape[0])
        phi = self.basis.coefficients(self.density)
        q, qf = self._weights(phi)
        boundary = positive_float(self.boundary, "boundary", allow_zero=True)
        object.__setattr__(self, "control_bounds", _check_bounds(self.control_bounds, R.shape[0]))
        if self.z0 is not None:
            object.__setattr__(self, "z0", jnp.asarray(as_float_array(self.z0, "z0", shape=(self.basis.size,))))
        for name, value in (
            ("x0", jnp.asarray(x0)),
            ("explored", explored),
            ("R", jnp.asarray(R)),
            ("q", q),
            ("qf", qf),
            ("boundary", boundary),
            ("dt", float(self.dt)),
            ("phi", phi),
        ):
            object.__setattr__(self, name, value)

    def _weights(self, phi) -> tuple[float, float]:
        """(q, qf) as given, a left-out one balanced (``metric.balanced_weights``)."""
        q, qf = self.q, self.qf
        if q is None or qf is None:
            balanced = balanced_weights(self.basis, phi, self.horizon * float(self.dt))
            q, qf = (balanced[0] if q is None else q), (balanced[1] if qf is None else qf)
        return positive_float(q, "q", allow_zero=True), positive_float(qf, "qf", allow_zero=True)

    # --- sizes -------------------------------------------------------------------
    @property
    def sensor_dim(self) -> int:
        return int(self.x0.shape[0])

    @property
    def control_dim(self) -> int:
        return int(self.R.shape[0])

    @property
    def state_dim(self) -> int:
        return self.sensor_dim + self.basis.size

    @property
    def initial_state(self):
        z0 = jnp.zeros(self.basis.size) if self.z0 is None else self.z0
        return jnp.concatenate([self.x0, z0])

    @property
    def default_feedback_states(self):
        """The paper's closed loop uses the gains on the sensor states only (§IV)."""
        return tuple(range(self.sensor_dim))

    # --- pieces ------------------------------------------------------------------
    @property
    def agent_explored(self) -> tuple:
        """One tuple of explored indices per agent (a single agent: one tuple)."""
        return self.explored if isinstance(self.explored[0], tuple) else (self.explored,)

    @property
    def agents(self) -> int:
        return len(self.agent_explored)

    def chi(self, x):
        """(..., agents, dim) explored coordinates of every agent."""
        return x[..., jnp.array(self.agent_explored)]

    def boundary_penalty(self, chi):
        below = jnp.maximum(-chi, 0.0)
        above = jnp.maximum(chi - self.basis.lengths, 0.0)
        return 0.5 * self.boundary * jnp.sum(below**2 + above**2, axis=(-2, -1))

    def accumulator_rate(self, x):
        """dz/dt = G(chi) - phi, eq. (20); with several agents the time average is over all of
        them: (1/M) sum_j G(chi_j) - phi."""
        return self.accumulator_rate_from_tables(self.basis.cosine_tables(self.chi(x)))

    def accumulator_rate_from_tables(self, tables, flat: bool = True):
        """dz/dt from the cosine tables (..., agents, dim, K+1) of every agent's chi
        (:meth:`FourierBasis.cosine_tables`); the same numbers as :meth:`accumulator_rate`, with
        ``flat=False`` as a grid (..., K+1, ..., K+1) (:meth:`FourierBasis.as_grid`)."""
        if flat:
            return jnp.mean(self.basis.from_tables(tables), axis=-2) - self.phi
        grid = self.basis.from_tables(tables, flat=False)
        return jnp.mean(grid, axis=-1 - self.basis.dim) - self.basis.as_grid(self.phi)

    def ergodic_rate(self, z_squared):
        """q/2 sum_k Lambda_k z_k^2, the running ergodic term of eq. (21) per unit time, of
        ``z_squared`` = z**2 (..., (K+1)^N); linear in it, so a sum of squares gives the sum."""
        return 0.5 * self.q * jnp.sum(self.basis.weights * z_squared, axis=-1)

    def ergodic_final(self, z_squared):
        """qf/2 sum_k Lambda_k z_k^2, the terminal ergodic term of eq. (21), of ``z_squared`` = z**2."""
        return 0.5 * self.qf * jnp.sum(self.basis.weights * z_squared, axis=-1)

    def with_system(self, system: StochasticSystem) -> "ErgodicProblem":
        """This problem with another sensor system of the same sizes (its noise, say), every other
        checked number kept: phi by quadrature is most of building a problem, and a sweep over the
        noise (the study) needs it once."""
        if not isinstance(system, StochasticSystem):
            raise TypeError("system: expected an ergodic_sddp.StochasticSystem")
        _check_sensor_system(system, np.asarray(self.x0), self.control_dim)
        return self._copy(type(self), system=system)

    def _copy(self, cls, **changes):
        """This checked problem as a ``cls`` with ``changes``, nothing validated or recomputed again."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return unchecked(cls, **{**fields, **changes})

    def sensor_view(self) -> "SensorView":
        """The sensor on its own, for closed loops whose input reads the sensor states only (see
        :class:`SensorView`)."""
        return SensorView(self)

    @property
    def accumulator_bound(self) -> float:
        """An upper bound of |z_k| along any path: |z0_k| + T (max |G| + max |phi|) (eq. 20)."""
        z0 = np.abs(np.asarray(self.initial_state[self.sensor_dim :]))
        return float(np.max(z0) + self.horizon * self.dt * (self.basis.max_abs + np.max(np.abs(np.asarray(self.phi)))))

    def _split(self, s):
        return s[: self.sensor_dim], s[self.sensor_dim :]

    def drift(self, s, u):
        x, _ = self._split(s)
        return jnp.concatenate([self.system.drift(x, u), self.accumulator_rate(x)])

    def diffusion(self, s, u):
        # eq. (23): the noise acts on x only.
        x, _ = self._split(s)
        F = self.system.diffusion_matrix(x, u)
        return jnp.concatenate([F, jnp.zeros((self.basis.size, F.shape[1]))])

    def _sensor_stage(self, x, u):
        return (0.5 * u @ self.R @ u, self.boundary_penalty(self.chi(x)))

    def stage_terms(self, s, u, k):
        x, z = self._split(s)
        control, boundary = self._sensor_stage(x, u)
        return {
            "ergodic_cost": self.ergodic_rate(z**2) * self.dt,
            "control": control * self.dt,
            "boundary": boundary * self.dt,
        }

    def final_terms(self, s):
        _, z = self._split(s)
        return {"ergodic_cost": self.ergodic_final(z**2)}

    def ergodic_cost_along(self, x) -> float:
        """The ergodic cost, eq. (21) with its weights, along a state trajectory x of shape
        (N+1, n): qf/2 z_N^T Lambda z_N + q/2 sum_{k<N} z_k^T Lambda z_k dt (z read from x)."""
        z = np.asarray(x)[:, self.sensor_dim :]
        w = np.asarray(self.basis.weights)
        return float(0.5 * self.qf * np.sum(w * z[-1] ** 2) + 0.5 * self.q * self.dt * np.sum(w * z[:-1] ** 2))

    def ergodic_metric_along(self, x) -> float:
        """The ergodic metric, eq. (14), of the whole trajectory x (N+1, n): sum_k Lambda_k
        (c_k - phi_k)^2 with c_k the time average of G_k over the N steps (and the agents).
        Read from z_N = T (c - phi) (+ z_0), so it equals ``es.ergodic_metric`` of the path
        (docs/getting-started.md, "Two numbers: ergodic metric and ergodic cost")."""
        z = np.asarray(x)[-1, self.sensor_dim :]
        T = self.horizon * self.dt
        return float(np.sum(np.asarray(self.basis.weights) * z**2) / T**2)

    def metric_along(self, x) -> float:
        """Deprecated name of :meth:`ergodic_cost_along` (eq. 21, not the metric of eq. 14)."""
        warnings.warn(
            "ErgodicProblem.metric_along is ergodic_cost_along (eq. 21); for eq. (14) use ergodic_metric_along",
            DeprecationWarning,
            stacklevel=2,
        )
        return self.ergodic_cost_along(x)

    def block_form(self) -> BlockForm:
        factor = self.system.increment_factor(self.dt)
        return BlockForm(
            n_sensor=self.sensor_dim,
            sensor_step_mean=lambda x, u: x + self.system.drift(x, u) * self.dt,
            sensor_noise_columns=lambda x, u: self.system.diffusion_matrix(x, u) * factor,
            sensor_stage_cost=lambda x, u, k: sum(self._sensor_stage(x, u)) * self.dt,
            sensor_final_cost=lambda x: jnp.zeros(()),
            accumulator_step=lambda x: self.accumulator_rate(x) * self.dt,
            z_stage_weight=self.q * self.basis.weights * self.dt,
            z_final_weight=self.qf * self.basis.weights,
        )

    def restarted(self, state, remaining: int) -> "PaddedProblem":
        """This problem from the augmented ``state`` [x; z] over its first ``remaining`` steps.

        The horizon stays the same and the steps past ``remaining`` are padding (no motion, no
        cost, no noise), so every re-plan of a receding-horizon run shares one compiled solver;
        nothing is re-validated or re-integrated (the numbers are this checked problem's)."""
        nx = self.sensor_dim
        state = jnp.asarray(state)
        return self._copy(
            PaddedProblem,
            x0=state[:nx],
            z0=state[nx:],
            step_mask=jnp.asarray(np.arange(self.horizon) < remaining, dtype=float),
        )


class SensorView:
    """The sensor of an :class:`ErgodicProblem` without the coverage state z.

    When the input reads the sensor states only (the paper's closed loop, §IV), z never acts on
    the motion: it is a function of the path of chi (eq. 20). A simulation can then move the
    sensor alone and integrate z afterwards, many steps at a time
    (:mod:`ergodic_sddp.simulation.montecarlo`). The view offers what the Monte Carlo's control
    step reads of a problem, for the sensor state: ``dt``, ``state_dim``, ``drift``,
    ``diffusion``, ``clip_control``, ``block_form``, ``stage_terms`` (the control and boundary
    terms; the ergodic term needs z) and ``final_terms`` (none)."""

    def __init__(self, problem: ErgodicProblem):
        self.problem = problem
        self.dt = problem.dt
        self.state_dim = problem.sensor_dim

    def block_form(self):
        return None

    def clip_control(self, u):
        return self.problem.clip_control(u)

    def drift(self, x, u):
        return self.problem.system.drift(x, u)

    def diffusion(self, x, u):
        return self.problem.system.diffusion_matrix(x, u)

    def stage_terms(self, x, u, k):
        control, boundary = self.problem._sensor_stage(x, u)
        return {"control": control * self.dt, "boundary": boundary * self.dt}

    def final_terms(self, x):
        return {}


@pytree_dataclass(static=("explored", "horizon"), not_carried=("density",))
class PaddedProblem(ErgodicProblem):
    """An :class:`ErgodicProblem` whose last steps are padding (``step_mask`` 0 there): see
    :meth:`ErgodicProblem.restarted`."""

    step_mask: jnp.ndarray = None
