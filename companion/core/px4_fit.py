"""Fit the ``px4-v1.16`` preset to PX4 v1.16 SIH recordings.

``px4-v1.16`` (PX4's own loop, deviation 12 of _model_kernels): :func:`fit_v116` fits the
airframe's drag per mass and the attitude loop's gains to the estimate rows of
``data/px4_sih_v1.16_velocity_v2.csv``, every phase replayed from PX4's estimated state and
velocity integral (from the ``.diag.csv`` acceleration setpoints); the section "The px4-v1.16
preset" below says how. ``python -m companion.core.px4_fit --preset px4-v1.16 [CSV [DIAG]]``
redoes it and prints the RMS tables, the position-brake comparison (variant a of
``px4_sih_v1.16_position_brake*.csv.gz``) and the hold from steady 5 m/s.

This module reads files, so it is a tool, not part of the filter's pure core; nothing in the
runtime imports it. It reads the recordings itself (companion never imports sitl_shim).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import gzip
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.core import _model_kernels as mk
from companion.core.integral_observer import integral_from_setpoints
from companion.core.params import PRESETS, ModelParams, Px4LoopGains, VelocityControllerGains

DT_S = 0.01


def _data_dir() -> Path:
    """The copies of the recordings that ship with the repository's tests."""
    return Path(__file__).resolve().parents[2] / "tests" / "data"


# ============================================================================================
# The px4-v1.16 preset: PX4's own loop fitted to the estimate rows of the v2 recording
# ============================================================================================
#
# Data: data/px4_sih_v1.16_velocity_v2.csv and its .diag.csv (README): PX4 v1.16 + SIH
# answering velocity-only setpoints. PX4 regulates its estimate, so the model is replayed
# against the ``est`` rows (LOCAL_POSITION_NED), not the truth: the estimate's velocity is what
# PX4's loop sees and drives to the setpoint. The model's physics then carries whatever the
# estimate's dynamics look like (drag on the estimated velocity).
#
# Replay of a phase (one constant setpoint) from its start t0 (the first row of any file
# carrying its label: the recorder's switch instant):
# - velocity: the estimate at t0 (linear interpolation of the est rows); position 0;
# - attitude and body rates: PX4's (diag ``att``) at t0, FRD/NED turned into FLU/z-up:
#   (roll, -pitch, -yaw), (p, -q, -r); motors at the hover speed for that tilt;
# - the derivative filter state v_f at the velocity (PX4's 5 Hz low-pass has a 0.03 s time
#   constant: it is at the velocity to within 0.03 s x the acceleration);
# - PX4's velocity integral from the diag stream. Each ``pos_sp`` row (PX4's own
#   POSITION_TARGET_LOCAL_NED: its velocity setpoint v_sp and acceleration setpoint a_sp, the
#   PID's output a_sp = P (v_sp - v) + I - D dv_f/dt) gives the integral as
#   I = a_sp - P (v_sp - v_est) + D dv_f/dt, with v_est the diag ``lpos`` velocity at the row's
#   own PX4 time (time_boot_ms: the estimate that cycle used) and dv_f/dt that velocity through
#   PX4's derivative low-pass (MPC_VELD_LP) (D = 0.2 horizontally, 0 vertically: at a phase
#   start, after seconds of near-steady flight, the D term is a few hundredths of m/s^2, so
#   I ~ a_sp - P e). I(t0) is the mean over the rows of the 0.1 s before t0 (five rows: the
#   integral is continuous across the switch, a_sp is not). P, D and the filter are PX4's
#   defaults (params.Px4LoopGains). Horizontally the reconstruction is continuous across every
#   switch; vertically it jumps by ~0.4 m/s^2 at three of the four vertical switches (as if
#   MPC_Z_VEL_P_ACC were 4.4, not 4.0): the start value, taken before the switch, is not
#   affected, but the vertical phases' integral check carries that step.
# - Vertically, PX4's integral also carries the error of its hover-thrust estimate (its
#   thrust is hover_thrust x (1 - a_z / g), NED); the model's thrust hovers exactly at I_z = 0.
#   That offset is taken where the vehicle last hovered: the mean vertical integral over the
#   last 0.5 s of the latest earlier phase with a zero vertical setpoint (for the first phase,
#   its own start: level flight), and removed from the vertical integral (start and series).
# The residual is the model's velocity minus the estimated velocity at every est sample of
# the phase; the cost is its RMS over all phases (settle phases included).
#
# Fitted (V116_FIT_FIELDS): only what PX4's parameter defaults do not fix and the companion
# cannot know: the airframe's linear drag per mass (drag_coeff_kgps / mass_kg, mass kept at
# 1.5 kg) and the attitude loop's speed (K_phi = K_theta, k_phi = k_theta: the lag between the
# tilt target and the tilt). The thrust-to-weight is not fitted: it enters only through the
# thrust limits, which the recording never reaches (the command prints the RMS at SIH's 2.04
# and at the airframe's 3.8: the same to 1e-5 m/s).
# Search: Nelder-Mead (no scipy in the runtime dependencies), stopping when the simplex is
# within V116_XATOL of its best vertex in every scaled coordinate and the costs within
# V116_FATOL.

