"""Fit the ``px4`` preset's controller gains and limits to PX4 v1.16 SIH step responses.

Data: ``data/px4_sih_v1.16_response.csv`` (see its README): PX4 v1.16 SITL + SIH answering
offboard velocity steps of 1, 3, 5 m/s north/south/east/west, braking, and 1 m/s up/down.
Only the ``truth`` rows are used (SIH's true velocity, NED), converted to the core frame.

Method: every phase (one constant setpoint) is replayed in the model from a level hover state
carrying the truth velocity at the phase start; the residual is the model's velocity minus
the truth velocity at every truth sample of the phase. The cost is the RMS of that residual
over all phases; a derivative-free Nelder-Mead search over FIT_FIELDS (K_v, K_vz,
drag_coeff_kgps, K_v_near, v_knee_mps) minimises it, starting from the paper preset's
gains. The tilt limit is not searched: it is atan(4.9 / g), the recording's peak braking
acceleration (PX4's horizontal acceleration limit).

Braking envelope (a constraint, not a preference): a model that stops shorter than the vehicle
makes the safety filter optimistic, whatever its RMS. The search therefore also penalises
(heavily) any braking distance, from hover at a given speed under the backup, that falls below
ENVELOPE_MARGIN x the braking targets: the recording's own brakes (:func:`truth_brake_targets`,
the residual drift after 5 s extrapolated with its observed decay) and SHIM_BRAKE_TARGETS_M (the
shim's PX4-like autopilot braking from steady flight, measured in-process by
tests/core/test_px4_braking_envelope.py, which also checks these numbers still cover it). A
small term in the stopping time (STOP_TIME_WEIGHT) keeps the horizon, and so the filter's cost,
from growing for a negligible RMS gain.

Run ``python -m companion.core.px4_fit [CSV]`` to redo the fit; it prints the fitted values
and the residuals of the ``paper`` and ``px4`` presets. This module reads a file, so it is a
tool, not part of the filter's pure core; nothing in the runtime imports it.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.core import _model_kernels as mk
from companion.core.params import PRESETS, ModelParams

DT_S = 0.01


@dataclass(frozen=True)
class Phase:
    """One constant-setpoint phase of the recording, in the core frame (z-up)."""

    name: str
    cmd: np.ndarray  # (4,) core command
    t_s: np.ndarray  # (n,) seconds since the phase start
    vel_mps: np.ndarray  # (n, 3) truth velocity, core frame


def load_phases(path: str | Path) -> list[Phase]:
    """Truth rows grouped by phase; NED velocities and setpoints turned into the core frame."""
    runs: list[tuple[str, list[list[str]]]] = []  # contiguous runs of one phase name
    with open(path, newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and not r[0].startswith("#")]
    for row in rows[1:]:
        if row[0] != "truth":
            continue
        if not runs or runs[-1][0] != row[11]:
            runs.append((row[11], []))
        runs[-1][1].append(row)
    phases = []
    for name, run in runs:
        t = np.array([float(r[1]) for r in run])
        v_ned = np.array([[float(r[5]), float(r[6]), float(r[7])] for r in run])
        sp = [float(x) for x in run[0][8:11]]
        cmd = np.array([sp[0], -sp[1], -sp[2], 0.0])
        vel = v_ned * np.array([1.0, -1.0, -1.0])
        phases.append(Phase(name, cmd, t - t[0], vel))
    return phases


def simulate_phase(p: np.ndarray, phase: Phase) -> np.ndarray:
    """Model velocity (n, 3) at the phase's sample times, from hover + truth initial velocity."""
    n = int(math.ceil(phase.t_s[-1] / DT_S)) + 1
    x0 = np.zeros(mk.MODEL_DIM)
    x0[3:6] = phase.vel_mps[0]
    x0[12:16] = mk.hover_motor_speed(p, 1.0)
    x0[mk.S_VF : mk.S_VF + 3] = phase.vel_mps[0]
    traj = np.empty((n + 1, mk.MODEL_DIM))
    mk.rollout(x0, phase.cmd, n, phase.cmd, 0, np.zeros(4), p, DT_S, 0, traj)
    grid = np.arange(n + 1) * DT_S
    return np.stack([np.interp(phase.t_s, grid, traj[:, 3 + i]) for i in range(3)], axis=1)


def residuals(params: ModelParams, phases: list[Phase]) -> dict[str, float]:
    """RMS velocity error (m/s): overall, horizontal steps, braking, vertical."""
    p = params.as_array()
    sq: dict[str, list[float]] = {"all": [], "step": [], "brake": [], "vertical": []}
    for ph in phases:
        err = simulate_phase(p, ph) - ph.vel_mps
        e2 = np.sum(err * err, axis=1).tolist()
        sq["all"] += e2
        if "up" in ph.name or "down" in ph.name:
            sq["vertical"] += e2
        elif ph.name.startswith("step"):
            sq["step"] += e2
        elif ph.name.startswith("brake"):
            sq["brake"] += e2
    return {k: float(math.sqrt(np.mean(v))) for k, v in sq.items() if v}


