"""Truth physics of the simulated quadrotor: eqs. (13)-(16) of the paper, written in NED/FRD.

This is deliberately a separate formulation from the companion's z-up model: the world frame is
NED (x north, y east, z down, gravity +g along z) and the body frame FRD (x forward, y right,
z down, thrust along -z_body). The shim never imports ``companion``.

State layout, float64 (16,):

    [0:3]   position NED, m
    [3:6]   velocity NED, m/s
    [6:9]   roll, pitch, yaw rad (x-y-z Euler angles, R_ned_from_frd = Rz(yaw) Ry(pitch) Rx(roll))
    [9:12]  body rates p, q, r about FRD x, y, z, rad/s
    [12:16] motor speeds Omega_1..4, rad/s (>= 0)

Motors (FRD positions at +-l, l = D / (2 sqrt 2)): 1 front-right, 2 rear-right, 3 rear-left,
4 front-left; 1 and 3 spin counter-clockwise seen from above, 2 and 4 clockwise. This is the
layout eq. (15b) implies in the paper's z-up frame; in FRD the mixing (15b) reads

    tau_x = l k_f (-W1^2 - W2^2 + W3^2 + W4^2)     (thrust on the left rolls right-wing-down)
    tau_y = l k_f (+W1^2 - W2^2 - W3^2 + W4^2)     (thrust in front pitches nose-up)
    tau_z = k_t   (+W1^2 - W2^2 + W3^2 - W4^2)     (reaction of the CCW pair yaws clockwise)

and the rigid body (13) is  m dv/dt = m g e_z + R (0, 0, -F_z) + F_drag + F_ext,
d(euler)/dt = T(euler) omega (eq. (14), the same matrix for any right-handed x-y-z Euler set),
J domega/dt = tau - omega x J omega - c_w omega. Motors follow eq. (16):
(J_rot + J_prop) dW/dt = (V - W/K_v) / (K_v R) - k_t W^2.

What the truth adds to the paper's model: voltages saturate at [voltage_min, voltage_max];
linear (rotor) and quadratic (body) drag; a small angular damping; external forces on the centre
of mass; a ground plane the vehicle cannot pass (it rests level on its landing gear when its
thrust does not carry its weight, so it can sit disarmed, take off and land).
Integration: classic RK4 with a fixed step, inputs held over the step.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numba import njit

from sitl_shim.params import DEFAULT_AIRFRAME, AirframeParams

STATE_SIZE = 16

# Layout of AirframeParams.as_array().
_P_MASS, _P_IXX, _P_IYY, _P_IZZ, _P_LEVER, _P_KF, _P_KT, _P_KV, _P_R, _P_JROT = range(10)
_P_VMIN, _P_VMAX, _P_DLXY, _P_DLZ, _P_DQ, _P_DW, _P_G, _P_GROUND = range(10, 18)

# Position within this of the ground counts as contact (m).
_GROUND_EPS_M = 1e-9
# |cos(pitch)| floor in T(euler) of eq. (14): the x-y-z Euler set is singular at +-90 deg pitch.
_COS_PITCH_MIN = 1e-6


@njit(cache=True)
def _thrust_n(x, P):
    kf = P[_P_KF]
    return kf * (x[12] * x[12] + x[13] * x[13] + x[14] * x[14] + x[15] * x[15])


@njit(cache=True)
def _motor_rates(x, v, P, dx):
    """Eq. (16) for the four motors into dx[12:16]."""
    kv = P[_P_KV]
    r = P[_P_R]
    kt = P[_P_KT]
    jrot = P[_P_JROT]
    for i in range(4):
        w = x[12 + i]
        dw = ((v[i] - w / kv) / (kv * r) - kt * w * w) / jrot
        # A motor's speed cannot become negative: ESCs do not reverse (voltage_min >= 0).
        if w <= 0.0 and dw < 0.0:
            dw = 0.0
        dx[12 + i] = dw


@njit(cache=True)
def _derivative(x, v, f_ext, P, resting, dx):
    """dx/dt of the 16 states for voltages v (already saturated) and an external force (NED)."""
    _motor_rates(x, v, P, dx)
    if resting:
        for i in range(12):
            dx[i] = 0.0
        return
    m = P[_P_MASS]
    g = P[_P_G]
    lever = P[_P_LEVER]
    kf = P[_P_KF]
    kt = P[_P_KT]
    phi = x[6]
    theta = x[7]
    psi = x[8]
    p = x[9]
    q = x[10]
    r = x[11]
    cph = math.cos(phi)
    sph = math.sin(phi)
    cth = math.cos(theta)
    sth = math.sin(theta)
    cps = math.cos(psi)
    sps = math.sin(psi)
    w1 = x[12] * x[12]
    w2 = x[13] * x[13]
    w3 = x[14] * x[14]
    w4 = x[15] * x[15]
    fz = kf * (w1 + w2 + w3 + w4)  # eq. (15a)
    # Third column of R = Rz Ry Rx: the body z axis in NED. Thrust acts along -z_body.
    r13 = cps * sth * cph + sps * sph
    r23 = sps * sth * cph - cps * sph
    r33 = cth * cph
    vn = x[3]
    ve = x[4]
    vd = x[5]
    speed = math.sqrt(vn * vn + ve * ve + vd * vd)
    dq = P[_P_DQ] * speed
    drag_n = -(P[_P_DLXY] + dq) * vn
    drag_e = -(P[_P_DLXY] + dq) * ve
    drag_d = -(P[_P_DLZ] + dq) * vd
    dx[0] = vn
    dx[1] = ve
    dx[2] = vd
    dx[3] = (-fz * r13 + drag_n + f_ext[0]) / m
    dx[4] = (-fz * r23 + drag_e + f_ext[1]) / m
    dx[5] = g + (-fz * r33 + drag_d + f_ext[2]) / m  # eq. (13a) in NED: gravity is +z
    # eq. (13b)-(14)
    if abs(cth) < _COS_PITCH_MIN:
        cth = _COS_PITCH_MIN if cth >= 0.0 else -_COS_PITCH_MIN
    tth = sth / cth
    dx[6] = p + (sph * q + cph * r) * tth
    dx[7] = cph * q - sph * r
    dx[8] = (sph * q + cph * r) / cth
    # eq. (15b) in FRD (see module docstring), eq. (13c) with angular damping
    tau_x = lever * kf * (-w1 - w2 + w3 + w4)
    tau_y = lever * kf * (w1 - w2 - w3 + w4)
    tau_z = kt * (w1 - w2 + w3 - w4)
    ixx = P[_P_IXX]
    iyy = P[_P_IYY]
    izz = P[_P_IZZ]
    cw = P[_P_DW]
    dx[9] = (tau_x - (q * izz * r - r * iyy * q) - cw * p) / ixx
    dx[10] = (tau_y - (r * ixx * p - p * izz * r) - cw * q) / iyy
    dx[11] = (tau_z - (p * iyy * q - q * ixx * p) - cw * r) / izz


@njit(cache=True)
def _is_resting(x, P, f_ext):
    """True when the vehicle is on the ground and its forces do not lift it off."""
    if x[2] < P[_P_GROUND] - _GROUND_EPS_M:
        return False
    if x[5] < 0.0:  # already climbing away
        return False
    # On the ground the gear holds it level, so thrust is vertical.
    lift_n = _thrust_n(x, P) - f_ext[2]
    return lift_n <= P[_P_MASS] * P[_P_G]


@njit(cache=True)
def _rk4_step(x, v_in, f_ext, dt, P, work, accel_out):
    """Advance x in place by one RK4 step; return 1 if resting on the ground afterwards, else 0.

    work: (6, 16) scratch; accel_out: (3,) receives the mean acceleration over the step (NED).
    """
    v = work[5, 0:4]
    for i in range(4):
        vi = v_in[i]
        if vi < P[_P_VMIN]:
            vi = P[_P_VMIN]
        elif vi > P[_P_VMAX]:
            vi = P[_P_VMAX]
        v[i] = vi
    resting = _is_resting(x, P, f_ext)
    if resting:
        # Landing gear on the ground: level, still, no rates (friction holds it).
        x[3] = 0.0
        x[4] = 0.0
        x[5] = 0.0
        x[6] = 0.0
        x[7] = 0.0
        for i in range(9, 12):
            x[i] = 0.0
    k1 = work[0]
    k2 = work[1]
    k3 = work[2]
    k4 = work[3]
    xt = work[4]
    n = x.shape[0]
    _derivative(x, v, f_ext, P, resting, k1)
    for i in range(n):
        xt[i] = x[i] + 0.5 * dt * k1[i]
    _derivative(xt, v, f_ext, P, resting, k2)
    for i in range(n):
        xt[i] = x[i] + 0.5 * dt * k2[i]
    _derivative(xt, v, f_ext, P, resting, k3)
    for i in range(n):
        xt[i] = x[i] + dt * k3[i]
    _derivative(xt, v, f_ext, P, resting, k4)
    for i in range(n):
        x[i] += dt * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) / 6.0
    for i in range(3):
        accel_out[i] = (k1[3 + i] + 2.0 * k2[3 + i] + 2.0 * k3[3 + i] + k4[3 + i]) / 6.0
    for i in range(12, 16):
        if x[i] < 0.0:
            x[i] = 0.0
    # Keep yaw in (-pi, pi].
    if x[8] > math.pi or x[8] <= -math.pi:
        x[8] = math.atan2(math.sin(x[8]), math.cos(x[8]))
    # Ground plane: an inelastic contact.
    if x[2] > P[_P_GROUND]:
        x[2] = P[_P_GROUND]
        if x[5] > 0.0:
            accel_out[2] -= x[5] / dt
            x[5] = 0.0
    if _is_resting(x, P, f_ext):
        return 1
    return 0


@njit(cache=True)
def _all_finite(a):
    # An explicit loop: numba compiles it to a tight scan (all() over a generator it does not).
    for i in range(a.shape[0]):  # noqa: SIM110
        if not math.isfinite(a[i]):
            return False
    return True


@njit(cache=True)
def _checked_step(x, v_in, f_ext, dt, P, work, accel_out):
    """_rk4_step after checking the inputs: -1 = non-finite voltage, -2 = non-finite force
    (state untouched), else the resting flag."""
    if not _all_finite(v_in):
        return -1
    if not _all_finite(f_ext):
        return -2
    return _rk4_step(x, v_in, f_ext, dt, P, work, accel_out)


def _as_array(name: str, value, size: int) -> np.ndarray:
    """float64 array of shape (size,), without a copy when it already is one (finiteness is
    checked by the caller or its kernel)."""
    if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == (size,):
        return value
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {arr.shape}")
    return arr


def _as_vector(name: str, value, size: int) -> np.ndarray:
    """Like _as_array, and finite."""
    arr = _as_array(name, value, size)
    if not _all_finite(arr):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def euler_to_quaternion_wxyz(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll), body FRD to world NED."""
    cr, sr = math.cos(roll_rad / 2.0), math.sin(roll_rad / 2.0)
    cp, sp = math.cos(pitch_rad / 2.0), math.sin(pitch_rad / 2.0)
    cy, sy = math.cos(yaw_rad / 2.0), math.sin(yaw_rad / 2.0)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def rotation_ned_from_frd(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll): maps FRD body vectors into NED."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


