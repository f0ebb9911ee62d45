"""A seeded procedural cave like the paper's (§IV.F): a branching passage network of ~3 m height.

Paper, §IV.F: "a large 240m by 460m structure with one entrance and one exit. The cave height is
constant at roughly 3m, but the width is constantly changing, and gets as small as 0.75m with
several protruding areas."

Method (2.5-D, fast, deterministic per seed):
1. Passage graph: nodes by dart throwing over the area, joined by a Euclidean minimum spanning
   tree (branches and dead ends) plus a few extra short edges (loops). A straight stub joins the
   entrance on the west edge (east = 0) and the exit on the east edge to the network.
2. Each edge becomes a meandering centre line with a width profile between the node widths, with
   random constrictions. A dead end (an edge to a node of degree one) may narrow down to
   ``min_width_m`` (the paper's 0.75 m); every other edge, the entrance and the exit stay at
   least ``passable_width_m`` (2 m) wide, so that the through network is connected at the
   vehicle's width (2 x (0.25 m radius + 0.2 m hard margin) = 0.9 m; a passage narrower than
   that cannot be entered) with room for the soft margin and the explorer's plan.
3. A plan-view field f(n, e) > 0 in free space is rasterised on a fine grid: the union of the
   passages (radius minus distance to the centre line), minus wall roughness and protrusions
   (Gaussian bumps of rock on the walls), but never below ``w / 2 - distance`` (w the edge's
   narrowest width above) so a passage stays at least w wide along its centre line. A few
   rounded bumps also hang from the ceiling (0.2-0.6 m deep). Connectivity is checked on that
   grid twice: through free space (``exit_reachable``) and at the vehicle's width, free
   vertices 0.45 m from the rock (``exit_reachable_at_vehicle_width``,
   ``vehicle_reachable_fraction``: the share of such vertices connected to the start).
4. Walls: the zero contour of f (marching squares, sub-cell interpolation) extruded vertically
   from the floor to the ceiling (each a smooth height field; the floor is 0 at the start).
   Floor and ceiling: quads on a 1 m grid covering every cell that touches free space; the walls
   run 0.3 m past both so the passages are closed when seen from inside. The two stubs leave the
   only openings in the boundary: the entrance and the exit.

Axes: ``size_m = (north extent, east extent)``; the cave spans north 0..size_m[0] and
east 0..size_m[1] (NED), floor near z_ned = 0, ceiling near z_ned = -height_m.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sitl_shim.worlds import World

_RESOLUTION_M = 0.2
_FLOOR_CELL_M = 1.0
_WALL_OVERLAP_M = 0.3
_HEIGHT_NOISE_M = 0.2
_ROUGHNESS_M = 0.1
VEHICLE_CLEARANCE_M = 0.45
"""The vehicle's radius plus the hard margin (0.25 + 0.2 m): a passage narrower than twice this
cannot be entered."""
PASSABLE_WIDTH_M = 2.0
"""The through network's narrowest width. The vehicle needs 0.9 m, the filter's soft margin
2 x (0.25 + 0.4) = 1.3 m, and the explorer's plan raster 2 x (0.5 m inflation + 0.1 m, a wall
cell's centre inside the rock face) + one 0.2 m cell = 1.4 m; 2.0 m leaves 0.3 m a side for
the map's noise and the vehicle's sway (at 1.5 m the explorer found no path through most
narrow passages: cave-small seed 1 mapped 0.52 of its reachable volume, at 2.0 m 0.98).
Dead ends narrow to ``min_width_m`` (the paper's 0.75 m)."""
_WALL_ROWS = 3
"""Wall quads are split into this many rows (~1.2 m): the same planar surface, but less slender
triangles make both ray casts and distance queries cheaper (measured: 3 rows beat 1, 2 and 4)."""


class _SmoothNoise:
    """A seeded smooth random field: bilinear interpolation of box-filtered lattice noise."""

    def __init__(self, rng: np.random.Generator, size_m, spacing_m: float):
        self.spacing_m = spacing_m
        n0 = int(np.ceil(size_m[0] / spacing_m)) + 4
        n1 = int(np.ceil(size_m[1] / spacing_m)) + 4
        raw = rng.standard_normal((n0 + 2, n1 + 2))
        smooth = sum(raw[i : i + n0, j : j + n1] for i in range(3) for j in range(3)) / 3.0
        self.lattice = smooth  # unit standard deviation after the 3x3 box filter

    def __call__(self, north_m: np.ndarray, east_m: np.ndarray) -> np.ndarray:
        return _bilinear(self.lattice, self.spacing_m, north_m, east_m)


def _bilinear(lattice: np.ndarray, spacing_m: float, north_m, east_m) -> np.ndarray:
    """Bilinear interpolation of a lattice whose node (i, j) is at ((i - 1), (j - 1)) * spacing."""
    u = np.clip(np.asarray(north_m) / spacing_m + 1.0, 0.0, lattice.shape[0] - 1.001)
    v = np.clip(np.asarray(east_m) / spacing_m + 1.0, 0.0, lattice.shape[1] - 1.001)
    i, j = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    a, b = u - i, v - j
    return (
        lattice[i, j] * (1 - a) * (1 - b)
        + lattice[i + 1, j] * a * (1 - b)
        + lattice[i, j + 1] * (1 - a) * b
        + lattice[i + 1, j + 1] * a * b
    )


def _blob_lattice(size_m, spacing_m: float, centres, depths, sigmas) -> np.ndarray:
    """Sum of Gaussian blobs (depth, sigma) sampled on a lattice laid out as in ``_bilinear``."""
    n0 = int(np.ceil(size_m[0] / spacing_m)) + 4
    n1 = int(np.ceil(size_m[1] / spacing_m)) + 4
    lattice = np.zeros((n0, n1))
    for (cn, ce), depth, sigma in zip(centres, depths, sigmas, strict=True):
        i0 = max(0, int((cn - 4 * sigma) / spacing_m))
        i1 = min(n0, int((cn + 4 * sigma) / spacing_m) + 3)
        j0 = max(0, int((ce - 4 * sigma) / spacing_m))
        j1 = min(n1, int((ce + 4 * sigma) / spacing_m) + 3)
        gn = (np.arange(i0, i1) - 1.0)[:, None] * spacing_m
        ge = (np.arange(j0, j1) - 1.0)[None, :] * spacing_m
        lattice[i0:i1, j0:j1] += depth * np.exp(-((gn - cn) ** 2 + (ge - ce) ** 2) / (2 * sigma**2))
    return lattice


def _dart_throw(rng, size_m, margin_m: float, spacing_m: float) -> np.ndarray:
    lo = np.array([margin_m, margin_m])
    hi = np.array([size_m[0] - margin_m, size_m[1] - margin_m])
    if np.any(hi <= lo):
        raise ValueError(f"cave size {size_m} is too small for passages of this width")
    target = max(3, int(np.prod(hi - lo) / (spacing_m**2 * 1.2)))
    nodes = np.empty((0, 2))
    for _ in range(40 * target):
        candidate = rng.uniform(lo, hi)
        if len(nodes) == 0 or np.min(np.linalg.norm(nodes - candidate, axis=1)) >= spacing_m:
            nodes = np.vstack([nodes, candidate])
            if len(nodes) >= target:
                break
    return nodes


def _minimum_spanning_tree(nodes: np.ndarray) -> list[tuple[int, int]]:
    """Prim's algorithm on the complete Euclidean graph (O(N^2); N is a few hundred)."""
    n = len(nodes)
    dist = np.linalg.norm(nodes[:, None, :] - nodes[None, :, :], axis=2)
    in_tree = np.zeros(n, dtype=bool)
    in_tree[0] = True
    best = dist[0].copy()
    parent = np.zeros(n, dtype=np.int64)
    edges = []
    for _ in range(n - 1):
        candidates = np.where(in_tree, np.inf, best)
        k = int(np.argmin(candidates))
        edges.append((int(parent[k]), k))
        in_tree[k] = True
        closer = dist[k] < best
        best = np.where(closer, dist[k], best)
        parent = np.where(closer, k, parent)
    return edges


def _meander(rng, a: np.ndarray, b: np.ndarray, step_m: float, amplitude_frac: float):
    """A wiggly polyline from a to b, pinned at both ends."""
    length = float(np.linalg.norm(b - a))
    n = max(2, int(np.ceil(length / step_m)) + 1)
    t = np.linspace(0.0, 1.0, n)
    normal = np.array([-(b - a)[1], (b - a)[0]]) / max(length, 1e-9)
    offset = np.zeros(n)
    for harmonic in (1, 2, 3):
        amp = amplitude_frac * length * rng.uniform(-1.0, 1.0) / harmonic
        offset += amp * np.sin(np.pi * harmonic * t + rng.uniform(0, 2 * np.pi)) * np.sin(np.pi * t)
    return a + t[:, None] * (b - a) + offset[:, None] * normal, t


def _rasterise(field, core, grid_m, points, radii, min_radius_m):
    """Raise ``field`` to the union of tapered capsules; ``core`` to the min-width capsules."""
    res = _RESOLUTION_M
    n_n, n_e = field.shape
    for k in range(len(points) - 1):
        p0, p1 = points[k], points[k + 1]
        r0, r1 = radii[k], radii[k + 1]
        reach = max(r0, r1) + 0.5
        i0 = max(0, int(np.floor((min(p0[0], p1[0]) - reach) / res)))
        i1 = min(n_n, int(np.ceil((max(p0[0], p1[0]) + reach) / res)) + 1)
        j0 = max(0, int(np.floor((min(p0[1], p1[1]) - reach) / res)))
        j1 = min(n_e, int(np.ceil((max(p0[1], p1[1]) + reach) / res)) + 1)
        if i0 >= i1 or j0 >= j1:
            continue
        gn = grid_m[0][i0:i1, None]
        ge = grid_m[1][None, j0:j1]
        d = p1 - p0
        dd = max(float(d @ d), 1e-12)
        t = np.clip(((gn - p0[0]) * d[0] + (ge - p0[1]) * d[1]) / dd, 0.0, 1.0)
        dist = np.hypot(gn - (p0[0] + t * d[0]), ge - (p0[1] + t * d[1]))
        np.maximum(field[i0:i1, j0:j1], r0 + t * (r1 - r0) - dist, out=field[i0:i1, j0:j1])
        np.maximum(core[i0:i1, j0:j1], min_radius_m - dist, out=core[i0:i1, j0:j1])


def _marching_squares(f: np.ndarray):
    """Zero contour of f (free where f > 0) as segments between grid-edge crossings.

    Returns (edge_ids (S, 2) int64, crossing positions dict id -> (i + t, j) grid units).
    Edge ids: edges along i (between (i, j) and (i + 1, j)) are i * n_e + j; edges along j
    (between (i, j) and (i, j + 1)) are offset + i * (n_e - 1) + j.
    """
    n_i, n_j = f.shape
    pos = f > 0
    c0 = pos[:-1, :-1]
    c1 = pos[1:, :-1]
    c2 = pos[1:, 1:]
    c3 = pos[:-1, 1:]
    case = c0.astype(np.uint8) | (c1.astype(np.uint8) << 1) | (c2.astype(np.uint8) << 2)
    case |= c3.astype(np.uint8) << 3
    centre_free = (f[:-1, :-1] + f[1:, :-1] + f[1:, 1:] + f[:-1, 1:]) > 0
    ii, jj = np.nonzero((case != 0) & (case != 15))
    cs = case[ii, jj]
    cf = centre_free[ii, jj]
    offset = n_i * n_j
    e0 = ii * n_j + jj
    e2 = ii * n_j + jj + 1
    e1 = offset + (ii + 1) * (n_j - 1) + jj
    e3 = offset + ii * (n_j - 1) + jj
    edges = np.stack([e0, e1, e2, e3])  # (4, S)
    pairs = {
        1: [(3, 0)], 2: [(0, 1)], 3: [(3, 1)], 4: [(1, 2)], 6: [(0, 2)], 7: [(3, 2)],
        8: [(2, 3)], 9: [(0, 2)], 11: [(1, 2)], 12: [(3, 1)], 13: [(0, 1)], 14: [(3, 0)],
    }  # fmt: skip
    segments = []
    for c, pair_list in pairs.items():
        sel = cs == c
        for a, b in pair_list:
            segments.append(np.stack([edges[a, sel], edges[b, sel]], axis=1))
    for c, free_pairs, rock_pairs in (
        (5, [(0, 1), (2, 3)], [(3, 0), (1, 2)]),
        (10, [(3, 0), (1, 2)], [(0, 1), (2, 3)]),
    ):
        for centre, pair_list in ((True, free_pairs), (False, rock_pairs)):
            sel = (cs == c) & (cf == centre)
            for a, b in pair_list:
                segments.append(np.stack([edges[a, sel], edges[b, sel]], axis=1))
    seg = np.concatenate(segments) if segments else np.zeros((0, 2), dtype=np.int64)
    ids = np.unique(seg)
    # Crossing positions with linear interpolation of f along each edge.
    along_i = ids < offset
    ia, ja = np.divmod(ids[along_i], n_j)
    fa, fb = f[ia, ja], f[ia + 1, ja]
    ti = fa / (fa - fb)
    ib, jb = np.divmod(ids[~along_i] - offset, n_j - 1)
    fa2, fb2 = f[ib, jb], f[ib, jb + 1]
    tj = fa2 / (fa2 - fb2)
    crossing = np.empty((len(ids), 2))
    crossing[along_i] = np.column_stack([ia + ti, ja])
    crossing[~along_i] = np.column_stack([ib, jb + tj])
    return np.searchsorted(ids, seg), crossing


@njit(cache=True)
def _flood_fill(free, seed_i, seed_j, labels, stack):  # pragma: no cover - numba kernel
    """Label with 1 the 4-connected free cells reachable from (seed_i, seed_j); return count.

    ``labels`` (same shape, int8, zeros) is written in place; ``stack`` is an int64 scratch array
    with one slot per cell, so the loop never allocates.
    """
    n_i, n_j = free.shape
    if not free[seed_i, seed_j]:
        return 0
    top = 0
    stack[0] = seed_i * n_j + seed_j
    labels[seed_i, seed_j] = 1
    count = 0
    while top >= 0:
        flat = stack[top]
        top -= 1
        i = flat // n_j
        j = flat - i * n_j
        count += 1
        for d in range(4):
            ni, nj = i, j
            if d == 0:
                ni = i - 1
            elif d == 1:
                ni = i + 1
            elif d == 2:
                nj = j - 1
            else:
                nj = j + 1
            if 0 <= ni < n_i and 0 <= nj < n_j and free[ni, nj] and labels[ni, nj] == 0:
                labels[ni, nj] = 1
                top += 1
                stack[top] = ni * n_j + nj
    return count


def reachable_from(free: np.ndarray, seed_ij: tuple[int, int]) -> np.ndarray:
    """Boolean mask of the free grid vertices 4-connected to ``seed_ij`` (validating wrapper)."""
    free = np.ascontiguousarray(free, dtype=np.bool_)
    if free.ndim != 2 or free.size == 0:
        raise ValueError(f"free must be a non-empty 2-D grid, got shape {free.shape}")
    i, j = int(seed_ij[0]), int(seed_ij[1])
    if not (0 <= i < free.shape[0] and 0 <= j < free.shape[1]):
        raise ValueError(f"seed {seed_ij} is outside the grid {free.shape}")
    labels = np.zeros(free.shape, dtype=np.int8)
    stack = np.empty(free.size, dtype=np.int64)
    _flood_fill(free, i, j, labels, stack)
    return labels.astype(np.bool_)


def _eroded(free: np.ndarray, radius_cells: float) -> np.ndarray:
    """Vertices whose every vertex within ``radius_cells`` is free (outside the grid: rock)."""
    r = int(np.floor(radius_cells))
    out = free.copy()
    n_i, n_j = free.shape
    for di in range(-r, r + 1):
        for dj in range(-r, r + 1):
            if di * di + dj * dj > radius_cells * radius_cells or (di == 0 and dj == 0):
                continue
            shifted = np.zeros_like(free)
            shifted[max(0, -di) : n_i - max(0, di), max(0, -dj) : n_j - max(0, dj)] = free[
                max(0, di) : n_i - max(0, -di), max(0, dj) : n_j - max(0, -dj)
            ]
            out &= shifted
    return out


def _count_boundary_openings(free: np.ndarray) -> int:
    """Runs of free grid vertices along the boundary of the grid (entrances plus exits)."""
    ring = np.concatenate([free[0, :], free[1:, -1], free[-1, -2::-1], free[-2:0:-1, 0]])
    if ring.all():
        return 1
    rises = np.count_nonzero(ring & ~np.roll(ring, 1))
    return int(rises)


def generate_cave(
    seed: int,
    *,
    size_m: tuple[float, float] = (240.0, 460.0),
    height_m: float = 3.0,
    min_width_m: float = 0.75,
    max_width_m: float = 6.0,
    passable_width_m: float = PASSABLE_WIDTH_M,
    name: str = "cave",
) -> World:
    """Generate the seeded cave (see the module docstring); deterministic for a given seed.

    ``min_width_m`` is the narrowest a dead-end branch gets; every other passage (the through
    network, and the entrance and exit) stays at least ``passable_width_m`` wide."""
    size = np.asarray(size_m, dtype=np.float64)
    if size.shape != (2,) or not np.all(np.isfinite(size)) or np.any(size < 20.0):
        raise ValueError(f"size_m must be two finite extents >= 20 m (north, east), got {size_m}")
    if np.any(size > 1000.0) or size.prod() > 300_000.0:
        # The 0.2 m plan grid must stay within memory: the paper's cave is 110 400 m^2.
        raise ValueError(f"size_m must be <= 1000 m a side and <= 300000 m^2, got {size_m}")
    if not (np.isfinite(height_m) and 1.5 <= height_m <= 20.0):
        raise ValueError(f"height_m must be in [1.5, 20] m, got {height_m}")
    if not (0.5 <= min_width_m < max_width_m <= 20.0):
        raise ValueError(
            f"need 0.5 <= min_width_m < max_width_m <= 20 m, got {min_width_m}, {max_width_m}"
        )
    if not (min_width_m <= passable_width_m <= max_width_m):
        raise ValueError(
            f"need min_width_m <= passable_width_m <= max_width_m, got {passable_width_m}"
        )
    rng = np.random.default_rng(seed)
    spacing_m = float(np.clip(np.sqrt(size.prod()) / 12.0, 9.0, 30.0))
    margin_m = max_width_m / 2.0 + 1.5
    nodes = _dart_throw(rng, size, margin_m, spacing_m)
    edges = _minimum_spanning_tree(nodes)

    # Loops: a few short extra edges, so the network is not only a tree.
    dist = np.linalg.norm(nodes[:, None] - nodes[None], axis=2)
    tree = {tuple(sorted(e)) for e in edges}
    loops = 0
    for i in range(len(nodes)):
        for j in np.argsort(dist[i])[1:4]:
            key = (min(i, int(j)), max(i, int(j)))
            if key not in tree and dist[i, j] < 1.4 * spacing_m and rng.random() < 0.12:
                tree.add(key)
                edges.append(key)
                loops += 1

    # Entrance (west edge, east = 0) and exit (east edge): straight stubs into the network.
    n_entry = rng.uniform(0.35, 0.65) * size[0]
    n_exit = rng.uniform(0.35, 0.65) * size[0]
    entry_out = np.array([n_entry, -2.0])
    entry_in = np.array([n_entry, margin_m])
    exit_in = np.array([n_exit, size[1] - margin_m])
    exit_out = np.array([n_exit, size[1] + 2.0])
    node_widths = min_width_m + (max_width_m - min_width_m) * rng.beta(1.6, 3.2, len(nodes))
    node_widths = np.maximum(node_widths, min_width_m)

    # Dead ends: an edge to a node no other edge (nor the entrance or exit stub) reaches. Only
    # they may narrow below passable_width_m, so the through network stays enterable.
    degree = np.bincount(np.asarray(edges, dtype=np.int64).ravel(), minlength=len(nodes))
    for inner in (entry_in, exit_in):
        degree[int(np.argmin(np.linalg.norm(nodes - inner, axis=1)))] += 1
    polylines: list[tuple[np.ndarray, np.ndarray]] = []
    core_widths: list[float] = []
    for a, b in edges:
        points, t = _meander(rng, nodes[a], nodes[b], 1.0, 0.08)
        length = float(np.linalg.norm(nodes[b] - nodes[a]))
        widths = node_widths[a] + t * (node_widths[b] - node_widths[a])
        widths *= 1.0 + 0.25 * np.sin(2 * np.pi * rng.uniform(1, 4) * t + rng.uniform(0, 6.3))
        if rng.random() < 0.35:  # a constriction somewhere inside the edge
            tc = rng.uniform(0.25, 0.75)
            dip = np.exp(-(((t - tc) * length / 1.5) ** 2))
            widths = widths - (widths - min_width_m) * dip
        narrowest = min_width_m if min(degree[a], degree[b]) == 1 else passable_width_m
        polylines.append((points, np.clip(widths, narrowest, max_width_m)))
        core_widths.append(narrowest)
    for outer, inner in ((entry_out, entry_in), (exit_out, exit_in)):
        nearest = int(np.argmin(np.linalg.norm(nodes - inner, axis=1)))
        stub = np.vstack([outer, inner])
        polylines.append((stub, np.full(2, 2.5)))
        points, t = _meander(rng, inner, nodes[nearest], 1.0, 0.05)
        widths = 2.5 + t * (node_widths[nearest] - 2.5)
        polylines.append((points, np.clip(widths, passable_width_m, max_width_m)))
        core_widths += [passable_width_m, passable_width_m]

    # Keep meanders away from the boundary (the stubs alone reach it).
    lo, hi = margin_m - 1.0, size - (margin_m - 1.0)
    for k in range(len(polylines) - 4):
        np.clip(polylines[k][0], lo, hi, out=polylines[k][0])

    # Plan-view free-space field on the fine grid.
    res = _RESOLUTION_M
    grid_n = np.arange(int(np.round(size[0] / res)) + 1) * res
    grid_e = np.arange(int(np.round(size[1] / res)) + 1) * res
    field = np.full((len(grid_n), len(grid_e)), -10.0)
    core = np.full_like(field, -10.0)
    for (points, widths), core_width in zip(polylines, core_widths, strict=True):
        _rasterise(field, core, (grid_n, grid_e), points, widths / 2.0, core_width / 2.0)

    roughness = _SmoothNoise(rng, size, 1.2)
    field -= _ROUGHNESS_M * np.abs(roughness(grid_n[:, None], grid_e[None, :]))
    all_points = np.vstack([p for p, _ in polylines[:-4]])
    all_radii = np.concatenate([w / 2.0 for _, w in polylines[:-4]])
    passage_length_m = float(
        sum(np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p, _ in polylines)
    )
    n_protrusions = max(3, int(passage_length_m / 20.0))
    pick = rng.integers(0, len(all_points), n_protrusions)
    angles = rng.uniform(0, 2 * np.pi, n_protrusions)
    for k in range(n_protrusions):
        centre = all_points[pick[k]] + all_radii[pick[k]] * np.array(
            [np.cos(angles[k]), np.sin(angles[k])]
        )
        amp, sigma = rng.uniform(0.4, 1.3), rng.uniform(0.4, 1.0)
        i0 = max(0, int((centre[0] - 3 * sigma) / res))
        i1 = min(len(grid_n), int((centre[0] + 3 * sigma) / res) + 2)
        j0 = max(0, int((centre[1] - 3 * sigma) / res))
        j1 = min(len(grid_e), int((centre[1] + 3 * sigma) / res) + 2)
        if i0 >= i1 or j0 >= j1:
            continue
        d2 = (grid_n[i0:i1, None] - centre[0]) ** 2 + (grid_e[None, j0:j1] - centre[1]) ** 2
        field[i0:i1, j0:j1] -= amp * np.exp(-d2 / (2 * sigma**2))
    np.maximum(field, core, out=field)
    # Never exactly zero at a vertex, so every crossing is strictly inside a grid edge.
    field[field == 0.0] = -1e-6

    # Connectivity: flood-fill from the entrance; the exit must be reached.
    free = field > 0
    reach = reachable_from(free, (int(round(n_entry / res)), 0))
    exit_reachable = bool(reach[int(round(n_exit / res)), -1])
    unreachable_fraction = 1.0 - np.count_nonzero(reach) / max(1, np.count_nonzero(free))
    # The same at the vehicle's width: where a centre keeps VEHICLE_CLEARANCE_M from the rock.
    roomy = _eroded(free, VEHICLE_CLEARANCE_M / res)
    roomy_reach = reachable_from(roomy, (int(round(n_entry / res)), int(round(3.0 / res))))
    exit_reachable_vehicle = bool(np.any(roomy_reach[:, -int(round(3.0 / res)) :]))
    vehicle_reach_fraction = np.count_nonzero(roomy_reach) / max(1, np.count_nonzero(roomy))

    # Height fields: floor 0 at the start, ceiling about height_m above it.
    start_ne = np.array([n_entry, 3.0])
    floor_noise = _SmoothNoise(rng, size, 8.0)
    ceil_noise = _SmoothNoise(rng, size, 6.0)
    floor0 = float(floor_noise(start_ne[0], start_ne[1]))

    def floor_up(n, e):
        return _HEIGHT_NOISE_M * (floor_noise(n, e) - floor0)

    # Ceiling protrusions: a few rounded bumps hanging down from the roof.
    n_hangs = max(2, int(passage_length_m / 40.0))
    hangs = all_points[rng.integers(0, len(all_points), n_hangs)]
    hang_depth = rng.uniform(0.2, 0.6, n_hangs)
    hang_sigma = rng.uniform(0.6, 1.2, n_hangs)
    hang_lattice = _blob_lattice(size, 0.25, hangs, hang_depth, hang_sigma)

    def ceiling_up(n, e):
        up = floor_up(n, e) + height_m + _HEIGHT_NOISE_M * ceil_noise(n, e)
        return up - _bilinear(hang_lattice, 0.25, n, e)

    # Walls: extruded zero contour.
    seg, crossing = _marching_squares(field)
    cn, ce = crossing[:, 0] * res, crossing[:, 1] * res
    n_cross = len(crossing)
    d_bottom = -(floor_up(cn, ce) - _WALL_OVERLAP_M)
    d_top = -(ceiling_up(cn, ce) + _WALL_OVERLAP_M)
    rows = _WALL_ROWS
    wall_v = np.vstack(
        [
            np.column_stack([cn, ce, d_bottom + (d_top - d_bottom) * (r / rows)])
            for r in range(rows + 1)
        ]
    )
    a, b = seg[:, 0], seg[:, 1]
    wall_tris = np.concatenate(
        [
            np.concatenate(
                [
                    np.column_stack([a + r * n_cross, b + r * n_cross, a + (r + 1) * n_cross]),
                    np.column_stack(
                        [b + r * n_cross, b + (r + 1) * n_cross, a + (r + 1) * n_cross]
                    ),
                ]
            )
            for r in range(rows)
        ]
    )

    # Floor and ceiling: 1 m quads over every coarse cell touching free space.
    step = int(round(_FLOOR_CELL_M / res))
    n_ci, n_cj = (free.shape[0] - 1) // step, (free.shape[1] - 1) // step
    touched = np.zeros((n_ci, n_cj), dtype=bool)
    for di in range(step + 1):
        for dj in range(step + 1):
            touched |= free[di : di + n_ci * step : step, dj : dj + n_cj * step : step]
    ci, cj = np.nonzero(touched)
    vid = -np.ones((n_ci + 1, n_cj + 1), dtype=np.int64)
    corners = np.concatenate([[ci, cj], [ci + 1, cj], [ci + 1, cj + 1], [ci, cj + 1]], axis=1).T
    used = np.unique(corners[:, 0] * (n_cj + 1) + corners[:, 1])
    vid.flat[used] = np.arange(len(used))
    un, ue = np.divmod(used, n_cj + 1)
    un_m, ue_m = un * _FLOOR_CELL_M, ue * _FLOOR_CELL_M
    floor_v = np.column_stack([un_m, ue_m, -floor_up(un_m, ue_m)])
    ceil_v = np.column_stack([un_m, ue_m, -ceiling_up(un_m, ue_m)])
    q0, q1, q2, q3 = vid[ci, cj], vid[ci + 1, cj], vid[ci + 1, cj + 1], vid[ci, cj + 1]
    quad_tris = np.concatenate([np.column_stack([q0, q1, q2]), np.column_stack([q0, q2, q3])])

    base_floor = len(wall_v)
    base_ceil = base_floor + len(used)
    vertices = np.vstack([wall_v, floor_v, ceil_v])
    triangles = np.vstack([wall_tris, quad_tris + base_floor, quad_tris + base_ceil])

    # Centre-line samples for world_info's width/height measurement (mid-height, every ~2 m).
    samples, directions = [], []
    for points, _ in polylines[:-4]:
        for k in range(0, len(points) - 1, 2):
            samples.append(points[k])
            directions.append(points[k + 1] - points[k])
    s = np.asarray(samples)
    mid_up = 0.5 * (floor_up(s[:, 0], s[:, 1]) + ceiling_up(s[:, 0], s[:, 1]))
    d = np.asarray(directions)
    start_ned = np.array([start_ne[0], start_ne[1], 0.0])
    info = {
        "seed": int(seed),
        "size_m": [float(size[0]), float(size[1])],
        "nominal_height_m": float(height_m),
        "min_width_m": float(min_width_m),
        "max_width_m": float(max_width_m),
        "passage_length_m": round(passage_length_m, 1),
        "node_count": int(len(nodes)),
        "loop_count": int(loops),
        "protrusion_count": int(n_protrusions),
        "ceiling_protrusion_count": int(n_hangs),
        "boundary_openings": _count_boundary_openings(free),
        "entrance_ned": [float(n_entry), 0.0, round(-float(floor_up(n_entry, 0.0)), 3)],
        "exit_ned": [float(n_exit), float(size[1]), round(-float(floor_up(n_exit, size[1])), 3)],
        "free_area_m2": round(float(np.count_nonzero(free)) * res * res, 1),
        "exit_reachable": exit_reachable,
        "unreachable_free_fraction": round(unreachable_fraction, 4),
        "passable_width_m": float(passable_width_m),
        "exit_reachable_at_vehicle_width": exit_reachable_vehicle,
        "vehicle_reachable_fraction": round(float(vehicle_reach_fraction), 4),
        "centerline_ned": np.column_stack([s, -mid_up]),
        "centerline_dir_ned": np.column_stack([d, np.zeros(len(d))]),
    }
    return World(
        name=name,
        vertices_ned=vertices,
        triangles=triangles.astype(np.int32),
        start_ned=start_ned,
        start_yaw_rad=float(np.pi / 2.0),
        description=(
            f"procedural cave, seed {seed}: {size[0]:.0f} m x {size[1]:.0f} m, "
            f"~{height_m:.1f} m high, widths {min_width_m}-{max_width_m} m"
        ),
        info=info,
    )
