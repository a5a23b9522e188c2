"""Baseline searchers that run on the same robot, targets and noise as the ergodic search.

* ``lawnmower``: a boustrophedon sweep. Lanes parallel to the first axis, ``lane`` apart,
  the first half a lane from the edge; the robot drives to each waypoint in turn at the speed
  limit and, after the last lane, sweeps back the way it came. When it has found something
  (:class:`Finds`: a round with a detection of a target not yet localised) it localises as
  ``greedy`` does, on the EID of what it found, and then resumes the sweep at the waypoint it
  was heading to.
* ``greedy``: information-greedy steering: the input points along the gradient of the current
  EID smoothed by a Gaussian kernel of width ``smoothing`` (default a sixth of the shorter
  side), as fast as the speed box allows in that direction. The EID itself is flat (zero
  gradient) wherever the belief gives the sensor nothing to learn, and its Fourier
  reconstruction rings there; the smoothed field points to the nearest information everywhere.
* ``ddp``: the ergodic search planned by DDP instead of S-DDP (in ``loop``).
* ``fixed``: the ergodic search whose phi stays the EID of the prior: re-planned from the
  measured state, never from the measurements (in ``loop``).

The sweep and the greedy law command a velocity, so they need a robot whose input is the
velocity of its explored coordinates (the single integrator) and a symmetric box on the input
whose smallest half-width is the speed limit; other robots are refused with a one-line error.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def speed_limit(problem) -> float:
    """The largest speed every axis may take: the smallest half-width of a symmetric control box."""
    if problem.control_bounds is None:
        raise ValueError("limits: the lawnmower and greedy baselines need a speed limit (a [limits] box)")
    lo, hi = (np.asarray(b) for b in problem.control_bounds)
    if not np.allclose(lo, -hi) or not np.all(np.isfinite(hi)):
        raise ValueError("limits: the baselines need a finite symmetric box, lower = -upper")
    return float(hi.min())


def check_velocity_robot(problem) -> None:
    """Refuse robots whose input is not the velocity of the explored coordinates."""
    nx, p = problem.sensor_dim, problem.control_dim
    explored = problem.agent_explored
    x = jnp.linspace(0.3, 0.7, nx)
    u = jnp.linspace(-0.5, 0.4, p)
    ok = (
        len(explored) == 1
        and p == len(explored[0])
        and np.allclose(np.asarray(problem.system.drift(x, u))[list(explored[0])], np.asarray(u))
    )
    if not ok:
        raise ValueError(
            "dynamics.model: the lawnmower and greedy baselines need a velocity-controlled robot "
            "(single_integrator); use methods = [\"sddp\", \"ddp\", \"fixed\"] for this one"
        )


def lawnmower_waypoints(lengths, lane: float, start) -> np.ndarray:
    """(W, 2) the sweep's waypoints there and back, starting at the corner nearest ``start``."""
    Lx, Ly = (float(v) for v in np.asarray(lengths)[:2])
    n = max(1, int(np.ceil(Ly / lane)))
    ys = (np.arange(n) + 0.5) * (Ly / n)
    margin = min(lane / 2, Lx / 4)
    if start[1] > Ly / 2:
        ys = ys[::-1]
    ends = (margin, Lx - margin) if start[0] <= Lx / 2 else (Lx - margin, margin)
    pts = []
    for j, y in enumerate(ys):
        a, b = ends if j % 2 == 0 else ends[::-1]
        pts += [(a, y), (b, y)]
    pts = np.asarray(pts)
    return np.concatenate([pts, pts[-2:0:-1]]) if len(pts) > 2 else pts


def lawnmower(problem, params, cstate, x, i):
    """Drive to waypoint ``cstate`` at the speed limit, landing on it (the last step is shorter);
    the next waypoint once within a quarter step of it (the noise may keep it from landing exactly)."""
    waypoints, vmax = params
    explored = jnp.array(problem.agent_explored[0])
    pos = x[explored]
    W = waypoints.shape[0]
    reach = 0.25 * vmax * problem.dt
    close = jnp.linalg.norm(waypoints[cstate] - pos) <= reach
    cstate = jnp.where(close, (cstate + 1) % W, cstate)
    d = waypoints[cstate] - pos
    dist = jnp.linalg.norm(d)
    speed = jnp.minimum(vmax, dist / problem.dt)
    return d / jnp.maximum(dist, 1e-12) * speed, cstate


def greedy_params(eid_values, points, lengths, vmax, smoothing=None):
    """(log EID at the points, points, kernel width, speed limit) for :func:`greedy`."""
    ell = float(np.min(np.asarray(lengths)) / 6) if smoothing is None else float(smoothing)
    return (jnp.log(jnp.asarray(eid_values).ravel()), jnp.asarray(points), ell, vmax)


def greedy(problem, params, cstate, x, i):
    """Steer up the gradient of log sum_c phi(c) exp(-|p - c|^2 / (2 ell^2)) (module docstring)."""
    log_phi, points, ell, vmax = params
    explored = jnp.array(problem.agent_explored[0])
    field = lambda p: jax.scipy.special.logsumexp(log_phi - jnp.sum((p - points) ** 2, axis=-1) / (2 * ell**2))
    g = jax.grad(field)(x[explored])
    # the point of the speed box along the gradient: full speed on the steeper axis
    return vmax * g / jnp.maximum(jnp.max(jnp.abs(g)), 1e-300), cstate


class Finds:
    """The targets the lawnmower is localising, decided once a round (as every method adapts).

    A round with a detection of target j that is not yet localised starts (or continues) its
    localisation; a round without one counts as a miss, and after ``patience`` such rounds in a
    row the sweep resumes (a false alarm, or a target the robot lost); a localised target is done.
    """

    def __init__(self, targets: int, patience: int = 1):
        self.misses = np.full(int(targets), -1)  # -1: not being localised
        self.patience = int(patience)

    def update(self, detected, localised) -> np.ndarray:
        """(targets,) booleans: the targets to localise in the next round, from this round's
        ``detected`` (targets,) and ``localised`` (targets,) booleans."""
        detected, localised = np.asarray(detected, bool), np.asarray(localised, bool)
        hunting = self.misses >= 0
        self.misses = np.where(detected, 0, np.where(hunting, self.misses + 1, -1))
        self.misses = np.where(localised | (self.misses > self.patience), -1, self.misses)
        return self.misses >= 0
