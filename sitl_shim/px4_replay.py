"""Replay PX4 recordings through the shim and report how closely the shim answers like PX4.

Every phase of a recording (``sitl_shim.px4_recordings``) is flown again, on the simulated
clock, by the shim's autopilot, physics and estimator (the ``px4-v1.16`` pairing by default),
with the same setpoints: velocity-only steps and brakes, the acceleration feed-forward of the
accff recording, position setpoints, PX4 Hold. The replay is recorded as a ``Flight`` in the
recording's time base, so the same metric functions judge both, and :func:`fit_report` puts
them side by side against the acceptance bounds of the project's issue "The shim must fail
the way a real PX4 fails":

- 63 % rise time of every velocity step: median absolute error <= 0.2 s (the recording's one
  outlier step, ``px4_recordings.RISE_OUTLIER``, is discounted, and named in the report);
- distance travelled in the 5 s after each velocity brake within +-15 %, speed left after 5 s
  within +-0.15 m/s, PX4's acceleration setpoint over the brake within +-0.5 m/s^2;
- the estimator error's rms and correlation time per axis within +-30 %;
- the accff recording: distance to stop from 5 m/s within +-15 %;
- the position-brake recordings: time until forward motion ends and excursion within +-20 %
  for each kind of brake (position here, position there, Hold, zero velocity), per speed.

Position setpoints that the recording computed from PX4's estimate at the switch (brake (a)
"stop here": the estimated position; (b) "stop there": p + v |v| / 8) are computed from the
shim's own estimate at the same moment, since the replayed vehicle is not exactly where the
recorded one was; every other position setpoint is replayed as recorded (the replay starts at
the recording's estimated position, so the frames agree).

    python -m sitl_shim.px4_replay [--data DIR] [--seed S] [--json]
    python -m sitl_shim.px4_replay --estimate-errors [--model-seconds S] [--seed S] [--json]

``--estimate-errors`` prints the distributions of estimate - truth over every recording
(|b_p|, its increments over 0.1-16 s, |b_v| and its integral) beside the same from the
estimator model's error processes alone (:func:`estimate_error_report`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitl_shim import px4_recordings as rec
from sitl_shim.autopilot import FRAME_LOCAL_NED, PositionTarget
from sitl_shim.estimator import PlaybackEstimator, simulate_errors
from sitl_shim.pairings import pairing
from sitl_shim.px4_modes import FlightMode
from sitl_shim.sim import Simulation

SAMPLE_DT_S = 0.02  # 50 Hz, the recordings' setpoint rate
_SETTLE_BEFORE_S = 6.0
# Type masks as the recordings sent them (data README).
_MASK_VELOCITY = 0x05C7
_MASK_VELOCITY_ACCFF = 0x0407
_MASK_POSITION = 0x0DF8
_STOP_THERE_DIVISOR = 8.0  # brake (b): p + v |v| / 8


@dataclass
class _Samples:
    t: list
    truth_pos: list
    truth_vel: list
    est_pos: list
    est_vel: list
    att: list
    pos_sp_t: list
    vel_sp: list
    acc_sp: list
    pos_sp: list


def _target_for(sim: Simulation, phase) -> PositionTarget | str:
    """The SET_POSITION_TARGET_LOCAL_NED to stream during ``phase``, or "hold"."""
    cmd = phase.command
    kind = cmd.kind
    if kind == "hold":
        return "hold"
    if kind == "velocity":
        v = tuple(float(x) for x in cmd.velocity_ned)
        return PositionTarget(FRAME_LOCAL_NED, _MASK_VELOCITY, velocity_ned=v)
    if kind == "velocity_accff":
        v = tuple(float(x) for x in cmd.velocity_ned)
        a = tuple(float(x) for x in cmd.acceleration_ned)
        return PositionTarget(
            FRAME_LOCAL_NED, _MASK_VELOCITY_ACCFF, velocity_ned=v, acceleration_ned=a
        )
    if kind == "position":
        est = sim.autopilot.estimate
        assert est is not None
        p = np.array(cmd.position_ned, dtype=np.float64)
        if getattr(phase, "kind", "") == "brake" and getattr(phase, "variant", None) in ("a", "b"):
            p = np.array(est.position_ned, dtype=np.float64)
            if phase.variant == "b":
                p = stop_there_position(est.position_ned, est.velocity_ned)
        return position_target(p)
    raise ValueError(f"phase {phase.name}: command kind {kind!r} cannot be replayed")


def position_target(position_ned) -> PositionTarget:
    """A position-only SET_POSITION_TARGET_LOCAL_NED (mask 0x0DF8, as the recordings sent)."""
    return PositionTarget(
        FRAME_LOCAL_NED, _MASK_POSITION, position_ned=tuple(float(x) for x in position_ned)
    )


def stop_there_position(position_ned, velocity_ned) -> np.ndarray:
    """Brake (b)'s point, "stop there": p + v |v| / 8 horizontally (v the horizontal velocity),
    at the same altitude."""
    p = np.array(position_ned, dtype=np.float64).reshape(3)
    v = np.array(velocity_ned[:2], dtype=np.float64)
    p[:2] += v * math.hypot(v[0], v[1]) / _STOP_THERE_DIVISOR
    return p


def playback_estimator(flight, t0_s: float) -> PlaybackEstimator:
    """The recording's own estimate error, to be played back from recording time ``t0_s``."""
    t, vel_err, pos_err = rec.estimator_errors_ned(flight)
    ok = np.all(np.isfinite(pos_err), axis=1) & np.all(np.isfinite(vel_err), axis=1)
    return PlaybackEstimator(t[ok], pos_err[ok], vel_err[ok], t0_s=t0_s)


