"""The frontier explorer: a :data:`~sitl_shim.harness.closed_loop.Planner` (paper §IV.D).

Per cloud (``observe``): the points not in the previous cloud (voxel keys of 0.1 m, the
companion's cloud memory's voxel) go into the OctoMap with the vehicle's last known position
as the sensor origin. The memory's snapshot also holds up to ``memory_age_s`` of older scans
taken elsewhere; casting rays to those from here would mark free the rock behind a corner, so
they are left out (they went in when they were new). Per command (``__call__``, 50 Hz):

1. replan (frontiers -> clusters -> target -> A* -> spline) when there is no path, the
   vehicle is within ``replan_remaining_m`` of the spline's end, the path is older than
   ``replan_age_s`` (10 s, the paper's), or the target is no longer a frontier (checked
   every ``target_check_s``);
2. follow the spline (:class:`.pursuit.SplinePursuit`, 2 m ahead, <= 5 m/s, never back);
3. hold the flight height ``altitude_m`` (core z) with a proportional vertical command.

Done (``done``) when ``give_up_plans`` plans in a row find no reachable frontier cluster.
No I/O and no clock of its own: a process can wrap it later.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from sitl_shim.harness.explorer.frontiers import (
    Target,
    choose_target,
    cluster_frontiers,
    frontier_mask,
)
from sitl_shim.harness.explorer.grid import UNKNOWN
from sitl_shim.harness.explorer.occupancy import OccupancyMap
from sitl_shim.harness.explorer.pursuit import SplinePursuit
from sitl_shim.harness.explorer.search import (
    astar,
    cell_costs,
    disk_offsets,
    nearest_passable,
    path_costs,
)
from sitl_shim.harness.explorer.spline import smooth_path

VEHICLE_RADIUS_M = 0.25
HARD_MARGIN_M = 0.2


@dataclass
class ExplorerConfig:
    """Tunables; units in the names. Defaults: the paper's where it gives one (§IV.D)."""

    resolution_m: float = 0.2
    layers_m: tuple[float, ...] = (1.1, 1.3, 1.5, 1.7, 1.9)
    altitude_m: float = 1.5
    inflate_m: float = VEHICLE_RADIUS_M + HARD_MARGIN_M + 0.05
    max_speed_mps: float = 5.0
    lookahead_m: float = 2.0
    max_climb_mps: float = 1.0
    climb_gain_per_s: float = 1.0
    replan_age_s: float = 10.0
    replan_remaining_m: float = 1.5
    min_target_m: float = 2.0
    target_check_s: float = 1.0
    min_replan_interval_s: float = 0.5
    min_cluster_cells: int = 3
    size_weight: float = 0.5
    give_up_plans: int = 3
    give_up_radius_m: float = 1.0
    stuck_progress_m: float = 1.0
    max_target_attempts: int = 8
    stuck_window_s: float = 5.0
    stuck_move_m: float = 0.5
    no_go_radius_m: float = 0.4
    wall_rings_m: tuple[float, ...] = (0.7, 0.9, 1.1, 1.3)
    wall_ring_weight: float = 1.0
    new_point_voxel_m: float = 0.1
    max_range_m: float = 12.0


@dataclass
class PlanRecord:
    """One planning cycle, for diagnostics and plots."""

    t_s: float
    target: Target | None
    path_cells: int
    spline_m: float


