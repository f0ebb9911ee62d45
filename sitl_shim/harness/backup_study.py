"""Which backup stops a PX4 v1.16 vehicle: the candidates measured in the shim and in the data.

    python -m sitl_shim.harness.backup_study [--json] [--seeds N] [--speeds 1,2,3,4,5]

When Backstop must stop it sends its backup manoeuvre. Zero velocity does not stop PX4 v1.16:
its velocity integral (carrying the drag) and its biased velocity estimate carry the vehicle on
for seconds (``tests/data/px4_sih_v1.16_position_brake.summary.txt``). This flies every
candidate backup in the shim's ``px4-v1.16`` pairing (PX4's PositionControl, SIH drag, the
``px4-sih`` estimator seeded by the seed, seeds 0..N-1), in process on the simulated clock:
take off to 10 m, fly offboard velocity north at v0, and at t_b switch to the candidate, sent as
offboard setpoints re-sent at 50 Hz as a companion would (except Hold):

- (a) zero velocity (mask 0x05C7, what Backstop sends today);
- (b) position only at the *estimated* position at t_b (0x0DF8);
- (c) position only at p_est + v_est |v_est| / 8;
- (d) PX4 Hold mode (no setpoints);
- (e3, e4, e6) position + velocity feed-forward (0x0DC0) along a constant-deceleration profile
  from (p_est, v_est) at t_b, decel a = 3, 4, 6 m/s^2: p_ref(tau) = p0 + u (s0 tau - a tau^2/2),
  v_ref = u max(s0 - a tau, 0), p_ref's end point held after (u, s0: the horizontal direction
  and speed of v_est; the altitude held at p_est's);
- (f3, f4, f6) as (e) plus acceleration feed-forward -a u while braking (0x0C00).

Two protocols, both from the same flight (the simulation is copied at each t_b, so every
candidate starts from the same state and estimator error):

- ``steady`` (the study): t_b after 20 s at v0, three time constants of the slow pole of PX4's
  velocity PID on SIH's drag (s^2 + (P + k_drag) s + I = 0: tau = 6.6 s), so the integral carries
  ~95 % of the drag, as after a long cruise; 10 s flown after t_b, wander over its last 5 s;
- ``recorded``: as the recordings flew it, t_b after 6 s at v0 (the integral ~2/3 charged), 6 s
  after t_b, wander over 3-6 s (the summary's residual window); candidates (a)-(d) only, for the
  side-by-side with PX4.

Metrics, from the shim's ground truth (not the estimate) along the initial direction u; the
first three and the vertical one are ``px4_recordings.position_brake_metrics``' (``t_zero_s``,
``excursion_m``, ``overshoot_m``, ``dalt_*``), the same functions judge the recordings:

- ``t_fwd_s``: from t_b until the true along-track velocity first <= 0 (None: not within the
  window);
- ``excursion_m``: the largest true along-track displacement after t_b;
- ``overshoot_m``: how far past the candidate's final setpoint (PX4's own position setpoint at
  the window's end; Hold: its hold point) it went, the setpoint placed relative to the true
  position at t_b as it was relative to the estimate (None: zero velocity has none);
- ``settle_s``: the time after t_b after which |v_true| stays < 0.3 m/s (None: not within the
  window);
- ``wander_speed_mps``, ``wander_position_m``: max |v_true| and max |p_true - p_true(end)| over
  the window's last part;
- ``vertical_m``: max |altitude change| after t_b.

Per (candidate, speed): mean and max over the seeds. The recordings' (a)-(d) brakes (their
letters: a = position at the estimate, b = at p + v|v|/8, c = Hold, d = zero velocity; mapped to
this study's) get the same metrics over their 6 s brakes, mean and max over 3 runs x 2-3
directions. The end: the recommendation, from the steady protocol at the highest speed: the
candidate that stops in every seed with the smallest worst-case excursion.

Harness code: it drives the shim in process and never imports ``companion``.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from sitl_shim import px4_recordings as rec
from sitl_shim import px4_replay
from sitl_shim.autopilot import FRAME_LOCAL_NED, PositionTarget

PAIRING = "px4-v1.16"
ALTITUDE_M = 10.0  # as the recordings
NORTH = np.array([1.0, 0.0, 0.0])
SETTLE_SPEED_MPS = 0.3
DEFAULT_SEEDS = 5
DEFAULT_SPEEDS = (1.0, 2.0, 3.0, 4.0, 5.0)
MASK_POSITION_VELOCITY = 0x0DC0  # position + velocity; acceleration, yaw, yaw rate ignored
MASK_POSITION_VELOCITY_ACCEL = 0x0C00  # position + velocity + acceleration; yaw ignored


@dataclass(frozen=True)
class Candidate:
    """One backup: ``kind`` 'velocity_zero', 'position_here', 'position_there', 'hold' or
    'profile' (decel ``decel_mps2``, with the acceleration feed-forward if ``accel_ff``)."""

    key: str
    label: str
    kind: str
    decel_mps2: float = 0.0
    accel_ff: bool = False


CANDIDATES: tuple[Candidate, ...] = (
    Candidate("a", "velocity zero", "velocity_zero"),
    Candidate("b", "position at estimate", "position_here"),
    Candidate("c", "position p+v|v|/8", "position_there"),
    Candidate("d", "PX4 Hold", "hold"),
    *(Candidate(f"e{a:g}", f"pos+vel profile {a:g}", "profile", a) for a in (3.0, 4.0, 6.0)),
    *(Candidate(f"f{a:g}", f"pos+vel+acc {a:g}", "profile", a, True) for a in (3.0, 4.0, 6.0)),
)
BY_KEY = {c.key: c for c in CANDIDATES}
RECORDED_KEYS = ("a", "b", "c", "d")
FROM_RECORDING_VARIANT = {"d": "a", "a": "b", "b": "c", "c": "d"}
"""The recordings' brake letter -> this study's candidate (tests/data/README.md)."""


@dataclass(frozen=True)
class Protocol:
    name: str
    step_s: float  # flown at v0 before t_b
    window_s: float  # flown after t_b; every metric is taken over it
    wander_s: float  # the wander is taken over the window's last wander_s
    candidates: tuple[str, ...]


STEADY = Protocol("steady", 20.0, 10.0, 5.0, tuple(c.key for c in CANDIDATES))
RECORDED = Protocol(
    "recorded",
    6.0,
    rec.POSITION_BRAKE_WINDOW_S,
    rec.RESIDUAL_WINDOW_S[1] - rec.RESIDUAL_WINDOW_S[0],
    RECORDED_KEYS,
)
PROTOCOLS = (RECORDED, STEADY)  # in the order of their t_b


# --------------------------------------------------------------------------------------------
# The backups as setpoints


def backup_command(
    candidate: Candidate, p_est, v_est
) -> tuple[Callable[[float], PositionTarget | str], bool]:
    """(command(tau) -> the setpoint to stream tau s after t_b, or "hold"; whether it changes
    with tau) for ``candidate`` switched to at the estimate (``p_est``, ``v_est``)."""
    p0 = np.array(p_est, dtype=np.float64).reshape(3)
    kind = candidate.kind
    if kind == "velocity_zero":
        target = PositionTarget(FRAME_LOCAL_NED, rec.MASK_VELOCITY, velocity_ned=(0.0, 0.0, 0.0))
        return (lambda tau: target), False
    if kind == "hold":
        return (lambda tau: "hold"), False
    if kind == "position_here":
        target = px4_replay.position_target(p0)
        return (lambda tau: target), False
    if kind == "position_there":
        target = px4_replay.position_target(px4_replay.stop_there_position(p0, v_est))
        return (lambda tau: target), False
    if kind != "profile":
        raise ValueError(f"candidate {candidate.key}: unknown kind {kind!r}")
    vh = np.array([v_est[0], v_est[1], 0.0], dtype=np.float64)
    s0 = float(np.linalg.norm(vh))
    u = vh / s0 if s0 > 1e-6 else np.zeros(3)
    a = float(candidate.decel_mps2)
    t_stop = s0 / a
    mask = MASK_POSITION_VELOCITY_ACCEL if candidate.accel_ff else MASK_POSITION_VELOCITY

    def command(tau: float) -> PositionTarget:
        t = min(max(tau, 0.0), t_stop)
        p = p0 + u * (s0 * t - 0.5 * a * t * t)
        v = u * max(s0 - a * tau, 0.0)
        acc = -a * u if (candidate.accel_ff and tau < t_stop) else np.zeros(3)
        return PositionTarget(
            FRAME_LOCAL_NED,
            mask,
            position_ned=tuple(float(x) for x in p),
            velocity_ned=tuple(float(x) for x in v),
            acceleration_ned=tuple(float(x) for x in acc),
        )

    return command, True


# --------------------------------------------------------------------------------------------
# Metrics (one implementation for the shim and the recordings)


@dataclass(frozen=True)
class BrakeFigures:
    """One brake's figures from the truth (module docstring)."""

    v0_mps: float
    t_fwd_s: float | None
    excursion_m: float
    overshoot_m: float | None
    settle_s: float | None
    wander_speed_mps: float
    wander_position_m: float
    vertical_m: float


