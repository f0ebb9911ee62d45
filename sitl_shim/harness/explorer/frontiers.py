"""Frontiers, their clusters and the target (paper §IV.D).

"A frontier is defined as a cell in free space that is adjacent to unknown space ... nearby
frontiers are clustered together, and the planner uses cluster size as a heuristic for target
selection ... The heuristic encourages the planner to visit large clusters that are close to
the current position of the drone."

Here: frontier = a free plan cell with an unknown 4-neighbour inside the grid (the grid's own
edge is the exploration boundary, not unknown space); clusters = 8-connected components of
frontier cells; a cluster is reachable when one of its cells is passable and has a finite path
cost; the target minimises path_cost_m / (1 + size_weight * ln(1 + cells)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from sitl_shim.harness.explorer.grid import FREE, UNKNOWN


@njit(cache=True)
def _frontier_mask(labels, free, unknown):  # pragma: no cover - numba kernel
    ni, nj = labels.shape
    out = np.zeros((ni, nj), dtype=np.bool_)
    for i in range(ni):
        for j in range(nj):
            if labels[i, j] != free:
                continue
            if (
                (i > 0 and labels[i - 1, j] == unknown)
                or (i + 1 < ni and labels[i + 1, j] == unknown)
                or (j > 0 and labels[i, j - 1] == unknown)
                or (j + 1 < nj and labels[i, j + 1] == unknown)
            ):
                out[i, j] = True
    return out


def frontier_mask(labels: np.ndarray) -> np.ndarray:
    """Free cells with an unknown 4-neighbour (bool, same shape as ``labels``)."""
    return _frontier_mask(np.ascontiguousarray(labels, dtype=np.int8), FREE, UNKNOWN)


@njit(cache=True)
def _components(mask, labels_out, stack):  # pragma: no cover - numba kernel
    ni, nj = mask.shape
    n = 0
    for i0 in range(ni):
        for j0 in range(nj):
            if not mask[i0, j0] or labels_out[i0, j0] >= 0:
                continue
            top = 0
            stack[0] = i0 * nj + j0
            labels_out[i0, j0] = n
            while top >= 0:
                f = stack[top]
                top -= 1
                i = f // nj
                j = f - i * nj
                for a in range(max(0, i - 1), min(ni, i + 2)):
                    for b in range(max(0, j - 1), min(nj, j + 2)):
                        if mask[a, b] and labels_out[a, b] < 0:
                            labels_out[a, b] = n
                            top += 1
                            stack[top] = a * nj + b
            n += 1
    return n


def cluster_frontiers(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """8-connected components of a frontier mask: (cluster id per cell, -1 elsewhere; count)."""
    mask = np.ascontiguousarray(mask, dtype=np.bool_)
    out = np.full(mask.shape, -1, dtype=np.int64)
    stack = np.empty(max(1, mask.size), dtype=np.int64)
    n = _components(mask, out, stack)
    return out, int(n)


@dataclass(frozen=True)
class Target:
    """The chosen frontier cluster: its cell that is cheapest to reach, and why."""

    cell: tuple[int, int]
    cluster_id: int
    cluster_cells: int
    path_cost_m: float
    score: float


def choose_target(
    cluster_ids: np.ndarray,
    n_clusters: int,
    path_cost_cells: np.ndarray,
    resolution_m: float,
    *,
    min_cells: int = 3,
    size_weight: float = 0.5,
    excluded: np.ndarray | None = None,
) -> Target | None:
    """The reachable cluster (>= ``min_cells`` cells) with the lowest
    ``cost_m / (1 + size_weight ln(1 + cells))``, entered at its cheapest cell; None when no
    cluster is reachable. ``excluded``: a bool mask of cells not to target (given up on)."""
    if n_clusters == 0:
        return None
    ids = cluster_ids.ravel()
    cost = path_cost_cells.ravel()
    valid = ids >= 0
    if excluded is not None:
        valid &= ~excluded.ravel()
    sizes = np.bincount(ids[ids >= 0], minlength=n_clusters)
    reach = valid & np.isfinite(cost)
    if not np.any(reach):
        return None
    flat = np.nonzero(reach)[0]
    order = np.lexsort((cost[flat], ids[flat]))  # by cluster, then cost
    flat = flat[order]
    first = np.ones(len(flat), dtype=bool)
    first[1:] = ids[flat[1:]] != ids[flat[:-1]]
    best_cells = flat[first]  # the cheapest reachable cell of each reachable cluster
    cl = ids[best_cells]
    keep = sizes[cl] >= min_cells
    if not np.any(keep):
        return None
    best_cells, cl = best_cells[keep], cl[keep]
    cost_m = cost[best_cells] * resolution_m
    score = cost_m / (1.0 + size_weight * np.log1p(sizes[cl]))
    k = int(np.argmin(score))
    i, j = np.unravel_index(int(best_cells[k]), cluster_ids.shape)
    return Target(
        (int(i), int(j)), int(cl[k]), int(sizes[cl[k]]), float(cost_m[k]), float(score[k])
    )
