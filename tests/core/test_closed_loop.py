"""Closed-loop tests: the prediction model flies as the plant behind the safety filter.

A sim clock; the filter runs every command period (50 Hz), the plant is stepped at dt in
between with the command held, and the link latency is simulated (the previous command
acts for the first latency steps of each period), which is assumption (A4) of the
safety filter's guarantee. The world is a point cloud sampled at 5 cm from analytic
surfaces; every assertion on clearance uses the *true* analytic distance from the body
centre to the surfaces minus the vehicle radius, not the filter's own view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from companion.core.bias_tube import bias_radii, velocity_bias_blocks
from companion.core.filter_config import FilterConfig
from companion.core.model import STOPPED_SPEED_MPS, PredictionModel
from companion.core.params import PRESETS, get_preset
from companion.core.safety_filter import (
    CloudSnapshot,
    Command,
    Reason,
    SafetyFilter,
    VehicleState,
)
from tests.core import _worlds

SPACING_M = 0.05


@dataclass
class Flight:
    t_s: np.ndarray  # (n,)
    pos_m: np.ndarray  # (n, 3)
    vel_mps: np.ndarray  # (n, 3)
    clearance_m: np.ndarray  # (n,) true clearance
    decisions: list
    hard_margin_m: float
    radius_m: float
    x_final: np.ndarray  # the plant's full state at the end (with PX4's loop: its integral)
    config: FilterConfig
    preset: str

    def after(self, t_s: float) -> np.ndarray:
        return self.t_s >= t_s


def fly(
    world: _worlds.World,
    v_cmd: tuple[float, float, float],
    duration_s: float,
    *,
    preset: str = "paper",
    start_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    config: FilterConfig | None = None,
    perf_voxel_m: float | None = None,
) -> Flight:
    """Fly a constant command through the filter for duration_s on the sim clock.

    perf_voxel_m: give the performance filter a voxel index of the cloud (as the daemon does).
    """
    params = get_preset(preset)
    cfg = config or FilterConfig()
    filt = SafetyFilter(cfg, params)
    plant = PredictionModel(params)
    snap = CloudSnapshot.from_points(0.0, world.points(SPACING_M), perf_voxel_m=perf_voxel_m)
    cloud, perf = snap.index, snap.perf_index
    radius = params.airframe.vehicle_radius_m
    # The plant's full state: with PX4's loop, its integral (which the filter observes).
    x = plant.model_state(plant.hover_state(np.asarray(start_m, dtype=float)))
    latency, period = filt.latency_steps, filt.period_steps
    sent, sent_hold = np.zeros(4), None
    ts, ps, vs, cs, ds = [0.0], [x[0:3].copy()], [x[3:6].copy()], [], []
    cs.append(world.clearance(x[0:3], radius))
    n_cycles = int(round(duration_s / (period * cfg.dt_s)))
    t = 0.0
    for _ in range(n_cycles):
        state = VehicleState(t, x[0:16], velocity_integral_mps2=x[16:19], integral_bound_mps2=0)
        d = filt.step(state, CloudSnapshot(t, cloud, perf), Command(t, v_cmd), t)
        ds.append(d)
        new, new_hold = d.command, d.hold_position_m
        for j in range(period):
            cmd, hold = (sent, sent_hold) if j < latency else (new, new_hold)
            x = plant.step(x, cmd, cfg.dt_s, hold_position_m=hold)
            ts.append(ts[-1] + cfg.dt_s)
            ps.append(x[0:3].copy())
            vs.append(x[3:6].copy())
            cs.append(world.clearance(x[0:3], radius))
        sent, sent_hold = new, new_hold
        t += period * cfg.dt_s
    return Flight(
        np.array(ts), np.array(ps), np.array(vs), np.array(cs), ds, cfg.hard_margin_m, radius,
        x, cfg, preset,
    )  # fmt: skip


def rest_position(f: Flight) -> np.ndarray:
    """Where the vehicle comes to rest if the backup (zero velocity, or the hold: the one
    under way at the end, else where it begins) is flown from the end of the flight on (the
    plant is the prediction model, so this is exact up to RK4)."""
    model = PredictionModel(get_preset(f.preset))
    hold = f.decisions[-1].hold_position_m
    traj = model.rollout(f.x_final, np.zeros(4), 0.0, 60.0, 0.02, anchor_m=hold)
    assert np.linalg.norm(traj[-1, 3:6]) < 1e-3  # at rest
    return traj[-1, 0:3]


def assert_never_violates(f: Flight) -> None:
    # The cloud's distance overestimates the surface's by at most the sampling slack.
    slack = _worlds.sampling_slack_m(SPACING_M, f.radius_m + f.hard_margin_m)
    assert f.clearance_m.min() >= f.hard_margin_m - slack, f.clearance_m.min()
    # The discrete-time commit kept a safe plan at every step (the guarantee's invariant; the
    # tail box makes h_T^Ω a lower bound that may sit up to its diagonal below the exact one).
    tol = FilterConfig().tail_box_m
    assert all(d.h_commit_m >= -tol for d in f.decisions[1:])


@pytest.mark.parametrize("perf_voxel_m", [None, 0.1])
def test_head_on_into_a_wall_stops_and_holds(perf_voxel_m):
    # GIVEN a wall 4 m ahead and a pilot commanding 5 m/s straight at it (4 m, not 3: the
    # commit check holds a candidate for commit_hold_s = 0.2 s, ~0.6 m more per plan at 3 m/s)
    world = _worlds.wall(4.0)
    # WHEN the filtered vehicle flies for 5 s
    f = fly(world, (5.0, 0.0, 0.0), 5.0, perf_voxel_m=perf_voxel_m)
    # THEN it never comes closer than the hard margin, ...
    assert_never_violates(f)
    # ... it was fast before the wall and has stopped at the end (the model's "stopped":
    # below STOPPED_SPEED_MPS) inside the performance band, soft margin + band_m, where the
    # performance filter removes the approach (stopping farther out would waste room), ...
    assert np.linalg.norm(f.vel_mps, axis=1).max() > 3.0
    assert np.linalg.norm(f.vel_mps[-1]) < STOPPED_SPEED_MPS
    cfg = f.config
    assert f.clearance_m[-1] <= cfg.soft_margin_m + cfg.band_m
    # ... and it holds there instead of drifting through: in the last second it moves less
    # than a vehicle below STOPPED_SPEED_MPS could
    last_s = 1.0
    late = f.pos_m[f.after(f.t_s[-1] - last_s)]
    assert np.ptp(late[:, 0]) < STOPPED_SPEED_MPS * last_s
    assert f.pos_m[:, 0].max() < 4.0 - f.radius_m - f.hard_margin_m
    assert any(d.intervening for d in f.decisions)


@pytest.mark.parametrize("perf_voxel_m", [None, 0.1])
def test_45_degrees_into_a_wall_slides_along_it(perf_voxel_m):
    # GIVEN a long wall at x = 2 m and a 5 m/s command at 45° into it
    s = 5.0 / math.sqrt(2.0)
    world = _worlds.wall(2.0, y_lo=-2.0, y_hi=12.0)
    # WHEN the vehicle flies for 4 s
    f = fly(world, (s, s, 0.0), 4.0, perf_voxel_m=perf_voxel_m)
    # THEN it never violates the hard margin, ...
    assert_never_violates(f)
    # ... it does not cross the wall, and once sliding it keeps most of the parallel speed:
    # the performance filter keeps the speed along the wall and holds the vehicle outside the
    # soft margin, where the backup (sliding to a stop along the wall) has h_T^Ω >= Δm - (the
    # barrier's sample padding dt/2 * |v|), so eq. (23) gives λ >= 1 - exp(-3 (that) / Δm)
    # and eq. (22) keeps λ of the parallel command (v_b = 0 outside the soft margin)
    cfg = f.config
    assert f.pos_m[:, 0].max() < 2.0
    sliding = f.vel_mps[f.after(2.5)]
    h_min = cfg.margin_gap_m - 0.5 * cfg.dt_s * s
    assert sliding[:, 1].mean() >= (1.0 - math.exp(-3.0 * h_min / cfg.margin_gap_m)) * s
    assert abs(sliding[:, 0].mean()) < 0.2


@pytest.mark.parametrize("perf_voxel_m", [None, 0.1])
def test_down_a_corridor_1_5_m_wide(perf_voxel_m):
    # GIVEN a 1.5 m wide corridor along x (0.5 m clearance each side when centred)
    world = _worlds.corridor(1.5, x_lo=-2.0, x_hi=14.0)
    # WHEN the pilot commands 5 m/s along it for 2.5 s
    f = fly(world, (5.0, 0.0, 0.0), 2.5, perf_voxel_m=perf_voxel_m)
    # THEN no violation, and it makes real progress at nearly the commanded speed
    assert_never_violates(f)
    assert f.pos_m[-1, 0] > 8.0
    assert f.vel_mps[f.after(1.5), 0].mean() > 4.0
    # and it stays on the centre line: the corridor, its cloud and the command are symmetric
    # about it, so any sideways motion is rounding
    assert np.abs(f.pos_m[:, 1]).max() < 1e-9


@pytest.mark.parametrize("perf_voxel_m", [None, 0.1])
def test_into_a_corner_stops_without_ping_pong(perf_voxel_m):
    # GIVEN a concave corner at (2, 2) and a 5 m/s command straight into it
    s = 5.0 / math.sqrt(2.0)
    world = _worlds.corner(2.0)
    # WHEN the vehicle flies for 5 s
    f = fly(world, (s, s, 0.0), 5.0, perf_voxel_m=perf_voxel_m)
    # THEN no violation, it stops (by 3.5 s: the commit hold of 0.2 s slows the approach), ...
    assert_never_violates(f)
    late = f.after(3.5)
    assert np.linalg.norm(f.vel_mps[late], axis=1).max() < 0.2
    # ... and does not bounce between the two walls: the motion across the bisector stays
    # small and the cross-bisector velocity does not keep reversing.
    cross = (f.pos_m[:, 0] - f.pos_m[:, 1]) / math.sqrt(2.0)
    assert np.abs(cross).max() < 0.1
    v_cross = (f.vel_mps[late, 0] - f.vel_mps[late, 1]) / math.sqrt(2.0)
    assert np.abs(v_cross).max() < 0.1


def test_close_to_a_wall_command_pointing_away_moves_away():
    # GIVEN the vehicle hovering 0.35 m from a wall (inside the soft margin)
    world = _worlds.wall(0.6)
    # WHEN the pilot commands 2 m/s away from it
    f = fly(world, (-2.0, 0.0, 0.0), 1.5)
    # THEN it moves away at once and ends far from the wall
    assert_never_violates(f)
    assert f.pos_m[-1, 0] < -1.5
    assert np.all(np.diff(f.clearance_m[5:]) > -1e-6)
    assert f.decisions[-1].reason is Reason.PASS


def test_through_a_row_of_pillars():
    # GIVEN a row of pillars across the path, 1.6 m apart (1.2 m gaps)
    world = _worlds.pillars(spacing_y_m=1.6, x_m=3.0, radius_m=0.2)
    # WHEN the pilot commands 5 m/s towards the middle of a gap for 3 s
    f = fly(world, (5.0, 0.0, 0.0), 3.0, start_m=(0.0, 0.8, 0.0))
    # THEN the hard margin holds throughout
    assert_never_violates(f)


def test_head_on_with_the_px4_v116_preset():
    # GIVEN PX4 v1.16's loop (its integral, the position-hold backup, the estimator tube) and
    # a wall 6 m ahead
    params = get_preset("px4-v1.16")
    cfg = FilterConfig()
    horizon = cfg.resolved_horizon_s(params)
    wall_x = 6.0
    world = _worlds.wall(wall_x)
    # WHEN the pilot commands 5 m/s at it
    f = fly(world, (5.0, 0.0, 0.0), min(8.0, 2.0 + 1.5 * horizon), preset="px4-v1.16")
    # THEN no violation, and it stays short of the wall, ...
    assert_never_violates(f)
    boundary_x = wall_x - f.radius_m - f.hard_margin_m  # body centre at the hard margin
    slack = _worlds.sampling_slack_m(SPACING_M, f.radius_m + f.hard_margin_m)
    assert f.pos_m[:, 0].max() < boundary_x
    # ... the backup from where it ended still stops it outside the hard margin (this is what
    # "ends slow" has to mean for a vehicle that needs ~8 m to stop from 2 m/s) ...
    rest_x = rest_position(f)[0]
    assert rest_x <= boundary_x + slack
    # ... AND it used the room it had instead of stopping early. The commit check refuses a
    # plan only when holding the next command for hold_s (the commit hold plus the latency)
    # would violate; that adds at most a_max * hold_s of speed (a_max: the largest
    # acceleration of the flight, 3.8 m/s^2 <= g tan(max_tilt)), which moves the stop by at
    # most that times dSD/dv (the model's stopping distance per m/s up to the peak speed),
    # and the estimator tube keeps its largest growth along a plan in hand: the position
    # error's change over the cloud's age (0 here) plus the hold window, and the velocity
    # bias's effect once the hold has begun (the bias tube's peak: the estimate settles
    # b / MPC_XY_P short of the hold point, after the drift before it).
    model = PredictionModel(params)
    speed = np.linalg.norm(f.vel_mps, axis=1)
    a_max = float(np.abs(np.diff(f.vel_mps[:, 0])).max() / cfg.dt_s)
    hold_s = max(cfg.command_period_s, cfg.commit_hold_s) + cfg.link_latency_s
    grid = 0.25 * np.arange(int(speed.max() / 0.25) + 2)
    sd = [model.stopping_distance_m(v, 0.02, 30.0) for v in grid]
    dsd_dv = float(np.max(np.diff(sd)) / 0.25)
    e = cfg.resolved_estimate_error(params)
    rho = min(e.position_error_m + e.position_drift_mps * e.window_s, e.position_error_max_m)
    filt = SafetyFilter(cfg, params)
    n_fine = int(round(filt.sample_times_s[-1] / cfg.dt_s))  # the rollouts' span, fine grid
    _, g_hold = velocity_bias_blocks(
        params, cfg.dt_s, n_fine, filt.latency_steps + filt.commit_steps
    )
    r_h_hold = bias_radii(g_hold, e.velocity_bias_mps, e.velocity_bias_z_mps)[0]
    tube_m = rho + float(r_h_hold.max())
    room_left_m = a_max * hold_s * dsd_dv + tube_m
    assert rest_x >= boundary_x - room_left_m, (rest_x, boundary_x, room_left_m)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_free_space_passes_unchanged(preset):
    # GIVEN nothing within reach (a far wall)
    world = _worlds.wall(60.0)
    # WHEN the pilot commands 3 m/s sideways
    f = fly(world, (0.0, 3.0, 0.0), 1.0, preset=preset)
    # THEN every decision passes the command through
    assert all(d.reason is Reason.PASS for d in f.decisions)
    assert all(np.allclose(d.v_safe, (0.0, 3.0, 0.0)) for d in f.decisions)
