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
    cell, x index first), "outside", "distance"}."""
    from ..problems.densities import values_on

    lengths = np.asarray(problem.basis.lengths, dtype=float)
    cells = coarse_cells(lengths)
    explored = np.asarray(x)[:, np.asarray(problem.agent_explored)]  # (N+1, agents, d)
    info = information_shares(lambda p: values_on(problem.density, p), lengths, cells)
    time, outside = time_shares(explored.reshape(-1, lengths.size), lengths, cells)
    return {
        "cells": list(cells),
        "information": info.tolist(),
        "time": time.tolist(),
        "outside": outside,
        "distance": distance(time, info, outside),
    }


def distance(time, information, outside: float = 0.0) -> float:
    """Total-variation distance between the time and the information shares (time outside the
    domain counts as time where there is no information)."""
    return 0.5 * (float(np.abs(np.asarray(time) - np.asarray(information)).sum()) + outside)


def describe(report: dict, lengths) -> str:
    """One line: the distance, and the informative cell whose time is furthest from its share."""
    info, time = np.asarray(report["information"]), np.asarray(report["time"])
    cells = tuple(report["cells"])
    rich = info >= 0.5 * info.max()  # the cells that hold much of the information
    gap = np.where(rich, np.abs(time - info), -1.0)
    worst = np.unravel_index(int(np.argmax(gap)), cells)
    size = np.asarray(lengths, dtype=float) / np.asarray(cells)
    where = ", ".join(
        f"{'xyz'[i] if i < 3 else f'x{i}'} {worst[i] * size[i]:g}-{(worst[i] + 1) * size[i]:g}"
        for i in range(len(cells))
    )
    shape = " x ".join(str(c) for c in cells)
    return (
        f"coverage: time against information over a {shape} grid of the map: distance "
        f"{report['distance']:.2f} (0: time shared as the information, 1: none where it is); the cell "
        f"{where} holds {100 * info[worst]:.0f} % of the information and got {100 * time[worst]:.0f} % of the time"
    )


def horizon_advice(description) -> list[str]:
    """Advice lines about the horizon of a checked problem description (none yet)."""
    return []
