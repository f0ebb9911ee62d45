"""The real PX4 v1.16 + SIH recordings as NED time series, and the metrics the shim is judged by.

Recordings (``tests/data/README.md``): PX4 v1.16.0 SITL with its SIH quadrotor, driven over
MAVLink with offboard setpoints at 50 Hz.

- ``px4_sih_v1.16_velocity_v2.csv`` (+ ``.diag.csv``): velocity-only setpoints (type mask 0x05C7)
  stepped to 1, 3 and 5 m/s north/south and east/west for 6 s, then zero for 5 s ("brake");
  1 m/s up and down. ``..._velocity_accff_v2``: the same with acceleration feed-forward
  1.0 x the velocity setpoint (type mask 0x0407; it cancels SIH's linear drag).
- ``px4_sih_v1.16_position_brake*.csv.gz`` (+ ``.diag.csv.gz``; three runs): 6 s at 1/3/5 m/s
  north, east or north-east, then a 6 s brake of variant (a) position setpoint at the
  estimated position, (b) position setpoint at p + v|v|/8, (c) PX4 Hold mode, (d) zero
  velocity.

:func:`load_velocity_recording` and :func:`load_position_brake_recording` turn a file pair into
a :class:`Flight`. The metric functions take a :class:`Flight` and ``source='truth'|'est'``;
their docstrings give each metric's exact definition, which is the contract a shim replay of
the same setpoints is judged by (build a :class:`Flight` from the replay with the same phases).

Conventions: NED world frame, SI units, times in seconds on the recording's own clock (the
arrival time at the recorder; every file of a run shares it; each position_brake run has its
own time base). The unit vector of a horizontal step is (cos psi, sin psi, 0) with
psi = atan2(sp_ve, sp_vn) (the summary.txt was computed this way; it decides ties of the
0.01 m/s-quantised truth velocity with a threshold).

Pure numpy and the standard library; the shim never imports ``companion``.
"""

from __future__ import annotations

import csv
import gzip
import math
import operator
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

EARTH_RADIUS_M = 6371000.0
"""PX4's CONSTANTS_RADIUS_OF_EARTH, the radius of its azimuthal equidistant map projection."""

MASK_VELOCITY = 0x05C7
"""SET_POSITION_TARGET_LOCAL_NED type mask: velocity only (what Backstop sends)."""
MASK_VELOCITY_ACCFF = 0x0407
"""Velocity plus acceleration feed-forward (the accff recording)."""
MASK_POSITION = 0x0DF8
"""Position only (position_brake settle phases and brakes a, b)."""

MPC_XY_VEL_P_ACC = 1.8
"""PX4 v1.16 default horizontal velocity P gain (m/s^2 per m/s), used to recover the integral."""
MPC_Z_VEL_P_ACC = 4.0
"""PX4 v1.16 default vertical velocity P gain (m/s^2 per m/s)."""

RISE_FRACTION = 0.63
"""The rise time is measured to 63 % of the step (one time constant of a first-order lag)."""
BRAKE_WINDOW_S = 5.0
"""Velocity recordings: the metrics of a brake look at the 5 s after it starts."""
POSITION_BRAKE_WINDOW_S = 6.0
"""position_brake recordings: each brake lasts 6 s."""
MOVING_THRESHOLD_MPS = 0.1
"""Below this speed (along the direction, or horizontal) the vehicle counts as stopped."""
PEAK_DECEL_HALF_WINDOW_S = 0.1
"""Peak deceleration: least-squares slope over +-0.1 s (a 0.2 s window) around each sample."""
RESIDUAL_WINDOW_S = (3.0, 6.0)
"""Residual wander: mean horizontal speed from 3 s to 6 s after the switch."""
ACC_SP_SAMPLE_TIMES_S = tuple(0.5 * k for k in range(11))
"""A brake's acceleration setpoint is sampled at 0, 0.5, ..., 5 s after its start."""

RISE_TIME_OUTLIER_PHASE = "step_x_1"
RISE_TIME_OUTLIER_REASON = (
    "px4_sih_v1.16_velocity_v2, truth, step_x_1 (1 m/s north): the true velocity starts at "
    "-0.15 m/s and creeps up to only ~0.6 m/s in 6 s, so 63 % is reached after 2.15 s (2.78 s "
    "when measured to 63 % of the setpoint itself, the README's '2.8 s'). PX4 regulates its "
    "estimate, which reaches 63 % in 0.93 s and ~0.75 m/s after 3 s (the drag is carried by the "
    "slowly growing integral term); the estimate reads ~0.12 m/s above the truth in that "
    "stretch (its correlated velocity error), so the truth's 63 % point falls on the slow tail. "
    "No other step of this recording shows it (every other truth rise is 0.44-1.06 s). It is a "
    "property of 1 m/s steps, not of one run: in the position_brake runs 6 of the 24 truth "
    "steps at 1 m/s take 1.6-3.0 s, none at 3 or 5 m/s (the estimate's 0.1-0.4 m/s correlated "
    "error is a large part of a 1 m/s step)."
)
"""The one outlier among the velocity-only recording's rise times, and why."""

_MAIN_REQUIRED = (
    "source",
    "t_s",
    "a",
    "b",
    "c",
    "vn_mps",
    "ve_mps",
    "vd_mps",
    "sp_vn",
    "sp_ve",
    "sp_vd",
    "phase",
)
_POSITION_SP_COLUMNS = ("sp_n", "sp_e", "sp_d")
_DIAG_REQUIRED = ("kind", "t_s", "time_boot_ms", "c1", "c2", "c3", "c4", "c5", "c6", "phase")
_PHASE_RE = re.compile(r"^(settle|step|brake)_([abcd])_(n|e|ne)_(\d+)$")
_VELOCITY_PHASE_RE = re.compile(r"^(step|brake)_(x|y|up|down)_(\d+)$")
_DIRECTION_COURSE_DEG = {"n": 0.0, "e": 90.0, "ne": 45.0}


# --------------------------------------------------------------------------------------------
# Data classes


@dataclass(frozen=True, eq=False)
class PhaseCommand:
    """The command in force during a phase.

    ``kind``: ``'velocity'`` (velocity setpoint, mask 0x05C7), ``'velocity_accff'`` (velocity
    plus acceleration feed-forward, mask 0x0407), ``'position'`` (position setpoint, mask
    0x0DF8) or ``'hold'`` (PX4 Hold mode, AUTO.LOITER: no offboard setpoint in effect).
    ``velocity_ned`` (m/s), ``position_ned`` (m) and ``acceleration_ned`` (m/s^2) are (3,)
    arrays, NaN where the command has none. Positions are in PX4's local (EKF) frame, i.e. the
    frame of the estimate. For ``'hold'`` ``position_ned`` is PX4's own hold point (the first
    diag ``tgt`` row of the phase, projected by PX4 around its origin), not something sent.
    ``type_mask`` is the SET_POSITION_TARGET_LOCAL_NED mask (None for Hold).
    """

    kind: str
    velocity_ned: np.ndarray
    position_ned: np.ndarray
    acceleration_ned: np.ndarray
    type_mask: int | None


