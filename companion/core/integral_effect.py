"""The observed integral's effect, on PX4 v1.16 SIH's recordings (a figure in numbers).

    python -m companion.core.integral_effect

Every replay feeds :class:`IntegralObserver` a recording's diag streams as the daemon would
(LOCAL_POSITION_NED velocities and positions, POSITION_TARGET_LOCAL_NED) and - for the dead
reckoning - the setpoints the recorder sent (the main file's ``sp_*`` columns: a velocity, or
a position = a hold), flown while the diag's mode rows say offboard, all on PX4's clock
(:func:`_clock_map`: SIH's clock runs slow against the recorder's).

1. Stopping prediction: each recorded position brake (``px4_sih_v1.16_position_brake*``,
   variant a: 1-5 m/s, four courses, three repetitions) replayed by the px4-v1.16 model from
   the recorded state, its initial integral either reconstructed from the diag acceleration
   setpoints (``px4_fit``, equation (1) of ``integral_observer``), the filter's steady prior
   (drag/mass x v), or the observer's estimate at the switch with the POSITION_TARGET stream
   withheld for the last 1 s / 5 s of the step before it (dead-reckoned with the velocity
   setpoint sent); the error against the recorded estimate of the forward excursion and of
   the time to stop moving forward.
2. The interval on the v2 velocity recording: the stream withheld for 2 s every 4 s of the
   offboard flight; the observer's per-axis half-width that long into each window (0 is the
   fresh stream: the row before the window), with and without the dead reckoning; each as
   the filter's integral tube at its peak, b_xy max g_xy + b_z max g_z (``integral_tube``,
   the px4-v1.16 preset at the filter's defaults; the old one-number tube max(b) max g
   beside it), and the fallback without any stream (PX4's anti-windup bounds).
3. The dead reckoning's coverage there (withheld 0.1 / 0.5 / 1 / 2 s): the share of withheld
   rows whose reconstructed truth (``px4_fit.diag_integral_ned`` of that row) lies inside
   the interval, and whose truth's own interval (its reconstruction's base) meets it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.core import px4_fit
from companion.core.filter_config import FilterConfig
from companion.core.integral_observer import IntegralObserver
from companion.core.integral_tube import (
    anti_windup_bounds_mps2,
    integral_sensitivity_m_per_mps2,
    integral_sensitivity_per_axis,
)
from companion.core.params import get_preset

BRAKE_RUNS = ("", "_rep2", "_rep3")
CUTS_S = (0.0, 0.1, 0.5, 1.0, 2.0)
WITHHELD_S = (0.1, 0.5, 1.0, 2.0)
BRAKE_WITHHELD_S = (1.0, 5.0)
V2 = "px4_sih_v1.16_velocity_v2"
_PX4_MAIN_MODE_OFFBOARD = 6
# PX4's flight tasks' feed-forward bound outside offboard (the daemon's, state_ingest's)
_FF_OUTSIDE_OFFBOARD = (5.0, 5.0, 4.0)


def _clock_map(arrival_s: np.ndarray, stamp_s: np.ndarray, window_s: float = 1.0):
    """Recording clock -> PX4's: SIH's clock runs slow (the offset drifts by ~2 s over the
    v2 recording), so the offset is the largest stamp - arrival within +-``window_s`` (the
    row that lagged least: the loopback's latency), interpolated."""
    off = stamp_s - arrival_s
    lo = np.searchsorted(arrival_s, arrival_s - window_s)
    hi = np.searchsorted(arrival_s, arrival_s + window_s, side="right")
    env = np.array([off[a:b].max() for a, b in zip(lo, hi, strict=True)])
    return lambda t: float(t + np.interp(t, arrival_s, env))


@dataclass(frozen=True)
class Recording:
    """A recording's diag streams, the reconstructed truth at its POSITION_TARGET rows, what
    the recorder sent (PX4 time, velocity NED or None, hold NED or None: changes only), the
    mode changes (PX4 time, main mode) and the clock map."""

    diag: object
    truth_ned_mps2: np.ndarray
    sent: list[tuple[float, np.ndarray | None, np.ndarray | None]]
    modes: list[tuple[float, int]]
    to_px4: Callable[[float], float]

    def offboard_at(self, t: float) -> bool:
        mode = 0
        for tm, m in self.modes:
            if tm > t:
                break
            mode = m
        return mode == _PX4_MAIN_MODE_OFFBOARD


def load_recording(main_path: Path, diag_path: Path) -> Recording:
    """The sent setpoints are the first row with a new ``sp_*`` (its arrival time: at most a
    row period after the send)."""
    diag = px4_fit._read_diag(diag_path)
    to_px4 = _clock_map(diag.ps_t_s, diag.ps_boot_ms * 1e-3)
    col, rows = px4_fit._read_rows(main_path)
    has_hold = "sp_n" in col
    sent: list = []
    last = None
    for r in rows:
        v = np.array([float(r[col[k]]) for k in ("sp_vn", "sp_ve", "sp_vd")])
        h = np.full(3, math.nan)
        if has_hold:
            h = np.array([float(r[col[k]]) for k in ("sp_n", "sp_e", "sp_d")])
        key = (tuple(np.nan_to_num(v, nan=1e9)), tuple(np.nan_to_num(h, nan=1e9)))
        if key == last:
            continue
        last = key
        t = to_px4(float(r[col["t_s"]]))
        if np.all(np.isfinite(h)):
            sent.append((t, None, h))
        elif np.all(np.isfinite(v)):
            sent.append((t, v, None))
        else:
            sent.append((t, None, None))  # nothing sent: PX4 flies its own
    dcol, drows = px4_fit._read_rows(diag_path)
    modes = [
        (to_px4(float(r[dcol["t_s"]])), int(float(r[dcol["c1"]])))
        for r in drows
        if r[dcol["kind"]] == "mode"
    ]
    return Recording(diag, px4_fit.diag_integral_ned(diag), sent, sorted(modes), to_px4)


def run_observer(
    rec: Recording,
    withheld: Callable[[float], bool],
    on_withheld: Callable[[int, float, IntegralObserver], None] | None = None,
    *,
    dead_reckoning: bool = True,
    observer: IntegralObserver | None = None,
    bases: bool = True,
) -> tuple[IntegralObserver, np.ndarray]:
    """Feed ``rec`` to an observer, the POSITION_TARGET rows at stamps where ``withheld``
    is true left out (``on_withheld(row, stamp, observer)`` called at each instead); the
    sent setpoints only with ``dead_reckoning``. Returns the observer and, per row, the
    base half-width of its reconstruction by a second observer fed every row (the truth's
    own interval; inf where it made none; all inf without ``bases``)."""
    diag = rec.diag
    obs = observer if observer is not None else IntegralObserver()
    full = IntegralObserver(obs.gains, obs.config)
    events = [(t * 1e-3, 0, i) for i, t in enumerate(diag.lpos_boot_ms)]
    events += [(t * 1e-3, 2, i) for i, t in enumerate(diag.ps_boot_ms)]
    if dead_reckoning:
        events += [(s[0], 1, i) for i, s in enumerate(rec.sent)]
    t_ps = diag.ps_boot_ms * 1e-3
    base = np.full((t_ps.size, 3), math.inf)
    for t, kind, i in sorted(events):
        before = full.last_reconstruction
        if kind == 0:
            obs.on_velocity(t, diag.lpos[i, 3:6], diag.lpos[i, 0:3])
            if bases:
                full.on_velocity(t, diag.lpos[i, 3:6], diag.lpos[i, 0:3])
        elif kind == 1:
            _, v, hold = rec.sent[i]
            flown = rec.offboard_at(t) and (v is not None or hold is not None)
            obs.on_sent(t, v, hold, flown=flown)
        else:
            ff = 0.0 if rec.offboard_at(t) else _FF_OUTSIDE_OFFBOARD
            if bases:
                full.on_target(t, diag.ps[i, 0:3], diag.ps[i, 3:6], ff)
            if withheld(t):
                if on_withheld is not None:
                    on_withheld(i, t, obs)
            else:
                obs.on_target(t, diag.ps[i, 0:3], diag.ps[i, 3:6], ff)
        recon = full.last_reconstruction
        if recon is not None and recon is not before:  # the row it reconstructs: the nearest
            base[int(np.argmin(np.abs(t_ps - recon.stamp_s)))] = recon.half_width_mps2
    return obs, base


@dataclass(frozen=True)
class Replay:
    """Per withheld target row of the v2 recording: its stamp (PX4 time), the time since
    its window began, the estimate (center, half-width, NED), the reconstructed truth and
    the truth's own half-width (its reconstruction's base)."""

    t_s: np.ndarray
    age_s: np.ndarray
    center_ned_mps2: np.ndarray
    half_width_ned_mps2: np.ndarray
    truth_ned_mps2: np.ndarray
    truth_base_ned_mps2: np.ndarray

    @property
    def inside(self) -> np.ndarray:
        """Per row and axis: the reconstructed truth inside the interval."""
        return np.abs(self.center_ned_mps2 - self.truth_ned_mps2) <= self.half_width_ned_mps2

    @property
    def consistent(self) -> np.ndarray:
        """Per row and axis: the interval meets the truth's own (the truth is known no
        better than its reconstruction's base)."""
        err = np.abs(self.center_ned_mps2 - self.truth_ned_mps2)
        return err <= self.half_width_ned_mps2 + self.truth_base_ned_mps2


def replay_v2(
    withhold_s: float,
    *,
    dead_reckoning: bool = True,
    period_s: float = 4.0,
    observer: IntegralObserver | None = None,
    include_fresh: bool = False,
) -> Replay:
    """The v2 recording, its targets withheld for ``withhold_s`` every ``period_s`` of the
    offboard flight (from 2 s after the switch to 1 s before its end), the estimate at each
    withheld target's stamp; ``include_fresh``: also at the row before each window (age 0,
    the fresh stream's interval)."""
    d = px4_fit._data_dir()
    rec = load_recording(d / f"{V2}.csv", d / f"{V2}.diag.csv")
    on = [t for t, m in rec.modes if m == _PX4_MAIN_MODE_OFFBOARD]
    off = [t for t, m in rec.modes if m != _PX4_MAIN_MODE_OFFBOARD and on and t > on[0]]
    first, last = on[0] + 2.0, (off[0] if off else math.inf) - 1.0

    def phase(t: float) -> float:
        return (t - first) % period_s if first <= t < last else math.inf

    out: list[tuple] = []

    def take(i: int, t: float, obs: IntegralObserver, age: float | None = None) -> None:
        est = obs.estimate(t)
        if est.known:
            a = phase(t) if age is None else age
            out.append((t, a, est.center_ned_mps2, est.half_width_mps2, rec.truth_ned_mps2[i], i))

    t_ps = rec.diag.ps_boot_ms * 1e-3
    fresh_rows = set()
    if include_fresh:  # the last row before each window
        p = np.array([phase(t) for t in t_ps])
        starts = np.flatnonzero((p[1:] < withhold_s) & ~(p[:-1] < withhold_s)) + 1
        fresh_rows = {int(k) - 1 for k in starts}

    def withheld(t: float) -> bool:
        return phase(t) < withhold_s

    def on_withheld(i: int, t: float, obs: IntegralObserver) -> None:
        take(i, t, obs)

    obs = observer if observer is not None else IntegralObserver()
    if fresh_rows:
        original = obs.on_target

        def on_target(t, vsp, asp, ff=0.0):
            ok = original(t, vsp, asp, ff)
            k = int(np.argmin(np.abs(t_ps - t)))
            if k in fresh_rows:
                take(k, t, obs, age=0.0)
            return ok

        obs.on_target = on_target  # type: ignore[method-assign]
    _, base = run_observer(rec, withheld, on_withheld, dead_reckoning=dead_reckoning, observer=obs)
    a = np.array
    cols = [a([r[k] for r in out]) for k in range(5)]
    return Replay(*cols, a([base[r[5]] for r in out]))


def _brake_integrals(withhold_s: float) -> dict[tuple[str, str], np.ndarray]:
    """{(run, brake name): the observer's integral center (core frame) at each variant-a
    brake's switch, the targets withheld for the ``withhold_s`` before it}."""
    d = px4_fit._data_dir()
    out: dict[tuple[str, str], np.ndarray] = {}
    for rep in BRAKE_RUNS:
        stem = d / f"px4_sih_v1.16_position_brake{rep}"
        rec = load_recording(Path(f"{stem}.csv.gz"), Path(f"{stem}.diag.csv.gz"))
        switches = {
            name: rec.to_px4(t) for name, t in rec.diag.switch.items() if name.split("_")[1] == "a"
        }
        windows = [(t - withhold_s, t) for t in switches.values()]

        def withheld(t: float, windows=windows) -> bool:
            return any(a <= t < b for a, b in windows)

        obs = IntegralObserver()
        found: dict[str, np.ndarray] = {}
        pending = dict(switches)

        def on_velocity_hook(obs=obs, pending=pending, found=found):
            newest = obs.newest_velocity_s
            for name, t in list(pending.items()):
                if newest >= t:  # the estimate at the switch, with what has arrived by then
                    est = obs.estimate(t)
                    if est.known:
                        found[name] = est.center_core_mps2
                    del pending[name]

        original = obs.on_velocity

        def on_velocity(t, v, p=None, original=original, hook=on_velocity_hook):
            ok = original(t, v, p)
            hook()
            return ok

        obs.on_velocity = on_velocity  # type: ignore[method-assign]
        run_observer(rec, withheld, observer=obs, bases=False)
        for name, c in found.items():
            out[(rep, name)] = c
    return out


def stopping_errors() -> dict[str, dict[str, float]]:
    """{kind: {"excursion_rms_m", "excursion_max_m", "t_fwd_rms_s", "n"}} for the initial
    integrals "recorded" (the diag's), "steady" (the prior) and "dead-reckoned W s" (the
    observer's with the stream withheld for W s before the switch; vertically the diag's,
    hover offset removed as in ``px4_fit``: the model hovers at I_z = 0)."""
    params = get_preset("px4-v1.16")
    d = px4_fit._data_dir()
    dr = {w: _brake_integrals(w) for w in BRAKE_WITHHELD_S}
    kinds = ["recorded", "steady", *(f"dead-reckoned {w:g} s" for w in BRAKE_WITHHELD_S)]
    errs: dict[str, tuple[list, list]] = {k: ([], []) for k in kinds}
    for rep in BRAKE_RUNS:
        stem = d / f"px4_sih_v1.16_position_brake{rep}"
        cases = px4_fit.load_position_brakes(f"{stem}.csv.gz", f"{stem}.diag.csv.gz")
        for case in cases:
            t_rec, ex_rec = px4_fit.recorded_brake_metrics(case)
            initial: dict[str, object] = {"recorded": "recorded", "steady": "steady"}
            for w in BRAKE_WITHHELD_S:
                c = dr[w].get((rep, case.name))
                if c is not None:
                    initial[f"dead-reckoned {w:g} s"] = np.array([c[0], c[1], 0.0]) + np.array(
                        [0.0, 0.0, case.integral0_mps2[2]]
                    )
            for kind, integral in initial.items():
                ex_e, t_e = errs[kind]
                t_mod, ex_mod = px4_fit.model_brake_metrics(params, case, integral)
                ex_e.append(ex_mod - ex_rec)
                if t_rec is not None and t_mod is not None:
                    t_e.append(t_mod - t_rec)
    out = {}
    for kind, (ex_e, t_e) in errs.items():
        ex, tf = np.array(ex_e), np.array(t_e)
        out[kind] = {
            "n": len(ex),
            "excursion_rms_m": float(np.sqrt(np.mean(ex**2))),
            "excursion_max_m": float(np.max(np.abs(ex))),
            "t_fwd_rms_s": float(np.sqrt(np.mean(tf**2))),
        }
    return out


def interval_widths(dead_reckoning: bool = True) -> dict[float, dict[str, np.ndarray]]:
    """{cut_s: {"median_mps2", "p95_mps2"} (per NED axis)}: the observer's half-width that
    long into each 2 s window of the v2 recording with the stream withheld (cut 0: the row
    before the window), the first row at or after each cut (less a row period)."""
    r = replay_v2(max(CUTS_S), dead_reckoning=dead_reckoning, include_fresh=True)
    out = {}
    for c in CUTS_S:
        if c == 0.0:
            sel = r.age_s == 0.0
        else:  # the first withheld row at or past c in each window (the last: up to 2 s)
            w = np.floor((r.t_s - r.age_s) * 1e3)
            sel = np.zeros(r.t_s.size, dtype=bool)
            for key in np.unique(w):
                idx = np.flatnonzero((w == key) & (r.age_s >= c - 0.03) & (r.age_s > 0.0))
                if idx.size:
                    sel[idx[0]] = True
        hw = r.half_width_ned_mps2[sel]
        out[c] = {
            "median_mps2": np.median(hw, axis=0),
            "p95_mps2": np.percentile(hw, 95, axis=0),
        }
    return out


def coverage() -> dict[float, dict[str, float]]:
    """{withheld_s: {"n", "inside", "consistent", "ratio_p99"}}: the dead reckoning's
    coverage of the reconstructed truth on the v2 recording (all three axes at once)."""
    out = {}
    for w in WITHHELD_S:
        r = replay_v2(w)
        err = np.abs(r.center_ned_mps2 - r.truth_ned_mps2)
        out[w] = {
            "n": int(r.t_s.size),
            "inside": float(np.mean(np.all(r.inside, axis=1))),
            "consistent": float(np.mean(np.all(r.consistent, axis=1))),
            "ratio_p99": float(np.percentile(np.max(err / r.half_width_ned_mps2, axis=1), 99)),
        }
    return out


def _tube_figures():
    params = get_preset("px4-v1.16")
    cfg = FilterConfig()
    n = int(round(cfg.resolved_horizon_s(params) / cfg.dt_s))
    lat = math.ceil(cfg.link_latency_s / cfg.dt_s - 1e-9)
    commit = math.ceil(max(cfg.command_period_s, cfg.commit_hold_s) / cfg.dt_s - 1e-9)
    rows = lat + commit + n + 1
    g = integral_sensitivity_m_per_mps2(params, cfg.dt_s, rows, lat + commit)
    g_xy, g_z = integral_sensitivity_per_axis(params, cfg.dt_s, rows, lat + commit)
    return params, float(g.max()), float(g_xy.max()), float(g_z.max())


def main() -> int:
    params, g_max, gxy_max, gz_max = _tube_figures()
    print("1. stopping prediction, px4-v1.16 model vs PX4 SIH's position brakes (estimate)")
    print(
        f"   {'initial integral':<24} {'n':>3} {'excursion rms':>14} {'max':>8} {'t_fwd rms':>10}"
    )
    labels = {"recorded": "observed (diag)", "steady": "steady prior"}
    for kind, r in stopping_errors().items():
        print(
            f"   {labels.get(kind, kind):<24} {r['n']:>3} {r['excursion_rms_m']:>12.3f} m "
            f"{r['excursion_max_m']:>6.3f} m {r['t_fwd_rms_s']:>8.3f} s"
        )
    print(
        f"2. half-width b per NED axis (median; p95) and the integral tube (g_xy max {gxy_max:.3f},"
        f" g_z max {gz_max:.3f}; one-number g max {g_max:.3f} m/(m/s^2))"
    )
    for dr in (True, False):
        print("   " + ("dead-reckoned with the sent setpoint" if dr else "without (hard growth)"))
        print(
            f"   {'stream':<12} {'b median x y z':>20} {'b p95 x y z':>20} "
            f"{'tube median':>12} {'tube p95':>9} {'(one-number)':>12}"
        )
        for c, r in interval_widths(dr).items():
            label = "fresh" if c == 0.0 else f"cut {c:g} s"
            med, p95 = r["median_mps2"], r["p95_mps2"]

            def tube(b):
                return max(b[0], b[1]) * gxy_max + b[2] * gz_max

            print(
                f"   {label:<12} {np.array2string(med, precision=2):>20} "
                f"{np.array2string(p95, precision=2):>20} {tube(med):>10.3f} m "
                f"{tube(p95):>7.3f} m {max(med) * g_max:>10.3f} m"
            )
    fb_xy, fb_z = anti_windup_bounds_mps2(params)
    print(
        f"   no stream (fallback) b = ({fb_xy:.2f}, {fb_xy:.2f}, {fb_z:.2f}): tube "
        f"{fb_xy * gxy_max + fb_z * gz_max:.3f} m (one-number {max(fb_xy, fb_z) * g_max:.3f} m)"
    )
    print("3. dead reckoning's coverage of the reconstructed truth (v2, all axes at once)")
    for w, r in coverage().items():
        print(
            f"   withheld {w:g} s: n {r['n']:>5}  inside {100 * r['inside']:.1f} %  meets the "
            f"truth's own interval {100 * r['consistent']:.1f} %  err/b p99 {r['ratio_p99']:.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
