"""Numba kernels of the 16-state prediction model, eqs. (13)-(21) of the seed paper.

Private: call them through :mod:`companion.core.model`, which validates inputs. Other numba
kernels (backup flow, robust filter) may call them directly; every kernel is allocation-free
and also runs as plain Python under ``NUMBA_DISABLE_JIT=1``.

Frames and conventions (DESIGN "Shared conventions")
----------------------------------------------------
World frame z-up (x north, y west, z up); body frame FLU. Euler angles xi = (phi, theta, psi)
with R(xi) = Rz(psi) Ry(theta) Rx(phi), eq. (14). The thrust direction in the world is

    R e3 = (cos(psi) sin(theta) cos(phi) + sin(psi) sin(phi),
            sin(psi) sin(theta) cos(phi) - cos(psi) sin(phi),
            cos(theta) cos(phi)),

so with psi = 0 a positive pitch theta tilts thrust towards +x and a positive roll phi tilts
it towards -y.

Rotor layout implied by the mixing matrix (15b) in FLU (torque r x F = (y F, -x F, 0)):
motor 1 front-right, 2 rear-right, 3 rear-left, 4 front-left; motors 1 and 3 spin
counter-clockwise seen from above (reaction torque -k_t Omega^2 about z), 2 and 4 clockwise.
The moment arm about x and y is l = D / (2 sqrt 2), D the motor-to-motor frame diameter.

Deviations from the printed equations (the extracted text has sign errors; each choice is
derived from (13)-(15) so the loop is stable and moves the right way):

1. (19), roll: positive phi accelerates towards -y, so phi_des = -K_v (v_y,des - v_y).
2. (17), roll column: printed "-u_phi" on all four motors produces no roll torque. With
   (15b), tau_x grows with Omega_3^2 + Omega_4^2 - Omega_1^2 - Omega_2^2, so motors 1, 2 get
   -u_phi and motors 3, 4 get +u_phi. The theta column (-, +, +, -) matches tau_y and the psi
   column (-, +, -, +) matches tau_z as printed.
3. (21), yaw: with (17)'s psi column a positive u_psi gives a positive tau_z, so the rate
   loop is u_psi = +k_psi (omega_z,des - omega_z); the printed minus sign would be unstable.
4. Heading: (19)-(20) compare world-frame velocities with body tilts, which is only right at
   psi = 0. The velocity error is rotated into the heading frame (Rz(-psi)) first, so the
   controller works at any yaw (the daemon commands yaw rate).
5. Tilt limit: the desired tilt vector (phi_des, theta_des) is limited in norm to
   max_tilt_rad (PX4's MPC_TILTMAX_AIR / acceleration limit; the paper is silent).
6. u_hover(phi, theta) is the per-motor voltage that makes the total thrust times
   cos(phi) cos(theta) equal m g at the steady state of (16):
   Omega_h^2 = m g / (4 k_f cos(phi) cos(theta)), u_hover = Omega_h / K_v + K_v R k_t Omega_h^2.
   cos(phi) cos(theta) is floored at MIN_TILT_COS so the compensation stays bounded.
7. Voltages are clipped to [V_min, V_max] after mixing (the ESC cannot do better).
8. An optional linear aerodynamic drag -c v (c = drag_coeff_kgps, 0 for the paper preset) and
   the external force force_w act on the centre of mass in (13a).
9. The motor drag in (16) uses k_t Omega |Omega| so the sign stays physical if Omega < 0.
10. (Removed: the two-slope velocity gain of the old px4 preset; PX4's own loop, deviation
    12, replaced it.)
11. The yaw-rate command is limited to max_yaw_rate_radps (PX4's MC_YAWRATE_MAX, 200 deg/s):
    the roll/pitch PD acts on Euler angles, which stops working when the body spins fast
    about z (at ~6 rad/s a 0.5 rad tilt diverges).
12. PX4's loop (p[P_LOOP] = 1, the px4-v1.16 preset) replaces the velocity part of (18)-(20)
    by PX4 v1.16's PositionControl, in the core frame (z-up): velocity PID in acceleration
    units a = P e + I - D dv_f/dt, e = v_sp - v, with its integral I (state 16:19) and the
    velocity derivative through PX4's first-order low-pass at MPC_VELD_LP (filtered velocity
    v_f, state 19:22, dv_f/dt = w_c (v - v_f)); the thrust direction along (a_x, a_y, g)
    (MPC_ACC_DECOUPLE: vertical demand does not tilt), its tilt limited to max_tilt_rad; the
    collective thrust m (g + a_z) / cos(tilt), limited to [thr_min, 1] x the airframe's
    maximum; the attitude target that points the thrust there, flown by (19)-(21)'s PD loops.
    Anti-windup as PX4: the vertical integral stops while the thrust saturates in the
    error's direction and stays within +-g; while the tilt limit clips the horizontal
    demand the integral input is reduced by (2 / P) (a_demanded - a_produced).
13. Position setpoints (both loops): a setpoint may carry a position p_sp with the velocity as
    its feed-forward, v_sp = v_ff + K_p (p_sp - p) (PX4's position P, MPC_XY_P / MPC_Z_P),
    which the backup uses to hold a point (p[P_BACKUP_HOLD] = 1).
Rotor gyroscopic torques are neglected, as in the paper. The kernels carry MODEL_DIM = 22
entries: the paper's 16 states, then the PX4 loop's integral and filtered velocity (their
derivatives are 0 under the paper's cascade).

Hover check for the default airframe: Omega_h = 509 rad/s (4860 rpm), u_hover = 6.45 V.
"""