@dataclass(frozen=True, eq=False)
class Phase:
    """One phase of a recording: a constant command from ``start_s`` to ``end_s``.

    ``kind``: ``'settle'``, ``'step'``, ``'brake'`` or ``'other'``. ``start_s`` is the earliest
    of: the first row (main or diag) carrying the phase's name, and the diag ``switch`` row of a
    position_brake brake (the recorder's switch instant). ``end_s`` is the next phase's start
    (the last row's time for the last phase).

    ``speed_mps`` is the step speed named by the phase (1, 3 or 5; for a brake, the speed of the
    step before it). ``direction`` is the step's compass direction: ``'n'``, ``'s'``, ``'e'``,
    ``'w'``, ``'ne'``, ``'up'`` or ``'down'``; ``direction_ned`` its unit vector. ``variant`` is
    the position_brake letter ``a``-``d`` (None in the velocity recordings). The velocity
    recordings' ``settle`` phases have none of these (None); a position_brake settle phase
    carries the labels of its case (``settle_b_n_3``: b, n, 3). ``switch_est_pos_ned`` is the
    estimate the recorder used at a position_brake switch (diag ``switch`` row; NaN elsewhere).
    """

    name: str
    start_s: float
    end_s: float
    kind: str
    command: PhaseCommand
    speed_mps: float | None = None
    direction: str | None = None
    direction_ned: np.ndarray | None = None
    variant: str | None = None
    switch_est_pos_ned: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class Flight:
    """A recorded (or replayed) flight as NED SI time series.

    - ``truth_*``: SIH's true state (HIL_STATE_QUATERNION). Its position is converted from
      lat/lon/alt to local NED in the estimate's frame: with the EKF origin where the file
      gives it (position_brake diag ``origin`` row, PX4's azimuthal equidistant projection); where
      it does not (the v2 velocity recordings), by projecting around the first truth sample and
      adding the constant offset that makes the mean of estimate - truth zero over the flight
      (``truth_offset_ned``; the position error's rms is then about its mean).
    - ``est_*``: PX4's estimate (LOCAL_POSITION_NED).
    - ``att_*``: PX4's attitude (roll, pitch, yaw rad).
    - ``pos_sp_*``: PX4's own POSITION_TARGET_LOCAL_NED (vehicle_local_position_setpoint): the
      velocity and acceleration setpoint its position controller produced; ``pos_sp_pos_ned``
      its position setpoint (NaN where absent). The acceleration setpoint is the velocity PID's
      output, NED, m/s^2 (positive north/east/down; gravity not included).
    - ``origin_lla``: EKF origin (lat deg, lon deg, alt m AMSL), NaN when not recorded.

    Times are non-decreasing; a few rows share a timestamp (batched arrival). A replay of the
    same setpoints is judged by building a Flight from its own series with the recording's
    phases (:func:`flight_from_series`; ``dataclasses.replace`` a phase to give it the
    replay's own hold point).
    """

    name: str
    truth_t_s: np.ndarray
    truth_pos_ned: np.ndarray
    truth_vel_ned: np.ndarray
    est_t_s: np.ndarray
    est_pos_ned: np.ndarray
    est_vel_ned: np.ndarray
    att_t_s: np.ndarray
    att_euler_rad: np.ndarray
    pos_sp_t_s: np.ndarray
    vel_sp_ned: np.ndarray
    acc_sp_ned: np.ndarray
    pos_sp_pos_ned: np.ndarray
    phases: tuple[Phase, ...]
    origin_lla: np.ndarray
    truth_offset_ned: np.ndarray

    def series(self, source: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t_s, pos_ned, vel_ned) of ``'truth'`` or ``'est'``."""
        if source == "truth":
            return self.truth_t_s, self.truth_pos_ned, self.truth_vel_ned
        if source == "est":
            return self.est_t_s, self.est_pos_ned, self.est_vel_ned
        raise ValueError(f"source must be 'truth' or 'est', got {source!r}")

    def phase(self, name: str) -> Phase:
        """The first phase called ``name`` (ValueError if there is none)."""
        for ph in self.phases:
            if ph.name == name:
                return ph
        raise ValueError(f"{self.name}: no phase {name!r}")


# --------------------------------------------------------------------------------------------
# Reading


def _open_text(path: Path):
    if path.name.endswith(".gz"):
        return gzip.open(path, "rt", newline="")
    return path.open(newline="")


def _read_table(path: Path, required: tuple[str, ...]) -> tuple[dict[str, int], list[list[str]]]:
    """Column index and data rows of a recording CSV (rows starting with '#' are comments)."""
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    try:
        with _open_text(path) as fh:
            rows = [r for r in csv.reader(fh) if r and not r[0].startswith("#")]
    except (OSError, EOFError, UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"{path}: cannot be read as a CSV recording ({exc})") from exc
    if not rows:
        raise ValueError(f"{path}: empty file (no header row)")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in required if c not in header]
    if missing:
        raise ValueError(f"{path}: missing column(s) {', '.join(missing)}; header is {header}")
    if len(rows) < 2:
        raise ValueError(f"{path}: no data rows")
    return {name: i for i, name in enumerate(header)}, rows[1:]


def _floats(path: Path, rows: list[list[str]], cols: list[int], what: str) -> np.ndarray:
    pick = operator.itemgetter(*cols)
    try:
        values = [list(map(float, pick(r))) for r in rows]
    except (ValueError, IndexError, TypeError) as exc:
        raise ValueError(
            f"{path}: a {what} row has a missing or non-numeric value ({exc})"
        ) from exc
    return np.array(values, dtype=float).reshape(len(rows), len(cols))


@dataclass
class _Main:
    truth_t: np.ndarray
    truth_abc: np.ndarray
    truth_vel: np.ndarray
    est_t: np.ndarray
    est_pos: np.ndarray
    est_vel: np.ndarray
    runs: list[tuple[str, float, list[str]]]  # (phase, first time, first row) per contiguous run
    col: dict[str, int]


def _read_main(path: Path, extra: tuple[str, ...] = ()) -> _Main:
    col, rows = _read_table(path, _MAIN_REQUIRED + extra)
    truth = [r for r in rows if r[col["source"]] == "truth"]
    est = [r for r in rows if r[col["source"]] == "est"]
    others = {r[col["source"]] for r in rows} - {"truth", "est"}
    if others:
        raise ValueError(f"{path}: unknown source value(s) {sorted(others)} (truth|est)")
    if len(truth) < 2 or len(est) < 2:
        raise ValueError(f"{path}: needs truth and est rows (got {len(truth)} and {len(est)})")
    cols = [col[c] for c in ("t_s", "a", "b", "c", "vn_mps", "ve_mps", "vd_mps")]
    tr = _floats(path, truth, cols, "truth")
    es = _floats(path, est, cols, "est")
    runs: list[tuple[str, float, list[str]]] = []
    for r in rows:
        name = r[col["phase"]]
        if not runs or runs[-1][0] != name:
            try:
                runs.append((name, float(r[col["t_s"]]), r))
            except ValueError as exc:
                raise ValueError(f"{path}: non-numeric t_s {r[col['t_s']]!r}") from exc
    for label, t in (("truth", tr[:, 0]), ("est", es[:, 0])):
        if np.any(np.diff(t) < 0.0):
            raise ValueError(f"{path}: {label} times go backwards")
    return _Main(tr[:, 0], tr[:, 1:4], tr[:, 4:7], es[:, 0], es[:, 1:4], es[:, 4:7], runs, col)


_LABEL_FREE_KINDS = ("event", "text")
"""Diag kinds whose last column is free text, not the phase."""


@dataclass
class _Diag:
    by_kind: dict[str, list[list[str]]]
    col: dict[str, int]
    phase_starts: dict[str, list[float]]  # each label's contiguous runs: name -> [first t_s]


def _read_diag(path: Path) -> _Diag:
    col, rows = _read_table(path, _DIAG_REQUIRED)
    by_kind: dict[str, list[list[str]]] = {}
    starts: dict[str, list[float]] = {}
    kind_col, phase_col, t_col = col["kind"], col["phase"], col["t_s"]
    previous = None
    for r in rows:
        kind = r[kind_col]
        by_kind.setdefault(kind, []).append(r)
        if kind in _LABEL_FREE_KINDS:
            continue
        name = r[phase_col]
        if name and name != previous:
            try:
                starts.setdefault(name, []).append(float(r[t_col]))
            except ValueError as exc:
                raise ValueError(f"{path}: non-numeric t_s {r[t_col]!r}") from exc
        previous = name
    for kind in ("att", "pos_sp"):
        if kind not in by_kind:
            raise ValueError(f"{path}: no '{kind}' rows")
    return _Diag(by_kind, col, starts)


def _diag_series(path: Path, rows: list[list[str]], col: dict[str, int], what: str) -> np.ndarray:
    """(n, 7): t_s, c1..c6 of diag rows."""
    cols = [col[c] for c in ("t_s", "c1", "c2", "c3", "c4", "c5", "c6")]
    return _floats(path, rows, cols, f"diag {what}")


_DIAG_START_TOLERANCE_S = 0.5
"""A diag row only moves a phase start earlier if it is this close to the main file's."""


def _phase_starts(main: _Main, diag_starts: dict[str, list[float]]) -> list[float]:
    """Start of each main-file run of a phase label: the earlier of its first row and the
    first row of the same (k-th) run of that label in the diag (the recorder labels every row
    it receives after switching; within 0.03 s of each other in these files)."""
    seen: dict[str, int] = {}
    out = []
    for name, t, _ in main.runs:
        k = seen.get(name, 0)
        seen[name] = k + 1
        diag = diag_starts.get(name, [])
        if k < len(diag) and abs(diag[k] - t) < _DIAG_START_TOLERANCE_S:
            t = min(t, diag[k])
        out.append(t)
    return out


def project_to_local_ned(
    lat_deg: np.ndarray, lon_deg: np.ndarray, alt_m: np.ndarray, origin_lla
) -> np.ndarray:
    """(n, 3) local NED of lat/lon/alt around ``origin_lla``: PX4's azimuthal equidistant
    projection (map_projection_project, radius 6371 km); down = origin alt - alt."""
    lat0, lon0, alt0 = (math.radians(origin_lla[0]), math.radians(origin_lla[1]), origin_lla[2])
    lat = np.radians(np.asarray(lat_deg, dtype=float))
    dlon = np.radians(np.asarray(lon_deg, dtype=float)) - lon0
    sin_lat, cos_lat, cos_dlon = np.sin(lat), np.cos(lat), np.cos(dlon)
    arg = np.clip(math.sin(lat0) * sin_lat + math.cos(lat0) * cos_lat * cos_dlon, -1.0, 1.0)
    c = np.arccos(arg)
    safe = np.abs(c) > 1e-12
    k = np.where(safe, c / np.where(safe, np.sin(c), 1.0), 1.0)
    north = k * (math.cos(lat0) * sin_lat - math.sin(lat0) * cos_lat * cos_dlon) * EARTH_RADIUS_M
    east = k * cos_lat * np.sin(dlon) * EARTH_RADIUS_M
    down = alt0 - np.asarray(alt_m, dtype=float)
    return np.stack([north, east, down], axis=1)


