"""PX4 v1.16's multicopter position controller (mc_pos_control's PositionControl), for the shim.

Written from PX4's structure and parameter reference (docs.px4.io, PositionControl.cpp); none of
its code is copied. NED world frame, SI units. One :meth:`Px4PositionControl.update` per
position-controller tick takes the estimate and a trajectory setpoint (position, velocity,
acceleration; NaN = not given, as PX4's ``trajectory_setpoint``) and returns a thrust vector and
an attitude target, plus PX4's own POSITION_TARGET_LOCAL_NED telemetry (velocity and
acceleration setpoint).

1. Position P: ``v_sp = v_ff + MPC_XY_P (p_sp - p)`` (``MPC_Z_P`` vertically) where the position
   is given; the horizontal norm is limited to MPC_XY_VEL_MAX giving the position part priority
   over the feed-forward, the vertical to [-MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN].
2. Velocity PID, in acceleration units: ``a = P e + I_int - D dv/dt`` with ``e = v_sp - v``,
   gains MPC_XY_VEL_{P,I,D}_ACC and MPC_Z_VEL_{P,I,D}_ACC; ``dv/dt`` is the estimated velocity's
   derivative through a first-order low-pass at MPC_VELD_LP. The acceleration feed-forward is
   added where given. The integral is **not** reset by mode changes (PX4 resets it on arming
   only), and there is no drag feed-forward: at speed the integral carries the airframe's drag
   and unwinds slowly after a brake, which is PX4's slow tail.
3. Acceleration to thrust: the body z axis points along ``(-a_x, -a_y, g)`` (MPC_ACC_DECOUPLE=1:
   the vertical acceleration does not tilt), tilt limited to MPC_TILTMAX_AIR; the collective
   thrust is ``(a_z MPC_THR_HOVER / g - MPC_THR_HOVER) / cos(tilt)``, at least MPC_THR_MIN.
4. Saturation and anti-windup: the vertical thrust is limited to [MPC_THR_MIN, MPC_THR_MAX] and
   the vertical integral frozen while saturated in the direction of the error; the vertical
   thrust leaves a horizontal margin MPC_THR_XY_MARG; the horizontal thrust gets what is left
   of MPC_THR_MAX; while the horizontal output is saturated, the integral input is reduced by
   ``(2 / MPC_XY_VEL_P_ACC) (a_demanded - a_produced)`` (tracking anti-windup, Rundqwist 1990);
   the vertical integral is bounded by g.

The normalised thrust maps to newtons through SIH_T_MAX (N per rotor at full thrust, the SIH
airframe's parameter): ``T = 4 SIH_T_MAX u``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from sitl_shim.autopilot import ParamSpec, TrajectorySetpoint

GRAVITY_MPS2 = 9.80665

# PX4 v1.16 defaults (parameter reference), except SIH_T_MAX and MPC_THR_HOVER, which are scaled
# to the shim's 1.4 kg airframe so that it has SIH's thrust-to-weight ratio (SIH: 5 N per rotor
# for 1 kg, T/W 2.04, hover at 0.49) - what PX4's hover-thrust estimator converges to.
POSITION_CONTROL_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("MPC_XY_P", 0.95, "float", 0.0, 2.0, "1/s", "horizontal position P gain"),
    ParamSpec("MPC_Z_P", 1.0, "float", 0.1, 1.5, "1/s", "vertical position P gain"),
    ParamSpec("MPC_XY_VEL_P_ACC", 1.8, "float", 1.2, 5.0, "1/s", "horizontal velocity P gain"),
    ParamSpec("MPC_XY_VEL_I_ACC", 0.4, "float", 0.0, 60.0, "1/s^2", "horizontal velocity I"),
    ParamSpec("MPC_XY_VEL_D_ACC", 0.2, "float", 0.1, 2.0, "", "horizontal velocity D gain"),
    ParamSpec("MPC_Z_VEL_P_ACC", 4.0, "float", 2.0, 15.0, "1/s", "vertical velocity P gain"),
    ParamSpec("MPC_Z_VEL_I_ACC", 2.0, "float", 0.2, 3.0, "1/s^2", "vertical velocity I gain"),
    ParamSpec("MPC_Z_VEL_D_ACC", 0.0, "float", 0.0, 2.0, "", "vertical velocity D gain"),
    ParamSpec("MPC_VELD_LP", 5.0, "float", 0.0, 10.0, "Hz", "velocity derivative low-pass"),
    ParamSpec("MPC_TILTMAX_AIR", 45.0, "float", 20.0, 89.0, "deg", "max tilt in air"),
    ParamSpec("MPC_THR_HOVER", 0.49, "float", 0.1, 0.8, "", "hover thrust (normalised)"),
    ParamSpec("MPC_THR_MIN", 0.12, "float", 0.05, 1.0, "", "min collective thrust in air"),
    ParamSpec("MPC_THR_MAX", 1.0, "float", 0.0, 1.0, "", "max collective thrust"),
    ParamSpec("MPC_THR_XY_MARG", 0.3, "float", 0.0, 0.5, "", "horizontal thrust margin"),
    ParamSpec("MPC_JERK_AUTO", 4.0, "float", 1.0, 80.0, "m/s^3", "jerk limit, auto modes"),
    ParamSpec("SIH_T_MAX", 7.0, "float", 0.5, 100.0, "N", "max thrust per rotor"),
)


def airframe_specs(airframe) -> tuple[ParamSpec, ...]:
    """The airframe's drag as parameters, defaulting to ``airframe``'s (read at start, as SIH
    reads its own): SIH_KDV is SIH's linear drag (N per m/s, all axes); SIM_KDV_QUAD, the
    shim's own, a quadratic body drag (N per (m/s)^2)."""
    return (
        ParamSpec(
            "SIH_KDV",
            float(airframe.drag_linear_xy_n_per_mps),
            "float",
            0.0,
            100.0,
            "N/(m/s)",
            "linear drag (read at start)",
        ),
        ParamSpec(
            "SIM_KDV_QUAD",
            float(airframe.drag_quadratic_n_per_mps2),
            "float",
            0.0,
            100.0,
            "N/(m/s)^2",
            "quadratic drag (read at start)",
        ),
    )


