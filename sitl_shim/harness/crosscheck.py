"""Cross-check of the two independent formulations of eqs. (13)-(21) (DESIGN.md §2, §7).

Test harness: this module imports both ``sitl_shim`` (the truth, NED/FRD) and ``companion``
(the guard's prediction model, core z-up frame / FLU) on purpose. Nothing else in either
package does.

Mapping (shim ``AirframeParams`` / ``ControllerGains`` -> companion ``ModelParams``):

=============================  ==================================  ==========================
shim                           companion                           note
=============================  ==================================  ==========================
mass_kg                        airframe.mass_kg
ixx/iyy/izz_kgm2               airframe.inertia_kgm2
frame_diameter_m               airframe.frame_diameter_m           both use l = D / (2 sqrt 2)
body_radius_m                  airframe.vehicle_radius_m
k_f_n_per_radps2, k_t_...      airframe.k_f, airframe.k_t
motor_kv_radps_per_v           airframe.motor_kv
motor_resistance_ohm           airframe.motor_resistance_ohm
rotor_inertia_kgm2             airframe.rotor_inertia_kgm2
voltage_min_v / voltage_max_v  airframe.voltage_min_v / _max_v
drag_linear_xy = drag_linear_z airframe.drag_coeff_kgps            companion drag is isotropic
gravity_mps2                   gravity_mps2
kp_vz_v_per_mps                gains.K_vz
kp_vxy_rad_per_mps             gains.K_v
kp/kd_roll, kp/kd_pitch        gains.K_phi/k_phi, K_theta/k_theta
kd_yaw_v_per_radps             gains.k_psi
tilt_limit_rad(g)              gains.max_tilt_rad                  min(max_tilt, atan(a/g))
max_yaw_rate_radps             gains.max_yaw_rate_radps
=============================  ==================================  ==========================

Terms only one side has (switched off on the shim side for the tight comparison by
:func:`comparable_shim_params`): the shim's quadratic body drag, anisotropic linear drag,
angular damping, the ground plane (flights start 50 m up). Remaining structural differences,
outside the compared envelope: the hover-compensation floor of cos(phi) cos(theta)
(companion 0.3, shim 0.5; tilts < 60 deg never reach either), the motor model's sign handling
at Omega < 0 (companion ``Omega |Omega|``, shim clamps at 0; motors never stop here), yaw
wrapping (the shim wraps to (-pi, pi]; compared modulo 2 pi).

Integration. The companion integrates the closed loop with RK4, the controller evaluated
at every stage; the shim's runtime holds the voltages over each physics step (zero-order
hold, as a real ESC does). :func:`shim_rollout` offers both: ``"stagewise"`` (the shim's
own derivative and controller kernels inside the same RK4 scheme: any difference is a
formulation difference) and ``"zoh"`` (the shim's public ``QuadrotorPhysics`` +
``VelocityController`` exactly as the simulator runs them; differs by O(dt) from the
stage-wise flow).

Frames: core (x, y, z) = (n, -e, -d); core Euler (phi, theta, psi) = (roll, -pitch, -yaw);
core body rates (p, -q, -r); motor numbering is the same on both sides.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from companion.core.model import PredictionModel
from companion.core.params import Airframe, ModelParams, VelocityControllerGains
from sitl_shim import control as _shim_control
from sitl_shim import physics as _shim_physics
from sitl_shim.control import VelocityController
from sitl_shim.params import AirframeParams, ControllerGains
from sitl_shim.physics import QuadrotorPhysics

_FLIP3 = np.array([1.0, -1.0, -1.0])
# State-vector sign pattern between the shim (NED/FRD) and the core (z-up/FLU).
_STATE_SIGNS = np.concatenate([_FLIP3, _FLIP3, _FLIP3, _FLIP3, np.ones(4)])

__all__ = [
    "comparable_shim_params",
    "companion_params_from_shim",
    "core_to_shim_state",
    "compare_derivatives",
    "compare_rollouts",
    "companion_rollout",
    "shim_params_from_companion",
    "shim_rollout",
    "shim_to_core_state",
]


# ----------------------------------------------------------------------------- parameters


def comparable_shim_params(
    airframe: AirframeParams, gains: ControllerGains, *, drag_kgps: float = 0.0
) -> tuple[AirframeParams, ControllerGains]:
    """The shim's parameters with every term the companion lacks switched off.

    ``drag_kgps``: isotropic linear drag left on both sides (0 = none), N/(m/s).
    The acceleration limit is folded into ``max_tilt_rad`` so both sides see one tilt limit.
    """
    af = replace(
        airframe,
        drag_linear_xy_n_per_mps=float(drag_kgps),
        drag_linear_z_n_per_mps=float(drag_kgps),
        drag_quadratic_n_per_mps2=0.0,
        drag_angular_nm_per_radps=0.0,
        ground_z_ned_m=1.0e3,  # far below every compared flight
    ).validate()
    tilt = gains.tilt_limit_rad(af.gravity_mps2)
    g = replace(
        gains,
        max_tilt_rad=tilt,
        max_accel_xy_mps2=50.0,  # atan(50 / g) = 79 deg: inactive, the tilt limit rules
    ).validate()
    return af, g


def companion_params_from_shim(
    airframe: AirframeParams, gains: ControllerGains, name: str = "from-shim"
) -> ModelParams:
    """A companion ``ModelParams`` with the shim's numbers (mapping in the module doc).

    Raises ValueError when the shim uses a term the companion cannot represent
    (anisotropic or quadratic drag, angular damping).
    """
    af, g = airframe, gains
    if af.drag_linear_xy_n_per_mps != af.drag_linear_z_n_per_mps:
        raise ValueError("companion drag is isotropic: drag_linear_xy must equal drag_linear_z")
    for key in ("drag_quadratic_n_per_mps2", "drag_angular_nm_per_radps"):
        if getattr(af, key) != 0.0:
            raise ValueError(f"the companion model has no {key}: use comparable_shim_params")
    cp = ModelParams(
        name=name,
        airframe=Airframe(
            mass_kg=af.mass_kg,
            inertia_kgm2=(af.ixx_kgm2, af.iyy_kgm2, af.izz_kgm2),
            frame_diameter_m=af.frame_diameter_m,
            vehicle_radius_m=af.body_radius_m,
            k_f=af.k_f_n_per_radps2,
            k_t=af.k_t_nm_per_radps2,
            motor_kv=af.motor_kv_radps_per_v,
            motor_resistance_ohm=af.motor_resistance_ohm,
            rotor_inertia_kgm2=af.rotor_inertia_kgm2,
            voltage_min_v=af.voltage_min_v,
            voltage_max_v=af.voltage_max_v,
            drag_coeff_kgps=af.drag_linear_xy_n_per_mps,
        ),
        gains=VelocityControllerGains(
            K_vz=g.kp_vz_v_per_mps,
            K_v=g.kp_vxy_rad_per_mps,
            K_phi=g.kp_roll_v_per_rad,
            k_phi=g.kd_roll_v_per_radps,
            K_theta=g.kp_pitch_v_per_rad,
            k_theta=g.kd_pitch_v_per_radps,
            k_psi=g.kd_yaw_v_per_radps,
            max_tilt_rad=g.tilt_limit_rad(af.gravity_mps2),
            max_yaw_rate_radps=g.max_yaw_rate_radps,
        ),
        gravity_mps2=af.gravity_mps2,
    )
    return cp.validate()


def shim_params_from_companion(mp: ModelParams) -> tuple[AirframeParams, ControllerGains]:
    """The reverse mapping: shim parameters flying the companion's model (the cascade).

    Raises ValueError for a companion model on PX4's loop (``loop = "px4"``), which the
    shim's cascade does not have (the shim flies it as ``sitl_shim.px4_position_control``).
    """
    a, g = mp.airframe, mp.gains
    if mp.loop != "cascade":
        raise ValueError(f"the shim's cascade cannot fly loop = {mp.loop!r}: only 'cascade'")
    af = AirframeParams(
        mass_kg=a.mass_kg,
        ixx_kgm2=a.inertia_kgm2[0],
        iyy_kgm2=a.inertia_kgm2[1],
        izz_kgm2=a.inertia_kgm2[2],
        frame_diameter_m=a.frame_diameter_m,
        body_radius_m=a.vehicle_radius_m,
        k_f_n_per_radps2=a.k_f,
        k_t_nm_per_radps2=a.k_t,
        motor_kv_radps_per_v=a.motor_kv,
        motor_resistance_ohm=a.motor_resistance_ohm,
        rotor_inertia_kgm2=a.rotor_inertia_kgm2,
        voltage_min_v=a.voltage_min_v,
        voltage_max_v=a.voltage_max_v,
        drag_linear_xy_n_per_mps=a.drag_coeff_kgps,
        drag_linear_z_n_per_mps=a.drag_coeff_kgps,
        drag_quadratic_n_per_mps2=0.0,
        drag_angular_nm_per_radps=0.0,
        gravity_mps2=mp.gravity_mps2,
        ground_z_ned_m=1.0e3,
    ).validate()
    gains = ControllerGains(
        kp_vz_v_per_mps=g.K_vz,
        kp_vxy_rad_per_mps=g.K_v,
        kp_roll_v_per_rad=g.K_phi,
        kd_roll_v_per_radps=g.k_phi,
        kp_pitch_v_per_rad=g.K_theta,
        kd_pitch_v_per_radps=g.k_theta,
        kd_yaw_v_per_radps=g.k_psi,
        max_tilt_rad=g.max_tilt_rad,
        max_accel_xy_mps2=50.0,
        max_yaw_rate_radps=g.max_yaw_rate_radps,
    ).validate()
    return af, gains


# ----------------------------------------------------------------------------- frames


def shim_to_core_state(x_ned: object) -> np.ndarray:
    """Shim state (NED/FRD, 16) -> core state (z-up/FLU, 16)."""
    x = np.asarray(x_ned, dtype=np.float64).reshape(-1)
    if x.shape != (16,) or not np.all(np.isfinite(x)):
        raise ValueError(f"x_ned must be 16 finite numbers, got shape {x.shape}")
    return x * _STATE_SIGNS


core_to_shim_state = shim_to_core_state  # the map is an involution


def _core_cmd_to_ned(cmd_core: np.ndarray) -> tuple[np.ndarray, float]:
    return cmd_core[0:3] * _FLIP3, -float(cmd_core[3])


# ----------------------------------------------------------------------------- rollouts

Schedule = Sequence[tuple[float, Sequence[float]]]
"""A command sequence: (duration_s, core command (4,) [vx, vy, vz, yaw_rate]) segments."""


def _expand(schedule: Schedule, dt_s: float) -> np.ndarray:
    rows = []
    for duration_s, cmd in schedule:
        c = np.asarray(cmd, dtype=np.float64).reshape(4)
        n = int(round(float(duration_s) / dt_s))
        if n < 0 or not np.all(np.isfinite(c)):
            raise ValueError(f"bad schedule segment ({duration_s!r}, {cmd!r})")
        rows.extend([c] * n)
    if not rows:
        raise ValueError("empty schedule")
    return np.array(rows)


def companion_rollout(mp: ModelParams, x0_core: object, schedule: Schedule, dt_s: float):
    """Companion trajectory (n + 1, 16), core frame, RK4 with the controller at every stage."""
    model = PredictionModel(mp)
    cmds = _expand(schedule, dt_s)
    traj = np.empty((len(cmds) + 1, 16))
    traj[0] = np.asarray(x0_core, dtype=np.float64)
    x = traj[0]
    for k, c in enumerate(cmds):
        x = model.step(x, c, dt_s)
        traj[k + 1] = x
    return traj


def _shim_closed_derivative(x, v_ned, yaw_rate, P, G, volts, att, dx, f0):
    _shim_control._velocity_control(x, v_ned, yaw_rate, G, P, volts, att)
    _shim_physics._derivative(x, volts, f0, P, False, dx)


def shim_rollout(
    airframe: AirframeParams,
    gains: ControllerGains,
    x0_ned: object,
    schedule: Schedule,
    dt_s: float,
    *,
    mode: str = "stagewise",
) -> np.ndarray:
    """Shim trajectory (n + 1, 16), NED, for a core-frame schedule (converted to NED).

    ``mode="stagewise"``: RK4 with the shim's controller (eqs. (17)-(21), NED) evaluated at
    every stage on the shim's derivative (eqs. (13)-(16), NED). ``mode="zoh"``: the shim's
    runtime classes, voltages held over each step.
    """
    cmds = _expand(schedule, dt_s)
    x = np.array(x0_ned, dtype=np.float64).reshape(16)
    traj = np.empty((len(cmds) + 1, 16))
    traj[0] = x
    if mode == "zoh":
        phys = QuadrotorPhysics(airframe, state=x)
        ctrl = VelocityController(airframe, gains)
        zero = np.zeros(3)
        for k, c in enumerate(cmds):
            v, r = _core_cmd_to_ned(c)
            phys.step(dt_s, ctrl.voltages(phys.state_view, v, r), zero)
            traj[k + 1] = phys.state_view
        return traj
    if mode != "stagewise":
        raise ValueError(f"mode must be 'stagewise' or 'zoh', got {mode!r}")
    g = gains.validate()
    P = airframe.validate().as_array()
    G = g.as_array()
    volts, att, f0 = np.zeros(4), np.zeros(3), np.zeros(3)
    k1, k2, k3, k4, xt = (np.zeros(16) for _ in range(5))
    for k, c in enumerate(cmds):
        v, r = _core_cmd_to_ned(c)
        _shim_closed_derivative(x, v, r, P, G, volts, att, k1, f0)
        xt[:] = x + 0.5 * dt_s * k1
        _shim_closed_derivative(xt, v, r, P, G, volts, att, k2, f0)
        xt[:] = x + 0.5 * dt_s * k2
        _shim_closed_derivative(xt, v, r, P, G, volts, att, k3, f0)
        xt[:] = x + dt_s * k3
        _shim_closed_derivative(xt, v, r, P, G, volts, att, k4, f0)
        x = x + dt_s * (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0
        traj[k + 1] = x
    return traj


def hover_state_ned(airframe: AirframeParams, position_ned=(0.0, 0.0, -50.0), yaw_rad=0.0):
    """Level hover (shim layout) at ``position_ned`` with the motors at hover speed."""
    x = np.zeros(16)
    x[0:3] = position_ned
    x[8] = yaw_rad
    x[12:16] = airframe.hover_motor_speed_radps()
    return x


# ----------------------------------------------------------------------------- comparisons


def _errors(core_a: np.ndarray, core_b: np.ndarray) -> dict:
    d = core_a - core_b
    d[:, 6:9] = (d[:, 6:9] + math.pi) % (2.0 * math.pi) - math.pi
    return {
        "position_m": float(np.max(np.linalg.norm(d[:, 0:3], axis=1))),
        "velocity_mps": float(np.max(np.linalg.norm(d[:, 3:6], axis=1))),
        "euler_rad": float(np.max(np.abs(d[:, 6:9]))),
        "rates_radps": float(np.max(np.abs(d[:, 9:12]))),
        "motors_radps": float(np.max(np.abs(d[:, 12:16]))),
    }


def compare_rollouts(
    airframe: AirframeParams,
    gains: ControllerGains,
    x0_ned: object,
    schedule: Schedule,
    dt_s: float,
    *,
    mode: str = "stagewise",
) -> dict:
    """Fly both models on the same initial state and schedule; max errors after conversion.

    ``airframe``/``gains`` must be comparable (see :func:`comparable_shim_params`). Returns
    the error maxima (core frame) and both trajectories (``core_companion``, ``core_shim``).
    """
    mp = companion_params_from_shim(airframe, gains)
    x0_ned = np.asarray(x0_ned, dtype=np.float64)
    shim = shim_rollout(airframe, gains, x0_ned, schedule, dt_s, mode=mode)
    comp = companion_rollout(mp, shim_to_core_state(x0_ned), schedule, dt_s)
    shim_core = shim * _STATE_SIGNS
    out = _errors(comp, shim_core)
    out["core_companion"] = comp
    out["core_shim"] = shim_core
    return out


def compare_derivatives(
    airframe: AirframeParams, gains: ControllerGains, x_ned: object, cmd_core: object
) -> dict:
    """Equation-level check at one state: the voltages of (17)-(21) and dx/dt of (13)-(16).

    Returns ``volts_companion``, ``volts_shim`` (4,) and ``dx_companion``, ``dx_shim`` (16,),
    both derivatives in the core frame.
    """
    mp = companion_params_from_shim(airframe, gains)
    model = PredictionModel(mp)
    x = np.asarray(x_ned, dtype=np.float64).reshape(16)
    c = np.asarray(cmd_core, dtype=np.float64).reshape(4)
    v, r = _core_cmd_to_ned(c)
    P, G = airframe.as_array(), gains.as_array()
    volts, att, dx = np.zeros(4), np.zeros(3), np.zeros(16)
    _shim_closed_derivative(x, v, r, P, G, volts, att, dx, np.zeros(3))
    xc = shim_to_core_state(x)
    return {
        "volts_companion": model.voltages(xc, c),
        "volts_shim": volts.copy(),
        "dx_companion": model.derivative(xc, c),
        "dx_shim": dx * _STATE_SIGNS,
    }
