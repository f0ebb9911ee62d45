"""Grid search for the explorer: inflation, Dijkstra costs and A* (paper §IV.D, "A*").

The paper runs A* on the octree itself; here it runs on the 2.5-D plan raster
(:mod:`.grid`), 8-connected, step cost the Euclidean cell distance, unknown cells blocked.
Cells closer than the inflation radius to an occupied cell are blocked too, so a path never
leads the vehicle (radius + hard margin + a little) into a wall, and a gap narrower than twice
that radius has no path through it.
"""

from __future__ import annotations

import heapq
import math

import numpy as np
from numba import njit

from sitl_shim.harness.explorer.grid import FREE, OCCUPIED

_SQRT2 = math.sqrt(2.0)


@njit(cache=True)
def _dilate(mask, offsets):  # pragma: no cover - numba kernel
    ni, nj = mask.shape
    out = np.zeros_like(mask)
    for i in range(ni):
        for j in range(nj):
            if not mask[i, j]:
                continue
            for k in range(offsets.shape[0]):
                a = i + offsets[k, 0]
                b = j + offsets[k, 1]
                if 0 <= a < ni and 0 <= b < nj:
                    out[a, b] = True
    return out


def disk_offsets(radius_m: float, resolution_m: float) -> np.ndarray:
    """Cell offsets (K, 2) whose centres lie within ``radius_m`` of a cell centre."""
    r = int(math.ceil(radius_m / resolution_m))
    di, dj = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
    keep = (di * di + dj * dj) * resolution_m**2 <= radius_m**2 + 1e-9
    return np.ascontiguousarray(np.stack([di[keep], dj[keep]], axis=1).astype(np.int64))


def dilate(mask: np.ndarray, radius_m: float, resolution_m: float) -> np.ndarray:
    """Cells within ``radius_m`` (centre to centre) of a True cell of ``mask``."""
    m = np.ascontiguousarray(mask, dtype=np.bool_)
    return _dilate(m, disk_offsets(radius_m, resolution_m))


def passable(labels: np.ndarray, inflate_m: float, resolution_m: float) -> np.ndarray:
    """Known-free cells farther than ``inflate_m`` (centre to centre) from any occupied cell."""
    occupied = np.ascontiguousarray(labels == OCCUPIED)
    blocked = _dilate(occupied, disk_offsets(inflate_m, resolution_m))
    return (labels == FREE) & ~blocked


def cell_costs(
    labels: np.ndarray,
    inflate_m: float,
    resolution_m: float,
    rings_m: tuple[float, ...] = (),
    ring_weight: float = 1.0,
    blocked: np.ndarray | None = None,
) -> np.ndarray:
    """Per-cell cost factor: inf where not :func:`passable` (or ``blocked``), else 1 plus
    ``ring_weight`` for each radius of ``rings_m`` within which an occupied cell lies, so that
    a path keeps to the middle of a passage where it can (the guard's soft margin and its
    approach band slow the vehicle near walls)."""
    ok = passable(labels, inflate_m, resolution_m)
    if blocked is not None:
        ok &= ~blocked
    cost = np.where(ok, 1.0, np.inf)
    occupied = np.ascontiguousarray(labels == OCCUPIED)
    for r in rings_m:
        near = _dilate(occupied, disk_offsets(r, resolution_m))
        cost[near & ok] += ring_weight
    return cost


@njit(cache=True)
def _neighbours():  # pragma: no cover - numba kernel
    di = np.array([-1, 1, 0, 0, -1, -1, 1, 1])
    dj = np.array([0, 0, -1, 1, -1, 1, -1, 1])
    cost = np.array([1.0, 1.0, 1.0, 1.0, _SQRT2, _SQRT2, _SQRT2, _SQRT2])
    return di, dj, cost


@njit(cache=True)
def _dijkstra(cc, si, sj):  # pragma: no cover - numba kernel
    ni, nj = cc.shape
    dist = np.full((ni, nj), np.inf)
    di, dj, cost = _neighbours()
    dist[si, sj] = 0.0
    heap = [(0.0, si, sj)]
    while heap:
        d, i, j = heapq.heappop(heap)
        if d > dist[i, j]:
            continue
        for k in range(8):
            a = i + di[k]
            b = j + dj[k]
            if 0 <= a < ni and 0 <= b < nj and cc[a, b] < np.inf:
                if k >= 4 and not (cc[i + di[k], j] < np.inf and cc[i, j + dj[k]] < np.inf):
                    continue  # no corner cutting between two blocked cells
                nd = d + cost[k] * 0.5 * (cc[i, j] + cc[a, b])
                if nd < dist[a, b]:
                    dist[a, b] = nd
                    heapq.heappush(heap, (nd, a, b))
    return dist


