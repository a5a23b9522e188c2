"""The solved policy, one control step at a time, for a robot's loop.

    policy = es.Policy(solution, problem)
    for k in range(problem.horizon):
        u = policy(k, x_measured)          # or policy(t, x_measured) with a float time t

u = clip(u_k + K_k (s - s_k)) is eq. (9) with the input held over [k dt, (k+1) dt), exactly as
:func:`~ergodic_sddp.simulate` applies it: s = [x; z] for an ergodic problem, where the
auxiliary states z (eq. 20) are integrated by the policy itself from the measured sensor
states, z_{k+1} = z_k + (G(chi(x_k)) - phi) dt. By default only the gains on the sensor states
are used (the paper's closed loop, §IV), so z does not change u; ``feedback="full"`` uses
them all. Control limits of the problem are honoured.

Steps must come in order: 0, 1, 2, ... (asking again for the current step with a newer
measurement is allowed; it replaces that step's measurement). :meth:`Policy.reset` starts over.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from ..core.checks import as_float_array, require_float64
from .feedback import acting_states, solution_arrays
from ..core.programs import jit


class Policy:
    """Callable ``policy(t_index_or_time, x_measured) -> u`` (see the module docstring).

    Args:
        solution: a :class:`~ergodic_sddp.Solution` (or anything with ``x``, ``u``, ``K``).
        problem: the problem it solves.
        feedback: ``"states"`` (default: the gains on ``feedback_states``, by default the
            problem's sensor states), ``"full"`` or ``"none"`` (open loop).
        feedback_states: indices of the (augmented) state whose gains are used, for ``"states"``.

    Calling it: ``policy(k, x_measured)`` with the step index k (or a time t in seconds, step
    floor(t / dt)) and the measured sensor state (n_s,) returns the input u (p,), clipped to the
    problem's control limits. Steps come in order, one per call (the policy integrates the coverage
    z from the measurements itself); ``reset()`` starts again at step 0.

    Raises:
        TypeError: ``solution`` has no ``x``, ``u`` and ``K``; at a call, a ``t`` that is neither a step
            index nor a time.
        ValueError: arrays of ``solution`` that do not fit ``problem``, an unknown ``feedback``,
            ``feedback_states`` out of range or repeated; at a call, an ``x_measured`` of another shape,
            a step outside the horizon or out of order.
        RuntimeError: JAX's float64 was switched off after the package turned it on.
    """

    def __init__(self, solution, problem, feedback: str = "states", feedback_states=None):
        require_float64("Policy")
        n = problem.state_dim
        x, u, K = solution_arrays(solution, problem, "solution")
        keep = acting_states(problem, feedback, feedback_states)
        mask = np.zeros(n)
        mask[list(keep)] = 1.0
        self.problem, self.feedback_states = problem, keep
        self._K, self._x, self._u = K * mask, x, u
        self.sensor_dim = int(getattr(problem, "sensor_dim", n))
        rate = getattr(problem, "accumulator_rate", None)
        self._advance = None if rate is None else jit(lambda z, x: z + rate(x) * problem.dt)
        self._control = jit(lambda u, K, s, s_nom: problem.clip_control(u + K @ (s - s_nom)))
        self.reset()

    def reset(self) -> None:
        """Start again at step 0 (z back to its initial value)."""
        s0 = np.asarray(self.problem.initial_state)
        self._z = jnp.asarray(s0[self.sensor_dim :])
        self._step, self._last_x = None, None

    @property
    def z(self) -> np.ndarray:
        """The auxiliary states z at the current step (empty for a problem without them)."""
        return np.asarray(self._z)

    @property
    def step_index(self) -> int | None:
        """The current step: the one of the last call (None before the first call, after reset)."""
        return self._step

    def index_of(self, t) -> int:
        """An integer is a step index; a float is a time in seconds (the step whose interval holds it)."""
        if isinstance(t, (bool, np.bool_, str, bytes, complex, np.complexfloating)):
            raise TypeError(f"t: expected a step index (int) or a time (float), got {t!r}")
        if isinstance(t, (int, np.integer)):
            k = int(t)
        else:
            t = float(t)
            if not math.isfinite(t):
                raise ValueError(f"t: must be finite, got {t}")
            k = math.floor(t / self.problem.dt + 1e-9)  # zero-order hold; 1e-9 absorbs k*dt round-off
        if not 0 <= k < self.problem.horizon:
            given = f"{k}" if abs(k) < 10**15 else f"{k:.3g}"  # not a 300-digit integer for t = 1e300
            raise ValueError(f"t: step {given} is outside the horizon [0, {self.problem.horizon - 1}]")
        return k

    def __call__(self, t, x_measured) -> np.ndarray:
        k = self.index_of(t)
        x = jnp.asarray(as_float_array(x_measured, "x_measured", shape=(self.sensor_dim,)))
        expected = 0 if self._step is None else self._step + 1
        if k == expected and self._step is not None and self._advance is not None:
            self._z = self._advance(self._z, self._last_x)  # z_{k} from the measurement at step k-1
        elif k != expected and k != self._step:
            # the policy feeds back on z, the coverage accumulated from every earlier measurement:
            # a skipped step would leave z without it
            after = (
                "as the first call (the first is step 0, t < dt)" if self._step is None else f"after step {self._step}"
            )
            raise ValueError(
                f"t: steps must come in order, one per call; got step {k} {after} (call reset() to start again)"
            )
        self._step, self._last_x = k, x
        s = jnp.concatenate([x, self._z])
        return np.asarray(self._control(jnp.asarray(self._u[k]), jnp.asarray(self._K[k]), s, jnp.asarray(self._x[k])))
