"""The vehicle's own inner controller: velocity -> attitude -> motor voltages, eqs. (17)-(21).

Written for the shim's NED/FRD formulation (see sitl_shim.physics). The paper's printed law has
three sign problems against its own mixing (15b); this module resolves them so that each input
drives the torque it names:

1. Roll column of eq. (17): printed as -u_phi on all four motors, which produces no roll torque
   at all. Following row 1 of (15b) (motors 1, 2 on one side, 3, 4 on the other) the roll column
   must be (-, -, +, +). In FRD, with the motor layout of sitl_shim.physics, the mixing is

       V1 = u_z - u_phi + u_theta + u_psi
       V2 = u_z - u_phi - u_theta - u_psi
       V3 = u_z + u_phi - u_theta + u_psi
       V4 = u_z + u_phi + u_theta - u_psi

   (each column equals the corresponding row of the FRD torque mixing, so u_phi > 0 rolls
   right-wing-down, u_theta > 0 pitches nose-up, u_psi > 0 yaws clockwise seen from above).
2. Eq. (19): in the paper's z-up frame R e_z ~ (theta, -phi, 1) for small angles, so a positive
   y velocity error needs a negative roll; the printed phi_des = +K_v (v_y,des - v_y) drives the
   velocity error up. Here, in the yaw-aligned FRD frame, a rightward error needs roll > 0 and a
   forward error needs pitch < 0 (nose down): phi_des = +K_v e_right, theta_des = -K_v e_fwd.
3. Eq. (21): with (15b)'s yaw row, u_psi > 0 increases the yaw rate, so the printed
   u_psi = -k_psi (w_z,des - w_z) is positive feedback. Here u_psi = +k_psi (r_des - r).

Also beyond the paper: the velocity error is rotated into the heading frame (the paper's law
holds at yaw = 0 only); u_hover(phi, theta) of eq. (18) is the steady voltage of eq. (16) for
thrust m g / (cos phi cos theta); the vertical law is u_z = K_vz (v_d - v_d,des) + u_hover (more
thrust when the vehicle sinks faster than asked); the tilt demand is limited to
min(max_tilt, atan(max_accel_xy / g)) - PX4's horizontal acceleration limit at hover thrust.
The output is clipped to the battery range like an ESC command. The law is memoryless: the
voltages depend on the state and the setpoint only.

Constant disturbances: the paper's law is integral-free, so under a constant force F it does
not reject it. Fed a zero velocity it drifts at the speed where the tilt K_v e balances F (and
drag); under PositionHold it settles displaced downwind by atan(F_h / (m g + F_d)) / (K_v kp_pos)
horizontally and by F_d / (dF/dV K_vz kp_pos) vertically. PX4's velocity PID, which integrates
the error on all three axes, is ``sitl_shim.px4_position_control`` (the px4-v1.16 pairing).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sitl_shim.params import DEFAULT_AIRFRAME, DEFAULT_GAINS, AirframeParams, ControllerGains
from sitl_shim.physics import (
    _P_G,
    _P_KF,
    _P_KT,
    _P_KV,
    _P_MASS,
    _P_R,
    _P_VMAX,
    _P_VMIN,
    STATE_SIZE,
    _all_finite,
    _as_array,
    _as_vector,
)

# Layout of ControllerGains.as_array() (field order of the dataclass).
(
    _G_KVZ,
    _G_KVXY,
    _G_KP_ROLL,
    _G_KD_ROLL,
    _G_KP_PITCH,
    _G_KD_PITCH,
    _G_KD_YAW,
    _G_MAX_TILT,
    _G_MAX_ACC,
    _G_MAX_YAW_RATE,
    _G_KP_YAW,
    _G_KP_POS,
    _G_MAX_XY,
    _G_MAX_UP,
    _G_MAX_DOWN,
) = range(15)

# u_hover is evaluated with cos(phi) cos(theta) no smaller than this (tilts beyond ~60 deg).
_COS_TILT_MIN = 0.5


@njit(cache=True)
def _hover_voltage(phi, theta, P):
    """u_hover(phi, theta) of eq. (18): steady voltage of eq. (16) whose thrust carries m g
    along the vertical at this tilt."""
    c = math.cos(phi) * math.cos(theta)
    if c < _COS_TILT_MIN:
        c = _COS_TILT_MIN
    w2 = P[_P_MASS] * P[_P_G] / (4.0 * P[_P_KF] * c)
    w = math.sqrt(w2)
    return w / P[_P_KV] + P[_P_KT] * w2 * P[_P_KV] * P[_P_R]


@njit(cache=True)
def _attitude_mix(x, phi_des, theta_des, r_des, u_z, G, P, out):
    """Inner PD attitude loop (19)-(21) and the mixing (17), with the sign fixes of the module
    docstring; voltages clipped to the battery range."""
    u_phi = G[_G_KP_ROLL] * (phi_des - x[6]) - G[_G_KD_ROLL] * x[9]
    u_theta = G[_G_KP_PITCH] * (theta_des - x[7]) - G[_G_KD_PITCH] * x[10]
    u_psi = G[_G_KD_YAW] * (r_des - x[11])
    out[0] = u_z - u_phi + u_theta + u_psi
    out[1] = u_z - u_phi - u_theta - u_psi
    out[2] = u_z + u_phi - u_theta + u_psi
    out[3] = u_z + u_phi + u_theta - u_psi
    for i in range(4):
        if out[i] < P[_P_VMIN]:
            out[i] = P[_P_VMIN]
        elif out[i] > P[_P_VMAX]:
            out[i] = P[_P_VMAX]


@njit(cache=True)
def _velocity_control(x, v_des, yaw_rate_des, G, P, out, att_out):
    """Eqs. (17)-(21) for a NED velocity setpoint and a yaw rate; att_out receives
    (phi_des, theta_des, u_z)."""
    g = P[_P_G]
    e_n = v_des[0] - x[3]
    e_e = v_des[1] - x[4]
    e_d = v_des[2] - x[5]
    # Horizontal demand as a tilt vector (rad) in the world frame: K_v e, limited.
    kv = G[_G_KVXY]
    d_n = kv * e_n
    d_e = kv * e_e
    tilt_lim = math.atan2(G[_G_MAX_ACC], g)
    if G[_G_MAX_TILT] < tilt_lim:
        tilt_lim = G[_G_MAX_TILT]
    d_norm = math.sqrt(d_n * d_n + d_e * d_e)
    if d_norm > tilt_lim:
        d_n *= tilt_lim / d_norm
        d_e *= tilt_lim / d_norm
    # Into the heading frame: forward error needs nose down, rightward error needs roll right.
    cps = math.cos(x[8])
    sps = math.sin(x[8])
    d_fwd = cps * d_n + sps * d_e
    d_right = -sps * d_n + cps * d_e
    phi_des = d_right
    theta_des = -d_fwd
    # eq. (18) in NED: more thrust when sinking faster than asked.
    u_z = -G[_G_KVZ] * e_d + _hover_voltage(x[6], x[7], P)
    r_des = yaw_rate_des
    if r_des > G[_G_MAX_YAW_RATE]:
        r_des = G[_G_MAX_YAW_RATE]
    elif r_des < -G[_G_MAX_YAW_RATE]:
        r_des = -G[_G_MAX_YAW_RATE]
    _attitude_mix(x, phi_des, theta_des, r_des, u_z, G, P, out)
    att_out[0] = phi_des
    att_out[1] = theta_des
    att_out[2] = u_z


@njit(cache=True)
def _checked_velocity_control(x, v_des, yaw_rate_des, G, P, out, att_out):
    """_velocity_control after checking inputs: -1 = non-finite state, -2 = non-finite
    setpoint, else 0."""
    if not _all_finite(x):
        return -1
    if not _all_finite(v_des):
        return -2
    _velocity_control(x, v_des, yaw_rate_des, G, P, out, att_out)
    return 0


def thrust_voltage_v(airframe: AirframeParams, thrust_n: float) -> float:
    """The per-motor voltage u_z whose steady thrust, eqs. (15a) and (16), is ``thrust_n`` in
    total (shared equally by the four motors): the ESC command for a collective thrust."""
    w = math.sqrt(max(float(thrust_n), 0.0) / (4.0 * airframe.k_f_n_per_radps2))
    return airframe.steady_voltage_v(w)


def wrap_angle_rad(angle_rad: float) -> float:
    """Angle in (-pi, pi]."""
    return math.atan2(math.sin(angle_rad), math.cos(angle_rad))


class VelocityController:
    """Velocity setpoint (NED) + yaw rate or yaw -> four motor voltages, eqs. (17)-(21).

    Memoryless: each call depends on the state and the setpoint only.
    """

    def __init__(
        self, airframe: AirframeParams = DEFAULT_AIRFRAME, gains: ControllerGains = DEFAULT_GAINS
    ) -> None:
        self.airframe = airframe.validate()
        self.gains = gains.validate()
        self._p = airframe.as_array()
        self._g = gains.as_array()
        self._out = np.zeros(4)
        self._att = np.zeros(3)

    def yaw_rate_for(self, yaw_rad: float, yaw_des_rad: float, yaw_rate_ff_radps=0.0) -> float:
        """Yaw-rate demand that turns an absolute yaw target into a rate (P law, limited)."""
        g = self.gains
        rate = yaw_rate_ff_radps + g.kp_yaw_per_s * wrap_angle_rad(yaw_des_rad - yaw_rad)
        return max(-g.max_yaw_rate_radps, min(g.max_yaw_rate_radps, rate))

    def voltages(
        self,
        state,
        v_des_ned,
        yaw_rate_des_radps: float = 0.0,
        *,
        yaw_des_rad: float | None = None,
    ) -> np.ndarray:
        """Motor voltages (4,) for a NED velocity setpoint and a yaw-rate setpoint.

        If yaw_des_rad is given the yaw rate is kp_yaw * wrap(yaw_des - yaw), with
        yaw_rate_des_radps added as feed-forward; the result is limited to max_yaw_rate.
        """
        x = _as_array("state", state, STATE_SIZE)
        v_des = _as_array("v_des_ned", v_des_ned, 3)
        if not math.isfinite(yaw_rate_des_radps):
            raise ValueError(f"yaw_rate_des_radps must be finite, got {yaw_rate_des_radps!r}")
        rate = float(yaw_rate_des_radps)
        if yaw_des_rad is not None:
            if not math.isfinite(yaw_des_rad):
                raise ValueError(f"yaw_des_rad must be finite, got {yaw_des_rad!r}")
            rate = self.yaw_rate_for(float(x[8]), float(yaw_des_rad), rate)
        code = _checked_velocity_control(x, v_des, rate, self._g, self._p, self._out, self._att)
        if code < 0:
            name, bad = ("state", x) if code == -1 else ("v_des_ned", v_des)
            raise ValueError(f"{name} must be finite, got {bad.tolist()}")
        return self._out.copy()

    def attitude_voltages(
        self,
        state,
        roll_des_rad: float,
        pitch_des_rad: float,
        yaw_rate_des_radps: float = 0.0,
        thrust_voltage_v: float | None = None,
    ) -> np.ndarray:
        """Inner loop only: voltages for a roll/pitch target and yaw rate (eqs. (17), (19)-(21)).

        thrust_voltage_v is u_z; by default u_hover(phi, theta), i.e. hold the vertical speed.
        """
        x = _as_vector("state", state, STATE_SIZE)
        vals = (roll_des_rad, pitch_des_rad, yaw_rate_des_radps)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f"attitude targets must be finite, got {vals}")
        if thrust_voltage_v is None:
            u_z = float(_hover_voltage(x[6], x[7], self._p))
        elif math.isfinite(thrust_voltage_v):
            u_z = float(thrust_voltage_v)
        else:
            raise ValueError(f"thrust_voltage_v must be finite, got {thrust_voltage_v!r}")
        return self.attitude_voltages_unchecked(
            x, float(roll_des_rad), float(pitch_des_rad), float(yaw_rate_des_radps), u_z
        ).copy()

    def attitude_voltages_unchecked(
        self, state: np.ndarray, roll_des_rad, pitch_des_rad, yaw_rate_des_radps, u_z_v
    ) -> np.ndarray:
        """:meth:`attitude_voltages` for the simulation's 1 kHz loop: no input checks (the
        caller passes a finite float64 (16,) state and finite targets) and the result is an
        internal buffer, valid until the next call."""
        lim = self.gains.max_tilt_rad
        roll = max(-lim, min(lim, roll_des_rad))
        pitch = max(-lim, min(lim, pitch_des_rad))
        r_max = self.gains.max_yaw_rate_radps
        rate = max(-r_max, min(r_max, yaw_rate_des_radps))
        _attitude_mix(state, roll, pitch, rate, u_z_v, self._g, self._p, self._out)
        return self._out

    @property
    def last_attitude_target(self) -> tuple[float, float, float]:
        """(roll_des rad, pitch_des rad, u_z V) of the last voltages() call."""
        return float(self._att[0]), float(self._att[1]), float(self._att[2])


class PositionHold:
    """Speed-limited P law from a position target to a NED velocity setpoint (hold, takeoff,
    land): v = kp_pos (target - position), horizontal norm <= max_speed_xy, vertical within
    [-max_speed_up, +max_speed_down] (NED: negative is up)."""

    def __init__(self, gains: ControllerGains = DEFAULT_GAINS) -> None:
        self.gains = gains.validate()

    def velocity_command(self, position_ned, target_ned, velocity_ned=None) -> np.ndarray:
        """v_des (NED, m/s). velocity_ned is validated but unused by the P law (kept so a
        damping term can be added without changing callers)."""
        pos = _as_vector("position_ned", position_ned, 3)
        tgt = _as_vector("target_ned", target_ned, 3)
        if velocity_ned is not None:
            _as_vector("velocity_ned", velocity_ned, 3)
        g = self.gains
        v = g.kp_pos_per_s * (tgt - pos)
        h = math.hypot(v[0], v[1])
        if h > g.max_speed_xy_mps:
            v[0:2] *= g.max_speed_xy_mps / h
        v[2] = min(max(v[2], -g.max_speed_up_mps), g.max_speed_down_mps)
        return v