class FlightRecorder:
    """Samples a simulation (truth, estimate, attitude, PX4's own setpoints) into a ``Flight``
    in a time base of one's choosing (``t_rec``: the sample's time there)."""

    def __init__(self) -> None:
        self._samples = _Samples([], [], [], [], [], [], [], [], [], [])

    def sample(self, sim: Simulation, t_rec: float) -> None:
        _sample(sim, self._samples, t_rec)

    def flight(self, name: str, phases) -> rec.Flight:
        return _as_flight(name, self._samples, phases)


def airborne_simulation(
    *,
    pairing_name: str = "px4-v1.16",
    seed: int = 0,
    start_ned=(0.0, 0.0, 0.0),
    altitude_m: float = 10.0,
    params: dict[str, float] | None = None,
    estimator=None,
) -> Simulation:
    """A simulation of ``pairing_name`` (``estimator`` overrides its model) armed, taken off
    from ``start_ned`` to ``altitude_m`` and settled in Hold (at least 6 s after the climb)."""
    sim = Simulation(
        **pairing(pairing_name).simulation_kwargs(estimator),
        start_ned=np.array(start_ned, dtype=np.float64),
        mavlink=False,
        truth=False,
        seed=seed,
        params=params,
    )
    if not sim.arm().accepted:
        raise RuntimeError("the shim refused to arm")
    sim.takeoff(float(altitude_m))
    sim.run_for(climb_duration_s(altitude_m))
    return sim


def climb_duration_s(altitude_m: float) -> float:
    """How long :func:`airborne_simulation` flies the take-off (climb at 1.5 m/s, then 6 s)."""
    return max(_SETTLE_BEFORE_S, abs(float(altitude_m)) / 1.5 + _SETTLE_BEFORE_S)


def apply_command(sim: Simulation, target: PositionTarget | str, what: str = "") -> None:
    """Stream ``target`` at 50 Hz (switching to offboard if not there yet: PX4 wants the stream
    first), or ``"hold"``: stop the stream and switch to PX4 Hold."""
    if isinstance(target, str):
        if target != "hold":
            raise ValueError(f"{what}: unknown command {target!r}")
        sim.set_offboard_target(None)
        sim.hold()
        return
    sim.set_offboard_target(target)
    if sim.mode is not FlightMode.OFFBOARD:
        sim.run_for(SAMPLE_DT_S)
        if not sim.start_offboard().accepted:
            raise RuntimeError(f"{what}: offboard refused")


