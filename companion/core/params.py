"""Parameters of the prediction model (eqs. (13)-(21)): airframe, controller gains, presets.

Every field carries its unit, accepted range and source in its dataclass field metadata
(``unit``, ``range``, ``source``); :func:`describe` prints them as a table. ``validate()``
checks every field against its range and raises ``ValueError`` naming the field, the value
and the accepted range.

The default airframe (the "paper" and "px4-v1.16" presets share it)
------------------------------------------------------------------
A 500 mm-wheelbase quadrotor of the 450/500 class (the paper's "0.5 m in diameter"), 4S
LiPo, 920 KV 2212-size motors, 10 x 4.5 in propellers, 1.5 kg all-up. Numbers and where they
come from:

- mass 1.5 kg: F450-class all-up weight with a 4S 3300 mAh pack, flight controller and a
  light companion computer/sensor (frame ~0.28 kg, 4 motors ~0.22 kg, 4 ESCs ~0.10 kg,
  props ~0.05 kg, battery ~0.37 kg, electronics and sensor ~0.48 kg).
- inertia: computed in :func:`layout_inertia_kgm2` from stated point-mass/box/rod
  assumptions (rotor groups 4 x 93 g at 0.25 m, arms 4 x 45 g rods from 0.04 to 0.25 m,
  0.948 kg central box 0.15 x 0.15 x 0.08 m) -> (0.0161, 0.0161, 0.0313) kg m^2.
- frame diameter D = 0.5 m (motor-to-motor diagonal); the paper's l = D / (2 sqrt 2).
- k_f: static thrust T = C_T rho n^2 d^4 with C_T ~ 0.11 (typical static thrust coefficient
  of 10 x 4.5 in propellers, UIUC Propeller Data Site, Brandt & Selig), rho = 1.225 kg/m^3
  (ISA sea level), d = 0.254 m, n = Omega / (2 pi): k_f = C_T rho d^4 / (4 pi^2) = 1.42e-5.
- k_t: torque Q = C_P / (2 pi) rho n^2 d^5 with C_P ~ 0.045 (same source):
  k_t = C_P rho d^5 / (8 pi^3) = 2.35e-7.
- motor_kv: 920 rpm/V (the motor's rating) = 920 * 2 pi / 60 = 96.34 rad/s per V.
- motor_resistance_ohm 0.20: winding ~0.12 ohm (typical datasheet value for 2212/920 KV)
  plus wiring/ESC ~0.01 ohm plus each motor's share of a 4S pack's ~20 mOhm internal
  resistance (four equal motor currents flow through it: 4 x 0.02 = 0.08 ohm).
  -> hover at ~6.5 V (44 % of 14.8 V), ~1.4 kgf maximum thrust per motor (T/W ~ 3.8).
- rotor_inertia_kgm2 4.0e-5: 13 g plastic 10 in blade as a tapered rod (~3.5e-5) plus an
  outrunner bell of ~20 g at 14 mm (~0.4e-5). Motor time constant at hover ~0.05 s.
- voltage limits 0 .. 14.8 V: an ESC cannot reverse; 4S nominal 3.7 V/cell.
- drag_coeff_kgps: 0 (the paper has no drag); the px4 preset's constrained fit also finds ~0.
- vehicle_radius_m 0.25: the paper's 0.5 m vehicle diameter. The 10 in propeller tips reach
  0.377 m from the centre: the hard margin (0.2 m in the paper) must cover that overhang.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from companion.core import _model_kernels as mk


def _f(unit: str, lo: float, hi: float, source: str, **kw):
    return field(metadata={"unit": unit, "range": (lo, hi), "source": source}, **kw)


def layout_inertia_kgm2(
    rotor_group_kg: float = 0.093,
    rotor_radius_m: float = 0.25,
    arm_kg: float = 0.045,
    arm_inner_m: float = 0.04,
    body_kg: float = 0.948,
    body_xyz_m: tuple[float, float, float] = (0.15, 0.15, 0.08),
) -> tuple[float, float, float]:
    """(Ixx, Iyy, Izz) of an X quadrotor from point-mass rotor groups, rod arms, box body.

    Rotor groups sit at 45 deg, so their distance to the x and y axes is r / sqrt 2. An arm is
    a uniform rod from arm_inner_m to rotor_radius_m: I_z = m (a^2 + a b + b^2) / 3, half of
    that about x and y. The body is a uniform box.
    """
    r2 = rotor_radius_m**2
    a, b = arm_inner_m, rotor_radius_m
    arm_z = 4.0 * arm_kg * (a * a + a * b + b * b) / 3.0
    lx, ly, lz = body_xyz_m
    ixx = 4.0 * rotor_group_kg * r2 / 2.0 + arm_z / 2.0 + body_kg * (ly**2 + lz**2) / 12.0
    iyy = 4.0 * rotor_group_kg * r2 / 2.0 + arm_z / 2.0 + body_kg * (lx**2 + lz**2) / 12.0
    izz = 4.0 * rotor_group_kg * r2 + arm_z + body_kg * (lx**2 + ly**2) / 12.0
    return (round(ixx, 4), round(iyy, 4), round(izz, 4))


_PROP_D_M = 0.254
_RHO = 1.225
_KF_DEFAULT = 0.11 * _RHO * _PROP_D_M**4 / (4.0 * math.pi**2)
_KT_DEFAULT = 0.045 * _RHO * _PROP_D_M**5 / (8.0 * math.pi**3)


@dataclass(frozen=True)
class Airframe:
    """Physical constants of eqs. (13)-(16)."""

    mass_kg: float = _f("kg", 0.05, 50.0, "all-up weight, see module doc", default=1.5)
    inertia_kgm2: tuple[float, float, float] = _f(
        "kg m^2", 1e-5, 10.0, "layout_inertia_kgm2()", default=layout_inertia_kgm2()
    )
    frame_diameter_m: float = _f(
        "m", 0.05, 3.0, "motor-to-motor diagonal D; l = D/(2 sqrt 2)", default=0.5
    )
    vehicle_radius_m: float = _f(
        "m", 0.01, 3.0, "body sphere for clearance: paper's 0.5 m diameter", default=0.25
    )
    k_f: float = _f(
        "N/(rad/s)^2", 1e-9, 1e-2, "C_T rho d^4/(4 pi^2), C_T~0.11 (UIUC)", default=_KF_DEFAULT
    )
    k_t: float = _f(
        "N m/(rad/s)^2",
        1e-11,
        1e-3,
        "C_P rho d^5/(8 pi^3), C_P~0.045 (UIUC)",
        default=_KT_DEFAULT,
    )
    motor_kv: float = _f(
        "rad/s/V", 1.0, 10000.0, "920 rpm/V rating x 2 pi/60", default=920.0 * math.pi / 30.0
    )
    motor_resistance_ohm: float = _f(
        "ohm", 1e-3, 10.0, "winding 0.12 + wiring 0.01 + 4 x pack 0.02", default=0.20
    )
    rotor_inertia_kgm2: float = _f(
        "kg m^2", 1e-8, 1e-2, "J_rot + J_prop: 10 in blade + bell", default=4.0e-5
    )
    voltage_min_v: float = _f("V", 0.0, 100.0, "ESC cannot reverse", default=0.0)
    voltage_max_v: float = _f("V", 0.1, 100.0, "4S nominal 4 x 3.7 V", default=14.8)
    drag_coeff_kgps: float = _f(
        "kg/s", 0.0, 50.0, "linear drag force -c v; 0 in the paper", default=0.0
    )


@dataclass(frozen=True)
class VelocityControllerGains:
    """Gains and limits of the velocity + attitude cascade, eqs. (17)-(21).

    Upper-case K are proportional gains, lower-case k derivative gains, as in the paper.
    """

    K_vz: float = _f("V/(m/s)", 0.0, 100.0, "eq. (18), tuned (PAPER doc)", default=1.5)
    K_v: float = _f("rad/(m/s)", 0.0, 10.0, "eqs. (19)-(20), tuned (PAPER doc)", default=0.25)
    K_phi: float = _f("V/rad", 0.0, 1000.0, "eq. (19), tuned (PAPER doc)", default=1.2)
    k_phi: float = _f("V/(rad/s)", 0.0, 100.0, "eq. (19), tuned (PAPER doc)", default=0.25)
    K_theta: float = _f("V/rad", 0.0, 1000.0, "eq. (20), tuned (PAPER doc)", default=1.2)
    k_theta: float = _f("V/(rad/s)", 0.0, 100.0, "eq. (20), tuned (PAPER doc)", default=0.25)
    k_psi: float = _f("V/(rad/s)", 0.0, 100.0, "eq. (21), tuned (PAPER doc)", default=3.0)
    max_tilt_rad: float = _f(
        "rad", 0.01, 1.4, "limit of the desired tilt norm (PX4 MPC_TILTMAX_AIR)", default=0.61
    )
    max_yaw_rate_radps: float = _f(
        "rad/s",
        0.01,
        10.0,
        "yaw-rate command limit, PX4 MC_YAWRATE_MAX 200 deg/s",
        default=round(math.radians(200.0), 4),
    )


@dataclass(frozen=True)
class Px4LoopGains:
    """PX4 v1.16's position and velocity loops (mc_pos_control), as the model flies them.

    Defaults are PX4 v1.16's parameter defaults (docs.px4.io parameter reference); the names
    are PX4's. Used when ``ModelParams.loop == "px4"`` (deviation 12 in _model_kernels).
    """

    MPC_XY_P: float = _f("1/s", 0.0, 2.0, "PX4 default; horizontal position P", default=0.95)
    MPC_Z_P: float = _f("1/s", 0.1, 1.5, "PX4 default; vertical position P", default=1.0)
    MPC_XY_VEL_P_ACC: float = _f("1/s", 1.2, 5.0, "PX4 default; velocity P", default=1.8)
    MPC_XY_VEL_I_ACC: float = _f("1/s^2", 0.0, 60.0, "PX4 default; velocity I", default=0.4)
    MPC_XY_VEL_D_ACC: float = _f("-", 0.0, 2.0, "PX4 default; velocity D", default=0.2)
    MPC_Z_VEL_P_ACC: float = _f("1/s", 2.0, 15.0, "PX4 default; vertical P", default=4.0)
    MPC_Z_VEL_I_ACC: float = _f("1/s^2", 0.2, 3.0, "PX4 default; vertical I", default=2.0)
    MPC_Z_VEL_D_ACC: float = _f("-", 0.0, 2.0, "PX4 default; vertical D", default=0.0)
    MPC_VELD_LP: float = _f("Hz", 0.1, 10.0, "PX4 default; derivative low-pass", default=5.0)
    MPC_THR_MIN: float = _f("-", 0.0, 1.0, "PX4 default; min collective thrust", default=0.12)


@dataclass(frozen=True)
class EstimateErrorBounds:
    """Bounds on the state estimate's error that the safety filter's estimator tube covers
    (safety_filter, "Estimator error"): the change of the position error over a window w,
    min(position_error_m + position_drift_mps w, position_error_max_m), and the velocity
    bias, |b_h| <= velocity_bias_mps horizontally and |b_v| <= velocity_bias_z_mps
    vertically. Zero: the estimate is exact (the paper's assumption)."""

    position_error_m: float = _f("m", 0.0, 5.0, "position-error change at w = 0", default=0.0)
    position_drift_mps: float = _f("m/s", 0.0, 5.0, "its growth with w", default=0.0)
    position_error_max_m: float = _f("m", 0.0, 10.0, "its bound", default=0.0)
    velocity_bias_mps: float = _f("m/s", 0.0, 5.0, "horizontal velocity-bias bound", default=0.0)
    velocity_bias_z_mps: float = _f("m/s", 0.0, 5.0, "vertical velocity-bias bound", default=0.0)
    window_s: float = _f("s", 0.0, 60.0, "longest stretch of a hold counted in w", default=0.0)
    # Vertically the change can grow faster: min(position_error_m + position_drift_z_mps w,
    # position_error_z_max_m), where above the horizontal figure (zero: the same as it).
    position_drift_z_mps: float = _f("m/s", 0.0, 5.0, "vertical growth with w", default=0.0)
    position_error_z_max_m: float = _f("m", 0.0, 10.0, "its vertical bound", default=0.0)

    def age_growth(self) -> tuple[float, float, float, float]:
        """How a point older than the cloud's stamp by a grows the tube, beyond rho(w):
        (rate_h, cap_h, rate_v, cap_v) of min(rate a, cap) horizontally and vertically (m).
        rho(w + a) <= rho(w) + min(rate a, max - rho0) for rho(w) = min(rho0 + rate w, max)
        (either the sum is below the bound and grows by rate a, or it is the bound)."""
        rate_v = max(self.position_drift_z_mps, self.position_drift_mps)
        max_v = max(self.position_error_z_max_m, self.position_error_max_m)
        return (
            self.position_drift_mps,
            max(0.0, self.position_error_max_m - self.position_error_m),
            rate_v,
            max(0.0, max_v - self.position_error_m),
        )


# PX4 v1.16 SIH's EKF2 (GPS), from its recordings' truth - estimate (the p99.9 rows of
# ``python -m sitl_shim.px4_replay --estimate-errors``, horizontal; 1421 s of flight): the
# position error's change over a window w is at most 0.039 m at 0.1 s, 0.157 m at 0.5 s,
# 0.277 m at 1 s, 0.48 m at 2 s, 1.06 m over 8-16 s, under min(0.05 + 0.25 w, 1.1); the
# velocity bias is at most 0.973 m/s horizontally, 0.598 m/s vertically (the tube is a
# cylinder: bias_tube). The window counts a hold up to 0.3 s, the filter's
# cloud_stale_soft_s: within it a newer cloud checks the later samples again (the lidar scans
# at 10 Hz); past it the stale-cloud inflation (0.5 m/s, above the 0.25 m/s drift) grows the
# margins until the cloud is stale and the fail-safe holds. The vertical position error's
# change is the horizontal one's up to w = 0.5 s (0.035 / 0.069 / 0.166 m at 0.1 / 0.2 /
# 0.5 s), 0.31 m at 1 s, 0.53 m at 2 s, 0.90 m at 4 s, 1.24 m at 8 s, 1.51 m at 16 s and
# 1.48 m at 30 s (max 1.57 m; the absolute vertical error's p99.9 is 1.09 m), under
# min(0.05 + 0.27 w, 1.6): the memory's points that later scans could not see (the floor
# under a hover) are that old (FilterConfig.estimate_cover_point_age).
PX4_SIH_ESTIMATE = EstimateErrorBounds(
    position_error_m=0.05,
    position_drift_mps=0.25,
    position_error_max_m=1.1,
    velocity_bias_mps=1.0,
    velocity_bias_z_mps=0.6,
    window_s=0.3,
    position_drift_z_mps=0.27,
    position_error_z_max_m=1.6,
)

LOOPS = ("cascade", "px4")
BACKUPS = ("zero_velocity", "position_hold")


@dataclass(frozen=True)
class ModelParams:
    """A complete prediction model: airframe + controller + gravity.

    recommended_horizon_s is a backup horizon T that lets this model stop from 5 m/s
    (checked by tests); the filter may use a longer one.
    """

    name: str
    airframe: Airframe = field(default_factory=Airframe)
    gains: VelocityControllerGains = field(default_factory=VelocityControllerGains)
    # "cascade": the paper's (17)-(21); "px4": PX4 v1.16's velocity PID (px4_loop), with the
    # attitude PD of (19)-(21) in gains.
    loop: str = "cascade"
    px4_loop: Px4LoopGains = field(default_factory=Px4LoopGains)
    # What the safety filter sends to stop: "zero_velocity" (the paper's backup) or
    # "position_hold" (a position setpoint at the point where the backup begins).
    backup: str = "zero_velocity"
    # What the estimate's error can do (the filter's estimator tube); zero: exact estimate.
    estimate_error: EstimateErrorBounds = field(default_factory=EstimateErrorBounds)
    gravity_mps2: float = _f("m/s^2", 9.0, 10.5, "standard gravity 9.80665", default=9.81)
    recommended_horizon_s: float = _f(
        "s", 0.1, 30.0, "stopping time from 5 m/s plus margin", default=2.0
    )
    # The rollouts' coarse step (FilterConfig.coarse_dt_s) at which the filter's schedule is
    # validated against 1 ms rollouts of this model (tests/core/test_rollout_schedule.py).
    recommended_coarse_dt_s: float = _f(
        "s", 0.001, 0.08, "validated coarse rollout step", default=0.05
    )

    def validate(self) -> ModelParams:
        """Check every field against its range; return self. Raises ValueError."""
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"ModelParams.name must be a non-empty string, got {self.name!r}")
        if self.loop not in LOOPS:
            raise ValueError(f"loop = {self.loop!r}; accepted: {', '.join(LOOPS)}")
        if self.backup not in BACKUPS:
            raise ValueError(f"backup = {self.backup!r}; accepted: {', '.join(BACKUPS)}")
        for obj, prefix in (
            (self, ""),
            (self.airframe, "airframe."),
            (self.gains, "gains."),
            (self.px4_loop, "px4_loop."),
            (self.estimate_error, "estimate_error."),
        ):
            for f in dataclasses.fields(obj):
                if "range" not in f.metadata:
                    continue
                _check(prefix + f.name, getattr(obj, f.name), f.metadata)
        af = self.airframe
        if af.voltage_max_v <= af.voltage_min_v:
            raise ValueError(
                f"airframe.voltage_max_v = {af.voltage_max_v} must exceed "
                f"airframe.voltage_min_v = {af.voltage_min_v}"
            )
        # The motors must be able to hover with margin, or the model cannot stop.
        omega_max = _steady_speed(af, af.voltage_max_v)
        thrust_max_n = 4.0 * af.k_f * omega_max**2
        weight_n = af.mass_kg * self.gravity_mps2
        if thrust_max_n < 1.2 * weight_n:
            raise ValueError(
                f"airframe: maximum thrust {thrust_max_n:.2f} N at voltage_max_v = "
                f"{af.voltage_max_v} V is below 1.2 x weight {weight_n:.2f} N; accepted: "
                "thrust-to-weight >= 1.2 (raise voltage_max_v, k_f or motor_kv)"
            )
        return self

    def as_array(self) -> np.ndarray:
        """The float64 parameter vector (PARAM_DIM,) the kernels read (see _model_kernels)."""
        self.validate()
        af, g = self.airframe, self.gains
        p = np.zeros(mk.PARAM_DIM, dtype=np.float64)
        p[mk.P_MASS] = af.mass_kg
        p[mk.P_IXX], p[mk.P_IYY], p[mk.P_IZZ] = af.inertia_kgm2
        p[mk.P_ARM] = af.frame_diameter_m / (2.0 * math.sqrt(2.0))
        p[mk.P_KF] = af.k_f
        p[mk.P_KT] = af.k_t
        p[mk.P_KV_MOTOR] = af.motor_kv
        p[mk.P_RES] = af.motor_resistance_ohm
        p[mk.P_JROT] = af.rotor_inertia_kgm2
        p[mk.P_VMIN] = af.voltage_min_v
        p[mk.P_VMAX] = af.voltage_max_v
        p[mk.P_GRAVITY] = self.gravity_mps2
        p[mk.P_DRAG] = af.drag_coeff_kgps
        p[mk.P_K_VZ] = g.K_vz
        p[mk.P_K_V] = g.K_v
        p[mk.P_K_PHI] = g.K_phi
        p[mk.P_KD_PHI] = g.k_phi
        p[mk.P_K_THETA] = g.K_theta
        p[mk.P_KD_THETA] = g.k_theta
        p[mk.P_KD_PSI] = g.k_psi
        p[mk.P_MAX_TILT] = g.max_tilt_rad
        p[mk.P_MAX_YAW_RATE] = g.max_yaw_rate_radps
        lp = self.px4_loop
        p[mk.P_LOOP] = 1.0 if self.loop == "px4" else 0.0
        p[mk.P_XY_P] = lp.MPC_XY_P
        p[mk.P_Z_P] = lp.MPC_Z_P
        p[mk.P_XY_VP] = lp.MPC_XY_VEL_P_ACC
        p[mk.P_XY_VI] = lp.MPC_XY_VEL_I_ACC
        p[mk.P_XY_VD] = lp.MPC_XY_VEL_D_ACC
        p[mk.P_Z_VP] = lp.MPC_Z_VEL_P_ACC
        p[mk.P_Z_VI] = lp.MPC_Z_VEL_I_ACC
        p[mk.P_Z_VD] = lp.MPC_Z_VEL_D_ACC
        p[mk.P_VELD_WC] = 2.0 * math.pi * lp.MPC_VELD_LP
        p[mk.P_THR_MIN] = lp.MPC_THR_MIN
        p[mk.P_BACKUP_HOLD] = 1.0 if self.backup == "position_hold" else 0.0
        mk.fill_derived(p)
        return p