# The fitted quantities, in the order of the search vector, with their search bounds. K_v stays
# <= 0.3 rad/(m/s) (g K_v <= 3 1/s, below the attitude loop's ~7 rad/s) so the fit cannot buy
# a hair-better RMS with a bang-bang law that the cascade would not follow.
FIT_FIELDS = ("K_v", "K_vz", "drag_coeff_kgps", "K_v_near", "v_knee_mps")
_LOWER = np.array([0.01, 0.05, 0.0, 0.001, 0.0])
_UPPER = np.array([0.3, 5.0, 2.0, 0.3, 5.0])
# Peak braking acceleration in the recording (README: "peaks near 4.9 m/s^2", PX4's
# horizontal acceleration limit); the tilt limit is fixed to it, not searched.
PEAK_BRAKE_MPS2 = 4.9


def with_fit_vector(base: ModelParams, z: np.ndarray, name: str = "px4") -> ModelParams:
    """base with FIT_FIELDS = z and max_tilt_rad = atan(PEAK_BRAKE_MPS2 / g)."""
    k_v, k_vz, drag, k_v_near, knee = (float(v) for v in z)
    gains = dataclasses.replace(
        base.gains,
        K_v=k_v,
        K_vz=k_vz,
        K_v_near=k_v_near,
        v_knee_mps=knee,
        max_tilt_rad=math.atan(PEAK_BRAKE_MPS2 / base.gravity_mps2),
    )
    airframe = dataclasses.replace(base.airframe, drag_coeff_kgps=drag)
    return dataclasses.replace(base, name=name, gains=gains, airframe=airframe)


def nelder_mead(cost, z0: np.ndarray, step: np.ndarray, iters: int = 200) -> np.ndarray:
    """A plain Nelder-Mead minimiser (no scipy in the runtime dependencies)."""
    pts = [z0.copy()] + [z0 + np.eye(len(z0))[i] * step[i] for i in range(len(z0))]
    vals = [cost(z) for z in pts]
    for _ in range(iters):
        idx = np.argsort(vals)
        pts = [pts[i] for i in idx]
        vals = [vals[i] for i in idx]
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
    return pts[int(np.argmin(vals))]


# The shim's PX4-like autopilot (sitl_shim.params.PX4_LIKE_GAINS on its default airframe)
# braking from 30 s of steady flight at each speed: total travel (m) until it has stopped
# (40 s), measured by tests/core/test_px4_braking_envelope.py (which asserts these still cover
# it). From steady 5 m/s it is still at 0.54 m/s after 5 s and below 0.1 m/s only after 10.8 s.
SHIM_BRAKE_TARGETS_M: tuple[tuple[float, float], ...] = (
    (1.0, 1.65),
    (2.0, 3.35),
    (3.0, 5.41),
    (4.0, 7.48),
    (5.0, 9.64),
)
# The model must brake at least this much further than every target (rounding, the shim's
# integration step, the recording's noise).
ENVELOPE_MARGIN = 1.05
# Seconds of stopping time (to < 0.1 m/s from 5 m/s) worth 0.01 m/s of RMS error: 1 / 100.
STOP_TIME_WEIGHT = 0.01
# The window (s before a brake phase's end) whose log-linear trend extrapolates the drift.
DRIFT_WINDOW_S = 2.5
BRAKE_TRAVEL_S = 40.0


def brake_travel(params: ModelParams, speed_mps: float, duration_s: float = BRAKE_TRAVEL_S):
    """(total travel m, time to < 0.1 m/s s) of the model's backup from hover at speed_mps
    along x, over duration_s (the time is duration_s if it never gets that slow)."""
    p = params.as_array()
    n = int(round(duration_s / DT_S))
    x0 = np.zeros(mk.MODEL_DIM)
    x0[3] = speed_mps
    x0[12:16] = mk.hover_motor_speed(p, 1.0)
    x0[mk.S_VF] = speed_mps
    traj = np.empty((n + 1, mk.MODEL_DIM))
    zero = np.zeros(mk.CMD_DIM)
    mk.rollout(x0, zero, 0, zero, 0, np.zeros(4), p, DT_S, n, traj)
    speed = np.linalg.norm(traj[:, 3:6], axis=1)
    slow = np.flatnonzero(speed >= 0.1)
    t_stop = duration_s if slow.size == 0 or slow[-1] == n else (slow[-1] + 1) * DT_S
    return float(np.linalg.norm(traj[-1, 0:3] - traj[0, 0:3])), float(t_stop)


