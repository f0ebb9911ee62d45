"""PX4 v1.16's position and velocity loops in the shim (the px4-v1.16 pairing).

The bounds come from the structure of PX4's loop and from the physics of the SIH-like airframe
(linear drag KDV / m = 1 s^-1), not from the recordings; the recordings are matched in
``tests/shim/test_px4_replay.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_shim.autopilot import (
    FRAME_LOCAL_NED,
    BrakeProfile,
    ParamStore,
    PositionTarget,
    TrajectorySetpoint,
    hold_point_distance_m,
)
from sitl_shim.estimator import IDEAL
from sitl_shim.pairings import SIH_AIRFRAME, pairing
from sitl_shim.px4_position_control import (
    GRAVITY_MPS2,
    POSITION_CONTROL_SPECS,
    Px4PositionControl,
    attitude_for_thrust,
)
from sitl_shim.sim import Simulation

NAN3 = (math.nan, math.nan, math.nan)
DRAG_PER_S = SIH_AIRFRAME.drag_linear_xy_n_per_mps / SIH_AIRFRAME.mass_kg


def _params(**overrides) -> ParamStore:
    return ParamStore(overrides, POSITION_CONTROL_SPECS)


def _hovering(params=None, estimator=IDEAL, seed=0) -> Simulation:
    kwargs = pairing("px4-v1.16").simulation_kwargs(estimator)
    sim = Simulation(**kwargs, mavlink=False, truth=False, params=params, seed=seed)
    assert sim.arm().accepted
    sim.takeoff(5.0)
    sim.run_for(8.0)
    return sim


def _fly_velocity(sim: Simulation, v_ned, seconds: float) -> None:
    sim.set_offboard_velocity(v_ned)
    if sim.mode.px4_name != "OFFBOARD":
        sim.run_for(0.1)
        assert sim.start_offboard().accepted
    sim.run_for(seconds)


def test_position_only_setpoint_is_p_times_the_error_capped_at_the_max_speed():
    # GIVEN PX4's position loop (MPC_XY_P 0.95, MPC_XY_VEL_MAX 12)
    ctl = Px4PositionControl(_params())
    sp = TrajectorySetpoint(np.array([3.0, -4.0, -10.0]), np.full(3, np.nan), np.full(3, np.nan))
    out = ctl.update(0.004, [0.0, 0.0, -10.0], [0.0, 0.0, 0.0], 0.0, sp)
    # THEN the velocity setpoint is 0.95 (p_sp - p), with no feed-forward
    assert out.velocity_sp_ned[:2] == pytest.approx([0.95 * 3.0, -0.95 * 4.0])
    # AND far away it is capped at MPC_XY_VEL_MAX along the error
    far = TrajectorySetpoint(
        np.array([300.0, 400.0, -10.0]), np.full(3, np.nan), np.full(3, np.nan)
    )
    out = ctl.update(0.004, [0.0, 0.0, -10.0], [0.0, 0.0, 0.0], 0.0, far)
    assert np.hypot(*out.velocity_sp_ned[:2]) == pytest.approx(12.0)
    assert out.velocity_sp_ned[1] / out.velocity_sp_ned[0] == pytest.approx(4.0 / 3.0)


def test_velocity_only_setpoint_leaves_the_position_uncontrolled():
    ctl = Px4PositionControl(_params())
    out = ctl.update(
        0.004, [1.0, 2.0, -3.0], [0.0, 0.0, 0.0], 0.0, TrajectorySetpoint.velocity([2.0, 0, 0])
    )
    assert np.isnan(out.position_sp_ned).all()
    assert out.velocity_sp_ned == pytest.approx([2.0, 0.0, 0.0])
    # P on the velocity error, in acceleration units (MPC_XY_VEL_P_ACC 1.8)
    assert out.acceleration_sp_ned[0] == pytest.approx(1.8 * 2.0)


def test_thrust_direction_is_tilt_limited_and_the_attitude_points_it():
    # GIVEN an acceleration demand far beyond MPC_TILTMAX_AIR (45 deg)
    ctl = Px4PositionControl(_params())
    out = ctl.update(0.004, [0, 0, -5], [0, 0, 0], 0.0, TrajectorySetpoint.velocity([12.0, 0, 0]))
    t = out.thrust_ned
    tilt = math.atan2(math.hypot(t[0], t[1]), -t[2])
    assert tilt <= math.radians(45.0) + 1e-9
    # AND the attitude target points the thrust: nose down to accelerate north
    roll, pitch = attitude_for_thrust(t, 0.0)
    assert pitch == pytest.approx(-tilt)
    assert roll == pytest.approx(0.0, abs=1e-12)
    # heading east, the same thrust is a roll to the left
    roll, pitch = attitude_for_thrust(t, math.pi / 2)
    assert roll == pytest.approx(-tilt)
    assert pitch == pytest.approx(0.0, abs=1e-9)


def test_integral_carries_the_airframe_drag_at_steady_speed():
    # GIVEN 3 m/s north for 30 s (the integral settles in ~1 / I-gain time constants)
    sim = _hovering()
    _fly_velocity(sim, [3.0, 0.0, 0.0], 30.0)
    # THEN the speed is held and the integral is the drag deceleration (KDV / m) v: PX4 has no
    # drag feed-forward, so only the integral can carry it
    assert sim.velocity_ned[0] == pytest.approx(3.0, abs=0.05)
    assert sim.last_control.velocity_integral_mps2[0] == pytest.approx(DRAG_PER_S * 3.0, rel=0.05)


def test_after_a_brake_to_zero_velocity_the_integral_keeps_commanding_forward():
    # GIVEN 5 m/s held long enough for the integral to carry most of the drag
    sim = _hovering()
    _fly_velocity(sim, [5.0, 0.0, 0.0], 15.0)
    integral0 = sim.last_control.velocity_integral_mps2[0]
    assert integral0 > 0.8 * DRAG_PER_S * 5.0
    x0 = sim.position_ned[0]
    # WHEN the setpoint goes to zero
    _fly_velocity(sim, [0.0, 0.0, 0.0], 3.0)
    # THEN 3 s later PX4 still commands forward acceleration from the stored integral and the
    # vehicle still moves forward: zero velocity is not a stop
    assert sim.last_control.velocity_integral_mps2[0] > 0.3 * integral0
    assert sim.last_control.acceleration_sp_ned[0] > 0.0
    assert sim.velocity_ned[0] > 0.2
    travelled = sim.position_ned[0] - x0
    # a stop at the 45 deg tilt limit (g tan 45 + drag) would take < 5^2 / (2 g) = 1.3 m
    assert travelled > 2.0 * 25.0 / (2.0 * GRAVITY_MPS2)


def test_acceleration_feed_forward_of_the_drag_leaves_the_integral_idle():
    # GIVEN velocity setpoints with acceleration feed-forward = drag per mass * v (accff file)
    sim = _hovering()
    target = PositionTarget(
        FRAME_LOCAL_NED,
        0x0C07,  # velocity + acceleration, no position, no yaw
        velocity_ned=(5.0, 0.0, 0.0),
        acceleration_ned=(DRAG_PER_S * 5.0, 0.0, 0.0),
    )
    sim.set_offboard_target(target)
    sim.run_for(0.1)
    assert sim.start_offboard().accepted
    sim.run_for(8.0)
    assert sim.velocity_ned[0] == pytest.approx(5.0, abs=0.1)
    assert abs(sim.last_control.velocity_integral_mps2[0]) < 0.3
    # AND braking with zero velocity and zero feed-forward then stops within a few metres
    x0 = sim.position_ned[0]
    sim.set_offboard_target(PositionTarget(FRAME_LOCAL_NED, 0x0C07))
    sim.run_for(4.0)
    assert abs(sim.velocity_ned[0]) < 0.3
    assert sim.position_ned[0] - x0 < 4.0


def test_anti_windup_bounds_the_integral_while_saturated():
    # GIVEN a 12 m/s demand that saturates the tilt for seconds
    sim = _hovering()
    _fly_velocity(sim, [12.0, 0.0, 0.0], 3.0)
    # THEN the integral has not wound up beyond what the tilt limit can produce (g tan 45)
    assert sim.last_control.velocity_integral_mps2[0] < GRAVITY_MPS2
    # and the vertical integral is always bounded by g
    assert abs(sim.last_control.velocity_integral_mps2[2]) <= GRAVITY_MPS2


def test_parameters_take_effect_at_once_like_a_param_set():
    # GIVEN no integral gain: the drag is then carried by a steady velocity error
    sim = _hovering(params={"MPC_XY_VEL_I_ACC": 0.0})
    _fly_velocity(sim, [3.0, 0.0, 0.0], 15.0)
    # P alone balances drag at e = KDV/m v / (P + KDV/m): about 1.07 m/s short of 3 m/s
    expected = 3.0 * 1.8 / (1.8 + DRAG_PER_S)
    assert sim.velocity_ned[0] == pytest.approx(expected, abs=0.1)
    sim.autopilot.params.set("MPC_XY_VEL_I_ACC", 0.4)
    sim.run_for(20.0)
    assert sim.velocity_ned[0] == pytest.approx(3.0, abs=0.1)


def test_hold_brakes_along_a_jerk_limited_profile_to_its_end_point():
    # GIVEN 5 m/s, then Hold
    sim = _hovering()
    _fly_velocity(sim, [5.0, 0.0, 0.0], 10.0)
    v0 = float(sim.autopilot.estimate.velocity_ned[0])
    p0 = float(sim.autopilot.estimate.position_ned[0])
    assert sim.hold().accepted
    sim.run_for(0.01)
    hold_x = float(sim.autopilot._hold_target[0])
    # THEN the hold point is PX4's pre-projected stop point, v0 (v0 / 2a + 0.6 s)
    a = 3.0
    assert hold_x - p0 == pytest.approx(v0 * (v0 / (2 * a) + 0.6), rel=0.02)
    # AND the vehicle stops near it, braking gently (PX4 Hold: <= ~3 m/s^2)
    speeds = []
    for _ in range(100):
        sim.run_for(0.1)
        speeds.append(float(sim.velocity_ned[0]))
    decel = -np.diff(speeds) / 0.1
    assert decel.max() < 4.5
    assert abs(sim.position_ned[0] - hold_x) < 1.5


@pytest.mark.parametrize("v0", [0.3, 1.0, 2.25, 5.0])
@pytest.mark.parametrize("to_hold_point", [False, True])
def test_brake_profile_ends_at_rest_with_continuous_speed(v0, to_hold_point):
    length = hold_point_distance_m(v0, 3.0) if to_hold_point else None
    profile = BrakeProfile(v0, 3.0, 4.0, length_m=length)
    if to_hold_point:
        assert profile.length_m == pytest.approx(length)
    elif v0 >= 3.0**2 / 4.0:  # reaches MPC_ACC_HOR: ramp, hold, ramp
        assert profile.length_m == pytest.approx(v0 * v0 / 6.0 + v0 * 3.0 / 8.0, rel=1e-9)
    else:  # too slow to reach it: a triangular deceleration peaking at sqrt(v0 j)
        assert profile.length_m == pytest.approx(v0 * math.sqrt(v0 / 4.0), rel=1e-9)
    t = np.linspace(0.0, profile.duration_s, 2001)
    s, v, a = np.array([profile.at(x) for x in t]).T
    assert v[0] == pytest.approx(v0)
    assert v[-1] == pytest.approx(0.0, abs=1e-9)
    assert a[-1] == pytest.approx(0.0, abs=1e-9)
    assert np.all(np.diff(v) <= 1e-12)  # never speeds up
    assert np.all(a >= -3.0 - 1e-9)  # within MPC_ACC_HOR
    assert np.max(np.abs(np.diff(v))) < 3.0 * profile.duration_s / 2000 + 1e-9
    assert s[-1] == pytest.approx(profile.length_m)
    # the speed integrates to the distance
    assert np.trapezoid(v, t) == pytest.approx(profile.length_m, rel=1e-3)


def test_takeoff_offboard_hold_land_and_disarm_fly_on_the_new_controller():
    # GIVEN the pairing's own (px4-sih) estimator: the autopilot holds its estimate there
    sim = _hovering(estimator=None)
    assert sim.autopilot.estimate.position_ned[2] == pytest.approx(-5.0, abs=0.3)
    _fly_velocity(sim, [0.0, 2.0, 0.0], 3.0)
    assert sim.autopilot.estimate.velocity_ned[1] > 1.5
    assert sim.land().accepted
    sim.run_for(15.0)
    assert sim.landed
    sim.run_for(3.0)
    assert not sim.armed
