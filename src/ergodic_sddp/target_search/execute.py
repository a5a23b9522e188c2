"""Running a controller on the noisy robot while the sensor measures and the beliefs update.

One segment is one ``lax.scan`` over control steps; each step (i) computes the input from the
controller (a plan's feedback law, a sweep, a gradient step), clipped to the problem's control
bounds, (ii) takes one measurement of every target at the robot's explored coordinates and
updates the beliefs, (iii) advances the robot one Euler–Maruyama step of the problem's system.

Random numbers are keyed by (seed, absolute step): two methods run with the same seed see the
same robot noise and the same uniform draws behind the measurements (common random numbers),
so their difference on a trial is the method's, not the luck's.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import belief as bel
from ..core.programs import jit


class World(NamedTuple):
    """The simulated truth: target positions (T, dim) and an optional decoy.

    ``decoy`` (dim,) is an object the sensor mistakes for target ``decoy_target``: each step,
    with probability ``confusion``, that target's measurement is taken of the decoy instead."""

    targets: jnp.ndarray
    decoy: jnp.ndarray
    decoy_target: int
    confusion: float


def measure(sensor, world: World, key, pos):
    """(T, 1 + m) one measurement per target from a sensor at ``pos``."""
    T = world.targets.shape[0]
    k_conf, k_meas = jax.random.split(key)
    confused = jax.random.uniform(k_conf, (T,)) < world.confusion
    confused = confused & (jnp.arange(T) == world.decoy_target)
    seen = jnp.where(confused[:, None], world.decoy[None], world.targets)
    keys = jax.random.split(k_meas, T)
    return jax.vmap(lambda k, t: sensor.sample(k, pos, t))(keys, seen)


class Segment(NamedTuple):
    states: jnp.ndarray  # (steps, n) robot states before each step
    controls: jnp.ndarray  # (steps, p)
    z: jnp.ndarray  # (steps, T, 1 + m)
    entropy: jnp.ndarray  # (steps, T) after each step's update
    spread: jnp.ndarray  # (steps, T)
    mean: jnp.ndarray  # (steps, T, dim)


@partial(jit, static_argnames=("controller", "steps"))
def run_segment(problem, sensor, grid, world, controller, params, cstate, x0, logb, key, k0, steps):
    """``steps`` control steps from robot state ``x0`` and beliefs ``logb``, starting at step ``k0``.

    ``controller(problem, params, cstate, x, i) -> (u, cstate)`` with i the step within the segment.
    Returns (end state, end beliefs, end controller state, :class:`Segment`)."""
    system, dt = problem.system, problem.dt
    explored = jnp.array(problem.agent_explored[0])
    factor = system.increment_factor(dt)

    def step(carry, i):
        x, logb, cs = carry
        u, cs = controller(problem, params, cs, x, i)
        u = problem.clip_control(u)
        k = jax.random.fold_in(key, k0 + i)
        k_meas, k_move = jax.random.split(k)
        pos = x[explored]
        z = measure(sensor, world, k_meas, pos)
        logb = bel.update(logb, sensor, grid, z, pos)
        F = system.diffusion_matrix(x, u)
        xi = jax.random.normal(k_move, (F.shape[1],))
        x_new = x + system.drift(x, u) * dt + F @ xi * factor
        mean, _ = bel.mean_and_cov(logb, grid)
        return (x_new, logb, cs), Segment(x, u, z, bel.entropy(logb), bel.spread(logb, grid), mean)

    (x, logb, cs), out = jax.lax.scan(step, (x0, logb, cstate), jnp.arange(steps))
    return x, logb, cs, out


# --- controllers: (problem, params, cstate, x, i) -> (u, cstate) ---------------------------


def plan_feedback(problem, params, cstate, x, i):
    """The plan's policy u = u_k + K_k (x - x_k) on the sensor states (params = (xs, us, K))."""
    xs, us, K = params
    return us[i] + K[i] @ (x - xs[i]), cstate
