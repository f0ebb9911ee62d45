"""Rolling ego-centric memory of recent lidar scans (DESIGN §3.8).

Why: one scan misses what lies outside the sensor's field of view. A VLP-16 sees +-15 degrees
of elevation, so the floor and ceiling right next to the vehicle are invisible in the current
scan even though earlier scans, taken from farther away, saw them. The safety filter must not
treat that blind cone as free space, so the cloud it indexes is the union of recent scans.

What it keeps: one representative per voxel of ``voxel_m`` (the centroid of the newest scan's
points in that voxel), with the stamp of that newest observation. Points are already in the
core world frame (the ingest transforms each scan with the pose at its capture stamp).

Guarantee: ``snapshot(now_s, ...)`` with ``now_s`` at or after the newest scan returns, for
every voxel observed by an accepted scan with ``now_s - stamp_s <= max_age_s`` and within the
radius, a representative point -- unless a
size bound forced eviction (``max_points`` per snapshot, twice that in storage), which drops
the oldest voxels first and, among equally old ones, the farthest from the centre. So every
surface point seen in the last ``max_age_s`` seconds near the vehicle is represented, within
one voxel diagonal (``voxel_m * sqrt(3)``).

Limits:
- Positions are quantised: a representative can be up to ``voxel_m * sqrt(3)`` from the raw
  point it stands for (``point_error_m``; a snapshot given it grows every sample of the safety
  filter's barrier by it; the daemon does not pass it on yet: covered, it closes 1.5 m
  corridors).
- Nothing is ever cleared by free-space evidence: a moving obstacle (or a person walking past)
  leaves ghost points along its path until they age out. That is conservative -- the filter
  sees more obstacles, never fewer -- but it can block a passage for up to ``max_age_s``.
- Ageing is by time only, not by "could have been re-observed": a vehicle that hovers for
  longer than ``max_age_s`` forgets the floor below it, which its lidar cannot see. Pair the
  memory with "unknown is unsafe" (DESIGN §3.8) or a longer age for slow flight.
- Memory is only as good as the poses used to transform each scan: drift between scans smears
  surfaces (kept short by ``max_age_s``), and a voxel last seen long ago is placed with the
  pose error of then. :meth:`snapshot_with_ages` gives each point's age so that the safety
  filter can grow its tube by the error's change since (``estimate_cover_point_age``).
- A scan whose stamp is more than ``max_age_s`` older than the newest accepted scan is rejected
  as a whole (and counted): it cannot contribute anything that would survive ageing.

Pure: time is always passed in; no clocks, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core import _index_kernels as _k
from companion.core.observed_space import ObservedViews, upright_band_tans
from companion.core.spatial_index import PointIndex, _as_cloud, _as_vec3

__all__ = ["CloudMemory", "SensorView"]

_VIEW_SPACING_M = 0.1
"""Views whose origins are closer than this are one (m): a hovering vehicle's scans."""
_MAX_VIEWS = 1024
"""Views kept at most (the oldest go first): 30 s of 10 Hz scans at >= 1 m/s, ~45 us to
scan through in ``observed_column_m``."""


def _finite_time(value: object, name: str) -> float:
    v = float(value)  # type: ignore[arg-type]
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def voxel_point_error_m(voxel_m: float) -> float:
    """How far a voxel's representative (a centroid of points inside it) may lie from a raw
    point it stands for: the voxel diagonal, m (the safety filter covers it,
    ``CloudSnapshot.point_error_m``)."""
    return float(voxel_m) * math.sqrt(3.0)


