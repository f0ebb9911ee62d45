"""The observed integral's effect, on PX4 v1.16 SIH's recordings (a figure in numbers).

    python -m companion.core.integral_effect

1. Stopping prediction: each recorded position brake (``px4_sih_v1.16_position_brake*``,
   variant a: 1-5 m/s, four courses, three repetitions) replayed by the px4-v1.16 model from
   the recorded state, its initial integral either reconstructed from the diag acceleration
   setpoints (``px4_fit``, equation (1) of ``integral_observer``) or the filter's steady
   prior (drag/mass x v); the error against the recorded estimate of the forward excursion
   and of the time to stop moving forward.
2. The interval: :class:`IntegralObserver` fed the v2 velocity recording's diag streams as
   the daemon would (LOCAL_POSITION_NED velocities, POSITION_TARGET_LOCAL_NED), its
   half-width with a fresh stream, and with the stream cut for 0.1 .. 2 s (the growth at
   K_i x the velocity-error bound); each as the filter's integral tube at its peak,
   b x max g (``integral_tube``, the px4-v1.16 preset at the filter's defaults), beside the
   fallback without any stream (PX4's anti-windup bound).
"""

from __future__ import annotations

import math

import numpy as np

from companion.core import px4_fit
from companion.core.filter_config import FilterConfig
from companion.core.integral_observer import IntegralObserver
from companion.core.integral_tube import anti_windup_bound_mps2, integral_sensitivity_m_per_mps2
from companion.core.params import get_preset

BRAKE_RUNS = ("", "_rep2", "_rep3")
CUTS_S = (0.0, 0.1, 0.5, 1.0, 2.0)


def stopping_errors() -> dict[str, dict[str, float]]:
    """{"recorded"|"steady": {"excursion_rms_m", "excursion_max_m", "t_fwd_rms_s", "n"}}."""
    params = get_preset("px4-v1.16")
    d = px4_fit._data_dir()
    errs: dict[str, tuple[list, list]] = {"recorded": ([], []), "steady": ([], [])}
    for rep in BRAKE_RUNS:
        stem = d / f"px4_sih_v1.16_position_brake{rep}"
        cases = px4_fit.load_position_brakes(f"{stem}.csv.gz", f"{stem}.diag.csv.gz")
        for case in cases:
            t_rec, ex_rec = px4_fit.recorded_brake_metrics(case)
            for kind, (ex_e, t_e) in errs.items():
                t_mod, ex_mod = px4_fit.model_brake_metrics(params, case, kind)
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


def interval_widths() -> dict[float, dict[str, float]]:
    """{cut_s: {"median_mps2", "p95_mps2", "max_mps2"}}: the observer's half-width (largest
    axis) that long after each reconstruction of the v2 recording (cut 0: at it)."""
    diag = px4_fit._read_diag(px4_fit._data_dir() / "px4_sih_v1.16_velocity_v2.diag.csv")
    obs = IntegralObserver()
    events = [(t * 1e-3, 0, i) for i, t in enumerate(diag.lpos_boot_ms)]
    events += [(t * 1e-3, 1, i) for i, t in enumerate(diag.ps_boot_ms)]
    widths: dict[float, list[float]] = {c: [] for c in CUTS_S}
    last = math.nan
    for t, kind, i in sorted(events):
        if kind == 0:
            obs.on_velocity(t, diag.lpos[i, 3:6])
        else:
            obs.on_target(t, diag.ps[i, 0:3], diag.ps[i, 3:6])  # offboard: no feed-forward
        rec = obs.reconstruction_s
        if math.isfinite(rec) and rec != last:
            last = rec
            for c in CUTS_S:
                # the estimate that long after, with nothing newer (the stream cut there);
                # the velocity history it grows on is what has arrived so far
                widths[c].append(obs.estimate(rec + c).bound_mps2)
    return {
        c: {
            "median_mps2": float(np.median(w)),
            "p95_mps2": float(np.percentile(w, 95)),
            "max_mps2": float(np.max(w)),
        }
        for c, w in widths.items()
    }


def main() -> int:
    params = get_preset("px4-v1.16")
    cfg = FilterConfig()
    n = int(round(cfg.resolved_horizon_s(params) / cfg.dt_s))
    lat = math.ceil(cfg.link_latency_s / cfg.dt_s - 1e-9)
    commit = math.ceil(max(cfg.command_period_s, cfg.commit_hold_s) / cfg.dt_s - 1e-9)
    g = integral_sensitivity_m_per_mps2(params, cfg.dt_s, lat + commit + n + 1, lat + commit)
    g_max = float(g.max())
    print("1. stopping prediction, px4-v1.16 model vs PX4 SIH's position brakes (estimate)")
    print(
        f"   {'initial integral':<22} {'n':>3} {'excursion rms':>14} {'max':>8} {'t_fwd rms':>10}"
    )
    for kind, r in stopping_errors().items():
        label = "observed (diag)" if kind == "recorded" else "steady prior"
        print(
            f"   {label:<22} {r['n']:>3} {r['excursion_rms_m']:>12.3f} m "
            f"{r['excursion_max_m']:>6.3f} m {r['t_fwd_rms_s']:>8.3f} s"
        )
    print(f"2. interval half-width b and integral tube b x g_max (g_max {g_max:.3f} m/(m/s^2))")
    print(f"   {'stream':<22} {'b median':>9} {'b p95':>8} {'tube median':>12} {'tube p95':>9}")
    for c, r in interval_widths().items():
        label = "fresh" if c == 0.0 else f"cut {c:g} s"
        print(
            f"   {label:<22} {r['median_mps2']:>7.3f}   {r['p95_mps2']:>6.3f}   "
            f"{r['median_mps2'] * g_max:>9.3f} m {r['p95_mps2'] * g_max:>7.3f} m"
        )
    fb = anti_windup_bound_mps2(params)
    print(f"   {'no stream (fallback)':<22} {fb:>7.3f}   {fb:>6.3f}   {fb * g_max:>9.3f} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