def _sample(sim: Simulation, s: _Samples, t_rec: float) -> None:
    x = sim.physics.state
    est = sim.autopilot.estimate
    s.t.append(t_rec)
    s.truth_pos.append(x[0:3].copy())
    s.truth_vel.append(x[3:6].copy())
    s.att.append(x[6:9].copy())
    if est is not None:
        s.est_pos.append(np.array(est.position_ned, dtype=np.float64))
        s.est_vel.append(np.array(est.velocity_ned, dtype=np.float64))
    else:
        s.est_pos.append(x[0:3].copy())
        s.est_vel.append(x[3:6].copy())
    ctl = sim.last_control
    s.pos_sp_t.append(t_rec)
    if ctl is None:
        s.vel_sp.append(np.full(3, np.nan))
        s.acc_sp.append(np.full(3, np.nan))
        s.pos_sp.append(np.full(3, np.nan))
    else:
        s.vel_sp.append(np.array(ctl.velocity_sp_ned))
        s.acc_sp.append(np.array(ctl.acceleration_sp_ned))
        s.pos_sp.append(np.array(ctl.position_sp_ned))


def replay(
    flight,
    *,
    pairing_name: str = "px4-v1.16",
    seed: int = 0,
    params: dict[str, float] | None = None,
    estimator=None,
):
    """Fly ``flight``'s phases again in the shim; returns the replay as a ``Flight``.

    ``estimator``: ``"playback"`` (the recording's own estimate error, see
    ``PlaybackEstimator``), an ``EstimatorModel``, or None for the pairing's own model.
    """
    phases = list(flight.phases)
    if not phases:
        raise ValueError(f"{flight.name}: no phases to replay")
    first = phases[0]
    k0 = int(np.searchsorted(flight.est_t_s, first.start_s))
    k0 = min(k0, len(flight.est_t_s) - 1)
    p_start = np.array(flight.est_pos_ned[k0], dtype=np.float64)
    if isinstance(estimator, str) and estimator == "playback":
        climb_s = climb_duration_s(p_start[2])
        estimator = playback_estimator(flight, t0_s=first.start_s - climb_s)
    sim = airborne_simulation(
        pairing_name=pairing_name,
        seed=seed,
        start_ned=(p_start[0], p_start[1], 0.0),
        altitude_m=-float(p_start[2]),
        params=params,
        estimator=estimator,
    )
    offset = sim.t_s - first.start_s
    recorder = FlightRecorder()
    for phase in phases:
        apply_command(sim, _target_for(sim, phase), phase.name)
        end = phase.end_s + offset
        while sim.t_s < end - 0.5 * sim.dt_s:
            sim.run_until(min(end, sim.t_s + SAMPLE_DT_S))
            recorder.sample(sim, sim.t_s - offset)
    return recorder.flight(f"{flight.name} (shim {pairing_name}, seed {seed})", flight.phases)


def _as_flight(name: str, s: _Samples, phases):
    t = np.array(s.t)
    return rec.Flight(
        name=name,
        truth_t_s=t,
        truth_pos_ned=np.array(s.truth_pos),
        truth_vel_ned=np.array(s.truth_vel),
        est_t_s=t.copy(),
        est_pos_ned=np.array(s.est_pos),
        est_vel_ned=np.array(s.est_vel),
        att_t_s=t.copy(),
        att_euler_rad=np.array(s.att),
        pos_sp_t_s=np.array(s.pos_sp_t),
        vel_sp_ned=np.array(s.vel_sp),
        acc_sp_ned=np.array(s.acc_sp),
        pos_sp_pos_ned=np.array(s.pos_sp),
        phases=tuple(phases),
        origin_lla=np.full(3, np.nan),
        truth_offset_ned=np.zeros(3),
    )


