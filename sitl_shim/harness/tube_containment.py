"""Monte Carlo containment of the interval tube in the shim's truth model (issue 10, "Shown").

    python -m sitl_shim.harness.tube_containment [--runs 10000] [--seed 0] [--force-n 1.0]
        [--horizon-s 1.0] [--speed-mps 0] [--json]

Test harness: imports both ``companion`` (the tube, ``companion.core.interval_tube``) and
``sitl_shim`` (the truth), as ``crosscheck`` does. The pairing is the one whose truth equals
the prediction model structurally: the paper preset's cascade (17)-(21) flown by the shim's
own controller (``sitl_shim.control``) on the shim's physics (``sitl_shim.physics``, eqs.
(13)-(16) in NED/FRD), with the shim's parameters set to the companion's
(``crosscheck.shim_params_from_companion``: the terms only the shim has, quadratic and
angular drag and the ground, off). What remains between the two is formulation only
(``crosscheck``: agreement to rounding); the tube's force bound is all the disturbance.

Each run:

- initial state uniform in the tube's initial box (a quarter of the runs at its corners,
  the box's extreme points), converted to NED;
- a force piecewise constant in time, switching at exponentially distributed intervals
  (mean 0.2 s), each piece uniform in the box |F_i| <= force_n (half of the pieces at its
  corners, bang-bang gusts), in the core frame converted to NED;
- integrated at 1 kHz by RK4 with the shim's controller evaluated at every stage (the
  continuous-time loop the tube encloses; ``crosscheck``'s "stagewise"), under the backup
  (zero velocity and yaw rate, the paper preset's);
- every 1 ms sample checked against the tube: at the tube's samples against lo/hi, between
  them against the step's box seg_lo/seg_hi.

Reported: runs, samples, violations, and the tightest margin: the minimum over runs, samples
and states of the distance to the nearest face of the box, per state group in its units and
as a fraction of the tube's half-width there (the dimensionless figure that says how close
to the face a trajectory came). A sampled-data controller (the shim's runtime holds the
voltages over each 1 ms step) differs from the continuous loop by O(1 ms); ``--zoh`` flies
that instead, outside what the tube claims (its hold error is not inside the force bound
by construction).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from numba import njit

from companion.core.interval_tube import TubeBounds, flight_state, propagate_tube
from companion.core.params import get_preset
from sitl_shim import control as shim_control
from sitl_shim import physics as shim_physics
from sitl_shim.harness.crosscheck import shim_params_from_companion

_FLIP3 = np.array([1.0, -1.0, -1.0])
STATE_SIGNS = np.concatenate([_FLIP3, _FLIP3, _FLIP3, _FLIP3, np.ones(4)])
"""Core (z-up/FLU) = NED/FRD x these signs, per state (crosscheck's mapping)."""
TRUTH_DT_S = 0.001
GUST_MEAN_INTERVAL_S = 0.2
GROUPS = {
    "position_m": (0, 3),
    "velocity_mps": (3, 6),
    "attitude_rad": (6, 9),
    "body_rate_radps": (9, 12),
    "motor_radps": (12, 16),
}


@njit(cache=True)
def _closed_derivative(x, f_ned, P, G, volts, att, dx):
    zero = np.zeros(3)
    shim_control._velocity_control(x, zero, 0.0, G, P, volts, att)
    shim_physics._derivative(x, volts, f_ned, P, False, dx)


@njit(cache=True)
def _fly(x0_ned, switch_steps, forces_ned, n_steps, P, G, zoh, every, signs, tube):
    """One run: n_steps of TRUTH_DT_S from x0_ned (16,), the force forces_ned[j] from step
    switch_steps[j]; returns (margin (16,), relative margin (16,), relative margin at T
    (16,)): per state the least distance to the tube's faces over the samples after the
    first (negative: outside, at any sample), that over the tube's half-width there, and the
    latter at the last sample alone. every: truth steps per tube
    step; signs (16,): NED -> core; tube: (lo, hi, seg_lo, seg_hi)."""
    lo, hi, seg_lo, seg_hi = tube
    x = x0_ned.copy()
    margin = np.full(16, np.inf)
    rel = np.full(16, np.inf)
    rel_t = np.full(16, np.inf)
    volts = np.zeros(4)
    att = np.zeros(3)
    k1 = np.zeros(16)
    k2 = np.zeros(16)
    k3 = np.zeros(16)
    k4 = np.zeros(16)
    xt = np.zeros(16)
    j = 0
    f = forces_ned[0]
    work = np.zeros((6, 16))
    accel = np.zeros(3)
    for step in range(n_steps + 1):
        # Check this sample (time step * dt) against the tube.
        k = step // every
        on_sample = step % every == 0
        for i in range(16):
            v = x[i] * signs[i]
            if on_sample:
                a = lo[k, i]
                b = hi[k, i]
            else:
                a = seg_lo[k, i]
                b = seg_hi[k, i]
            d = min(v - a, b - v)
            if step == 0:
                # Sampled in the initial box, on its faces at the corners: only inside counts.
                d = min(d, 0.0) if d < 0.0 else np.inf
            margin[i] = min(margin[i], d)
            half = 0.5 * (b - a)
            if half > 0.0:
                rel[i] = min(rel[i], d / half)
            elif d < 0.0:
                rel[i] = -np.inf
        if step == n_steps:
            for i in range(16):
                a = lo[k, i]
                b = hi[k, i]
                if b > a:
                    rel_t[i] = min(x[i] * signs[i] - a, b - x[i] * signs[i]) / (0.5 * (b - a))
            break
        while j + 1 < switch_steps.shape[0] and switch_steps[j + 1] <= step:
            j += 1
            f = forces_ned[j]
        h = TRUTH_DT_S
        if zoh:
            shim_control._velocity_control(x, np.zeros(3), 0.0, G, P, volts, att)
            shim_physics._rk4_step(x, volts.copy(), f, h, P, work, accel)
            continue
        _closed_derivative(x, f, P, G, volts, att, k1)
        for i in range(16):
            xt[i] = x[i] + 0.5 * h * k1[i]
        _closed_derivative(xt, f, P, G, volts, att, k2)
        for i in range(16):
            xt[i] = x[i] + 0.5 * h * k2[i]
        _closed_derivative(xt, f, P, G, volts, att, k3)
        for i in range(16):
            xt[i] = x[i] + h * k3[i]
        _closed_derivative(xt, f, P, G, volts, att, k4)
        for i in range(16):
            x[i] += h * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) / 6.0
    return margin, rel, rel_t