METRICS = (
    # field, header, unit, None means: "never" (within the window) or "n/a"
    ("v0_mps", "v0 true", "m/s", "n/a"),
    ("t_fwd_s", "t_fwd", "s", "never"),
    ("excursion_m", "excursion", "m", "n/a"),
    ("overshoot_m", "overshoot", "m", "n/a"),
    ("settle_s", "settle", "s", "never"),
    ("wander_speed_mps", "wander |v|", "m/s", "n/a"),
    ("wander_position_m", "wander |dp|", "m", "n/a"),
    ("vertical_m", "vertical", "m", "n/a"),
)


def _settle_and_wander(t, pos, vel, t0: float, window_s: float, wander_s: float):
    w = (t > t0) & (t <= t0 + window_s)
    tw, pw = t[w], pos[w]
    speed = np.linalg.norm(vel[w], axis=1)
    above = np.flatnonzero(speed >= SETTLE_SPEED_MPS)
    if above.size == 0:
        settle = 0.0
    elif above[-1] == tw.size - 1:
        settle = None
    else:
        settle = float(tw[above[-1] + 1] - t0)
    late = tw >= tw[-1] - wander_s
    wander_speed = float(speed[late].max())
    wander_position = float(np.linalg.norm(pw[late] - pw[-1], axis=1).max())
    return settle, wander_speed, wander_position