@dataclass
class FrontierExplorer:
    """Explore the box ``lo_m``..``hi_m`` (core frame, x/y) by frontiers; see the module doc."""

    lo_m: tuple[float, float]
    hi_m: tuple[float, float]
    config: ExplorerConfig = field(default_factory=ExplorerConfig)
    done: bool = field(default=False, init=False)

    def __post_init__(self) -> None:
        c = self.config
        self.map = OccupancyMap(
            self.lo_m,
            self.hi_m,
            resolution_m=c.resolution_m,
            layers_m=c.layers_m,
            max_range_m=c.max_range_m,
        )
        self.pursuit: SplinePursuit | None = None
        self.target: Target | None = None
        self.plans: list[PlanRecord] = []
        self.done_t_s: float | None = None
        self._position_m: np.ndarray | None = None
        self._prev_keys = np.zeros(0, dtype=np.int64)
        self._plan_t_s = -math.inf
        self._attempt_t_s = -math.inf
        self._check_t_s = -math.inf
        self._failed_plans = 0
        self._given_up = np.zeros(self.map.geometry.shape, dtype=bool)
        self._attempts = np.zeros(self.map.geometry.shape, dtype=np.int32)
        self.no_go = np.zeros(self.map.geometry.shape, dtype=bool)
        self.no_go_marks: list[tuple[float, float]] = []
        self._anchor: tuple[float, np.ndarray] | None = None
        self._last_t_s = 0.0

    # -- map -------------------------------------------------------------------------------
    def observe(self, points_core: np.ndarray, stamp_s: float) -> None:
        """A cloud (K, 3) in the core frame: insert its new points from the vehicle's last
        position. Empty, malformed or non-finite clouds (or no position yet) are ignored."""
        if self._position_m is None:
            return
        pts = np.asarray(points_core, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            return
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts) == 0:
            return
        keys = _voxel_keys(pts, self.config.new_point_voxel_m)
        new = ~np.isin(keys, self._prev_keys)
        self._prev_keys = np.unique(keys)
        if np.any(new):
            self.map.insert(pts[new], self._position_m)

    # -- planning --------------------------------------------------------------------------
    def _plan(self, t_s: float, pos: np.ndarray) -> None:
        c = self.config
        g = self.map.geometry
        self._attempt_t_s = t_s
        # Plan in the window of the raster the map knows: outside it every cell is unknown,
        # so nothing there is passable, a frontier or a wall; on the full cave's 1200 x 2300
        # raster the costs and Dijkstra would otherwise take seconds a plan.
        window, offset = _known_window(self.map.plan_labels(), g.cell_of(pos))
        labels = self.map.plan_labels()[window]
        cost = cell_costs(
            labels,
            c.inflate_m,
            c.resolution_m,
            c.wall_rings_m,
            c.wall_ring_weight,
            blocked=self.no_go[window],
        )
        ok = np.isfinite(cost)
        start = nearest_passable(ok, g.cell_of(pos) - offset, int(math.ceil(1.5 / c.resolution_m)))
        target = None
        path = np.zeros((0, 2), dtype=np.int64)
        if start is not None:
            costs = path_costs(cost, start)
            # frontier cells this close are the lidar's blind cone around the vehicle, which
            # moving on resolves; aiming at them would stall it
            costs[costs * c.resolution_m < c.min_target_m] = np.inf
            ids, n = cluster_frontiers(frontier_mask(labels))
            target = choose_target(
                ids,
                n,
                costs,
                c.resolution_m,
                min_cells=c.min_cluster_cells,
                size_weight=c.size_weight,
                excluded=self._given_up[window],
            )
            if target is not None:
                path = astar(cost, start, target.cell) + offset
                cell = (target.cell[0] + int(offset[0]), target.cell[1] + int(offset[1]))
                target = replace(target, cell=cell)
        if target is None or len(path) == 0:
            self._failed_plans += int(start is not None)
            self.pursuit = None
            self.target = None
            if self._failed_plans >= c.give_up_plans:
                self.done = True
                self.done_t_s = t_s
            self.plans.append(PlanRecord(t_s, None, 0, 0.0))
            return
        self._failed_plans = 0
        self._count_attempt(target.cell)
        xy = g.centre_of(path)
        xy[0] = pos[:2]
        samples = smooth_path(xy)
        self.pursuit = SplinePursuit(
            samples, lookahead_m=c.lookahead_m, max_speed_mps=c.max_speed_mps
        )
        self.target = target
        self._plan_t_s = t_s
        self._check_t_s = t_s
        self._anchor = (t_s, pos[:2].copy())
        self.plans.append(PlanRecord(t_s, target, len(path), self.pursuit.length_m))

    def _count_attempt(self, cell: tuple[int, int]) -> None:
        """One more plan aimed within ``give_up_radius_m`` of ``cell``; a place aimed at
        ``max_target_attempts`` times is given up (a frontier no viewpoint the vehicle reaches
        resolves, e.g. unknown cells in a pocket behind a protrusion)."""
        c = self.config
        i, j = cell
        r = int(math.ceil(c.give_up_radius_m / c.resolution_m))
        box = (slice(max(0, i - r), i + r + 1), slice(max(0, j - r), j + r + 1))
        self._attempts[box] += 1
        self._given_up[box] |= self._attempts[box] >= c.max_target_attempts

    def _target_stale(self, pos: np.ndarray) -> bool:
        """The target cell is no longer a frontier (seen meanwhile); when the vehicle is at the
        target and it still is one, give its neighbourhood up (it cannot be seen from there)."""
        if self.target is None:
            return True
        labels = self.map.plan_labels()
        i, j = self.target.cell
        i0, j0 = max(0, i - 1), max(0, j - 1)
        if not np.any(frontier_mask(labels[i0 : i + 2, j0 : j + 2])):
            return True
        centre = self.map.geometry.centre_of(self.target.cell)
        if float(np.linalg.norm(centre - pos[:2])) < self.config.give_up_radius_m:
            r = int(math.ceil(self.config.give_up_radius_m / self.config.resolution_m))
            self._given_up[max(0, i - r) : i + r + 1, max(0, j - r) : j + r + 1] = True
            return True
        return False

    def _give_up_if_stuck(self, t_s: float) -> None:
        """A path followed for ``replan_age_s`` with less than ``stuck_progress_m`` of progress
        (the guard would not let the vehicle through): give its target's neighbourhood up."""
        c = self.config
        p = self.pursuit
        if p is None or self.target is None or t_s - self._plan_t_s < c.replan_age_s:
            return
        if float(p.arc_m[p.index]) < c.stuck_progress_m:
            i, j = self.target.cell
            r = int(math.ceil(c.give_up_radius_m / c.resolution_m))
            self._given_up[max(0, i - r) : i + r + 1, max(0, j - r) : j + r + 1] = True

    def _stuck(self, t_s: float, pos: np.ndarray) -> bool:
        """Less than ``stuck_move_m`` of travel in ``stuck_window_s`` while following a path:
        the guard will not let the vehicle through there. Mark a no-go disk on the spline 1 m
        ahead (the planner's map says free, the guard's cloud and margins say no) and replan."""
        c = self.config
        if self.pursuit is None or self._anchor is None:
            return False
        t0, p0 = self._anchor
        if float(np.linalg.norm(pos[:2] - p0)) >= c.stuck_move_m:
            self._anchor = (t_s, pos[:2].copy())
            return False
        if t_s - t0 < c.stuck_window_s:
            return False
        p = self.pursuit
        k = min(int(np.searchsorted(p.arc_m, p.arc_m[p.index] + 1.0)), len(p.samples_m) - 1)
        g = self.map.geometry
        ij = g.cell_of(p.samples_m[k])
        for di, dj in disk_offsets(c.no_go_radius_m, c.resolution_m):
            a, b = ij[0] + di, ij[1] + dj
            if 0 <= a < g.shape[0] and 0 <= b < g.shape[1]:
                self.no_go[a, b] = True
        self.no_go_marks.append((float(p.samples_m[k][0]), float(p.samples_m[k][1])))
        self._anchor = (t_s, pos[:2].copy())
        return True

    def __call__(self, t_s: float, x_core: np.ndarray) -> tuple[np.ndarray, float]:
        """Planner: (t since the guarded flight began, core state) -> (v_core (3,), yaw rate)."""
        x = np.asarray(x_core, dtype=np.float64).reshape(-1)
        if x.shape[0] < 3 or not np.all(np.isfinite(x[:3])):
            return np.zeros(3), 0.0
        pos = x[:3].copy()
        self._position_m = pos
        self._last_t_s = float(t_s)
        c = self.config
        if self.done:
            return np.zeros(3), 0.0
        due = (
            self.pursuit is None
            or self.pursuit.remaining_m < min(c.replan_remaining_m, 0.5 * self.pursuit.length_m)
            or t_s - self._plan_t_s > c.replan_age_s
        )
        if not due:
            due = self._stuck(t_s, pos)
        if not due and t_s - self._check_t_s >= c.target_check_s:
            self._check_t_s = t_s
            due = self._target_stale(pos)
        if due and t_s - self._attempt_t_s >= c.min_replan_interval_s:
            self._give_up_if_stuck(t_s)
            self._plan(t_s, pos)
        v = np.zeros(3)
        if self.pursuit is not None:
            v[:2] = self.pursuit.command(pos[:2])
        vz = np.clip(
            c.climb_gain_per_s * (c.altitude_m - pos[2]), -c.max_climb_mps, c.max_climb_mps
        )
        v[2] = vz
        speed = float(np.linalg.norm(v))
        if speed > c.max_speed_mps:
            v *= c.max_speed_mps / speed
        return v, 0.0


