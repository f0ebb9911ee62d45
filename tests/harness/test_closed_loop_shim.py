"""Closed loop, in process (DESIGN §7): the shim's truth flies the companion's safety filter.

Every assertion is on the shim's ground truth (clearance from the body sphere to the world
mesh, every physics step of the guarded flight). The vehicle takes off under the simulated
autopilot to 1.5 m, then a scripted planner's commands go through the filter at 50 Hz.
Wall world: the wall's face is 10 m north of the start (core x = 10), 20 m wide, 5 m high.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from companion.codecs.mavlink_codec import (
    POSITION_TYPE_MASK_YAW_RATE,
    POSITION_VELOCITY_TYPE_MASK_YAW_RATE,
)
from companion.core.bias_tube import bias_radii, velocity_bias_blocks
from companion.core.filter_config import FilterConfig
from companion.core.model import STOPPED_SPEED_MPS
from companion.core.params import get_preset
from companion.core.safety_filter import SafetyFilter
from companion.metrics import chatter
from sitl_shim.autopilot import FRAME_LOCAL_NED
from sitl_shim.harness import closed_loop
from sitl_shim.harness import crosscheck as cc
from sitl_shim.harness.campaign import LongestFreeRayPlanner
from sitl_shim.harness.closed_loop import (
    ConstantVelocity,
    WaypointPlanner,
    estimated_scan_pose,
    run_closed_loop,
    scan_to_core,
    shim_vehicle,
)
from sitl_shim.lidar import Lidar, vlp16
from sitl_shim.params import DEFAULT_AIRFRAME, PAPER_GAINS
from sitl_shim.physics import rotation_ned_from_frd
from sitl_shim.sim import VELOCITY_TYPE_MASK, Scan, Simulation
from sitl_shim.worlds import load_world

WALL_X_M = 10.0
RADIUS_M = 0.25
CFG = FilterConfig()  # what run_closed_loop flies unless told otherwise
HARD_M = CFG.hard_margin_m  # the paper's 0.2 m
DIAG = 5.0 / math.sqrt(2.0)

PX4_SLIDE_REASON = (
    "found by this harness, open in issue 9 (direction-aware blend): with px4-v1.16, its hold "
    "backup and estimator tube the barrier engages far out (the bias tube keeps ~1.5 m around "
    "a held vehicle) and the blend (eq. 22) removes the parallel speed with the approach; "
    "re-measured with the memory's point ages covered and moving holds sent as the daemon "
    "sends them (stop 20): retention 0.28, min clearance 1.19 m (the floor), no violation; "
    "after 8 s it was 3.7 m short of the wall, approaching at 1.3 m/s, the escape having "
    "lifted it from 1.4 to 3.7 m (the floor out of view grows 0.27 m/s with age)"
)
PX4_CORRIDOR_REASON = (
    "found by this harness, open in issue 9 (corridor retention >= 0.9): radius 0.25 + hard "
    "margin 0.2 + the estimator tube (rho 0.13 m + the bias tube, ~1.25 m once a hold begins, "
    "+ the integral's interval) on each side leave no room in the 1.5 m corridor, so "
    "px4-v1.16 stops at its mouth; re-measured with the memory's point ages covered and "
    "moving holds sent as the daemon sends them (stop 20): x = -3.0 m after 8 s (wanted > "
    "15 m), retention 0.10, no violation, lifted from 1.4 to 4.5 m by the aged floor's growth"
)


def _assert_safe(r: dict) -> None:
    assert r["collisions"] == 0, r
    assert r["violations"] == 0, r
    assert r["min_clearance_m"] >= HARD_M, r


def _speed(v) -> float:
    return float(np.linalg.norm(v))


def _head_on(preset: str, duration_s: float) -> dict:
    return run_closed_loop(
        "wall", ConstantVelocity([5.0, 0.0, 0.0]), duration_s=duration_s, preset=preset,
        shim_gains=preset, filter_config=CFG, record_trace=True,
    )  # fmt: skip


def _assert_stopped_before_wall(r: dict) -> None:
    _assert_safe(r)
    # stopped: the model's "stopped"; with the px4-sih estimator PX4 holds its *estimate*
    # still, and the truth moves with the estimate's velocity error (the preset's bound beta)
    params = get_preset(r["preset"])
    wander_mps = params.estimate_error.velocity_bias_mps
    assert _speed(r["final_velocity_core_mps"]) < STOPPED_SPEED_MPS + wander_mps, r
    assert r["final_position_core_m"][0] < WALL_X_M - RADIUS_M - HARD_M, r
    # it did fly up to the wall: it came inside the performance band (soft margin + band_m),
    # where the performance filter removes the approach, widened by the estimator tube's
    # largest growth (the window's position error, and the bias's: beta over the latency and
    # commit hold, or the hold's cylinder radius, which a held vehicle must keep to the wall,
    # ~1.25 m): stopping farther out wastes room
    e = params.estimate_error
    tube_m = min(e.position_error_m + e.position_drift_mps * e.window_s, e.position_error_max_m)
    filt = SafetyFilter(CFG, params)
    n_fine = int(round(filt.sample_times_s[-1] / CFG.dt_s))  # the rollouts' span, fine grid
    _, g_hold = velocity_bias_blocks(
        params, CFG.dt_s, n_fine, filt.latency_steps + filt.commit_steps
    )
    r_h_hold = bias_radii(g_hold, e.velocity_bias_mps, e.velocity_bias_z_mps)[0]
    held = float(r_h_hold.max()) if filt.holds_position else 0.0
    tube_m += max(e.velocity_bias_mps * (CFG.link_latency_s + CFG.commit_hold_s), held)
    # (the closest it came, not where it ends: held there, the floor below ages out of view,
    # its tube grows, and the escape may take the vehicle up and back)
    reach_m = CFG.soft_margin_m + CFG.band_m + tube_m
    assert r["trace"]["pos"][:, 0].max() > WALL_X_M - RADIUS_M - reach_m, r
    assert r["filter"]["interventions"] > 0


def test_head_on_wall_px4_stops_outside_the_hard_margin():
    # GIVEN the px4-v1.16 preset guarding the shim's px4-v1.16 pairing (its estimator on)
    # WHEN the planner commands 5 m/s straight into the wall for 20 s
    r = _head_on("px4-v1.16", 20.0)
    # THEN the truth never comes within the hard margin and the vehicle stops before the wall
    _assert_stopped_before_wall(r)


def test_head_on_wall_paper_stops_outside_the_hard_margin():
    # GIVEN the paper preset guarding the shim's paper cascade (the cross-checked pair)
    # WHEN the planner commands 5 m/s straight into the wall for 6 s
    r = _head_on("paper", 6.0)
    # THEN the truth keeps the hard margin and the vehicle stops before the wall
    _assert_stopped_before_wall(r)


def _slide(preset: str, duration_s: float) -> dict:
    # Start 8 m east (core y = -8) so the 45 deg course meets the wall with 18 m of it ahead.
    return run_closed_loop(
        "wall", ConstantVelocity([DIAG, DIAG, 0.0]), duration_s=duration_s, preset=preset,
        shim_gains=preset, start_ned=(0.0, 8.0, 0.0), record_trace=True,
    )  # fmt: skip


def _assert_slides(r: dict) -> None:
    _assert_safe(r)
    tr = r["trace"]
    near = (tr["pos"][:, 0] > WALL_X_M - 1.5) & (np.abs(tr["pos"][:, 1]) < 9.0)
    assert near.sum() >= 25, "the vehicle never flew along the wall"
    # Along the wall (core +y) it keeps a good part of the commanded parallel speed ...
    assert tr["vel"][near, 1].mean() > 0.5 * DIAG, tr["vel"][near].mean(axis=0)
    # ... and the normal component towards the wall is gone.
    assert tr["vel"][near, 0].mean() < 0.5


@pytest.mark.xfail(strict=True, reason=PX4_SLIDE_REASON)
def test_45_degrees_at_wall_px4_slides_along_it():
    # GIVEN the px4-v1.16 preset and pairing
    # WHEN the planner commands 5 m/s at 45 deg to the wall for 8 s
    r = _slide("px4-v1.16", 8.0)
    # THEN it slides along the wall, safely, keeping most of the parallel speed
    _assert_slides(r)


def test_45_degrees_at_wall_paper_slides_along_it():
    # GIVEN the paper preset and the paper cascade
    # WHEN the planner commands 5 m/s at 45 deg to the wall for 5 s
    r = _slide("paper", 5.0)
    # THEN it slides along the wall, safely, keeping most of the parallel speed
    _assert_slides(r)


@functools.cache
def _corridor_px4() -> dict:
    # GIVEN the 1.5 m corridor (0.5 m clearance each side when centred), px4-v1.16
    # WHEN the planner commands 5 m/s along it for 8 s
    return run_closed_loop("corridor", ConstantVelocity([5.0, 0.0, 0.0]), duration_s=8.0)


def test_corridor_px4_no_violation():
    # THEN no violation, whatever progress it makes
    _assert_safe(_corridor_px4())


@pytest.mark.xfail(strict=True, reason=PX4_CORRIDOR_REASON)
def test_corridor_px4_progress():
    # THEN it makes progress through the corridor
    r = _corridor_px4()
    assert r["final_position_core_m"][0] > 15.0, r
    # 0.75 m half-width - radius - hard margin: the body stays outside both hard margins
    assert abs(r["final_position_core_m"][1]) < 0.75 - RADIUS_M - HARD_M, r
    assert r["speed_retention"] > 0.3, r


def test_close_to_wall_commanding_away_px4_moves_away():
    # GIVEN the vehicle hovering 0.45 m from the wall (clearance, inside the soft margin band)
    # WHEN the planner commands 2 m/s away from it for 3 s
    r = run_closed_loop(
        "wall", ConstantVelocity([-2.0, 0.0, 0.0]), duration_s=3.0, start_ned=(9.3, 0.0, 0.0)
    )
    # THEN the truth keeps the margin and the vehicle moves away (no trap near the wall): out
    # of the band where the performance filter acts on the wall (soft margin + band_m), and
    # still moving away at the end. Not at the commanded speed: 1.5 m up over a floor the
    # memory has kept out of view since the take-off, no plan passes (the floor's grown tube)
    # and most steps send the escape, push_max up and away from the floor (measured: 1.77 m
    # in 3 s; 2.2 m while the escape wrongly grew past push_max)
    _assert_safe(r)
    moved = r["start_position_core_m"][0] - r["final_position_core_m"][0]
    start_clearance_m = WALL_X_M - 9.3 - RADIUS_M
    assert moved > CFG.soft_margin_m + CFG.band_m - start_clearance_m, r
    assert r["final_velocity_core_mps"][0] < 0.0, r


@pytest.mark.parametrize("preset", ["px4-v1.16", "paper"])
def test_inside_hard_margin_commanding_away_escapes(preset):
    # GIVEN the vehicle hovering 0.15 m from the wall (inside the 0.2 m hard margin)
    r = run_closed_loop(
        "wall", ConstantVelocity([-2.0, 0.0, 0.0]), duration_s=3.0, start_ned=(9.6, 0.0, 0.0),
        preset=preset, shim_gains=preset,
    )  # fmt: skip
    # WHEN the planner commands 2 m/s away from it for 3 s
    # THEN the vehicle leaves (it is not trapped by the filter)
    moved = r["start_position_core_m"][0] - r["final_position_core_m"][0]
    assert moved > 1.0, r


def _cave_matched_models(true_motor_speeds: bool) -> dict:
    # The cross-checked pair: the companion flies exactly the shim's equations and numbers.
    af, gains = cc.comparable_shim_params(DEFAULT_AIRFRAME, PAPER_GAINS)
    world = load_world("cave-small", seed=0)
    north_m, east_m = world.info["size_m"]
    planner = LongestFreeRayPlanner(
        bounds_core_m=((0.0, north_m), (-east_m, 0.0)), initial_heading_rad=-world.start_yaw_rad
    )
    return run_closed_loop(
        world, planner, duration_s=6.0, preset=cc.companion_params_from_shim(af, gains),
        shim_gains=gains, shim_airframe=af, true_motor_speeds=true_motor_speeds,
    )  # fmt: skip


def test_cave_bend_matched_model_hover_motor_assumption_keeps_margin():
    # (was a strict xfail: the state built from kinematics, motors at hover speed, mispredicts
    # a hard reversal at 3 m/s in the bend, truth clearance 0.004 m. Since a committed
    # candidate is checked held for commit_hold_s = 0.2 s, the truth keeps 0.38 m here, 0.31 m
    # with the true motor speeds; the motor speeds themselves are still not modelled)
    # GIVEN the companion model identical to the shim's, fed kinematics only
    # WHEN the 5 m/s explorer takes the cave's first bend
    r = _cave_matched_models(true_motor_speeds=False)
    # THEN the truth keeps the hard margin
    _assert_safe(r)


def test_cave_bend_matched_model_true_motor_speeds_keeps_margin():
    # GIVEN the companion model identical to the shim's, fed the full true state
    # WHEN the 5 m/s explorer takes the cave's first bend
    r = _cave_matched_models(true_motor_speeds=True)
    # THEN the truth keeps the hard margin (the nominal guarantee's assumptions hold)
    _assert_safe(r)


def test_scan_points_land_on_the_world_surface():
    # GIVEN the wall world and a VLP-16 at 1.5 m, yawed 30 deg and pitched 5 deg
    world = load_world("wall")
    lidar = Lidar(world)
    rot = rotation_ned_from_frd(0.0, math.radians(5.0), math.radians(30.0))
    pos = np.array([0.0, 0.0, -1.5])
    scan = Scan(0.0, lidar.scan(pos, rot, 0.0), pos, rot)
    # WHEN the FLU points are taken to the core frame with that pose
    pts = scan_to_core(scan)
    # THEN each lies on the ground (z = 0) or on the wall's face (x = 10) / body
    on_ground = np.abs(pts[:, 2]) < 0.02
    on_wall = (pts[:, 0] > WALL_X_M - 0.02) & (pts[:, 0] < WALL_X_M + 0.35)
    assert len(pts) > 1000
    assert np.all(on_ground | on_wall)
    assert on_wall.sum() > 100


def test_waypoint_planner_flies_towards_each_waypoint_in_turn():
    # GIVEN two waypoints and a vehicle at the origin
    p = WaypointPlanner(np.array([[10.0, 0.0, 1.5], [10.0, 10.0, 1.5]]), speed_mps=4.0)
    x = np.zeros(16)
    x[2] = 1.5
    # THEN it flies at 4 m/s towards the first, then (once past its plane) the second
    v, _ = p(0.0, x)
    np.testing.assert_allclose(v, [4.0, 0.0, 0.0])
    x[0] = 10.5
    v, _ = p(0.0, x)
    assert p.index == 1
    assert v[1] > 3.9
    x[0:3] = [10.0, 10.0, 1.5]
    v, _ = p(0.0, x)
    np.testing.assert_allclose(v, 0.0)
    with pytest.raises(ValueError, match="waypoints"):
        WaypointPlanner(np.zeros((0, 3)))


@pytest.mark.parametrize(
    ("v_cmd", "start_ned", "duration_s", "moving_holds"),
    [
        # head-on at 3 m/s for 6 s: static holds only (zero feed-forward)
        ((3.0, 0.0, 0.0), None, 6.0, False),
        # 45 degrees at 5 m/s for 10 s: once the wall holds it, the slide along it and the
        # escape from the aged floor go out as moving holds
        ((DIAG, DIAG, 0.0), (0.0, 8.0, 0.0), 10.0, True),
    ],
)
def test_a_hold_decision_is_sent_as_a_position_setpoint(
    monkeypatch, v_cmd, start_ned, duration_s, moving_holds
):
    # GIVEN the px4-v1.16 preset (position-hold backup) guarding the px4-v1.16 pairing, and
    # every offboard target the harness streams to the simulated autopilot recorded
    sent = []
    original = Simulation.set_offboard_target

    def record(sim, target):
        sent.append((sim.t_s, target))
        original(sim, target)

    monkeypatch.setattr(Simulation, "set_offboard_target", record)
    # (and the steps the harness counts the setpoint chatter over)
    counted = []

    def count_chatter(steps):
        counted.extend(steps)
        return chatter(steps)

    monkeypatch.setattr(closed_loop, "chatter", count_chatter)
    # WHEN it flies at the wall long enough for the filter to hold
    r = run_closed_loop(
        "wall", ConstantVelocity(list(v_cmd)), duration_s=duration_s, preset="px4-v1.16",
        shim_gains="px4-v1.16", record_trace=True, start_ned=start_ned,
    )  # fmt: skip
    # THEN each hold went out as the daemon sends it: LOCAL_NED at the hold's point in NED, yaw
    # rate 0, mask 0x05F8 (position only) for a static hold (v_safe zero) and 0x05C0 with
    # v_safe as the feed-forward for a moving one, and the autopilot accepted every setpoint
    holds = np.array(r["trace"]["hold"])
    held = np.all(np.isfinite(holds), axis=1)
    # AND the chatter is counted over every guarded step as it went out: v_safe (a hold's
    # feed-forward, zero for a static one); intervening wherever the reason is not "pass" (no
    # step here lacks a command)
    tr = r["trace"]
    assert "no_command" not in tr["reason"]
    assert len(counted) == len(tr["t_s"]) == r["filter"]["steps"]
    for step, t, v_des, v_safe, reason, h in zip(
        counted, tr["t_s"], tr["v_des"], tr["v_safe"], tr["reason"], held, strict=True
    ):
        assert step.t_s == t
        np.testing.assert_array_equal(step.v_des, v_des)
        np.testing.assert_array_equal(step.sent, v_safe)
        assert (step.intervening, step.hold) == (reason != "pass", bool(h))
    assert r["filter"]["chatter"] == chatter(counted).as_dict()
    assert r["filter"]["chatter"]["eligible_steps"] > 0
    assert r["filter"]["holds_sent"] == int(held.sum()) > 0, r["filter"]
    assert r["setpoints_rejected"] == 0
    by_time = {round(t, 6): target for t, target in sent}
    n_moving = 0
    for t, hold, is_hold, v_safe in zip(tr["t_s"], holds, held, tr["v_safe"], strict=True):
        target = by_time[round(t, 6)]
        if is_hold:
            if np.any(np.asarray(v_safe) != 0.0):
                n_moving += 1
                assert target.type_mask == POSITION_VELOCITY_TYPE_MASK_YAW_RATE == 0x05C0
                np.testing.assert_allclose(target.velocity_ned, v_safe * np.array([1, -1, -1]))
            else:
                assert target.type_mask == POSITION_TYPE_MASK_YAW_RATE == 0x05F8
            assert target.frame == FRAME_LOCAL_NED
            np.testing.assert_allclose(target.position_ned, hold * [1.0, -1.0, -1.0])
            assert target.yaw_rate_radps == 0.0
        else:
            assert target.type_mask == VELOCITY_TYPE_MASK  # velocity + yaw rate
    # AND the flight sent the kinds of hold it was chosen for
    assert (n_moving > 0) is moving_holds, n_moving


def test_scans_are_placed_with_the_estimated_pose():
    # GIVEN the px4-v1.16 pairing (px4-sih estimator) taking off in the wall world
    sim = Simulation(
        load_world("wall"), **shim_vehicle("px4-v1.16"), lidar=vlp16(), seed=4, mavlink=False
    )
    seen = []

    def on_scan(scan):
        # what the autopilot reports at the scan's stamp (the scan is taken in this step)
        reported = sim.vehicle_state().position_ned.copy()
        error = sim.estimator.position_error_ned.copy()
        seen.append((scan, estimated_scan_pose(sim, scan), reported, error))

    sim.on_scan.append(on_scan)
    assert sim.arm().accepted
    assert sim.takeoff(1.5).accepted
    sim.run_for(3.05)  # airborne (on the ground the lidar sees nothing)
    scan, (position, rotation), reported, error = seen[-1]
    assert np.linalg.norm(error) > 0.05  # the seed's error is large enough to see
    # THEN the pose is the estimate the autopilot reports at the stamp (its estimate is
    # refreshed at 250 Hz: at most 4 ms of climb at < 0.5 m/s older), the attitude true
    np.testing.assert_allclose(position, reported, atol=2e-3)
    np.testing.assert_allclose(position, scan.position_ned + error, atol=1e-12)
    np.testing.assert_array_equal(rotation, scan.rotation_body_to_ned)
    # AND the wall's points sit in the estimate's frame: shifted by the error
    est = scan_to_core(scan, pose_ned=(position, rotation))
    true = scan_to_core(scan)
    on_wall = (true[:, 0] > WALL_X_M - 0.02) & (true[:, 0] < WALL_X_M + 0.02)
    assert on_wall.sum() > 100
    np.testing.assert_allclose(est - true, np.broadcast_to(error * [1.0, -1.0, -1.0], est.shape))