@dataclass(frozen=True)
class SensorView:
    """What one scan could have seen: the sensor's pose and field of view, in the world frame.

    Used by :meth:`CloudMemory.insert` to tell *unobserved* from *observed and gone*: a
    remembered voxel that lies outside this view could not have been re-observed by the scan,
    so the scan is no evidence against it (DESIGN §3.8: unknown space is not free space).

    Args:
        origin_m: sensor position (3,), world frame.
        rotation_world_from_sensor: (3, 3) matrix whose columns are the sensor's x (forward),
            y (left), z (up) axes in the world frame (ROS FLU sensor convention).
        elevation_min_rad, elevation_max_rad: vertical field of view (VLP-16: +-15 deg).
        azimuth_half_width_rad: half the horizontal field of view (pi = all around).
        max_range_m: maximum range; farther voxels are outside the view.
    """

    origin_m: tuple[float, float, float] | np.ndarray
    rotation_world_from_sensor: np.ndarray
    elevation_min_rad: float = -math.radians(15.0)
    elevation_max_rad: float = math.radians(15.0)
    azimuth_half_width_rad: float = math.pi
    max_range_m: float = 100.0

    def __post_init__(self) -> None:
        origin = _as_vec3(self.origin_m, "origin_m")
        rot = np.array(self.rotation_world_from_sensor, dtype=np.float64)
        if rot.shape != (3, 3) or not np.all(np.isfinite(rot)):
            raise ValueError("rotation_world_from_sensor must be a finite (3, 3) matrix")
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-6):
            raise ValueError("rotation_world_from_sensor must be a rotation matrix")
        lo, hi = float(self.elevation_min_rad), float(self.elevation_max_rad)
        if not (-math.pi / 2 <= lo < hi <= math.pi / 2):
            raise ValueError(
                f"elevation range must satisfy -pi/2 <= min < max <= pi/2, got ({lo}, {hi})"
            )
        half = float(self.azimuth_half_width_rad)
        if not (0.0 < half <= math.pi):
            raise ValueError(f"azimuth_half_width_rad must be in (0, pi], got {half!r}")
        if not (float(self.max_range_m) > 0.0):
            raise ValueError(f"max_range_m must be > 0, got {self.max_range_m!r}")
        object.__setattr__(self, "origin_m", origin)
        object.__setattr__(self, "rotation_world_from_sensor", rot)

    def sees(self, points_world: np.ndarray) -> np.ndarray:
        """Boolean mask: which points lie inside the field of view and range."""
        local = (points_world - self.origin_m) @ self.rotation_world_from_sensor
        horizontal = np.hypot(local[:, 0], local[:, 1])
        elevation = np.arctan2(local[:, 2], horizontal)
        inside = (elevation >= self.elevation_min_rad) & (elevation <= self.elevation_max_rad)
        inside &= np.einsum("ij,ij->i", local, local) <= self.max_range_m**2
        if self.azimuth_half_width_rad < math.pi:
            azimuth = np.arctan2(local[:, 1], local[:, 0])
            inside &= np.abs(azimuth) <= self.azimuth_half_width_rad
        return inside