def _steady_speed(af: Airframe, volts: float) -> float:
    """Motor speed at steady state of eq. (16) for a constant voltage."""
    a = af.motor_kv * af.motor_resistance_ohm * af.k_t
    b = 1.0 / af.motor_kv
    return (-b + math.sqrt(b * b + 4.0 * a * volts)) / (2.0 * a)


def _check(name: str, value, meta) -> None:
    lo, hi = meta["range"]
    values = value if isinstance(value, tuple) else (value,)
    if isinstance(value, tuple) and len(value) != 3:
        raise ValueError(f"{name} = {value!r} must have 3 entries ({meta['unit']})")
    for v in values:
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        if not ok or not (lo <= v <= hi):
            raise ValueError(
                f"{name} = {value!r} out of range: accepted {lo} .. {hi} {meta['unit']}"
            )


def describe(params: ModelParams) -> str:
    """A table of every field: name, value, unit, range, source."""
    lines = [f"preset {params.name}"]
    groups = ((params, ""), (params.airframe, "airframe."), (params.gains, "gains."))
    if params.loop == "px4":
        groups += ((params.px4_loop, "px4_loop."),)
    lines.append(f"  loop {params.loop}, backup {params.backup}")
    for obj, prefix in groups:
        for f in dataclasses.fields(obj):
            if "range" in f.metadata:
                m = f.metadata
                lines.append(
                    f"  {prefix + f.name:32s} {getattr(obj, f.name)!s:>28s} {m['unit']:14s}"
                    f" [{m['range'][0]}, {m['range'][1]}]  {m['source']}"
                )
    return "\n".join(lines)