# Acceptance bounds (the item 6).
RISE_MEDIAN_ABS_ERROR_S = 0.2
BRAKE_DISTANCE_REL = 0.15
BRAKE_SPEED_LEFT_ABS_MPS = 0.15
BRAKE_INTEGRAL_ABS_MPS2 = 0.5
ESTIMATOR_REL = 0.30
ACCFF_STOP_REL = 0.15
POSITION_BRAKE_REL = 0.20
ESTIMATOR_SEEDS = 8


@dataclass(frozen=True)
class Check:
    """One figure, recorded against replayed, and whether it is within its bound."""

    group: str
    item: str
    recorded: float | None
    shim: float | None
    bound: str
    passed: bool


def _rel_check(group, item, recorded, shim, rel) -> Check:
    if recorded is None or shim is None:
        ok = recorded is None and shim is None
    else:
        ok = abs(shim - recorded) <= rel * abs(recorded)
    return Check(group, item, recorded, shim, f"+-{rel * 100:.0f} %", ok)


def _abs_check(group, item, recorded, shim, tol, unit) -> Check:
    ok = recorded is not None and shim is not None and abs(shim - recorded) <= tol
    return Check(group, item, recorded, shim, f"+-{tol:g} {unit}", ok)


def velocity_checks(recorded, replayed, label: str) -> list[Check]:
    """Rise times, brake distances, speed left and the integral, truth and estimate rows."""
    out: list[Check] = []
    for source in ("truth", "est"):
        errors = []
        for a, b in zip(
            rec.step_rise_times(recorded, source),
            rec.step_rise_times(replayed, source),
            strict=True,
        ):
            outlier = a.phase == rec.RISE_TIME_OUTLIER_PHASE and "velocity_v2" in recorded.name
            if a.t63_s is not None and b.t63_s is not None and not outlier:
                errors.append(abs(b.t63_s - a.t63_s))
        median = float(np.median(errors)) if errors else None
        out.append(
            Check(
                f"{label} {source}",
                f"63 % rise, median |error| over {len(errors)} steps (s)",
                0.0,
                median,
                f"<= {RISE_MEDIAN_ABS_ERROR_S} s",
                median is not None and median <= RISE_MEDIAN_ABS_ERROR_S,
            )
        )
        for a, b in zip(
            rec.brake_metrics(recorded, source), rec.brake_metrics(replayed, source), strict=True
        ):
            g = f"{label} {source}"
            out.append(
                _rel_check(
                    g,
                    f"{a.phase}: distance in 5 s (m)",
                    a.distance_5s_m,
                    b.distance_5s_m,
                    BRAKE_DISTANCE_REL,
                )
            )
            out.append(
                _abs_check(
                    g,
                    f"{a.phase}: speed left after 5 s (m/s)",
                    a.speed_along_5s_mps,
                    b.speed_along_5s_mps,
                    BRAKE_SPEED_LEFT_ABS_MPS,
                    "m/s",
                )
            )
            if source == "truth":
                # The integral (acceleration setpoint less its P term) from 0.5 s to 5 s.
                diffs = [
                    abs(y - x)
                    for x, y in zip(
                        a.integral_along_mps2[1:], b.integral_along_mps2[1:], strict=True
                    )
                    if math.isfinite(x) and math.isfinite(y)
                ]
                worst = max(diffs) if diffs else None
                out.append(
                    Check(
                        g,
                        f"{a.phase}: integral 0.5-5 s, max |error| (m/s^2)",
                        0.0,
                        worst,
                        f"<= {BRAKE_INTEGRAL_ABS_MPS2} m/s^2",
                        worst is not None and worst <= BRAKE_INTEGRAL_ABS_MPS2,
                    )
                )
    return out


def accff_checks(recorded, replayed) -> list[Check]:
    """The accff recording: distance to stop (the excursion) from 5 m/s, truth rows."""
    out = []
    for a, b in zip(
        rec.brake_metrics(recorded, "truth"), rec.brake_metrics(replayed, "truth"), strict=True
    ):
        if a.speed_mps >= 5.0:
            out.append(
                _rel_check(
                    "accff truth",
                    f"{a.phase}: stop distance (m)",
                    a.excursion_m,
                    b.excursion_m,
                    ACCFF_STOP_REL,
                )
            )
    return out


