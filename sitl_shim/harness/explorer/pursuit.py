"""Spline pursuit (paper §IV.D): "the velocity controller is given a desired waypoint 2m in
front of the closest point to the drone along the spline ... estimated by discretizing the
spline and searching for the minimum distance over this countable set of spline points. The
closest point is also constrained to never cause the drone to reverse along the spline."

The closest sample is searched from the current progress index forward only (a window of
``search_ahead_m``), so the index never decreases; the command points at the sample
``lookahead_m`` of arc length beyond it, at a speed capped by ``max_speed_mps`` (5 m/s, the
paper's), by stopping distance to the spline's end and by the spline's curvature ahead.
"""

from __future__ import annotations

import math

import numpy as np


class SplinePursuit:
    """Follow one sampled spline (M, 2) in the plan; ``command(xy)`` -> horizontal velocity."""

    def __init__(
        self,
        samples_m: np.ndarray,
        *,
        lookahead_m: float = 2.0,
        max_speed_mps: float = 5.0,
        decel_mps2: float = 2.0,
        lateral_accel_mps2: float = 4.0,
        search_ahead_m: float = 6.0,
    ):
        s = np.asarray(samples_m, dtype=np.float64)
        if s.ndim != 2 or s.shape[1] != 2 or len(s) < 1 or not np.all(np.isfinite(s)):
            raise ValueError(f"samples_m must be a finite (M, 2) array, got {s.shape}")
        if not (0.0 < max_speed_mps <= 50.0 and lookahead_m > 0.0):
            raise ValueError("need 0 < max_speed_mps <= 50 and lookahead_m > 0")
        self.samples_m = s
        seg = np.linalg.norm(np.diff(s, axis=0), axis=1)
        self.arc_m = np.concatenate([[0.0], np.cumsum(seg)])
        self.lookahead_m = float(lookahead_m)
        self.max_speed_mps = float(max_speed_mps)
        self.decel_mps2 = float(decel_mps2)
        self.lateral_accel_mps2 = float(lateral_accel_mps2)
        self.search_ahead_m = float(search_ahead_m)
        self.index = 0
        self._speed_cap = self._curvature_caps()

    @property
    def length_m(self) -> float:
        return float(self.arc_m[-1])

    @property
    def remaining_m(self) -> float:
        return float(self.arc_m[-1] - self.arc_m[self.index])

    def _curvature_caps(self) -> np.ndarray:
        """Per sample: the speed the lateral acceleration allows at the tightest turn within
        the next lookahead (turning angle over arc length between samples ~0.5 m apart)."""
        s, arc = self.samples_m, self.arc_m
        n = len(s)
        cap = np.full(n, self.max_speed_mps)
        if n < 3:
            return cap
        k_back = np.searchsorted(arc, arc - 0.5).clip(0, n - 1)
        k_fwd = np.searchsorted(arc, arc + 0.5).clip(0, n - 1)
        a = s - s[k_back]
        b = s[k_fwd] - s
        na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        ok = (na > 1e-6) & (nb > 1e-6)
        cosang = np.ones(n)
        cosang[ok] = np.sum(a[ok] * b[ok], axis=1) / (na[ok] * nb[ok])
        angle = np.arccos(np.clip(cosang, -1.0, 1.0))
        span = np.maximum(na + nb, 1e-6)
        kappa = angle / span
        local = np.where(
            kappa > 1e-6, np.sqrt(self.lateral_accel_mps2 / np.maximum(kappa, 1e-9)), np.inf
        )
        local = np.minimum(local, self.max_speed_mps)
        # the tightest turn within the lookahead ahead of each sample
        j = np.searchsorted(arc, arc + self.lookahead_m).clip(0, n - 1)
        for i in range(n):
            cap[i] = local[i : j[i] + 1].min()
        return cap

    def advance(self, xy_m) -> int:
        """Move the progress index to the closest sample within the search window ahead (never
        back); return it."""
        p = np.asarray(xy_m, dtype=np.float64)[:2]
        if not np.all(np.isfinite(p)):
            return self.index
        end = int(np.searchsorted(self.arc_m, self.arc_m[self.index] + self.search_ahead_m))
        end = min(len(self.samples_m), max(end, self.index + 1))
        window = self.samples_m[self.index : end]
        k = int(np.argmin(np.sum((window - p) ** 2, axis=1)))
        self.index = max(self.index, self.index + k)
        return self.index

    def carrot(self) -> np.ndarray:
        """The sample ``lookahead_m`` of arc length beyond the progress index (or the end)."""
        target_arc = self.arc_m[self.index] + self.lookahead_m
        k = min(int(np.searchsorted(self.arc_m, target_arc)), len(self.samples_m) - 1)
        return self.samples_m[k]

    def command(self, xy_m) -> np.ndarray:
        """Horizontal velocity (2,) towards the carrot, |v| <= max_speed_mps."""
        self.advance(xy_m)
        p = np.asarray(xy_m, dtype=np.float64)[:2]
        if not np.all(np.isfinite(p)):
            return np.zeros(2)
        d = self.carrot() - p
        dist = float(np.linalg.norm(d))
        if dist < 1e-6:
            return np.zeros(2)
        to_end = self.remaining_m + float(np.linalg.norm(self.samples_m[self.index] - p))
        speed = min(
            self.max_speed_mps,
            float(self._speed_cap[self.index]),
            math.sqrt(2.0 * self.decel_mps2 * max(to_end, 0.0)),
        )
        return d * (speed / dist)