V116_FIT_FIELDS = ("drag_per_mass_per_s", "K_att", "k_att")
# Search coordinates are the fields divided by these scales (so one tolerance fits all).
V116_SCALE = np.array([1.0, 1.0, 0.1])
V116_LOWER = np.array([0.0, 0.05, 0.01])
V116_UPPER = np.array([5.0, 50.0, 10.0])
V116_XATOL = 1e-3  # scaled units: 1e-3 1/s of drag per mass, 1e-3 V/rad, 1e-4 V/(rad/s)
V116_FATOL = 1e-6  # m/s of RMS
V116_MAX_ITER = 600
# The window (s) before a phase's start where its initial integral is averaged, and the one at
# the end of a hovering phase where the vertical offset is.
INTEGRAL_WINDOW_S = 0.1
HOVER_WINDOW_S = 0.5
V116_KINDS = ("step", "brake", "vertical", "settle")


@dataclass(frozen=True)
class EstPhase:
    """One constant-setpoint phase of a v2 recording, estimate rows, core frame (z-up).

    kind: "step", "brake" (horizontal), "vertical" (up/down steps and brakes), "settle".
    t_s / vel_mps: the est samples of the phase (s since its start, m/s). v0_mps, euler0_rad,
    rates0_radps, integral0_mps2: the replay's initial state (see the section comment).
    int_t_s / integral_mps2: the reconstructed integral at the phase's pos_sp rows (s since the
    start; m/s^2, vertical offset removed).
    """

    name: str
    kind: str
    cmd: np.ndarray
    t_s: np.ndarray
    vel_mps: np.ndarray
    v0_mps: np.ndarray
    euler0_rad: np.ndarray
    rates0_radps: np.ndarray
    integral0_mps2: np.ndarray
    int_t_s: np.ndarray
    integral_mps2: np.ndarray


_NED_TO_CORE = np.array([1.0, -1.0, -1.0])


def _read_rows(path: Path) -> tuple[dict[str, int], list[list[str]]]:
    """Header index and data rows of a recording CSV (optionally gzip; '#' rows skipped)."""
    opener = gzip.open if path.name.endswith(".gz") else open
    with opener(path, "rt", newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and not r[0].startswith("#")]
    if len(rows) < 2:
        raise ValueError(f"{path}: no data rows")
    return {name.strip(): i for i, name in enumerate(rows[0])}, rows[1:]


@dataclass(frozen=True)
class _Diag:
    """The diag stream's series (times on the recording clock, PX4 values NED)."""

    lpos_boot_ms: np.ndarray
    lpos: np.ndarray  # (n, 6) x, y, z, vx, vy, vz
    ps_t_s: np.ndarray
    ps_boot_ms: np.ndarray
    ps: np.ndarray  # (n, 6) v_sp, a_sp
    att_t_s: np.ndarray
    att: np.ndarray  # (n, 6) roll, pitch, yaw, p, q, r
    labels: list[tuple[float, str]]  # (t_s, phase) of the labelled lpos/pos_sp/att rows
    switch: dict[str, float]  # position_brake: the recorder's switch instant per brake


def _read_diag(path: Path) -> _Diag:
    col, rows = _read_rows(path)
    c = [col[k] for k in ("t_s", "time_boot_ms", "c1", "c2", "c3", "c4", "c5", "c6")]
    by: dict[str, list[list[float]]] = {"lpos": [], "pos_sp": [], "att": []}
    labels: list[tuple[float, str]] = []
    switch: dict[str, float] = {}
    for r in rows:
        kind = r[col["kind"]]
        if kind in by:
            by[kind].append([float(r[i]) for i in c])
            labels.append((float(r[c[0]]), r[col["phase"]]))
        elif kind == "switch":
            switch[r[col["phase"]]] = float(r[c[0]])
    lp, ps, att = (np.array(by[k]) for k in ("lpos", "pos_sp", "att"))
    return _Diag(
        lp[:, 1], lp[:, 2:8], ps[:, 0], ps[:, 1], ps[:, 2:8], att[:, 0], att[:, 2:8], labels, switch
    )


def _lowpass_derivative(t_s: np.ndarray, v: np.ndarray, wc: float) -> np.ndarray:
    """dv_f/dt = wc (v - v_f) of v (n, 3) through a first-order low-pass at wc rad/s, sample by
    sample (exact for a piecewise-constant input)."""
    out = np.zeros_like(v)
    vf = v[0].copy()
    for k in range(1, len(t_s)):
        vf += (1.0 - math.exp(-wc * max(t_s[k] - t_s[k - 1], 0.0))) * (v[k] - vf)
        out[k] = wc * (v[k] - vf)
    return out