def _interp_rows(t_new: np.ndarray, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t_new, t, values[:, j]) for j in range(values.shape[1])], axis=1)


def _course_unit(velocity_ned: np.ndarray) -> tuple[np.ndarray, str]:
    """Unit vector and compass label of a step's velocity setpoint."""
    vn, ve, vd = (float(v) for v in velocity_ned)
    if abs(vn) < 1e-9 and abs(ve) < 1e-9:
        if abs(vd) < 1e-9:
            raise ValueError("a step with a zero velocity setpoint has no direction")
        return np.array([0.0, 0.0, math.copysign(1.0, vd)]), "down" if vd > 0 else "up"
    psi = math.atan2(ve, vn)
    label = {0: "n", 45: "ne", 90: "e", 180: "s", -180: "s", -90: "w"}.get(
        round(math.degrees(psi)), f"{math.degrees(psi):.0f}deg"
    )
    return np.array([math.cos(psi), math.sin(psi), 0.0]), label


def _nan3() -> np.ndarray:
    return np.full(3, np.nan)


def _velocity_command(velocity_ned: np.ndarray, accff_gain_per_s: float) -> PhaseCommand:
    if accff_gain_per_s:
        return PhaseCommand(
            "velocity_accff",
            velocity_ned,
            _nan3(),
            accff_gain_per_s * velocity_ned,
            MASK_VELOCITY_ACCFF,
        )
    return PhaseCommand("velocity", velocity_ned, _nan3(), _nan3(), MASK_VELOCITY)


def _pos_sp_arrays(path: Path, by_kind, col) -> tuple[np.ndarray, ...]:
    """PX4's POSITION_TARGET_LOCAL_NED: t, velocity sp, acceleration sp, position sp (NaN where
    no ``pos_sp_xyz`` row shares the ``pos_sp`` row's time)."""
    ps = _diag_series(path, by_kind["pos_sp"], col, "pos_sp")
    pos = np.full((len(ps), 3), np.nan)
    if "pos_sp_xyz" in by_kind:
        xyz = _diag_series(path, by_kind["pos_sp_xyz"], col, "pos_sp_xyz")
        index = {t: i for i, t in enumerate(xyz[:, 0])}
        for i, t in enumerate(ps[:, 0]):
            j = index.get(t)
            if j is not None:
                pos[i] = xyz[j, 1:4]
    return ps[:, 0], ps[:, 1:4], ps[:, 4:7], pos


def _att_arrays(path: Path, by_kind, col) -> tuple[np.ndarray, np.ndarray]:
    att = _diag_series(path, by_kind["att"], col, "att")
    return att[:, 0], att[:, 1:4]


def _phase_ends(starts: list[float], last_t: float) -> list[float]:
    return starts[1:] + [last_t]


def _infer_accff(csv_path: Path) -> float:
    return 1.0 if "accff" in csv_path.name else 0.0


def _setpoint(path: Path, main: _Main, row: list[str], names: tuple[str, ...], phase: str):
    try:
        return np.array([float(row[main.col[c]]) for c in names])
    except ValueError as exc:
        raise ValueError(f"{path}: phase {phase!r}: non-numeric setpoint ({exc})") from exc


def flight_from_series(
    name: str,
    phases,
    truth: tuple[np.ndarray, np.ndarray, np.ndarray],
    est: tuple[np.ndarray, np.ndarray, np.ndarray],
    *,
    att: tuple[np.ndarray, np.ndarray] | None = None,
    pos_sp: tuple[np.ndarray, ...] | None = None,
    origin_lla: np.ndarray | None = None,
    truth_offset_ned: np.ndarray | None = None,
) -> Flight:
    """A :class:`Flight` from time series, e.g. a shim replay of a recording's phases.

    ``truth`` and ``est``: (t_s (n,), pos_ned (n, 3), vel_ned (n, 3)); ``att``: (t_s, euler_rad
    (n, 3)), default zero attitude at the estimate's times; ``pos_sp``: (t_s, vel_sp_ned,
    acc_sp_ned[, pos_sp_pos_ned]), default none (no rows).
    """
    est_t = np.asarray(est[0], dtype=float)
    if att is None:
        att = (est_t, np.zeros((est_t.size, 3)))
    if pos_sp is None:
        pos_sp = (np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))
    ps_t = np.asarray(pos_sp[0], dtype=float)
    ps_pos = pos_sp[3] if len(pos_sp) > 3 else np.full((ps_t.size, 3), np.nan)
    return Flight(
        name=name,
        truth_t_s=np.asarray(truth[0], dtype=float),
        truth_pos_ned=np.asarray(truth[1], dtype=float),
        truth_vel_ned=np.asarray(truth[2], dtype=float),
        est_t_s=est_t,
        est_pos_ned=np.asarray(est[1], dtype=float),
        est_vel_ned=np.asarray(est[2], dtype=float),
        att_t_s=np.asarray(att[0], dtype=float),
        att_euler_rad=np.asarray(att[1], dtype=float),
        pos_sp_t_s=ps_t,
        vel_sp_ned=np.asarray(pos_sp[1], dtype=float),
        acc_sp_ned=np.asarray(pos_sp[2], dtype=float),
        pos_sp_pos_ned=np.asarray(ps_pos, dtype=float),
        phases=tuple(phases),
        origin_lla=_nan3() if origin_lla is None else np.asarray(origin_lla, dtype=float),
        truth_offset_ned=np.zeros(3) if truth_offset_ned is None else truth_offset_ned,
    )


def _flight(name, main: _Main, truth_pos, diag_path, diag: _Diag, phases, origin, offset):
    return flight_from_series(
        name,
        phases,
        (main.truth_t, truth_pos, main.truth_vel),
        (main.est_t, main.est_pos, main.est_vel),
        att=_att_arrays(diag_path, diag.by_kind, diag.col),
        pos_sp=_pos_sp_arrays(diag_path, diag.by_kind, diag.col),
        origin_lla=origin,
        truth_offset_ned=offset,
    )


def _recording_name(path: Path) -> str:
    return path.name.split(".csv")[0]


def load_velocity_recording(
    csv_path: str | Path, diag_path: str | Path, *, accff_gain_per_s: float | None = None
) -> Flight:
    """A v2 velocity recording (``px4_sih_v1.16_velocity[_accff]_v2.csv`` + ``.diag.csv``).

    Phases ``settle`` (zero velocity), ``step_AXIS_S`` and ``brake_AXIS_S`` (AXIS = x (north or
    south), y (east or west), up, down; S = speed). Every phase commands a velocity (a brake:
    zero). ``accff_gain_per_s`` is the acceleration feed-forward the recorder sent as a
    multiple of the velocity setpoint (README: 1.0 s^-1 in the accff recording, none in the
    other); None infers it from the file name ('accff'). The file has no EKF origin, so the
    truth is put into the estimate's frame by a fitted constant offset (see :class:`Flight`).
    """
    csv_path, diag_path = Path(csv_path), Path(diag_path)
    gain = _infer_accff(csv_path) if accff_gain_per_s is None else float(accff_gain_per_s)
    main = _read_main(csv_path)
    diag = _read_diag(diag_path)
    starts = _phase_starts(main, diag.phase_starts)
    ends = _phase_ends(starts, max(main.truth_t[-1], main.est_t[-1]))
    sp_cols = ("sp_vn", "sp_ve", "sp_vd")
    phases: list[Phase] = []
    last_step: dict[str, np.ndarray] = {}
    for (name, _, row), start, end in zip(main.runs, starts, ends, strict=True):
        vel = _setpoint(csv_path, main, row, sp_cols, name)
        if not np.all(np.isfinite(vel)):
            raise ValueError(f"{csv_path}: phase {name!r} has no velocity setpoint")
        command = _velocity_command(vel, gain)
        m = _VELOCITY_PHASE_RE.match(name)
        if m is None:
            kind = "settle" if name.startswith("settle") else "other"
            phases.append(Phase(name, start, end, kind, command, switch_est_pos_ned=_nan3()))
            continue
        kind, key = m.group(1), f"{m.group(2)}_{m.group(3)}"
        if kind == "step":
            last_step[key] = vel
        elif key not in last_step:
            raise ValueError(f"{csv_path}: brake {name!r} comes before any step_{key}")
        unit, label = _course_unit(last_step[key])
        phases.append(
            Phase(name, start, end, kind, command, float(m.group(3)), label, unit, None, _nan3())
        )
    truth_local = project_to_local_ned(
        main.truth_abc[:, 0], main.truth_abc[:, 1], main.truth_abc[:, 2], main.truth_abc[0]
    )
    offset = np.mean(main.est_pos - _interp_rows(main.est_t, main.truth_t, truth_local), axis=0)
    return _flight(
        _recording_name(csv_path),
        main,
        truth_local + offset,
        diag_path,
        diag,
        phases,
        _nan3(),
        offset,
    )