from __future__ import annotations

import math

from numba import njit

STATE_DIM = 16  # the paper's vehicle state
MODEL_DIM = 22  # + PX4's velocity integral (3, m/s^2) and filtered velocity (3, m/s)
CMD_DIM = 4
SETPOINT_DIM = 8  # (vx, vy, vz, yaw rate, px, py, pz, position used 0/1)

# State indices.
S_POS = 0
S_VEL = 3
S_EUL = 6
S_RATE = 9
S_MOT = 12
S_INT = 16  # PX4 velocity integral, m/s^2, world z-up
S_VF = 19  # PX4's low-passed velocity (derivative filter state), m/s

# Parameter vector indices (see companion.core.params.ModelParams.as_array).
P_MASS = 0  # kg
P_IXX = 1  # kg m^2
P_IYY = 2  # kg m^2
P_IZZ = 3  # kg m^2
P_ARM = 4  # m, l = D / (2 sqrt 2)
P_KF = 5  # N / (rad/s)^2
P_KT = 6  # N m / (rad/s)^2
P_KV_MOTOR = 7  # rad/s per V
P_RES = 8  # ohm
P_JROT = 9  # kg m^2, J_rot + J_prop
P_VMIN = 10  # V
P_VMAX = 11  # V
P_GRAVITY = 12  # m/s^2
P_DRAG = 13  # kg/s, linear drag coefficient
P_K_VZ = 14  # V per m/s
P_K_V = 15  # rad per m/s
P_K_PHI = 16  # V per rad
P_KD_PHI = 17  # V per rad/s
P_K_THETA = 18  # V per rad
P_KD_THETA = 19  # V per rad/s
P_KD_PSI = 20  # V per rad/s
P_MAX_TILT = 21  # rad
P_MAX_YAW_RATE = 22  # rad/s, limit of the commanded yaw rate
# Derived entries (reciprocals: divisions cost more than the rest of the arithmetic), filled
# by fill_derived() from the entries above; ModelParams.as_array() calls it. Whoever edits a
# parameter vector in place must call fill_derived() again.
P_INV_MASS = 23  # 1/kg
P_INV_IXX = 24  # 1/(kg m^2)
P_INV_IYY = 25
P_INV_IZZ = 26
P_INV_KV = 27  # V s/rad, back-EMF constant 1/K_v
P_INV_KVR = 28  # 1/(K_v R)
P_INV_JROT = 29  # 1/(kg m^2)
P_HOVER_OMEGA2 = 30  # (rad/s)^2, m g / (4 k_f)
P_V_DRAG = 31  # V/(rad/s)^2, K_v R k_t: steady-state voltage per Omega^2
# PX4's loop (deviation 12) and the backup (deviation 13): primary entries.
P_LOOP = 32  # 0: the paper's cascade (17)-(21); 1: PX4 v1.16's velocity PID
P_XY_P = 33  # 1/s, MPC_XY_P
P_Z_P = 34  # 1/s, MPC_Z_P
P_XY_VP = 35  # 1/s, MPC_XY_VEL_P_ACC
P_XY_VI = 36  # 1/s^2, MPC_XY_VEL_I_ACC
P_XY_VD = 37  # -, MPC_XY_VEL_D_ACC
P_Z_VP = 38  # 1/s, MPC_Z_VEL_P_ACC
P_Z_VI = 39  # 1/s^2, MPC_Z_VEL_I_ACC
P_Z_VD = 40  # -, MPC_Z_VEL_D_ACC
P_VELD_WC = 41  # rad/s, 2 pi MPC_VELD_LP
P_THR_MIN = 42  # -, MPC_THR_MIN as a fraction of the maximum thrust
P_BACKUP_HOLD = 43  # 1: the backup holds a position; 0: zero velocity (the paper's)
# Derived.
P_T_MAX = 44  # N, four motors' thrust at voltage_max_v (steady state of (16))
P_TAN_TILT = 45  # tan(max_tilt_rad)
PARAM_DIM = 46