def diag_integral_ned(diag: _Diag, gains=None) -> np.ndarray:
    """PX4's velocity integral (n, 3), NED m/s^2, at every pos_sp row of the diag stream:
    I = a_sp - P (v_sp - v_est) + D dv_f/dt (see the section comment)."""
    g = gains or Px4LoopGains()
    t_lp = diag.lpos_boot_ms * 1e-3
    keep = np.concatenate([[True], np.diff(t_lp) > 0.0])
    t_lp, v_lp = t_lp[keep], diag.lpos[keep, 3:6]
    deriv = _lowpass_derivative(t_lp, v_lp, 2.0 * math.pi * g.MPC_VELD_LP)
    t_ps = diag.ps_boot_ms * 1e-3
    v_est = np.stack([np.interp(t_ps, t_lp, v_lp[:, j]) for j in range(3)], axis=1)
    dv = np.stack([np.interp(t_ps, t_lp, deriv[:, j]) for j in range(3)], axis=1)
    p = np.array([g.MPC_XY_VEL_P_ACC, g.MPC_XY_VEL_P_ACC, g.MPC_Z_VEL_P_ACC])
    d = np.array([g.MPC_XY_VEL_D_ACC, g.MPC_XY_VEL_D_ACC, g.MPC_Z_VEL_D_ACC])
    return integral_from_setpoints(diag.ps[:, 3:6], diag.ps[:, 0:3], v_est, dv, p, d)


def _interp3(t: float | np.ndarray, ts: np.ndarray, values: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, ts, values[:, j]) for j in range(values.shape[1])], axis=-1)


def _attitude_core(diag: _Diag, t0: float) -> tuple[np.ndarray, np.ndarray]:
    """PX4's attitude and body rates at t0 in the core conventions (FLU, z-up)."""
    att = diag.att.copy()
    att[:, 2] = np.unwrap(att[:, 2])
    a = _interp3(t0, diag.att_t_s, att)
    return a[0:3] * _NED_TO_CORE, a[3:6] * _NED_TO_CORE


def _phase_runs(main_rows, col, diag: _Diag) -> list[tuple[str, float, list[str]]]:
    """(name, start s, first main row) of every contiguous run of a phase label in the main
    file; the start is the earliest row of the run in either file (the diag's k-th run of the
    label within 0.5 s of the main file's) or the diag switch row."""
    runs: list[tuple[str, float, list[str]]] = []
    for r in main_rows:
        name = r[col["phase"]]
        if not runs or runs[-1][0] != name:
            runs.append((name, float(r[col["t_s"]]), r))
    diag_runs: dict[str, list[float]] = {}
    previous = None
    for t, name in diag.labels:
        if name and name != previous:
            diag_runs.setdefault(name, []).append(t)
        previous = name
    seen: dict[str, int] = {}
    out = []
    for name, t, row in runs:
        k = seen.get(name, 0)
        seen[name] = k + 1
        starts = diag_runs.get(name, [])
        if k < len(starts) and abs(starts[k] - t) < 0.5:
            t = min(t, starts[k])
        if name in diag.switch:
            t = min(t, diag.switch[name])
        out.append((name, t, row))
    return out


def _phase_kind(name: str) -> str:
    if "up" in name or "down" in name:
        return "vertical"
    for kind in ("step", "brake"):
        if name.startswith(kind):
            return kind
    return "settle"


def load_v116_phases(csv_path: str | Path, diag_path: str | Path) -> list[EstPhase]:
    """The phases of a v2 velocity recording, est rows, with the replay's initial states."""
    csv_path, diag_path = Path(csv_path), Path(diag_path)
    col, rows = _read_rows(csv_path)
    diag = _read_diag(diag_path)
    est = np.array(
        [
            [float(r[col[k]]) for k in ("t_s", "vn_mps", "ve_mps", "vd_mps")]
            for r in rows
            if r[col["source"]] == "est"
        ]
    )
    t_est, v_est = est[:, 0], est[:, 1:4] * _NED_TO_CORE
    integral = diag_integral_ned(diag) * _NED_TO_CORE
    runs = _phase_runs(rows, col, diag)
    ends = [s for _, s, _ in runs[1:]] + [max(t_est[-1], diag.ps_t_s[-1]) + 1e-9]
    phases: list[EstPhase] = []
    hover_z: float | None = None
    for (name, t0, row), t1 in zip(runs, ends, strict=True):
        sp = np.array([float(row[col[k]]) for k in ("sp_vn", "sp_ve", "sp_vd")]) * _NED_TO_CORE
        sel = (t_est >= t0) & (t_est < t1)
        before = (diag.ps_t_s >= t0 - INTEGRAL_WINDOW_S) & (diag.ps_t_s < t0)
        if not before.any():  # the recording's first phase: its first rows instead
            before = (diag.ps_t_s >= t0) & (diag.ps_t_s < t0 + INTEGRAL_WINDOW_S)
        inside = (diag.ps_t_s >= t0) & (diag.ps_t_s < t1)
        i0 = integral[before].mean(axis=0)
        offset = np.array([0.0, 0.0, i0[2] if hover_z is None else hover_z])
        euler, rates = _attitude_core(diag, t0)
        phases.append(
            EstPhase(
                name=name,
                kind=_phase_kind(name),
                cmd=np.array([sp[0], sp[1], sp[2], 0.0]),
                t_s=t_est[sel] - t0,
                vel_mps=v_est[sel],
                v0_mps=_interp3(t0, t_est, v_est),
                euler0_rad=euler,
                rates0_radps=rates,
                integral0_mps2=i0 - offset,
                int_t_s=diag.ps_t_s[inside] - t0,
                integral_mps2=integral[inside] - offset,
            )
        )
        if sp[2] == 0.0:
            late = inside & (diag.ps_t_s >= t1 - HOVER_WINDOW_S)
            hover_z = float(integral[late, 2].mean())
    return phases