class CloudMemory:
    """Voxel-deduplicated, aged-out, bounded memory of recent scans in the world frame.

    Args:
        voxel_m: voxel edge length, m (0.01 .. 1.0; default 0.1, ~lidar range noise x 3).
        max_age_s: voxels not re-observed for longer than this are dropped, s (default 2.0,
            20 scans at 10 Hz). A +-15 degree lidar h metres above the floor first sees it
            h / tan(15 deg) = 3.7 h metres ahead, so the floor under the vehicle stays
            remembered at speeds >= 3.7 h / max_age_s (1.9 m/s at h = 1 m); longer ages
            carry more pose drift and ghosts.
        max_points: bound on a snapshot's size (default 200 000). The memory itself stores up
            to ``2 * max_points`` voxels, so that the snapshot's "farthest first" choice is
            made around the vehicle position the caller passes, not the scan's.
        radius_m: default snapshot radius around the vehicle, m (default 20.0).
        blind_max_age_s: how long a voxel is kept while every scan since it was last seen had
            it outside its :class:`SensorView`, s (default max(30.0, max_age_s)). A VLP-16
            hovering 1.5 m over a floor never sees the floor within 5.6 m of it: without this
            the memory would forget that floor after ``max_age_s`` and the filter would let a
            descent through it. The bound caps pose drift and ghosts in the blind zone.

    Ageing rule (both in ``insert`` and ``snapshot``): a voxel is kept while
    ``reference_s - stamp_s <= max_age_s``; the reference is the newest accepted scan stamp in
    ``insert`` and ``now_s`` in ``snapshot``. The stamp used is the voxel's *ageing stamp*:
    the time it was last seen, moved forward by every later scan (given with a
    :class:`SensorView`) that could not have seen it, up to ``blind_max_age_s - max_age_s``
    after it was last seen. Scans inserted without a view are evidence against every voxel
    (the conservative-for-memory, unsafe-for-blind-zones behaviour of plain time ageing).

    Views: every scan given with a :class:`SensorView` is also remembered as a field of view
    (``observed_views``, for ``companion.core.observed_space``: which space some scan could
    see), for ``blind_max_age_s``; a view whose origin is within ``_VIEW_SPACING_M`` of the
    last one kept is merged into it (a hovering vehicle's scans), at most ``_MAX_VIEWS``.

    Counters: ``inserted`` (voxels created or refreshed), ``rejected`` (points rejected:
    non-finite, beyond +-2**20 voxels from the origin -- 104 km at 0.1 m -- or in a rejected
    scan),
    ``rejected_scans`` (scans too old), ``evicted`` (voxels dropped for age or the bound).
    """

    def __init__(
        self,
        voxel_m: float = 0.1,
        max_age_s: float = 2.0,
        max_points: int = 200_000,
        radius_m: float = 20.0,
        blind_max_age_s: float | None = None,
    ) -> None:
        voxel_m = float(voxel_m)
        if not (0.01 <= voxel_m <= 1.0):
            raise ValueError(f"voxel_m must be in [0.01, 1.0] m, got {voxel_m!r}")
        max_age_s = float(max_age_s)
        if not (math.isfinite(max_age_s) and max_age_s >= 0.0):
            raise ValueError(f"max_age_s must be finite and >= 0, got {max_age_s!r}")
        if int(max_points) != max_points or int(max_points) < 1:
            raise ValueError(f"max_points must be a positive integer, got {max_points!r}")
        radius_m = float(radius_m)
        if not (radius_m > 0.0):
            raise ValueError(f"radius_m must be > 0, got {radius_m!r}")
        if blind_max_age_s is None:
            blind_max_age_s = max(30.0, max_age_s)
        blind_max_age_s = float(blind_max_age_s)
        if not (math.isfinite(blind_max_age_s) and blind_max_age_s >= max_age_s):
            raise ValueError(
                f"blind_max_age_s must be finite and >= max_age_s = {max_age_s!r}, "
                f"got {blind_max_age_s!r}"
            )
        self.voxel_m = voxel_m
        self.max_age_s = max_age_s
        self.blind_max_age_s = blind_max_age_s
        self.max_points = int(max_points)
        self.max_stored = 2 * self.max_points
        self.radius_m = radius_m
        self.inserted = 0
        self.rejected = 0
        self.rejected_scans = 0
        self.evicted = 0
        self.clear()

    # ---------------------------------------------------------------------------------------

    def clear(self) -> None:
        """Forget every voxel, view and the newest stamp (counters are kept)."""
        self._keys = np.empty(0, dtype=np.int64)  # sorted ascending
        self._points = np.empty((0, 3), dtype=np.float64)
        self._stamps = np.empty(0, dtype=np.float64)  # ageing stamps (see class doc)
        self._seen = np.empty(0, dtype=np.float64)  # when each voxel was last observed
        self._newest_s = -math.inf
        # Remembered views: origin x, y, z, tan_up, tan_down, range, stamp (one row each).
        self._views = np.empty((0, 7), dtype=np.float64)

    @property
    def point_error_m(self) -> float:
        """How far a representative may lie from a raw point it stands for (m, see
        :func:`voxel_point_error_m`)."""
        return voxel_point_error_m(self.voxel_m)

    @property
    def size(self) -> int:
        """Number of stored voxels."""
        return int(self._keys.shape[0])

    def __len__(self) -> int:
        return self.size

    @property
    def newest_stamp_s(self) -> float:
        """Stamp of the newest accepted scan; -inf before the first one."""
        return self._newest_s

    # ---------------------------------------------------------------------------------------

    def insert(
        self,
        points_world: object,
        stamp_s: float,
        origin_m: object | None = None,
        *,
        view: SensorView | None = None,
    ) -> int:
        """Add one scan (N, 3) in the world frame taken at ``stamp_s``.

        ``view`` (optional) is what the scan could have seen; remembered voxels outside it
        keep their age (see the class doc). Pass it for every real scan.

        Returns the number of voxels created or refreshed. A voxel already holding a newer
        observation keeps it (an out-of-order scan only fills voxels it alone saw).
        ``origin_m`` (sensor position, optional) is the reference for evicting the farthest
        voxels when the bound is hit; without it the scan's centroid is used. A scan with no
        usable point changes nothing (not even the newest stamp), so it cannot age out the
        memory.
        """
        cloud = _as_cloud(points_world, "points_world")
        stamp = _finite_time(stamp_s, "stamp_s")
        origin = None if origin_m is None else _as_vec3(origin_m, "origin_m")
        n_in = int(cloud.shape[0])
        if self._newest_s - stamp > self.max_age_s:
            self.rejected += n_in
            self.rejected_scans += 1
            return 0
        finite, n_finite = _k.finite_rows(cloud)
        if n_finite < n_in:
            cloud = np.ascontiguousarray(cloud[finite])
        keys = _k.voxel_keys(cloud, self.voxel_m, 0.0, 0.0, 0.0)
        new_keys, new_points = _k.voxel_centroids(cloud, keys, self.voxel_m)
        n_valid = int(np.count_nonzero(keys >= 0))
        self.rejected += n_in - n_valid
        if n_valid == 0:
            # Nothing usable: do not let a garbage scan advance time and age out the memory.
            return 0
        self._newest_s = max(self._newest_s, stamp)
        old_keys, old_seen = self._keys, self._seen
        self._keys, self._points, self._stamps, changed, aged = _k.memory_merge(
            self._keys,
            self._points,
            self._stamps,
            new_keys,
            new_points,
            stamp,
            self._newest_s,
            self.max_age_s,
        )
        self._seen = _carry_seen(old_keys, old_seen, new_keys, self._keys, self._stamps, stamp)
        if view is not None:
            self._age_only_what_was_visible(view, stamp)
            self._remember_view(view, stamp)
        self.inserted += changed
        self.evicted += aged
        if self._keys.shape[0] > self.max_stored:
            if origin is None:
                origin = new_points.mean(axis=0)
            order = _priority_order(self._points, self._stamps, origin)
            keep = np.zeros(self._keys.shape[0], dtype=bool)
            keep[order[: self.max_stored]] = True
            self._select(keep)
        return int(changed)

    def _age_only_what_was_visible(self, view: SensorView, stamp: float) -> None:
        """Move the ageing stamp of voxels this scan could not see forward to ``stamp``,
        capped at ``blind_max_age_s - max_age_s`` after each was last seen."""
        blind = self._stamps < stamp
        if not np.any(blind):
            return
        idx = np.flatnonzero(blind)
        idx = idx[~view.sees(self._points[idx])]
        cap = self._seen[idx] + (self.blind_max_age_s - self.max_age_s)
        self._stamps[idx] = np.maximum(self._stamps[idx], np.minimum(stamp, cap))

    def _remember_view(self, view: SensorView, stamp: float) -> None:
        up, down = upright_band_tans(
            view.rotation_world_from_sensor, view.elevation_min_rad, view.elevation_max_rad
        )
        row = np.array([*view.origin_m, up, down, float(view.max_range_m), stamp])
        views = self._views
        if len(views) and np.linalg.norm(views[-1, 0:3] - row[0:3]) <= _VIEW_SPACING_M:
            last = views[-1]
            last[3:6] = np.minimum(last[3:6], row[3:6])  # the narrower of the two
            last[6] = max(last[6], stamp)
            return
        views = np.vstack([views, row[None, :]])
        if len(views) > _MAX_VIEWS:
            views = views[-_MAX_VIEWS:]
        self._views = views

    def observed_views(self, now_s: float) -> ObservedViews | None:
        """The views of the scans of the last ``blind_max_age_s`` at ``now_s`` (None: none)."""
        now = _finite_time(now_s, "now_s")
        views = self._views[now - self._views[:, 6] <= self.blind_max_age_s]
        if len(views) == 0:
            return None
        return ObservedViews(views[:, 0:3], views[:, 3], views[:, 4], views[:, 5])

    def _select(self, keep: np.ndarray) -> None:
        self.evicted += int(keep.shape[0] - np.count_nonzero(keep))
        self._keys = self._keys[keep]
        self._points = self._points[keep]
        self._stamps = self._stamps[keep]
        self._seen = self._seen[keep]

    # ---------------------------------------------------------------------------------------

    def snapshot(
        self, now_s: float, center_m: object, radius_m: float | None = None
    ) -> tuple[np.ndarray, float, float]:
        """The remembered points near ``center_m`` that are still young at ``now_s``.

        Returns ``(points (K, 3), newest_stamp_s, oldest_stamp_s)`` over the returned points;
        an empty snapshot gives ``-inf`` for both stamps, so "now - newest" is infinitely
        stale and a staleness check fails closed. At most ``max_points`` points: the oldest
        and then the farthest are dropped first. Does not modify the memory.
        """
        points, _, newest, oldest = self.snapshot_with_ages(now_s, center_m, radius_m)
        return points, newest, oldest

    def snapshot_with_ages(
        self, now_s: float, center_m: object, radius_m: float | None = None
    ) -> tuple[np.ndarray, np.ndarray, float, float]:
        """:meth:`snapshot` and each point's age at the newest stamp: ``(points, ages_s (K,),
        newest_stamp_s, oldest_stamp_s)``, ``ages_s = newest - when the voxel was last
        observed`` (>= 0; the points later scans could not see are the old ones). The safety
        filter grows its tube by them (``PointIndex.build(..., ages_s=)``): a point is placed
        with the pose of the scan that saw it, and the estimate's error has changed since."""
        now = _finite_time(now_s, "now_s")
        center = _as_vec3(center_m, "center_m")
        r = self.radius_m if radius_m is None else float(radius_m)
        if not (r >= 0.0):
            raise ValueError(f"radius_m must be >= 0, got {radius_m!r}")
        points, stamps, seen = _k.memory_select(
            self._points, self._stamps, self._seen, now, self.max_age_s, center, r
        )
        if points.shape[0] > self.max_points:
            order = _priority_order(points, stamps, center)[: self.max_points]
            order.sort()
            points = points[order]
            stamps = stamps[order]
            seen = seen[order]
        if points.shape[0] == 0:
            return np.empty((0, 3), dtype=np.float64), np.empty(0), -math.inf, -math.inf
        newest = float(stamps.max())
        ages = np.maximum(newest - seen, 0.0)
        return np.ascontiguousarray(points), ages, newest, float(stamps.min())

    def build_index(self, now_s: float, center_m: object, crop_radius_m: float) -> PointIndex:
        """Index of ``snapshot(now_s, center_m, crop_radius_m)`` (already voxelised).

        For the snapshot's stamps (staleness), call :meth:`snapshot` and
        :meth:`PointIndex.build` yourself.
        """
        points, _, _ = self.snapshot(now_s, center_m, crop_radius_m)
        return PointIndex.build(points)