def brake_figures(
    flight: rec.Flight, window_s: float, wander_s: float
) -> list[tuple[rec.Phase, BrakeFigures]]:
    """The figures of every brake of ``flight`` (a recording or a shim flight), from the truth."""
    t, pos, vel = flight.series("truth")
    out = []
    for m in rec.position_brake_metrics(flight, "truth", window_s=window_s):
        phase = flight.phase(m.phase)
        late = _settle_and_wander(t, pos, vel, phase.start_s, window_s, wander_s)
        vertical = max(-m.dalt_min_m, m.dalt_max_m)
        # (v0, t_fwd, excursion, overshoot, settle, wander speed, wander position, vertical)
        figures = BrakeFigures(m.v0_mps, m.t_zero_s, m.excursion_m, m.overshoot_m, *late, vertical)
        out.append((phase, figures))
    return out


# --------------------------------------------------------------------------------------------
# Flying


@dataclass(frozen=True)
class Run:
    """One candidate's brake: which, from where, and its figures."""

    source: str  # "shim" or "PX4"
    protocol: str
    candidate: str
    speed_mps: float
    seed: int | None  # the shim's seed; None for a recording
    case: str  # the recording's phase and run, or the shim's seed
    figures: BrakeFigures


def _fly_candidate(sim, candidate: Candidate, speed: float, protocol: Protocol) -> rec.Flight:
    """From ``sim`` at t_b: the candidate for ``protocol.window_s``, sampled at 50 Hz."""
    state = sim.vehicle_state()  # the estimate, as a companion reads it
    command, varies = backup_command(candidate, state.position_ned, state.velocity_ned)
    t_b = sim.t_s
    recorder = px4_replay.FlightRecorder()
    recorder.sample(sim, t_b)
    px4_replay.apply_command(sim, command(0.0), candidate.key)
    end = t_b + protocol.window_s
    while sim.t_s < end - 0.5 * sim.dt_s:
        sim.run_until(min(end, sim.t_s + px4_replay.SAMPLE_DT_S))
        recorder.sample(sim, sim.t_s)
        if varies:
            sim.set_offboard_target(command(sim.t_s - t_b))
    final_sp = np.array(sim.last_control.position_sp_ned, dtype=np.float64)
    kind = {"velocity_zero": "velocity", "hold": "hold"}.get(candidate.kind, "position")
    nan3 = np.full(3, np.nan)
    phase = rec.Phase(
        name=f"brake_{candidate.key}_n_{speed:g}",
        start_s=t_b,
        end_s=end,
        kind="brake",
        command=rec.PhaseCommand(kind, nan3, final_sp, nan3, None),
        speed_mps=speed,
        direction="n",
        direction_ned=NORTH,
        variant=candidate.key,
        switch_est_pos_ned=np.array(state.position_ned, dtype=np.float64),
    )
    return recorder.flight(f"backup {candidate.key} {speed:g} m/s", (phase,))