def estimator_checks(recorded, replays) -> list[Check]:
    """rms and correlation time of estimate - truth per axis: the recording's one run against
    the mean over ``replays`` (the pairing's drawn model, several seeds: its statistics, not
    one sample path)."""
    ra = rec.estimator_error_stats(recorded)
    rbs = [rec.estimator_error_stats(f) for f in replays]
    out = []
    for label, sa, pick in (
        ("velocity (body x, y, z)", ra.velocity_body, lambda st: st.velocity_body),
        ("position (N, E, D)", ra.position_ned, lambda st: st.position_ned),
    ):
        rms_b = np.mean([pick(st).rms for st in rbs], axis=0)
        tau_b = np.nanmean([pick(st).tau_s for st in rbs], axis=0)
        for i, axis in enumerate("xyz" if label.startswith("velocity") else "NED"):
            out.append(
                _rel_check(
                    "estimator",
                    f"{label} {axis}: rms",
                    float(sa.rms[i]),
                    float(rms_b[i]),
                    ESTIMATOR_REL,
                )
            )
            ta, tb = float(sa.tau_s[i]), float(tau_b[i])
            out.append(
                _rel_check(
                    "estimator",
                    f"{label} {axis}: correlation time (s)",
                    ta if math.isfinite(ta) else None,
                    tb if math.isfinite(tb) else None,
                    ESTIMATOR_REL,
                )
            )
    return out


def position_brake_checks(recorded_runs, replayed_runs) -> list[Check]:
    """For each kind of brake and speed, over all directions and runs: the median time until
    forward motion ends and the median excursion, truth and estimate rows."""
    out = []
    for source in ("truth", "est"):
        cases: dict[tuple[str, float], tuple[list, list, list, list]] = {}
        for fa, fb in zip(recorded_runs, replayed_runs, strict=True):
            for a, b in zip(
                rec.position_brake_metrics(fa, source),
                rec.position_brake_metrics(fb, source),
                strict=True,
            ):
                c = cases.setdefault((a.variant, a.speed_mps), ([], [], [], []))
                c[0].append(a.t_fwd_s)
                c[1].append(b.t_fwd_s)
                c[2].append(a.excursion_m)
                c[3].append(b.excursion_m)
        for (variant, speed), (ta, tb, ea, eb) in sorted(cases.items()):
            g = f"position brakes {source}"
            out.append(
                _rel_check(
                    g,
                    f"{variant} {speed:g} m/s: t_fwd median (s)",
                    _median_or_none(ta),
                    _median_or_none(tb),
                    POSITION_BRAKE_REL,
                )
            )
            out.append(
                _rel_check(
                    g,
                    f"{variant} {speed:g} m/s: excursion median (m)",
                    float(np.median(ea)),
                    float(np.median(eb)),
                    POSITION_BRAKE_REL,
                )
            )
    return out


def _median_or_none(values) -> float | None:
    """Median where at least half the cases have a value (else None: "never" in the data)."""
    vals = [v for v in values if v is not None]
    if len(vals) * 2 < len(values):
        return None
    return float(np.median(vals))


def load_recordings(data_dir: Path):
    """(velocity_v2, velocity_accff_v2, [position_brake, _rep2, _rep3]) from ``data_dir``."""
    d = Path(data_dir)
    v2 = rec.load_velocity_recording(
        d / "px4_sih_v1.16_velocity_v2.csv", d / "px4_sih_v1.16_velocity_v2.diag.csv"
    )
    accff = rec.load_velocity_recording(
        d / "px4_sih_v1.16_velocity_accff_v2.csv", d / "px4_sih_v1.16_velocity_accff_v2.diag.csv"
    )
    return v2, accff, position_brake_runs(d)