def load_position_brake_recording(csv_gz_path: str | Path, diag_gz_path: str | Path) -> Flight:
    """A position_brake run (``px4_sih_v1.16_position_brake[_repN].csv.gz`` + ``.diag.csv.gz``).

    Phases ``settle_V_dir_S`` (position setpoint), ``step_V_dir_S`` (velocity setpoint) and
    ``brake_V_dir_S``: V = a or b (position setpoint; the point sent is the phase's sp_n/e/d,
    = the diag ``hold`` row), c (PX4 Hold; PX4's hold point from the ``tgt`` rows), d (zero
    velocity); dir = n, e, ne; S = 1, 3, 5 m/s. A brake starts at its diag ``switch`` row. The
    truth is projected around the run's EKF origin (diag ``origin`` row).
    """
    csv_path, diag_path = Path(csv_gz_path), Path(diag_gz_path)
    main = _read_main(csv_path, _POSITION_SP_COLUMNS)
    diag = _read_diag(diag_path)
    by_kind, dcol = diag.by_kind, diag.col
    if "origin" not in by_kind:
        raise ValueError(f"{diag_path}: no 'origin' row (the EKF origin is needed for the truth)")
    origin = _diag_series(diag_path, by_kind["origin"][:1], dcol, "origin")[0, 1:4]
    switch: dict[str, tuple[float, np.ndarray]] = {}
    rows = by_kind.get("switch", [])
    for r, values in zip(rows, _diag_series(diag_path, rows, dcol, "switch"), strict=True):
        switch[r[dcol["phase"]]] = (float(values[0]), values[1:4])
    hold_point: dict[str, np.ndarray] = {}
    rows = by_kind.get("tgt", [])
    for r, values in zip(rows, _diag_series(diag_path, rows, dcol, "tgt"), strict=True):
        hold_point.setdefault(r[dcol["phase"]], values[1:4])
    starts = _phase_starts(main, diag.phase_starts)
    starts = [
        min(s, switch[n][0]) if n in switch else s
        for (n, _, _), s in zip(main.runs, starts, strict=True)
    ]
    ends = _phase_ends(starts, max(main.truth_t[-1], main.est_t[-1]))
    phases: list[Phase] = []
    for (name, _, row), start, end in zip(main.runs, starts, ends, strict=True):
        vel = _setpoint(csv_path, main, row, ("sp_vn", "sp_ve", "sp_vd"), name)
        pos = _setpoint(csv_path, main, row, _POSITION_SP_COLUMNS, name)
        m = _PHASE_RE.match(name)
        if np.all(np.isfinite(vel)):
            command = _velocity_command(vel, 0.0)
        elif np.all(np.isfinite(pos)):
            command = PhaseCommand("position", _nan3(), pos, _nan3(), MASK_POSITION)
        elif m is not None and m.group(1) == "brake" and m.group(2) == "c":
            command = PhaseCommand("hold", _nan3(), hold_point.get(name, _nan3()), _nan3(), None)
        else:
            raise ValueError(f"{csv_path}: phase {name!r} has neither a velocity nor a position")
        if m is None:
            phases.append(Phase(name, start, end, "other", command, switch_est_pos_ned=_nan3()))
            continue
        kind, variant, direction, speed = m.group(1), m.group(2), m.group(3), float(m.group(4))
        if kind == "brake" and name not in switch:
            raise ValueError(f"{diag_path}: brake {name!r} has no 'switch' row")
        psi = math.radians(_DIRECTION_COURSE_DEG[direction])
        unit = np.array([math.cos(psi), math.sin(psi), 0.0])
        at_switch = switch[name][1] if kind == "brake" else _nan3()
        phases.append(
            Phase(name, start, end, kind, command, speed, direction, unit, variant, at_switch)
        )
    truth = project_to_local_ned(
        main.truth_abc[:, 0], main.truth_abc[:, 1], main.truth_abc[:, 2], origin
    )
    return _flight(
        _recording_name(csv_path),
        main,
        truth,
        diag_path,
        diag,
        phases,
        origin,
        np.zeros(3),
    )


# --------------------------------------------------------------------------------------------
# Metrics


def _check_source(source: str) -> None:
    if source not in ("truth", "est"):
        raise ValueError(f"source must be 'truth' or 'est', got {source!r}")


def _along(vel_ned: np.ndarray, unit: np.ndarray) -> np.ndarray:
    return vel_ned @ unit


def _first_crossing_s(t: np.ndarray, u: np.ndarray, level: float, t0: float) -> float | None:
    """Time after t0 at which u first reaches level (linear interpolation between the samples
    either side; the first sample at or after t0 if it already has)."""
    idx = np.flatnonzero(t >= t0)
    if idx.size == 0:
        return None
    hits = np.flatnonzero(u[idx] >= level)
    if hits.size == 0:
        return None
    k = idx[hits[0]]
    if k == 0 or k == idx[0]:
        return float(t[k] - t0)
    t_a, t_b, u_a, u_b = t[k - 1], t[k], u[k - 1], u[k]
    frac = (level - u_a) / (u_b - u_a) if u_b != u_a else 1.0
    return float(max(t_a + frac * (t_b - t_a), t0) - t0)


@dataclass(frozen=True)
class RiseTime:
    """63 % rise time of one velocity step (None: not reached within the phase)."""

    phase: str
    speed_mps: float
    direction: str
    t63_s: float | None


def step_rise_times(
    flight: Flight,
    source: str,
    *,
    fraction: float = RISE_FRACTION,
    relative_to_start: bool = True,
) -> list[RiseTime]:
    """The rise time of every velocity step (horizontal and vertical) of ``flight``.

    Definition: u(t) = velocity . direction_ned of the step; t0 = the phase start; u0 = u(t0)
    (linear interpolation); the rise time is the first time after t0 at which
    u >= u0 + fraction (V - u0), V = the step speed, the crossing interpolated linearly between
    the two samples either side, searched up to the phase end (None if not reached).
    ``relative_to_start=False`` measures to fraction x V instead (u0 = 0): that is how the
    README's rise times were measured (its 2.8 s outlier; see ``RISE_TIME_OUTLIER_REASON``).
    """
    _check_source(source)
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must be in (0, 1), got {fraction!r}")
    t, _, vel = flight.series(source)
    out = []
    for ph in flight.phases:
        if ph.kind != "step" or ph.command.kind not in ("velocity", "velocity_accff"):
            continue
        u = _along(vel, ph.direction_ned)
        speed = float(ph.command.velocity_ned @ ph.direction_ned)
        u0 = float(np.interp(ph.start_s, t, u)) if relative_to_start else 0.0
        in_phase = t <= ph.end_s
        t63 = _first_crossing_s(t[in_phase], u[in_phase], u0 + fraction * (speed - u0), ph.start_s)
        out.append(RiseTime(ph.name, ph.speed_mps, ph.direction, t63))
    return out


def _lsq_slopes(t: np.ndarray, u: np.ndarray, centres: np.ndarray, half_s: float) -> np.ndarray:
    """Least-squares slope of u(t) over the samples with |t - c| <= half_s, for each centre c
    (NaN where fewer than 2 distinct times); t must be sorted and span a few seconds only."""
    origin = t[0] if t.size else 0.0
    tt = t - origin
    c_t = np.concatenate([[0.0], np.cumsum(tt)])
    c_u = np.concatenate([[0.0], np.cumsum(u)])
    c_tt = np.concatenate([[0.0], np.cumsum(tt * tt)])
    c_tu = np.concatenate([[0.0], np.cumsum(tt * u)])
    lo = np.searchsorted(t, centres - half_s - 1e-9, side="left")
    hi = np.searchsorted(t, centres + half_s + 1e-9, side="right")
    n = (hi - lo).astype(float)
    s_t, s_u = c_t[hi] - c_t[lo], c_u[hi] - c_u[lo]
    s_tt, s_tu = c_tt[hi] - c_tt[lo], c_tu[hi] - c_tu[lo]
    den = n * s_tt - s_t * s_t
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = (n * s_tu - s_t * s_u) / den
    return np.where((n >= 2) & (den > 1e-12), slope, np.nan)


@dataclass(frozen=True)
class _Stop:
    v0_mps: float
    t_fwd_s: float | None
    t_zero_s: float | None
    t_stop_s: float | None
    d_stop_m: float | None
    excursion_m: float
    peak_decel_mps2: float
    min_speed_along_mps: float


