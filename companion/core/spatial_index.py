"""Exact nearest-point queries on a lidar point cloud (DESIGN §3.3, §3.8).

The barrier h(x) of DESIGN §3.3 is the distance from the vehicle to the nearest raw cloud
point minus the vehicle radius and hard margin; the robust filter (paper §III) needs the
same distance from the box of possible positions (paper §IV.E). :class:`PointIndex`
validates a cloud, optionally crops it to the reach of the backup flow and voxel
down-samples it, and builds the static k-d tree of :mod:`companion.core._index_kernels`.
Numba kernels of the filter take ``index.tree`` and call ``nearest_to_point`` /
``nearest_to_box`` from that module directly, passing their running minimum as ``upper_m``.

Input policy: non-finite points (NaN, inf in any coordinate) are dropped and counted in
``rejected_count``, never indexed. Wrong shapes or dtypes raise ``ValueError``.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numba import njit

from companion.core import _index_kernels as _k

__all__ = ["PointIndex", "bench_index", "lidar_like_cloud", "warm_up"]


def _as_cloud(points: object, name: str = "points") -> np.ndarray:
    """Validate an (N, 3) real array and return it as C-contiguous float64."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{name} must be a real numeric array, got dtype {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=np.float64)


def _as_vec3(value: object, name: str) -> np.ndarray:
    arr = np.asarray(value)
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{name} must be real numeric, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr


def _check_voxel_span(points: np.ndarray, voxel_m: float) -> None:
    if points.shape[0] == 0:
        return
    span_voxels = (points.max(axis=0) - points.min(axis=0)) / voxel_m
    if np.any(span_voxels >= float(1 << (_k._KEY_BITS - 1))):
        raise ValueError(
            f"cloud spans {span_voxels.max():.0f} voxels of {voxel_m} m on one axis; "
            f"at most {1 << (_k._KEY_BITS - 1)} are supported (crop first)"
        )


def _positive_finite(value: object, name: str) -> float:
    v = float(value)  # type: ignore[arg-type]
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be a finite positive number, got {value!r}")
    return v


