"""The interval tube of the backup: every state the vehicle can be in while the backup flies,
for an initial state known to a box and a bounded force (issue 10 item 2, DESIGN §3.7,
paper §III and §IV.E).

``propagate_tube(x0, params, bounds, horizon_s, dt_s) -> TubeResult(times_s, lo, hi,
nominal, ...)``: lo[k] <= x(t_k) <= hi[k] for every trajectory of the prediction model
(``_model_kernels``, eqs. (13)-(21), or PX4's loop with its integral, deviation 12) under
the preset's backup setpoint (zero velocity, or a hold of x0's position, as
``_model_kernels.rollout`` makes it) from every initial state in x0 + the box of ``bounds``
and for every force F(t) on the centre of mass with |F_i(t)| <= ``bounds.force_n[i]``
(measurable in t: gusts, switching, anything). ``seg_lo[k], seg_hi[k]`` hold the path
between samples k and k + 1 as well.

Method (``_tube_kernels`` has the details and the equations):

- The nominal is the model's own rollout from x0 with zero force (mk.rollout); it is only
  a reference: the tube is the error from it, e = x - x_ref.
- The error is an affine form (a zonotope, c + G eps): each elementary operation of the
  closed loop is linearised at its argument's centre with a rigorous remainder (the mean-value
  form, derivatives enclosed by ``_interval_kernels``' outward-rounded intervals). The
  controller acts on the uncertain state (the vehicle's controller closes the loop on its own
  state) and the shared symbols keep its feedback contracting; plain intervals blow up
  there (the dependency and wrapping effects). ``feedback="nominal"`` is the paper's choice
  (the controller fed the nominal trajectory, only the plant in intervals): it encloses the
  plant driven by the nominal's voltages, not a vehicle whose controller sees its own state,
  and, without the attitude loop's feedback, an uncertain motor speed tips it over within a
  second. It is kept for comparison.
- Validated steps: an a-priori enclosure B with E_k + [0, h] G(B) <= B (the Picard operator,
  found by iteration and inflation) bounds the path over the step; the step itself is the
  mean of f over it, in affine forms, with the reference's motion and the error's change over
  the step as symbols of their own (a second-order step whose remainder is enclosed), so the
  integration error is enclosed (interval Euler or RK4 alone does not). h = dt_s, default
  5 ms: at 10 ms (the filter's fine step) the tube stops three times sooner.
- Outward rounding throughout (``_interval_kernels``; affine operations add a relative
  2^-50 of their operands to the remainder).

How far it gets (``_tube_kernels``, "Limits"): the remainders of the quadratic terms are
charged as a fresh error every step, and once the tube is wide they outgrow the loop's
contraction and the a-priori test fails: ``TubeResult.status`` "a-priori", ``n_valid`` the
steps that hold. For the paper preset from hover that is 1.05 s at |F_i| <= 1 N (0.61 s from
5 m/s), 2.7 s at 0.25 N; px4-v1.16 within 0.45 s, and not a step with its estimate's 1 m/s
velocity box. Past ``n_valid`` nothing is claimed: a robust filter must treat the rest of
the horizon as unsafe (or use a longer-reaching enclosure, ``_tube_kernels`` "Limits").

The cheap alternative, a Gronwall bound in the logarithmic norm (``gronwall_half_width``,
optimistic: the Jacobian at the nominal only), grows e^(mu t) with mu ~ 40 1/s for the
paper preset (its motor and rate loops), 1e18 times the interval tube's position half-width
after 1 s at 1 N.

What is enclosed: the model's flow, for the initial box and the force box. What is not:

- model mismatch: the true vehicle must be the model plus a force inside the bound (drag
  the model lacks, mass and inertia errors, a sampled-data controller's hold, motor
  differences, all as forces on the centre of mass; torque errors are not covered at all);
- the estimate: the initial box is the true state's, around the estimate; PX4 regulating a
  *biased* estimate during the backup is the bias tube's (``bias_tube``), not this;
- a state where a form leaves the model's domain (pitch near ±90°, tilt beyond ~72° where
  the hover compensation floors): the tube stops there (``TubeResult.status``) and the
  caller must treat the rest as unsafe.

Defaults (``TubeBounds.for_params``): position and velocity from the preset's
``estimate_error`` (zero for "paper": the paper's exact estimate; px4-v1.16: 0.05 m, 1.0 /
0.6 m/s horizontally / vertically), attitude 0 ("paper") or 0.07 rad (PX4's attitude error
p99, about 4°, the safety filter's (A2)), body rates 0, motor speeds hover ± 2 % clipped to
the steady speeds of the ESC's voltage limits (a configured assumption, not a measured one:
the filter assumes hover; ± 10 %, the thrust of a 30° tilt, is a tube 2-4 times wider that
stays valid only 0.64 s at 1 N), PX4's velocity integral ± 0.26 m/s^2 (the daemon's observed
interval's median half-width with a fresh stream, ``_bench.FRESH_INTEGRAL_HALF_WIDTH_MPS2``; its
derivative filter as uncertain as the velocity), force 1 N on each axis (the paper's).

Command: ``python -m companion.core.interval_tube --size`` prints the position tube's
half-width after T (``--json`` for a record); the containment campaign is
``python -m sitl_shim.harness.tube_containment``.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass

import numpy as np

from companion.core import _model_kernels as mk
from companion.core import _tube_kernels as tk
from companion.core.model import PredictionModel
from companion.core.params import ModelParams, get_preset

__all__ = [
    "TubeBounds",
    "TubeResult",
    "flight_state",
    "gronwall_half_width",
    "propagate_tube",
    "tube_size",
]

# The daemon's observed integral interval's median half-width (m/s^2) with a fresh
# POSITION_TARGET_LOCAL_NED stream (``_bench.FRESH_INTEGRAL_HALF_WIDTH_MPS2``).
OBSERVED_INTEGRAL_HALF_WIDTH_MPS2 = 0.26
# PX4's attitude error, p99 (rad): about 4 degrees (safety_filter, (A2), "Not covered").
PX4_ATTITUDE_ERROR_RAD = 0.07


@dataclass(frozen=True)
class TubeBounds:
    """Half-widths of the initial box around x0 and of the force box (see the module doc).
    Pairs are (horizontal, vertical), or (roll and pitch, yaw) for the attitude."""

    position_m: tuple[float, float] = (0.0, 0.0)
    velocity_mps: tuple[float, float] = (0.0, 0.0)
    attitude_rad: tuple[float, float] = (0.0, 0.0)
    body_rate_radps: float = 0.0
    motor_fraction: float = 0.02  # of the hover speed, clipped to the ESC's steady speeds
    integral_mps2: tuple[float, float] = (0.0, 0.0)
    force_n: tuple[float, float, float] = (1.0, 1.0, 1.0)  # core frame x, y, z

    @classmethod
    def for_params(cls, params: ModelParams, **overrides) -> TubeBounds:
        """The defaults for a preset: its estimate-error bounds, PX4's attitude error and
        the observed integral's interval for the px4 loop, then ``overrides``."""
        est = params.estimate_error
        px4 = params.loop == "px4"
        kw = {
            "position_m": (est.position_error_m, est.position_error_m),
            "velocity_mps": (est.velocity_bias_mps, est.velocity_bias_z_mps),
            "attitude_rad": (PX4_ATTITUDE_ERROR_RAD,) * 2 if px4 else (0.0, 0.0),
            "integral_mps2": (OBSERVED_INTEGRAL_HALF_WIDTH_MPS2,) * 2 if px4 else (0.0, 0.0),
        }
        kw.update(overrides)
        return cls(**kw).validate()

    def validate(self) -> TubeBounds:
        values = (
            *self.position_m,
            *self.velocity_mps,
            *self.attitude_rad,
            self.body_rate_radps,
            self.motor_fraction,
            *self.integral_mps2,
            *self.force_n,
        )
        if len(values) != 13 or not all(math.isfinite(v) and v >= 0.0 for v in values):
            raise ValueError(f"TubeBounds half-widths must be finite and >= 0: {self!r}")
        if self.motor_fraction >= 1.0:
            raise ValueError(f"motor_fraction = {self.motor_fraction} must be below 1")
        return self

    def initial_box(self, p: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(e_lo, e_hi) (MODEL_DIM,): the initial box as offsets from x0. Motor speeds: hover
        +- motor_fraction, within the steady speeds at the ESC's voltage limits."""
        half = np.zeros(mk.MODEL_DIM)
        half[0:2], half[2] = self.position_m[0], self.position_m[1]
        half[3:5], half[5] = self.velocity_mps[0], self.velocity_mps[1]
        half[6:8], half[8] = self.attitude_rad[0], self.attitude_rad[1]
        half[9:12] = self.body_rate_radps
        half[16:18], half[18] = self.integral_mps2[0], self.integral_mps2[1]
        half[19:22] = half[3:6]  # PX4's filtered velocity: as uncertain as the velocity
        lo = x0 - half
        hi = x0 + half
        omega_min, omega_max = _steady_speed(p, p[mk.P_VMIN]), _steady_speed(p, p[mk.P_VMAX])
        w = self.motor_fraction * mk.hover_motor_speed(p, 1.0)
        for i in range(mk.S_MOT, mk.S_MOT + 4):
            lo[i] = max(omega_min, x0[i] - w)
            hi[i] = min(omega_max, x0[i] + w)
            if lo[i] > hi[i]:
                raise ValueError(
                    f"x0 motor speed {x0[i]} is outside the ESC's steady speeds "
                    f"[{omega_min:.1f}, {omega_max:.1f}] rad/s"
                )
        return lo - x0, hi - x0


def _steady_speed(p: np.ndarray, volts: float) -> float:
    """Motor speed at steady state of eq. (16) for a constant voltage (params._steady_speed)."""
    a = p[mk.P_V_DRAG]
    b = p[mk.P_INV_KV]
    return (-b + math.sqrt(b * b + 4.0 * a * volts)) / (2.0 * a)


@dataclass(frozen=True)
class TubeResult:
    """The tube: ``lo[k] <= x(t_k) <= hi[k]`` (n + 1, MODEL_DIM) at ``times_s[k]``, and
    ``seg_lo[k] <= x(t) <= seg_hi[k]`` for t in [t_k, t_{k+1}] (n, MODEL_DIM); ``nominal``
    the model's rollout from x0. ``n_valid`` steps are valid (rows past it are nan);
    ``status`` says why it stopped ("ok", "a-priori" or "domain")."""

    times_s: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    nominal: np.ndarray
    seg_lo: np.ndarray
    seg_hi: np.ndarray
    n_valid: int
    status: str

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def position_half_width_m(self) -> np.ndarray:
        """(n + 1, 3): the position tube's half-width per axis, max(hi - nominal,
        nominal - lo) (m)."""
        return np.maximum(
            self.hi[:, 0:3] - self.nominal[:, 0:3], self.nominal[:, 0:3] - self.lo[:, 0:3]
        )


_STATUS = {tk.OK: "ok", tk.FAIL_APRIORI: "a-priori", tk.FAIL_DOMAIN: "domain"}
_FEEDBACK = {"closed": tk.FEEDBACK_CLOSED, "nominal": tk.FEEDBACK_NOMINAL}


def propagate_tube(
    x0,
    params: ModelParams | str,
    bounds: TubeBounds | None = None,
    horizon_s: float | None = None,
    dt_s: float = 0.01,
    *,
    feedback: str = "closed",
    validated: bool = True,
    max_generators: int = 400,
) -> TubeResult:
    """The tube of the backup from x0 (16 or 22 states, core frame) for ``horizon_s``
    (default: the preset's recommended horizon) in steps of ``dt_s``. ``bounds`` default to
    ``TubeBounds.for_params(params)``. ``validated=False`` drops the integration-error
    enclosure (does not enclose the flow; for tests). ``max_generators``: the zonotope's
    generators beyond the initial box's (more: tighter and slower)."""
    if isinstance(params, str):
        params = get_preset(params)
    model = PredictionModel(params)
    p = model.param_vector
    x = model.model_state(x0)
    bounds = TubeBounds.for_params(params) if bounds is None else bounds.validate()
    horizon = params.recommended_horizon_s if horizon_s is None else float(horizon_s)
    if not (0.0 < dt_s <= model.MAX_DT_S) or not (0.0 <= horizon <= 1e4):
        raise ValueError(f"dt_s = {dt_s} (0 .. {model.MAX_DT_S}] or horizon_s = {horizon} bad")
    if feedback not in _FEEDBACK:
        raise ValueError(f"feedback = {feedback!r}; accepted: {', '.join(_FEEDBACK)}")
    n = int(round(horizon / dt_s))
    e_lo, e_hi = bounds.initial_box(p, x)
    cfg = np.zeros(tk.CFG_DIM)
    cfg[tk.C_DT] = dt_s
    cfg[tk.C_STEPS] = n
    cfg[tk.C_FORCE : tk.C_FORCE + 3] = bounds.force_n
    cfg[tk.C_FEEDBACK] = _FEEDBACK[feedback]
    cfg[tk.C_VALIDATED] = 1.0 if validated else 0.0
    cfg[tk.C_MAX_GEN] = max_generators
    nominal = np.empty((n + 1, mk.MODEL_DIM))
    lo = np.empty((n + 1, mk.MODEL_DIM))
    hi = np.empty((n + 1, mk.MODEL_DIM))
    seg_lo = np.empty((n, mk.MODEL_DIM))
    seg_hi = np.empty((n, mk.MODEL_DIM))
    status = np.zeros(1, dtype=np.int64)
    n_valid = tk.propagate(x, e_lo, e_hi, p, cfg, nominal, lo, hi, seg_lo, seg_hi, status)
    return TubeResult(
        times_s=np.arange(n + 1) * dt_s,
        lo=lo,
        hi=hi,
        nominal=nominal,
        seg_lo=seg_lo,
        seg_hi=seg_hi,
        n_valid=int(n_valid),
        status=_STATUS[int(status[0])],
    )


def gronwall_half_width(tube: TubeResult, params: ModelParams, bounds: TubeBounds) -> np.ndarray:
    """A Gronwall (logarithmic-norm) comparison tube (n + 1, MODEL_DIM) of half-widths, the
    cheap alternative to the interval tube: with W the interval tube's own half-widths at its
    last valid sample (a favourable diagonal weighting) and mu the largest logarithmic
    infinity-norm mu(W^-1 J W) = max_i (J_ii + sum_j |J_ij| w_j / w_i) of the closed loop's
    Jacobian J along the nominal (central differences of ``_model_kernels.derivative``),
    |W^-1 e(t)| <= e^(mu t) |W^-1 e0| + |W^-1 B F| (e^(mu t) - 1) / mu. Optimistic, not an
    enclosure: J is taken at the nominal only, not over the tube."""
    p = params.as_array()
    k_end = tube.n_valid
    w = np.maximum(tube.hi[k_end] - tube.nominal[k_end], tube.nominal[k_end] - tube.lo[k_end])
    w = np.maximum(w, 1e-9)
    sp = np.zeros(mk.SETPOINT_DIM)
    if p[mk.P_BACKUP_HOLD] > 0.5:
        sp[4:7] = tube.nominal[0, 0:3]
        sp[7] = 1.0
    f_plus = np.empty(mk.MODEL_DIM)
    f_minus = np.empty(mk.MODEL_DIM)
    zero = np.zeros(3)
    mu = -np.inf
    for k in range(0, k_end + 1, max(1, k_end // 20)):
        jac = np.empty((mk.MODEL_DIM, mk.MODEL_DIM))
        for j in range(mk.MODEL_DIM):
            step = 1e-6 * max(1.0, abs(tube.nominal[k, j]))
            xp = tube.nominal[k].copy()
            xm = tube.nominal[k].copy()
            xp[j] += step
            xm[j] -= step
            mk.derivative(xp, sp, p, zero, f_plus)
            mk.derivative(xm, sp, p, zero, f_minus)
            jac[:, j] = (f_plus - f_minus) / (2.0 * step)
        scaled = np.abs(jac) * w[None, :] / w[:, None]
        rows = np.diag(jac) + scaled.sum(axis=1) - np.abs(np.diag(jac))
        mu = max(mu, float(rows.max()))
    e_lo, e_hi = bounds.initial_box(p, tube.nominal[0])
    e0 = float(np.max(np.maximum(-e_lo, e_hi) / w))
    d = np.zeros(mk.MODEL_DIM)
    d[3:6] = np.asarray(bounds.force_n) / params.airframe.mass_kg
    d0 = float(np.max(d / w))
    t = tube.times_s
    growth = np.exp(mu * t)
    r = growth * e0 + d0 * (t if abs(mu) < 1e-12 else (growth - 1.0) / mu)
    return r[:, None] * w[None, :]


def flight_state(params: ModelParams, speed_mps: float) -> np.ndarray:
    """Level flight along x at speed_mps (MODEL_DIM,): the state the backup starts from in
    the size figures (PX4's integral carrying the drag, its filter at the speed)."""
    model = PredictionModel(params)
    x = model.model_state(model.hover_state(np.zeros(3)))
    x[mk.S_VEL] = speed_mps
    x[mk.S_VF] = speed_mps
    if params.loop == "px4":
        x[mk.S_INT] = params.airframe.drag_coeff_kgps / params.airframe.mass_kg * speed_mps
    return x


def tube_size(
    preset: str,
    horizons_s: tuple[float, ...] = (1.0, 2.0, 6.0),
    speeds_mps: tuple[float, ...] = (0.0, 5.0),
    force_n: float = 1.0,
    dt_s: float = 0.005,
    **bound_overrides,
) -> list[dict]:
    """The position tube's half-width (m, per axis and the horizontal corner's norm) after
    each horizon T, for the backup from level flight at each speed, with a force bound of
    force_n on each axis. Where the tube stops before T (``valid_to_s`` < T) the row gives
    the half-width where it stopped and ``reached`` False."""
    params = get_preset(preset)
    bounds = TubeBounds.for_params(params, force_n=(force_n,) * 3, **bound_overrides)
    rows = []
    for speed in speeds_mps:
        tube = propagate_tube(flight_state(params, speed), params, bounds, max(horizons_s), dt_s)
        half = tube.position_half_width_m()
        for horizon in horizons_s:
            k = min(int(round(horizon / dt_s)), tube.n_valid)
            h = half[k]
            rows.append(
                {
                    "preset": preset,
                    "speed_mps": speed,
                    "horizon_s": horizon,
                    "force_n": force_n,
                    "motor_fraction": bounds.motor_fraction,
                    "reached": k * dt_s >= horizon - 1e-9,
                    "valid_to_s": round(tube.n_valid * dt_s, 3),
                    "half_width_x_m": round(float(h[0]), 4),
                    "half_width_y_m": round(float(h[1]), 4),
                    "half_width_z_m": round(float(h[2]), 4),
                    "half_width_xy_m": round(float(math.hypot(h[0], h[1])), 4),
                }
            )
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m companion.core.interval_tube", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--size", action="store_true", help="print the tube's size after T")
    parser.add_argument("--bench", action="store_true", help="time the propagation (JSON)")
    parser.add_argument("--preset", action="append", help="preset(s); default both")
    parser.add_argument("--force-n", type=float, action="append", help="force bound(s) per axis")
    parser.add_argument("--repeats", type=int, default=200, help="--bench calls")
    parser.add_argument("--json", action="store_true", help="one JSON record per line")
    args = parser.parse_args(argv)
    presets = args.preset or ["paper", "px4-v1.16"]
    forces = args.force_n or [1.0]
    if args.bench:
        from companion.core._bench_tube import bench_tube

        for preset in presets:
            for force in forces:
                print(json.dumps(bench_tube(args.repeats, preset=preset, force_n=force)))
        return 0
    if not args.size:
        parser.print_help()
        return 0
    for preset in presets:
        horizons = tuple(sorted({1.0, get_preset(preset).recommended_horizon_s, 6.0}))
        for force in forces:
            for row in tube_size(preset, horizons, force_n=force):
                if args.json:
                    print(json.dumps(row))
                    continue
                where = (
                    f"T = {row['horizon_s']:.1f} s"
                    if row["reached"]
                    else (f"T = {row['horizon_s']:.1f} s not reached, at {row['valid_to_s']:.2f} s")
                )
                print(
                    f"{row['preset']:10s} from {row['speed_mps']:.1f} m/s, |F_i| <= "
                    f"{row['force_n']} N, {where}: half-width x {row['half_width_x_m']:.3f} "
                    f"y {row['half_width_y_m']:.3f} z {row['half_width_z_m']:.3f} m"
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