PAPER = ModelParams(name="paper", recommended_horizon_s=2.0)
"""The paper's aggressive cascade on the default airframe.

Gains tuned by hand on this model (linearised roll/pitch loop s^3 + 19.4 s^2 + 206 s + 986:
poles -8.8, -5.3 +- 9.2j; velocity loop g K_v = 2.5 1/s; tilt limit 35 deg): a 5 m/s step
reaches 63 % in 0.7 s with 4 % overshoot; the backup stops from 5 m/s (< 0.1 m/s) in about
1.0 s over about 3 m, so T = 2 s suffices.
"""

PX4_V116 = ModelParams(
    name="px4-v1.16",
    airframe=Airframe(drag_coeff_kgps=1.5741),
    gains=VelocityControllerGains(
        K_phi=1.5607,
        k_phi=0.3137,
        K_theta=1.5607,
        k_theta=0.3137,
        max_tilt_rad=round(math.radians(45.0), 4),
    ),
    loop="px4",
    backup="position_hold",
    estimate_error=PX4_SIH_ESTIMATE,
    recommended_horizon_s=6.0,
    recommended_coarse_dt_s=0.08,
)
"""PX4 v1.16's own loop (position P, velocity PID with its integral, tilt limit
MPC_TILTMAX_AIR 45 deg) with its parameter defaults, on the default airframe, fitted to PX4's
estimate. The backup holds the point where it begins (a position setpoint): PX4's integral and
its biased velocity estimate do not let a zero-velocity setpoint stop the vehicle
(data/px4_sih_v1.16_position_brake.summary.txt).

Fitted by ``python -m companion.core.px4_fit --preset px4-v1.16`` (px4_fit.fit_v116) to the
estimate rows of data/px4_sih_v1.16_velocity_v2.csv: every phase replayed from PX4's estimated
velocity, attitude and velocity integral (reconstructed from the .diag.csv acceleration
setpoints) at its start; Nelder-Mead on the RMS of model - estimated velocity, 51 iterations
from the unfitted values. Only what PX4's defaults leave open was fitted, the mass kept
(1.5 kg):

- linear drag per mass 1.0494 s^-1 (drag_coeff_kgps 1.5741): SIH's SIH_KDV / SIH_MASS = 1 s^-1
  as the estimate sees it (the estimate reads the speed 1.5-15 % low at the end of the steps);
- attitude PD K_phi = K_theta = 1.5607 V/rad, k_phi = k_theta = 0.3137 V/(rad/s) (the paper's
  1.2 and 0.25 before): linearised roll/pitch loop poles -7.6 and -5.9 +- 11.6j rad/s.
- The thrust-to-weight stays the airframe's 3.8: the recording never reaches a thrust limit,
  and the RMS is the same to 1e-5 m/s with SIH's 2.04.

RMS velocity error (m/s), all / steps / brakes / vertical: fitted 0.129 / 0.138 / 0.118 /
0.124; unfitted (drag 1 s^-1, paper PD) 0.132 / 0.144 / 0.118 / 0.124; paper preset 0.629 /
0.800 / 0.502 / 0.230. The floor is the estimate's own error (est - truth 0.13 / 0.38 m/s rms
north / east), which acts on the vehicle as a drag force PX4 does not see. The model's
integral follows the reconstructed one to 0.22 m/s^2 rms.

Position brakes (variant a, hold at the estimated position; est rows, three runs) against the
model from the recorded state: forward motion ends after 1.00-1.09 s at 5 m/s (model
1.00-1.03 s with the recorded integral, 1.17-1.20 s with the steady one, drag per mass x v);
excursion 2.07-2.60 m (model 2.13-2.26 m, steady 2.36-2.51 m). From steady 5 m/s the hold
comes back towards its point at up to 0.64 m/s: |v| is 0.60 / 0.58 / 0.42 / 0.30 / 0.22 m/s
at 2 / 3 / 4 / 5 / 6 s, excursion 2.85 m, and stays below 0.3 m/s from 5.0 s on.
"""

PRESETS: dict[str, ModelParams] = {"paper": PAPER, "px4-v1.16": PX4_V116}

DEFAULT_PRESET = "px4-v1.16"
"""px4-v1.16 is the default: Backstop sits beside a PX4 autopilot, and PX4's own loop (its
velocity integral, its tilt limit, its position hold) stops differently from the paper's
cascade. A filter predicting with the paper preset would trust stops the real vehicle cannot
make; one sending zero velocity would not stop it at all (its integral carries it on)."""


def get_preset(name: str) -> ModelParams:
    """The preset called name; ValueError listing the known names otherwise."""
    try:
        return PRESETS[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown model preset {name!r}; accepted: {', '.join(sorted(PRESETS))}"
        ) from None
