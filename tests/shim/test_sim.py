"""The in-process simulation: hover, velocity flight over MAVLink bytes, truth, lidar, faults."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_shim.lidar import vlp16
from sitl_shim.px4_modes import FlightMode
from sitl_shim.sim import Simulation
from sitl_shim.udp_link import LinkFaults, mavlink_message_id, message_ids
from sitl_shim.worlds import load_world
from tests.shim._shim_helpers import MavClient

m = mavlink


@pytest.fixture(scope="module")
def wall_world():
    return load_world("wall")


def _hovering(sim: Simulation) -> Simulation:
    assert sim.arm().accepted
    assert sim.takeoff().accepted
    sim.run_until(sim.t_s + 6.0)
    return sim


def test_takeoff_then_hover_holds_position(wall_world):
    # GIVEN a vehicle that took off to MIS_TAKEOFF_ALT
    sim = _hovering(Simulation(wall_world, mavlink=False))
    assert sim.mode is FlightMode.HOLD
    # WHEN it holds for 5 s THEN it stays at 2.5 m, still, near where it took off
    sim.run_for(5.0)
    np.testing.assert_allclose(sim.position_ned, [0.0, 0.0, -2.5], atol=0.05)
    np.testing.assert_allclose(sim.velocity_ned, 0.0, atol=0.02)
    assert sim.summary()["collisions"] == 0


def test_velocity_flight_via_mavlink_bytes(wall_world):
    # GIVEN a hovering vehicle driven only through MAVLink frames
    sim = Simulation(wall_world)
    client = MavClient(sim)
    client.run(0.5)
    client.command_long(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    client.command_long(m.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
    client.run(6.0)
    # WHEN it streams 2 m/s north at 20 Hz, switches to offboard and flies for 3 s
    client.run(0.3, setpoint=(2.0, 0.0, 0.0))
    client.command_long(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    x0 = sim.position_ned[0]
    out = client.run(3.0, setpoint=(2.0, 0.0, 0.0))
    # THEN the vehicle flies north towards 2 m/s (PX4-like: ~85 % of a step after 3 s) at
    # constant height, and telemetry says so
    assert client.acks(m.MAV_CMD_DO_SET_MODE, out)[0].result == m.MAV_RESULT_ACCEPTED
    assert sim.mode is FlightMode.OFFBOARD
    assert 1.4 < sim.velocity_ned[0] < 2.2
    assert sim.position_ned[0] - x0 > 3.0
    assert sim.position_ned[2] == pytest.approx(-2.5, abs=0.15)
    local = client.of_type("LOCAL_POSITION_NED", out)[-1]
    assert local.vx == pytest.approx(sim.velocity_ned[0], abs=0.2)
    assert local.x == pytest.approx(sim.position_ned[0], abs=0.2)


def test_body_frame_velocity_follows_the_heading(wall_world):
    # GIVEN a vehicle yawed 90 degrees (heading east)
    sim = Simulation(wall_world, start_yaw_rad=math.pi / 2, mavlink=False)
    _hovering(sim)
    client = MavClient(sim)
    client.run(0.3, setpoint=(1.5, 0.0, 0.0, 0x05C7, 8))
    client.command_long(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    client.run(3.0, setpoint=(1.5, 0.0, 0.0, 0x05C7, 8))
    # THEN forward in BODY_NED means east
    assert 1.0 < sim.velocity_ned[1] < 1.7
    assert abs(sim.velocity_ned[0]) < 0.2


def test_offboard_loss_failsafe_in_flight(wall_world):
    # GIVEN a vehicle flying offboard at 2 m/s north
    sim = _hovering(Simulation(wall_world, mavlink=False))
    sim.set_offboard_velocity([2.0, 0.0, 0.0])
    sim.run_for(0.3)
    assert sim.start_offboard().accepted
    sim.run_for(2.0)
    # WHEN the setpoints stop THEN it stays in offboard until COM_OF_LOSS_T, then holds
    sim.set_offboard_velocity(None)
    last = sim.autopilot._setpoint_times[-1]
    sim.run_until(last + 0.99)
    assert sim.mode is FlightMode.OFFBOARD
    sim.run_until(last + 1.02)
    assert sim.mode is FlightMode.HOLD
    # and Hold brakes the vehicle to a stop without climbing or sinking
    sim.run_for(6.0)
    assert np.linalg.norm(sim.velocity_ned) < 0.1
    assert sim.position_ned[2] == pytest.approx(-2.5, abs=0.2)


def test_flying_into_the_wall_is_a_collision_in_the_truth(wall_world):
    # GIVEN the wall 10 m north WHEN the vehicle flies north at 3 m/s for 6 s
    sim = _hovering(Simulation(wall_world, mavlink=False))
    sim.set_offboard_velocity([3.0, 0.0, 0.0])
    sim.run_for(0.3)
    sim.start_offboard()
    sim.run_for(6.0)
    summary = sim.summary()
    # THEN the truth records a collision (clearance below zero) and violations
    assert summary["collisions"] >= 1
    assert summary["violations"] >= 1
    assert summary["min_clearance_m"] < 0.0
    for key in ("duration_s", "distance_m", "mean_speed_mps", "speed_retention"):
        assert summary[key] is not None
    record = sim.truth_record()
    assert record["collisions"] == summary["collisions"]


def test_standing_on_the_ground_is_not_a_collision(wall_world):
    sim = Simulation(wall_world, mavlink=False)
    sim.run_for(1.0)
    assert sim.summary()["collisions"] == 0
    assert sim.summary()["duration_s"] == 0.0


def test_lidar_scans_at_its_rate_and_sees_the_wall(wall_world):
    # GIVEN a VLP-16 at 10 Hz on a vehicle hovering 10 m south of the wall
    sim = Simulation(wall_world, lidar=vlp16(), mavlink=False)
    scans = []
    sim.on_scan.append(scans.append)
    _hovering(sim)
    n0 = len(scans)
    sim.run_for(1.0)
    # THEN one simulated second carries 10 scans stamped on the simulated clock
    assert len(scans) - n0 == 10
    scan = sim.last_scan
    assert scan is not None
    assert scan.stamp_s == pytest.approx(sim.t_s, abs=0.1)
    pts = scan.points_flu  # the beams nearest the horizon, straight ahead
    ahead = pts[(np.abs(pts[:, 1]) < 0.5) & (np.abs(pts[:, 2]) < 0.3) & (pts[:, 0] > 0)]
    assert ahead.size
    assert ahead[:, 0].min() == pytest.approx(10.0, abs=0.3)  # the wall face, forward (FLU x)


def test_constant_disturbance_is_held_against(wall_world):
    from sitl_shim.disturbance import DisturbanceProfile

    # GIVEN a 1 N push east on a hovering vehicle
    sim = Simulation(
        wall_world, disturbance=DisturbanceProfile.from_spec("constant:0,1,0"), mavlink=False
    )
    _hovering(sim)
    sim.run_for(10.0)
    # THEN position hold keeps it within a metre and it is not running away
    assert abs(sim.position_ned[1]) < 1.0
    assert abs(sim.velocity_ned[1]) < 0.1


def test_simulation_validates_its_options(wall_world):
    with pytest.raises(ValueError, match="physics_rate_hz"):
        Simulation(wall_world, physics_rate_hz=100.0, truth=False)
    with pytest.raises(ValueError, match="estimator_noise"):
        Simulation(wall_world, estimator_noise=(-1.0, 0.0), truth=False)


# ---------------------------------------------------------------- link faults (sans-I/O)


def _frames(n: int) -> list[bytes]:
    mav = m.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for k in range(n):
        msg = m.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3) if k % 2 else None
        if msg is None:
            msg = m.MAVLink_odometry_message(
                0, 1, 12, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [0] * 21, [0] * 21, 0, 0, 0
            )
        out.append(bytes(msg.pack(mav)))
    return out


def test_link_faults_delay_lose_and_drop():
    frames = _frames(1000)
    assert mavlink_message_id(frames[0]) == m.MAVLINK_MSG_ID_ODOMETRY
    assert mavlink_message_id(frames[1]) == m.MAVLINK_MSG_ID_HEARTBEAT
    # Latency: nothing before the delay, everything in order after it
    delayed = LinkFaults(latency_s=0.05)
    for frame in frames[:10]:
        delayed.submit(1.0, frame)
    assert delayed.release(1.049) == []
    assert delayed.release(1.05) == frames[:10]
    # Loss: about the configured fraction, reproducibly for a seed
    lossy = LinkFaults(loss=0.3, seed=4)
    for frame in frames:
        lossy.submit(0.0, frame)
    assert 250 <= lossy.lost <= 350
    assert len(lossy.release(0.0)) == 1000 - lossy.lost
    # Dropped stream: every ODOMETRY frame and nothing else
    dropper = LinkFaults(drop_message_ids=message_ids(["ODOMETRY"]))
    for frame in frames:
        dropper.submit(0.0, frame)
    kept = dropper.release(0.0)
    assert dropper.dropped == 500
    assert all(mavlink_message_id(f) == m.MAVLINK_MSG_ID_HEARTBEAT for f in kept)
    with pytest.raises(ValueError, match="NOT_A_MESSAGE"):
        message_ids(["NOT_A_MESSAGE"])
    with pytest.raises(ValueError, match="loss"):
        LinkFaults(loss=1.5)


def test_in_process_link_faults_delay_and_drop_on_the_simulated_clock():
    # GIVEN a link with 100 ms latency each way and ODOMETRY dropped
    faults_out = LinkFaults(latency_s=0.1, drop_message_ids=message_ids(["ODOMETRY"]))
    faults_in = LinkFaults(latency_s=0.1)
    sim = Simulation(truth=False, mavlink_faults=(faults_out, faults_in))
    client = MavClient(sim)
    out = client.run(1.0)
    kinds = {msg.get_type() for msg in out}
    # THEN no ODOMETRY arrives while the other streams do
    assert "ODOMETRY" not in kinds
    assert "LOCAL_POSITION_NED" in kinds
    # WHEN a command is sent THEN its ACK comes back only after the round trip (~0.2 s)
    client.collect()
    client.command_long(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert not client.acks(m.MAV_CMD_REQUEST_MESSAGE, client.run(0.15))
    assert client.acks(m.MAV_CMD_REQUEST_MESSAGE, client.run(0.1))


def test_sinking_to_the_floor_in_offboard_is_a_violation_and_landing_is_not(wall_world):
    # GIVEN a vehicle that took off (the climb through the lowest 0.45 m, body radius + hard
    # margin, is not a clearance event) and flies offboard
    sim = _hovering(Simulation(wall_world))
    assert sim.summary()["violations"] == 0
    client = MavClient(sim)
    client.run(0.3, setpoint=(0.0, 0.0, 0.5))
    client.command_long(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    # WHEN it descends at 0.5 m/s in offboard until it is 0.3 m above the ground
    while sim.position_ned[2] < -0.3:
        client.run(0.1, setpoint=(0.0, 0.0, 0.5))
    # THEN the floor is inside its hard margin: a violation on the ground truth (not hidden
    # as the landing phase)
    s = sim.summary()
    assert s["violations"] >= 1
    assert s["min_clearance_m"] < 0.2
    # AND once climbed back out, a landing (LAND mode) down to the ground adds none
    while sim.position_ned[2] > -2.0:
        client.run(0.1, setpoint=(0.0, 0.0, -0.5))
    before = sim.summary()["violations"]
    client.command_long(m.MAV_CMD_NAV_LAND, *([math.nan] * 7))
    client.run(12.0)
    assert sim.landed
    assert sim.summary()["violations"] == before


def _floors_below_z(world, points_ned) -> np.ndarray:
    """The z (NED) of the world's surface straight below each point (one scene, one cast)."""
    from sitl_shim._o3d import import_open3d
    from sitl_shim.lidar import build_scene

    o3d = import_open3d()
    p = np.asarray(points_ned, dtype=np.float64)
    rays = np.column_stack([p, np.tile([0.0, 0.0, 1.0], (len(p), 1))]).astype(np.float32)
    hit = build_scene(world).cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return p[:, 2] + hit


@pytest.mark.parametrize("floor", ["higher", "lower"])
def test_a_landing_touches_down_on_the_cave_floor_under_the_vehicle(floor):
    # GIVEN the small cave, whose floor rises and falls about the start's height, and a vehicle
    # hovering 1.2 m over the centre-line point where the floor is highest (or lowest)
    world = load_world("cave-small", seed=1)
    line = world.info["centerline_ned"]
    floors = _floors_below_z(world, line)
    k = int(np.argmin(floors) if floor == "higher" else np.argmax(floors))
    floor_z = float(floors[k])
    assert abs(floor_z - world.start_ned[2]) > 0.25  # the case is real: not the start's plane
    sim = _hovering(Simulation(world, mavlink=False))
    sim.physics.reset([line[k][0], line[k][1], floor_z - 1.2], on_ground=False)
    sim.run_for(0.02)
    # WHEN it lands there
    assert sim.land().accepted
    sim.run_for(6.0)
    # THEN it rests on that floor (neither inside it nor in the air over it), and the descent
    # onto it is a landing, not a clearance event
    assert sim.landed
    assert sim.position_ned[2] == pytest.approx(floor_z, abs=0.01)
    s = sim.summary()
    assert s["collisions"] == 0
    assert s["violations"] == 0