class PointIndex:
    """A static exact nearest-point index over one cloud.

    Attributes:
        points: (M, 3) float64, the indexed points in tree order (``tree[0]``); query indices
            refer to these rows.
        tree: the kernel tuple ``(points, bounds, node_start, node_end)``.
        size: M.
        rejected_count: non-finite input points dropped.
        is_empty: M == 0. Queries on an empty index return ``(inf, -1)``: no obstacle known.
            Callers must treat "no cloud" as a fail-safe condition themselves (DESIGN §5).
    """

    __slots__ = ("points", "tree", "size", "rejected_count", "ages_s", "_grown")

    def __init__(
        self, tree: tuple, rejected_count: int = 0, ages_s: np.ndarray | None = None
    ) -> None:
        self.tree = tree
        self.points: np.ndarray = tree[0]
        self.size: int = int(tree[0].shape[0])
        self.rejected_count: int = int(rejected_count)
        # How much older than the cloud's stamp each point (tree order) is, s; None: none.
        self.ages_s = ages_s
        if ages_s is not None and np.shape(ages_s) != (self.size,):
            raise ValueError(f"ages_s must have shape ({self.size},), got {np.shape(ages_s)}")
        self._grown: tuple = ((), tree)  # (growth, the tree grown by it): grown_tree's cache

    def grown_tree(self, growth: tuple[float, float, float, float]) -> tuple:
        """The tree whose points grow a cylinder query by their ages (``_k.with_growth``;
        ``growth`` = (rate_h, cap_h, rate_v, cap_v)); the plain tree without ages. Cached for
        the last ``growth``: the daemon's cloud thread computes it (O(M)) before the control
        loop asks (``SafetyFilter.prepare_cloud``)."""
        if self.ages_s is None:
            return self.tree
        cached_growth, tree = self._grown
        if cached_growth != growth:
            tree = _k.with_growth(self.tree, self.ages_s, *growth)
            self._grown = (growth, tree)
        return tree

    @property
    def is_empty(self) -> bool:
        return self.size == 0

    def __len__(self) -> int:
        return self.size

    def __repr__(self) -> str:
        return f"PointIndex(size={self.size}, rejected_count={self.rejected_count})"

    @classmethod
    def empty(cls) -> PointIndex:
        return cls(_k.build_tree(np.empty((0, 3), dtype=np.float64)), 0)

    @classmethod
    def build(
        cls,
        points: object,
        *,
        voxel_m: float | None = None,
        center: object | None = None,
        crop_radius_m: float | None = None,
        ages_s: object | None = None,
    ) -> PointIndex:
        """Index ``points`` (N, 3): drop non-finite rows, crop, down-sample, build the tree.

        Args:
            points: (N, 3) real array in the core world frame, metres.
            voxel_m: if given (> 0), keep one centroid per voxel of this edge length. The
                centroid can lie up to ``voxel_m * sqrt(3)`` from a point it replaces: add
                that to the margin if the guarantee must hold for the raw points.
            center, crop_radius_m: both or neither; keep points within ``crop_radius_m`` of
                ``center`` (the reach of the backup flow). Applied before down-sampling.
            ages_s: optional (N,), how much older than the cloud's stamp each point is (s,
                >= 0; a memory's out-of-view points, ``CloudMemory.snapshot``'s
                ``with_ages``): kept in tree order as ``ages_s``, for the safety filter's
                estimator tube. Not with ``voxel_m`` or a crop; a row dropped as non-finite
                drops its age.
        """
        if ages_s is not None:
            if voxel_m is not None or center is not None:
                raise ValueError("ages_s cannot be combined with voxel_m or a crop")
            return cls._build_aged(points, ages_s)
        cloud = _as_cloud(points)
        finite, n_finite = _k.finite_rows(cloud)
        rejected = int(cloud.shape[0] - n_finite)
        if rejected:
            cloud = np.ascontiguousarray(cloud[finite])
        if (center is None) != (crop_radius_m is None):
            raise ValueError("center and crop_radius_m must be given together")
        if center is not None:
            c = _as_vec3(center, "center")
            r = float(crop_radius_m)  # type: ignore[arg-type]
            if not (r >= 0.0):  # inf is allowed: no crop
                raise ValueError(f"crop_radius_m must be >= 0, got {crop_radius_m!r}")
            if math.isfinite(r):
                cloud = _k.crop_sphere(cloud, c, r)
        if voxel_m is not None:
            v = _positive_finite(voxel_m, "voxel_m")
            _check_voxel_span(cloud, v)
            cloud = _k.voxel_downsample(cloud, v)
        return cls(_k.build_tree(cloud), rejected)

    @classmethod
    def _build_aged(cls, points: object, ages_s: object) -> PointIndex:
        cloud = _as_cloud(points)
        ages = np.asarray(ages_s, dtype=np.float64).reshape(-1)
        if ages.shape[0] != cloud.shape[0]:
            raise ValueError(f"ages_s has {ages.shape[0]} entries for {cloud.shape[0]} points")
        finite, n_finite = _k.finite_rows(cloud)
        rejected = int(cloud.shape[0] - n_finite)
        if rejected:
            cloud = np.ascontiguousarray(cloud[finite])
            ages = ages[finite]
        # A NaN age is kept as NaN: with_growth then gives that point the full growth.
        ages = np.where(ages > 0.0, ages, np.where(np.isnan(ages), np.nan, 0.0))
        tree, perm = _k.build_tree_with_perm(cloud)
        if not np.any(ages != 0.0):  # (NaN != 0) every point as old as the stamp: no ages
            return cls(tree, rejected)
        return cls(tree, rejected, np.ascontiguousarray(ages[perm]))

    def nearest(self, p: object, upper_m: float = math.inf) -> tuple[float, int]:
        """Exact distance from point ``p`` (3,) to the nearest indexed point, and its row.

        ``(upper_m, -1)`` if nothing is strictly closer than ``upper_m`` (or the index is
        empty).
        """
        q = _as_vec3(p, "p")
        d, i = _k.nearest_to_point(self.tree, q[0], q[1], q[2], _upper(upper_m))
        return float(d), int(i)

    def nearest_box(self, lo: object, hi: object, upper_m: float = math.inf) -> tuple[float, int]:
        """Exact distance from the box [lo, hi] to the nearest point (0.0 if one is inside)."""
        lo_a = _as_vec3(lo, "lo")
        hi_a = _as_vec3(hi, "hi")
        if np.any(lo_a > hi_a):
            raise ValueError(f"box must have lo <= hi, got lo={lo_a}, hi={hi_a}")
        d, i = _k.nearest_to_box(self.tree, lo_a, hi_a, _upper(upper_m))
        return float(d), int(i)

    def within(self, p: object, radius_m: float) -> np.ndarray:
        """Rows of all points with squared distance to ``p`` <= ``radius_m**2`` (tree order)."""
        q = _as_vec3(p, "p")
        r = float(radius_m)
        if not (r >= 0.0):
            raise ValueError(f"radius_m must be >= 0, got {radius_m!r}")
        cap = 64
        while True:
            out = np.empty(cap, dtype=np.int64)
            n = _k.points_within(self.tree, q[0], q[1], q[2], r, out)
            if n <= cap:
                return out[:n].copy()
            cap = n


