"""A slow, obvious, plain-Python formulation of the prediction model, for tests only.

Written independently of companion.core._model_kernels from the paper's equations (13)-(21)
and the sign fixes documented there: rotation matrices are built and multiplied as matrices,
the mixing (15b) and the controller mixing (17) are explicit matrices, T(xi) is the matrix of
(14), the rigid body uses an explicit cross product. Only floats and lists, no numpy.

The PX4 loop (``loop == "px4"``, deviation 12 of _model_kernels) is written from PX4 v1.16's
PositionControl structure: the tilt limit as an angle (atan2 of the horizontal demand over
g, clipped), the attitude by rotating the thrust direction into the heading frame. Its
states (integral, low-passed velocity) follow the 16 of the paper: 22 in all.
"""

from __future__ import annotations

import math


def _matmul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def _matvec(a, v):
    return [sum(a[i][k] * v[k] for k in range(len(v))) for i in range(len(a))]


def _cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]


def rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]


def rotation(phi, theta, psi):
    """R(xi) = Rz(psi) Ry(theta) Rx(phi), eq. (14)."""
    return _matmul(rot_z(psi), _matmul(rot_y(theta), rot_x(phi)))


class ReferenceModel:
    """The closed loop for a companion.core.params.ModelParams (read as plain floats)."""

    def __init__(self, params):
        af, g = params.airframe, params.gains
        self.m = af.mass_kg
        self.J = list(af.inertia_kgm2)
        self.l = af.frame_diameter_m / (2.0 * math.sqrt(2.0))
        self.kf = af.k_f
        self.kt = af.k_t
        self.Kv_motor = af.motor_kv
        self.R = af.motor_resistance_ohm
        self.Jrot = af.rotor_inertia_kgm2
        self.vmin = af.voltage_min_v
        self.vmax = af.voltage_max_v
        self.drag = af.drag_coeff_kgps
        self.g = params.gravity_mps2
        self.gains = g
        self.px4 = params.px4_loop
        self.loop = params.loop
        self.hold = params.backup == "position_hold"
        # (15b): rows tau_x, tau_y, tau_z; columns Omega_1^2 .. Omega_4^2.
        lk = self.l * self.kf
        self.mix = [[-lk, -lk, lk, lk], [-lk, lk, lk, -lk], [-self.kt, self.kt, -self.kt, self.kt]]
        # (17) with the roll column made consistent with (15b): V = A [u_z, u_phi, u_theta, u_psi]
        self.ctrl_mix = [[1, -1, -1, -1], [1, -1, 1, 1], [1, 1, 1, -1], [1, 1, -1, 1]]

    def u_hover(self, phi, theta):
        c = max(math.cos(phi) * math.cos(theta), 0.3)
        om = math.sqrt(self.m * self.g / (4.0 * self.kf * c))
        return om / self.Kv_motor + self.Kv_motor * self.R * self.kt * om * om

    def velocity_setpoint(self, x, sp):
        """(v_sp, yaw rate) of a setpoint [vx, vy, vz, r, px, py, pz, position used]."""
        v = list(sp[0:3])
        if len(sp) > 4 and sp[7] > 0.5:
            k = [self.px4.MPC_XY_P, self.px4.MPC_XY_P, self.px4.MPC_Z_P]
            v = [v[i] + k[i] * (sp[4 + i] - x[i]) for i in range(3)]
        return v, sp[3]

    def px4_control(self, x, v_sp, r_cmd):
        """PX4 v1.16 velocity PID -> (voltages, d integral, d filtered velocity)."""
        lp, g = self.px4, self.gains
        wc = 2.0 * math.pi * lp.MPC_VELD_LP
        dvf = [wc * (x[3 + i] - x[19 + i]) for i in range(3)]
        e = [v_sp[i] - x[3 + i] for i in range(3)]
        kp = [lp.MPC_XY_VEL_P_ACC, lp.MPC_XY_VEL_P_ACC, lp.MPC_Z_VEL_P_ACC]
        ki = [lp.MPC_XY_VEL_I_ACC, lp.MPC_XY_VEL_I_ACC, lp.MPC_Z_VEL_I_ACC]
        kd = [lp.MPC_XY_VEL_D_ACC, lp.MPC_XY_VEL_D_ACC, lp.MPC_Z_VEL_D_ACC]
        a = [kp[i] * e[i] + x[16 + i] - kd[i] * dvf[i] for i in range(3)]
        a_h = math.hypot(a[0], a[1])
        tilt = min(math.atan2(a_h, self.g), g.max_tilt_rad)
        ux, uy = (a[0] / a_h, a[1] / a_h) if a_h > 0.0 else (0.0, 0.0)
        b = [math.sin(tilt) * ux, math.sin(tilt) * uy, math.cos(tilt)]
        t_max = 4.0 * self.kf * self.omega_at(self.vmax) ** 2
        thrust = self.m * (self.g + a[2]) / b[2]
        sat = 0
        if thrust >= t_max:
            thrust, sat = t_max, 1
        elif thrust <= lp.MPC_THR_MIN * t_max:
            thrust, sat = lp.MPC_THR_MIN * t_max, -1
        e_i = list(e)
        if sat * e[2] > 0.0:
            e_i[2] = 0.0
        produced = [thrust / self.m * b[0], thrust / self.m * b[1]]
        if a[0] ** 2 + a[1] ** 2 > produced[0] ** 2 + produced[1] ** 2:
            for i in range(2):
                e_i[i] -= 2.0 / kp[0] * (a[i] - produced[i])
        di = [ki[i] * e_i[i] for i in range(3)]
        if (x[18] >= self.g and di[2] > 0.0) or (x[18] <= -self.g and di[2] < 0.0):
            di[2] = 0.0
        b_h = _matvec(rot_z(-x[8]), b)
        phi_des = -math.asin(max(-1.0, min(1.0, b_h[1])))
        theta_des = math.atan2(b_h[0], b_h[2])
        om = math.sqrt(thrust / (4.0 * self.kf))
        u_z = om / self.Kv_motor + self.Kv_motor * self.R * self.kt * om * om
        return self.attitude_voltages(x, phi_des, theta_des, r_cmd, u_z), di, dvf

    def omega_at(self, volts):
        """Steady motor speed of (16) at a constant voltage."""
        a = self.Kv_motor * self.R * self.kt
        b = 1.0 / self.Kv_motor
        return (-b + math.sqrt(b * b + 4.0 * a * volts)) / (2.0 * a)

    def attitude_voltages(self, x, phi_des, theta_des, r_cmd, u_z):
        g = self.gains
        u_phi = g.K_phi * (phi_des - x[6]) - g.k_phi * x[9]
        u_theta = g.K_theta * (theta_des - x[7]) - g.k_theta * x[10]
        r_des = min(max(r_cmd, -g.max_yaw_rate_radps), g.max_yaw_rate_radps)
        u_psi = g.k_psi * (r_des - x[11])
        volts = _matvec(self.ctrl_mix, [u_z, u_phi, u_theta, u_psi])
        return [min(max(v, self.vmin), self.vmax) for v in volts]

    def voltages(self, x, cmd):
        g = self.gains
        phi, theta, psi = x[6], x[7], x[8]
        # Velocity error in the heading frame: Rz(-psi) e.
        e = _matvec(rot_z(-psi), [cmd[0] - x[3], cmd[1] - x[4], 0.0])
        e_norm = math.hypot(e[0], e[1])
        if e_norm > g.v_knee_mps:
            tilt = g.K_v_near * g.v_knee_mps + g.K_v * (e_norm - g.v_knee_mps)
        else:
            tilt = g.K_v_near * e_norm
        tilt = min(tilt, g.max_tilt_rad)
        gain = tilt / e_norm if e_norm > 1e-12 else g.K_v
        theta_des = gain * e[0]
        phi_des = -gain * e[1]
        u_z = g.K_vz * (cmd[2] - x[5]) + self.u_hover(phi, theta)
        u_phi = g.K_phi * (phi_des - phi) - g.k_phi * x[9]
        u_theta = g.K_theta * (theta_des - theta) - g.k_theta * x[10]
        r_des = min(max(cmd[3], -g.max_yaw_rate_radps), g.max_yaw_rate_radps)
        u_psi = g.k_psi * (r_des - x[11])
        volts = _matvec(self.ctrl_mix, [u_z, u_phi, u_theta, u_psi])
        return [min(max(v, self.vmin), self.vmax) for v in volts]

    def derivative(self, x, cmd, force=(0.0, 0.0, 0.0)):
        """dx/dt for a 16-state (paper) or 22-state x; cmd a velocity (4) or setpoint (8)."""
        v_sp, r = self.velocity_setpoint(x, cmd)
        extra = []
        if self.loop == "px4":
            volts, di, dvf = self.px4_control(x, v_sp, r)
            extra = di + dvf
        else:
            volts = self.voltages(x, v_sp + [r])
            extra = [0.0] * (len(x) - 16)
        om = x[12:16]
        sq = [o * abs(o) for o in om]
        f_z = self.kf * sum(sq)
        tau = _matvec(self.mix, sq)
        thrust = _matvec(rotation(x[6], x[7], x[8]), [0.0, 0.0, f_z])
        acc = [
            (thrust[i] - self.drag * x[3 + i] + force[i]) / self.m - (self.g if i == 2 else 0.0)
            for i in range(3)
        ]
        phi, theta = x[6], x[7]
        t_mat = [
            [1.0, math.sin(phi) * math.tan(theta), math.cos(phi) * math.tan(theta)],
            [0.0, math.cos(phi), -math.sin(phi)],
            [0.0, math.sin(phi) / math.cos(theta), math.cos(phi) / math.cos(theta)],
        ]
        w = x[9:12]
        xi_dot = _matvec(t_mat, w)
        jw = [self.J[i] * w[i] for i in range(3)]
        gyro = _cross(w, jw)
        w_dot = [(tau[i] - gyro[i]) / self.J[i] for i in range(3)]
        om_dot = [
            ((volts[i] - om[i] / self.Kv_motor) / (self.Kv_motor * self.R) - self.kt * sq[i])
            / self.Jrot
            for i in range(4)
        ]
        return list(x[3:6]) + acc + xi_dot + w_dot + om_dot + extra

    def rk4(self, x, cmd, dt, force=(0.0, 0.0, 0.0)):
        def add(a, b, h):
            return [a[i] + h * b[i] for i in range(len(a))]

        k1 = self.derivative(x, cmd, force)
        k2 = self.derivative(add(x, k1, dt / 2), cmd, force)
        k3 = self.derivative(add(x, k2, dt / 2), cmd, force)
        k4 = self.derivative(add(x, k3, dt), cmd, force)
        return [x[i] + dt / 6 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]) for i in range(len(x))]

    def rollout(self, x0, cmd_hold, hold_steps, dt, n_steps):
        """Hold cmd_hold, then the backup: zero velocity, or a hold of the point where it
        begins. A 16-state x0 gets the PX4 loop's states (zero integral, filtered velocity at
        the velocity) when the loop is px4."""
        x = list(x0)
        if self.loop == "px4" and len(x) == 16:
            x = x + [0.0, 0.0, 0.0] + list(x[3:6])
        traj = [list(x)]
        backup = [0.0] * 8
        for k in range(n_steps):
            if k == hold_steps and self.hold:
                backup = [0.0, 0.0, 0.0, 0.0, x[0], x[1], x[2], 1.0]
            cmd = list(cmd_hold) + [0.0] * 4 if k < hold_steps else backup
            x = self.rk4(x, cmd, dt)
            traj.append(x)
        return [row[: len(x0)] for row in traj]
