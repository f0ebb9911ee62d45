"""The local planner's smoothing spline (paper §IV.D: "the local planner creates a spline to
form a smoother version of the global plan").

The A* cells are thinned to control points about ``spacing_m`` apart and joined by a clamped
uniform cubic B-spline (it stays inside the convex hull of each four control points, so it
cuts a corner by a fraction of the spacing and never overshoots), sampled about every
``step_m`` of arc length for the pursuit's closest-point search.
"""

from __future__ import annotations

import numpy as np

_B = (
    np.array(
        [[-1.0, 3.0, -3.0, 1.0], [3.0, -6.0, 3.0, 0.0], [-3.0, 0.0, 3.0, 0.0], [1.0, 4.0, 1.0, 0.0]]
    )
    / 6.0
)


def thin_polyline(points_m: np.ndarray, spacing_m: float) -> np.ndarray:
    """Every point about ``spacing_m`` of arc length apart, first and last kept."""
    p = np.asarray(points_m, dtype=np.float64)
    if len(p) <= 2:
        return p.copy()
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    marks = np.arange(0.0, s[-1], spacing_m)
    idx = np.unique(np.searchsorted(s, marks))
    idx = idx[idx < len(p) - 1]
    return np.vstack([p[idx], p[-1:]])


def bspline(control_m: np.ndarray, step_m: float = 0.1) -> np.ndarray:
    """Clamped uniform cubic B-spline through the ends of ``control_m`` (N, D), sampled at
    about ``step_m`` (the samples (M, D) start and end at the first and last control point)."""
    c = np.asarray(control_m, dtype=np.float64)
    if c.ndim != 2 or len(c) == 0:
        raise ValueError(f"control points must be (N, D), N >= 1; got {c.shape}")
    if len(c) == 1:
        return c.copy()
    padded = np.vstack([c[:1], c[:1], c, c[-1:], c[-1:]])
    out = []
    for k in range(len(padded) - 3):
        seg = padded[k : k + 4]
        length = float(np.linalg.norm(seg[2] - seg[1]))
        n = max(1, int(np.ceil(length / step_m)))
        u = np.linspace(0.0, 1.0, n, endpoint=False)
        basis = np.stack([u**3, u**2, u, np.ones_like(u)], axis=1) @ _B
        out.append(basis @ seg)
    out.append(c[-1:])
    pts = np.vstack(out)
    keep = np.ones(len(pts), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9
    return pts[keep]


def smooth_path(points_m: np.ndarray, spacing_m: float = 0.6, step_m: float = 0.1) -> np.ndarray:
    """The global plan's points -> the sampled smoothing spline (M, D)."""
    return bspline(thin_polyline(points_m, spacing_m), step_m)