def v116_initial_state(p: np.ndarray, ph: EstPhase) -> np.ndarray:
    """The model state (MODEL_DIM,) a phase's replay starts from (position 0)."""
    x0 = np.zeros(mk.MODEL_DIM)
    x0[3:6] = ph.v0_mps
    x0[6:9] = ph.euler0_rad
    x0[9:12] = ph.rates0_radps
    x0[12:16] = mk.hover_motor_speed(p, math.cos(ph.euler0_rad[0]) * math.cos(ph.euler0_rad[1]))
    x0[mk.S_INT : mk.S_INT + 3] = ph.integral0_mps2
    x0[mk.S_VF : mk.S_VF + 3] = ph.v0_mps
    return x0


def simulate_v116_phase(p: np.ndarray, ph: EstPhase) -> tuple[np.ndarray, np.ndarray]:
    """(model velocity (n, 3) at the phase's est samples, model integral (m, 3) at its pos_sp
    rows) of the phase replayed from its initial state under its setpoint."""
    t_end = max(ph.t_s[-1] if ph.t_s.size else 0.0, ph.int_t_s[-1] if ph.int_t_s.size else 0.0)
    n = int(math.ceil(t_end / DT_S)) + 1
    traj = np.empty((n + 1, mk.MODEL_DIM))
    mk.rollout(
        v116_initial_state(p, ph),
        ph.cmd,
        n,
        ph.cmd,
        0,
        np.zeros(4),
        p,
        DT_S,
        0,
        traj,
        mk.UNIFORM,
        DT_S,
    )
    grid = np.arange(n + 1) * DT_S
    vel = _interp3(ph.t_s, grid, traj[:, 3:6])
    integral = _interp3(ph.int_t_s, grid, traj[:, mk.S_INT : mk.S_INT + 3])
    return vel, integral


def v116_residuals(params: ModelParams, phases: list[EstPhase]) -> dict[str, float]:
    """RMS of model - estimate velocity (m/s; "all" and per kind) and of model - reconstructed
    integral (m/s^2; "integral_all", "integral_<kind>") over the phases."""
    p = params.as_array()
    sq: dict[str, list[np.ndarray]] = {}
    for ph in phases:
        vel, integral = simulate_v116_phase(p, ph)
        e_v = np.sum((vel - ph.vel_mps) ** 2, axis=1)
        e_i = np.sum((integral - ph.integral_mps2) ** 2, axis=1)
        for key, e in (
            ("all", e_v),
            (ph.kind, e_v),
            ("integral_all", e_i),
            ("integral_" + ph.kind, e_i),
        ):
            sq.setdefault(key, []).append(e)
    return {k: float(math.sqrt(np.mean(np.concatenate(v)))) for k, v in sq.items()}


def v116_phase_table(params: ModelParams, phases: list[EstPhase]) -> list[tuple[str, float, float]]:
    """(phase, velocity RMS m/s, integral RMS m/s^2) of every phase."""
    p = params.as_array()
    out = []
    for ph in phases:
        vel, integral = simulate_v116_phase(p, ph)
        rv = math.sqrt(np.mean(np.sum((vel - ph.vel_mps) ** 2, axis=1)))
        ri = math.sqrt(np.mean(np.sum((integral - ph.integral_mps2) ** 2, axis=1)))
        out.append((ph.name, float(rv), float(ri)))
    return out


def with_v116_fit(base: ModelParams, z: np.ndarray, name: str = "px4-v1.16") -> ModelParams:
    """base with drag per mass, K_phi = K_theta and k_phi = k_theta set from z (V116_FIT_FIELDS,
    unscaled); the mass is kept."""
    c, k_att, kd_att = (float(v) for v in z)
    airframe = dataclasses.replace(base.airframe, drag_coeff_kgps=c * base.airframe.mass_kg)
    gains = dataclasses.replace(
        base.gains, K_phi=k_att, K_theta=k_att, k_phi=kd_att, k_theta=kd_att
    )
    return dataclasses.replace(base, name=name, airframe=airframe, gains=gains)