@dataclass(frozen=True)
class ControlOutput:
    """One tick's result: normalised thrust vector (NED, up is negative z), the attitude target
    (roll, pitch for the current heading) and PX4's telemetry of its own loop."""

    thrust_ned: np.ndarray
    collective_thrust: float  # 0..1 (|thrust_ned|)
    roll_rad: float
    pitch_rad: float
    position_sp_ned: np.ndarray  # NaN where not controlled
    velocity_sp_ned: np.ndarray
    acceleration_sp_ned: np.ndarray
    velocity_integral_mps2: np.ndarray


# Packed configuration of the kernel (one float64 array, built from the parameters).
_CONFIG_PARAMS = (
    "MPC_XY_P",
    "MPC_Z_P",
    "MPC_XY_VEL_P_ACC",
    "MPC_XY_VEL_I_ACC",
    "MPC_XY_VEL_D_ACC",
    "MPC_Z_VEL_P_ACC",
    "MPC_Z_VEL_I_ACC",
    "MPC_Z_VEL_D_ACC",
    "MPC_VELD_LP",
    "MPC_TILTMAX_AIR",
    "MPC_THR_HOVER",
    "MPC_THR_MIN",
    "MPC_THR_MAX",
    "MPC_THR_XY_MARG",
    "MPC_XY_VEL_MAX",
    "MPC_Z_VEL_MAX_UP",
    "MPC_Z_VEL_MAX_DN",
)
(
    _C_XY_P,
    _C_Z_P,
    _C_XY_VP,
    _C_XY_VI,
    _C_XY_VD,
    _C_Z_VP,
    _C_Z_VI,
    _C_Z_VD,
    _C_VELD_LP,
    _C_TILT_DEG,
    _C_HOVER,
    _C_THR_MIN,
    _C_THR_MAX,
    _C_XY_MARG,
    _C_XY_VMAX,
    _C_Z_VUP,
    _C_Z_VDN,
) = range(len(_CONFIG_PARAMS))
# Memory: velocity integral (3, m/s^2), last velocity (3), filtered derivative (3), has-last.
_M_INT, _M_LAST, _M_DOT, _M_HAS_LAST, _MEMORY_SIZE = 0, 3, 6, 9, 10
# Inputs: position, velocity (estimate), setpoint position, velocity, acceleration, yaw.
_I_POS, _I_VEL, _I_SP_POS, _I_SP_VEL, _I_SP_ACC, _I_YAW, _INPUT_SIZE = 0, 3, 6, 9, 12, 15, 16
# Outputs: thrust vector (3), velocity setpoint (3), acceleration setpoint (3), roll, pitch.
_O_THR, _O_VEL_SP, _O_ACC_SP, _O_ROLL, _O_PITCH, _OUTPUT_SIZE = 0, 3, 6, 9, 10, 11