def _stop_metrics(t, pos, vel, unit, t0: float, window_s: float) -> _Stop:
    """The stop quantities shared by the velocity brakes and the position brakes."""
    u = _along(vel, unit)
    p0 = _interp_rows(np.array([t0]), t, pos)[0]
    w = (t > t0) & (t <= t0 + window_s)
    tw, uw = t[w], u[w]
    disp = (pos[w] - p0) @ unit
    horizontal = np.hypot(vel[w, 0], vel[w, 1])

    def first(mask: np.ndarray) -> float | None:
        k = np.flatnonzero(mask)
        return float(tw[k[0]] - t0) if k.size else None

    stop = np.flatnonzero(horizontal < MOVING_THRESHOLD_MPS)
    d_stop = float(np.linalg.norm((pos[w][stop[0]] - p0)[:2])) if stop.size else None
    # The slopes from running sums of a local slice (times near 0: no cancellation).
    near = (t >= t0 - 2.0 * PEAK_DECEL_HALF_WINDOW_S) & (t <= t0 + window_s + 1.0)
    centres = t[(t >= t0) & (t <= t0 + window_s)]
    slopes = _lsq_slopes(t[near], u[near], centres, PEAK_DECEL_HALF_WINDOW_S)
    return _Stop(
        v0_mps=float(np.interp(t0, t, u)),
        t_fwd_s=first(uw < MOVING_THRESHOLD_MPS),
        t_zero_s=first(uw <= 0.0),
        t_stop_s=first(horizontal < MOVING_THRESHOLD_MPS),
        d_stop_m=d_stop,
        excursion_m=float(max(disp.max(initial=0.0), 0.0)),
        peak_decel_mps2=float(np.nanmax(-slopes)) if np.any(np.isfinite(slopes)) else math.nan,
        min_speed_along_mps=float(uw.min()) if uw.size else math.nan,
    )


@dataclass(frozen=True)
class BrakeMetrics:
    """One velocity brake (zero velocity setpoint after a step), over the 5 s after it starts.

    Every figure is along the step's unit vector (``direction_ned``), t0 = the brake's start:

    - ``v0_mps``: u(t0); ``distance_5s_m``: (p(t0 + 5) - p(t0)) . unit (the source's own
      position; for ``est`` the estimate's position, which is not the integral of its velocity);
      ``path_5s_m``: integral of the horizontal speed over [t0, t0 + 5] (includes sideways
      drift); ``speed_along_5s_mps``: u(t0 + 5); ``speed_horizontal_5s_mps``: |v_h(t0 + 5)|
      (values at t0 + 5 interpolated linearly).
    - ``acc_sp_along_mps2``: PX4's acceleration setpoint (POSITION_TARGET_LOCAL_NED, the velocity
      PID's output) . unit at 0, 0.5, ..., 5 s: the first pos_sp row at or after each time.
      Positive = pushing along the pre-brake motion. It is P (v_sp - v_est) + I - D dv/dt: at
      the brake start it is strongly negative (the P term on ~4 m/s), later it is mostly the
      integral term.
    - ``integral_along_mps2``: the same rows with the P term removed,
      (a_sp - K_P (v_sp - v_est)) . unit, K_P = (MPC_XY_VEL_P_ACC, MPC_XY_VEL_P_ACC,
      MPC_Z_VEL_P_ACC), v_sp the row's own velocity setpoint and v_est the estimate interpolated
      to the row's time: PX4's velocity integral (plus -D dv/dt, which is ~0 at t0 and at 5 s
      but up to ~1 m/s^2 during the first second's deceleration). Independent of which
      setpoint the row still carried at t0 (the integral is continuous).
    - ``t_fwd_s``: first sample time after t0 with u < 0.1 m/s (None: not within 5 s);
      ``t_zero_s``: first with u <= 0; ``excursion_m``: max(0, max (p - p(t0)) . unit);
      ``peak_decel_mps2`` and ``min_speed_along_mps`` (negative: it came back) as in
      :func:`position_brake_metrics`.
    """

    phase: str
    speed_mps: float
    direction: str
    v0_mps: float
    distance_5s_m: float
    path_5s_m: float
    speed_along_5s_mps: float
    speed_horizontal_5s_mps: float
    acc_sp_along_mps2: tuple[float, ...]
    integral_along_mps2: tuple[float, ...]
    t_fwd_s: float | None
    t_zero_s: float | None
    excursion_m: float
    peak_decel_mps2: float
    min_speed_along_mps: float


def _acc_sp_samples(flight: Flight, unit: np.ndarray, t0: float) -> tuple[tuple, tuple]:
    ps_t = flight.pos_sp_t_s
    gains = np.array([MPC_XY_VEL_P_ACC, MPC_XY_VEL_P_ACC, MPC_Z_VEL_P_ACC])
    acc, integral = [], []
    for dt in ACC_SP_SAMPLE_TIMES_S:
        j = int(np.searchsorted(ps_t, t0 + dt, side="left"))
        if j >= ps_t.size:
            acc.append(math.nan)
            integral.append(math.nan)
            continue
        v_est = _interp_rows(ps_t[j : j + 1], flight.est_t_s, flight.est_vel_ned)[0]
        a_sp, v_sp = flight.acc_sp_ned[j], flight.vel_sp_ned[j]
        acc.append(float(a_sp @ unit))
        integral.append(float((a_sp - gains * (v_sp - v_est)) @ unit))
    return tuple(acc), tuple(integral)


def brake_metrics(
    flight: Flight, source: str, *, window_s: float = BRAKE_WINDOW_S
) -> list[BrakeMetrics]:
    """:class:`BrakeMetrics` of every horizontal velocity brake of ``flight`` (the vertical
    brakes last 3 s, shorter than the 5 s window, and are left out; in a position_brake run
    these are the zero-velocity brakes, variant d)."""
    _check_source(source)
    t, pos, vel = flight.series(source)
    out = []
    for ph in flight.phases:
        if ph.kind != "brake" or ph.direction in ("up", "down"):
            continue
        if ph.command.kind not in ("velocity", "velocity_accff"):
            continue
        unit, t0, t5 = ph.direction_ned, ph.start_s, ph.start_s + window_s
        p0, p5 = _interp_rows(np.array([t0, t5]), t, pos)
        v5 = _interp_rows(np.array([t5]), t, vel)[0]
        inside = (t > t0) & (t < t5)
        tt = np.concatenate([[t0], t[inside], [t5]])
        vv = np.concatenate([_interp_rows(np.array([t0]), t, vel), vel[inside], [v5]])
        speed_h = np.hypot(vv[:, 0], vv[:, 1])
        path = float(np.sum(0.5 * (speed_h[1:] + speed_h[:-1]) * np.diff(tt)))
        stop = _stop_metrics(t, pos, vel, unit, t0, window_s)
        acc, integral = _acc_sp_samples(flight, unit, t0)
        out.append(
            BrakeMetrics(
                phase=ph.name,
                speed_mps=ph.speed_mps,
                direction=ph.direction,
                v0_mps=stop.v0_mps,
                distance_5s_m=float((p5 - p0) @ unit),
                path_5s_m=path,
                speed_along_5s_mps=float(v5 @ unit),
                speed_horizontal_5s_mps=float(math.hypot(v5[0], v5[1])),
                acc_sp_along_mps2=acc,
                integral_along_mps2=integral,
                t_fwd_s=stop.t_fwd_s,
                t_zero_s=stop.t_zero_s,
                excursion_m=stop.excursion_m,
                peak_decel_mps2=stop.peak_decel_mps2,
                min_speed_along_mps=stop.min_speed_along_mps,
            )
        )
    return out


@dataclass(frozen=True)
class PositionBrakeMetrics:
    """One brake of a position_brake run, over the 6 s after the switch (t0 = the switch).

    Along the step's unit vector (``direction_ned``); "samples" are the source's rows with
    t0 < t <= t0 + 6 s (the summary.txt column of each field in brackets):

    - ``v0_mps`` [v0]: u(t0), interpolated.
    - ``peak_decel_mps2`` [peak_dec]: max over the samples with t0 <= t <= t0 + 6 of -(least-
      squares slope of u over the samples within +-0.1 s of it) (a 0.2 s window).
    - ``t_stop_s`` [t_stop]: first sample time with horizontal speed < 0.1 m/s (None: never);
      ``d_stop_m`` [d_stop]: horizontal distance |p_h(t_stop) - p_h(t0)|.
    - ``t_fwd_s`` [t_fwd] "forward motion ends": first sample time with u < 0.1 m/s (None:
      never); ``t_zero_s``: first with u <= 0 (not in summary.txt).
    - ``excursion_m`` [excur]: max(0, max over samples of (p - p(t0)) . unit).
    - ``overshoot_m`` [over]: max over samples of (p - p(t0)) . unit + (p_est(t0) - hold) . unit:
      how far past the hold point (a, b: the point sent; c: PX4's hold point; d: None),
      the hold point placed relative to the source's own position at t0 as it was relative to
      the estimate (for ``est`` this is simply (p - hold) . unit; the truth is not in the frame
      the hold point was chosen in).
    - ``end_offset_m`` [end_off]: the same offset at t0 + 6 s (interpolated).
    - ``residual_speed_mps`` [resid]: mean horizontal speed of the samples 3-6 s after t0.
    - ``dalt_min_m``, ``dalt_max_m`` [dalt_min, dalt_max]: min and max over the samples of the
      altitude change -(p_d - p_d(t0)) (so a brake that only sank has dalt_max < 0).
    - ``hold_ahead_m``: (hold - the recorder's estimate at the switch) . unit (the summary's
      "PX4 Hold point distance ahead" (c) and "stop-there hold distance commanded" (b); None
      for d).
    """

    phase: str
    variant: str
    direction: str
    speed_mps: float
    v0_mps: float
    peak_decel_mps2: float
    t_stop_s: float | None
    d_stop_m: float | None
    t_fwd_s: float | None
    t_zero_s: float | None
    excursion_m: float
    overshoot_m: float | None
    end_offset_m: float | None
    residual_speed_mps: float
    dalt_min_m: float
    dalt_max_m: float
    hold_ahead_m: float | None