# rollout's k_fine for a rollout whose steps are all dt_s long.
UNIFORM = 1 << 62
# Floor of cos(phi) cos(theta) in the hover compensation (about 72.5 deg of combined tilt).
MIN_TILT_COS = 0.3

_HALF_DT = 0.5
_SIXTH = 1.0 / 6.0

# Internal helpers are inlined into their callers at numba-IR level: as separate functions
# every call would pass arrays by value with reference-count updates, which cost more than
# the arithmetic (measured: ~4x slower rollouts).
_inline = njit(cache=True, error_model="numpy", inline="always")


@njit(cache=True, error_model="numpy")
def fill_derived(p):
    """Compute the derived entries P_INV_MASS .. P_V_DRAG of p from its primary entries."""
    p[P_INV_MASS] = 1.0 / p[P_MASS]
    p[P_INV_IXX] = 1.0 / p[P_IXX]
    p[P_INV_IYY] = 1.0 / p[P_IYY]
    p[P_INV_IZZ] = 1.0 / p[P_IZZ]
    p[P_INV_KV] = 1.0 / p[P_KV_MOTOR]
    p[P_INV_KVR] = 1.0 / (p[P_KV_MOTOR] * p[P_RES])
    p[P_INV_JROT] = 1.0 / p[P_JROT]
    p[P_HOVER_OMEGA2] = p[P_MASS] * p[P_GRAVITY] / (4.0 * p[P_KF])
    p[P_V_DRAG] = p[P_KV_MOTOR] * p[P_RES] * p[P_KT]
    # Steady motor speed at V_max: V = Omega / K_v + K_v R k_t Omega^2, solved for Omega.
    b = p[P_INV_KV]
    a = p[P_V_DRAG]
    omega_max = (-b + math.sqrt(b * b + 4.0 * a * p[P_VMAX])) / (2.0 * a)
    p[P_T_MAX] = 4.0 * p[P_KF] * omega_max * omega_max
    p[P_TAN_TILT] = math.tan(p[P_MAX_TILT])


@_inline
def _sc(a):
    return math.sin(a), math.cos(a)


@_inline
def hover_motor_speed(p, cos_tilt):
    """Motor speed (rad/s) at which four motors carry m g / cos_tilt."""
    c = max(cos_tilt, MIN_TILT_COS)
    return math.sqrt(p[P_HOVER_OMEGA2] / c)


@_inline
def steady_voltage(p, omega):
    """Voltage holding motor speed omega at steady state of eq. (16)."""
    return omega * p[P_INV_KV] + p[P_V_DRAG] * omega * abs(omega)


@_inline
def _attitude_mix(x, p, phi_des, theta_des, r_cmd, u_z):
    """(19)-(21)'s attitude PD loops and the mixer (17): four clipped voltages."""
    u_phi = p[P_K_PHI] * (phi_des - x[6]) - p[P_KD_PHI] * x[9]  # (19)
    u_theta = p[P_K_THETA] * (theta_des - x[7]) - p[P_KD_THETA] * x[10]  # (20)
    r_max = p[P_MAX_YAW_RATE]
    r_des = min(max(r_cmd, -r_max), r_max)  # deviation 11
    u_psi = p[P_KD_PSI] * (r_des - x[11])  # (21), deviation 3
    vmin = p[P_VMIN]
    vmax = p[P_VMAX]
    # (17) with the roll column of deviation 2; clipped (deviation 7).
    v1 = min(max(u_z - u_phi - u_theta - u_psi, vmin), vmax)
    v2 = min(max(u_z - u_phi + u_theta + u_psi, vmin), vmax)
    v3 = min(max(u_z + u_phi + u_theta - u_psi, vmin), vmax)
    v4 = min(max(u_z + u_phi - u_theta + u_psi, vmin), vmax)
    return v1, v2, v3, v4