def _upper(upper_m: float) -> float:
    u = float(upper_m)
    if math.isnan(u):
        raise ValueError("upper_m must not be NaN")
    return u


def warm_up() -> None:
    """Compile (or load from the numba cache) every index and cloud-memory kernel.

    Call once before reporting ready (DESIGN §2), so the first real scan does not pay for
    compilation.
    """
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.25], [2.0, 1.0, 0.5]])
    index = PointIndex.build(pts, voxel_m=0.1, center=np.zeros(3), crop_radius_m=10.0)
    index.nearest(np.ones(3))
    index.nearest_box(np.zeros(3), np.ones(3))
    index.within(np.ones(3), 1.0)
    from companion.core.cloud_memory import CloudMemory  # imports this module

    memory = CloudMemory()
    memory.insert(pts, 0.0)
    memory.insert(pts + 0.05, 0.1)
    memory.build_index(0.1, np.zeros(3), 10.0)


# --------------------------------------------------------------------------------------------
# Benchmark helpers (used by the benchmark CLI; tests only check they run)
# --------------------------------------------------------------------------------------------


def lidar_like_cloud(n_points: int, seed: int = 0) -> np.ndarray:
    """A cave-like cloud around the origin: floor, ceiling, two walls and two pillars.

    The vehicle sits at the origin; the nearest surface is the floor at z = -1.5 m and the
    wall at y = +2.5 m. Points are jittered by 2 cm (lidar range noise).
    """
    rng = np.random.default_rng(seed)
    n = int(n_points)
    kinds = rng.integers(0, 6, size=n)
    pts = np.empty((n, 3))
    u = rng.uniform(-20.0, 20.0, size=n)
    w = rng.uniform(-1.0, 1.0, size=n)
    # floor z = -1.5, ceiling z = +2.5 over |x| <= 20, -4 <= y <= 2.5
    y_span = rng.uniform(-4.0, 2.5, size=n)
    z_span = rng.uniform(-1.5, 2.5, size=n)
    theta = rng.uniform(0.0, 2.0 * np.pi, size=n)
    for k, (a, b, c) in enumerate(
        [
            (u, y_span, np.full(n, -1.5)),  # floor
            (u, y_span, np.full(n, 2.5)),  # ceiling
            (u, np.full(n, 2.5), z_span),  # left wall
            (u, np.full(n, -4.0), z_span),  # right wall
            (6.0 + 0.4 * np.cos(theta), -1.0 + 0.4 * np.sin(theta), z_span),  # pillar
            (-5.0 + 0.6 * np.cos(theta), 0.5 + 0.6 * np.sin(theta), z_span + 0.0 * w),  # pillar
        ]
    ):
        m = kinds == k
        pts[m, 0] = a[m]
        pts[m, 1] = b[m]
        pts[m, 2] = c[m]
    pts += rng.normal(0.0, 0.02, size=pts.shape)
    return pts


@njit(cache=True)
def _bench_point_loop(tree, queries, running_min):
    """What a rollout does: nearest distance at each sample, folding in the running minimum."""
    best = np.inf
    for j in range(queries.shape[0]):
        upper = best if running_min else np.inf
        d, _ = _k.nearest_to_point(tree, queries[j, 0], queries[j, 1], queries[j, 2], upper)
        if d < best:
            best = d
    return best


@njit(cache=True)
def _bench_box_loop(tree, queries, half_m, running_min):
    best = np.inf
    lo = np.empty(3)
    hi = np.empty(3)
    for j in range(queries.shape[0]):
        for ax in range(3):
            lo[ax] = queries[j, ax] - half_m
            hi[ax] = queries[j, ax] + half_m
        upper = best if running_min else np.inf
        d, _ = _k.nearest_to_box(tree, lo, hi, upper)
        if d < best:
            best = d
    return best