def position_brake_metrics(
    flight: Flight, source: str, *, window_s: float = POSITION_BRAKE_WINDOW_S
) -> list[PositionBrakeMetrics]:
    """:class:`PositionBrakeMetrics` of every brake of a position_brake ``flight``."""
    _check_source(source)
    t, pos, vel = flight.series(source)
    out = []
    for ph in flight.phases:
        if ph.kind != "brake" or ph.variant is None:
            continue
        unit, t0, t_end = ph.direction_ned, ph.start_s, ph.start_s + window_s
        stop = _stop_metrics(t, pos, vel, unit, t0, window_s)
        p0, p_end = _interp_rows(np.array([t0, t_end]), t, pos)
        w = (t > t0) & (t <= t_end)
        disp = (pos[w] - p0) @ unit
        hold = ph.command.position_ned if ph.command.kind in ("position", "hold") else _nan3()
        overshoot = end_offset = hold_ahead = None
        if np.all(np.isfinite(hold)):
            est_p0 = _interp_rows(np.array([t0]), flight.est_t_s, flight.est_pos_ned)[0]
            shift = float((est_p0 - hold) @ unit)
            overshoot = float(disp.max() + shift) if disp.size else None
            end_offset = float((p_end - p0) @ unit + shift)
            reference = ph.switch_est_pos_ned
            if reference is None or not np.all(np.isfinite(reference)):
                reference = est_p0
            hold_ahead = float((hold - reference) @ unit)
        late = (t >= t0 + RESIDUAL_WINDOW_S[0]) & (t <= t0 + RESIDUAL_WINDOW_S[1])
        resid = float(np.mean(np.hypot(vel[late, 0], vel[late, 1]))) if late.any() else math.nan
        dalt = -(pos[w, 2] - p0[2]) if w.any() else np.zeros(1)
        out.append(
            PositionBrakeMetrics(
                phase=ph.name,
                variant=ph.variant,
                direction=ph.direction,
                speed_mps=ph.speed_mps,
                v0_mps=stop.v0_mps,
                peak_decel_mps2=stop.peak_decel_mps2,
                t_stop_s=stop.t_stop_s,
                d_stop_m=stop.d_stop_m,
                t_fwd_s=stop.t_fwd_s,
                t_zero_s=stop.t_zero_s,
                excursion_m=stop.excursion_m,
                overshoot_m=overshoot,
                end_offset_m=end_offset,
                residual_speed_mps=resid,
                dalt_min_m=float(dalt.min()),
                dalt_max_m=float(dalt.max()),
                hold_ahead_m=hold_ahead,
            )
        )
    return out


# --------------------------------------------------------------------------------------------
# Estimator error


def correlation_time_s(
    t_s: np.ndarray, x: np.ndarray, *, dt_s: float | None = None
) -> float | None:
    """Correlation time of a (possibly irregularly sampled) series: the lag at which its
    autocorrelation first falls below 1/e.

    Estimator: x is interpolated linearly onto a uniform grid of step ``dt_s`` (default: the
    median sample interval) over [t_s[0], t_s[-1]], its mean removed; the autocorrelation is
    the biased estimate r(k) = sum_i x_i x_(i+k) / sum_i x_i^2 (computed by FFT); the result is
    the first lag with r < 1/e, interpolated linearly between the two lags either side
    (None if r never falls below 1/e). For a Gauss-Markov process exp(-|lag|/tau) this is tau.
    A record of length T biases it low by roughly tau/T relative (the mean is estimated from
    the record itself) and scatters it by ~+-sqrt(2 tau/T); with the recordings' 80-400 s
    and tau of 3-5 s expect +-15-30 %.
    """
    t_s = np.asarray(t_s, dtype=float)
    x = np.asarray(x, dtype=float)
    if t_s.ndim != 1 or t_s.shape != x.shape or t_s.size < 3:
        raise ValueError("t_s and x must be 1-D arrays of the same length >= 3")
    if not (np.all(np.isfinite(t_s)) and np.all(np.isfinite(x))):
        raise ValueError("t_s and x must be finite")
    if np.any(np.diff(t_s) < 0.0):
        raise ValueError("t_s must be non-decreasing")
    step = float(np.median(np.diff(t_s))) if dt_s is None else float(dt_s)
    if not step > 0.0:
        raise ValueError(f"the sample interval must be > 0, got {step!r}")
    grid = np.arange(t_s[0], t_s[-1], step)
    keep = np.concatenate([[True], np.diff(t_s) > 0.0])  # np.interp wants distinct times
    y = np.interp(grid, t_s[keep], x[keep])
    y = y - y.mean()
    energy = float(y @ y)
    if energy <= 0.0:
        return None
    spectrum = np.fft.rfft(y, 2 * y.size)
    r = np.fft.irfft(spectrum * np.conj(spectrum))[: y.size] / energy
    below = np.flatnonzero(r < 1.0 / math.e)
    if below.size == 0:
        return None
    k = int(below[0])
    frac = (r[k - 1] - 1.0 / math.e) / (r[k - 1] - r[k])
    return float((k - 1 + frac) * step)


@dataclass(frozen=True, eq=False)
class AxisErrorStats:
    """Per-axis statistics of an error series (3 axes): rms about zero, mean, rms about the
    mean (``std``), correlation time (s; NaN if the autocorrelation never falls below 1/e)."""

    rms: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    tau_s: np.ndarray


@dataclass(frozen=True, eq=False)
class EstimatorErrorStats:
    """Estimate - truth over a flight: ``velocity_body`` (m/s; x forward, y right, z down, by
    PX4's yaw) and ``position_ned`` (m); ``t_start_s``/``t_end_s`` the span used, ``n`` the
    number of estimate samples."""

    velocity_body: AxisErrorStats
    position_ned: AxisErrorStats
    t_start_s: float
    t_end_s: float
    n: int


def _axis_stats(t: np.ndarray, err: np.ndarray) -> AxisErrorStats:
    mean = err.mean(axis=0)
    taus = []
    for j in range(3):
        tau = correlation_time_s(t, err[:, j])
        taus.append(math.nan if tau is None else tau)
    return AxisErrorStats(
        rms=np.sqrt(np.mean(err * err, axis=0)),
        mean=mean,
        std=err.std(axis=0),
        tau_s=np.array(taus),
    )


def estimator_errors_ned(flight: Flight) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_s, velocity error NED (n, 3), position error NED (n, 3)) at the estimate's samples
    within the flight's phases: estimate - truth, the truth interpolated linearly to the
    estimate's times."""
    t0, t1 = flight.phases[0].start_s, flight.phases[-1].end_s
    sel = (flight.est_t_s >= max(t0, flight.truth_t_s[0])) & (
        flight.est_t_s <= min(t1, flight.truth_t_s[-1])
    )
    t = flight.est_t_s[sel]
    dv = flight.est_vel_ned[sel] - _interp_rows(t, flight.truth_t_s, flight.truth_vel_ned)
    dp = flight.est_pos_ned[sel] - _interp_rows(t, flight.truth_t_s, flight.truth_pos_ned)
    return t, dv, dp