@njit(cache=True)
def _constrain_xy_kernel(px, py, sx, sy, max_norm):
    """The sum primary + secondary limited to ``max_norm``, giving ``primary`` priority: if the
    primary alone exceeds the limit it is scaled down and the secondary dropped; otherwise as
    much of the secondary is kept, along its own direction, as fits in the circle."""
    tx, ty = px + sx, py + sy
    if math.sqrt(tx * tx + ty * ty) <= max_norm:
        return tx, ty
    pn = math.sqrt(px * px + py * py)
    if pn >= max_norm:
        return px / pn * max_norm, py / pn * max_norm
    sn = math.sqrt(sx * sx + sy * sy)
    if sn <= 1e-12:
        return px, py
    ux, uy = sx / sn, sy / sn
    b = px * ux + py * uy  # largest s >= 0 with |p + s u| = max_norm
    c = pn * pn - max_norm * max_norm
    disc = b * b - c
    if disc < 0.0:
        disc = 0.0
    s = -b + math.sqrt(disc)
    return px + s * ux, py + s * uy


@njit(cache=True)
def _control_step(dt, x, C, M, out):
    """One tick of the position and velocity loops (module docstring, steps 1-4); NaN in a
    setpoint field means "not given". Writes ``out`` and updates the memory ``M``."""
    g = GRAVITY_MPS2
    # Velocity derivative of the estimate through a first-order low-pass (MPC_VELD_LP).
    alpha = 1.0
    if C[_C_VELD_LP] > 0.0:
        rc = 1.0 / (2.0 * math.pi * C[_C_VELD_LP])
        alpha = dt / (rc + dt)
    for i in range(3):
        v = x[_I_VEL + i]
        if M[_M_HAS_LAST] > 0.0:
            raw = (v - M[_M_LAST + i]) / dt
            M[_M_DOT + i] += alpha * (raw - M[_M_DOT + i])
        M[_M_LAST + i] = v
    M[_M_HAS_LAST] = 1.0

    # 1. Position loop.
    kp = (C[_C_XY_P], C[_C_XY_P], C[_C_Z_P])
    vel_pos = np.zeros(3)
    vel_sp = np.empty(3)
    for i in range(3):
        part = (x[_I_SP_POS + i] - x[_I_POS + i]) * kp[i]
        ff = x[_I_SP_VEL + i]
        if math.isfinite(part):
            vel_pos[i] = part
            vel_sp[i] = part + (ff if math.isfinite(ff) else 0.0)
        else:
            vel_sp[i] = ff
    if math.isfinite(vel_sp[0]) and math.isfinite(vel_sp[1]):
        vx, vy = _constrain_xy_kernel(
            vel_pos[0], vel_pos[1], vel_sp[0] - vel_pos[0], vel_sp[1] - vel_pos[1], C[_C_XY_VMAX]
        )
        vel_sp[0] = vx
        vel_sp[1] = vy
    if math.isfinite(vel_sp[2]):
        vel_sp[2] = min(max(vel_sp[2], -C[_C_Z_VUP]), C[_C_Z_VDN])

    # 2. Velocity PID in acceleration units, plus the acceleration feed-forward.
    gp = (C[_C_XY_VP], C[_C_XY_VP], C[_C_Z_VP])
    gi = (C[_C_XY_VI], C[_C_XY_VI], C[_C_Z_VI])
    gd = (C[_C_XY_VD], C[_C_XY_VD], C[_C_Z_VD])
    err = np.empty(3)
    acc_sp = np.empty(3)
    acc = np.empty(3)
    for i in range(3):
        err[i] = vel_sp[i] - x[_I_VEL + i]
        ff = x[_I_SP_ACC + i]
        pid = err[i] * gp[i] + M[_M_INT + i] - M[_M_DOT + i] * gd[i]
        if math.isfinite(pid):
            acc_sp[i] = pid + (ff if math.isfinite(ff) else 0.0)
        else:
            acc_sp[i] = ff
        acc[i] = acc_sp[i] if math.isfinite(acc_sp[i]) else 0.0

    # 3. Thrust direction (MPC_ACC_DECOUPLE: the vertical demand does not tilt), tilt limit,
    # collective thrust projected on it.
    hover = C[_C_HOVER]
    tilt_max = math.radians(C[_C_TILT_DEG])
    bx, by, bz = -acc[0], -acc[1], g
    norm = math.sqrt(bx * bx + by * by + bz * bz)
    bx, by, bz = bx / norm, by / norm, bz / norm
    if bz < math.cos(tilt_max):
        h = math.sqrt(bx * bx + by * by)
        bx = bx / h * math.sin(tilt_max)
        by = by / h * math.sin(tilt_max)
        bz = math.cos(tilt_max)
    thr_min, thr_max = C[_C_THR_MIN], C[_C_THR_MAX]
    collective = (acc[2] * hover / g - hover) / bz  # negative: thrust points up
    if collective > -thr_min:
        collective = -thr_min
    tx, ty, tz = bx * collective, by * collective, bz * collective

    # 4. Saturations with vertical priority; vertical and tracking anti-windup; integral.
    if (tz >= -thr_min and err[2] >= 0.0) or (tz <= -thr_max and err[2] <= 0.0):
        err[2] = 0.0
    t_xy = math.sqrt(tx * tx + ty * ty)
    allocated_xy = min(t_xy, C[_C_XY_MARG])
    tz = max(tz, -math.sqrt(max(thr_max * thr_max - allocated_xy * allocated_xy, 0.0)))
    t_xy_max = math.sqrt(max(thr_max * thr_max - tz * tz, 0.0))
    if t_xy > t_xy_max and t_xy > 0.0:
        tx *= t_xy_max / t_xy
        ty *= t_xy_max / t_xy
    produced_x, produced_y = tx * g / hover, ty * g / hover
    if acc[0] * acc[0] + acc[1] * acc[1] > produced_x * produced_x + produced_y * produced_y:
        arw = 2.0 / gp[0]
        err[0] -= arw * (acc[0] - produced_x)
        err[1] -= arw * (acc[1] - produced_y)
    for i in range(3):
        if math.isfinite(err[i]):
            M[_M_INT + i] += err[i] * gi[i] * dt
    M[_M_INT + 2] = max(-g, min(g, M[_M_INT + 2]))

    out[_O_THR + 0] = tx
    out[_O_THR + 1] = ty
    out[_O_THR + 2] = tz
    for i in range(3):
        out[_O_VEL_SP + i] = vel_sp[i]
        out[_O_ACC_SP + i] = acc_sp[i]
    roll, pitch = _attitude_for_thrust(tx, ty, tz, x[_I_YAW])
    out[_O_ROLL] = roll
    out[_O_PITCH] = pitch


