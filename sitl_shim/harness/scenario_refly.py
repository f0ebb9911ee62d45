"""Fly one scenario run again with a trace and show what happened around its closest pass.

Test harness: ``python -m sitl_shim.harness.campaign --refly TYPE:SEED [--json]``. Shows the
run's record, when the filter first backed up, how often a hold was released, and every
0.1 s from 3 s before to 0.6 s after the minimum true clearance: true and estimated position
and velocity, true clearance, the filter's reason and commit, what was sent (velocity or
hold), h at the horizon and at the commit, and the autopilot's true velocity integral beside
the filter's prior for it (drag per mass x estimated velocity).
"""

from __future__ import annotations

import argparse

import numpy as np

from sitl_shim.harness.scenarios import SCENARIOS, fly_scenario

__all__ = ["format_refly", "parse_refly", "refly"]

_WINDOW_BEFORE_S = 3.0
_WINDOW_AFTER_S = 0.6
_WINDOW_EVERY_S = 0.1
_COMMAND_PERIOD_S = 0.02


def _rounded(values) -> list[float]:
    return [round(float(x), 3) for x in values]


def refly(kind: str, seed: int, **options) -> dict:
    """Fly (``kind``, ``seed``) with ``fly_scenario``'s ``options``; describe it (see module)."""
    from companion.core.params import get_preset

    rec = fly_scenario(kind, seed, record_trace=True, **options)
    tr = rec.pop("trace")
    t = np.asarray(tr["t_s"]) - rec.pop("t_start_s")
    mp = get_preset(rec["preset"])
    drag_per_mass = mp.airframe.drag_coeff_kgps / mp.airframe.mass_kg
    reasons = list(tr["reason"])
    holding = [bool(np.all(np.isfinite(h))) for h in tr["hold"]]
    releases = sum(1 for a, b in zip(holding, holding[1:], strict=False) if a and not b)
    backup = [i for i, r in enumerate(reasons) if r.startswith("backup")]
    t_min = rec["min_clearance_t_s"]
    steps = []
    if t_min is not None and len(t):
        every = max(1, int(round(_WINDOW_EVERY_S / _COMMAND_PERIOD_S)))
        lo = int(np.searchsorted(t, t_min - _WINDOW_BEFORE_S))
        hi = int(np.searchsorted(t, t_min + _WINDOW_AFTER_S))
        for i in range(lo, hi, every):
            est_vel = tr["est_vel"][i]
            steps.append(
                {
                    "t_s": round(float(t[i]), 2),
                    "clearance_m": round(float(tr["clearance_m"][i]), 3),
                    **{k: _rounded(tr[k][i]) for k in ("pos", "est_pos", "vel", "est_vel")},
                    "reason": reasons[i],
                    "commit": tr["commit"][i],
                    "v_safe": _rounded(tr["v_safe"][i]),
                    "hold": _rounded(tr["hold"][i]) if holding[i] else None,
                    "v_b": _rounded(tr["v_b"][i]),
                    "v_perf": _rounded(tr["v_perf"][i]),
                    "nearest": _rounded(tr["nearest"][i]),
                    "ranked_by": tr["ranked_by"][i],
                    "h_T_m": round(float(tr["h_T_m"][i]), 3),
                    "h_commit_m": round(float(tr["h_commit_m"][i]), 3),
                    "integral_true": _rounded(tr["integral_true"][i]),
                    "integral_prior": _rounded(
                        [drag_per_mass * est_vel[0], drag_per_mass * est_vel[1], 0.0]
                    ),
                }
            )
    return {
        "record": rec,
        "first_backup_t_s": round(float(t[backup[0]]), 2) if backup else None,
        "backup_steps": len(backup),
        "hold_steps": int(sum(holding)),
        "hold_releases": releases,
        "window": steps,
    }


def format_refly(out: dict) -> str:
    """:func:`refly`'s answer as text, one line per 0.1 s of its window."""
    rec = out["record"]
    lines = [
        f"{rec['scenario']}:{rec['seed']}  world {rec['world']}",
        f"  command {rec['command_core_mps']} m/s (core) for {rec['duration_s']} s; "
        f"min clearance {rec['min_clearance_m']:.3f} m at t = {rec['min_clearance_t_s']} s, "
        f"NED {rec['min_clearance_position_ned']}",
        f"  mode {rec['mode']}; command {rec['command']}; faults {sorted(rec['faults'])}: "
        f"{rec['fault_counts']}",
        f"  violation {rec['violation']}, collision {rec['collision']}, retention "
        f"{rec['speed_retention']}, reasons {rec['reasons']}",
        f"  first backup at {out['first_backup_t_s']} s, {out['hold_steps']} hold steps, "
        f"{out['hold_releases']} hold releases",
        "  t_s   clear  pos (true, core)  est_pos  vel (true)  est_vel  reason / commit / sent",
    ]
    for s in out["window"]:
        sent = f"hold {s['hold']}" if s["hold"] is not None else f"v {s['v_safe']}"
        lines.append(
            f"  {s['t_s']:5.2f} {s['clearance_m']:6.3f} {s['pos']} {s['est_pos']} {s['vel']} "
            f"{s['est_vel']} {s['reason']} / {s['commit']} / {sent} hT {s['h_T_m']} "
            f"int {s['integral_true'][:2]} prior {s['integral_prior'][:2]}"
        )
    return "\n".join(lines)


def parse_refly(text: str) -> tuple[str, int]:
    """``"TYPE:SEED"`` -> (type, seed), for argparse."""
    kind, sep, seed = text.partition(":")
    if not sep or kind not in SCENARIOS:
        raise argparse.ArgumentTypeError(f"--refly {text!r}: TYPE:SEED, TYPE one of {SCENARIOS}")
    try:
        return kind, int(seed)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--refly {text!r}: the seed must be an integer") from None