class QuadrotorPhysics:
    """The true vehicle: 16 states (layout in the module docstring), RK4 on a fixed step."""

    def __init__(self, airframe: AirframeParams = DEFAULT_AIRFRAME, *, state=None) -> None:
        self.airframe = airframe.validate()
        self._p = airframe.as_array()
        self._x = np.zeros(STATE_SIZE)
        self._work = np.zeros((6, STATE_SIZE))
        self._accel = np.zeros(3)
        self._on_ground = False
        if state is None:
            self.reset(np.array([0.0, 0.0, airframe.ground_z_ned_m]))
        else:
            x = _as_vector("state", state, STATE_SIZE)
            if (x[12:16] < 0.0).any():
                raise ValueError(f"state motor speeds must be >= 0, got {x[12:16].tolist()}")
            self._x[:] = x
            self._on_ground = bool(x[2] >= airframe.ground_z_ned_m - _GROUND_EPS_M)
            self._x[2] = min(self._x[2], airframe.ground_z_ned_m)

    def reset(self, position_ned, yaw_rad: float = 0.0, on_ground: bool = True) -> None:
        """Place the vehicle at rest at position_ned (on the ground with motors off, or hovering).

        on_ground=True puts it on the ground plane below position_ned, motors stopped.
        on_ground=False puts it at position_ned with every motor at hover speed.
        """
        pos = _as_vector("position_ned", position_ned, 3).copy()
        if not math.isfinite(yaw_rad):
            raise ValueError(f"yaw_rad must be finite, got {yaw_rad!r}")
        ground = self.airframe.ground_z_ned_m
        self._x[:] = 0.0
        self._x[0:3] = pos
        self._x[8] = math.atan2(math.sin(yaw_rad), math.cos(yaw_rad))
        self._accel[:] = 0.0
        if on_ground:
            self._x[2] = ground
            self._on_ground = True
        else:
            if pos[2] > ground:
                raise ValueError(
                    f"position_ned z = {pos[2]!r} is below the ground plane z = {ground!r} (NED)"
                )
            self._x[12:16] = self.airframe.hover_motor_speed_radps()
            self._on_ground = False

    def step(self, dt_s: float, voltages_v, external_force_ned_n=(0.0, 0.0, 0.0)) -> None:
        """Advance by dt_s with motor voltages (4,) held (clipped to the battery range = saturation)
        and an external force (3,) on the centre of mass, NED newtons."""
        if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and 0.0 < dt_s <= 0.05):
            raise ValueError(f"dt_s = {dt_s!r} must be in (0, 0.05] s")
        v = _as_vector("voltages_v", voltages_v, 4)
        f = _as_vector("external_force_ned_n", external_force_ned_n, 3)
        self._on_ground = bool(
            _rk4_step(self._x, v, f, float(dt_s), self._p, self._work, self._accel)
        )

    # Read-only views (copies) of the state.
    @property
    def state(self) -> np.ndarray:
        return self._x.copy()

    @property
    def state_view(self) -> np.ndarray:
        """Read-only view of the live state (no copy; changes as the vehicle steps)."""
        view = self._x.view()
        view.flags.writeable = False
        return view

    @property
    def position_ned(self) -> np.ndarray:
        return self._x[0:3].copy()

    @property
    def velocity_ned(self) -> np.ndarray:
        return self._x[3:6].copy()

    @property
    def euler_rad(self) -> np.ndarray:
        """Roll, pitch, yaw (rad), x-y-z Euler angles of FRD in NED."""
        return self._x[6:9].copy()

    @property
    def body_rates_frd(self) -> np.ndarray:
        return self._x[9:12].copy()

    @property
    def motor_speeds(self) -> np.ndarray:
        return self._x[12:16].copy()

    @property
    def quaternion_wxyz(self) -> np.ndarray:
        return euler_to_quaternion_wxyz(self._x[6], self._x[7], self._x[8])

    @property
    def acceleration_ned(self) -> np.ndarray:
        """Mean kinematic acceleration over the last step (NED, m/s^2; includes gravity's effect,
        so a hovering vehicle reads ~0 and a falling one ~+g). IMU specific force = this - g e_z."""
        return self._accel.copy()

    @property
    def specific_force_frd(self) -> np.ndarray:
        """What an ideal accelerometer reads, FRD m/s^2 (hover: (0, 0, -g))."""
        acc = self._accel - np.array([0.0, 0.0, self.airframe.gravity_mps2])
        rot = rotation_ned_from_frd(self._x[6], self._x[7], self._x[8])
        return rot.T @ acc

    @property
    def on_ground(self) -> bool:
        return self._on_ground

    @property
    def ground_z_ned_m(self) -> float:
        """The ground plane's z (NED, m) the vehicle rests on and cannot pass."""
        return float(self._p[_P_GROUND])

    def set_ground_z_ned_m(self, ground_z_ned_m: float) -> None:
        """Move the ground plane to z (NED, m), e.g. to the terrain under a landing vehicle.

        A vehicle below the new plane is put on it by the next step's contact."""
        z = float(ground_z_ned_m)
        if not (math.isfinite(z) and abs(z) <= 1e4):
            raise ValueError(f"ground_z_ned_m = {ground_z_ned_m!r} must be finite, |z| <= 1e4")
        self._p[_P_GROUND] = z