def _time_us(fn, repeats: int) -> tuple[float, float, float]:
    """(min, p50, p99) wall time of ``fn()`` in microseconds."""
    times = np.empty(repeats)
    for r in range(repeats):
        t0 = time.perf_counter()
        fn()
        times[r] = time.perf_counter() - t0
    times *= 1e6
    return float(times.min()), float(np.percentile(times, 50)), float(np.percentile(times, 99))


def bench_index(
    sizes: tuple[int, ...] = (1_000, 10_000, 30_000, 100_000, 300_000),
    *,
    n_queries: int = 200,
    box_half_m: float = 0.1,
    repeats: int = 200,
    seed: int = 0,
) -> dict:
    """Build and query timings on lidar-like clouds (pin the process to one core yourself).

    Queries follow a line from 0.5 m to 3 m from the nearest wall/floor, as one rollout does.
    Returns ``{"leaf_size", "n_queries", "box_half_m", "sizes": [row, ...]}``; per row:

    - ``build_ms_min`` / ``build_ms_p50``: ``build_tree`` on the raw cloud;
    - ``prepare_ms_p50``: ``PointIndex.build`` with a 15 m crop and 0.1 m voxels (what the
      daemon does per scan), and ``prepared_points`` it leaves;
    - ``{point,box}_{pruned,exact}_us_per_query_{min,p50}``: one njit loop over the queries,
      with ``upper_m`` = running minimum (``pruned``) or ``inf`` (``exact``), divided by
      ``n_queries``; ``..._loop_us_p99`` is the p99 of the whole loop.
      ``point_pruned_approach``: the same line walked towards the wall, so nearly every
      query improves the running minimum (the worst case for pruning).

    ``min`` is the best-of estimate of the uncontended cost on a shared machine.
    """
    s = np.linspace(0.0, 1.0, n_queries)
    # From (0, 2, 0.5): 0.5 m from the wall y = 2.5, to (4, -0.5, 1.5): 3 m from floor and wall.
    queries = np.column_stack([4.0 * s, 2.0 - 2.5 * s, 0.5 + 1.0 * s])
    approach = np.ascontiguousarray(queries[::-1])  # 3 m -> 0.5 m: the minimum keeps falling
    _k.build_tree(queries)  # compile / load the cache outside the timings
    rows = []
    for n in sizes:
        cloud = lidar_like_cloud(n, seed)
        build_repeats = max(5, min(50, 3_000_000 // max(n, 1)))
        b_min, b_p50, _ = _time_us(lambda c=cloud: _k.build_tree(c), build_repeats)
        prep = lambda c=cloud: PointIndex.build(  # noqa: E731
            c, voxel_m=0.1, center=np.zeros(3), crop_radius_m=15.0
        )
        prepared = prep()
        _, p_p50, _ = _time_us(prep, build_repeats)
        tree = _k.build_tree(cloud)
        row = {
            "points": int(n),
            "build_ms_min": b_min / 1e3,
            "build_ms_p50": b_p50 / 1e3,
            "prepare_ms_p50": p_p50 / 1e3,
            "prepared_points": prepared.size,
        }
        for name, fn in [
            ("point_pruned", lambda t=tree: _bench_point_loop(t, queries, True)),
            ("point_pruned_approach", lambda t=tree: _bench_point_loop(t, approach, True)),
            ("point_exact", lambda t=tree: _bench_point_loop(t, queries, False)),
            ("box_pruned", lambda t=tree: _bench_box_loop(t, queries, box_half_m, True)),
            ("box_exact", lambda t=tree: _bench_box_loop(t, queries, box_half_m, False)),
        ]:
            fn()
            t_min, t_p50, t_p99 = _time_us(fn, repeats)
            row[f"{name}_us_per_query_min"] = t_min / n_queries
            row[f"{name}_us_per_query_p50"] = t_p50 / n_queries
            row[f"{name}_loop_us_p99"] = t_p99
        rows.append(row)
    return {
        "leaf_size": _k.LEAF_SIZE,
        "n_queries": int(n_queries),
        "box_half_m": float(box_half_m),
        "sizes": rows,
    }