@njit(cache=True)
def _astar(cc, si, sj, gi, gj):  # pragma: no cover - numba kernel
    ni, nj = cc.shape
    g = np.full((ni, nj), np.inf)
    parent = np.full((ni, nj), -1, dtype=np.int64)
    closed = np.zeros((ni, nj), dtype=np.bool_)
    di, dj, cost = _neighbours()
    g[si, sj] = 0.0
    heap = [(math.hypot(gi - si, gj - sj), si, sj)]
    while heap:
        _, i, j = heapq.heappop(heap)
        if closed[i, j]:
            continue
        closed[i, j] = True
        if i == gi and j == gj:
            break
        for k in range(8):
            a = i + di[k]
            b = j + dj[k]
            if 0 <= a < ni and 0 <= b < nj and cc[a, b] < np.inf and not closed[a, b]:
                if k >= 4 and not (cc[i + di[k], j] < np.inf and cc[i, j + dj[k]] < np.inf):
                    continue
                ng = g[i, j] + cost[k] * 0.5 * (cc[i, j] + cc[a, b])
                if ng < g[a, b]:
                    g[a, b] = ng
                    parent[a, b] = i * nj + j
                    # octile distance: admissible and consistent (every factor is >= 1)
                    dx = abs(gi - a)
                    dy = abs(gj - b)
                    h = (dx + dy) + (_SQRT2 - 2.0) * min(dx, dy)
                    heapq.heappush(heap, (ng + h, a, b))
    if not closed[gi, gj]:
        return np.zeros((0, 2), dtype=np.int64)
    n = 1
    k = gi * nj + gj
    while k != si * nj + sj:
        k = parent[k // nj, k % nj]
        n += 1
    path = np.empty((n, 2), dtype=np.int64)
    k = gi * nj + gj
    for m in range(n - 1, -1, -1):
        path[m, 0] = k // nj
        path[m, 1] = k % nj
        if m > 0:
            k = parent[k // nj, k % nj]
    return path


def _as_cost(grid: np.ndarray) -> np.ndarray:
    """A bool passable mask (cost 1 / inf) or a cost-factor array (>= 1, inf blocked)."""
    g = np.asarray(grid)
    if g.dtype == np.bool_:
        return np.where(g, 1.0, np.inf)
    g = np.ascontiguousarray(g, dtype=np.float64)
    if np.any(np.isnan(g)) or np.any(g < 1.0):
        raise ValueError("cost factors must be >= 1 (inf: blocked), never NaN")
    return g


def _check(cc: np.ndarray, cell) -> tuple[int, int]:
    i, j = int(cell[0]), int(cell[1])
    if not (0 <= i < cc.shape[0] and 0 <= j < cc.shape[1]) or not np.isfinite(cc[i, j]):
        raise ValueError(f"cell {cell} is outside the grid or not passable")
    return i, j


def path_costs(grid: np.ndarray, start) -> np.ndarray:
    """Dijkstra from ``start`` over a passable mask or a :func:`cell_costs` array: the cost, in
    cells (a factor-1 straight step is 1), to every cell (inf: unreachable)."""
    cc = _as_cost(grid)
    i, j = _check(cc, start)
    return _dijkstra(cc, i, j)


def astar(grid: np.ndarray, start, goal) -> np.ndarray:
    """A* over a passable mask or a :func:`cell_costs` array, 8-connected, no corner cutting;
    the path (N, 2) of cells from start to goal inclusive, or (0, 2) when the goal cannot be
    reached."""
    cc = _as_cost(grid)
    i, j = _check(cc, start)
    gi, gj = int(goal[0]), int(goal[1])
    if not (0 <= gi < cc.shape[0] and 0 <= gj < cc.shape[1]) or not np.isfinite(cc[gi, gj]):
        return np.zeros((0, 2), dtype=np.int64)
    return _astar(cc, i, j, gi, gj)


def nearest_passable(ok: np.ndarray, cell, max_cells: int) -> tuple[int, int] | None:
    """The passable cell nearest to ``cell`` within ``max_cells`` (Chebyshev), or None: the
    vehicle may stand inside the inflation (the guard pushed it there) and must start from
    the closest cell the search accepts."""
    i, j = int(cell[0]), int(cell[1])
    i0, i1 = max(0, i - max_cells), min(ok.shape[0], i + max_cells + 1)
    j0, j1 = max(0, j - max_cells), min(ok.shape[1], j + max_cells + 1)
    if i0 >= i1 or j0 >= j1:
        return None
    ci, cj = np.nonzero(ok[i0:i1, j0:j1])
    if len(ci) == 0:
        return None
    d2 = (ci + i0 - i) ** 2 + (cj + j0 - j) ** 2
    k = int(np.argmin(d2))
    return int(ci[k] + i0), int(cj[k] + j0)