@_inline
def _cascade_t(x, vx, vy, vz, r_cmd, p, cphi, cth, cpsi, spsi):
    """The paper's velocity cascade (18)-(20) with the sign fixes in the module doc."""
    # Velocity error rotated into the heading frame (deviation 4).
    ex = vx - x[3]
    ey = vy - x[4]
    ehx = cpsi * ex + spsi * ey
    ehy = -spsi * ex + cpsi * ey
    # Gain K_v, limited to max_tilt: scale = tilt / |e|, written so the common case needs no
    # sqrt or division (it sits on the latency chain of every RK4 stage).
    e2 = ehx * ehx + ehy * ehy
    scale = p[P_K_V]
    max_tilt = p[P_MAX_TILT]
    if scale * scale * e2 > max_tilt * max_tilt:
        scale = max_tilt / math.sqrt(e2)
    theta_des = scale * ehx  # (20)
    phi_des = -scale * ehy  # (19), deviation 1
    # (18) with u_hover(phi, theta), deviation 6.
    omega_h = hover_motor_speed(p, cphi * cth)
    u_z = p[P_K_VZ] * (vz - x[5]) + steady_voltage(p, omega_h)
    return _attitude_mix(x, p, phi_des, theta_des, r_cmd, u_z)


@_inline
def _px4_t(x, vx, vy, vz, r_cmd, p, cpsi, spsi):
    """PX4 v1.16's velocity PID and thrust/attitude target (deviation 12).

    Returns the four voltages, the integral's derivative (3) and the filtered velocity's (3).
    """
    g = p[P_GRAVITY]
    wc = p[P_VELD_WC]
    dfx = wc * (x[3] - x[19])
    dfy = wc * (x[4] - x[20])
    dfz = wc * (x[5] - x[21])
    ex = vx - x[3]
    ey = vy - x[4]
    ez = vz - x[5]
    kp = p[P_XY_VP]
    kd = p[P_XY_VD]
    ax = kp * ex + x[16] - kd * dfx
    ay = kp * ey + x[17] - kd * dfy
    az = p[P_Z_VP] * ez + x[18] - p[P_Z_VD] * dfz
    # Thrust along (a_x, a_y, g), the tilt limited: |a_xy| <= g tan(max_tilt).
    h2 = ax * ax + ay * ay
    h_max = g * p[P_TAN_TILT]
    hx = ax
    hy = ay
    if h2 > h_max * h_max:
        f = h_max / math.sqrt(h2)
        hx = ax * f
        hy = ay * f
    inv_n = 1.0 / math.sqrt(hx * hx + hy * hy + g * g)
    bx = hx * inv_n
    by = hy * inv_n
    bz = g * inv_n
    t_max = p[P_T_MAX]
    t_min = p[P_THR_MIN] * t_max
    thrust = p[P_MASS] * (g + az) / bz
    sat_z = 0
    if thrust >= t_max:
        thrust = t_max
        sat_z = 1
    elif thrust <= t_min:
        thrust = t_min
        sat_z = -1
    # Anti-windup: vertical while saturated in the error's direction, horizontal tracking.
    if (sat_z > 0 and ez > 0.0) or (sat_z < 0 and ez < 0.0):
        ez = 0.0
    acc = thrust * p[P_INV_MASS]
    prod_x = acc * bx
    prod_y = acc * by
    if h2 > prod_x * prod_x + prod_y * prod_y:
        arw = 2.0 / kp
        ex -= arw * (ax - prod_x)
        ey -= arw * (ay - prod_y)
    di_x = p[P_XY_VI] * ex
    di_y = p[P_XY_VI] * ey
    di_z = p[P_Z_VI] * ez
    if (x[18] >= g and di_z > 0.0) or (x[18] <= -g and di_z < 0.0):
        di_z = 0.0
    # Attitude that points the thrust (heading frame): R e3 = (s_th c_phi, -s_phi, c_th c_phi).
    bxh = cpsi * bx + spsi * by
    byh = -spsi * bx + cpsi * by
    phi_des = -math.asin(min(1.0, max(-1.0, byh)))
    theta_des = math.atan2(bxh, bz)
    omega = math.sqrt(thrust / (4.0 * p[P_KF]))
    v1, v2, v3, v4 = _attitude_mix(x, p, phi_des, theta_des, r_cmd, steady_voltage(p, omega))
    return v1, v2, v3, v4, di_x, di_y, di_z, dfx, dfy, dfz


