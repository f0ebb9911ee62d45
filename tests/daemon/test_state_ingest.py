"""State ingest: ODOMETRY -> core state, pose history, time alignment (injected time)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from companion.core import frames
from companion.core import params as core_params
from companion.core.model import PredictionModel
from companion.daemon.state_ingest import PoseHistory, StateIngest, TimeAlignment

IDENTITY_Q = np.array([1.0, 0.0, 0.0, 0.0])


def _ingest() -> StateIngest:
    return StateIngest(PredictionModel(core_params.get_preset(core_params.DEFAULT_PRESET)))


def _odometry(t_s, pos_ned, yaw_rad=0.0, v_body=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0)):
    q = frames.ned_euler_to_quaternion(0.0, 0.0, yaw_rad)
    return mavlink.MAVLink_odometry_message(
        int(t_s * 1e6), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
        *pos_ned, list(q), *v_body, *rates, [0.0] * 21, [0.0] * 21, 0, 0, 100,
    )  # fmt: skip


def test_odometry_becomes_core_state_nwu_flu():
    # GIVEN PX4 at NED (1, 2, -3) yawed 90 deg (facing east), flying 2 m/s forward (body FRD)
    ing = _ingest()
    msg = _odometry(5.0, (1.0, 2.0, -3.0), math.pi / 2, (2.0, 0.0, 0.0), (0.0, 0.0, 0.1))
    # WHEN ingested
    assert ing.on_odometry(msg, local_s=100.0)
    x = ing.state.x
    # THEN the core state is z-up: x north, y west, z up; east velocity -> -y; yaw -> -psi
    np.testing.assert_allclose(x[0:3], [1.0, -2.0, 3.0], atol=1e-9)
    np.testing.assert_allclose(x[3:6], [0.0, -2.0, 0.0], atol=1e-9)
    assert x[8] == pytest.approx(-math.pi / 2)
    assert x[11] == pytest.approx(-0.1)  # r FRD -> -r FLU
    assert ing.state.stamp_s == pytest.approx(5.0)
    assert ing.yaw_ned_rad == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(ing.velocity_ned_mps, [0.0, 2.0, 0.0], atol=1e-9)


def test_nan_odometry_is_rejected_and_counted():
    ing = _ingest()
    assert not ing.on_odometry(_odometry(1.0, (math.nan, 0.0, 0.0)), 1.0)
    assert ing.state is None
    assert ing.counters["state_rejected"] == 1


def test_local_position_plus_attitude_is_the_fallback():
    # GIVEN no ODOMETRY WHEN ATTITUDE then LOCAL_POSITION_NED arrive with close stamps
    ing = _ingest()
    ing.on_attitude(mavlink.MAVLink_attitude_message(1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), 1.0)
    pos = mavlink.MAVLink_local_position_ned_message(1005, 3.0, 0.0, -2.0, 1.0, 0.0, 0.0)
    # THEN a state is built from both
    assert ing.on_local_position(pos, 1.0)
    np.testing.assert_allclose(ing.state.x[0:6], [3.0, 0.0, 2.0, 1.0, 0.0, 0.0], atol=1e-9)
    # WHEN ODOMETRY flows THEN LOCAL_POSITION_NED is ignored for the state
    ing.on_odometry(_odometry(1.01, (5.0, 0.0, -2.0)), 1.01)
    assert not ing.on_local_position(pos, 1.02)


def test_pose_history_interpolates_position_and_attitude():
    # GIVEN poses at t = 0 (origin, yaw 0) and t = 1 (x = 2 m, NED yaw 90 deg)
    h = PoseHistory()
    h.add(0.0, [0.0, 0.0, 0.0], IDENTITY_Q)
    h.add(1.0, [2.0, 0.0, 0.0], frames.ned_euler_to_quaternion(0.0, 0.0, math.pi / 2))
    # WHEN asked for t = 0.5
    p, rot = h.pose_at(0.5)
    # THEN halfway in position and 45 deg of yaw (core psi = -45 deg: NED yaw is clockwise)
    np.testing.assert_allclose(p, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(
        rot, frames.core_euler_rotation_matrix(0, 0, -math.pi / 4), atol=1e-12
    )


def test_pose_history_hold_boundary():
    # GIVEN poses in [1, 2] and a hold of 0.25 s (binary-exact numbers)
    h = PoseHistory(max_hold_s=0.25)
    h.add(1.0, [0.0, 0.0, 0.0], IDENTITY_Q)
    h.add(2.0, [1.0, 0.0, 0.0], IDENTITY_Q)
    # THEN exactly at the hold it is the newest pose; beyond it no pose (reject the cloud)
    np.testing.assert_allclose(h.pose_at(2.25)[0], [1.0, 0.0, 0.0])
    assert h.pose_at(2.25 + 1e-9) is None
    np.testing.assert_allclose(h.pose_at(0.75)[0], [0.0, 0.0, 0.0])
    assert h.pose_at(0.75 - 1e-9) is None
    assert PoseHistory().pose_at(0.0) is None


def test_pose_history_ignores_out_of_order_and_wraps():
    h = PoseHistory(capacity=4)
    for k in range(10):
        h.add(float(k), [float(k), 0.0, 0.0], IDENTITY_Q)
    h.add(3.0, [99.0, 0.0, 0.0], IDENTITY_Q)  # older than the newest: ignored
    assert len(h) == 4
    assert h.newest_stamp_s == 9.0
    np.testing.assert_allclose(h.pose_at(7.5)[0], [7.5, 0.0, 0.0])
    assert h.pose_at(5.0) is None  # fell out of the ring


@given(st.floats(0.0, 1.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0))
def test_interpolated_rotation_is_orthonormal(f, yaw0, yaw1):
    h = PoseHistory()
    h.add(0.0, [0.0, 0.0, 0.0], frames.ned_euler_to_quaternion(0.1, -0.2, yaw0))
    h.add(1.0, [0.0, 0.0, 0.0], frames.ned_euler_to_quaternion(-0.1, 0.3, yaw1))
    _, rot = h.pose_at(f)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(rot) == pytest.approx(1.0)


def test_time_alignment_from_stamps_plus_timesync_latency():
    # GIVEN the vehicle clock = local - 100 s, messages delayed 5 ms, a 10 ms TIMESYNC RTT
    ta = TimeAlignment()
    assert ta.vehicle_now(1000.0) is None
    for k in range(20):
        local = 1000.0 + 0.01 * k
        ta.on_stamp(local - 100.0 - 0.005, local)
    ta.note_request(123)
    assert ta.on_timesync_reply(tc1_ns=50, ts1_ns=123, local_now_ns=123 + 10_000_000)
    # THEN vehicle now = local + max(stamp - arrival) + RTT / 2: the delay is added back
    assert ta.vehicle_now(2000.0) == pytest.approx(2000.0 - 100.0 - 0.005 + 0.005)
    assert ta.source == "stamps+timesync"


def test_time_alignment_ignores_replies_to_other_requests():
    ta = TimeAlignment()
    assert not ta.on_timesync_reply(5, 999, 1000)  # a planner's request, not ours
    ta.note_request(10)
    assert not ta.on_timesync_reply(0, 10, 20)  # tc1 = 0 is a request
    assert ta.on_timesync_reply(1_000_000_000, 10, 30)
    # without stamps the symmetric TIMESYNC offset is used: tc1 - (ts1 + now) / 2
    assert ta.offset_s == pytest.approx((1_000_000_000 - 20) * 1e-9)


def test_time_alignment_follows_a_slower_vehicle_clock():
    # GIVEN a vehicle clock running at 0.8x ours (a lagging simulator)
    ta = TimeAlignment()
    for k in range(300):
        local = 0.01 * k
        ta.on_stamp(0.8 * local, local)
    # THEN vehicle_now tracks it within the stamp window's drift (0.25 s x 0.2)
    assert abs(ta.vehicle_now(2.99) - 0.8 * 2.99) <= 0.25 * 0.2 + 1e-9


def test_autopilot_reboot_restarts_pose_history_and_time_alignment():
    # GIVEN poses up to vehicle t = 100 s
    ing = _ingest()
    for k in range(10):
        ing.on_odometry(_odometry(100.0 + 0.01 * k, (1.0, 0.0, -2.0)), 50.0 + 0.01 * k)
    # WHEN the autopilot reboots (its clock restarts near 0)
    ing.on_odometry(_odometry(0.5, (0.0, 0.0, 0.0)), 51.0)
    # THEN the history holds only the new pose and the clock maps onto the new time base
    assert ing.counters["time_resets"] == 1
    assert len(ing.poses) == 1
    assert ing.poses.pose_at(0.5) is not None
    assert ing.time.vehicle_now(51.0) == pytest.approx(0.5)


# ------------------------------------------------------------------ PX4's velocity integral


def _position_target(t_s, v_sp, a_sp, mask=0x0C07, frame=mavlink.MAV_FRAME_LOCAL_NED):
    """POSITION_TARGET_LOCAL_NED as PX4 streams it (position ignored, yaw rate not sent)."""
    return mavlink.MAVLink_position_target_local_ned_message(
        int(round(t_s * 1000)), frame, mask, 0.0, 0.0, 0.0, *v_sp, *a_sp, 0.0, 0.0
    )


def _flying_north(ing: StateIngest, until_s: float, v_n: float = 1.0) -> None:
    """ODOMETRY at 50 Hz, level, facing north at ``v_n`` m/s (body FRD = NED)."""
    k = 0
    while k * 0.02 <= until_s + 1e-9:
        assert ing.on_odometry(
            _odometry(k * 0.02, (k * 0.02 * v_n, 0.0, -5.0), 0.0, (v_n, 0, 0)), 0
        )
        k += 1


def test_every_state_carries_the_integral_in_the_core_frame():
    # GIVEN a steady 1 m/s north (so y = 0 and e = 0: the integral is PX4's a_sp itself)
    ing = _ingest()
    _flying_north(ing, 1.0)
    # THEN before any POSITION_TARGET_LOCAL_NED the integral is unknown
    assert ing.state.velocity_integral_mps2 is None
    assert ing.state.integral_bound_mps2 == math.inf
    # WHEN PX4 reports its setpoints at the state's stamp, in offboard (no feed-forward)
    msg = _position_target(1.0, (1.0, 0.0, 0.0), (0.8, -0.3, 0.5))
    assert ing.on_position_target(msg, 1.0, feedforward_bound_mps2=0.0)
    # THEN the current state carries it at once, NED (0.8, -0.3, 0.5) -> core (0.8, 0.3, -0.5)
    np.testing.assert_allclose(ing.state.velocity_integral_mps2, [0.8, 0.3, -0.5], atol=1e-6)
    assert 0.0 < ing.state.integral_bound_mps2 < 0.1
    assert ing.counters["position_target"] == 1
    assert ing.integral.counters["reconstructed"] == 1
    # AND the next state holds it, its interval grown by 20 ms of K_i e_max
    _flying_north(ing, 1.02)
    assert ing.state.stamp_s == pytest.approx(1.02)
    np.testing.assert_allclose(ing.state.velocity_integral_mps2, [0.8, 0.3, -0.5], atol=1e-6)
    assert 0.1 < ing.state.integral_bound_mps2 < 0.3


def test_outside_offboard_the_feedforward_bound_widens_the_interval():
    ing = _ingest()
    _flying_north(ing, 1.0)
    # WHEN the target comes with the default bound (PX4's flight tasks feed forward <= 5 m/s^2)
    assert ing.on_position_target(_position_target(1.0, (1.0, 0, 0), (0.8, -0.3, 0.5)), 1.0)
    # THEN the interval is at least that wide
    assert ing.state.integral_bound_mps2 >= 5.0


def test_ignored_fields_leave_their_axes_unknown_and_other_frames_are_rejected():
    ing = _ingest()
    _flying_north(ing, 1.0)
    # GIVEN vz and az marked ignored (PX4 does not control the vertical velocity)
    msg = _position_target(1.0, (1.0, 0.0, 0.0), (0.8, -0.3, 0.5), mask=0x0C07 | 0x20 | 0x100)
    assert ing.on_position_target(msg, 1.0, feedforward_bound_mps2=0.0)
    est = ing.integral_estimate
    # THEN x and y are known, z is not, so the state carries no integral (its bound is inf)
    assert np.all(np.isfinite(est.half_width_mps2[:2]))
    assert math.isinf(est.half_width_mps2[2])
    assert ing.state.velocity_integral_mps2 is None
    # AND a target in another frame, or stamped ahead of everything, is rejected and counted
    body = _position_target(1.02, (1, 0, 0), (0, 0, 0), frame=mavlink.MAV_FRAME_BODY_NED)
    assert not ing.on_position_target(body, 1.0)
    assert not ing.on_position_target(_position_target(99.0, (1, 0, 0), (0, 0, 0)), 1.0)
    assert ing.counters["position_target_rejected"] == 2
    assert ing.integral.counters["rejected_absurd"] == 1


def test_autopilot_reboot_restarts_the_integral_observer():
    ing = _ingest()
    _flying_north(ing, 3.0)
    ing.on_position_target(
        _position_target(3.0, (1, 0, 0), (0.8, 0, 0)), 3.0, feedforward_bound_mps2=0
    )
    assert ing.state.velocity_integral_mps2 is not None
    # WHEN the autopilot's clock restarts near 0 (it rebooted: PX4's integral restarts too)
    assert ing.on_odometry(_odometry(0.1, (0.0, 0.0, 0.0)), 10.0)
    # THEN the integral is unknown again
    assert ing.counters["time_resets"] == 1
    assert ing.integral.counters["resets"] == 1
    assert ing.state.velocity_integral_mps2 is None