def _carry_seen(
    old_keys: np.ndarray,
    old_seen: np.ndarray,
    new_keys: np.ndarray,
    merged_keys: np.ndarray,
    merged_stamps: np.ndarray,
    stamp: float,
) -> np.ndarray:
    """Last-observed stamps for the merged memory (keys are sorted and unique everywhere).

    A voxel this scan observed, and that the merge refreshed (its stamp is now ``stamp``), was
    seen at ``stamp``; every other voxel keeps the stamp it was last seen at.
    """
    seen = np.full(merged_keys.shape[0], stamp)
    if old_keys.shape[0]:
        pos = np.minimum(np.searchsorted(old_keys, merged_keys), old_keys.shape[0] - 1)
        was_old = old_keys[pos] == merged_keys
        seen[was_old] = old_seen[pos[was_old]]
    if new_keys.shape[0]:
        pos = np.minimum(np.searchsorted(new_keys, merged_keys), new_keys.shape[0] - 1)
        observed = (new_keys[pos] == merged_keys) & (merged_stamps == stamp)
        seen[observed] = stamp
    return seen


def _priority_order(points: np.ndarray, stamps: np.ndarray, origin: np.ndarray | None):
    """Indices from most to least worth keeping: newest first, then nearest to ``origin``."""
    if origin is None:
        dist2 = np.zeros(stamps.shape[0])
    else:
        dist2 = ((points - origin) ** 2).sum(axis=1)
    return np.lexsort((dist2, -stamps))
