"""``backstop bench``: benchmarks that print one JSON object (never timed tests).

Timings are wall-clock on whatever core the process runs on; pin it for a one-core figure,
e.g. ``taskset -c 0 backstop bench filter --json``.
"""

from __future__ import annotations

import json
import os
import platform


def _machine() -> dict:
    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus_allowed": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
    }


def run_bench(
    target: str, *, sizes: list[int], repeats: int, as_json: bool, presets: list[str] | None = None
) -> int:
    """Time the filter step per preset: by default the default preset (what users run) and
    the paper's, each with its recommended horizon and FilterConfig's defaults."""
    if target != "filter":
        raise ValueError(f"unknown bench target {target!r} (known: filter)")
    from companion.core._bench import bench_filter
    from companion.core.params import DEFAULT_PRESET, get_preset

    names = presets or [DEFAULT_PRESET, "paper"]
    for name in names:
        get_preset(name)  # a clear error before minutes of timing
    runs = [bench_filter(sizes=tuple(sizes), repeats=repeats, preset=name) for name in names]
    result = {"default_preset": DEFAULT_PRESET, "runs": runs, "machine": _machine()}
    if as_json:
        print(json.dumps(result))
        return 0
    for run in runs:
        print(
            f"filter step, preset {run['preset']}, horizon {run['horizon_s']} s, dt {run['dt_s']} s"
        )
        print(f"{'points':>8} {'p50 us':>8} {'p99 us':>8} {'build ms':>9}")
        for row in run["sizes"]:
            print(
                f"{row['points']:>8} {row['step_p50_us']:>8.1f} {row['step_p99_us']:>8.1f}"
                f" {row['build_ms']:>9.2f}"
            )
    return 0