_WINDOW_PAD_CELLS = 2
"""Unknown cells kept round the known ones: a frontier is a known cell next to an unknown one,
and the raster's edge does not count as unknown."""


def _known_window(labels: np.ndarray, vehicle_cell) -> tuple[tuple[slice, slice], np.ndarray]:
    """The slices of ``labels`` bounding its known cells and the vehicle's cell, padded by
    ``_WINDOW_PAD_CELLS``, and the window's offset (i0, j0) in the raster."""
    rows = np.flatnonzero(np.any(labels != UNKNOWN, axis=1))
    cols = np.flatnonzero(np.any(labels != UNKNOWN, axis=0))
    n_i, n_j = labels.shape
    # a vehicle off the raster (never in a cave's box) counts as at its nearest edge
    vi = min(max(int(vehicle_cell[0]), 0), n_i - 1)
    vj = min(max(int(vehicle_cell[1]), 0), n_j - 1)
    i_lo, i_hi = min([vi, *rows[:1]]), max([vi, *rows[-1:]])
    j_lo, j_hi = min([vj, *cols[:1]]), max([vj, *cols[-1:]])
    i0, j0 = max(0, i_lo - _WINDOW_PAD_CELLS), max(0, j_lo - _WINDOW_PAD_CELLS)
    i1, j1 = min(n_i, i_hi + _WINDOW_PAD_CELLS + 1), min(n_j, j_hi + _WINDOW_PAD_CELLS + 1)
    return (slice(i0, i1), slice(j0, j1)), np.array([i0, j0], dtype=np.int64)


def _voxel_keys(points_m: np.ndarray, voxel_m: float) -> np.ndarray:
    """One int64 per 0.1 m voxel (21 bits an axis, offset to stay positive within ~100 km)."""
    k = np.floor(points_m / voxel_m).astype(np.int64) + (1 << 20)
    k = np.clip(k, 0, (1 << 21) - 1)
    return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]