def estimator_errors(flight: Flight) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_s, velocity error body (n, 3), position error NED (n, 3)): :func:`estimator_errors_ned`
    with the velocity error rotated into the body axes by PX4's yaw (att rows, unwrapped and
    interpolated): x = cos(yaw) e_n + sin(yaw) e_e, y = -sin(yaw) e_n + cos(yaw) e_e, z = e_d."""
    t, dv, dp = estimator_errors_ned(flight)
    yaw = np.interp(t, flight.att_t_s, np.unwrap(flight.att_euler_rad[:, 2]))
    c, s = np.cos(yaw), np.sin(yaw)
    dv_body = np.stack([c * dv[:, 0] + s * dv[:, 1], -s * dv[:, 0] + c * dv[:, 1], dv[:, 2]], 1)
    return t, dv_body, dp


def estimator_error_stats(flight: Flight) -> EstimatorErrorStats:
    """Statistics of :func:`estimator_errors` over the whole phased part of the flight.

    The whole flight is used, transients included: they do not dominate (in the v2 velocity
    recording the body-axis velocity rms is 0.134/0.375/0.158 m/s over all of it and
    0.131/0.357/0.150 m/s without the first 2 s of every phase), and only the whole record is
    long compared with a 3-5 s correlation time (pieces of 3-6 s bias it to ~1.5-2 s). For the
    v2 files the truth was aligned by a fitted constant offset, so the position error's mean is
    zero by construction there.
    """
    t, dv_body, dp = estimator_errors(flight)
    if t.size < 3:
        raise ValueError(f"{flight.name}: fewer than 3 estimate samples overlap the truth")
    return EstimatorErrorStats(
        velocity_body=_axis_stats(t, dv_body),
        position_ned=_axis_stats(t, dp),
        t_start_s=float(t[0]),
        t_end_s=float(t[-1]),
        n=int(t.size),
    )


# --------------------------------------------------------------------------------------------
# Estimator error distributions (the safety filter's estimator tube)

ERROR_GRID_DT_S = 0.02
"""Error series are resampled (linear interpolation) onto a uniform grid of this step before
their distributions are taken, so every second of every series weighs the same whatever its
sample rate (~30 Hz in the velocity recordings, ~48 Hz in position_brake)."""
ERROR_WINDOWS_S = (0.1, 0.2, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
"""Windows tau of the position-error increments and the velocity-error integrals."""
ERROR_QUANTILES = (50.0, 99.0, 99.9, 100.0)
"""The percentiles tabulated: p50, p99, p99.9 and the maximum ..."""
ERROR_QUANTILE_NAMES = ("p50", "p99", "p99.9", "max")
"""... and their names in JSON."""


@dataclass(frozen=True)
class ErrorQuantiles:
    """ERROR_QUANTILES (p50, p99, p99.9, max) of a horizontal magnitude hypot(n, e) and a
    vertical one |d|, in m or m/s."""

    horizontal: tuple[float, ...]
    vertical: tuple[float, ...]


@dataclass(frozen=True, eq=False)
class ErrorDistribution:
    """Distributions of estimate - truth over one or more error series (see
    :func:`error_distribution`): ``position`` |b_p|; ``velocity`` |b_v|;
    ``position_increments[tau]`` |b_p(t + tau) - b_p(t)|; ``velocity_integrals[tau]``
    |integral of b_v from t to t + tau| (the drift of a vehicle that regulates its estimated
    velocity). ``seconds`` is the total length of the series, ``series`` their number."""

    seconds: float
    series: int
    position: ErrorQuantiles
    velocity: ErrorQuantiles
    position_increments: dict[float, ErrorQuantiles]
    velocity_integrals: dict[float, ErrorQuantiles]

    def as_dict(self) -> dict:
        """JSON-ready: quantile names -> values, windows as strings ("0.5")."""

        def q(eq: ErrorQuantiles) -> dict:
            return {
                "horizontal": dict(zip(ERROR_QUANTILE_NAMES, eq.horizontal, strict=True)),
                "vertical": dict(zip(ERROR_QUANTILE_NAMES, eq.vertical, strict=True)),
            }

        return {
            "seconds": self.seconds,
            "series": self.series,
            "position": q(self.position),
            "velocity": q(self.velocity),
            "position_increments": {f"{k:g}": q(v) for k, v in self.position_increments.items()},
            "velocity_integrals": {f"{k:g}": q(v) for k, v in self.velocity_integrals.items()},
        }


def _magnitude_quantiles(chunks: list[np.ndarray]) -> ErrorQuantiles:
    x = np.concatenate(chunks) if chunks else np.zeros((0, 3))
    if x.shape[0] == 0:
        nan = (math.nan,) * len(ERROR_QUANTILES)
        return ErrorQuantiles(nan, nan)
    h = np.percentile(np.hypot(x[:, 0], x[:, 1]), ERROR_QUANTILES)
    v = np.percentile(np.abs(x[:, 2]), ERROR_QUANTILES)
    return ErrorQuantiles(tuple(float(a) for a in h), tuple(float(a) for a in v))


def error_distribution(
    series, *, windows_s=ERROR_WINDOWS_S, dt_s: float = ERROR_GRID_DT_S
) -> ErrorDistribution:
    """The distributions of :class:`ErrorDistribution` over ``series``, an iterable of
    ``(t_s (n,), velocity error NED (n, 3), position error NED (n, 3))`` as
    :func:`estimator_errors_ned` returns them (estimate - truth).

    Definition: each series is resampled linearly onto t_0 + k dt_s (k = 0, 1, ... up to its
    last sample); the integral of b_v is the trapezoidal one on that grid; an increment or
    integral over tau (rounded to a whole number of steps) pairs grid points k and
    k + tau / dt_s of the same series only. The quantiles (ERROR_QUANTILES, numpy's linear
    interpolation) are over the pooled grid points of all series. The samples are strongly
    correlated (3-15 s), so a p99.9 over ~1400 s rests on a few hundred independent windows
    and is little below the maximum.
    """
    windows = tuple(float(w) for w in windows_s)
    steps = [max(1, int(round(w / dt_s))) for w in windows]
    pos, vel = [], []
    inc: list[list[np.ndarray]] = [[] for _ in windows]
    integ: list[list[np.ndarray]] = [[] for _ in windows]
    seconds = 0.0
    count = 0
    for t, dv, dp in series:
        t = np.asarray(t, dtype=float)
        if t.size < 2 or not t[-1] > t[0]:
            continue
        grid = t[0] + dt_s * np.arange(int(math.floor((t[-1] - t[0]) / dt_s)) + 1)
        keep = np.concatenate([[True], np.diff(t) > 0.0])  # np.interp wants distinct times
        p = _interp_rows(grid, t[keep], np.asarray(dp, dtype=float)[keep])
        v = _interp_rows(grid, t[keep], np.asarray(dv, dtype=float)[keep])
        cum = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * dt_s * (v[1:] + v[:-1]), 0)])
        pos.append(p)
        vel.append(v)
        for j, k in enumerate(steps):
            if k < grid.size:
                inc[j].append(p[k:] - p[:-k])
                integ[j].append(cum[k:] - cum[:-k])
        seconds += float(grid[-1] - grid[0])
        count += 1
    return ErrorDistribution(
        seconds=seconds,
        series=count,
        position=_magnitude_quantiles(pos),
        velocity=_magnitude_quantiles(vel),
        position_increments={w: _magnitude_quantiles(c) for w, c in zip(windows, inc, strict=True)},
        velocity_integrals={
            w: _magnitude_quantiles(c) for w, c in zip(windows, integ, strict=True)
        },
    )


def recorded_error_distribution(flights, **kwargs) -> ErrorDistribution:
    """:func:`error_distribution` of estimate - truth (:func:`estimator_errors_ned`) over
    ``flights``. In the v2 velocity recordings the truth was aligned by a fitted constant
    offset (see :class:`Flight`), so their |b_p| is about its mean; the increments and the
    velocity figures do not depend on it."""
    return error_distribution([estimator_errors_ned(f) for f in flights], **kwargs)


SIH_LINEAR_DRAG_PER_S = 1.0
"""SIH's linear drag as an acceleration per m/s (SIH_KDV / mass: 1 N/(m/s) on its 1 kg
airframe): what the accff recording's feed-forward of 1.0 x the velocity cancels."""
GRAVITY_MPS2 = 9.80665
HOVER_MAX_SPEED_MPS = 0.3
"""Tilt error: only truth samples slower than this (the drag term, modelled, < 0.3 m/s^2) ..."""
HOVER_MAX_ACCELERATION_MPS2 = 0.3
"""... and accelerating less than this (so the streams' relative timing barely matters)."""
TILT_SLOPE_HALF_WINDOW_S = 0.1
"""The true acceleration: least-squares slope of the truth velocity over +-0.1 s."""
_SLOPE_CHUNK_S = 10.0


def hover_tilt_errors_deg(flight: Flight) -> np.ndarray:
    """The tilt error of PX4's attitude estimate (degrees) at the truth samples where the
    vehicle hovers: an indirect measure, since the recordings hold no true attitude.

    SIH's thrust acts along the body z axis and the only other forces are gravity and linear
    drag (no wind), so the true body z axis is z = -f / |f| with f = a - g + k v (a the true
    acceleration, :data:`TILT_SLOPE_HALF_WINDOW_S`; g = (0, 0, 9.80665) NED; k =
    :data:`SIH_LINEAR_DRAG_PER_S`). The error is the angle between that and PX4's estimated
    body z axis (the att rows' roll, pitch and yaw, interpolated to the truth times), over the
    samples with |v| < HOVER_MAX_SPEED_MPS and |a| < HOVER_MAX_ACCELERATION_MPS2 within the
    flight's phases. The yaw error cannot be seen this way.
    """
    t0, t1 = flight.phases[0].start_s, flight.phases[-1].end_s
    t, vel = flight.truth_t_s, flight.truth_vel_ned
    keep = np.concatenate([[True], np.diff(t) > 0.0])
    t, vel = t[keep], vel[keep]
    acc = np.full(vel.shape, np.nan)
    half = TILT_SLOPE_HALF_WINDOW_S
    for start in np.arange(t[0], t[-1] + _SLOPE_CHUNK_S, _SLOPE_CHUNK_S):
        inside = (t >= start) & (t < start + _SLOPE_CHUNK_S)
        if not np.any(inside):
            continue
        near = (t >= start - 2.0 * half) & (t < start + _SLOPE_CHUNK_S + 2.0 * half)
        for j in range(3):
            acc[inside, j] = _lsq_slopes(t[near], vel[near, j], t[inside], half)
    f = acc - np.array([0.0, 0.0, GRAVITY_MPS2]) + SIH_LINEAR_DRAG_PER_S * vel
    z_true = -f / np.linalg.norm(f, axis=1)[:, None]
    roll, pitch, yaw = (
        np.interp(t, flight.att_t_s, np.unwrap(flight.att_euler_rad[:, k])) for k in range(3)
    )
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    z_est = np.stack([cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr], axis=1)
    cos_angle = np.clip(np.einsum("ij,ij->i", z_true, z_est), -1.0, 1.0)
    with np.errstate(invalid="ignore"):
        hover = (
            (t >= t0)
            & (t <= t1)
            & (np.linalg.norm(vel, axis=1) < HOVER_MAX_SPEED_MPS)
            & (np.linalg.norm(acc, axis=1) < HOVER_MAX_ACCELERATION_MPS2)
        )
    return np.degrees(np.arccos(cos_angle[hover]))


