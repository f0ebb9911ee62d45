"""Performance filter (paper §II.D, DESIGN §3.6): shape the desired velocity near obstacles.

Within a band of width ``band_m`` outside the soft margin, the component of the command
towards each nearby obstacle direction is progressively removed (all of it at the soft
margin); inside the soft margin the command is changed to move back out. Several directions
are constrained at once (a corner is two walls), and the result is the closest velocity to
the command that satisfies all of them, so:

- it never ping-pongs between two walls (one projection, not alternating corrections);
- a command that points away from every close obstacle passes unchanged (never trapped);
- outside the soft margin the output is never faster than the input, and its component
  towards any close obstacle direction is never larger than the input's;
- inside the soft margin the output moves away from the nearest obstacle (unless facing
  obstacles inside the soft margin make that contradictory, then pushes are scaled down).

Optionally speed-aware (a model given and ``band_stop_factor`` > 0): the allowed approach
towards a near-horizontal direction is also capped by the braking curve, the speed whose
stopping distance (× band_stop_factor) is the clearance left to the soft margin, so the band
effectively widens to the stopping distance at the approach speed. A slow-braking model (px4:
~8 m from 2-3.5 m/s) then has its approach removed before its backup barrier would step in,
which would remove the speed along the obstacle too (eq. 22). Off by default: a direction is
a half-space, so the cap also slows the vehicle for surfaces it would pass (a corridor's
mouth seen from 3 m stalls the px4 preset), which only the barrier can tell apart.

Clearance is measured from the body surface: centre distance − vehicle radius. The details
(direction clustering, constraint shapes, exact projection) are in ``_filter_kernels``.
This is a heuristic shaping stage; the safety guarantee comes from the safety filter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core import _filter_kernels as fk
from companion.core.filter_config import FilterConfig


@dataclass(frozen=True, eq=False)
class PerfResult:
    """Output of :meth:`PerformanceFilter.apply`.

    v_perf: (3,) the filtered velocity, m/s. directions: (k, 3) unit vectors from the body
    centre to the nearest point of each obstacle direction, nearest first. clearances_m: (k,)
    their clearances (centre distance − radius). limited: v_perf differs from the command.
    """

    v_perf: np.ndarray
    directions: np.ndarray
    clearances_m: np.ndarray
    limited: bool


# Speed step (m/s) of the band table and the largest band it holds (m; FilterConfig's band_m
# range): a model that does not settle within the horizon gets this.
BAND_TABLE_DV_MPS = 0.25
BAND_MAX_M = 10.0
_BAND_HORIZON_S = 30.0


def band_table(config: FilterConfig, model_params: object | None) -> np.ndarray:
    """Scaled stopping distance (m) by approach speed i · BAND_TABLE_DV_MPS up to
    ``config.max_speed_mps``: ``band_stop_factor`` × the model's stopping distance (the
    running maximum over lower speeds, so it never shrinks as the approach grows), at most
    BAND_MAX_M. Empty (the fixed band_m only) without a model or with band_stop_factor = 0."""
    if model_params is None or config.band_stop_factor <= 0.0:
        return np.zeros(0)
    from companion.core.model import PredictionModel

    model = PredictionModel(model_params)
    n = int(math.ceil(config.max_speed_mps / BAND_TABLE_DV_MPS - 1e-9)) + 1
    table = np.zeros(n)
    widest = 0.0
    for i in range(1, n):
        d = model.stopping_distance_m(i * BAND_TABLE_DV_MPS, 0.02, _BAND_HORIZON_S)
        widest = max(widest, min(config.band_stop_factor * d, BAND_MAX_M))
        table[i] = widest
    table.setflags(write=False)
    return table


def _vec3(value: object, name: str) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {np.shape(value)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    return np.ascontiguousarray(a)


class PerformanceFilter:
    """The performance filter for one airframe radius and one configuration. Pure."""

    def __init__(
        self, config: FilterConfig, vehicle_radius_m: float, model_params: object | None = None
    ) -> None:
        """``model_params`` (a ``ModelParams``), optional: makes the band speed-aware
        (module doc); without it the band is ``config.band_m``."""
        if not isinstance(config, FilterConfig):
            raise ValueError(f"config must be a FilterConfig, got {type(config).__name__}")
        self.config = config.validate()
        r = float(vehicle_radius_m)
        if not (math.isfinite(r) and 0.0 <= r <= 10.0):
            raise ValueError(f"vehicle_radius_m = {vehicle_radius_m!r} must be in [0, 10]")
        self.vehicle_radius_m = r
        if model_params is not None:
            from companion.core.params import ModelParams

            if not isinstance(model_params, ModelParams):
                raise ValueError(
                    f"model_params must be a ModelParams, got {type(model_params).__name__}"
                )
        self.band_table = band_table(self.config, model_params)
        k = config.max_directions
        self._dirs = np.zeros((k, 3))
        self._clear = np.zeros(k)
        self._b0 = np.zeros(k)
        self._push = np.zeros(k)
        self._b = np.zeros(k)
        self._planes = np.zeros(k)
        self._idx = np.empty(config.max_neighbours, dtype=np.int64)
        self._stack = np.empty(256, dtype=np.int64)

    def band_m(self, approach_mps: float) -> float:
        """The band width (m) for an approach at ``approach_mps`` towards a near-horizontal
        direction (module doc; steeper directions get less of the stopping-distance part)."""
        return float(
            fk.band_at(
                max(float(approach_mps), 0.0), 1.0, self.config.band_m, self.band_table,
                BAND_TABLE_DV_MPS,
            )
        )  # fmt: skip

    @property
    def reach_m(self) -> float:
        """Centre distance within which points are considered: radius + soft + the widest
        band (that of an approach at ``max_speed_mps``)."""
        c = self.config
        return self.vehicle_radius_m + c.soft_margin_m + self.band_m(c.max_speed_mps)

    def _tree(self, points_m: object) -> tuple:
        tree = getattr(points_m, "tree", None)
        if isinstance(tree, tuple):
            return tree  # a PointIndex
        from companion.core.spatial_index import PointIndex

        pts = np.asarray(points_m, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points_m must have shape (N, 3), got {pts.shape}")
        return PointIndex.build(pts).tree  # drops non-finite rows

    def directions(self, position_m: object, points_m: object) -> tuple[np.ndarray, np.ndarray]:
        """Obstacle directions (k, 3) and clearances (k,) around ``position_m``.

        ``points_m``: an (N, 3) array or a ``PointIndex``.
        """
        pos = _vec3(position_m, "position_m")
        tree = self._tree(points_m)
        c = self.config
        k = fk.tree_directions(
            tree, pos[0], pos[1], pos[2], self.reach_m, self.vehicle_radius_m,
            c.cover_slack_m, c.cover_tilt, c.max_directions, self._idx, self._stack,
            self._dirs, self._clear, self._planes,
        )  # fmt: skip
        return self._dirs[:k].copy(), self._clear[:k].copy()

    def apply(self, position_m: object, v_des_mps: object, points_m: object) -> PerfResult:
        """Filter ``v_des_mps`` (3,) at ``position_m`` (3,) against ``points_m`` ((N, 3) array
        or ``PointIndex``). Non-finite points are ignored; a non-finite position or command
        raises ValueError.
        """
        v = _vec3(v_des_mps, "v_des_mps")
        dirs, clear = self.directions(position_m, points_m)
        return self.apply_directions(v, dirs, clear)

    def apply_directions(
        self, v_des_mps: object, directions: np.ndarray, clearances_m: np.ndarray
    ) -> PerfResult:
        """Filter against given unit ``directions`` (k, 3) and ``clearances_m`` (k,)."""
        v = _vec3(v_des_mps, "v_des_mps")
        dirs = np.ascontiguousarray(np.asarray(directions, dtype=np.float64).reshape(-1, 3))
        clear = np.ascontiguousarray(np.asarray(clearances_m, dtype=np.float64).reshape(-1))
        if clear.shape[0] != dirs.shape[0]:
            raise ValueError("directions and clearances_m must have the same length")
        if not (np.all(np.isfinite(dirs)) and np.all(np.isfinite(clear))):
            raise ValueError("directions and clearances_m must be finite")
        norms = np.linalg.norm(dirs, axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-6):
            raise ValueError("directions must be unit vectors")
        k = dirs.shape[0]
        c = self.config
        b0 = np.zeros(k)
        push = np.zeros(k)
        b = np.zeros(k)
        out = np.zeros(3)
        bw = np.array([fk.band_weight(float(u[0]), float(u[1])) for u in dirs])
        limited = fk.constrain_velocity(
            v, dirs, clear, k, c.soft_margin_m, c.band_m, self.band_table, BAND_TABLE_DV_MPS, bw,
            c.approach_tolerance_mps, c.approach_rate_per_s, c.push_gain_per_s, c.push_max_mps,
            b0, push, b, out,
        )  # fmt: skip
        return PerfResult(out, dirs, clear, bool(limited))
