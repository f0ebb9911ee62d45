"""Airframe and controller parameters of the simulated vehicle, with units, ranges and sources.

Frames: the shim works in NED (world) and FRD (body), SI units throughout.

The airframe is a realistic 450-class quadrotor of 0.5 m frame diameter (the paper's size, §IV.F),
on a 4S LiPo with ~920 KV motors and 10" propellers. Where a figure comes from a public reference
its source is given beside the field; where it is derived, the derivation is given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

GRAVITY_MPS2 = 9.80665  # standard gravity (CGPM 1901), the value PX4 uses (CONSTANTS_ONE_G)


def _check_range(owner: str, name: str, value: float, low: float, high: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and low <= value <= high):
        raise ValueError(
            f"{owner}.{name} = {value!r} is outside the accepted range [{low}, {high}]"
        )


@dataclass(frozen=True)
class AirframeParams:
    """Physical constants of the quadrotor (eqs. (13)-(16) of the paper), SI units.

    Defaults, with sources (rpm = rev/min; 1 rpm/V = 2*pi/60 rad/s per V):

    - ``mass_kg`` 1.4 kg: DJI Flame Wheel F450 spec sheet gives a take-off weight of 800-1600 g
      (frame 282 g); 1.4 kg is the frame with four 2212 motors, 10" props, 30 A ESCs, a 4S
      3000-4000 mAh pack (~0.35-0.45 kg), flight controller and a small lidar/companion payload.
    - ``ixx/iyy/izz_kgm2`` 0.018 / 0.018 / 0.032: derived. Four motor+prop+ESC+arm lumps of
      ~0.115 kg at 0.25 m from the centre (frame diameter 0.5 m) give 4*m*(D/(2*sqrt 2))^2 =
      0.0144 about x and y and 4*m*(D/2)^2 = 0.0288 about z; the central hub, battery and payload
      (~0.9 kg in ~0.15 x 0.15 x 0.08 m) add ~0.002-0.004. Same order as the 3DR Iris model
      used by PX4's Gazebo SITL (1.5 kg, 0.029/0.029/0.055 kg m^2, a larger 0.55 m frame).
    - ``frame_diameter_m`` 0.5 (the paper, §IV.F: "the size of the quadrotor is 0.5m in
      diameter"); arm lever for roll/pitch torque l = D/(2*sqrt 2) as in eq. (15).
    - ``body_radius_m`` 0.25: the sphere that bounds the vehicle for clearance (D/2).
    - ``k_f_n_per_radps2`` 1.42e-5 N/(rad/s)^2 and ``k_t_nm_per_radps2`` 2.35e-7 N m/(rad/s)^2:
      from static coefficients of 10x4.5 propellers, C_T ~ 0.11 and C_P ~ 0.045 (UIUC Propeller
      Data Site static tests of 10" x 4.5-4.7" props), with T = C_T rho n^2 d^4 and
      Q = C_P rho n^2 d^5 / (2 pi), n in rev/s, d = 0.254 m, rho = 1.225 kg/m^3 (ISA sea level):
      k_f = C_T rho d^4 / (4 pi^2), k_t = C_P rho d^5 / (8 pi^3).
    - ``motor_kv_radps_per_v`` 96.3: 920 rpm/V (DJI 2212/920KV, the F450's E300/E305 motor).
      In SI units the back-EMF and torque constants are both 1/K_v, which is how eq. (16) uses it.
    - ``motor_resistance_ohm`` 0.30: the effective per-motor circuit. 2212-size 920-980 KV
      motors list ~0.10-0.13 ohm winding resistance; the ESC's MOSFETs and wiring add ~0.02 ohm;
      and the pack's internal resistance (~0.04 ohm for a 4S 3-4 Ah LiPo, ~10 mOhm per cell) is
      shared by four motors, so it acts as ~4 x 0.04 ohm on each. This is also how the pack's
      voltage sag under load enters. With it, hover draws ~5.5 A per motor and full throttle
      ~18 A for ~1.17 kg of thrust at ~8.6 krpm, in line with published 2212/920KV 4S 10x4.5
      thrust tables (about 1.0-1.2 kg per motor).
    - ``rotor_inertia_kgm2`` 4.5e-5 (J_rot + J_prop): derived. A 10" prop of ~13 g is ~0.6 of a
      uniform 0.254 m rod (m d^2 / 12 = 7e-5); the 2212 rotor bell (~25 g at ~14 mm) adds ~5e-6.
      Gives a motor time constant of ~75 ms at hover, typical of 10" props.
    - ``voltage_min_v`` 0.0, ``voltage_max_v`` 14.8: what the ESC can apply, from off to a 4S
      pack's nominal open-circuit 4 x 3.7 V (16.8 V when full); the sag under load comes from
      ``motor_resistance_ohm``.
    - ``drag_linear_xy_n_per_mps`` 0.35, ``drag_linear_z_n_per_mps`` 0.20: rotor (induced)
      drag is roughly linear in airspeed; mass-normalised coefficients of 0.2-0.5 1/s are
      typical of small quadrotors in the rotor-drag literature (e.g. Faessler et al., RA-L 2018).
      PX4's SIH uses a linear SIH_KDV = 1 N/(m/s) for a 1 kg vehicle (an upper bound).
    - ``drag_quadratic_n_per_mps2`` 0.025: body drag 0.5 rho C_d A with C_d ~ 1, A ~ 0.04 m^2.
    - ``drag_angular_nm_per_radps`` 0.002: small rotational damping (PX4 SIH_KDW is 0.025 for a
      larger inertia); keeps an uncontrolled tumble bounded, negligible under control.
    - ``gravity_mps2`` 9.80665; ``ground_z_ned_m`` 0.0: the ground plane (z_ned of the ground).
    """

    mass_kg: float = 1.4
    ixx_kgm2: float = 0.018
    iyy_kgm2: float = 0.018
    izz_kgm2: float = 0.032
    frame_diameter_m: float = 0.5
    body_radius_m: float = 0.25
    k_f_n_per_radps2: float = 1.42e-5
    k_t_nm_per_radps2: float = 2.35e-7
    motor_kv_radps_per_v: float = 920.0 * 2.0 * math.pi / 60.0
    motor_resistance_ohm: float = 0.30
    rotor_inertia_kgm2: float = 4.5e-5
    voltage_min_v: float = 0.0
    voltage_max_v: float = 14.8
    drag_linear_xy_n_per_mps: float = 0.35
    drag_linear_z_n_per_mps: float = 0.20
    drag_quadratic_n_per_mps2: float = 0.025
    drag_angular_nm_per_radps: float = 0.002
    gravity_mps2: float = GRAVITY_MPS2
    ground_z_ned_m: float = 0.0

    _RANGES = {
        "mass_kg": (0.05, 50.0),
        "ixx_kgm2": (1e-5, 10.0),
        "iyy_kgm2": (1e-5, 10.0),
        "izz_kgm2": (1e-5, 10.0),
        "frame_diameter_m": (0.05, 5.0),
        "body_radius_m": (0.02, 5.0),
        "k_f_n_per_radps2": (1e-9, 1e-2),
        "k_t_nm_per_radps2": (1e-11, 1e-3),
        "motor_kv_radps_per_v": (1.0, 10000.0),
        "motor_resistance_ohm": (1e-3, 10.0),
        "rotor_inertia_kgm2": (1e-8, 1e-2),
        "voltage_min_v": (0.0, 100.0),
        "voltage_max_v": (0.1, 100.0),
        "drag_linear_xy_n_per_mps": (0.0, 100.0),
        "drag_linear_z_n_per_mps": (0.0, 100.0),
        "drag_quadratic_n_per_mps2": (0.0, 100.0),
        "drag_angular_nm_per_radps": (0.0, 10.0),
        "gravity_mps2": (0.0, 30.0),
        "ground_z_ned_m": (-1e4, 1e4),
    }

    def validate(self) -> AirframeParams:
        """Raise ValueError naming the field, its value and the accepted range; return self."""
        for f in fields(self):
            low, high = self._RANGES[f.name]
            _check_range("AirframeParams", f.name, getattr(self, f.name), low, high)
        if self.voltage_max_v <= self.voltage_min_v:
            raise ValueError(
                f"AirframeParams.voltage_max_v = {self.voltage_max_v!r} must exceed "
                f"voltage_min_v = {self.voltage_min_v!r}"
            )
        if self.hover_voltage_v() >= self.voltage_max_v:
            raise ValueError(
                f"AirframeParams: hover needs {self.hover_voltage_v():.2f} V per motor, more than "
                f"voltage_max_v = {self.voltage_max_v!r}: the vehicle cannot lift its mass_kg = "
                f"{self.mass_kg!r} (thrust-to-weight must exceed 1)"
            )
        return self

    @property
    def arm_lever_m(self) -> float:
        """Roll/pitch lever l = D / (2 sqrt 2) of eq. (15b), for motors on the diagonals."""
        return self.frame_diameter_m / (2.0 * math.sqrt(2.0))

    def steady_motor_speed_radps(self, voltage_v: float) -> float:
        """Motor speed at which eq. (16) is in equilibrium for a constant voltage."""
        kv, r, kt = self.motor_kv_radps_per_v, self.motor_resistance_ohm, self.k_t_nm_per_radps2
        # (V - W/Kv) / (Kv R) = kt W^2  ->  kt Kv R W^2 + W/Kv - V = 0
        a, b = kt * kv * r, 1.0 / kv
        return (-b + math.sqrt(b * b + 4.0 * a * max(voltage_v, 0.0))) / (2.0 * a)

    def steady_voltage_v(self, motor_speed_radps: float) -> float:
        """Voltage that holds a motor at the given speed, from eq. (16) with dW/dt = 0."""
        w = motor_speed_radps
        kv, r, kt = self.motor_kv_radps_per_v, self.motor_resistance_ohm, self.k_t_nm_per_radps2
        return w / kv + kt * w * w * kv * r

    def hover_motor_speed_radps(self) -> float:
        """Per-motor speed whose thrust, eq. (15a), carries the weight when level."""
        return math.sqrt(self.mass_kg * self.gravity_mps2 / (4.0 * self.k_f_n_per_radps2))

    def hover_voltage_v(self) -> float:
        """Per-motor voltage that holds hover when level (u_hover(0, 0) of eq. (18))."""
        return self.steady_voltage_v(self.hover_motor_speed_radps())

    def max_thrust_n(self) -> float:
        """Total thrust with all motors at voltage_max_v in steady state."""
        w = self.steady_motor_speed_radps(self.voltage_max_v)
        return 4.0 * self.k_f_n_per_radps2 * w * w

    def thrust_to_weight(self) -> float:
        return self.max_thrust_n() / (self.mass_kg * self.gravity_mps2)

    def as_array(self) -> np.ndarray:
        """Packed float64 array for the numba kernels (layout: sitl_shim.physics._P_*)."""
        return np.array(
            [
                self.mass_kg,
                self.ixx_kgm2,
                self.iyy_kgm2,
                self.izz_kgm2,
                self.arm_lever_m,
                self.k_f_n_per_radps2,
                self.k_t_nm_per_radps2,
                self.motor_kv_radps_per_v,
                self.motor_resistance_ohm,
                self.rotor_inertia_kgm2,
                self.voltage_min_v,
                self.voltage_max_v,
                self.drag_linear_xy_n_per_mps,
                self.drag_linear_z_n_per_mps,
                self.drag_quadratic_n_per_mps2,
                self.drag_angular_nm_per_radps,
                self.gravity_mps2,
                self.ground_z_ned_m,
            ],
            dtype=np.float64,
        )


@dataclass(frozen=True)
class ControllerGains:
    """Gains and limits of the vehicle's inner velocity/attitude controller, eqs. (17)-(21).

    Paper symbol -> field (units):

    - K_vz -> ``kp_vz_v_per_mps`` (V per m/s): vertical velocity P gain, eq. (18).
    - K_v -> ``kp_vxy_rad_per_mps`` (rad per m/s): horizontal velocity error to tilt, (19)-(20).
    - K_phi, k_phi -> ``kp_roll_v_per_rad`` (V/rad), ``kd_roll_v_per_radps`` (V per rad/s), (19).
    - K_theta, k_theta -> ``kp_pitch_v_per_rad``, ``kd_pitch_v_per_radps``, eq. (20).
    - k_psi -> ``kd_yaw_v_per_radps`` (V per rad/s), eq. (21).

    The paper prints no numbers; the defaults are tuned on ``DEFAULT_AIRFRAME``: the inner
    attitude loop reaches 90 % of a step in ~0.27 s with < 1 % overshoot (through the ~75 ms motor
    lag), the horizontal velocity pole is g*K_v ~ 2.9 1/s, the vertical one ~3.5 1/s.
    Beyond the paper (what PX4 adds):

    - ``max_tilt_rad``: tilt limit (PX4 MPC_TILTMAX_AIR, default 45 deg).
    - ``max_accel_xy_mps2``: horizontal acceleration limit (PX4 MPC_ACC_HOR, ~4.9 m/s^2 seen in
      data/px4_sih_v1.16_response.csv); the demanded tilt is limited to atan(a_max / g).
    - ``max_yaw_rate_radps``, ``kp_yaw_per_s``: yaw-rate limit (PX4 MPC_YAWRAUTO_MAX) and the P
      gain that turns an absolute yaw target into a yaw rate.
    - ``kp_pos_per_s``, ``max_speed_xy_mps``, ``max_speed_up_mps``, ``max_speed_down_mps``: the
      position-hold P law and its speed limits (PX4 MPC_XY_P, MPC_XY_VEL_MAX-like,
      MPC_Z_VEL_MAX_UP / _DN), used by hold, takeoff and land.
    """

    kp_vz_v_per_mps: float = 1.6
    kp_vxy_rad_per_mps: float = 0.30
    kp_roll_v_per_rad: float = 4.0
    kd_roll_v_per_radps: float = 0.80
    kp_pitch_v_per_rad: float = 4.0
    kd_pitch_v_per_radps: float = 0.80
    kd_yaw_v_per_radps: float = 1.0
    max_tilt_rad: float = math.radians(35.0)
    max_accel_xy_mps2: float = 9.0
    max_yaw_rate_radps: float = math.radians(90.0)
    kp_yaw_per_s: float = 2.0
    kp_pos_per_s: float = 1.0
    max_speed_xy_mps: float = 5.0
    max_speed_up_mps: float = 3.0
    max_speed_down_mps: float = 1.5

    _RANGES = {
        "kp_vz_v_per_mps": (0.0, 100.0),
        "kp_vxy_rad_per_mps": (0.0, 10.0),
        "kp_roll_v_per_rad": (0.0, 1000.0),
        "kd_roll_v_per_radps": (0.0, 100.0),
        "kp_pitch_v_per_rad": (0.0, 1000.0),
        "kd_pitch_v_per_radps": (0.0, 100.0),
        "kd_yaw_v_per_radps": (0.0, 100.0),
        "max_tilt_rad": (0.01, math.radians(80.0)),
        "max_accel_xy_mps2": (0.1, 50.0),
        "max_yaw_rate_radps": (0.01, 20.0),
        "kp_yaw_per_s": (0.0, 100.0),
        "kp_pos_per_s": (0.0, 100.0),
        "max_speed_xy_mps": (0.01, 100.0),
        "max_speed_up_mps": (0.01, 100.0),
        "max_speed_down_mps": (0.01, 100.0),
    }

    def validate(self) -> ControllerGains:
        """Raise ValueError naming the field, its value and the accepted range; return self."""
        for f in fields(self):
            low, high = self._RANGES[f.name]
            _check_range("ControllerGains", f.name, getattr(self, f.name), low, high)
        return self

    def tilt_limit_rad(self, gravity_mps2: float = GRAVITY_MPS2) -> float:
        """The tilt demand limit: the smaller of max_tilt and atan(max_accel_xy / g)."""
        return min(self.max_tilt_rad, math.atan2(self.max_accel_xy_mps2, gravity_mps2))

    def as_array(self) -> np.ndarray:
        """Packed float64 array for the numba kernels (layout: sitl_shim.control._G_*)."""
        return np.array([float(getattr(self, f.name)) for f in fields(self)], dtype=np.float64)


DEFAULT_AIRFRAME = AirframeParams().validate()

# The paper's aggressive cascade (eqs. (17)-(21)), gains tuned on DEFAULT_AIRFRAME.
PAPER_GAINS = ControllerGains().validate()

# The px4-v1.16 pairing's gains (sitl_shim.pairings). PX4's position and velocity control
# (sitl_shim.px4_position_control) replaces the cascade's velocity loop there, so only the inner
# attitude loop of these gains is flown: the paper's attitude PD (19)-(21), tilt clipped at
# PX4's MPC_TILTMAX_AIR default of 45 deg, the yaw-rate limit, and the position-hold P law of
# hold, takeoff and land. Their velocity-loop fields are the paper's; a cascade flown on them
# is the paper's with the 45 deg tilt limit.
PX4_ATTITUDE_GAINS = ControllerGains(max_tilt_rad=math.radians(45.0)).validate()

# The gains of the default pairing (px4-v1.16, sitl_shim.pairings.DEFAULT_PAIRING).
DEFAULT_GAINS = PX4_ATTITUDE_GAINS