# --------------------------------------------------------------------------------------------
# position_brake summary.txt: its ranges, and the same ranges from the metrics

SUMMARY_COLUMNS = {
    "v0": "v0_mps",
    "peak_dec": "peak_decel_mps2",
    "t_stop": "t_stop_s",
    "d_stop": "d_stop_m",
    "t_fwd": "t_fwd_s",
    "excur": "excursion_m",
    "over": "overshoot_m",
    "end_off": "end_offset_m",
    "resid": "residual_speed_mps",
    "dalt_min": "dalt_min_m",
    "dalt_max": "dalt_max_m",
}
"""summary.txt column -> :class:`PositionBrakeMetrics` field."""


@dataclass(frozen=True)
class MetricRange:
    """Range of one metric over n cases; ``never`` of them had no value (None); lo/hi are None
    when all of them had none."""

    lo: float | None
    hi: float | None
    never: int
    n: int


_SUMMARY_ROW_RE = re.compile(r"^([abcd]) .*?\s(\d+)\s+(\d+) (.*)$")
_SUMMARY_CELL_RE = re.compile(r"^(-?\d+(?:\.\d+)?)\.\.(-?\d+(?:\.\d+)?)(?: \((\d+)x never\))?$")


def read_position_brake_summary(
    path: str | Path,
) -> dict[tuple[str, str, int], dict[str, MetricRange]]:
    """The ranges of ``px4_sih_v1.16_position_brake.summary.txt``:
    (source, variant, speed) -> {column: MetricRange} for the columns of SUMMARY_COLUMNS."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    out: dict[tuple[str, str, int], dict[str, MetricRange]] = {}
    source = None
    columns = list(SUMMARY_COLUMNS)
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if line.startswith("====="):
            words = line.split()
            source = words[1] if len(words) > 1 and words[1] in ("truth", "est") else None
            continue
        m = _SUMMARY_ROW_RE.match(line)
        if source is None or m is None:
            continue
        n = int(m.group(3))
        cells = [c.strip() for c in m.group(4).split("|")]
        if len(cells) != len(columns):
            raise ValueError(f"{path}:{number}: {len(cells)} cells, expected {len(columns)}")
        row = {}
        for name, cell in zip(columns, cells, strict=True):
            if cell == "never":
                row[name] = MetricRange(None, None, n, n)
                continue
            cm = _SUMMARY_CELL_RE.match(cell)
            if cm is None:
                raise ValueError(f"{path}:{number}: cannot read {name} cell {cell!r}")
            never = int(cm.group(3) or 0)
            row[name] = MetricRange(float(cm.group(1)), float(cm.group(2)), never, n)
        out[(source, m.group(1), int(m.group(2)))] = row
    if not out:
        raise ValueError(f"{path}: no summary rows found")
    return out


def position_brake_ranges(
    records: list[PositionBrakeMetrics],
) -> dict[tuple[str, int], dict[str, MetricRange]]:
    """(variant, speed) -> {summary column: MetricRange} over ``records`` (e.g. the three runs
    of one source), the way summary.txt tabulates them."""
    groups: dict[tuple[str, int], list[PositionBrakeMetrics]] = {}
    for rec in records:
        groups.setdefault((rec.variant, int(rec.speed_mps)), []).append(rec)
    out = {}
    for key, recs in sorted(groups.items()):
        row = {}
        for column, field in SUMMARY_COLUMNS.items():
            values = [getattr(r, field) for r in recs]
            present = [v for v in values if v is not None]
            row[column] = MetricRange(
                min(present) if present else None,
                max(present) if present else None,
                len(values) - len(present),
                len(values),
            )
        out[key] = row
    return out


# --------------------------------------------------------------------------------------------
# Command line


def load_recording(path: str | Path) -> Flight:
    """Either kind of recording from its main file (the diag file beside it)."""
    path = Path(path)
    name = path.name
    if name.endswith(".csv.gz"):
        diag = path.with_name(name[: -len(".csv.gz")] + ".diag.csv.gz")
    elif name.endswith(".csv"):
        diag = path.with_name(name[: -len(".csv")] + ".diag.csv")
    else:
        raise ValueError(f"{path}: expected a .csv or .csv.gz recording")
    if ".diag." in name:
        raise ValueError(f"{path}: give the main recording, not its .diag file")
    if "position_brake" in name:
        return load_position_brake_recording(path, diag)
    return load_velocity_recording(path, diag)


def _fmt(value, spec: str = ".2f") -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return format(value, spec)


def _range_cell(r: MetricRange) -> str:
    if r.lo is None:
        return "never"
    text = f"{r.lo:.2f}..{r.hi:.2f}"
    return f"{text} ({r.never}x never)" if r.never else text


def format_report(flights: list[Flight]) -> str:
    """The metric tables of ``flights`` as text (what the command line prints)."""
    lines: list[str] = []
    brake_records: dict[str, list[PositionBrakeMetrics]] = {"truth": [], "est": []}
    for flight in flights:
        lines.append(f"===== {flight.name}")
        stats = estimator_error_stats(flight)
        lines.append(
            f"estimator error over {stats.t_end_s - stats.t_start_s:.0f} s ({stats.n} samples):"
        )
        for label, axes, st in (
            ("velocity body m/s", "xyz", stats.velocity_body),
            ("position NED m   ", "ned", stats.position_ned),
        ):
            cells = "  ".join(
                f"{a}: rms {st.rms[j]:.3f} mean {st.mean[j]:+.3f} tau {_fmt(st.tau_s[j], '.1f')} s"
                for j, a in enumerate(axes)
            )
            lines.append(f"  {label}  {cells}")
        rises = {src: step_rise_times(flight, src) for src in ("truth", "est")}
        if rises["truth"]:
            lines.append("rise time t63 (s), relative to the level at the step start:")
            lines.append(f"  {'phase':<14} {'dir':>4} {'V':>3} {'truth':>6} {'est':>6}")
            for r_t, r_e in zip(rises["truth"], rises["est"], strict=True):
                mark = (
                    "  (outlier)"
                    if (r_t.phase == RISE_TIME_OUTLIER_PHASE and "velocity_v2" in flight.name)
                    else ""
                )
                lines.append(
                    f"  {r_t.phase:<14} {r_t.direction:>4} {r_t.speed_mps:>3.0f} "
                    f"{_fmt(r_t.t63_s):>6} {_fmt(r_e.t63_s):>6}{mark}"
                )
        for src in ("truth", "est"):
            brakes = brake_metrics(flight, src)
            if not brakes or flight.phases[0].variant is not None:
                continue
            lines.append(f"velocity brakes, {src} (5 s window):")
            lines.append(
                "  phase          v0   d5    path5 u5    |vh|5 t_fwd excur peak  umin "
                " acc_sp 0/5 s   integral 0/1/2/3/4/5 s"
            )
            for b in brakes:
                integral = "/".join(
                    _fmt(b.integral_along_mps2[k], ".1f") for k in (0, 2, 4, 6, 8, 10)
                )
                lines.append(
                    f"  {b.phase:<12} {b.v0_mps:5.2f} {b.distance_5s_m:5.2f} {b.path_5s_m:5.2f} "
                    f"{b.speed_along_5s_mps:5.2f} {b.speed_horizontal_5s_mps:5.2f} "
                    f"{_fmt(b.t_fwd_s):>5} {b.excursion_m:5.2f} {b.peak_decel_mps2:5.2f} "
                    f"{b.min_speed_along_mps:5.2f}  {b.acc_sp_along_mps2[0]:+5.1f}/"
                    f"{b.acc_sp_along_mps2[10]:+4.1f}   {integral}"
                )
        for src in ("truth", "est"):
            brake_records[src] += position_brake_metrics(flight, src)
    for src, records in brake_records.items():
        if not records:
            continue
        lines.append(f"===== position brakes, {src} (ranges over the given runs)")
        lines.append("variant spd  n  " + " | ".join(SUMMARY_COLUMNS))
        for (variant, speed), row in position_brake_ranges(records).items():
            n = next(iter(row.values())).n
            cells = " | ".join(_range_cell(r) for r in row.values())
            lines.append(f"{variant:>7} {speed:3d} {n:2d}  {cells}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``python -m sitl_shim.px4_recordings FILE...``: print the metric tables."""
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help"):
        print("usage: python -m sitl_shim.px4_recordings RECORDING.csv[.gz]...")
        print("  (the .diag file must lie beside each recording)")
        return 0 if args else 2
    try:
        flights = [load_recording(a) for a in args]
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_report(flights))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