def fly(speed_mps: float, seed: int, protocols=PROTOCOLS, candidates=None) -> list[Run]:
    """Take off, fly north at ``speed_mps``; at each protocol's t_b (in order of ``step_s``)
    fly each of its candidates (``candidates``: only these keys) from a copy of the
    simulation."""
    sim = px4_replay.airborne_simulation(pairing_name=PAIRING, seed=seed, altitude_m=ALTITUDE_M)
    step = PositionTarget(FRAME_LOCAL_NED, rec.MASK_VELOCITY, velocity_ned=(speed_mps, 0.0, 0.0))
    px4_replay.apply_command(sim, step, "step")
    t_step = sim.t_s
    runs = []
    for protocol in sorted(protocols, key=lambda p: p.step_s):
        sim.run_until(t_step + protocol.step_s)
        for key in protocol.candidates:
            if candidates is not None and key not in candidates:
                continue
            flight = _fly_candidate(copy.deepcopy(sim), BY_KEY[key], speed_mps, protocol)
            ((_, figures),) = brake_figures(flight, protocol.window_s, protocol.wander_s)
            runs.append(Run("shim", protocol.name, key, speed_mps, seed, f"seed {seed}", figures))
    return runs


def recording_runs(data_dir: Path) -> list[Run]:
    """The recordings' brakes (their 6 s windows, the recorded protocol), as this study's."""
    runs = []
    for flight in px4_replay.position_brake_runs(data_dir):
        for phase, figures in brake_figures(flight, RECORDED.window_s, RECORDED.wander_s):
            runs.append(
                Run(
                    "PX4",
                    RECORDED.name,
                    FROM_RECORDING_VARIANT[phase.variant],
                    float(phase.speed_mps),
                    None,
                    f"{flight.name} {phase.name}",
                    figures,
                )
            )
    return runs


# --------------------------------------------------------------------------------------------
# Summary


@dataclass(frozen=True)
class Stat:
    """Mean and max over the cases that have a value; ``never``: how many have none."""

    mean: float | None
    max: float | None
    min: float | None
    never: int
    n: int


def _stat(values) -> Stat:
    present = [v for v in values if v is not None]
    if not present:
        return Stat(None, None, None, len(values), len(values))
    return Stat(
        float(np.mean(present)),
        float(max(present)),
        float(min(present)),
        len(values) - len(present),
        len(values),
    )