@_inline
def _control_t(x, sp, p, cphi, cth, cpsi, spsi):
    """The selected loop on setpoint sp: voltages (4), d integral (3), d filtered velocity (3)."""
    vx = sp[0]
    vy = sp[1]
    vz = sp[2]
    if sp[7] > 0.5:  # position given: PX4's position P (deviation 13)
        kxy = p[P_XY_P]
        vx += kxy * (sp[4] - x[0])
        vy += kxy * (sp[5] - x[1])
        vz += p[P_Z_P] * (sp[6] - x[2])
    if p[P_LOOP] > 0.5:
        return _px4_t(x, vx, vy, vz, sp[3], p, cpsi, spsi)
    v1, v2, v3, v4 = _cascade_t(x, vx, vy, vz, sp[3], p, cphi, cth, cpsi, spsi)
    return v1, v2, v3, v4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0


@_inline
def _sp_from(cmd):
    """A velocity command (4,) as a setpoint tuple (no position)."""
    return (cmd[0], cmd[1], cmd[2], cmd[3], 0.0, 0.0, 0.0, 0.0)


@njit(cache=True, error_model="numpy")
def _voltages(x, sp, p):
    _, cphi = _sc(x[6])
    _, cth = _sc(x[7])
    spsi, cpsi = _sc(x[8])
    c = _control_t(x, sp, p, cphi, cth, cpsi, spsi)
    return c[0], c[1], c[2], c[3]


@njit(cache=True, error_model="numpy")
def controller_voltages(x, cmd, p, volts_out):
    """Write the four clipped motor voltages (V) of the loop for velocity command cmd (4,) in
    state x (MODEL_DIM,) into volts_out (4,)."""
    v1, v2, v3, v4 = _voltages(x, _sp_from(cmd), p)
    volts_out[0] = v1
    volts_out[1] = v2
    volts_out[2] = v3
    volts_out[3] = v4


@njit(cache=True, error_model="numpy")
def _plant(x, v1, v2, v3, v4, p, fx, fy, fz, out):
    """Open-loop derivative: motors (16), mixing (15), rigid body (13) with T(xi) (14)."""
    sphi, cphi = _sc(x[6])
    sth, cth = _sc(x[7])
    spsi, cpsi = _sc(x[8])
    d = _plant_t(x, v1, v2, v3, v4, p, fx, fy, fz, sphi, cphi, sth, cth, spsi, cpsi)
    _store(d, out)


@_inline
def _plant_t(x, v1, v2, v3, v4, p, fx, fy, fz, sphi, cphi, sth, cth, spsi, cpsi):
    """_plant with the attitude's sin/cos precomputed; returns dx/dt as a 16-tuple.

    x may be an array or a 16-tuple: the RK4 stages keep the state in tuples (registers),
    which halves the cost of a step against stage arrays in memory.
    """
    wx = x[9]
    wy = x[10]
    wz = x[11]
    o1 = x[12]
    o2 = x[13]
    o3 = x[14]
    o4 = x[15]
    s1 = o1 * abs(o1)
    s2 = o2 * abs(o2)
    s3 = o3 * abs(o3)
    s4 = o4 * abs(o4)
    kf = p[P_KF]
    kt = p[P_KT]
    arm = p[P_ARM]
    inv_m = p[P_INV_MASS]
    # (15a), (15b)
    f_z = kf * (s1 + s2 + s3 + s4)
    tau_x = arm * kf * (-s1 - s2 + s3 + s4)
    tau_y = arm * kf * (-s1 + s2 + s3 - s4)
    tau_z = kt * (-s1 + s2 - s3 + s4)
    # (13a): R e3 for R = Rz Ry Rx.
    bx = cpsi * sth * cphi + spsi * sphi
    by = spsi * sth * cphi - cpsi * sphi
    bz = cth * cphi
    drag = p[P_DRAG]
    ax = (f_z * bx - drag * x[3] + fx) * inv_m
    ay = (f_z * by - drag * x[4] + fy) * inv_m
    az = (f_z * bz - drag * x[5] + fz) * inv_m - p[P_GRAVITY]
    # (13b), (14)
    sec = 1.0 / cth
    tth = sth * sec
    d_phi = wx + sphi * tth * wy + cphi * tth * wz
    d_theta = cphi * wy - sphi * wz
    d_psi = sec * (sphi * wy + cphi * wz)
    # (13c) with diagonal J: J w' = tau - w x (J w)
    ixx = p[P_IXX]
    iyy = p[P_IYY]
    izz = p[P_IZZ]
    d_wx = (tau_x - (wy * izz * wz - wz * iyy * wy)) * p[P_INV_IXX]
    d_wy = (tau_y - (wz * ixx * wx - wx * izz * wz)) * p[P_INV_IYY]
    d_wz = (tau_z - (wx * iyy * wy - wy * ixx * wx)) * p[P_INV_IZZ]
    # (16)
    inv_kv = p[P_INV_KV]
    inv_kvr = p[P_INV_KVR]
    inv_j = p[P_INV_JROT]
    return (
        x[3],
        x[4],
        x[5],
        ax,
        ay,
        az,
        d_phi,
        d_theta,
        d_psi,
        d_wx,
        d_wy,
        d_wz,
        (inv_kvr * (v1 - o1 * inv_kv) - kt * s1) * inv_j,
        (inv_kvr * (v2 - o2 * inv_kv) - kt * s2) * inv_j,
        (inv_kvr * (v3 - o3 * inv_kv) - kt * s3) * inv_j,
        (inv_kvr * (v4 - o4 * inv_kv) - kt * s4) * inv_j,
    )


