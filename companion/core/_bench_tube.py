"""Private benchmark of the interval tube's propagation (``python -m
companion.core.interval_tube --bench``), in the style of ``_bench``.

Not a test: it measures wall time and returns numbers. One call is ``propagate_tube`` from
level flight at ``speed_mps`` with the preset's default bounds over ``horizon_s`` (where the
tube holds: it stops sooner from 5 m/s, see ``interval_tube``); the first call compiles (or
loads) the kernels and is not timed. Times are wall clock (``call_*``) and this thread's CPU time
(``call_cpu_p50_ms``: on a shared machine the wall time counts other processes too). Not
wired into ``make bench``: that would need the ``backstop bench`` CLI, which this change does
not touch.
"""

from __future__ import annotations

import time

import numpy as np


def bench_tube(
    repeats: int = 200,
    *,
    preset: str = "paper",
    horizon_s: float = 1.0,
    dt_s: float = 0.005,
    force_n: float = 1.0,
    speed_mps: float = 0.0,
) -> dict:
    """Time ``propagate_tube`` ``repeats`` times; p50 / p99 / max of the wall time per call
    (ms), the CPU time's p50, the steps per call and the tube's status."""
    from companion.core.interval_tube import TubeBounds, flight_state, propagate_tube
    from companion.core.params import get_preset

    params = get_preset(preset)
    bounds = TubeBounds.for_params(params, force_n=(force_n,) * 3)
    x0 = flight_state(params, speed_mps)
    status = {propagate_tube(x0, params, bounds, horizon_s, dt_s).status}  # compile / load
    wall = np.empty(repeats)
    cpu = np.empty(repeats)
    for i in range(repeats):
        c0 = time.thread_time()
        t0 = time.perf_counter()
        tube = propagate_tube(x0, params, bounds, horizon_s, dt_s)
        wall[i] = time.perf_counter() - t0
        cpu[i] = time.thread_time() - c0
        status.add(tube.status)
    ms = wall * 1e3
    return {
        "benchmark": "interval_tube_propagation",
        "preset": preset,
        "horizon_s": horizon_s,
        "dt_s": dt_s,
        "steps": int(round(horizon_s / dt_s)),
        "force_n": force_n,
        "speed_mps": speed_mps,
        "repeats": repeats,
        "call_p50_ms": round(float(np.percentile(ms, 50)), 2),
        "call_p99_ms": round(float(np.percentile(ms, 99)), 2),
        "call_max_ms": round(float(ms.max()), 2),
        "call_cpu_p50_ms": round(float(np.percentile(cpu * 1e3, 50)), 2),
        "status": sorted(status),
    }