def _sample_initial(rng, x0, e_lo, e_hi, corner: bool) -> np.ndarray:
    if corner:
        u = rng.integers(0, 2, size=16).astype(float)
    else:
        u = rng.uniform(size=16)
    x = x0[:16] + e_lo[:16] + u * (e_hi[:16] - e_lo[:16])
    return x


def _sample_forces(rng, horizon_s: float, force_n: np.ndarray):
    """(switch steps, forces NED (k, 3)): piecewise constant, exponential switching."""
    t = 0.0
    steps = [0]
    forces = []
    while True:
        if rng.uniform() < 0.5:
            f = force_n * rng.choice([-1.0, 1.0], size=3)
        else:
            f = force_n * rng.uniform(-1.0, 1.0, size=3)
        forces.append(f * _FLIP3)  # core z-up -> NED
        t += rng.exponential(GUST_MEAN_INTERVAL_S)
        if t >= horizon_s:
            break
        steps.append(int(t / TRUTH_DT_S))
    return np.array(steps, dtype=np.int64), np.array(forces)


def containment(
    runs: int,
    seed: int = 0,
    *,
    force_n: float = 1.0,
    horizon_s: float = 1.0,
    dt_s: float = 0.005,
    speed_mps: float = 0.0,
    zoh: bool = False,
    bounds: TubeBounds | None = None,
    validated: bool = True,
    feedback: str = "closed",
    progress: bool = False,
) -> dict:
    """Fly ``runs`` seeded trajectories against the paper preset's tube (module doc); the
    record: counts, the tightest margins, the tube's size and status."""
    params = get_preset("paper")
    if bounds is None:
        bounds = TubeBounds.for_params(params, force_n=(force_n,) * 3)
    x0 = flight_state(params, speed_mps)
    t0 = time.perf_counter()
    tube = propagate_tube(
        x0, params, bounds, horizon_s, dt_s, validated=validated, feedback=feedback
    )
    tube_s = time.perf_counter() - t0
    if tube.n_valid < int(round(horizon_s / dt_s)):
        raise ValueError(
            f"the tube stops at {tube.n_valid * dt_s:.3f} s ({tube.status}) before "
            f"horizon_s = {horizon_s}: shorten the horizon or the bounds"
        )
    every = int(round(dt_s / TRUTH_DT_S))
    if abs(every * TRUTH_DT_S - dt_s) > 1e-12:
        raise ValueError(f"dt_s = {dt_s} must be a multiple of {TRUTH_DT_S} s")
    n_steps = int(round(horizon_s / TRUTH_DT_S))
    af, gains = shim_params_from_companion(params)
    P = af.as_array()
    G = gains.as_array()
    p = params.as_array()
    e_lo, e_hi = bounds.initial_box(p, x0)
    arrays = (
        tube.lo[:, :16].copy(),
        tube.hi[:, :16].copy(),
        tube.seg_lo[:, :16].copy(),
        tube.seg_hi[:, :16].copy(),
    )
    rng = np.random.default_rng(seed)
    margin = np.full(16, np.inf)
    rel = np.full(16, np.inf)
    rel_t = np.full(16, np.inf)
    violations = 0
    force = np.array(bounds.force_n, dtype=float)
    for r in range(runs):
        x_core = _sample_initial(rng, x0, e_lo, e_hi, corner=(r % 4 == 0))
        steps, forces = _sample_forces(rng, horizon_s, force)
        m, q, q_t = _fly(
            x_core * STATE_SIGNS, steps, forces, n_steps, P, G, zoh, every, STATE_SIGNS, arrays
        )
        if np.min(m) < 0.0:
            violations += 1
        np.minimum(margin, m, out=margin)
        np.minimum(rel, q, out=rel)
        np.minimum(rel_t, q_t, out=rel_t)
        if progress and (r + 1) % max(1, runs // 20) == 0:
            print(f"  {r + 1}/{runs} runs, {violations} violating", flush=True)
    half = tube.position_half_width_m()[-1]
    return {
        "runs": runs,
        "seed": seed,
        "pairing": "paper (shim parameters = companion's)",
        "integration": "zoh" if zoh else "stagewise RK4, 1 kHz",
        "force_n": list(bounds.force_n),
        "motor_fraction": bounds.motor_fraction,
        "horizon_s": horizon_s,
        "tube_dt_s": dt_s,
        "speed_mps": speed_mps,
        "validated": validated,
        "feedback": feedback,
        "samples_per_run": n_steps + 1,
        "violating_runs": violations,
        "tightest_margin": {
            name: round(float(np.min(margin[a:b])), 6) for name, (a, b) in GROUPS.items()
        },
        "tightest_margin_fraction_of_half_width": round(float(np.min(rel)), 4),
        "tightest_margin_fraction_at_T": {
            name: round(float(np.min(rel_t[a:b])), 4) for name, (a, b) in GROUPS.items()
        },
        "tube_position_half_width_at_T_m": [round(float(v), 4) for v in half],
        "tube_status": tube.status,
        "tube_wall_s": round(tube_s, 3),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m sitl_shim.harness.tube_containment", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--runs", type=int, default=10000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--force-n", type=float, default=1.0)
    ap.add_argument("--horizon-s", type=float, default=1.0)
    ap.add_argument("--dt-s", type=float, default=0.005)
    ap.add_argument("--speed-mps", type=float, default=0.0)
    ap.add_argument("--motor-fraction", type=float, default=None)
    ap.add_argument("--zoh", action="store_true", help="the shim's sampled-data runtime")
    ap.add_argument("--feedback", choices=("closed", "nominal"), default="closed")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    params = get_preset("paper")
    over = {"force_n": (args.force_n,) * 3}
    if args.motor_fraction is not None:
        over["motor_fraction"] = args.motor_fraction
    bounds = TubeBounds.for_params(params, **over)
    t0 = time.perf_counter()
    rec = containment(
        args.runs, args.seed, horizon_s=args.horizon_s, dt_s=args.dt_s,
        speed_mps=args.speed_mps, zoh=args.zoh, bounds=bounds, feedback=args.feedback,
        progress=not args.json,
    )  # fmt: skip
    rec["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(rec) if args.json else json.dumps(rec, indent=2))
    return 0 if rec["violating_runs"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
