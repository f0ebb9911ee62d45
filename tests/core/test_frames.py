"""Frame conversions NED/FRD <-> core (z-up, FLU): round trips and known cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core import frames

angle = st.floats(-math.pi + 1e-3, math.pi - 1e-3)
pitch = st.floats(-1.5, 1.5)
S = np.diag([1.0, -1.0, -1.0])


def test_vector_known_case_and_batches():
    # GIVEN north 1, east 2, down 3 THEN the core vector is north 1, west -2, up -3
    np.testing.assert_array_equal(frames.ned_to_core_vector([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    batch = np.arange(12.0).reshape(4, 3)
    out = frames.ned_to_core_vector(batch)
    assert out.shape == (4, 3)
    np.testing.assert_array_equal(frames.core_to_ned_vector(out), batch)


@pytest.mark.parametrize("bad", [[1.0, 2.0], [np.nan, 0, 0], np.zeros((0, 3)), np.zeros((2, 2))])
def test_vector_rejects_bad_input(bad):
    with pytest.raises(ValueError, match="v must"):
        frames.ned_to_core_vector(bad)


@settings(max_examples=50, deadline=None)
@given(roll=angle, pit=pitch, yaw=angle)
def test_core_rotation_is_the_ned_rotation_seen_through_the_flip(roll, pit, yaw):
    # GIVEN a PX4 attitude quaternion
    q = frames.ned_euler_to_quaternion(roll, pit, yaw)
    r_ned = frames.quaternion_to_rotation_matrix(q)
    # WHEN it is turned into core Euler angles
    phi, theta, psi = frames.quaternion_ned_to_core_euler(q)
    r_core = frames.core_euler_rotation_matrix(phi, theta, psi)
    # THEN R_core = S R_ned S (both world and body axes flipped by S)
    np.testing.assert_allclose(r_core, S @ r_ned @ S, atol=1e-9)
    # AND the Euler round trip holds
    back = frames.core_euler_to_ned(phi, theta, psi)
    np.testing.assert_allclose(
        frames.wrap_angle_rad(np.array(back) - [roll, pit, yaw]), 0, atol=1e-9
    )


def test_heading_east_is_psi_minus_90_deg():
    # GIVEN PX4 yaw +90 deg (nose east) THEN in the core (y = west) psi = -90 deg
    q = frames.ned_euler_to_quaternion(0.0, 0.0, math.pi / 2)
    phi, theta, psi = frames.quaternion_ned_to_core_euler(q)
    assert psi == pytest.approx(-math.pi / 2)
    assert phi == pytest.approx(0.0, abs=1e-12)
    assert theta == pytest.approx(0.0, abs=1e-12)


def test_nose_down_pitch_tilts_thrust_forward_in_the_core():
    # GIVEN PX4 pitch -0.2 rad (nose down, accelerating north)
    phi, theta, psi = frames.ned_euler_to_core(0.0, -0.2, 0.0)
    # THEN core theta is +0.2 and the thrust axis leans to +x (north) by sin(0.2)
    thrust = frames.core_euler_rotation_matrix(phi, theta, psi) @ [0.0, 0.0, 1.0]
    assert theta == pytest.approx(0.2)
    np.testing.assert_allclose(thrust, (math.sin(0.2), 0.0, math.cos(0.2)), atol=1e-12)
    # AND PX4 roll +0.2 (right side down, accelerating east) leans thrust to -y (east)
    thrust = frames.core_euler_rotation_matrix(*frames.ned_euler_to_core(0.2, 0.0, 0.0)) @ [0, 0, 1]
    np.testing.assert_allclose(thrust, (0.0, -math.sin(0.2), math.cos(0.2)), atol=1e-12)


def test_body_rates():
    assert frames.frd_rates_to_core(0.1, 0.2, 0.3) == (0.1, -0.2, -0.3)
    assert frames.core_rates_to_frd(*frames.frd_rates_to_core(0.1, 0.2, 0.3)) == (0.1, 0.2, 0.3)
    with pytest.raises(ValueError, match="finite"):
        frames.frd_rates_to_core(0.0, math.inf, 0.0)


def test_quaternion_errors():
    with pytest.raises(ValueError, match="zero norm"):
        frames.quaternion_ned_to_core_euler([0, 0, 0, 0])
    with pytest.raises(ValueError, match="q_wxyz"):
        frames.quaternion_ned_to_core_euler([1, 0, 0])
    with pytest.raises(ValueError, match="q_wxyz"):
        frames.quaternion_ned_to_core_euler([np.nan, 0, 0, 0])
    # a non-normalised quaternion is normalised
    assert frames.quaternion_ned_to_core_euler([2, 0, 0, 0]) == pytest.approx((0.0, 0.0, 0.0))


@settings(max_examples=30, deadline=None)
@given(
    v=st.lists(st.floats(-10, 10), min_size=3, max_size=3),
    r=st.floats(-3, 3),
)
def test_command_round_trip(v, r):
    # GIVEN a NED setpoint WHEN it goes to the core and back THEN it is unchanged
    cmd = frames.ned_setpoint_to_core_command(*v, r)
    assert cmd.shape == (4,)
    assert frames.core_command_to_ned_setpoint(cmd) == pytest.approx((*v, r))


def test_command_known_case():
    # GIVEN 1 m/s east, 0.5 m/s down, yawing clockwise (PX4 +) at 0.2 rad/s
    cmd = frames.ned_setpoint_to_core_command(0.0, 1.0, 0.5, 0.2)
    # THEN the core wants -y (west negative), -z (down), negative yaw rate (z up)
    np.testing.assert_array_equal(cmd, [0.0, -1.0, -0.5, -0.2])
    with pytest.raises(ValueError, match="cmd"):
        frames.core_command_to_ned_setpoint([0, 0, np.nan, 0])


def test_body_frame_velocities():
    # GIVEN yaw +90 deg (nose east) and 1 m/s forward in FRD
    q = frames.ned_euler_to_quaternion(0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(
        frames.frd_body_velocity_to_ned([1.0, 0, 0], q), [0, 1, 0], atol=1e-12
    )
    # AND MAV_FRAME_BODY_NED forward at yaw 90 deg is east; right is south
    np.testing.assert_allclose(
        frames.heading_frame_to_ned([1.0, 0, 0], math.pi / 2), [0, 1, 0], atol=1e-12
    )
    np.testing.assert_allclose(
        frames.heading_frame_to_ned([0, 1.0, 0], math.pi / 2), [-1, 0, 0], atol=1e-12
    )
    # AND a ROS cmd_vel left at core heading 0 is +y (west)
    np.testing.assert_allclose(frames.flu_heading_to_core([0, 1.0, 0], 0.0), [0, 1, 0])


def test_odometry_like_kinematics_to_core():
    q = frames.ned_euler_to_quaternion(0.1, -0.2, 0.3)
    pos, vel, eul, rates = frames.ned_kinematics_to_core([1, 2, -3], [4, 5, 6], q, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(pos, [1, -2, 3])
    np.testing.assert_allclose(vel, [4, -5, -6])
    np.testing.assert_allclose(eul, [0.1, 0.2, -0.3], atol=1e-12)
    np.testing.assert_allclose(rates, [0.1, -0.2, -0.3])


def test_odometry_body_frame_velocity():
    # GIVEN nose east (yaw +90 deg) and 2 m/s forward in body FRD
    q = frames.ned_euler_to_quaternion(0.0, 0.0, math.pi / 2)
    _, vel, _, _ = frames.ned_kinematics_to_core(
        [0, 0, 0], [2.0, 0, 0], q, [0, 0, 0], velocity_in_body_frd=True
    )
    # THEN the core velocity is 2 m/s east = -y
    np.testing.assert_allclose(vel, [0, -2.0, 0], atol=1e-12)
