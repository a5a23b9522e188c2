"""How a path shares its time over the map, against how the map shares its information.

The map is cut into a coarse grid of cells (:data:`CELLS_ON_SHORT_SIDE` along its shortest side,
cells about square). For each cell: the share of the information (the density's integral over the
cell, from :data:`SAMPLES_PER_CELL` midpoints per side) and the share of the time (the path's
samples in it, every agent's). Their total-variation distance, half the sum of the cells'
absolute differences, is the one number: 0 when the time is shared as the information is, 1 when
no time is spent where any information is. It is coarser than the ergodic metric and reads in
the user's terms: "this region holds 30 % of the information and got 12 % of the time".
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

CELLS_ON_SHORT_SIDE = 4
SAMPLES_PER_CELL = 12


def coarse_cells(lengths) -> tuple:
    """Cells per side: CELLS_ON_SHORT_SIDE on the shortest side, about square cells elsewhere."""
    lengths = np.asarray(lengths, dtype=float)
    return tuple(int(max(1, round(CELLS_ON_SHORT_SIDE * L / lengths.min()))) for L in lengths)


def information_shares(pdf, lengths, cells) -> np.ndarray:
    """Each cell's share of the information, shape ``cells``; ``pdf(points (..., d))`` is the
    density (the midpoint rule on SAMPLES_PER_CELL points per cell side)."""
    axes = [(np.arange(n * SAMPLES_PER_CELL) + 0.5) * L / (n * SAMPLES_PER_CELL) for L, n in zip(lengths, cells)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    values = np.clip(np.asarray(pdf(grid), dtype=float), 0.0, None)
    for axis, n in enumerate(cells):  # sum the samples of each cell, one axis after the other
        values = np.add.reduceat(values, np.arange(0, n * SAMPLES_PER_CELL, SAMPLES_PER_CELL), axis=axis)
    return values / values.sum()


def time_shares(points, lengths, cells) -> tuple[np.ndarray, float]:
    """(each cell's share of the time, the share spent outside the domain) of the path samples
    ``points`` (n, d) (equal time steps)."""
    points = np.asarray(points, dtype=float).reshape(-1, len(lengths))
    inside = np.all((points >= 0) & (points <= np.asarray(lengths)), axis=1)
    counts, _ = np.histogramdd(points[inside], bins=cells, range=[(0.0, float(L)) for L in lengths])
    return counts / len(points), float(1.0 - inside.mean())


def coverage(problem, x) -> dict:
    """The time against the information over the coarse cells of ``problem``'s map, for the
    states ``x`` (N+1, n) of a solve: {"cells", "information", "time" (nested lists, one number per
    cell, x index first), "outside", "distance", "mean_speed" (the explored coordinates' path length
    over the horizon, per agent, averaged)}."""
    from ..problems.densities import values_on

    lengths = np.asarray(problem.basis.lengths, dtype=float)
    cells = coarse_cells(lengths)
    explored = np.asarray(x)[:, np.asarray(problem.agent_explored)]  # (N+1, agents, d)
    info = information_shares(lambda p: values_on(problem.density, p), lengths, cells)
    time, outside = time_shares(explored.reshape(-1, lengths.size), lengths, cells)
    travelled = np.linalg.norm(np.diff(explored, axis=0), axis=-1).sum(axis=0)  # (agents,) path lengths
    return {
        "cells": list(cells),
        "information": info.tolist(),
        "time": time.tolist(),
        "outside": outside,
        "distance": distance(time, info, outside),
        "mean_speed": float(travelled.mean() / (problem.dt * problem.horizon)),
    }


def distance(time, information, outside: float = 0.0) -> float:
    """Total-variation distance between the time and the information shares (time outside the
    domain counts as time where there is no information)."""
    return 0.5 * (float(np.abs(np.asarray(time) - np.asarray(information)).sum()) + outside)


def _worst_cell(report: dict, lengths) -> tuple[str, float, float]:
    """(where, its share of the information, its share of the time) of the cell whose time falls
    furthest short of its share of the information (the region a user must look at: a cell visited
    more than its share says less, and one left out says it loudest)."""
    info, time = np.asarray(report["information"]), np.asarray(report["time"])
    cells = tuple(report["cells"])
    worst = np.unravel_index(int(np.argmax(info - time)), cells)
    return _cell_name(worst, lengths, cells), float(info[worst]), float(time[worst])


def describe(report: dict, lengths) -> str:
    """One line: the distance, and the cell whose time falls furthest short of its information."""
    where, info, time = _worst_cell(report, lengths)
    shape = " x ".join(str(c) for c in report["cells"])
    return (
        f"coverage: time against information over a {shape} grid of the map: distance "
        f"{report['distance']:.2f} (0: time shared as the information, 1: none where it is); the cell "
        f"{where} holds {100 * info:.0f} % of the information and got {100 * time:.0f} % of the time"
    )


# A region "missed": the cells that got less than MISSED_FRACTION of their share of the time hold
# MISSED_INFORMATION of the information or more together (a tryout's map: four cells of 6-7 % each,
# 25 % in all, got no time).
MISSED_INFORMATION = 0.10
MISSED_FRACTION = 0.25


SLOW_PATH = 0.5  # a path whose mean speed is below this fraction of the speed the advice assumes is slow


def _cell_name(index, lengths, cells) -> str:
    size = np.asarray(lengths, dtype=float) / np.asarray(cells)
    return ", ".join(
        f"{'xyz'[i] if i < 3 else f'x{i}'} {index[i] * size[i]:g}-{(index[i] + 1) * size[i]:g}"
        for i in range(len(cells))
    )


def missed_region(report: dict, lengths, mean_speed: float | None = None, speed: float = 1.0) -> str | None:
    """The warning (without "warning: ") of a plan that leaves rich cells almost unvisited, or None.
    ``mean_speed``: the path's (domain units per second), said with the advice to lower cost.R when
    it is under SLOW_PATH times ``speed``, the speed the horizon advice assumes."""
    info, time = np.asarray(report["information"]), np.asarray(report["time"])
    starved = time < MISSED_FRACTION * info
    if info[starved].sum() < MISSED_INFORMATION:
        return None
    richest = np.unravel_index(int(np.argmax(np.where(starved, info, -1.0))), info.shape)
    count = int(starved.sum())
    slow = (
        f"; the path's mean speed is {mean_speed:.2g} per s, under half the {speed:g} the horizon advice "
        "assumes: a lower cost.R (the inputs' price) lets it move more"
        if mean_speed is not None and mean_speed < SLOW_PATH * speed
        else ""
    )
    return (
        f"coverage: {count} cell{'s' if count != 1 else ''} of the {' x '.join(str(c) for c in report['cells'])} "
        f"grid holding {100 * info[starved].sum():.0f} % of the information got {100 * time[starved].sum():.0f} % "
        f"of the time (the richest of them: {_cell_name(richest, lengths, report['cells'])}, "
        f"{100 * info[richest]:.0f} % of the information): the plan leaves them out, converged or not (a horizon "
        "too short to reach them, or a local minimum); a longer horizon.T, or an initial.x0, solver.guess or "
        f"--warm-start that heads there, may reach them{slow} "
        '(docs/problems.md, "How long a horizon, how many modes")'
    )


# The horizon rule (docs/problems.md, "How long a horizon, how many modes"): the robot should be able
# to pass over every informative region VISITS times: T >= VISITS * (A / w + E) / v, where A is the
# area of the map's features (where the information is at least half its peak), w the width of the
# smallest feature (a Gaussian's full width at half maximum), A / w the path that sweeps the features
# at that spacing, E the extent of the information (the largest distance across it: the travel between
# features) and v the robot's typical speed ([horizon] speed). And K >= L_max / w: the finest cosine's
# half-wavelength L_max / K is no wider than the smallest feature.
VISITS = 4
FWHM = 2.0 * math.sqrt(2.0 * math.log(2.0))  # a Gaussian's full width at half maximum, in standard deviations
MIN_K = 4
ASSUMED_SPEED = 1.0  # domain units per second, where [horizon] gives no speed
T_STEP = 5.0  # the suggested T is rounded up to a multiple of this many seconds


@dataclasses.dataclass(frozen=True)
class Features:
    """What the horizon rule reads of a map: the features' area, the smallest one's width, the
    information's extent (domain units)."""

    area: float
    width: float
    extent: float


def _gaussian_features(means, covs) -> Features:
    """Features of Gaussians (mixture components): half-maximum ellipses."""
    means, covs = np.atleast_2d(means), np.asarray(covs).reshape(len(np.atleast_2d(means)), *np.shape(covs)[-2:])
    stds = [np.sqrt(np.clip(np.linalg.eigvalsh(c), 0.0, None)) for c in covs]
    half = FWHM / 2.0
    dim = means.shape[1]
    # the half-maximum ellipsoid's volume: the unit ball's times the semi-axes (2-D: pi a b)
    ball = math.pi ** (dim / 2) / math.gamma(dim / 2 + 1)
    area = float(sum(ball * np.prod(half * s) for s in stds))
    width = float(min(FWHM * s.min() for s in stds))
    apart = max((float(np.linalg.norm(a - b)) for a in means for b in means), default=0.0)
    extent = apart + float(max(FWHM * s.max() for s in stds))
    return Features(area, width, extent)


GRID_CELLS = 128  # a picture is read at most this many cells per side for its features (coarser than any K)
SPECK = 0.01  # a feature holding less than this share of the rich area is a speck: no width of its own


def _coarse(values: np.ndarray) -> np.ndarray:
    """``values`` averaged over blocks, so that no side has more than GRID_CELLS cells."""
    for axis, n in enumerate(values.shape):
        step = -(-n // GRID_CELLS)
        if step > 1:
            cut = (n // step) * step
            values = np.take(values, np.arange(cut), axis=axis)
            shape = values.shape[:axis] + (cut // step, step) + values.shape[axis + 1 :]
            values = values.reshape(shape).mean(axis=axis + 1)
    return values


def _components(mask: np.ndarray) -> list[np.ndarray]:
    """The face-connected components of a boolean grid, each as a boolean grid."""
    labels = np.zeros(mask.shape, int)
    found: list[np.ndarray] = []
    for start in map(tuple, np.argwhere(mask)):
        if labels[start]:
            continue
        label = len(found) + 1
        labels[start], stack = label, [start]
        while stack:
            cell = stack.pop()
            for axis in range(mask.ndim):
                for step in (-1, 1):
                    nb = cell[:axis] + (cell[axis] + step,) + cell[axis + 1 :]
                    if 0 <= nb[axis] < mask.shape[axis] and mask[nb] and not labels[nb]:
                        labels[nb] = label
                        stack.append(nb)
        found.append(labels == label)
    return found


def _width(component: np.ndarray, cell: np.ndarray) -> float:
    """A feature's width: 2 d V / S, V its area (volume) and S its boundary (a disc's diameter, a
    rectangle's 2ab / (a + b)), the boundary counted along the grid's faces (a disc's comes out
    4 / pi times too long: its width a little small, the advice a little cautious)."""
    volume = component.sum() * np.prod(cell)
    padded = np.pad(component, 1)
    faces = sum(
        np.abs(np.diff(padded.astype(int), axis=axis)).sum() * np.prod(cell) / cell[axis]
        for axis in range(component.ndim)
    )
    return float(2 * component.ndim * volume / faces)


def _grid_features(values: np.ndarray, lengths: np.ndarray) -> Features:
    """Features of a map given on a grid (a picture, a uniform map): the cells at half the peak or
    more; the smallest width is that of the narrowest connected feature (specks aside), and never
    finer than the picture's cells."""
    values = _coarse(np.asarray(values, dtype=float))
    rich = values >= 0.5 * values.max() if values.max() > 0 else np.ones(values.shape, bool)
    cell = lengths / np.asarray(values.shape)
    area = float(rich.mean() * np.prod(lengths))
    where = np.argwhere(rich) * cell
    extent = float(np.linalg.norm(where.max(axis=0) - where.min(axis=0) + cell))
    parts = [c for c in _components(rich) if c.sum() >= SPECK * rich.sum()]
    width = max(min(_width(c, cell) for c in parts), float(cell.max()))
    return Features(area, width, extent)


def map_features(description, base=None) -> Features | None:
    """The features of a checked problem description's map (None where the map cannot be read
    without building it: a picture that does not load)."""
    d = description
    lengths = np.asarray(d.domain.lengths, dtype=float)
    kind = d.density.type
    if kind == "gaussian":
        return _gaussian_features(d.density.mean, d.density.cov)
    if kind == "mixture":
        return _gaussian_features(d.density.means, d.density.covs)
    if kind == "uniform":
        return _grid_features(np.ones((2,) * lengths.size), lengths)
    from pathlib import Path

    from ..io.images import load_image
    from ..io.problem_schema import ProblemFileError

    try:
        values = load_image(Path(base or ".") / d.density.file, lengths, d.density.blur, d.density.invert)
    except (ProblemFileError, OSError):
        return None
    return _grid_features(values, lengths)


def suggested_T(features: Features, speed: float, agents: int = 1) -> float:
    """The horizon rule's T (seconds), rounded up to a multiple of T_STEP; ``agents`` robots share
    the path."""
    T = VISITS * (features.area / features.width + features.extent) / (speed * agents)
    return T_STEP * math.ceil(T / T_STEP - 1e-9)


def suggested_K(features: Features, lengths) -> int:
    """The K rule's K."""
    return max(MIN_K, int(round(float(np.max(lengths)) / features.width)))


def outside_means(density, lengths) -> list[str]:
    """A line per Gaussian mean (``density.mean``, ``density.means[i]``) outside the domain [0, L]:
    the information there is cut off at the border (a unit or a typo, more often than not)."""
    if density.type not in ("gaussian", "mixture"):
        return []
    means = np.atleast_2d(density.mean if density.type == "gaussian" else density.means)
    keys = ["density.mean"] if density.type == "gaussian" else [f"density.means[{i}]" for i in range(len(means))]
    return [
        f"{key}: {[float(v) for v in m]} is outside the domain [0, L] with L = {[float(v) for v in lengths]}: "
        "the information around it is cut off at the border; put it inside"
        for key, m in zip(keys, means)
        if m.shape == lengths.shape and (np.any(m < 0) or np.any(m > lengths))
    ]


def robot_speed(description) -> float:
    """The robot's typical speed the advice reads: [horizon] speed, else ASSUMED_SPEED."""
    return ASSUMED_SPEED if description.horizon.speed is None else description.horizon.speed


def horizon_advice(description, base=None) -> list[str]:
    """Advice lines about a checked problem's map (a Gaussian centred outside it), horizon and K
    against the rules above (none when they hold); ``base``: the problem file's folder (a picture's
    path starts there)."""
    d = description
    lengths = np.asarray(d.domain.lengths, dtype=float)
    lines = outside_means(d.density, lengths)
    features = map_features(d, base)
    if features is None:
        return lines
    speed = robot_speed(d)
    agents = len(d.models) if d.team else 1
    T = suggested_T(features, speed, agents)
    assumed = "" if d.horizon.speed is not None else ", assumed: set horizon.speed to your robot's"
    if d.horizon.T < T:
        lines.append(
            f"horizon.T = {d.horizon.T:g} s is short for this map: the rule T >= {VISITS} (A / w + E) / "
            f"{'v' if agents == 1 else f'({agents} v)'} gives "
            f"T = {T:g} s (features' area A = {features.area:.3g}, smallest feature w = {features.width:.3g}, "
            f"extent E = {features.extent:.3g}, speed v = {speed:g} per s"
            f"{assumed}); docs/problems.md"
        )
    K = suggested_K(features, lengths)
    if d.domain.K < K:
        lines.append(
            f"domain.K = {d.domain.K} resolves {lengths.max() / d.domain.K:.3g} (L_max / K), coarser than the "
            f"smallest feature ({features.width:.3g} wide): the rule K >= L_max / w gives K = {K}"
        )
    return lines
