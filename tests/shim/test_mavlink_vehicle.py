"""MAVLink round trips with pymavlink, in process on the simulated clock (no sockets).

The ``sim`` and ``shared_sim`` fixtures run every test for the default ``px4-v1.16`` pairing
(PX4 v1.16's position control on the px4-sih estimate) and for ``paper`` (the paper's cascade):
a client must see the same PX4 over MAVLink from both. Where a test checks where the autopilot
holds the vehicle (take-off altitude, home), it reads the position the vehicle reports (its
estimate, as a GCS sees it): PX4 regulates its estimate, and with px4-v1.16 the truth is off it
by the estimator's position error (0.15 m rms per axis; 0.56 m in one take-off with seed 0).
With the paper pairing's exact estimate the two are the same.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from sitl_shim.autopilot import PARAM_SPECS
from sitl_shim.estimator import PX4_SIH
from sitl_shim.mavlink_vehicle import (
    CAPABILITIES,
    EARTH_RADIUS_M,
    PX4_SITL_HOME_LAT_DEG,
    PX4_SITL_HOME_LON_DEG,
    global_to_ned,
    int32_as_param_float,
    ned_to_global,
    param_float_as_int32,
)
from sitl_shim.pairings import pairing
from sitl_shim.px4_modes import FlightMode, decode_custom_mode
from sitl_shim.sim import Simulation
from tests.shim._shim_helpers import GCS_COMPONENT_ID, GCS_SYSTEM_ID, MavClient

m = mavlink


PAIRINGS = ("px4-v1.16", "paper")


@pytest.fixture(scope="module", params=PAIRINGS)
def shared_sim(request):
    """One simulation per pairing for the read-only protocol checks (one costs ~1 s)."""
    sim = Simulation(truth=False, **pairing(request.param).simulation_kwargs())
    sim.run_until(1.0)
    return sim


@pytest.fixture(params=PAIRINGS)
def sim(request):
    return Simulation(truth=False, **pairing(request.param).simulation_kwargs())


@pytest.fixture
def client(sim):
    c = MavClient(sim)
    c.run(1.0)
    return c


def _last_heartbeat_mode(client: MavClient) -> FlightMode | None:
    return decode_custom_mode(client.of_type("HEARTBEAT")[-1].custom_mode)


# ---------------------------------------------------------------- identity and telemetry


def test_heartbeat_is_px4_quadrotor_in_hold(client):
    # GIVEN a freshly booted vehicle WHEN a second passes THEN it sends a PX4 heartbeat
    hb = client.of_type("HEARTBEAT")[-1]
    assert hb.get_srcSystem() == 1
    assert hb.get_srcComponent() == 1
    assert hb.autopilot == m.MAV_AUTOPILOT_PX4
    assert hb.type == m.MAV_TYPE_QUADROTOR
    assert hb.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    assert decode_custom_mode(hb.custom_mode) is FlightMode.HOLD
    assert hb.system_status == m.MAV_STATE_STANDBY


def test_frames_are_mavlink2(shared_sim):
    shared_sim.outgoing_mavlink()
    shared_sim.run_for(0.5)
    frames = shared_sim.outgoing_mavlink()
    assert frames
    assert all(frame[0] == 0xFD for frame in frames)


def test_sys_status_reports_health_and_prearm(client):
    status = client.of_type("SYS_STATUS")[-1]
    needed = (
        m.MAV_SYS_STATUS_SENSOR_3D_GYRO
        | m.MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | m.MAV_SYS_STATUS_SENSOR_3D_MAG
        | m.MAV_SYS_STATUS_SENSOR_GPS
        | m.MAV_SYS_STATUS_PREARM_CHECK
    )
    # THEN everything MAVSDK's health_all_ok and is_armable read is present and healthy
    assert status.onboard_control_sensors_present & needed == needed
    assert status.onboard_control_sensors_health & needed == needed


def test_telemetry_streams_are_all_there(client):
    kinds = {msg.get_type() for msg in client.received}
    for kind in (
        "HEARTBEAT",
        "SYS_STATUS",
        "EXTENDED_SYS_STATE",
        "GLOBAL_POSITION_INT",
        "LOCAL_POSITION_NED",
        "ODOMETRY",
        "ATTITUDE",
        "ATTITUDE_QUATERNION",
        "ALTITUDE",
        "VFR_HUD",
        "BATTERY_STATUS",
        "GPS_RAW_INT",
    ):
        assert kind in kinds, kind
    gps = client.of_type("GPS_RAW_INT")[-1]
    assert gps.fix_type >= 3
    assert gps.satellites_visible >= 8
    landed = client.of_type("EXTENDED_SYS_STATE")[-1]
    assert landed.landed_state == m.MAV_LANDED_STATE_ON_GROUND


def test_global_position_is_px4_sitl_home_with_flat_earth(client):
    # GIVEN the vehicle on the ground at home WHEN it reports its position
    pos = client.of_type("GLOBAL_POSITION_INT")[-1]
    (odo,) = [o for o in client.of_type("ODOMETRY") if o.time_usec // 1000 == pos.time_boot_ms]
    # THEN the global position is the local estimate on PX4 SITL's flat earth around home
    lat, lon, alt = ned_to_global((odo.x, odo.y, odo.z))
    assert abs(pos.lat - round(lat * 1e7)) <= 1  # 1e-7 deg, 1 cm: ODOMETRY's x is a float32
    assert abs(pos.lon - round(lon * 1e7)) <= 1
    assert abs(pos.alt - round(alt * 1000.0)) <= 1
    if client.sim.estimator.is_ideal:
        # AND with an exact estimate that is home itself (px4-v1.16's is off by its error)
        assert pos.lat == round(PX4_SITL_HOME_LAT_DEG * 1e7)
        assert pos.lon == round(PX4_SITL_HOME_LON_DEG * 1e7)
        assert pos.alt == 488000
        assert pos.relative_alt == 0
    lat, lon, alt = ned_to_global((100.0, 50.0, -10.0))
    assert lat - PX4_SITL_HOME_LAT_DEG == pytest.approx(math.degrees(100.0 / EARTH_RADIUS_M))
    assert alt == pytest.approx(498.0)
    back = global_to_ned(lat, lon, alt)
    assert back == pytest.approx([100.0, 50.0, -10.0], abs=1e-6)


def test_home_position_on_request(client):
    # WHEN MAVSDK asks for HOME_POSITION with REQUEST_MESSAGE THEN it gets an ACK and the message
    client.collect()
    client.command_long(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_HOME_POSITION)
    out = client.run(0.01)
    assert client.acks(m.MAV_CMD_REQUEST_MESSAGE, out)[0].result == m.MAV_RESULT_ACCEPTED
    home = client.of_type("HOME_POSITION", out)[0]
    # AND home is where the autopilot set it: its first estimate (PX4 takes the estimate too)
    lat, lon, alt = ned_to_global(client.sim.autopilot.home_ned)
    assert home.latitude == round(lat * 1e7)
    assert home.longitude == round(lon * 1e7)
    assert home.altitude == round(alt * 1000.0)
    if client.sim.estimator.is_ideal:  # with an exact estimate, PX4 SITL's home itself
        assert home.latitude == round(PX4_SITL_HOME_LAT_DEG * 1e7)
        assert home.altitude == 488000


@pytest.mark.parametrize("old_style", [False, True])
def test_autopilot_version_advertises_px4_capabilities(client, old_style):
    client.collect()
    if old_style:
        client.command_long(m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
        command = m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
    else:
        client.command_long(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        command = m.MAV_CMD_REQUEST_MESSAGE
    out = client.run(0.01)
    assert client.acks(command, out)[0].result == m.MAV_RESULT_ACCEPTED
    version = client.of_type("AUTOPILOT_VERSION", out)[0]
    assert version.capabilities == CAPABILITIES
    for cap in (
        m.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
        m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
        m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
        m.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT,
    ):
        assert version.capabilities & cap
    assert version.flight_sw_version >> 24 == 1  # PX4 1.x


# ---------------------------------------------------------------- commands


def test_every_command_gets_an_ack_and_unknown_ones_are_unsupported(client):
    # GIVEN a mix of supported, refused and unknown commands, long and int
    commands = [
        (m.MAV_CMD_SET_MESSAGE_INTERVAL, [m.MAVLINK_MSG_ID_ATTITUDE, 100000]),
        (m.MAV_CMD_NAV_LOITER_UNLIM, []),
        (m.MAV_CMD_DO_SET_MODE, [1, 6, 0]),  # offboard without setpoints: refused
        (m.MAV_CMD_PREFLIGHT_CALIBRATION, [0, 0, 0, 0, 1]),
        (m.MAV_CMD_DO_FENCE_ENABLE, [1]),
        (31999, []),
    ]
    client.collect()
    for command, params in commands:
        client.command_long(command, *params)
    client.command_int(m.MAV_CMD_DO_REPOSITION, -1, 0, 0, math.nan, 473977420, 85455940, 500.0)
    out = client.run(0.02)
    # THEN each one is acknowledged exactly once, to the sender
    for command, _ in [*commands, (m.MAV_CMD_DO_REPOSITION, [])]:
        acks = client.acks(command, out)
        assert len(acks) == 1, command
        assert acks[0].target_system == GCS_SYSTEM_ID
        assert acks[0].target_component == GCS_COMPONENT_ID
    assert client.acks(m.MAV_CMD_SET_MESSAGE_INTERVAL, out)[0].result == m.MAV_RESULT_ACCEPTED
    assert client.acks(m.MAV_CMD_DO_SET_MODE, out)[0].result == m.MAV_RESULT_TEMPORARILY_REJECTED
    for command in (m.MAV_CMD_PREFLIGHT_CALIBRATION, 31999, m.MAV_CMD_DO_REPOSITION):
        assert client.acks(command, out)[0].result == m.MAV_RESULT_UNSUPPORTED


def test_commands_for_another_system_are_not_answered(client):
    client.collect()
    client.command_long(m.MAV_CMD_COMPONENT_ARM_DISARM, 1, target_system=42)
    out = client.run(0.02)
    assert not client.acks(m.MAV_CMD_COMPONENT_ARM_DISARM, out)
    assert not client.sim.armed


def test_arm_takeoff_land_through_commands(client):
    client.command_long(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    client.command_long(m.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
    out = client.run(0.05)
    assert client.acks(m.MAV_CMD_COMPONENT_ARM_DISARM, out)[0].result == m.MAV_RESULT_ACCEPTED
    assert client.acks(m.MAV_CMD_NAV_TAKEOFF, out)[0].result == m.MAV_RESULT_ACCEPTED
    client.run(1.2)
    assert _last_heartbeat_mode(client) is FlightMode.TAKEOFF
    assert client.of_type("HEARTBEAT")[-1].base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    client.run(5.0)
    assert _last_heartbeat_mode(client) is FlightMode.HOLD
    assert client.of_type("LOCAL_POSITION_NED")[-1].z == pytest.approx(-2.5, abs=0.1)
    assert client.of_type("EXTENDED_SYS_STATE")[-1].landed_state == m.MAV_LANDED_STATE_IN_AIR
    client.command_long(m.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan)
    client.run(10.0)
    assert not client.of_type("HEARTBEAT")[-1].base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    texts = [t.text for t in client.of_type("STATUSTEXT")]
    assert any("Disarmed by landing" in t for t in texts)


def test_takeoff_altitude_in_amsl(client):
    client.command_long(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    client.command_long(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 492.0)
    client.run(8.0)
    assert client.of_type("LOCAL_POSITION_NED")[-1].z == pytest.approx(-4.0, abs=0.15)


# ---------------------------------------------------------------- parameters


def test_param_request_list_sends_every_parameter_once(client):
    # (px4-v1.16 has PX4 v1.16's position-control and SIH's airframe parameters besides)
    names = client.sim.autopilot.params.names()
    client.collect()
    client.send(m.MAVLink_param_request_list_message(1, 1))
    out = client.run(0.02)
    values = client.of_type("PARAM_VALUE", out)
    assert len(values) == len(names)
    assert sorted(v.param_index for v in values) == list(range(len(names)))
    assert all(v.param_count == len(names) for v in values)
    by_name = {v.param_id: v for v in values}
    assert set(by_name) == set(names)
    assert {spec.name for spec in PARAM_SPECS} <= set(by_name)
    assert by_name["MIS_TAKEOFF_ALT"].param_value == pytest.approx(2.5)
    assert by_name["MIS_TAKEOFF_ALT"].param_type == m.MAV_PARAM_TYPE_REAL32
    act = by_name["COM_OBL_RC_ACT"]
    assert act.param_type == m.MAV_PARAM_TYPE_INT32
    assert param_float_as_int32(act.param_value) == 0  # PX4's byte-wise int32 encoding


def test_param_read_by_name_and_index_and_set(client):
    sim = client.sim
    client.collect()
    client.send(m.MAVLink_param_request_read_message(1, 1, b"COM_OF_LOSS_T", -1))
    client.send(m.MAVLink_param_request_read_message(1, 1, b"", 0))
    client.send(m.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1))
    out = client.run(0.02)
    values = client.of_type("PARAM_VALUE", out)
    assert [v.param_id for v in values] == ["COM_OF_LOSS_T", PARAM_SPECS[0].name]
    # WHEN a float and an int32 parameter are set THEN the answer carries the new values
    client.send(m.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 0.5, m.MAV_PARAM_TYPE_REAL32))
    client.send(
        m.MAVLink_param_set_message(
            1, 1, b"COM_OBL_RC_ACT", int32_as_param_float(4), m.MAV_PARAM_TYPE_INT32
        )
    )
    out = client.run(0.02)
    values = {v.param_id: v for v in client.of_type("PARAM_VALUE", out)}
    assert values["COM_OF_LOSS_T"].param_value == pytest.approx(0.5)
    assert param_float_as_int32(values["COM_OBL_RC_ACT"].param_value) == 4
    assert sim.autopilot.params["COM_OF_LOSS_T"] == pytest.approx(0.5)
    assert sim.autopilot.params["COM_OBL_RC_ACT"] == 4
    # WHEN a value is out of range THEN it is refused: the answer repeats the current value
    client.send(m.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_MAX", 500.0, 9))
    out = client.run(0.02)
    assert client.of_type("PARAM_VALUE", out)[0].param_value == pytest.approx(12.0)
    assert client.of_type("STATUSTEXT", out)


# ---------------------------------------------------------------- rates and time


def _count(client: MavClient, kind: str, seconds: float) -> int:
    client.collect()
    return len(client.of_type(kind, client.run(seconds)))


def test_set_message_interval_changes_the_observed_rate(client):
    # GIVEN ODOMETRY at its default 50 Hz
    assert _count(client, "ODOMETRY", 2.0) == pytest.approx(100, abs=2)
    # WHEN its interval is set to 100 ms THEN 2 s of simulated time carry 20 of them
    client.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ODOMETRY, 100000)
    assert _count(client, "ODOMETRY", 2.0) == pytest.approx(20, abs=1)
    # WHEN it is set to -1 THEN it stops; WHEN 0 THEN the default comes back
    client.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ODOMETRY, -1)
    assert _count(client, "ODOMETRY", 1.0) == 0
    client.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ODOMETRY, 0)
    assert _count(client, "ODOMETRY", 1.0) == pytest.approx(50, abs=2)
    # An unknown message cannot be streamed
    client.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_DEBUG_VECT, 1000)
    out = client.run(0.01)
    assert client.acks(m.MAV_CMD_SET_MESSAGE_INTERVAL, out)[0].result == m.MAV_RESULT_UNSUPPORTED


def test_timesync_request_is_answered_with_our_time(client):
    client.collect()
    client.send(m.MAVLink_timesync_message(0, 123456789))
    t_ns = round(client.sim.t_s * 1e9)
    client.send(m.MAVLink_timesync_message(5, 42))  # someone's reply: not answered
    out = client.run(0.01)
    replies = client.of_type("TIMESYNC", out)
    assert len(replies) == 1
    assert replies[0].ts1 == 123456789
    assert replies[0].tc1 == t_ns


# ---------------------------------------------------------------- offboard through MAVLink


def test_offboard_mode_in_heartbeat_and_refused_attitude_setpoints(client):
    client.command_long(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    client.command_long(m.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
    client.run(6.0)
    client.run(0.5, setpoint=(0.0, 0.0, 0.0))
    client.command_long(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    out = client.run(1.5, setpoint=(1.0, 0.0, 0.0))
    assert client.acks(m.MAV_CMD_DO_SET_MODE, out)[0].result == m.MAV_RESULT_ACCEPTED
    assert _last_heartbeat_mode(client) is FlightMode.OFFBOARD
    # WHEN attitude setpoints arrive THEN they are ignored, counted, and a STATUSTEXT says so once
    for _ in range(3):
        client.send(m.MAVLink_set_attitude_target_message(0, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.5))
    out = client.run(0.1, setpoint=(1.0, 0.0, 0.0))
    assert client.sim.mavlink.counters.unsupported_setpoints == 3
    texts = [t.text for t in client.of_type("STATUSTEXT", out)]
    assert sum("SET_ATTITUDE_TARGET" in t for t in texts) == 1


def test_manual_control_enables_position_mode(client):
    client.command_long(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    client.command_long(m.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
    client.run(6.0)
    client.send(m.MAVLink_manual_control_message(1, 0, 0, 500, 0, 0))
    client.command_long(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3, 0)
    out = client.run(0.05)
    assert client.acks(m.MAV_CMD_DO_SET_MODE, out)[0].result == m.MAV_RESULT_ACCEPTED
    x0 = client.sim.position_ned[0]
    for _ in range(40):  # forward stick at 20 Hz for 2 s
        client.send(m.MAVLink_manual_control_message(1, 600, 0, 500, 0, 0))
        client.run(0.05)
    assert client.sim.position_ned[0] > x0 + 1.0
    assert _last_heartbeat_mode(client) is FlightMode.POSCTL


# ---------------------------------------------------------------- bad input


def _valid_frame(client: MavClient) -> bytes:
    return client.encode(m.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1))


def test_truncated_and_corrupted_frames_are_counted_and_dropped(client):
    vehicle = client.sim.mavlink
    frame = _valid_frame(client)
    corrupted = bytearray(frame)
    corrupted[-1] ^= 0xFF  # bad CRC
    wrong_length = bytearray(frame)
    wrong_length[1] = 200  # payload length that is not there
    for data in (frame[:7], bytes(corrupted), bytes(wrong_length), b"\x00" * 300):
        client.send_bytes(data)
    client.collect()
    assert vehicle.counters.bad_data > 0
    # THEN the next datagram is parsed afresh, and noise before a frame is skipped
    client.send_bytes(_valid_frame(client))
    client.send_bytes(b"\x00\x11\x22" + _valid_frame(client))
    out = client.run(0.02)
    names = [v.param_id for v in client.of_type("PARAM_VALUE", out)]
    assert names == ["MIS_TAKEOFF_ALT", "MIS_TAKEOFF_ALT"]


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.binary(min_size=0, max_size=400))
def test_garbage_bytes_never_crash(shared_sim, data):
    # GIVEN any bytes WHEN they arrive THEN nothing raises and the vehicle keeps running
    shared_sim.handle_mavlink(data)
    shared_sim.run_for(0.002)
    assert shared_sim.autopilot.estimate is not None


def test_nan_setpoint_fields_are_rejected_and_counted(client):
    vehicle = client.sim.mavlink
    for values in ((math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (0.0, 0.0, -math.inf)):
        client.velocity_setpoint(*values)
    client.velocity_setpoint(0.0, 0.0, 0.0, mask=0x09C7, yaw=math.nan)
    client.run(0.01)
    assert vehicle.counters.setpoints_rejected == 4
    assert vehicle.counters.setpoints_accepted == 0
    assert not client.sim.autopilot.offboard_available(client.sim.t_s)
    # A NaN in an ignored field is fine (the mask says to ignore it)
    client.velocity_setpoint(1.0, 0.0, 0.0, x=math.nan)
    client.run(0.01)
    assert vehicle.counters.setpoints_accepted == 1


def test_odometry_reports_the_estimator_noise_covariance():
    # GIVEN a simulation with estimator noise of 0.3 m and 0.1 m/s
    sim = Simulation(truth=False, estimator_noise=(0.3, 0.1))
    client = MavClient(sim)
    odo = client.of_type("ODOMETRY", client.run(0.5))[-1]
    # THEN ODOMETRY's covariance diagonal says so, in LOCAL_NED / BODY_FRD as PX4 sends it
    assert odo.frame_id == m.MAV_FRAME_LOCAL_NED
    assert odo.child_frame_id == m.MAV_FRAME_BODY_FRD
    assert [odo.pose_covariance[i] for i in (0, 6, 11)] == pytest.approx([0.09] * 3, rel=1e-5)
    assert [odo.velocity_covariance[i] for i in (0, 6, 11)] == pytest.approx([0.01] * 3, rel=1e-5)
    # and the reported position differs from the truth by an estimator-like error
    assert abs(odo.x - sim.position_ned[0]) < 2.0


def test_px4_v116_odometry_reports_the_px4_sih_estimators_covariance():
    # GIVEN the px4-v1.16 pairing, whose estimator is PX4 EKF2's on SIH (per axis)
    sim = Simulation(truth=False, **pairing("px4-v1.16").simulation_kwargs())
    client = MavClient(sim)
    odo = client.of_type("ODOMETRY", client.run(0.5))[-1]
    # THEN ODOMETRY's covariance diagonal is its sigmas squared: position per NED axis,
    # velocity per body FRD axis (the child frame)
    pos_var = [s * s for s in PX4_SIH.position_std_m]
    vel_var = [s * s for s in PX4_SIH.velocity_std_mps]
    assert [odo.pose_covariance[i] for i in (0, 6, 11)] == pytest.approx(pos_var, rel=1e-5)
    assert [odo.velocity_covariance[i] for i in (0, 6, 11)] == pytest.approx(vel_var, rel=1e-5)
    # AND the reported position is the estimate, not the truth
    assert odo.x != pytest.approx(sim.position_ned[0], abs=1e-6)


def test_position_target_local_ned_reports_the_position_controllers_setpoint(client):
    # GIVEN a vehicle flying north at 2 m/s in offboard for 20 s (3 times the slow time
    # constant of PX4's velocity PI on SIH's drag, ~6.7 s: the integral has settled)
    client.command_long(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    client.command_long(m.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
    client.run(6.0)
    client.run(0.3, setpoint=(2.0, 0.0, 0.0))
    client.command_long(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    out = client.run(20.0, setpoint=(2.0, 0.0, 0.0))
    # THEN POSITION_TARGET_LOCAL_NED streams the velocity setpoint, position ignored
    target = client.of_type("POSITION_TARGET_LOCAL_NED", out)[-1]
    assert target.coordinate_frame == m.MAV_FRAME_LOCAL_NED
    assert (target.vx, target.vy, target.vz) == pytest.approx((2.0, 0.0, 0.0), abs=1e-6)
    assert target.type_mask & 0b111 == 0b111
    if client.sim.px4_control is None:
        # the cascade has no acceleration setpoint: ignored
        assert target.type_mask & 0b111000000 == 0b111000000
    else:
        # PX4 v1.16's velocity PID's output: at a steady 2 m/s its integral carries SIH's
        # drag (SIH_KDV / mass = 1 s^-1, so 2 m/s^2 forward), with no drag feed-forward
        assert target.type_mask & 0b111000000 == 0
        assert target.afx == pytest.approx(2.0, abs=0.5)
        integral = client.sim.last_control.velocity_integral_mps2
        assert integral[0] == pytest.approx(2.0, abs=0.5)


def test_return_to_launch_flies_home_and_lands(client):
    # GIVEN a vehicle hovering 6 m north of home
    sim = client.sim
    client.command_long(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    client.command_long(m.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
    client.run(6.0)
    client.run(0.3, setpoint=(2.0, 0.0, 0.0))
    client.command_long(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    client.run(4.0, setpoint=(2.0, 0.0, 0.0))
    assert sim.position_ned[0] > 4.0
    # WHEN RTL is commanded THEN it returns over home, lands there and disarms
    client.command_long(m.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    out = client.run(0.05)
    assert client.acks(m.MAV_CMD_NAV_RETURN_TO_LAUNCH, out)[0].result == m.MAV_RESULT_ACCEPTED
    assert _last_heartbeat_mode(client) in (FlightMode.RTL, FlightMode.OFFBOARD)
    client.run(25.0)
    assert abs(sim.position_ned[0]) < 0.5
    assert not sim.armed


def test_request_message_for_something_we_do_not_have_is_unsupported(client):
    client.collect()
    client.command_long(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_CAMERA_INFORMATION)
    client.command_long(m.MAV_CMD_REQUEST_MESSAGE, math.nan)
    out = client.run(0.01)
    results = [a.result for a in client.acks(m.MAV_CMD_REQUEST_MESSAGE, out)]
    assert results == [m.MAV_RESULT_UNSUPPORTED, m.MAV_RESULT_DENIED]


def test_legacy_set_mode_message_switches_mode_like_mavros_does(client):
    # GIVEN a hovering vehicle WHEN a SET_MODE message asks for AUTO.LAND (MAVROS' set_mode)
    client.command_long(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    client.command_long(m.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
    client.run(6.0)
    client.send(
        m.MAVLink_set_mode_message(
            1, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, FlightMode.LAND.custom_mode
        )
    )
    out = client.run(0.1)
    # THEN it is acknowledged as DO_SET_MODE and the heartbeat reports AUTO.LAND
    assert client.acks(m.MAV_CMD_DO_SET_MODE, out)[0].result == m.MAV_RESULT_ACCEPTED
    assert client.sim.mode is FlightMode.LAND


_ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=32)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    command=st.sampled_from(
        [
            m.MAV_CMD_COMPONENT_ARM_DISARM,
            m.MAV_CMD_NAV_TAKEOFF,
            m.MAV_CMD_NAV_LAND,
            m.MAV_CMD_DO_SET_MODE,
            m.MAV_CMD_SET_MESSAGE_INTERVAL,
            m.MAV_CMD_REQUEST_MESSAGE,
            m.MAV_CMD_DO_SET_HOME,
            m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
            4242,
        ]
    ),
    params=st.lists(_ANY_FLOAT, min_size=7, max_size=7),
    setpoint=st.lists(_ANY_FLOAT, min_size=11, max_size=11),
    mask=st.integers(0, 0xFFFF),
    frame=st.integers(0, 21),
)
def test_well_formed_frames_with_wild_values_never_raise(
    shared_sim, command, params, setpoint, mask, frame
):
    # GIVEN valid frames whose fields hold NaN, inf, huge values and odd masks and frames
    client = MavClient(shared_sim)
    vehicle = shared_sim.mavlink
    errors = vehicle.counters.errors
    client.command_long(command, *params)
    client.send(m.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *setpoint))
    client.send(m.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_MAX", params[0], 9))
    client.send(m.MAVLink_manual_control_message(1, 0, 0, 500, 0, 0))
    shared_sim.run_for(0.004)
    # THEN every handler copes (nothing escapes as an error) and each command is answered
    assert vehicle.counters.errors == errors
    acks = [
        msg
        for frame_bytes in shared_sim.outgoing_mavlink()
        for msg in (client.parser.parse_buffer(frame_bytes) or [])
        if msg.get_type() == "COMMAND_ACK" and msg.command == command
    ]
    assert len(acks) == 1
    assert shared_sim.autopilot.params["MPC_XY_VEL_MAX"] <= 20.0