@_inline
def _load(x):
    """The state array x (MODEL_DIM,) as a MODEL_DIM-tuple."""
    return (
        x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], x[8], x[9], x[10],
        x[11], x[12], x[13], x[14], x[15], x[16], x[17], x[18], x[19], x[20], x[21],
    )  # fmt: skip


@_inline
def _store(t, out):
    for i in range(len(t)):
        out[i] = t[i]


@_inline
def _axpy(x, k, h):
    """x + h k for MODEL_DIM-tuples."""
    return (
        x[0] + h * k[0],
        x[1] + h * k[1],
        x[2] + h * k[2],
        x[3] + h * k[3],
        x[4] + h * k[4],
        x[5] + h * k[5],
        x[6] + h * k[6],
        x[7] + h * k[7],
        x[8] + h * k[8],
        x[9] + h * k[9],
        x[10] + h * k[10],
        x[11] + h * k[11],
        x[12] + h * k[12],
        x[13] + h * k[13],
        x[14] + h * k[14],
        x[15] + h * k[15],
        x[16] + h * k[16],
        x[17] + h * k[17],
        x[18] + h * k[18],
        x[19] + h * k[19],
        x[20] + h * k[20],
        x[21] + h * k[21],
    )


@_inline
def _rk4_sum(x, a, b, c, d, h):
    """x + h (a + 2 b + 2 c + d) for MODEL_DIM-tuples."""
    return (
        x[0] + h * (a[0] + 2.0 * b[0] + 2.0 * c[0] + d[0]),
        x[1] + h * (a[1] + 2.0 * b[1] + 2.0 * c[1] + d[1]),
        x[2] + h * (a[2] + 2.0 * b[2] + 2.0 * c[2] + d[2]),
        x[3] + h * (a[3] + 2.0 * b[3] + 2.0 * c[3] + d[3]),
        x[4] + h * (a[4] + 2.0 * b[4] + 2.0 * c[4] + d[4]),
        x[5] + h * (a[5] + 2.0 * b[5] + 2.0 * c[5] + d[5]),
        x[6] + h * (a[6] + 2.0 * b[6] + 2.0 * c[6] + d[6]),
        x[7] + h * (a[7] + 2.0 * b[7] + 2.0 * c[7] + d[7]),
        x[8] + h * (a[8] + 2.0 * b[8] + 2.0 * c[8] + d[8]),
        x[9] + h * (a[9] + 2.0 * b[9] + 2.0 * c[9] + d[9]),
        x[10] + h * (a[10] + 2.0 * b[10] + 2.0 * c[10] + d[10]),
        x[11] + h * (a[11] + 2.0 * b[11] + 2.0 * c[11] + d[11]),
        x[12] + h * (a[12] + 2.0 * b[12] + 2.0 * c[12] + d[12]),
        x[13] + h * (a[13] + 2.0 * b[13] + 2.0 * c[13] + d[13]),
        x[14] + h * (a[14] + 2.0 * b[14] + 2.0 * c[14] + d[14]),
        x[15] + h * (a[15] + 2.0 * b[15] + 2.0 * c[15] + d[15]),
        x[16] + h * (a[16] + 2.0 * b[16] + 2.0 * c[16] + d[16]),
        x[17] + h * (a[17] + 2.0 * b[17] + 2.0 * c[17] + d[17]),
        x[18] + h * (a[18] + 2.0 * b[18] + 2.0 * c[18] + d[18]),
        x[19] + h * (a[19] + 2.0 * b[19] + 2.0 * c[19] + d[19]),
        x[20] + h * (a[20] + 2.0 * b[20] + 2.0 * c[20] + d[20]),
        x[21] + h * (a[21] + 2.0 * b[21] + 2.0 * c[21] + d[21]),
    )