def summarise(runs: list[Run]) -> dict[tuple[str, str, str, float], dict[str, Stat]]:
    """(source, protocol, candidate, speed) -> {metric: Stat} over the seeds (or cases)."""
    groups: dict[tuple[str, str, str, float], list[Run]] = {}
    for r in runs:
        groups.setdefault((r.source, r.protocol, r.candidate, r.speed_mps), []).append(r)
    order = {c.key: i for i, c in enumerate(CANDIDATES)}
    out = {}
    for key in sorted(groups, key=lambda k: (k[0] != "shim", k[1], order[k[2]], k[3])):
        rs = groups[key]
        out[key] = {f: _stat([getattr(r.figures, f) for r in rs]) for f, *_ in METRICS}
    return out


def _cell(s: Stat, none_means: str, window_s: float) -> str:
    if s.mean is None:
        return none_means if none_means == "n/a" else f"never({s.n})"
    if s.never:
        return f"{s.mean:.2f}/>{window_s:g} ({s.never}x)"
    return f"{s.mean:.2f}/{s.max:.2f}"


_WIDTHS = (7, 16, 11, 11, 16, 11, 11, 10)  # v0, then the metrics
_LABEL = 30


def _header() -> str:
    top = "".join(f"{h:>{w}} " for (_, h, _, _), w in zip(METRICS, _WIDTHS, strict=True))
    bottom = "".join(f"{u:>{w}} " for (_, _, u, _), w in zip(METRICS, _WIDTHS, strict=True))
    return f"{'':{_LABEL}}{'cand':>5} {top}\n{'':{_LABEL + 6}}{bottom}"


def _row(label: str, key: str, stats: dict[str, Stat], window_s: float) -> str:
    v0 = stats["v0_mps"]
    cells = [f"{v0.mean:.2f}"]
    for field, _, _, none_means in METRICS[1:]:
        cells.append(_cell(stats[field], none_means, window_s))
    body = "".join(f"{c:>{w}} " for c, w in zip(cells, _WIDTHS, strict=True))
    return f"{label:{_LABEL}}{key:>5} {body}"


def _section(title: str, protocol: Protocol, cells: str) -> list[str]:
    return [
        f"== {title}: {protocol.step_s:g} s at v0, truth over the {protocol.window_s:g} s after "
        f"t_b, wander over the last {protocol.wander_s:g} s; cells mean/max over {cells}",
        _header(),
    ]


def format_tables(summary, protocols=PROTOCOLS) -> str:
    """The steady protocol's table (every candidate), then the recorded protocol's shim rows
    beside the recordings' (at the recordings' speeds)."""
    lines = []
    names = {p.name for p in protocols}
    if STEADY.name in names:
        lines += _section(f"shim {PAIRING}, integral charged", STEADY, "seeds")
        for speed in sorted({k[3] for k in summary if k[:2] == ("shim", STEADY.name)}):
            for c in CANDIDATES:
                stats = summary.get(("shim", STEADY.name, c.key, speed))
                if stats is not None:
                    lines.append(_row(f"{speed:g} m/s {c.label}", c.key, stats, STEADY.window_s))
            lines.append("")
    if RECORDED.name in names:
        title = "shim beside PX4 v1.16 SIH (the recordings), as recorded"
        lines += _section(title, RECORDED, "seeds (shim), 3 runs x directions (PX4)")
        px4_speeds = {k[3] for k in summary if k[:2] == ("PX4", RECORDED.name)}
        for speed in sorted(px4_speeds or {k[3] for k in summary if k[1] == RECORDED.name}):
            for key in RECORDED_KEYS:
                for source in ("shim", "PX4"):
                    stats = summary.get((source, RECORDED.name, key, speed))
                    if stats is not None:
                        n = stats["v0_mps"].n
                        row = f"{speed:g} {source:4} {BY_KEY[key].label[:15]} n={n}"
                        lines.append(_row(row, key, stats, RECORDED.window_s))
            lines.append("")
    return "\n".join(lines).rstrip()


# --------------------------------------------------------------------------------------------
# Recommendation


