"""Observed space along the vertical: how far up and down from a position some scan could see.

Why (DESIGN §3.8, "unknown space is not free space"): a VLP-16 sees +-15 deg about its
horizontal plane, so the space straight above and below the vehicle is outside every scan
taken from where it is. A cave's ceiling right overhead is not in the cloud until the body is
almost touching it, and a motion straight up looks free only because nothing was ever seen
there. The filter's escape (the motion it sends when no plan certifies) moves vertically only
within the column this module reports as observed.

A point q is observed when it lies inside a remembered scan's field of view and range, or
within ``body_radius_m`` of a scan's origin or of the vehicle now (space the body has filled
is free). Occlusion is ignored: q behind a surface the scan hit counts as observed. That
surface is in the cloud, so the barrier keeps the vehicle from passing it; what this adds is
only the space no scan's field of view ever covered.

A tilted sensor's field of view is replaced by the upright band it contains: a direction at
elevation e in the world is within [e - tilt, e + tilt] in the sensor's frame, so world
elevations in ``[-(down - tilt), up - tilt]`` are inside ``[-down, up]`` (nothing, past the
tilt). The pose of an old scan carries the estimate's drift since; like the points' ages this
is not added here (the column bounds only the escape's vertical speed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit


@dataclass(frozen=True, eq=False)
class ObservedViews:
    """Remembered scans' fields of view as upright bands (core frame, z up).

    origins_m (V, 3); tan_up, tan_down (V,): tangents of the band's upper and lower
    half-angles (>= 0); range_m (V,): maximum range.
    """

    origins_m: np.ndarray
    tan_up: np.ndarray
    tan_down: np.ndarray
    range_m: np.ndarray

    def __post_init__(self) -> None:
        o = np.asarray(self.origins_m, dtype=np.float64).reshape(-1, 3)
        n = o.shape[0]
        arrays = {}
        for name in ("tan_up", "tan_down", "range_m"):
            a = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if a.shape[0] != n:
                raise ValueError(f"{name} has {a.shape[0]} entries for {n} origins")
            if not np.all(np.isfinite(a) & (a >= 0.0)):
                raise ValueError(f"{name} must be finite and >= 0")
            arrays[name] = a
        if not np.all(np.isfinite(o)):
            raise ValueError("origins_m must be finite")
        object.__setattr__(self, "origins_m", o)
        for name, a in arrays.items():
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return int(self.origins_m.shape[0])

    def as_rows(self) -> np.ndarray:
        """(V, 6): origin x, y, z, tan_up, tan_down, range (for a log or a pipe)."""
        return np.column_stack([self.origins_m, self.tan_up, self.tan_down, self.range_m])

    @classmethod
    def from_rows(cls, rows) -> ObservedViews:
        """The inverse of :meth:`as_rows` (ValueError if not (V, 6))."""
        a = np.asarray(rows, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 6:
            raise ValueError(f"views must have shape (V, 6), got {a.shape}")
        return cls(a[:, 0:3], a[:, 3], a[:, 4], a[:, 5])


def upright_band_tans(
    rotation_world_from_sensor: np.ndarray, elevation_min_rad: float, elevation_max_rad: float
) -> tuple[float, float]:
    """(tan_up, tan_down) of the upright band inside a sensor's tilted elevation band."""
    up_axis = np.asarray(rotation_world_from_sensor, dtype=np.float64)[:, 2]
    tilt = math.acos(max(-1.0, min(1.0, float(up_axis[2]))))
    up = max(0.0, float(elevation_max_rad) - tilt)
    down = max(0.0, -float(elevation_min_rad) - tilt)
    return math.tan(min(up, math.radians(89.0))), math.tan(min(down, math.radians(89.0)))


def observed_column_m(
    position_m, views: ObservedViews | None, body_radius_m: float, max_m: float
) -> tuple[float, float]:
    """(up, down): how far straight up and straight down from ``position_m`` (core, z up) the
    space is observed without a gap, each at most ``max_m``; (max_m, max_m) without views.

    The union of one interval per view along the vertical line through the position: its
    band ``z_o - d tan_down .. z_o + d tan_up`` (d: the origin's horizontal distance from the
    line) within range, and the ball of ``body_radius_m`` round its origin; plus the ball
    round the position itself. The interval holding the position, merged, gives the answer.
    """
    if views is None:
        return max_m, max_m
    p = np.asarray(position_m, dtype=np.float64).reshape(3)
    up, down = _column_extent(
        views.origins_m, views.tan_up, views.tan_down, views.range_m,
        float(p[0]), float(p[1]), float(p[2]), float(body_radius_m),
    )  # fmt: skip
    return min(max_m, up), min(max_m, down)


@njit(cache=True)
def _column_extent(origins, tan_up, tan_down, range_m, px, py, pz, r):
    """(up, down) of the observed interval holding pz on the vertical line through (px, py):
    each view's interval (band within range, and its origin's ball), plus the ball round the
    position, merged outwards from pz (intervals sorted by their near end, one pass each way).
    In numba because the filter asks every step: p50 14 us for 300 views, 44 us for 1024, where
    the same loops in Python over numpy arrays took 0.43 ms for 300 (one core, measured with
    the test suite running on the other)."""
    n = origins.shape[0]
    lo = np.empty(2 * n + 1)
    hi = np.empty(2 * n + 1)
    m = 0
    for k in range(n):
        ox = origins[k, 0]
        oy = origins[k, 1]
        oz = origins[k, 2]
        d = math.sqrt((ox - px) ** 2 + (oy - py) ** 2)
        reach = math.sqrt(max(range_m[k] ** 2 - d * d, 0.0))
        a = oz - min(d * tan_down[k], reach)
        b = oz + min(d * tan_up[k], reach)
        if b > a:
            lo[m] = a
            hi[m] = b
            m += 1
        if d < r:
            h = math.sqrt(r * r - d * d)
            lo[m] = oz - h
            hi[m] = oz + h
            m += 1
    lo[m] = pz - r
    hi[m] = pz + r
    m += 1
    lo = lo[:m]
    hi = hi[:m]
    top = pz
    for k in np.argsort(lo):
        if lo[k] > top:
            break
        top = max(top, hi[k])
    bottom = pz
    for k in np.argsort(-hi):
        if hi[k] < bottom:
            break
        bottom = min(bottom, lo[k])
    return top - pz, pz - bottom
