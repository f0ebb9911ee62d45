"""Private numba kernels of the point-cloud spatial index (DESIGN §3.8).

The safety filter needs, for every sample of a backup rollout, the exact Euclidean distance
from the vehicle position (nominal filter) or from the box of possible positions (robust
filter, paper §III and §IV.E) to the nearest raw cloud point. These kernels are called from
inside other numba kernels, so the index is a *plain tuple of numpy arrays* and every query
is an allocation-free ``@njit`` function.

Tree layout (``tree = (points, bounds, node_start, node_end, grow, node_grow)``):

- ``points`` (M, 3) float64: the cloud, reordered so that every node owns a contiguous range.
- ``bounds`` (n_nodes, 6) float64: the tight axis-aligned bounding box of each node's points,
  ``[lo_x, lo_y, lo_z, hi_x, hi_y, hi_z]``; an empty node has ``lo = +inf, hi = -inf``.
- ``node_start``, ``node_end`` (n_nodes,) int64: the node's range ``[start, end)`` in ``points``.
- ``grow`` (M, 2) float64: how much each point's own position error grows the cylinder of a
  cylinder query, horizontally and vertically (m, >= 0; zero for a point as exact as the
  cloud's stamp; :func:`with_growth` sets it from the points' ages, the safety filter's
  out-of-view memory term); ``node_grow`` (n_nodes, 2): its maxima over each node's points.

It is a balanced k-d tree in implicit heap order: node ``i`` has children ``2i+1`` and ``2i+2``,
every leaf sits at the same depth, ``n_nodes = 2**(depth+1) - 1`` and node ``i`` is a leaf iff
``i >= (n_nodes - 1) // 2``. Each split halves the node's points at the median of the axis on
which the node's cell is widest; leaves hold at most ``LEAF_SIZE`` points. Because the tree is
complete, the queries walk it without a stack: they climb back to the parent by index and keep
one bit per depth ("far child still to check") in an integer, so they allocate nothing.

Distances are exact: pruning only ever discards a node whose bounding-box distance is at least
the best squared distance found so far, and a bounding box is built from the very coordinates
of its points, so the box distance never exceeds the distance to any point inside it.

Query kernels assume a finite query (the Python wrappers validate). A non-finite query or an
inverted box gets the conservative answer ``(0.0, -1)`` from the nearest-point kernels ("no
clearance can be certified"); ``points_within`` reports 0 points for it, so kernels that use
it for safety must check their query themselves.
"""

from __future__ import annotations

import math

import numpy as np
from numba import literally, njit

# Points per leaf (at most). Measured on lidar-like 30k clouds: 4 or 6 query no faster than 8
# but build ~20% slower; 16 builds ~15% faster but queries ~7% slower.
LEAF_SIZE = 8

# Voxel keys pack three signed 21-bit voxel indices into one int64.
_KEY_BITS = 21
_KEY_SPAN = 1 << _KEY_BITS
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


# --------------------------------------------------------------------------------------------
# Build
# --------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _median3(a, b, c):
    if a < b:
        if b < c:
            return b
        return c if a < c else a
    if a < c:
        return a
    return c if b < c else b


# Ranges this short are finished by insertion sort; larger ones take their pivot from a sample.
_SMALL_RANGE = 16
_SAMPLE_RANGE = 512
_SAMPLE_SIZE = 31


