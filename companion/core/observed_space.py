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
    r = float(body_radius_m)
    o = views.origins_m
    d = np.hypot(o[:, 0] - p[0], o[:, 1] - p[1])
    reach = np.sqrt(np.maximum(views.range_m**2 - d * d, 0.0))
    lo = o[:, 2] - np.minimum(d * views.tan_down, reach)
    hi = o[:, 2] + np.minimum(d * views.tan_up, reach)
    ball = np.sqrt(np.maximum(r * r - d * d, 0.0))
    in_ball = d < r
    lo = np.concatenate([lo, o[in_ball, 2] - ball[in_ball], [p[2] - r]])
    hi = np.concatenate([hi, o[in_ball, 2] + ball[in_ball], [p[2] + r]])
    keep = hi > lo
    lo, hi = lo[keep], hi[keep]
    # Grow up from the position: each interval that starts at or below the top reached so
    # far extends it (sorted by start, one pass); then the same downwards.
    order = np.argsort(lo)
    top = p[2]
    for k in order:
        if lo[k] > top:
            break
        top = max(top, hi[k])
    order = np.argsort(-hi)
    bottom = p[2]
    for k in order:
        if hi[k] < bottom:
            break
        bottom = min(bottom, lo[k])
    return min(max_m, top - p[2]), min(max_m, p[2] - bottom)
