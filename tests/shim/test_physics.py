"""Truth physics of the shim (sitl_shim.physics): the physics, not self-consistency."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_shim.control import VelocityController
from sitl_shim.pairings import PAIRINGS
from sitl_shim.params import (
    DEFAULT_AIRFRAME,
    PAPER_GAINS,
    AirframeParams,
    ControllerGains,
)
from sitl_shim.physics import (
    QuadrotorPhysics,
    _derivative,
    euler_to_quaternion_wxyz,
    rotation_ned_from_frd,
)

DT_S = 0.001
AIR = DEFAULT_AIRFRAME


def _hovering(z_ned_m: float = -10.0) -> QuadrotorPhysics:
    phys = QuadrotorPhysics(AIR)
    phys.reset(np.array([0.0, 0.0, z_ned_m]), on_ground=False)
    return phys


def test_default_airframe_is_a_plausible_450_class_quad():
    # GIVEN the default airframe
    # THEN it hovers near half throttle, has a thrust-to-weight of 3-5 and hovers at ~4-6 krpm
    hover_fraction = AIR.hover_voltage_v() / AIR.voltage_max_v
    assert 0.3 < hover_fraction < 0.6
    assert 3.0 < AIR.thrust_to_weight() < 5.0
    hover_rpm = AIR.hover_motor_speed_radps() * 60.0 / (2.0 * math.pi)
    assert 4000.0 < hover_rpm < 6000.0
    assert AIR.frame_diameter_m == 0.5
    assert AIR.body_radius_m == 0.25


@pytest.mark.parametrize("gains", [p.gains for p in PAIRINGS.values()], ids=list(PAIRINGS))
def test_hover_equilibrium_holds_altitude_and_position_within_mm(gains):
    # GIVEN a hovering vehicle under its velocity controller, commanded to stay still
    phys = _hovering()
    ctrl = VelocityController(AIR, gains)
    start = phys.position_ned
    # WHEN 10 s of simulated time pass
    worst_m = 0.0
    for _ in range(10_000):
        phys.step(DT_S, ctrl.voltages(phys.state, np.zeros(3), 0.0))
        worst_m = max(worst_m, float(np.linalg.norm(phys.position_ned - start)))
    # THEN it has not moved by a millimetre, and it is level
    assert worst_m < 1e-3
    assert np.abs(phys.euler_rad[:2]).max() < 1e-4
    assert not phys.on_ground


def test_free_fall_with_zero_voltage_accelerates_at_g_minus_drag():
    # GIVEN a vehicle in the air with its motors stopped
    state = np.zeros(16)
    state[2] = -200.0
    phys = QuadrotorPhysics(AIR, state=state)
    # WHEN it falls for 2 s with zero voltage
    for _ in range(2000):
        phys.step(DT_S, np.zeros(4))
    # THEN its speed follows m dv/dt = m g - (c_lin + c_quad |v|) v (a plain fine-step reference)
    v_ref = 0.0
    for _ in range(20_000):
        drag = (AIR.drag_linear_z_n_per_mps + AIR.drag_quadratic_n_per_mps2 * v_ref) * v_ref
        v_ref += 1e-4 * (AIR.gravity_mps2 - drag / AIR.mass_kg)
    assert phys.velocity_ned[2] == pytest.approx(v_ref, rel=1e-4)
    # (drag at 14 m/s is about half the weight: a flat-falling quad reaches ~18 m/s)
    assert 0.6 * 2.0 * AIR.gravity_mps2 < phys.velocity_ned[2] < 2.0 * AIR.gravity_mps2
    # AND the first step's acceleration is g (no drag at rest), straight down
    phys2 = QuadrotorPhysics(AIR, state=state)
    phys2.step(DT_S, np.zeros(4))
    assert phys2.acceleration_ned[2] == pytest.approx(AIR.gravity_mps2, rel=1e-3)
    assert np.abs(phys2.acceleration_ned[:2]).max() < 1e-12
    # AND an ideal accelerometer reads zero specific force in free fall
    assert np.abs(phys2.specific_force_frd).max() < 0.02


def test_motor_speed_settles_at_the_steady_state_of_eq16():
    # GIVEN a motor equation (16) and a constant voltage
    state = np.zeros(16)
    state[2] = -1e5  # far from the ground: it will fall, which does not matter here
    phys = QuadrotorPhysics(AIR, state=state)
    volts = 8.0
    # WHEN the motors run for 1 s (~15 time constants)
    for _ in range(1000):
        phys.step(DT_S, np.full(4, volts))
    # THEN each speed solves (V - W/Kv)/(Kv R) = k_t W^2
    w = phys.motor_speeds
    kv, r, kt = AIR.motor_kv_radps_per_v, AIR.motor_resistance_ohm, AIR.k_t_nm_per_radps2
    residual = (volts - w / kv) / (kv * r) - kt * w**2
    assert np.abs(residual).max() < 1e-6
    assert np.allclose(w, AIR.steady_motor_speed_radps(volts))


def test_voltage_saturation_holds_at_the_battery_range():
    # GIVEN motors fed far more than the battery can give, and a negative voltage
    state = np.zeros(16)
    state[2] = -1e5
    high = QuadrotorPhysics(AIR, state=state)
    low = QuadrotorPhysics(AIR, state=state)
    for _ in range(1000):
        high.step(DT_S, np.full(4, 100.0))
        low.step(DT_S, np.full(4, -50.0))
    # THEN the speed is that of voltage_max_v, and the negative voltage acts as voltage_min_v = 0
    w_max = AIR.steady_motor_speed_radps(AIR.voltage_max_v)
    assert np.allclose(high.motor_speeds, w_max, rtol=1e-6)
    assert np.all(high.motor_speeds <= w_max * (1.0 + 1e-9))
    assert np.all(low.motor_speeds == 0.0)


def test_ground_contact_rests_disarmed_without_sinking():
    # GIVEN a vehicle on the ground, motors off
    phys = QuadrotorPhysics(AIR)
    phys.reset(np.array([3.0, -2.0, 0.0]), yaw_rad=0.7, on_ground=True)
    assert phys.on_ground
    # WHEN 5 s pass with zero voltage and with a voltage just short of hover thrust
    for k in range(5000):
        volts = 0.0 if k < 2500 else 0.95 * AIR.hover_voltage_v()
        phys.step(DT_S, np.full(4, volts))
        # THEN it never goes below the ground plane, and does not move
        assert phys.position_ned[2] <= AIR.ground_z_ned_m
    assert phys.on_ground
    assert np.allclose(phys.position_ned, [3.0, -2.0, 0.0])
    assert np.allclose(phys.velocity_ned, 0.0)
    assert phys.euler_rad[2] == pytest.approx(0.7)


def test_ground_contact_lifts_off_when_thrust_exceeds_weight_and_lands_again():
    # GIVEN a vehicle resting on the ground
    phys = QuadrotorPhysics(AIR)
    ctrl = VelocityController(AIR, PAPER_GAINS)
    # WHEN it is commanded to climb at 1 m/s for 3 s
    for _ in range(3000):
        phys.step(DT_S, ctrl.voltages(phys.state, np.array([0.0, 0.0, -1.0]), 0.0))
    # THEN it has left the ground (NED: up is negative z)
    assert not phys.on_ground
    assert phys.position_ned[2] < -1.5
    # WHEN it is commanded down at 1 m/s until well past the ground
    for _ in range(6000):
        phys.step(DT_S, ctrl.voltages(phys.state, np.array([0.0, 0.0, 1.0]), 0.0))
        assert phys.position_ned[2] <= AIR.ground_z_ned_m
    # THEN it sits on the ground, still
    assert phys.position_ned[2] == AIR.ground_z_ned_m
    assert abs(phys.velocity_ned[2]) < 1e-9
    # AND with the motors off it rests
    for _ in range(500):
        phys.step(DT_S, np.zeros(4))
    assert phys.on_ground


def test_thrust_acts_along_minus_body_z_and_mixing_matches_frd_torques():
    # GIVEN a level vehicle and a differential voltage on the left motors (3, 4)
    phys = _hovering()
    base = AIR.hover_voltage_v()
    for _ in range(200):
        phys.step(DT_S, np.array([base, base, base + 0.5, base + 0.5]))
    # THEN it rolls right-wing-down (positive FRD roll) and starts moving east (+y NED)
    assert phys.body_rates_frd[0] > 0.0
    assert phys.euler_rad[0] > 0.0
    phys2 = _hovering()
    for _ in range(200):
        phys2.step(DT_S, np.array([base + 0.5, base, base, base + 0.5]))  # front motors
    # AND more thrust in front pitches nose-up
    assert phys2.euler_rad[1] > 0.0
    phys3 = _hovering()
    for _ in range(200):
        phys3.step(DT_S, np.array([base + 0.5, base, base + 0.5, base]))  # CCW pair 1, 3
    # AND spinning the counter-clockwise pair faster yaws clockwise (positive FRD yaw)
    assert phys3.body_rates_frd[2] > 0.0


def test_hover_reads_like_an_imu_and_state_views_are_safe():
    # GIVEN a vehicle reset to hover
    phys = _hovering(-3.0)
    assert np.allclose(phys.motor_speeds, AIR.hover_motor_speed_radps())
    phys.step(DT_S, np.full(4, AIR.hover_voltage_v()))
    # THEN an ideal accelerometer reads -g along body z, and nothing accelerates
    assert np.allclose(phys.specific_force_frd, [0.0, 0.0, -AIR.gravity_mps2], atol=1e-6)
    assert np.allclose(phys.acceleration_ned, 0.0, atol=1e-6)
    assert np.allclose(phys.quaternion_wxyz, [1.0, 0.0, 0.0, 0.0])
    # AND the state accessors cannot change the vehicle
    phys.state[0] = 99.0
    phys.position_ned[0] = 99.0
    with pytest.raises(ValueError, match="read-only"):
        phys.state_view[0] = 99.0
    assert phys.position_ned[0] == 0.0


def test_quaternion_and_rotation_agree_with_euler_convention():
    # GIVEN some x-y-z Euler angles
    roll, pitch, yaw = 0.3, -0.2, 2.0
    rot = rotation_ned_from_frd(roll, pitch, yaw)
    w, x, y, z = euler_to_quaternion_wxyz(roll, pitch, yaw)
    # THEN the quaternion's rotation matrix is Rz(yaw) Ry(pitch) Rx(roll)
    from_q = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    assert np.allclose(rot, from_q)
    assert np.allclose(rot @ rot.T, np.eye(3))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_inputs_to_step_raise(bad):
    # GIVEN a hovering vehicle
    phys = _hovering()
    before = phys.state
    # WHEN step() gets a NaN/inf voltage, force or step
    with pytest.raises(ValueError, match="voltages_v"):
        phys.step(DT_S, np.array([1.0, bad, 1.0, 1.0]))
    with pytest.raises(ValueError, match="external_force_ned_n"):
        phys.step(DT_S, np.ones(4), np.array([0.0, 0.0, bad]))
    with pytest.raises(ValueError, match="dt_s"):
        phys.step(bad, np.ones(4))
    # THEN the state is untouched
    assert np.array_equal(phys.state, before)


def test_bad_shapes_and_states_raise():
    phys = _hovering()
    with pytest.raises(ValueError, match="shape"):
        phys.step(DT_S, np.ones(3))
    with pytest.raises(ValueError, match="shape"):
        phys.step(DT_S, np.ones(4), np.ones(2))
    with pytest.raises(ValueError, match="dt_s"):
        phys.step(0.0, np.ones(4))
    with pytest.raises(ValueError, match="state"):
        QuadrotorPhysics(AIR, state=np.full(16, math.nan))
    with pytest.raises(ValueError, match="below the ground"):
        phys.reset(np.array([0.0, 0.0, 1.0]), on_ground=False)


def test_parameter_validation_names_field_value_and_range():
    with pytest.raises(ValueError, match=r"AirframeParams\.mass_kg = -1\.0 .*range"):
        AirframeParams(mass_kg=-1.0).validate()
    with pytest.raises(ValueError, match="thrust-to-weight"):
        AirframeParams(mass_kg=20.0).validate()
    with pytest.raises(ValueError, match=r"ControllerGains\.max_tilt_rad"):
        ControllerGains(max_tilt_rad=2.0).validate()
    with pytest.raises(ValueError, match=r"ControllerGains\.kp_vz_v_per_mps = nan"):
        ControllerGains(kp_vz_v_per_mps=math.nan).validate()


# --- the kernel against a slow, obvious reference (rotation matrices, cross products) --------


def _reference_derivative(x, volts, force, air: AirframeParams) -> np.ndarray:
    """dx/dt written the obvious way: per-motor forces at their FRD positions, r x F, the
    Euler-rate map inverted numerically, numpy cross products."""
    lever = air.arm_lever_m
    pos_frd = np.array(
        [[lever, lever, 0.0], [-lever, lever, 0.0], [-lever, -lever, 0.0], [lever, -lever, 0.0]]
    )
    spin_ccw = np.array([1.0, -1.0, 1.0, -1.0])  # 1, 3 counter-clockwise seen from above
    w = x[12:16]
    thrust_each = air.k_f_n_per_radps2 * w**2
    force_frd = np.zeros(3)
    torque_frd = np.zeros(3)
    for i in range(4):
        f_i = np.array([0.0, 0.0, -thrust_each[i]])
        force_frd += f_i
        torque_frd += np.cross(pos_frd[i], f_i)
        # A CCW rotor (angular velocity along -z_FRD) pushes the body the other way: +z_FRD.
        torque_frd[2] += spin_ccw[i] * air.k_t_nm_per_radps2 * w[i] ** 2
    roll, pitch, yaw = x[6:9]
    rot = rotation_ned_from_frd(roll, pitch, yaw)
    vel = x[3:6]
    speed = np.linalg.norm(vel)
    lin = np.array([air.drag_linear_xy_n_per_mps] * 2 + [air.drag_linear_z_n_per_mps])
    drag = -(lin + air.drag_quadratic_n_per_mps2 * speed) * vel
    gravity = np.array([0.0, 0.0, air.mass_kg * air.gravity_mps2])
    acc = (gravity + rot @ force_frd + drag + force) / air.mass_kg
    # omega = E(euler) d(euler)/dt for R = Rz Ry Rx
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    e_map = np.array([[1.0, 0.0, -sp], [0.0, cr, sr * cp], [0.0, -sr, cr * cp]])
    omega = x[9:12]
    euler_rate = np.linalg.solve(e_map, omega)
    inertia = np.diag([air.ixx_kgm2, air.iyy_kgm2, air.izz_kgm2])
    omega_dot = np.linalg.solve(
        inertia,
        torque_frd - np.cross(omega, inertia @ omega) - air.drag_angular_nm_per_radps * omega,
    )
    v = np.clip(volts, air.voltage_min_v, air.voltage_max_v)
    kv, r = air.motor_kv_radps_per_v, air.motor_resistance_ohm
    w_dot = ((v - w / kv) / (kv * r) - air.k_t_nm_per_radps2 * w**2) / air.rotor_inertia_kgm2
    return np.concatenate([vel, acc, euler_rate, omega_dot, w_dot])


@settings(max_examples=80, deadline=None)
@given(
    att=st.lists(st.floats(-1.2, 1.2), min_size=3, max_size=3),
    rates=st.lists(st.floats(-5.0, 5.0), min_size=3, max_size=3),
    vel=st.lists(st.floats(-10.0, 10.0), min_size=3, max_size=3),
    motors=st.lists(st.floats(50.0, 1100.0), min_size=4, max_size=4),
    volts=st.lists(st.floats(-5.0, 20.0), min_size=4, max_size=4),
    force=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
)
def test_kernel_derivative_matches_the_obvious_reference(att, rates, vel, motors, volts, force):
    # GIVEN any flying state, voltages and force
    x = np.zeros(16)
    x[2] = -50.0
    x[3:6], x[6:9], x[9:12], x[12:16] = vel, att, rates, motors
    v = np.clip(np.array(volts), AIR.voltage_min_v, AIR.voltage_max_v)
    # WHEN the kernel's derivative is evaluated
    dx = np.zeros(16)
    _derivative(x, v, np.array(force), AIR.as_array(), False, dx)
    # THEN it equals the reference written with matrices and cross products
    ref = _reference_derivative(x, np.array(volts), np.array(force), AIR)
    assert np.allclose(dx, ref, rtol=1e-9, atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(
    volts=st.lists(st.floats(-100.0, 100.0), min_size=4, max_size=4),
    force=st.lists(st.floats(-20.0, 20.0), min_size=3, max_size=3),
    yaw=st.floats(-10.0, 10.0),
)
def test_any_bounded_input_keeps_the_state_finite_and_motors_in_range(volts, force, yaw):
    # GIVEN a hovering vehicle and arbitrary (even absurd) voltages and forces
    phys = QuadrotorPhysics(AIR)
    phys.reset(np.array([0.0, 0.0, -100.0]), yaw_rad=yaw, on_ground=False)
    w_max = AIR.steady_motor_speed_radps(AIR.voltage_max_v)
    # WHEN it is stepped for 0.3 s
    for _ in range(300):
        phys.step(DT_S, np.array(volts), np.array(force))
    # THEN the state stays finite, motor speeds in [0, w(v_max)], yaw wrapped
    x = phys.state
    assert np.isfinite(x).all()
    assert (x[12:16] >= 0.0).all()
    assert (x[12:16] <= w_max * (1 + 1e-9)).all()
    assert -math.pi <= x[8] <= math.pi
    assert x[2] <= AIR.ground_z_ned_m