# SIH's linear drag SIH_KDV = 1 N/(m/s) on its SIH_MASS = 1 kg: the unfitted drag per mass.
SIH_DRAG_PER_MASS_PER_S = 1.0


def v116_unfitted() -> ModelParams:
    """The px4-v1.16 preset before the fit: SIH's drag per mass and the paper's attitude PD
    gains (VelocityControllerGains' defaults), everything else as shipped."""
    g = VelocityControllerGains()
    return with_v116_fit(
        PRESETS["px4-v1.16"],
        np.array([SIH_DRAG_PER_MASS_PER_S, g.K_phi, g.k_phi]),
        name="px4-v1.16-unfitted",
    )


def v116_fit_vector(params: ModelParams) -> np.ndarray:
    """V116_FIT_FIELDS of params (unscaled)."""
    af, g = params.airframe, params.gains
    return np.array([af.drag_coeff_kgps / af.mass_kg, g.K_phi, g.k_phi])


def minimise(
    cost, z0: np.ndarray, step: np.ndarray, xatol: float, fatol: float, max_iter: int
) -> tuple[np.ndarray, float, int]:
    """Nelder-Mead (reflection 1, expansion 2, contraction towards the worst vertex 0.5,
    shrink 0.5) from the simplex z0 + step_i e_i; stops when every vertex is within xatol of
    the best in every coordinate and the costs are within fatol, or after max_iter iterations.
    Returns (best z, its cost, iterations)."""
    pts = [z0.copy()] + [z0 + np.eye(len(z0))[i] * step[i] for i in range(len(z0))]
    vals = [cost(z) for z in pts]
    it = 0
    while it < max_iter:
        it += 1
        idx = np.argsort(vals)
        pts = [pts[i] for i in idx]
        vals = [vals[i] for i in idx]
        spread_x = max(float(np.max(np.abs(q - pts[0]))) for q in pts[1:])
        if spread_x <= xatol and vals[-1] - vals[0] <= fatol:
            break
        centroid = np.mean(pts[:-1], axis=0)
        refl = centroid + (centroid - pts[-1])
        f_r = cost(refl)
        if f_r < vals[0]:
            exp = centroid + 2.0 * (centroid - pts[-1])
            f_e = cost(exp)
            pts[-1], vals[-1] = (exp, f_e) if f_e < f_r else (refl, f_r)
        elif f_r < vals[-2]:
            pts[-1], vals[-1] = refl, f_r
        else:
            con = centroid + 0.5 * (pts[-1] - centroid)
            f_c = cost(con)
            if f_c < vals[-1]:
                pts[-1], vals[-1] = con, f_c
            else:
                for i in range(1, len(pts)):
                    pts[i] = pts[0] + 0.5 * (pts[i] - pts[0])
                    vals[i] = cost(pts[i])
    best = int(np.argmin(vals))
    return pts[best], float(vals[best]), it


def fit_v116(phases: list[EstPhase], base: ModelParams | None = None):
    """The px4-v1.16 preset minimising the velocity RMS on phases, from base (default:
    v116_unfitted()). Returns (fitted params, RMS, iterations)."""
    base = base or v116_unfitted()

    def cost(s):
        z = s * V116_SCALE
        if np.any(z < V116_LOWER) or np.any(z > V116_UPPER):
            return 1e9
        return v116_residuals(with_v116_fit(base, z), phases)["all"]

    s0 = v116_fit_vector(base) / V116_SCALE
    s, rms, iters = minimise(cost, s0, 0.25 * s0, V116_XATOL, V116_FATOL, V116_MAX_ITER)
    return with_v116_fit(base, s * V116_SCALE), rms, iters


# --------------------------------------------------------------------------------------------
# Check against the position-brake recordings: variant (a), "stop here": a position setpoint
# at the estimated position at the switch (data/px4_sih_v1.16_position_brake.summary.txt)

POSITION_BRAKE_WINDOW_S = 6.0
FORWARD_SPEED_MPS = 0.1  # "forward motion ends": the speed along the step below this
_COURSE_DEG = {"n": 0.0, "e": 90.0, "ne": 45.0}


@dataclass(frozen=True)
class BrakeCase:
    """One position brake, core frame: the estimate from the switch t0 (t_s since t0, in
    (0, 6] s), the state there and the hold point sent."""

    name: str
    speed_mps: float
    unit: np.ndarray  # (3,) the step's direction
    p0_m: np.ndarray
    v0_mps: np.ndarray
    euler0_rad: np.ndarray
    rates0_radps: np.ndarray
    integral0_mps2: np.ndarray  # reconstructed at the switch (vertical hover offset removed)
    hold_m: np.ndarray
    t_s: np.ndarray
    pos_m: np.ndarray
    vel_mps: np.ndarray