@njit(cache=True, error_model="numpy")
def plant_derivative(x, volts, p, force_w, out):
    """Open-loop derivative for given motor voltages volts (4,), already clipped by the caller."""
    _plant(x, volts[0], volts[1], volts[2], volts[3], p, force_w[0], force_w[1], force_w[2], out)


@_inline
def _closed_t(x, sp, p, fx, fy, fz):
    """Closed-loop derivative as a MODEL_DIM-tuple; the attitude's sin/cos computed once."""
    sphi, cphi = _sc(x[6])
    sth, cth = _sc(x[7])
    spsi, cpsi = _sc(x[8])
    return _closed_tt(x, sp, p, fx, fy, fz, sphi, cphi, sth, cth, spsi, cpsi)


@_inline
def _closed_tt(x, sp, p, fx, fy, fz, sphi, cphi, sth, cth, spsi, cpsi):
    c = _control_t(x, sp, p, cphi, cth, cpsi, spsi)
    d = _plant_t(x, c[0], c[1], c[2], c[3], p, fx, fy, fz, sphi, cphi, sth, cth, spsi, cpsi)
    return (
        d[0], d[1], d[2], d[3], d[4], d[5], d[6], d[7], d[8], d[9], d[10], d[11],
        d[12], d[13], d[14], d[15], c[4], c[5], c[6], c[7], c[8], c[9],
    )  # fmt: skip


_I2, _I6, _I12, _I20, _I30, _I42, _I56, _I72 = (
    1.0 / 2.0,
    1.0 / 6.0,
    1.0 / 12.0,
    1.0 / 20.0,
    1.0 / 30.0,
    1.0 / 42.0,
    1.0 / 56.0,
    1.0 / 72.0,
)


@_inline
def _sc_shift(s, c, d):
    """(sin(a + d), cos(a + d)) from s = sin a, c = cos a.

    An RK4 stage moves an angle by d = h * rate, almost always |d| < 0.1 rad, where Taylor
    series to d^9 / d^8 are exact to ~1e-17: three of the four stages then need no libm call.
    """
    if abs(d) < 0.1:
        z = d * d
        sd = d * (1.0 - z * _I6 * (1.0 - z * _I20 * (1.0 - z * _I42 * (1.0 - z * _I72))))
        cd = 1.0 - z * _I2 * (1.0 - z * _I12 * (1.0 - z * _I30 * (1.0 - z * _I56)))
    else:
        sd = math.sin(d)
        cd = math.cos(d)
    return s * cd + c * sd, c * cd - s * sd


@njit(cache=True, error_model="numpy")
def derivative(x, sp, p, force_w, out):
    """Closed-loop derivative dx/dt (MODEL_DIM,) of the model under setpoint sp
    (SETPOINT_DIM,: velocity, yaw rate, position, position used).

    force_w (3,) is an external force on the centre of mass in newtons, world frame.
    """
    t = (sp[0], sp[1], sp[2], sp[3], sp[4], sp[5], sp[6], sp[7])
    _store(_closed_t(x, t, p, force_w[0], force_w[1], force_w[2]), out)