def truth_brake_targets(phases: list[Phase]) -> list[tuple[str, float, float]]:
    """(phase, initial speed m/s, travel m) of every horizontal brake phase of the recording.

    The travel is the recorded distance along the initial direction over the phase (5 s) plus
    the residual drift extrapolated honestly: PX4 still moves 0.2-0.5 m/s at the phase's end
    (its estimate says it stopped), so the drift is assumed to keep decaying as it did over
    the last DRIFT_WINDOW_S (a log-linear fit of the speed along the initial direction):
    remaining travel = v_end x tau. A trend that does not decay is an error (no finite bound).
    """
    out = []
    for ph in phases:
        if not ph.name.startswith("brake") or "up" in ph.name or "down" in ph.name:
            continue
        v0 = ph.vel_mps[0, 0:2]
        u_hat = v0 / np.linalg.norm(v0)
        u = ph.vel_mps[:, 0:2] @ u_hat
        dist = float(np.sum(0.5 * (u[1:] + u[:-1]) * np.diff(ph.t_s)))
        tail = ph.t_s > ph.t_s[-1] - DRIFT_WINDOW_S
        slope = np.polyfit(ph.t_s[tail], np.log(np.maximum(u[tail], 1e-3)), 1)[0]
        if not slope < 0.0:
            raise ValueError(f"{ph.name}: the drift does not decay; no braking distance")
        out.append((ph.name, float(np.linalg.norm(v0)), dist + max(float(u[-1]), 0.0) / -slope))
    return out


def envelope_targets(phases: list[Phase]) -> list[tuple[float, float]]:
    """(speed m/s, travel m) pairs the px4 preset must out-brake: shim and recording."""
    return list(SHIM_BRAKE_TARGETS_M) + [(v, d) for _, v, d in truth_brake_targets(phases)]


def envelope_shortfall(params: ModelParams, targets: list[tuple[float, float]]) -> float:
    """Sum of the relative shortfalls max(0, margin x target - model) / target (0 = covered)."""
    short = 0.0
    for speed, target in targets:
        travel, _ = brake_travel(params, speed)
        short += max(0.0, ENVELOPE_MARGIN * target - travel) / target
    return short


def fit(phases: list[Phase], base: ModelParams | None = None) -> ModelParams:
    """The px4 preset that minimises the overall RMS velocity error on phases, subject to
    braking at least as far as every envelope target (penalty), plus STOP_TIME_WEIGHT x the
    stopping time from 5 m/s."""
    base = base or PRESETS["paper"]
    targets = envelope_targets(phases)

    def cost(z):
        if np.any(z < _LOWER) or np.any(z > _UPPER):
            return 1e9
        params = with_fit_vector(base, z)
        rms = residuals(params, phases)["all"]
        _, t_stop = brake_travel(params, 5.0)
        return rms + 2.0 * envelope_shortfall(params, targets) + STOP_TIME_WEIGHT * t_stop

    z0 = np.array([base.gains.K_v, base.gains.K_vz, 0.1, 0.05, 1.0])
    z = nelder_mead(cost, z0, np.array([0.05, 0.3, 0.05, 0.03, 0.3]), iters=300)
    # One restart with a smaller simplex: the penalty's kinks stall the first search.
    z = nelder_mead(cost, z, np.array([0.03, 0.3, 0.02, 0.005, 0.2]), iters=200)
    return with_fit_vector(base, z)


def _default_csv() -> Path:
    """The copy of the recording that ships with the repository's tests."""
    return Path(__file__).resolve().parents[2] / "tests" / "data" / "px4_sih_v1.16_response.csv"


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    path = Path(args[0]) if args else _default_csv()
    phases = load_phases(path)
    fitted = fit(phases)
    g, af = fitted.gains, fitted.airframe
    print(
        f"fitted: K_v={g.K_v:.4f} K_vz={g.K_vz:.4f} K_v_near={g.K_v_near:.4f} "
        f"v_knee_mps={g.v_knee_mps:.4f} drag_coeff_kgps={af.drag_coeff_kgps:.4f} "
        f"max_tilt_rad={g.max_tilt_rad:.4f} (fixed)"
    )
    targets = envelope_targets(phases)
    for label, params in (("paper", PRESETS["paper"]), ("px4", PRESETS["px4"]), ("fit", fitted)):
        r = residuals(params, phases)
        travel_5, t_stop_5 = brake_travel(params, 5.0)
        print(
            label,
            " ".join(f"{k}={v:.3f}" for k, v in r.items()),
            f"brake5={travel_5:.2f}m stop5={t_stop_5:.2f}s",
            f"shortfall={envelope_shortfall(params, targets):.3f}",
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