def load_position_brakes(csv_path: str | Path, diag_path: str | Path, variant: str = "a"):
    """The brakes of one variant in a position_brake run (list of BrakeCase)."""
    csv_path, diag_path = Path(csv_path), Path(diag_path)
    col, rows = _read_rows(csv_path)
    diag = _read_diag(diag_path)
    keys = ("t_s", "a", "b", "c", "vn_mps", "ve_mps", "vd_mps")
    est = np.array([[float(r[col[k]]) for k in keys] for r in rows if r[col["source"]] == "est"])
    t_est, p_est = est[:, 0], est[:, 1:4] * _NED_TO_CORE
    v_est = est[:, 4:7] * _NED_TO_CORE
    integral = diag_integral_ned(diag) * _NED_TO_CORE
    runs = _phase_runs(rows, col, diag)
    out = []
    for k, (name, t0, row) in enumerate(runs):
        parts = name.split("_")
        if parts[0] != "brake" or parts[1] != variant:
            continue
        step_start = runs[k - 1][1]
        psi = math.radians(_COURSE_DEG[parts[2]])
        unit = np.array([math.cos(psi), -math.sin(psi), 0.0])  # NED course -> core (y west)
        before = (diag.ps_t_s >= t0 - INTEGRAL_WINDOW_S) & (diag.ps_t_s < t0)
        late = (diag.ps_t_s >= t0 - HOVER_WINDOW_S) & (diag.ps_t_s >= step_start)
        i0 = integral[before].mean(axis=0)
        i0[2] -= integral[late & (diag.ps_t_s < t0), 2].mean()
        euler, rates = _attitude_core(diag, t0)
        w = (t_est > t0) & (t_est <= t0 + POSITION_BRAKE_WINDOW_S)
        hold = np.array([float(row[col[c]]) for c in ("sp_n", "sp_e", "sp_d")]) * _NED_TO_CORE
        out.append(
            BrakeCase(
                name=name,
                speed_mps=float(parts[3]),
                unit=unit,
                p0_m=_interp3(t0, t_est, p_est),
                v0_mps=_interp3(t0, t_est, v_est),
                euler0_rad=euler,
                rates0_radps=rates,
                integral0_mps2=i0,
                hold_m=hold,
                t_s=t_est[w] - t0,
                pos_m=p_est[w],
                vel_mps=v_est[w],
            )
        )
    return out


def _forward_metrics(t_s, pos_m, vel_mps, p0_m, unit) -> tuple[float | None, float]:
    """(t_fwd s: first sample with the speed along unit below FORWARD_SPEED_MPS, None if
    never; excursion m: max(0, max (p - p0) . unit)) over the samples given."""
    u = vel_mps @ unit
    slow = np.flatnonzero(u < FORWARD_SPEED_MPS)
    t_fwd = float(t_s[slow[0]]) if slow.size else None
    return t_fwd, float(max(np.max((pos_m - p0_m) @ unit, initial=0.0), 0.0))


def recorded_brake_metrics(case: BrakeCase) -> tuple[float | None, float]:
    """(t_fwd, excursion) of the recording's estimate (the summary's est t_fwd and excur)."""
    return _forward_metrics(case.t_s, case.pos_m, case.vel_mps, case.p0_m, case.unit)


