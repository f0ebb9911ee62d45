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


def _nan_to_zero(x: float) -> float:
    return x if math.isfinite(x) else 0.0


class Px4PositionControl:
    """PX4's position and velocity loops (see the module docstring); ``params`` is a mapping
    read at every tick, so a PARAM_SET takes effect at once, as on PX4."""

    def __init__(self, params) -> None:
        self.params = params
        self.reset()

    def reset(self) -> None:
        """Clear the integral and the derivative filter (PX4 does this on arming)."""
        self._vel_int = [0.0, 0.0, 0.0]
        self._last_vel: list[float] | None = None
        self._vel_dot = [0.0, 0.0, 0.0]

    @property
    def velocity_integral_mps2(self) -> np.ndarray:
        return np.array(self._vel_int)

    def _velocity_derivative(self, vel: list[float], dt_s: float) -> list[float]:
        last = self._last_vel
        self._last_vel = list(vel)
        if last is None:
            return self._vel_dot
        cutoff_hz = self.params["MPC_VELD_LP"]
        alpha = 1.0
        if cutoff_hz > 0.0:
            rc = 1.0 / (2.0 * math.pi * cutoff_hz)
            alpha = dt_s / (rc + dt_s)
        for i in range(3):
            raw = (vel[i] - last[i]) / dt_s
            self._vel_dot[i] += alpha * (raw - self._vel_dot[i])
        return self._vel_dot

    def update(
        self,
        dt_s: float,
        position_ned,
        velocity_ned,
        yaw_rad: float,
        setpoint: TrajectorySetpoint,
    ) -> ControlOutput:
        """One tick of PX4's PositionControl::update on the estimate."""
        p = self.params
        g = GRAVITY_MPS2
        pos = [float(v) for v in position_ned]
        vel = [float(v) for v in velocity_ned]
        pos_sp = [float(v) for v in setpoint.position_ned]
        vel_ff = [float(v) for v in setpoint.velocity_ned]
        acc_ff = [float(v) for v in setpoint.acceleration_ned]
        vel_dot = self._velocity_derivative(vel, dt_s)

        # 1. Position loop.
        gains_pos = (p["MPC_XY_P"], p["MPC_XY_P"], p["MPC_Z_P"])
        vel_pos = [0.0, 0.0, 0.0]
        vel_sp = [math.nan, math.nan, math.nan]
        for i in range(3):
            part = (pos_sp[i] - pos[i]) * gains_pos[i]
            if math.isfinite(part):
                vel_pos[i] = part
                vel_sp[i] = part + (vel_ff[i] if math.isfinite(vel_ff[i]) else 0.0)
            else:
                vel_sp[i] = vel_ff[i]
        if math.isfinite(vel_sp[0]) and math.isfinite(vel_sp[1]):
            vel_sp[0], vel_sp[1] = _constrain_xy(
                (vel_pos[0], vel_pos[1]),
                (vel_sp[0] - vel_pos[0], vel_sp[1] - vel_pos[1]),
                p["MPC_XY_VEL_MAX"],
            )
        if math.isfinite(vel_sp[2]):
            vel_sp[2] = min(max(vel_sp[2], -p["MPC_Z_VEL_MAX_UP"]), p["MPC_Z_VEL_MAX_DN"])

        # 2. Velocity PID (NaN where neither velocity nor position was given).
        gp = (p["MPC_XY_VEL_P_ACC"], p["MPC_XY_VEL_P_ACC"], p["MPC_Z_VEL_P_ACC"])
        gi = (p["MPC_XY_VEL_I_ACC"], p["MPC_XY_VEL_I_ACC"], p["MPC_Z_VEL_I_ACC"])
        gd = (p["MPC_XY_VEL_D_ACC"], p["MPC_XY_VEL_D_ACC"], p["MPC_Z_VEL_D_ACC"])
        vel_err = [vel_sp[i] - vel[i] for i in range(3)]
        acc_sp = list(acc_ff)
        for i in range(3):
            pid = vel_err[i] * gp[i] + self._vel_int[i] - vel_dot[i] * gd[i]
            if math.isfinite(pid):
                acc_sp[i] = pid + (acc_ff[i] if math.isfinite(acc_ff[i]) else 0.0)
        acc = [_nan_to_zero(a) for a in acc_sp]

        # 3. Acceleration to a thrust direction and collective thrust.
        hover = p["MPC_THR_HOVER"]
        tilt_max = math.radians(p["MPC_TILTMAX_AIR"])
        bx, by, bz = -acc[0], -acc[1], g
        norm = math.sqrt(bx * bx + by * by + bz * bz)
        bx, by, bz = bx / norm, by / norm, bz / norm
        if bz < math.cos(tilt_max):
            h = math.hypot(bx, by)
            bx, by, bz = (
                bx / h * math.sin(tilt_max),
                by / h * math.sin(tilt_max),
                math.cos(tilt_max),
            )
        thr_min, thr_max = p["MPC_THR_MIN"], p["MPC_THR_MAX"]
        collective = (acc[2] * hover / g - hover) / bz  # negative: thrust points up
        collective = min(collective, -thr_min)
        thr = [bx * collective, by * collective, bz * collective]

        # 4. Saturation with vertical priority, and the anti-windup.
        if (thr[2] >= -thr_min and vel_err[2] >= 0.0) or (thr[2] <= -thr_max and vel_err[2] <= 0.0):
            vel_err[2] = 0.0
        thr_xy = math.hypot(thr[0], thr[1])
        allocated_xy = min(thr_xy, p["MPC_THR_XY_MARG"])
        thr_z_max = math.sqrt(max(thr_max * thr_max - allocated_xy * allocated_xy, 0.0))
        thr[2] = max(thr[2], -thr_z_max)
        thr_xy_max = math.sqrt(max(thr_max * thr_max - thr[2] * thr[2], 0.0))
        if thr_xy > thr_xy_max and thr_xy > 0.0:
            thr[0] *= thr_xy_max / thr_xy
            thr[1] *= thr_xy_max / thr_xy
        produced_x, produced_y = thr[0] * g / hover, thr[1] * g / hover
        if acc[0] ** 2 + acc[1] ** 2 > produced_x**2 + produced_y**2:
            arw = 2.0 / gp[0]
            vel_err[0] -= arw * (acc[0] - produced_x)
            vel_err[1] -= arw * (acc[1] - produced_y)
        for i in range(3):
            if math.isfinite(vel_err[i]):
                self._vel_int[i] += vel_err[i] * gi[i] * dt_s
        self._vel_int[2] = max(-g, min(g, self._vel_int[2]))

        thrust = np.array(thr)
        roll, pitch = attitude_for_thrust(thrust, yaw_rad)
        return ControlOutput(
            thrust_ned=thrust,
            collective_thrust=float(np.linalg.norm(thrust)),
            roll_rad=roll,
            pitch_rad=pitch,
            position_sp_ned=np.array(pos_sp),
            velocity_sp_ned=np.array(vel_sp),
            acceleration_sp_ned=np.array(acc_sp),
            velocity_integral_mps2=np.array(self._vel_int),
        )