def recommend(summary) -> dict | None:
    """From the steady protocol at the highest speed: among the candidates whose true forward
    motion ends in every seed, the one with the smallest worst-case excursion (then the
    shortest worst-case t_fwd). Settling is reported, not ranked: 0.3 m/s is about the true
    speed that holding an estimated position leaves (the estimate's wander)."""
    keys = [k for k in summary if k[:2] == ("shim", STEADY.name)]
    if not keys:
        return None
    speed = max(k[3] for k in keys)
    rows = {k[2]: summary[k] for k in keys if k[3] == speed}
    reliable = [key for key, st in rows.items() if st["t_fwd_s"].never == 0]
    ranked = sorted(reliable, key=lambda k: (rows[k]["excursion_m"].max, rows[k]["t_fwd_s"].max))
    unreliable = sorted(set(rows) - set(reliable))
    if not ranked:
        return {"speed_mps": speed, "candidate": None, "unreliable": unreliable}
    best = ranked[0]
    return {
        "speed_mps": speed,
        "candidate": best,
        "label": BY_KEY[best].label,
        "ranking": [
            {"candidate": k, "excursion_max_m": rows[k]["excursion_m"].max} for k in ranked
        ],
        "unreliable": unreliable,
        "figures": {f: asdict(rows[best][f]) for f, *_ in METRICS},
        "velocity_zero": {f: asdict(rows["a"][f]) for f, *_ in METRICS} if "a" in rows else None,
    }


def format_recommendation(rec_: dict | None, summary) -> str:
    if rec_ is None:
        return "no recommendation: the steady protocol was not flown"
    speed = rec_["speed_mps"]
    if rec_["candidate"] is None:
        return f"no candidate stopped and settled in every seed from {speed:g} m/s"
    f = {k: Stat(**v) for k, v in rec_["figures"].items()}
    lines = [
        f"RECOMMENDATION (shim {PAIRING}, from {speed:g} m/s after {STEADY.step_s:g} s at speed,"
        f" {f['v0_mps'].n} seeds): ({rec_['candidate']}) {rec_['label']}",
        f"  true forward motion ends after {f['t_fwd_s'].mean:.2f} s mean, {f['t_fwd_s'].max:.2f}"
        f" s max; excursion {f['excursion_m'].min:.2f}..{f['excursion_m'].max:.2f} m "
        f"(mean {f['excursion_m'].mean:.2f}); past its setpoint by {_fmt(f['overshoot_m'].max)}"
        f" m max; |v| < {SETTLE_SPEED_MPS} m/s for good after "
        + _cell(f["settle_s"], "never", STEADY.window_s)
        + " s mean/max",
        f"  residual wander over the last {STEADY.wander_s:g} s: |v| <= "
        f"{f['wander_speed_mps'].max:.2f} m/s, |p - p_end| <= {f['wander_position_m'].max:.2f} m;"
        f" vertical <= {f['vertical_m'].max:.2f} m",
        "  ranking by worst-case excursion (stops in every seed): "
        + ", ".join(f"{r['candidate']} {r['excursion_max_m']:.2f} m" for r in rec_["ranking"]),
    ]
    if rec_["unreliable"]:
        lines.append(
            "  forward motion not ended in every seed within "
            f"{STEADY.window_s:g} s: {', '.join(rec_['unreliable'])}"
        )
    a = rec_.get("velocity_zero")
    if a is not None:
        a = {k: Stat(**v) for k, v in a.items()}
        lines.append(
            f"  against (a) velocity zero: excursion {a['excursion_m'].mean:.2f}/"
            f"{a['excursion_m'].max:.2f} m mean/max, forward motion ends "
            + (
                f"after {a['t_fwd_s'].max:.2f} s max"
                if not a["t_fwd_s"].never
                else f"not within {STEADY.window_s:g} s in {a['t_fwd_s'].never} of {a['t_fwd_s'].n}"
            )
        )
    px4 = {
        k[3]: v for k, v in summary.items() if k[:3] == ("PX4", RECORDED.name, rec_["candidate"])
    }
    if px4:
        s = px4[max(px4)]
        lines.append(
            f"  PX4 recordings, same candidate from {max(px4):g} m/s nominal (v0 "
            f"{s['v0_mps'].min:.2f}..{s['v0_mps'].max:.2f}, 6 s steps): forward motion ends after "
            f"{_fmt(s['t_fwd_s'].max)} s max, excursion {_fmt(s['excursion_m'].max)} m max"
        )
    else:
        lines.append("  no PX4 recording of this candidate (or none loaded): shim figures only")
    return "\n".join(lines)


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.2f}"