def fit_report(data_dir: Path, seed: int = 0) -> list[Check]:
    """Every check of the module docstring, for the recordings in ``data_dir``."""
    v2, accff, runs = load_recordings(data_dir)
    checks = velocity_checks(v2, replay(v2, seed=seed, estimator="playback"), "velocity")
    checks += accff_checks(accff, replay(accff, seed=seed, estimator="playback"))
    checks += estimator_checks(v2, [replay(v2, seed=seed + k) for k in range(ESTIMATOR_SEEDS)])
    checks += position_brake_checks(
        runs, [replay(f, seed=seed, estimator="playback") for f in runs]
    )
    return checks


def position_brake_runs(data_dir: Path) -> list:
    """The three position-brake recordings in ``data_dir``, as ``Flight`` s."""
    d = Path(data_dir)
    return [
        rec.load_position_brake_recording(
            d / f"px4_sih_v1.16_position_brake{suffix}.csv.gz",
            d / f"px4_sih_v1.16_position_brake{suffix}.diag.csv.gz",
        )
        for suffix in ("", "_rep2", "_rep3")
    ]


def format_checks(checks: list[Check]) -> str:
    def fmt(v):
        return "never" if v is None else f"{v:.3f}"

    lines = [f"{'group':22s} {'item':52s} {'PX4':>8s} {'shim':>8s}  bound        ok"]
    for c in checks:
        lines.append(
            f"{c.group:22s} {c.item:52s} {fmt(c.recorded):>8s} {fmt(c.shim):>8s}  {c.bound:12s} "
            f"{'yes' if c.passed else 'NO'}"
        )
    passed = sum(c.passed for c in checks)
    lines.append(f"{passed} of {len(checks)} checks within their bounds")
    return "\n".join(lines)


MODEL_SECONDS = 2000.0
"""Length of the simulated error processes that the recordings' distributions are set against."""


@dataclass(frozen=True, eq=False)
class EstimateErrorReport:
    """Estimate - truth over every recording against the shim's estimator model: the
    distributions (``px4_recordings.error_distribution``) and PX4's hover tilt error
    (``px4_recordings.hover_tilt_errors_deg``; quantiles ``rec.ERROR_QUANTILES``, degrees;
    the model has no attitude error)."""

    recordings: rec.ErrorDistribution
    model: rec.ErrorDistribution
    model_name: str
    model_seed: int
    tilt_deg: tuple[float, ...]
    tilt_seconds: float

    def as_dict(self) -> dict:
        return {
            "recordings": self.recordings.as_dict(),
            "model": {**self.model.as_dict(), "name": self.model_name, "seed": self.model_seed},
            "tilt_error_deg": {
                **dict(zip(rec.ERROR_QUANTILE_NAMES, self.tilt_deg, strict=True)),
                "seconds": self.tilt_seconds,
            },
        }


def estimate_error_report(
    flights, *, model=None, model_seconds: float = MODEL_SECONDS, seed: int = 0
) -> EstimateErrorReport:
    """:class:`EstimateErrorReport` of ``flights`` against ``model`` (default: the px4-v1.16
    pairing's estimator model, px4-sih) simulated for ``model_seconds`` from ``seed``."""
    if model is None:
        model = pairing("px4-v1.16").estimator
    tilts = [rec.hover_tilt_errors_deg(f) for f in flights]
    tilt = np.concatenate(tilts)
    # hover time: the samples times each recording's median truth interval
    tilt_seconds = sum(
        x.size * float(np.median(np.diff(f.truth_t_s))) for x, f in zip(tilts, flights, strict=True)
    )
    return EstimateErrorReport(
        recordings=rec.recorded_error_distribution(flights),
        model=rec.error_distribution([simulate_errors(model, model_seconds, seed=seed)]),
        model_name=model.name,
        model_seed=seed,
        tilt_deg=tuple(float(x) for x in np.percentile(tilt, rec.ERROR_QUANTILES)),
        tilt_seconds=tilt_seconds,
    )