@_inline
def _rk4_t(x, spt, p, fx, fy, fz, dt_s):
    """One classic RK4 step on a MODEL_DIM-tuple state under setpoint tuple sp.

    The stages' sin/cos come from the step start's by the angle-addition formula
    (_sc_shift), so a step costs three libm sin/cos pairs instead of twelve.
    """
    h = _HALF_DT * dt_s
    sf, cf = _sc(x[6])
    st, ct = _sc(x[7])
    sp, cp = _sc(x[8])
    k1 = _closed_tt(x, spt, p, fx, fy, fz, sf, cf, st, ct, sp, cp)
    sf2, cf2 = _sc_shift(sf, cf, h * k1[6])
    st2, ct2 = _sc_shift(st, ct, h * k1[7])
    sp2, cp2 = _sc_shift(sp, cp, h * k1[8])
    k2 = _closed_tt(_axpy(x, k1, h), spt, p, fx, fy, fz, sf2, cf2, st2, ct2, sp2, cp2)
    sf3, cf3 = _sc_shift(sf, cf, h * k2[6])
    st3, ct3 = _sc_shift(st, ct, h * k2[7])
    sp3, cp3 = _sc_shift(sp, cp, h * k2[8])
    k3 = _closed_tt(_axpy(x, k2, h), spt, p, fx, fy, fz, sf3, cf3, st3, ct3, sp3, cp3)
    sf4, cf4 = _sc_shift(sf, cf, dt_s * k3[6])
    st4, ct4 = _sc_shift(st, ct, dt_s * k3[7])
    sp4, cp4 = _sc_shift(sp, cp, dt_s * k3[8])
    k4 = _closed_tt(_axpy(x, k3, dt_s), spt, p, fx, fy, fz, sf4, cf4, st4, ct4, sp4, cp4)
    return _rk4_sum(x, k1, k2, k3, k4, _SIXTH * dt_s)


@njit(cache=True, error_model="numpy")
def rk4_step(x, sp, p, force_w, dt_s):
    """One classic RK4 step of the closed loop under setpoint sp (SETPOINT_DIM,); x
    (MODEL_DIM,) updated in place."""
    t = (sp[0], sp[1], sp[2], sp[3], sp[4], sp[5], sp[6], sp[7])
    _store(_rk4_t(_load(x), t, p, force_w[0], force_w[1], force_w[2], dt_s), x)


@njit(cache=True, error_model="numpy")
def rollout(
    x0, cmd_a, steps_a, cmd_b, steps_b, anchor, p, dt_s, n_backup, traj, k_fine, dt_coarse_s
):  # fmt: skip
    """Backup-flow rollout of a plan; the one rollout of the model (the filter's plans, the
    model's stopping distances and the fits all use it). Returns the number of steps n.

    Steps 0 .. k_fine - 1 are dt_s long, later ones dt_coarse_s (the filter's two-rate
    schedule: fine through the commands and the backup's attitude transient, coarse where
    only the slow position and integral modes are left; k_fine >= n: uniform dt_s).
    traj[0] = x0 (MODEL_DIM,); then steps_a RK4 steps under velocity command cmd_a (4,),
    steps_b under cmd_b (4,), then n_backup steps of the backup, all with zero external force.
    The backup is zero velocity and yaw rate, or, with p[P_BACKUP_HOLD] = 1, a hold of the
    position where it begins. anchor (4,) says whether a hold is already under way (anchor[3]
    > 0.5, with p[P_BACKUP_HOLD] = 1): then the first segment (the setpoint still in flight)
    is that hold of anchor[0:3] instead of cmd_a, and a plan with steps_b = 0 (no new
    candidate) continues it. traj has >= n + 1 rows of MODEL_DIM. A state outside the
    model's domain (|theta| -> pi/2, absurd speeds) may produce non-finite rows: callers must
    treat a non-finite trajectory as unsafe.
    """
    s = _load(x0)
    _store(s, traj[0])
    hold = p[P_BACKUP_HOLD] > 0.5
    active = hold and anchor[3] > 0.5
    held = (0.0, 0.0, 0.0, 0.0, anchor[0], anchor[1], anchor[2], 1.0)
    sp_a = (cmd_a[0], cmd_a[1], cmd_a[2], cmd_a[3], 0.0, 0.0, 0.0, 0.0)
    if active:
        sp_a = held
    sp_b = (cmd_b[0], cmd_b[1], cmd_b[2], cmd_b[3], 0.0, 0.0, 0.0, 0.0)
    backup = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    k_b = steps_a + steps_b
    n = k_b + n_backup
    if hold and k_b == 0:
        backup = held if active else (0.0, 0.0, 0.0, 0.0, s[0], s[1], s[2], 1.0)
    for k in range(n):
        # One inlined copy of the step: select the setpoint, not the code path.
        if k < steps_a:
            sp = sp_a
        elif k < k_b:
            sp = sp_b
        else:
            sp = backup
        s = _rk4_t(s, sp, p, 0.0, 0.0, 0.0, dt_s if k < k_fine else dt_coarse_s)
        _store(s, traj[k + 1])
        if hold and k + 1 == k_b:
            if active and steps_b == 0:
                backup = held
            else:
                backup = (0.0, 0.0, 0.0, 0.0, s[0], s[1], s[2], 1.0)
    return n