def bench_physics(seconds: float = 10.0, dt_s: float = 0.001) -> dict:
    """Steps per second of physics + velocity controller at 1 kHz in process, and the resulting
    real-time factor (simulated seconds per wall second). Benchmarks, not tests, time things."""
    from sitl_shim.control import VelocityController
    from sitl_shim.params import DEFAULT_GAINS

    phys = QuadrotorPhysics(DEFAULT_AIRFRAME)
    ctrl = VelocityController(DEFAULT_AIRFRAME, DEFAULT_GAINS)
    phys.reset(np.array([0.0, 0.0, -5.0]), on_ground=False)
    zero_force = np.zeros(3)
    v_des = np.array([3.0, -1.0, 0.0])
    # Warm-up compiles (or loads from cache) every kernel.
    for _ in range(10):
        phys.step(dt_s, ctrl.voltages(phys.state, v_des, 0.0), zero_force)
    n_steps = int(round(seconds / dt_s))
    start = time.perf_counter()
    start_cpu = time.process_time()
    for k in range(n_steps):
        if k % 2000 == 0:
            v_des = -v_des
        volts = ctrl.voltages(phys.state, v_des, 0.1)
        phys.step(dt_s, volts, zero_force)
    wall_s = time.perf_counter() - start
    cpu_s = time.process_time() - start_cpu
    return {
        "benchmark": "shim_physics_plus_controller",
        "dt_s": dt_s,
        "sim_seconds": n_steps * dt_s,
        "wall_seconds": wall_s,
        "cpu_seconds": cpu_s,
        "steps_per_second": n_steps / wall_s,
        "us_per_step": 1e6 * wall_s / n_steps,
        "real_time_factor": n_steps * dt_s / wall_s,
        # On a shared machine the wall clock counts other processes' time too.
        "real_time_factor_cpu": n_steps * dt_s / max(cpu_s, 1e-9),
    }


if __name__ == "__main__":
    import json

    print(json.dumps(bench_physics(), indent=2))