@njit(cache=True)
def _attitude_for_thrust(tx, ty, tz, yaw):
    """Roll and pitch (x-y-z Euler, FRD) that point the thrust, along -z_body =
    (-cos(phi) sin(theta), sin(phi), -cos(phi) cos(theta)) in the heading frame, along t."""
    tn = math.sqrt(tx * tx + ty * ty + tz * tz)
    if tn < 1e-9:
        return 0.0, 0.0
    c, s = math.cos(yaw), math.sin(yaw)
    t_fwd = (c * tx + s * ty) / tn
    t_right = (-s * tx + c * ty) / tn
    return math.asin(max(-1.0, min(1.0, t_right))), math.atan2(-t_fwd, -tz / tn)


class Px4PositionControl:
    """PX4's position and velocity loops (see the module docstring); ``params`` is the
    autopilot's ParamStore, read whenever it changes, so a PARAM_SET takes effect at once, as
    on PX4. The arithmetic is a numba kernel (it runs at the autopilot rate inside a 1 kHz
    simulation)."""

    def __init__(self, params) -> None:
        self.params = params
        self._config = np.zeros(len(_CONFIG_PARAMS))
        self._config_version = -1
        self._memory = np.zeros(_MEMORY_SIZE)
        self._input = np.zeros(_INPUT_SIZE)
        self._output = np.zeros(_OUTPUT_SIZE)
        # Compile (or load) the kernel now, not at the first armed tick: a real-time shim
        # would otherwise stall for seconds while a client waits for its arming ACK.
        self._refresh_config()
        _control_step(
            0.004, np.zeros(_INPUT_SIZE), self._config, np.zeros(_MEMORY_SIZE), self._output
        )

    def reset(self) -> None:
        """Clear the integral and the derivative filter (PX4 does this on arming)."""
        self._memory[:] = 0.0

    @property
    def velocity_integral_mps2(self) -> np.ndarray:
        return self._memory[_M_INT : _M_INT + 3].copy()

    def _refresh_config(self) -> None:
        version = getattr(self.params, "version", None)
        if version is not None and version == self._config_version:
            return
        self._config[:] = [float(self.params[name]) for name in _CONFIG_PARAMS]
        self._config_version = -1 if version is None else version

    def update(
        self,
        dt_s: float,
        position_ned,
        velocity_ned,
        yaw_rad: float,
        setpoint: TrajectorySetpoint,
    ) -> ControlOutput:
        """One tick of PX4's PositionControl::update on the estimate."""
        self._refresh_config()
        x = self._input
        x[_I_POS : _I_POS + 3] = position_ned
        x[_I_VEL : _I_VEL + 3] = velocity_ned
        x[_I_SP_POS : _I_SP_POS + 3] = setpoint.position_ned
        x[_I_SP_VEL : _I_SP_VEL + 3] = setpoint.velocity_ned
        x[_I_SP_ACC : _I_SP_ACC + 3] = setpoint.acceleration_ned
        x[_I_YAW] = yaw_rad
        out = self._output
        _control_step(float(dt_s), x, self._config, self._memory, out)
        thrust = out[_O_THR : _O_THR + 3].copy()
        return ControlOutput(
            thrust_ned=thrust,
            collective_thrust=float(np.linalg.norm(thrust)),
            roll_rad=float(out[_O_ROLL]),
            pitch_rad=float(out[_O_PITCH]),
            position_sp_ned=np.array(setpoint.position_ned, dtype=np.float64),
            velocity_sp_ned=out[_O_VEL_SP : _O_VEL_SP + 3].copy(),
            acceleration_sp_ned=out[_O_ACC_SP : _O_ACC_SP + 3].copy(),
            velocity_integral_mps2=self._memory[_M_INT : _M_INT + 3].copy(),
        )


def attitude_for_thrust(thrust_ned, yaw_rad: float) -> tuple[float, float]:
    """Roll and pitch (rad) that point the thrust along ``thrust_ned`` at heading ``yaw_rad``."""
    t = np.asarray(thrust_ned, dtype=np.float64).reshape(3)
    roll, pitch = _attitude_for_thrust(float(t[0]), float(t[1]), float(t[2]), float(yaw_rad))
    return float(roll), float(pitch)


__all__ = [
    "POSITION_CONTROL_SPECS",
    "ControlOutput",
    "Px4PositionControl",
    "TrajectorySetpoint",
    "airframe_specs",
    "attitude_for_thrust",
]