def model_brake_trajectory(
    params: ModelParams, case: BrakeCase, integral: str | np.ndarray = "steady"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (n,) s, position (n, 3), velocity (n, 3)) of the model holding the case's point for
    POSITION_BRAKE_WINDOW_S from its recorded state (t in (0, 6] s, step DT_S).

    integral "steady": the integral of steady flight at the recorded velocity (drag per mass x
    v, horizontal; 0 vertical); "recorded": the one reconstructed from the diag at the switch;
    or an array (3,), core frame: that one (e.g. the observer's, dead-reckoned).
    """
    p = params.as_array()
    p[mk.P_BACKUP_HOLD] = 1.0
    x0 = np.zeros(mk.MODEL_DIM)
    x0[0:3] = case.p0_m
    x0[3:6] = case.v0_mps
    x0[6:9] = case.euler0_rad
    x0[9:12] = case.rates0_radps
    x0[12:16] = mk.hover_motor_speed(p, math.cos(case.euler0_rad[0]) * math.cos(case.euler0_rad[1]))
    if not isinstance(integral, str):
        x0[mk.S_INT : mk.S_INT + 3] = np.asarray(integral, dtype=np.float64).reshape(3)
    elif integral == "steady":
        c = params.airframe.drag_coeff_kgps / params.airframe.mass_kg
        x0[mk.S_INT : mk.S_INT + 3] = (c * case.v0_mps[0], c * case.v0_mps[1], 0.0)
    elif integral == "recorded":
        x0[mk.S_INT : mk.S_INT + 3] = case.integral0_mps2
    else:
        raise ValueError(f"integral must be 'steady' or 'recorded', got {integral!r}")
    x0[mk.S_VF : mk.S_VF + 3] = case.v0_mps
    n = int(round(POSITION_BRAKE_WINDOW_S / DT_S))
    traj = np.empty((n + 1, mk.MODEL_DIM))
    anchor = np.array([case.hold_m[0], case.hold_m[1], case.hold_m[2], 1.0])
    zero = np.zeros(mk.CMD_DIM)
    mk.rollout(x0, zero, n, zero, 0, anchor, p, DT_S, 0, traj, mk.UNIFORM, DT_S)
    return np.arange(1, n + 1) * DT_S, traj[1:, 0:3], traj[1:, 3:6]


def model_brake_metrics(
    params: ModelParams, case: BrakeCase, integral: str | np.ndarray = "steady"
) -> tuple[float | None, float]:
    """(t_fwd, excursion) of model_brake_trajectory (as recorded_brake_metrics)."""
    t, pos, vel = model_brake_trajectory(params, case, integral)
    return _forward_metrics(t, pos, vel, case.p0_m, case.unit)


def hold_from_steady_flight(
    params: ModelParams, speed_mps: float, times_s=(2.0, 3.0, 4.0, 5.0, 6.0), duration_s=20.0
):
    """The model's position hold from steady level flight at speed_mps along x, integral
    charged (drag per mass x v): (|v| at times_s, forward excursion m, the first time after
    which |v| stays below 0.3 m/s, or None)."""
    p = params.as_array()
    p[mk.P_BACKUP_HOLD] = 1.0
    c = params.airframe.drag_coeff_kgps / params.airframe.mass_kg
    g = params.gravity_mps2
    theta = math.atan2(c * speed_mps, g)  # the steady tilt that carries the drag
    x0 = np.zeros(mk.MODEL_DIM)
    x0[3] = speed_mps
    x0[7] = theta
    x0[12:16] = mk.hover_motor_speed(p, math.cos(theta))
    x0[mk.S_INT] = c * speed_mps
    x0[mk.S_VF] = speed_mps
    n = int(round(duration_s / DT_S))
    traj = np.empty((n + 1, mk.MODEL_DIM))
    zero = np.zeros(mk.CMD_DIM)
    mk.rollout(x0, zero, 0, zero, 0, np.zeros(4), p, DT_S, n, traj, mk.UNIFORM, DT_S)
    speed = np.linalg.norm(traj[:, 3:6], axis=1)
    at = [float(speed[int(round(t / DT_S))]) for t in times_s]
    fast = np.flatnonzero(speed >= 0.3)
    t_settle = None if fast.size and fast[-1] == n else float((fast[-1] + 1) * DT_S)
    return at, float(np.max(traj[:, 0])), t_settle


# SIH's thrust-to-weight: SIH_T_MAX 5 N per rotor on SIH_MASS 1 kg (4 x 5 / 9.81).
SIH_THRUST_TO_WEIGHT = 20.0 / 9.80665


def thrust_to_weight(params: ModelParams) -> float:
    """Four motors' steady thrust at voltage_max_v over the weight."""
    p = params.as_array()
    return float(p[mk.P_T_MAX] / (params.airframe.mass_kg * params.gravity_mps2))


def with_thrust_to_weight(params: ModelParams, ratio: float) -> ModelParams:
    """params with voltage_max_v set so that the thrust-to-weight is ratio (mass and k_f
    kept): the steady motor speed for that thrust, through eq. (16)'s steady state."""
    af = params.airframe
    omega = math.sqrt(ratio * af.mass_kg * params.gravity_mps2 / (4.0 * af.k_f))
    volts = omega / af.motor_kv + af.motor_kv * af.motor_resistance_ohm * af.k_t * omega**2
    return dataclasses.replace(params, airframe=dataclasses.replace(af, voltage_max_v=volts))


def position_brake_runs(data_dir: Path) -> list[tuple[Path, Path]]:
    """(main, diag) of the three position_brake runs in data_dir."""
    return [
        (
            data_dir / f"px4_sih_v1.16_position_brake{s}.csv.gz",
            data_dir / f"px4_sih_v1.16_position_brake{s}.diag.csv.gz",
        )
        for s in ("", "_rep2", "_rep3")
    ]


def horizontal_velocity_error_rms(csv_path: str | Path) -> float:
    """RMS (m/s) of the estimate's horizontal velocity error over a recording: est - truth at
    the est rows (the truth's NED velocity interpolated to their times)."""
    col, rows = _read_rows(Path(csv_path))
    keys = ("t_s", "vn_mps", "ve_mps")
    by = {
        src: np.array([[float(r[col[k]]) for k in keys] for r in rows if r[col["source"]] == src])
        for src in ("truth", "est")
    }
    truth, est = by["truth"], by["est"]
    inside = (est[:, 0] >= truth[0, 0]) & (est[:, 0] <= truth[-1, 0])
    err = est[inside, 1:3] - _interp3(est[inside, 0], truth[:, 0], truth[:, 1:3])
    return float(math.sqrt(np.mean(np.sum(err * err, axis=1))))


def _fmt_s(value: float | None) -> str:
    return "never" if value is None else f"{value:.2f}"


def _range(values) -> str:
    present = [v for v in values if v is not None]
    never = len(values) - len(present)
    text = f"{min(present):.2f}..{max(present):.2f}" if present else "never"
    return text + (f" ({never}x never)" if present and never else "")


def _main_v116(files: list[str]) -> int:
    """The px4-v1.16 preset's fit and checks (``--preset px4-v1.16 [CSV DIAG]``)."""
    data = _data_dir()
    csv_path = Path(files[0]) if files else data / "px4_sih_v1.16_velocity_v2.csv"
    diag_path = Path(files[1]) if len(files) > 1 else csv_path.with_suffix(".diag.csv")
    phases = load_v116_phases(csv_path, diag_path)
    fitted, rms, iters = fit_v116(phases)
    z = v116_fit_vector(fitted)
    af, g = fitted.airframe, fitted.gains
    print(
        f"fitted ({iters} Nelder-Mead iterations, RMS {rms:.4f} m/s): "
        f"drag per mass {z[0]:.5f} 1/s (drag_coeff_kgps={af.drag_coeff_kgps:.5f} on "
        f"{af.mass_kg} kg), K_phi=K_theta={g.K_phi:.5f} V/rad, k_phi=k_theta={g.k_phi:.5f} "
        "V/(rad/s)"
    )
    kinds = ("all",) + V116_KINDS
    print("velocity RMS, model - estimate (m/s); integral RMS, model - diag (m/s^2):")
    print(
        f"  {'preset':<20}"
        + "".join(f"{k:>9}" for k in kinds)
        + "   integral"
        + "".join(f"{k:>9}" for k in kinds)
    )
    rows = (
        ("fit", fitted),
        ("px4-v1.16 (shipped)", PRESETS["px4-v1.16"]),
        ("unfitted defaults", v116_unfitted()),
        ("paper", PRESETS["paper"]),
    )
    for label, params in rows:
        r = v116_residuals(params, phases)
        cells = "".join(f"{r[k]:9.4f}" for k in kinds)
        integral = "".join(f"{r['integral_' + k]:9.3f}" for k in kinds)
        print(f"  {label:<20}{cells}   {integral if params.loop == 'px4' else '   (no integral)'}")
    print("per phase, fit: velocity RMS m/s, integral RMS m/s^2")
    for name, rv, ri in v116_phase_table(fitted, phases):
        print(f"  {name:<14} {rv:7.3f} {ri:7.3f}")
    print("thrust-to-weight (voltage_max_v) against the RMS:")
    for tw in (SIH_THRUST_TO_WEIGHT, thrust_to_weight(fitted)):
        r = v116_residuals(with_thrust_to_weight(fitted, tw), phases)
        print(f"  T/W {tw:.2f}: all {r['all']:.5f} vertical {r['vertical']:.5f} m/s")
    print("position brakes, variant a (hold at the estimated position), est rows vs model:")
    print(
        "  speed  n  t_fwd est     model(steady I) model(rec. I) | excursion est  "
        "model(steady I) model(rec. I)"
    )
    cases = [c for run in position_brake_runs(data) for c in load_position_brakes(*run)]
    for speed in sorted({c.speed_mps for c in cases}):
        group = [c for c in cases if c.speed_mps == speed]
        rec = [recorded_brake_metrics(c) for c in group]
        steady = [model_brake_metrics(fitted, c, "steady") for c in group]
        recorded = [model_brake_metrics(fitted, c, "recorded") for c in group]
        print(
            f"  {speed:4.0f} {len(group):3d}  {_range([r[0] for r in rec]):13s} "
            f"{_range([r[0] for r in steady]):15s} {_range([r[0] for r in recorded]):13s} | "
            f"{_range([r[1] for r in rec]):14s} {_range([r[1] for r in steady]):15s} "
            f"{_range([r[1] for r in recorded]):13s}"
        )
    times = (2.0, 3.0, 4.0, 5.0, 6.0)
    at, excursion, t_settle = hold_from_steady_flight(fitted, 5.0, times)
    print(
        "hold from steady 5 m/s (integral charged): |v| "
        + ", ".join(f"{v:.2f}" for v in at)
        + f" m/s at {', '.join(f'{t:.0f}' for t in times)} s; excursion {excursion:.2f} m; "
        f"|v| stays < 0.3 m/s from {_fmt_s(t_settle)} s"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m companion.core.px4_fit", description=__doc__)
    parser.add_argument("--preset", choices=("px4-v1.16",), default="px4-v1.16")
    parser.add_argument("files", nargs="*", help="CSV [DIAG]")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    return _main_v116(args.files)


if __name__ == "__main__":
    raise SystemExit(main())