def _constrain_xy(primary, secondary, max_norm: float) -> tuple[float, float]:
    """The sum primary + secondary limited to ``max_norm``, giving ``primary`` priority: if the
    primary alone exceeds the limit it is scaled down and the secondary dropped; otherwise as
    much of the secondary is kept, along its own direction, as fits in the circle."""
    px, py = primary
    sx, sy = secondary
    tx, ty = px + sx, py + sy
    if math.hypot(tx, ty) <= max_norm:
        return tx, ty
    pn = math.hypot(px, py)
    if pn >= max_norm:
        return px / pn * max_norm, py / pn * max_norm
    sn = math.hypot(sx, sy)
    if sn <= 1e-12:
        return px, py
    ux, uy = sx / sn, sy / sn
    # Largest s >= 0 with |p + s u| = max_norm.
    b = px * ux + py * uy
    c = pn * pn - max_norm * max_norm
    s = -b + math.sqrt(max(b * b - c, 0.0))
    return px + s * ux, py + s * uy


def attitude_for_thrust(thrust_ned: np.ndarray, yaw_rad: float) -> tuple[float, float]:
    """Roll and pitch (x-y-z Euler, FRD) that point the thrust (along -z_body) along
    ``thrust_ned`` at heading ``yaw_rad``."""
    t = np.asarray(thrust_ned, dtype=np.float64)
    n = float(np.linalg.norm(t))
    if n < 1e-9:
        return 0.0, 0.0
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    t_fwd = (c * t[0] + s * t[1]) / n
    t_right = (-s * t[0] + c * t[1]) / n
    t_down = t[2] / n
    # Thrust direction -z_body = (-cos(phi) sin(theta), sin(phi), -cos(phi) cos(theta)).
    roll = math.asin(max(-1.0, min(1.0, t_right)))
    pitch = math.atan2(-t_fwd, -t_down)
    return roll, pitch


__all__ = [
    "POSITION_CONTROL_SPECS",
    "ControlOutput",
    "Px4PositionControl",
    "TrajectorySetpoint",
    "airframe_specs",
    "attitude_for_thrust",
]
