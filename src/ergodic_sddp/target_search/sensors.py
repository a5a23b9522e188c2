"""Measurement models for target search: likelihood, sampling and Fisher information, in JAX.

A :class:`Sensor` at position x (the robot's explored coordinates) looking at a point target at
theta returns one measurement z = [d, y_1, ..., y_m]:

* d in {0, 1}: whether it detected the target, with probability q(x, theta) (``detect``);
* y (only meaningful when d = 1): a noisy reading y = h(x, theta) + sigma * xi, xi ~ N(0, I)
  (``mean`` and ``std``), with components marked ``wrap`` read as angles (residuals wrapped
  to (-pi, pi]). With probability ``outlier`` a detection's reading is clutter, uniform with
  density ``outlier_density`` per reading (1/(2 pi) for an angle).

The likelihood is p(d = 0) = 1 - q and p(d = 1, y) = q [(1 - eps) N(y; h, sigma^2) + eps rho].
The Fisher information about theta is, in closed form for eps = 0,

    I(x, theta) = grad q grad q^T / (q (1 - q)) + q J^T diag(sigma^-2) J,    J = dh/dtheta,

(the first term from the Bernoulli detection, the second from the Gaussian reading, which is
observed with probability q). With eps > 0 the clutter makes the exact information smaller and
without closed form; :meth:`Sensor.fisher` then still returns the eps = 0 value, an upper bound
that planning uses as a shape (docs/search.md).

User models are plain ``jax.numpy`` functions ``detect(x, theta) -> probability`` and
``mean(x, theta) -> (m,)``, like user dynamics; gradients come from autodiff.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..core.checks import as_float_array, positive_float
from ..core.pytree import pytree_dataclass
from ..problems.search_rules import sensor_parameters

_TINY = 1e-12  # detection probabilities are kept in [TINY, 1 - TINY] inside the logarithms


def _wrap(angle):
    return jnp.mod(angle + jnp.pi, 2 * jnp.pi) - jnp.pi


@pytree_dataclass(static=("detect", "mean", "wrap", "name"))
class Sensor:
    """A detection sensor with an optional noisy reading (module docstring).

    Args:
        detect: ``(params, x, theta) -> q``, the detection probability.
        mean: ``(params, x, theta) -> (m,)``, the noise-free reading, or None (detector only).
        std: (m,) standard deviations of the reading.
        wrap: m booleans: which readings are angles.
        outlier: probability that a detection's reading is clutter (0 <= eps < 1).
        outlier_density: the clutter density per reading (default 1 / (2 pi)).
        params: numbers the functions read (pytree leaves: changing them does not recompile).
        name: a label for files and figures.

    Raises:
        TypeError: ``detect`` is not a function.
        ValueError: ``std`` without a reading or not one value > 0 per reading, ``wrap`` not one flag
            per reading, ``outlier`` not in [0, 1), or ``outlier_density`` <= 0.
    """

    detect: Callable
    mean: Callable | None = None
    std: jnp.ndarray = None
    wrap: tuple = ()
    outlier: float = 0.0
    outlier_density: float = 1.0 / (2 * np.pi)
    params: dict = None
    name: str = "sensor"

    def __post_init__(self):
        if not callable(self.detect):
            raise TypeError("detect: expected a function (params, x, theta) -> detection probability")
        std = np.zeros(0) if self.std is None else as_float_array(self.std, "std", ndim=1)
        if self.mean is None and std.size:
            raise ValueError("std: given, but the sensor has no reading (mean is None)")
        if self.mean is not None and (std.size == 0 or np.any(std <= 0)):
            raise ValueError("std: a sensor with a reading needs one standard deviation > 0 per reading")
        wrap = tuple(bool(w) for w in self.wrap) if self.wrap else (False,) * std.size
        if len(wrap) != std.size:
            raise ValueError(f"wrap: expected {std.size} flags (one per reading), got {len(wrap)}")
        eps = positive_float(self.outlier, "outlier", allow_zero=True)
        if eps >= 1:
            raise ValueError(f"outlier: must be in [0, 1), got {self.outlier}")
        object.__setattr__(self, "std", jnp.asarray(std))
        object.__setattr__(self, "wrap", wrap)
        object.__setattr__(self, "outlier", eps)
        object.__setattr__(self, "outlier_density", positive_float(self.outlier_density, "outlier_density"))
        object.__setattr__(
            self,
            "params",
            {} if self.params is None else {k: jnp.asarray(v, dtype=float) for k, v in self.params.items()},
        )

    # --- sizes ---------------------------------------------------------------------
    @property
    def readings(self) -> int:
        """m, the number of readings besides the detection flag."""
        return int(self.std.shape[0])

    @property
    def measurement_size(self) -> int:
        return 1 + self.readings

    # --- the model -----------------------------------------------------------------
    def probability(self, x, theta):
        """q(x, theta), kept inside [TINY, 1 - TINY]."""
        return jnp.clip(self.detect(self.params, x, theta), _TINY, 1.0 - _TINY)

    def _residual(self, y, x, theta):
        r = y - self.mean(self.params, x, theta)
        return jnp.where(jnp.array(self.wrap), _wrap(r), r)

    def loglik(self, z, x, theta):
        """log p(z | theta) for a sensor at x: z = [d, y...]."""
        q = self.probability(x, theta)
        d = z[0]
        out = d * jnp.log(q) + (1.0 - d) * jnp.log1p(-q)
        if self.mean is None:
            return out
        r = self._residual(z[1:], x, theta) / self.std
        gauss = jnp.sum(-0.5 * r**2 - jnp.log(self.std) - 0.5 * jnp.log(2 * jnp.pi))
        rho = self.readings * jnp.log(self.outlier_density)
        reading = jnp.logaddexp(jnp.log1p(-self.outlier) + gauss, jnp.log(jnp.maximum(self.outlier, 1e-300)) + rho)
        return out + d * reading

    def sample(self, key, x, theta):
        """One measurement z drawn from the model for a target at theta."""
        k_det, k_noise, k_out, k_clutter = jax.random.split(key, 4)
        d = (jax.random.uniform(k_det) < self.probability(x, theta)).astype(float)
        if self.mean is None:
            return d[None]
        y = self.mean(self.params, x, theta) + self.std * jax.random.normal(k_noise, self.std.shape)
        clutter = (jax.random.uniform(k_clutter, self.std.shape) - 0.5) / self.outlier_density
        y = jnp.where(jax.random.uniform(k_out) < self.outlier, clutter, y)
        y = jnp.where(jnp.array(self.wrap), _wrap(y), y)
        return jnp.concatenate([d[None], d * y])

    def fisher(self, x, theta):
        """The expected Fisher information about theta, (dim, dim) (module docstring; eps = 0)."""
        q = self.probability(x, theta)
        gq = jax.grad(lambda t: self.detect(self.params, x, t))(theta)
        info = jnp.outer(gq, gq) / (q * (1.0 - q))
        if self.mean is None:
            return info
        J = jax.jacfwd(lambda t: self.mean(self.params, x, t))(theta)
        return info + q * (J.T / self.std**2) @ J


# --- built-in models --------------------------------------------------------------------


def _gaussian_falloff(params, x, theta):
    r2 = jnp.sum((theta - x) ** 2)
    return params["p_max"] * jnp.exp(-0.5 * r2 / params["range"] ** 2)


def _detector_probability(params, x, theta):
    pf = params["false_alarm"]
    return pf + (1.0 - pf) * _gaussian_falloff(params, x, theta)


def _bearing(params, x, theta):
    d = theta - x
    return jnp.arctan2(d[1], d[0])[None]


def range_detector(range: float = 1.0, p_max: float = 0.9, false_alarm: float = 0.01) -> Sensor:
    """Binary detector: q = pf + (1 - pf) p_max exp(-r^2 / (2 range^2)), r the distance to the target.

    Args:
        range: the distance scale of detection (domain units, > 0): detection becomes unlikely beyond
            about 2 * ``range``.
        p_max: the probability of a detection at the target, in (0, 1).
        false_alarm: the probability pf of a detection when the target is far away, in [0, 1).

    Raises:
        TypeError: a parameter that is not a number.
        ValueError: ``range`` <= 0, or a probability out of its range.
    """
    params = sensor_parameters("range_detector", {"range": range, "p_max": p_max, "false_alarm": false_alarm})
    return Sensor(detect=_detector_probability, params=params, name="range_detector")


def bearing_sensor(range: float = 2.0, std: float = 0.1, p_max: float = 0.9, outlier: float = 0.05) -> Sensor:
    """A bearing (direction) sensor with a range limit: it sees the target with probability
    p_max exp(-r^2 / (2 range^2)) and then reads atan2 of the direction to it plus N(0, std^2)
    radians; a fraction ``outlier`` of its readings are clutter, uniform over the circle.

    Args:
        range: the distance scale of detection (domain units, > 0).
        std: the bearing noise's standard deviation (radians, > 0).
        p_max: the probability of a detection at the target, in (0, 1).
        outlier: the fraction of readings that are clutter, in [0, 1).

    Raises:
        TypeError: a parameter that is not a number.
        ValueError: ``range`` or ``std`` <= 0, or a probability out of its range.
    """
    checked = sensor_parameters("bearing_sensor", {"range": range, "p_max": p_max, "std": std, "outlier": outlier})
    params = {"range": checked["range"], "p_max": checked["p_max"]}
    return Sensor(
        detect=_gaussian_falloff,
        mean=_bearing,
        std=[checked["std"]],
        wrap=(True,),
        outlier=outlier,
        params=params,
        name="bearing_sensor",
    )


_USER_CACHE: dict = {}


def user_sensor(detect, mean=None, std=None, wrap=(), outlier: float = 0.0, name: str = "user_sensor") -> Sensor:
    """A sensor from plain ``jax.numpy`` functions ``detect(x, theta)`` and ``mean(x, theta)``.

    The same functions give the same compiled programs (the wrappers are cached per function).

    Args:
        detect: ``detect(x, theta) -> q``, the detection probability of a sensor at ``x`` for a target
            at ``theta`` (both (dim,) in domain units).
        mean: ``mean(x, theta) -> (m,)``, the noise-free reading, or None (a detector only).
        std, wrap, outlier, name: as for :class:`Sensor`.

    Raises:
        TypeError: ``detect`` or ``mean`` is not a function.
        ValueError: as for :class:`Sensor`.
    """
    for label, fn in (("detect", detect), ("mean", mean)):
        if fn is not None and not callable(fn):
            raise TypeError(f"{label}: expected a function (x, theta) -> ...")
    key = (detect, mean)
    if key not in _USER_CACHE:
        _USER_CACHE[key] = (
            lambda p, x, t: detect(x, t),
            None if mean is None else (lambda p, x, t: jnp.atleast_1d(mean(x, t))),
        )
    d, m = _USER_CACHE[key]
    return Sensor(detect=d, mean=m, std=std, wrap=wrap, outlier=outlier, name=name)


SENSORS: dict[str, Callable[..., Sensor]] = {"range_detector": range_detector, "bearing_sensor": bearing_sensor}
