"""The vehicle's inner controller (sitl_shim.control) closed around the truth physics."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from sitl_shim.control import PositionHold, VelocityController
from sitl_shim.pairings import DEFAULT_PAIRING, pairing
from sitl_shim.params import DEFAULT_AIRFRAME, DEFAULT_GAINS, PAPER_GAINS, PX4_ATTITUDE_GAINS
from sitl_shim.physics import QuadrotorPhysics
from sitl_shim.px4_position_control import POSITION_CONTROL_SPECS

DT_S = 0.001
AIR = DEFAULT_AIRFRAME


def _fly(gains, v_des_ned, seconds, *, yaw_rate=0.0, yaw_des=None, force=(0.0, 0.0, 0.0)):
    """Hover at 20 m, then hold v_des for `seconds`; returns physics and a (t, state) log."""
    phys = QuadrotorPhysics(AIR)
    phys.reset(np.array([0.0, 0.0, -20.0]), on_ground=False)
    ctrl = VelocityController(AIR, gains)
    v_des = np.asarray(v_des_ned, dtype=float)
    force = np.asarray(force, dtype=float)
    log = []
    for _ in range(int(round(seconds / DT_S))):
        volts = ctrl.voltages(phys.state, v_des, yaw_rate, yaw_des_rad=yaw_des)
        phys.step(DT_S, volts, force)
        log.append(phys.state)
    return phys, np.array(log)


def _steady_speed_paper(v_cmd_mps: float) -> float:
    """Steady horizontal speed of the integral-free law (19)/(20): level altitude, thrust's
    horizontal part m g tan(K_v e) balances drag (c_lin + c_quad v) v (bisection)."""
    m, g = AIR.mass_kg, AIR.gravity_mps2
    lo, hi = 0.0, v_cmd_mps
    for _ in range(100):
        v = 0.5 * (lo + hi)
        tilt = min(PAPER_GAINS.kp_vxy_rad_per_mps * (v_cmd_mps - v), PAPER_GAINS.tilt_limit_rad())
        net = (
            m * g * math.tan(tilt)
            - (AIR.drag_linear_xy_n_per_mps + AIR.drag_quadratic_n_per_mps2 * v) * v
        )
        lo, hi = (v, hi) if net > 0 else (lo, v)
    return 0.5 * (lo + hi)


def test_default_gains_are_the_default_pairings_px4_attitude_loop():
    # GIVEN the default pairing THEN its gains are the default and PX4's attitude gains
    assert DEFAULT_PAIRING == "px4-v1.16"
    assert pairing(DEFAULT_PAIRING).gains == DEFAULT_GAINS == PX4_ATTITUDE_GAINS
    # AND their attitude clip is PX4's MPC_TILTMAX_AIR default, wider than the paper's
    tiltmax = next(s.default for s in POSITION_CONTROL_SPECS if s.name == "MPC_TILTMAX_AIR")
    assert PX4_ATTITUDE_GAINS.max_tilt_rad == pytest.approx(math.radians(tiltmax))
    assert PX4_ATTITUDE_GAINS.max_tilt_rad > PAPER_GAINS.max_tilt_rad
    # AND the attitude PD (19)-(21) is the paper's
    for name in ("kp_roll_v_per_rad", "kd_roll_v_per_radps", "kp_pitch_v_per_rad"):
        assert getattr(PX4_ATTITUDE_GAINS, name) == getattr(PAPER_GAINS, name)
    assert PX4_ATTITUDE_GAINS.kd_yaw_v_per_radps == PAPER_GAINS.kd_yaw_v_per_radps


def test_controller_is_memoryless():
    # GIVEN a controller that has flown 2 s at 5 m/s north and a fresh one
    phys = QuadrotorPhysics(AIR)
    phys.reset(np.array([0.0, 0.0, -20.0]), on_ground=False)
    flown = VelocityController(AIR, PAPER_GAINS)
    for _ in range(2000):
        phys.step(DT_S, flown.voltages(phys.state, np.array([5.0, 0.0, 0.0])))
    fresh = VelocityController(AIR, PAPER_GAINS)
    # WHEN both are asked to stop from the same state
    # THEN they answer the same voltages, and the flown one brakes (it is not hovering)
    v_flown = flown.voltages(phys.state, np.zeros(3))
    np.testing.assert_array_equal(v_flown, fresh.voltages(phys.state, np.zeros(3)))
    assert np.ptp(v_flown) > 0.1


@pytest.mark.parametrize("axis", [0, 1])
def test_velocity_step_north_and_east_goes_the_right_way_and_settles(axis):
    # GIVEN a hover under the paper's gains
    v_des = np.zeros(3)
    v_des[axis] = 5.0
    # WHEN 5 m/s is commanded north (axis 0) or east (axis 1) for 6 s
    phys, log = _fly(PAPER_GAINS, v_des, 6.0)
    # THEN it accelerates that way, nose down (north) or rolled right (east)
    t1 = 300
    assert log[t1, 3 + axis] > 0.5
    if axis == 0:
        assert log[t1, 7] < -0.05  # pitch nose-down
    else:
        assert log[t1, 6] > 0.05  # roll right-wing-down
    # AND settles at the integral-free steady state, where tilt balances drag
    v_ss = _steady_speed_paper(5.0)
    assert 4.0 < v_ss < 5.0
    assert phys.velocity_ned[axis] == pytest.approx(v_ss, abs=0.02)
    assert abs(phys.velocity_ned[1 - axis]) < 0.02
    assert abs(phys.position_ned[2] + 20.0) < 0.1  # altitude held
    assert np.abs(log[-1000:, 3 + axis] - v_ss).max() < 0.02  # settled


def test_climb_step_goes_up_and_settles():
    # GIVEN a hover; WHEN 1 m/s up (NED v_d = -1) is commanded for 4 s
    phys, log = _fly(PAPER_GAINS, [0.0, 0.0, -1.0], 4.0)
    # THEN it climbs (z_ned decreases) at 1 m/s: the hover term carries the weight, so the
    # vertical law needs no steady error but vertical drag, which is tiny at 1 m/s
    assert phys.position_ned[2] < -22.5
    assert phys.velocity_ned[2] == pytest.approx(-1.0, abs=0.05)
    assert np.abs(log[-1000:, 5] + 1.0).max() < 0.05
    assert np.abs(phys.position_ned[:2]).max() < 0.01


def test_yaw_rate_step_turns_clockwise_for_positive_rate():
    # GIVEN a hover; WHEN +0.5 rad/s yaw rate is commanded (FRD: clockwise seen from above)
    phys, log = _fly(PAPER_GAINS, [0.0, 0.0, 0.0], 2.0, yaw_rate=0.5)
    # THEN yaw grows (north -> east) at close to the commanded rate, and it stays in place
    assert phys.body_rates_frd[2] == pytest.approx(0.5, abs=0.05)
    assert 0.6 < phys.euler_rad[2] < 1.0
    assert np.abs(phys.position_ned - [0.0, 0.0, -20.0]).max() < 0.02


def test_absolute_yaw_target_is_reached_the_short_way():
    # GIVEN a hover at yaw 0; WHEN yaw -1.2 rad is the target
    phys, log = _fly(PAPER_GAINS, [0.0, 0.0, 0.0], 5.0, yaw_des=-1.2)
    # THEN it turns anticlockwise and settles there
    assert log[300, 8] < 0.0
    assert phys.euler_rad[2] == pytest.approx(-1.2, abs=0.01)


def test_velocity_in_heading_frame_after_yaw():
    # GIVEN a vehicle facing east (yaw 90 deg); WHEN 3 m/s north is commanded
    phys = QuadrotorPhysics(AIR)
    phys.reset(np.array([0.0, 0.0, -20.0]), yaw_rad=math.pi / 2, on_ground=False)
    ctrl = VelocityController(AIR, PAPER_GAINS)
    for _ in range(4000):
        phys.step(DT_S, ctrl.voltages(phys.state, np.array([3.0, 0.0, 0.0])))
    # THEN it still goes north (by rolling left), not east
    assert phys.velocity_ned[0] > 2.5
    assert abs(phys.velocity_ned[1]) < 0.05
    assert phys.euler_rad[0] < -0.05


def test_tilt_and_acceleration_limits_hold():
    # GIVEN the paper's cascade with PX4's tilt limit and MPC_ACC_HOR-like 4.9 m/s^2
    gains = replace(PAPER_GAINS, max_tilt_rad=math.radians(45.0), max_accel_xy_mps2=4.9)
    assert gains.tilt_limit_rad() < gains.max_tilt_rad  # the acceleration limit rules
    # WHEN a 5 m/s step is commanded
    _, log = _fly(gains, [5.0, 0.0, 0.0], 3.0)
    # THEN the tilt never exceeds atan(a_max / g) (+ a little inner-loop overshoot)
    tilt = np.arccos(np.cos(log[:, 6]) * np.cos(log[:, 7]))
    assert tilt.max() < gains.tilt_limit_rad() + math.radians(3.0)
    assert tilt.max() > gains.tilt_limit_rad() - math.radians(3.0)
    # AND the horizontal acceleration stays near the limit, not above it
    accel = np.abs(np.diff(log[:, 3])) / DT_S
    assert accel.max() < 1.1 * gains.max_accel_xy_mps2
    assert accel.max() > 0.8 * gains.max_accel_xy_mps2


def test_attitude_voltages_hold_a_commanded_roll():
    # GIVEN the inner loop alone, asked for 10 deg of roll at hover thrust
    phys = QuadrotorPhysics(AIR)
    phys.reset(np.array([0.0, 0.0, -20.0]), on_ground=False)
    ctrl = VelocityController(AIR, PAPER_GAINS)
    for _ in range(1500):
        phys.step(DT_S, ctrl.attitude_voltages(phys.state, math.radians(10.0), 0.0))
    # THEN it holds 10 deg right-wing-down, accelerates east, and u_hover(phi) keeps its height
    assert phys.euler_rad[0] == pytest.approx(math.radians(10.0), abs=math.radians(0.2))
    assert phys.velocity_ned[1] > 1.0
    assert abs(phys.velocity_ned[2]) < 0.05
    with pytest.raises(ValueError, match="finite"):
        ctrl.attitude_voltages(phys.state, math.nan, 0.0)


def test_voltages_stay_in_the_battery_range():
    # GIVEN an absurd command; THEN the controller's voltages stay in [v_min, v_max]
    phys = QuadrotorPhysics(AIR)
    phys.reset(np.array([0.0, 0.0, -20.0]), on_ground=False)
    ctrl = VelocityController(AIR, PAPER_GAINS)
    for _ in range(500):
        volts = ctrl.voltages(phys.state, np.array([50.0, -50.0, -50.0]), 10.0)
        assert volts.min() >= AIR.voltage_min_v
        assert volts.max() <= AIR.voltage_max_v
        phys.step(DT_S, volts)


def test_constant_disturbance_shifts_position_hold_by_the_integral_free_offset():
    # GIVEN position hold on the paper's integral-free law and 1 N pushing north and 1 N down
    gains = PAPER_GAINS
    hold = PositionHold(gains)
    phys = QuadrotorPhysics(AIR)
    target = np.array([0.0, 0.0, -20.0])
    phys.reset(target, on_ground=False)
    ctrl = VelocityController(AIR, gains)
    force = np.array([1.0, 0.0, 1.0])
    # WHEN it holds for 20 s
    for _ in range(20_000):
        v_des = hold.velocity_command(phys.position_ned, target, phys.velocity_ned)
        phys.step(DT_S, ctrl.voltages(phys.state, v_des, 0.0), force)
    # THEN it is not rejected but shifted downwind to where the tilt demand K_v kp (offset)
    # balances the force: (m g + F_d) tan(K_v kp dx) = F_n
    m, g = AIR.mass_kg, AIR.gravity_mps2
    # (the thrust also carries the 1 N downward push, so its vertical part is m g + 1 N)
    dx = math.atan(1.0 / (m * g + 1.0)) / (gains.kp_vxy_rad_per_mps * gains.kp_pos_per_s)
    assert phys.position_ned[0] - target[0] == pytest.approx(dx, rel=0.02)
    # AND vertically the thrust voltage K_vz kp dz supplies the extra 1 N (dF/dV at hover)
    w_h = AIR.hover_motor_speed_radps()
    dv = 1e-4
    df_dv = (
        4
        * AIR.k_f_n_per_radps2
        * (
            AIR.steady_motor_speed_radps(AIR.steady_voltage_v(w_h) + dv) ** 2
            - AIR.steady_motor_speed_radps(AIR.steady_voltage_v(w_h) - dv) ** 2
        )
        / (2 * dv)
    )
    dz = 1.0 / (df_dv * gains.kp_vz_v_per_mps * gains.kp_pos_per_s)
    assert phys.position_ned[2] - target[2] == pytest.approx(dz, rel=0.05)
    assert np.abs(phys.velocity_ned).max() < 1e-3


def test_position_hold_is_a_speed_limited_p_law():
    hold = PositionHold(DEFAULT_GAINS)
    g = DEFAULT_GAINS
    # GIVEN a small error: P law
    v = hold.velocity_command(np.zeros(3), np.array([0.5, -0.2, 0.1]), np.zeros(3))
    assert np.allclose(v, g.kp_pos_per_s * np.array([0.5, -0.2, 0.1]))
    # GIVEN a large error: horizontal speed and climb/descent limits
    v = hold.velocity_command(np.zeros(3), np.array([100.0, 100.0, -100.0]), np.zeros(3))
    assert math.hypot(v[0], v[1]) == pytest.approx(g.max_speed_xy_mps)
    assert v[0] == pytest.approx(v[1])
    assert v[2] == pytest.approx(-g.max_speed_up_mps)
    v = hold.velocity_command(np.zeros(3), np.array([0.0, 0.0, 100.0]), np.zeros(3))
    assert v[2] == pytest.approx(g.max_speed_down_mps)
    with pytest.raises(ValueError, match="target_ned"):
        hold.velocity_command(np.zeros(3), np.array([0.0, math.nan, 0.0]), np.zeros(3))


def test_controller_rejects_bad_input():
    ctrl = VelocityController(AIR, PAPER_GAINS)
    state = np.zeros(16)
    with pytest.raises(ValueError, match="v_des_ned"):
        ctrl.voltages(state, np.array([math.inf, 0.0, 0.0]), 0.0)
    with pytest.raises(ValueError, match="state"):
        ctrl.voltages(np.full(16, math.nan), np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="yaw_rate_des_radps"):
        ctrl.voltages(state, np.zeros(3), math.nan)
    with pytest.raises(ValueError, match="yaw_des_rad"):
        ctrl.voltages(state, np.zeros(3), 0.0, yaw_des_rad=math.nan)
    with pytest.raises(ValueError, match="shape"):
        ctrl.voltages(state[:12], np.zeros(3), 0.0)