# --------------------------------------------------------------------------------------------
# Command line


def _parse_speeds(text: str) -> list[float]:
    try:
        speeds = [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"speeds {text!r}: a comma list of numbers (m/s)") from None
    if not speeds or not all(math.isfinite(v) and 0.0 < v <= 12.0 for v in speeds):
        raise ValueError(f"speeds {text!r}: each in (0, 12] m/s (MPC_XY_VEL_MAX)")
    return list(dict.fromkeys(speeds))


def study(seeds: int, speeds, data_dir: Path | None, candidates=None, progress=None) -> dict:
    """Every flight (``candidates``: only these keys) and the recordings; the report (what
    ``--json`` prints)."""
    t0 = time.monotonic()
    runs: list[Run] = []
    for speed in speeds:
        for seed in range(seeds):
            runs += fly(speed, seed, candidates=candidates)
            if progress is not None:
                progress(f"{speed:g} m/s seed {seed}: {time.monotonic() - t0:.0f} s")
    if data_dir is not None:
        runs += recording_runs(data_dir)
    summary = summarise(runs)
    return {
        "pairing": PAIRING,
        "protocols": [asdict(p) for p in PROTOCOLS],
        "candidates": [asdict(c) for c in CANDIDATES],
        "seeds": list(range(seeds)),
        "speeds_mps": list(speeds),
        "runs": [
            {**{k: v for k, v in asdict(r).items() if k != "figures"}, **asdict(r.figures)}
            for r in runs
        ],
        "summary": [
            {
                "source": k[0],
                "protocol": k[1],
                "candidate": k[2],
                "speed_mps": k[3],
                **{f: asdict(s) for f, s in v.items()},
            }
            for k, v in summary.items()
        ],
        "recommendation": recommend(summary),
        "wall_time_s": round(time.monotonic() - t0, 1),
        "_summary": summary,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m sitl_shim.harness.backup_study", description=__doc__.splitlines()[0]
    )
    p.add_argument("--seeds", type=int, default=DEFAULT_SEEDS, help="seeds 0..N-1 (default 5)")
    p.add_argument(
        "--speeds", default=",".join(f"{v:g}" for v in DEFAULT_SPEEDS), help="m/s, comma list"
    )
    p.add_argument(
        "--data", type=Path, default=px4_replay.default_data_dir(), help="the recordings"
    )
    p.add_argument(
        "--candidates",
        default=None,
        help=f"only these, comma list of {','.join(BY_KEY)} (default all)",
    )
    p.add_argument("--no-recordings", action="store_true", help="the shim only")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    args = p.parse_args(argv)
    if args.seeds < 1:
        p.error("--seeds must be >= 1")
    try:
        speeds = _parse_speeds(args.speeds)
    except ValueError as exc:
        p.error(str(exc))
    candidates = None
    if args.candidates is not None:
        candidates = [k.strip() for k in args.candidates.split(",") if k.strip()]
        unknown = [k for k in candidates if k not in BY_KEY]
        if unknown or not candidates:
            p.error(f"--candidates {args.candidates!r}: a comma list of {','.join(BY_KEY)}")
    data_dir = None if args.no_recordings else args.data
    try:
        report = study(
            args.seeds,
            speeds,
            data_dir,
            candidates,
            lambda s: print(s, file=sys.stderr, flush=True),
        )
    except (OSError, ValueError) as exc:
        print(f"backup_study: {exc}", file=sys.stderr)
        return 2
    summary = report.pop("_summary")
    if args.json:
        print(json.dumps(report))
    else:
        print(format_tables(summary))
        print()
        print(format_recommendation(report["recommendation"], summary))
        print(f"\n({report['wall_time_s']:.0f} s)")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