@njit(cache=True)
def _select(key, perm, start, end, k, sample):
    """Reorder ``key[start:end]`` (and ``perm`` alongside) so ``key[k]`` is its k-th smallest.

    Afterwards ``key[start:k] <= key[k] <= key[k+1:end]``. Quickselect with branch-free Lomuto
    partitions (random lidar data makes a branchy Hoare partition mispredict on every element):
    the pivot is the sample median, so one pass usually leaves a short range. When no key is
    below the pivot, a second pass with ``<=`` gathers the pivot's equals, so runs of equal
    keys (planar clouds, duplicates) still make progress.
    """
    lo = start
    hi = end
    while hi - lo > _SMALL_RANGE:
        m = hi - lo
        if m >= _SAMPLE_RANGE:
            # Median of an evenly spaced sample, at the target's relative rank.
            step = m // _SAMPLE_SIZE
            for s in range(_SAMPLE_SIZE):
                v = key[lo + s * step]
                j = s - 1
                while j >= 0 and sample[j] > v:
                    sample[j + 1] = sample[j]
                    j -= 1
                sample[j + 1] = v
            rank = ((k - lo) * _SAMPLE_SIZE) // m
            pivot = sample[rank]
        else:
            pivot = _median3(key[lo], key[lo + m // 2], key[hi - 1])
        store = lo
        for i in range(lo, hi):
            v = key[i]
            pv = perm[i]
            key[i] = key[store]
            perm[i] = perm[store]
            key[store] = v
            perm[store] = pv
            store += v < pivot
        if store == lo:
            for i in range(lo, hi):
                v = key[i]
                pv = perm[i]
                key[i] = key[store]
                perm[i] = perm[store]
                key[store] = v
                perm[store] = pv
                store += v <= pivot
            if k < store or store == lo:  # store == lo only for unordered (NaN) keys
                return
            lo = store
        elif k < store:
            hi = store
        else:
            lo = store
    for i in range(lo + 1, hi):
        v = key[i]
        pv = perm[i]
        j = i - 1
        while j >= lo and key[j] > v:
            key[j + 1] = key[j]
            perm[j + 1] = perm[j]
            j -= 1
        key[j + 1] = v
        perm[j + 1] = pv


@njit(cache=True)
def _tree_depth(n_points, leaf_size):
    depth = 0
    leaves = 1
    while n_points > leaves * leaf_size:
        leaves *= 2
        depth += 1
    return depth


@njit(cache=True)
def build_tree_with_perm(points):
    """Build the tree; also return ``perm`` with ``tree[0][i] == points[perm[i]]``.

    ``points`` must be (M, 3) float64 and finite (the wrapper drops non-finite rows); a
    non-finite coordinate raises ``ValueError``. Top-down, each node selects its median on
    one coordinate, held in a contiguous ``key`` array gathered through ``perm`` (cheaper
    than swapping whole rows); the points are reordered once at the end and the tight boxes
    computed bottom-up. O(M log M).
    """
    n = points.shape[0]
    perm = np.arange(n)
    key = np.empty(n, dtype=np.float64)
    sample = np.empty(_SAMPLE_SIZE, dtype=np.float64)
    depth = _tree_depth(n, LEAF_SIZE)
    n_nodes = (1 << (depth + 1)) - 1
    first_leaf = (n_nodes - 1) // 2
    bounds = np.empty((n_nodes, 6), dtype=np.float64)
    node_start = np.zeros(n_nodes, dtype=np.int64)
    node_end = np.zeros(n_nodes, dtype=np.int64)
    # Cells (not tight boxes) steer the split axis top-down; they cost nothing to propagate.
    cells = np.empty((n_nodes, 6), dtype=np.float64)
    for ax in range(3):
        cells[0, ax] = np.inf
        cells[0, 3 + ax] = -np.inf
    for i in range(n):
        for ax in range(3):
            v = points[i, ax]
            if not math.isfinite(v):
                raise ValueError("build_tree: points must be finite (drop NaN/inf rows first)")
            if v < cells[0, ax]:
                cells[0, ax] = v
            if v > cells[0, 3 + ax]:
                cells[0, 3 + ax] = v
    node_start[0] = 0
    node_end[0] = n
    for node in range(first_leaf):
        s = node_start[node]
        e = node_end[node]
        left = 2 * node + 1
        right = left + 1
        mid = s + (e - s) // 2
        dim = 0
        widest = cells[node, 3] - cells[node, 0]
        for ax in range(1, 3):
            w = cells[node, 3 + ax] - cells[node, ax]
            if w > widest:
                widest = w
                dim = ax
        split = cells[node, dim]
        if mid < e:
            for i in range(s, e):
                key[i] = points[perm[i], dim]
            _select(key, perm, s, e, mid, sample)
            split = key[mid]
        for c in range(6):
            cells[left, c] = cells[node, c]
            cells[right, c] = cells[node, c]
        cells[left, 3 + dim] = split
        cells[right, dim] = split
        node_start[left] = s
        node_end[left] = mid
        node_start[right] = mid
        node_end[right] = e
    pts = np.empty((n, 3), dtype=np.float64)
    for i in range(n):
        for ax in range(3):
            pts[i, ax] = points[perm[i], ax]
    # Tight boxes bottom-up: leaves from their points, then each parent as the union.
    for node in range(first_leaf, n_nodes):
        for ax in range(3):
            bounds[node, ax] = np.inf
            bounds[node, 3 + ax] = -np.inf
        for i in range(node_start[node], node_end[node]):
            for ax in range(3):
                v = pts[i, ax]
                if v < bounds[node, ax]:
                    bounds[node, ax] = v
                if v > bounds[node, 3 + ax]:
                    bounds[node, 3 + ax] = v
    for node in range(first_leaf - 1, -1, -1):
        left = 2 * node + 1
        right = left + 1
        for ax in range(3):
            bounds[node, ax] = min(bounds[left, ax], bounds[right, ax])
            bounds[node, 3 + ax] = max(bounds[left, 3 + ax], bounds[right, 3 + ax])
    grow = np.zeros((n, 2), dtype=np.float64)
    node_grow = np.zeros((n_nodes, 2), dtype=np.float64)
    return (pts, bounds, node_start, node_end, grow, node_grow), perm


@njit(cache=True)
def build_tree(points):
    """Build the static tree of an (M, 3) float64 finite cloud; see the module docstring."""
    tree, _ = build_tree_with_perm(points)
    return tree


@njit(cache=True)
def with_growth(tree, ages_s, rate_h, cap_h, rate_v, cap_v):
    """``tree`` with each point's cylinder growth set from its age (s, >= 0, tree order):
    min(rate_h age, cap_h) horizontally, min(rate_v age, cap_v) vertically (m), and the
    node maxima (bottom-up). The points, boxes and ranges are shared, not copied."""
    points, bounds, node_start, node_end, _, _ = tree
    n = points.shape[0]
    n_nodes = bounds.shape[0]
    first_leaf = (n_nodes - 1) // 2
    grow = np.zeros((n, 2), dtype=np.float64)
    node_grow = np.zeros((n_nodes, 2), dtype=np.float64)
    for i in range(n):
        a = ages_s[i]
        if a > 0.0:  # (a NaN age grows by the caps: fails closed)
            grow[i, 0] = min(rate_h * a, cap_h)
            grow[i, 1] = min(rate_v * a, cap_v)
        elif not (a <= 0.0):
            grow[i, 0] = cap_h
            grow[i, 1] = cap_v
    for node in range(first_leaf, n_nodes):
        for i in range(node_start[node], node_end[node]):
            node_grow[node, 0] = max(node_grow[node, 0], grow[i, 0])
            node_grow[node, 1] = max(node_grow[node, 1], grow[i, 1])
    for node in range(first_leaf - 1, -1, -1):
        for c in range(2):
            node_grow[node, c] = max(node_grow[2 * node + 1, c], node_grow[2 * node + 2, c])
    return (points, bounds, node_start, node_end, grow, node_grow)


# --------------------------------------------------------------------------------------------
# Queries
# --------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _gap2(bounds, node, lox, loy, loz, hix, hiy, hiz):
    """Squared distance between the query box and a node's bounding box (0 if they overlap)."""
    gx = max(0.0, bounds[node, 0] - hix, lox - bounds[node, 3])
    gy = max(0.0, bounds[node, 1] - hiy, loy - bounds[node, 4])
    gz = max(0.0, bounds[node, 2] - hiz, loz - bounds[node, 5])
    return gx * gx + gy * gy + gz * gz


@njit(cache=True, inline="always")
def _cyl2(gx, gy, gz, rh, rv):
    """The search key, s |s|, of the signed distance s from a z-aligned cylinder (radius rh,
    half-height rv) to a point at per-axis offsets (gx, gy, gz) >= 0 from its centre: with
    e_h = |g_xy| - rh and e_v = gz - rv, s = sqrt(max(e_h, 0)^2 + max(e_v, 0)^2) outside and
    max(e_h, e_v) <= 0 inside (minus the depth to its surface, down to -min(rh, rv) at the
    centre). s grows with |g_xy| and gz, so the per-axis gaps of a box (the least offsets of
    its points) give a lower bound for them all. rh = rv = 0: the squared Euclidean distance."""
    if rh == 0.0 and rv == 0.0:
        return gx * gx + gy * gy + gz * gz
    e_h = math.sqrt(gx * gx + gy * gy) - rh
    e_v = gz - rv
    if e_h <= 0.0 and e_v <= 0.0:
        s_in = max(e_h, e_v)
        return -(s_in * s_in)
    h = max(0.0, e_h)
    v = max(0.0, e_v)
    return h * h + v * v


@njit(cache=True, inline="always")
def _gap2_cyl(bounds, node, lox, loy, loz, hix, hiy, hiz, rh, rv):
    """_gap2 for the query box grown by the cylinder (rh, rv) (_cyl2)."""
    gx = max(0.0, bounds[node, 0] - hix, lox - bounds[node, 3])
    gy = max(0.0, bounds[node, 1] - hiy, loy - bounds[node, 4])
    gz = max(0.0, bounds[node, 2] - hiz, loz - bounds[node, 5])
    return _cyl2(gx, gy, gz, rh, rv)


@njit(cache=True, inline="always")
def _node_key(bounds, node_grow, aged, node, lox, loy, loz, hix, hiy, hiz, rh, rv):
    """_gap2_cyl of a node, its cylinder grown by the node's largest point growth if aged."""
    if aged:
        rh += node_grow[node, 0]
        rv += node_grow[node, 1]
    return _gap2_cyl(bounds, node, lox, loy, loz, hix, hiy, hiz, rh, rv)


@njit(cache=True)
def _nearest_box_core(tree, lox, loy, loz, hix, hiy, hiz, upper_m, rh, rv):
    """:func:`_box_core` for a tree whose points grow the cylinder, or for one without."""
    node_grow = tree[5]
    if node_grow[0, 0] > 0.0 or node_grow[0, 1] > 0.0:
        return _box_core(tree, lox, loy, loz, hix, hiy, hiz, upper_m, rh, rv, True)
    return _box_core(tree, lox, loy, loz, hix, hiy, hiz, upper_m, rh, rv, False)


@njit(cache=True)
def _box_core(tree, lox, loy, loz, hix, hiy, hiz, upper_m, rh, rv, aged):
    """Nearest point to the box [lo, hi] strictly closer than ``upper_m``; see nearest_to_box.
    With a cylinder (rh, rv > 0; nearest_to_cylinder): the least signed distance from a
    cylinder centred anywhere in the box, a lower bound (exact for a point box). Each point's
    own growth (``grow``, the module doc) widens the cylinder for that point: its nodes are
    pruned with their maxima (``node_grow``), which bound every point inside."""
    points, bounds, node_start, node_end, grow, node_grow = tree
    if not (
        math.isfinite(lox)
        and math.isfinite(loy)
        and math.isfinite(loz)
        and math.isfinite(hix)
        and math.isfinite(hiy)
        and math.isfinite(hiz)
    ):
        return -min(rh + node_grow[0, 0], rv + node_grow[0, 1]), -1
    # ``aged`` (a literal: numba compiles this twice, and for a tree without growth the
    # growth's branches, a fifth of the filter step, are pruned away): points grow the
    # cylinder, the nodes by their maxima, the points by their own.
    literally(aged)
    if points.shape[0] == 0:
        return upper_m, -1
    # The least distance there can be: 0, or a cylinder's -min(rh, rv) (a point at its centre).
    floor_m = -min(rh + node_grow[0, 0], rv + node_grow[0, 1])
    if not (upper_m > floor_m):
        return upper_m, -1
    floor2 = -(floor_m * floor_m)
    # Search slightly beyond upper_m in squared space, then decide on the exact distance, so
    # the rounding of upper_m**2 can never hide a point that is strictly closer than upper_m
    # (the added smallest subnormal covers upper_m**2 underflowing to zero or a subnormal).
    # Keys are s |s| (signed inside a cylinder), so upper_m may be negative there.
    best2 = upper_m * abs(upper_m) + upper_m * upper_m * 1e-12 + 5e-324
    best_i = -1
    n_nodes = bounds.shape[0]
    first_leaf = (n_nodes - 1) // 2
    if _node_key(bounds, node_grow, aged, 0, lox, loy, loz, hix, hiy, hiz, rh, rv) >= best2:
        return upper_m, -1
    # Stackless depth-first walk: bit d of ``pending`` says "the far child at depth d still
    # needs its (re)check when we climb back". A complete tree is never 63 levels deep.
    node = 0
    depth = 0
    pending = 0
    while True:
        descend = False
        if node < first_leaf:
            left = 2 * node + 1
            right = left + 1
            dl = _node_key(bounds, node_grow, aged, left, lox, loy, loz, hix, hiy, hiz, rh, rv)
            dr = _node_key(bounds, node_grow, aged, right, lox, loy, loz, hix, hiy, hiz, rh, rv)
            if dl <= dr:
                near = left
                d_near = dl
                d_far = dr
            else:
                near = right
                d_near = dr
                d_far = dl
            if d_near < best2:
                if d_far < best2:
                    pending |= 1 << depth
                else:
                    pending &= ~(1 << depth)
                node = near
                depth += 1
                descend = True
        else:
            own = aged and (node_grow[node, 0] > 0.0 or node_grow[node, 1] > 0.0)
            for i in range(node_start[node], node_end[node]):
                px = points[i, 0]
                py = points[i, 1]
                pz = points[i, 2]
                dx = max(0.0, lox - px, px - hix)
                dy = max(0.0, loy - py, py - hiy)
                dz = max(0.0, loz - pz, pz - hiz)
                if own:
                    d2 = _cyl2(dx, dy, dz, rh + grow[i, 0], rv + grow[i, 1])
                else:
                    d2 = _cyl2(dx, dy, dz, rh, rv)
                if d2 < best2:
                    best2 = d2
                    best_i = i
        if descend:
            continue
        # Climb until a pending far sibling is still worth visiting (best2 may have shrunk).
        while node != 0 and best2 > floor2:
            child = node
            node = (node - 1) // 2
            depth -= 1
            bit = 1 << depth
            if pending & bit:
                pending &= ~bit
                far = child + 1 if child % 2 == 1 else child - 1
                key = _node_key(bounds, node_grow, aged, far, lox, loy, loz, hix, hiy, hiz, rh, rv)
                if key < best2:
                    node = far
                    depth += 1
                    descend = True
                    break
        if not descend:
            break
    if best_i < 0:
        return upper_m, -1
    dist = math.copysign(math.sqrt(abs(best2)), best2)
    if dist < upper_m:
        return dist, best_i
    return upper_m, -1


@njit(cache=True)
def nearest_to_point(tree, x, y, z, upper_m):
    """Exact nearest point to (x, y, z) if closer than ``upper_m``: ``(dist_m, index)``.

    Returns ``(upper_m, -1)`` when no point is strictly closer than ``upper_m`` (and for an
    empty tree). ``upper_m = inf`` gives the exact nearest. Pass a running minimum as
    ``upper_m`` to prune. ``index`` refers to ``tree[0]``.
    """
    return _nearest_box_core(tree, x, y, z, x, y, z, upper_m, 0.0, 0.0)


@njit(cache=True)
def nearest_to_box(tree, lo, hi, upper_m):
    """Exact distance from the box [lo, hi] (float64 (3,)) to its nearest point, and its index.

    0.0 if a point lies in the box. Same ``upper_m`` semantics as :func:`nearest_to_point`.
    An inverted box (lo > hi on some axis) is treated as the conservative ``(0.0, -1)``.
    """
    if lo[0] > hi[0] or lo[1] > hi[1] or lo[2] > hi[2]:
        return 0.0, -1
    return _nearest_box_core(tree, lo[0], lo[1], lo[2], hi[0], hi[1], hi[2], upper_m, 0.0, 0.0)


@njit(cache=True)
def nearest_to_cylinder(tree, x, y, z, rh, rv, upper_m):
    """The least signed distance from the z-aligned cylinder centred at (x, y, z), radius
    ``rh`` and half-height ``rv`` (m, >= 0), to a point, and that point's index: for a point
    q, sqrt(max(0, e_h)^2 + max(0, e_v)^2) outside, max(e_h, e_v) inside (negative: the
    depth), e_h = |q_xy - c_xy| - rh, e_v = |q_z - c_z| - rv. Signed, so that a plan deeper
    in still scores lower (the ranking needs it). Same ``upper_m`` semantics as
    :func:`nearest_to_point` (which it is for rh = rv = 0), upper_m down to -min(rh, rv).
    The safety filter's tube: where a sample can be when its horizontal and vertical errors
    are bounded apart."""
    return _nearest_box_core(tree, x, y, z, x, y, z, upper_m, rh, rv)


@njit(cache=True)
def nearest_to_box_cylinder(tree, lo, hi, rh, rv, upper_m):
    """A lower bound of :func:`nearest_to_cylinder` for every cylinder (rh, rv) centred in the
    box [lo, hi] (exact for a point box; see ``_cyl2``); the conservative ``(-min(rh, rv),
    -1)`` for an inverted box."""
    return box_cylinder_nearest(tree, lo[0], lo[1], lo[2], hi[0], hi[1], hi[2], rh, rv, upper_m)


@njit(cache=True)
def box_cylinder_nearest(tree, lox, loy, loz, hix, hiy, hiz, rh, rv, upper_m):
    """:func:`nearest_to_box_cylinder` with the box's corners as scalars (kernels that build
    boxes on the fly need no scratch array)."""
    if lox > hix or loy > hiy or loz > hiz:
        return -min(rh + tree[5][0, 0], rv + tree[5][0, 1]), -1
    return _nearest_box_core(tree, lox, loy, loz, hix, hiy, hiz, upper_m, rh, rv)


@njit(cache=True)
def points_within(tree, x, y, z, radius_m, out_idx):
    """Indices (into ``tree[0]``) of points with squared distance <= ``radius_m**2``.

    Writes up to ``out_idx.shape[0]`` indices into ``out_idx`` in tree order and returns the
    total number found, which may exceed the capacity. A point counts as within when
    ``dx*dx + dy*dy + dz*dz <= radius_m*radius_m``.
    """
    points, bounds, node_start, node_end, _, _ = tree
    cap = out_idx.shape[0]
    if points.shape[0] == 0 or not (radius_m >= 0.0):
        return 0
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        return 0
    r2 = radius_m * radius_m
    n_nodes = bounds.shape[0]
    first_leaf = (n_nodes - 1) // 2
    count = 0
    if _gap2(bounds, 0, x, y, z, x, y, z) > r2:
        return 0
    node = 0
    depth = 0
    pending = 0  # bit d: the right child at depth d is within reach and not yet visited
    while True:
        descend = False
        if node < first_leaf:
            left = 2 * node + 1
            go_left = _gap2(bounds, left, x, y, z, x, y, z) <= r2
            go_right = _gap2(bounds, left + 1, x, y, z, x, y, z) <= r2
            if go_left or go_right:
                if go_left and go_right:
                    pending |= 1 << depth
                else:
                    pending &= ~(1 << depth)
                node = left if go_left else left + 1
                depth += 1
                descend = True
        else:
            for i in range(node_start[node], node_end[node]):
                dx = points[i, 0] - x
                dy = points[i, 1] - y
                dz = points[i, 2] - z
                if dx * dx + dy * dy + dz * dz <= r2:
                    if count < cap:
                        out_idx[count] = i
                    count += 1
        if descend:
            continue
        while node != 0:
            child = node
            node = (node - 1) // 2
            depth -= 1
            bit = 1 << depth
            if pending & bit:
                pending &= ~bit
                node = child + 1
                depth += 1
                descend = True
                break
        if not descend:
            break
    return count


# --------------------------------------------------------------------------------------------
# Cloud preparation
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def finite_rows(points):
    """Boolean mask of rows whose three coordinates are all finite, and how many there are."""
    n = points.shape[0]
    mask = np.empty(n, dtype=np.bool_)
    count = 0
    for i in range(n):
        ok = (
            math.isfinite(points[i, 0])
            and math.isfinite(points[i, 1])
            and math.isfinite(points[i, 2])
        )
        mask[i] = ok
        count += ok
    return mask, count


@njit(cache=True)
def crop_sphere(points, center, radius_m):
    """Points with squared distance to ``center`` <= ``radius_m**2``, in input order."""
    n = points.shape[0]
    r2 = radius_m * radius_m
    keep = np.zeros(n, dtype=np.bool_)
    count = 0
    for i in range(n):
        dx = points[i, 0] - center[0]
        dy = points[i, 1] - center[1]
        dz = points[i, 2] - center[2]
        if dx * dx + dy * dy + dz * dz <= r2:
            keep[i] = True
            count += 1
    out = np.empty((count, 3), dtype=np.float64)
    j = 0
    for i in range(n):
        if keep[i]:
            for ax in range(3):
                out[j, ax] = points[i, ax]
            j += 1
    return out


@njit(cache=True)
def voxel_keys(points, voxel_m, base_x, base_y, base_z):
    """Packed int64 voxel key per point, or -1 when the point is outside the key range.

    Voxel index ``ix = floor(x / voxel_m) - base_x + 2**20`` must lie in ``[0, 2**21)`` (same
    for y, z); with 0.1 m voxels that is +-104 km around the base voxel.
    """
    n = points.shape[0]
    keys = np.empty(n, dtype=np.int64)
    for i in range(n):
        # np.floor keeps a float, so NaN/inf reach the test below (math.floor raises on them).
        fx = np.floor(points[i, 0] / voxel_m)
        fy = np.floor(points[i, 1] / voxel_m)
        fz = np.floor(points[i, 2] / voxel_m)
        if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):
            keys[i] = -1
            continue
        ix = fx - base_x + _KEY_OFFSET
        iy = fy - base_y + _KEY_OFFSET
        iz = fz - base_z + _KEY_OFFSET
        if ix < 0 or ix >= _KEY_SPAN or iy < 0 or iy >= _KEY_SPAN or iz < 0 or iz >= _KEY_SPAN:
            keys[i] = -1
            continue
        keys[i] = (np.int64(ix) << (2 * _KEY_BITS)) | (np.int64(iy) << _KEY_BITS) | np.int64(iz)
    return keys


@njit(cache=True)
def _radix_argsort(keys):
    """Stable argsort of int64 keys: least-significant-digit radix sort, 11 bits per pass.

    O(n) per 11 bits of ``max - min`` key: a 15 m crop at 0.1 m needs 3 passes.
    """
    n = keys.shape[0]
    order = np.arange(n)
    if n < 2:
        return order
    kmin = keys[0]
    kmax = keys[0]
    for i in range(n):
        v = keys[i]
        if v < kmin:
            kmin = v
        if v > kmax:
            kmax = v
    span = kmax - kmin
    tmp = np.empty(n, dtype=np.int64)
    counts = np.empty(2049, dtype=np.int64)
    shift = 0
    while (span >> shift) > 0:
        counts[:] = 0
        for i in range(n):
            counts[(((keys[i] - kmin) >> shift) & 2047) + 1] += 1
        for d in range(2048):
            counts[d + 1] += counts[d]
        for i in range(n):
            j = order[i]
            d = ((keys[j] - kmin) >> shift) & 2047
            tmp[counts[d]] = j
            counts[d] += 1
        order, tmp = tmp, order
        shift += 11
    return order


@njit(cache=True)
def _dense_keys(keys):
    """Re-pack voxel keys densely over their bounding range, keeping their order (-1 stays).

    Fewer significant bits mean fewer radix passes: a 30 m x 30 m x 10 m crop at 0.1 m
    voxels needs 24 bits instead of the ~50 a sparse x-major key spans.
    """
    mask = np.int64(_KEY_SPAN - 1)
    lo = np.full(3, _KEY_SPAN, dtype=np.int64)
    hi = np.full(3, -1, dtype=np.int64)
    n = keys.shape[0]
    for i in range(n):
        k = keys[i]
        if k < 0:
            continue
        f0 = k >> (2 * _KEY_BITS)
        f1 = (k >> _KEY_BITS) & mask
        f2 = k & mask
        lo[0] = min(lo[0], f0)
        lo[1] = min(lo[1], f1)
        lo[2] = min(lo[2], f2)
        hi[0] = max(hi[0], f0)
        hi[1] = max(hi[1], f1)
        hi[2] = max(hi[2], f2)
    s1 = hi[1] - lo[1] + 1
    s2 = hi[2] - lo[2] + 1
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        k = keys[i]
        if k < 0:
            out[i] = -1
        else:
            f0 = (k >> (2 * _KEY_BITS)) - lo[0]
            f1 = ((k >> _KEY_BITS) & mask) - lo[1]
            f2 = (k & mask) - lo[2]
            out[i] = (f0 * s1 + f1) * s2 + f2
    return out


@njit(cache=True)
def voxel_centroids(points, keys, voxel_m):
    """Group points by key (keys >= 0 only) -> (sorted unique keys, per-voxel centroids).

    A centroid that rounding pushes out of its voxel on some axis takes that coordinate from
    the voxel's first member instead, so every representative lies in its own voxel.
    """
    order = _radix_argsort(_dense_keys(keys))
    n = keys.shape[0]
    first = 0
    while first < n and keys[order[first]] < 0:
        first += 1
    n_groups = 0
    prev = np.int64(-1)
    for j in range(first, n):
        k = keys[order[j]]
        if j == first or k != prev:
            n_groups += 1
            prev = k
    out_keys = np.empty(n_groups, dtype=np.int64)
    out = np.zeros((n_groups, 3), dtype=np.float64)
    g = -1
    j = first
    while j < n:
        k = keys[order[j]]
        g += 1
        out_keys[g] = k
        lead = order[j]
        sx = 0.0
        sy = 0.0
        sz = 0.0
        m = 0
        while j < n and keys[order[j]] == k:
            i = order[j]
            sx += points[i, 0]
            sy += points[i, 1]
            sz += points[i, 2]
            m += 1
            j += 1
        c = (sx / m, sy / m, sz / m)
        for ax in range(3):
            if np.floor(c[ax] / voxel_m) == np.floor(points[lead, ax] / voxel_m):
                out[g, ax] = c[ax]
            else:
                out[g, ax] = points[lead, ax]
    return out_keys, out


@njit(cache=True)
def voxel_downsample(points, voxel_m):
    """One representative (the centroid) per occupied voxel of size ``voxel_m``.

    Voxels are ``floor(p / voxel_m)``; output order is by voxel key (x-major), deterministic.
    ``points`` must be finite and span fewer than 2**21 voxels per axis (the wrapper checks);
    otherwise ``ValueError``.
    """
    n = points.shape[0]
    if n == 0:
        return np.empty((0, 3), dtype=np.float64)
    base = np.empty(3, dtype=np.float64)
    for ax in range(3):
        lo = np.inf
        hi = -np.inf
        for i in range(n):
            v = points[i, ax]
            if v < lo:
                lo = v
            if v > hi:
                hi = v
        # Centre the key window on the cloud so the full 2**21 span is usable.
        base[ax] = np.floor(0.5 * (lo + hi) / voxel_m)
    keys = voxel_keys(points, voxel_m, base[0], base[1], base[2])
    for i in range(n):
        if keys[i] < 0:
            # Never drop a point silently: an obstacle missing from the index is unsafe.
            raise ValueError("voxel_downsample: non-finite point or cloud too wide for voxel_m")
    _, out = voxel_centroids(points, keys, voxel_m)
    return out


# --------------------------------------------------------------------------------------------
# Cloud memory (companion.core.cloud_memory)
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def memory_merge(keys, points, stamps, new_keys, new_points, stamp_s, newest_s, max_age_s):
    """Merge one scan's voxels into the sorted memory, dropping voxels aged out at ``newest_s``.

    ``keys`` and ``new_keys`` are sorted, unique and >= 0. A voxel present in both takes the
    new point and stamp unless it already holds a newer stamp (``stamps > stamp_s``). A voxel
    is kept while ``newest_s - stamp <= max_age_s``. Returns
    ``(keys, points, stamps, n_changed, n_evicted)``; ``n_changed`` counts created or
    refreshed voxels.
    """
    n_old = keys.shape[0]
    n_new = new_keys.shape[0]
    cap = n_old + n_new
    out_keys = np.empty(cap, dtype=np.int64)
    out_points = np.empty((cap, 3), dtype=np.float64)
    out_stamps = np.empty(cap, dtype=np.float64)
    i = 0
    j = 0
    n = 0
    changed = 0
    evicted = 0
    while i < n_old or j < n_new:
        take_old = j >= n_new or (i < n_old and keys[i] < new_keys[j])
        take_new = i >= n_old or (j < n_new and new_keys[j] < keys[i])
        if take_old:
            src_new = False
            k = keys[i]
            s = stamps[i]
            i += 1
        elif take_new:
            src_new = True
            k = new_keys[j]
            s = stamp_s
            j += 1
            changed += 1
        else:  # same voxel in both
            k = keys[i]
            if stamps[i] <= stamp_s:
                src_new = True
                s = stamp_s
                changed += 1
            else:
                src_new = False
                s = stamps[i]
            i += 1
            j += 1
        if newest_s - s > max_age_s:
            evicted += 1
            continue
        out_keys[n] = k
        out_stamps[n] = s
        for ax in range(3):
            out_points[n, ax] = new_points[j - 1, ax] if src_new else points[i - 1, ax]
        n += 1
    return out_keys[:n], out_points[:n], out_stamps[:n], changed, evicted


@njit(cache=True)
def memory_select(points, stamps, seen, now_s, max_age_s, center, radius_m):
    """Voxels young at ``now_s`` (``now_s - stamp <= max_age_s``) within ``radius_m`` of
    ``center`` (squared distance <= radius**2): ``(points, stamps, seen)`` in memory order
    (``seen``: when each was last observed)."""
    n = points.shape[0]
    r2 = radius_m * radius_m
    keep = np.empty(n, dtype=np.bool_)
    count = 0
    for i in range(n):
        dx = points[i, 0] - center[0]
        dy = points[i, 1] - center[1]
        dz = points[i, 2] - center[2]
        ok = (now_s - stamps[i] <= max_age_s) and (dx * dx + dy * dy + dz * dz <= r2)
        keep[i] = ok
        count += ok
    out_points = np.empty((count, 3), dtype=np.float64)
    out_stamps = np.empty(count, dtype=np.float64)
    out_seen = np.empty(count, dtype=np.float64)
    j = 0
    for i in range(n):
        if keep[i]:
            for ax in range(3):
                out_points[j, ax] = points[i, ax]
            out_stamps[j] = stamps[i]
            out_seen[j] = seen[i]
            j += 1
    return out_points, out_stamps, out_seen