def format_estimate_errors(report: EstimateErrorReport) -> str:
    """The tables of :class:`EstimateErrorReport`: horizontal, then vertical."""
    r, m = report.recordings, report.model
    rows = [("|b_p| (m)", "", r.position, m.position)]
    rows += [
        ("|b_p(t+tau) - b_p(t)| (m)", f"{w:g}", r.position_increments[w], m.position_increments[w])
        for w in r.position_increments
    ]
    rows.append(("|b_v| (m/s)", "", r.velocity, m.velocity))
    rows += [
        ("|int b_v dt| over tau (m)", f"{w:g}", r.velocity_integrals[w], m.velocity_integrals[w])
        for w in r.velocity_integrals
    ]
    lines = [
        f"estimate - truth: {r.series} recordings ({r.seconds:.0f} s) against the shim's "
        f"{report.model_name} model ({m.seconds:.0f} s simulated, seed {report.model_seed})",
    ]
    head = "p50    p99  p99.9    max"
    for axis in ("horizontal", "vertical"):
        lines.append("")
        lines.append(
            f"{axis:<27s} {'tau s':>5s}   recorded: {head}   model: {head}   model/rec p99"
        )
        for label, tau, qa, qb in rows:
            a, b = getattr(qa, axis), getattr(qb, axis)
            ratio = b[1] / a[1] if a[1] > 0 else math.nan
            cells_a = " ".join(f"{x:6.3f}" for x in a)
            cells_b = " ".join(f"{x:6.3f}" for x in b)
            lines.append(f"{label:<27s} {tau:>5s}   {cells_a}   {cells_b}   {ratio:6.2f}")
    t = report.tilt_deg
    lines.append("")
    lines.append(
        f"PX4 tilt error in hover (indirect, from the true acceleration; "
        f"{report.tilt_seconds:.0f} s): p50 {t[0]:.2f}  p99 {t[1]:.2f}  p99.9 {t[2]:.2f}  "
        f"max {t[3]:.2f} deg (the model has no attitude error; the yaw error is not observable)"
    )
    return "\n".join(lines)


def default_data_dir() -> Path:
    """The recordings' folder in this repository (tests/data)."""
    return Path(__file__).resolve().parent.parent / "tests" / "data"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m sitl_shim.px4_replay", description=__doc__.split("\n")[0]
    )
    p.add_argument("--data", type=Path, default=default_data_dir(), help="folder of the recordings")
    p.add_argument("--seed", type=int, default=0, help="seed of the drawn estimator")
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--estimate-errors",
        action="store_true",
        help="instead of the fit table: estimate - truth distributions (position error, its "
        "increments, velocity error and its integral) of every recording against the "
        "estimator model",
    )
    p.add_argument(
        "--model-seconds",
        type=float,
        default=MODEL_SECONDS,
        help="with --estimate-errors: length of the simulated model errors (s)",
    )
    args = p.parse_args(argv)
    if args.estimate_errors:
        try:
            v2, accff, runs = load_recordings(args.data)
            report = estimate_error_report(
                [v2, accff, *runs], model_seconds=args.model_seconds, seed=args.seed
            )
        except (OSError, ValueError) as exc:
            print(f"px4_replay: {exc}", file=sys.stderr)
            return 2
        print(json.dumps(report.as_dict()) if args.json else format_estimate_errors(report))
        return 0
    try:
        checks = fit_report(args.data, args.seed)
    except (OSError, ValueError) as exc:
        print(f"px4_replay: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps([c.__dict__ for c in checks]))
    else:
        print(format_checks(checks))
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = [
    "SAMPLE_DT_S",
    "Check",
    "EstimateErrorReport",
    "FlightRecorder",
    "airborne_simulation",
    "apply_command",
    "climb_duration_s",
    "default_data_dir",
    "estimate_error_report",
    "fit_report",
    "format_checks",
    "format_estimate_errors",
    "load_recordings",
    "position_brake_runs",
    "position_target",
    "replay",
    "stop_there_position",
]
