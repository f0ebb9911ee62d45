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
    target: str,
    *,
    sizes: list[int],
    repeats: int,
    as_json: bool,
    presets: list[str] | None = None,
    scenes: list[str] | None = None,
    memory_floor: bool = True,
) -> int:
    """Time the filter step per preset and scene: by default the default preset (what users
    run) and the paper's, each with its recommended horizon and FilterConfig's defaults, in
    both rooms of ``_bench.SCENES``; the clouds hold the remembered floor with its point ages
    unless ``memory_floor`` is False (``_bench.bench_cloud``)."""
    if target != "filter":
        raise ValueError(f"unknown bench target {target!r} (known: filter)")
    from companion.core._bench import SCENES, bench_filter
    from companion.core.params import DEFAULT_PRESET, get_preset

    names = presets or [DEFAULT_PRESET, "paper"]
    for name in names:
        get_preset(name)  # a clear error before minutes of timing
    rooms = scenes or list(SCENES)
    for room in rooms:
        if room not in SCENES:
            raise ValueError(f"unknown scene {room!r} (known: {', '.join(SCENES)})")
    runs = [
        bench_filter(
            sizes=tuple(sizes),
            repeats=repeats,
            preset=name,
            scene=room,
            memory_floor=memory_floor,
        )
        for name in names
        for room in rooms
    ]
    result = {"default_preset": DEFAULT_PRESET, "runs": runs, "machine": _machine()}
    if as_json:
        print(json.dumps(result))
        return 0
    for run in runs:
        print(
            f"filter step, preset {run['preset']}, scene {run['scene']}"
            f"{', remembered floor' if run['memory_floor'] else ''}, horizon"
            f" {run['horizon_s']} s, dt {run['dt_s']} s"
        )
        print(
            f"{'points':>8} {'aged':>6} {'p50 us':>8} {'p99 us':>8} {'build ms':>9} {'no plan':>8}"
        )
        for row in run["sizes"]:
            print(
                f"{row['points']:>8} {row['aged_points']:>6} {row['step_p50_us']:>8.1f}"
                f" {row['step_p99_us']:>8.1f}"
                f" {row['build_ms']:>9.2f} {row['least_unsafe_share']:>8.2f}"
            )
    return 0


def run_cave(
    *,
    world: str,
    seed: int,
    minutes: float,
    out_dir: str | None,
    as_json: bool,
    preset: str = "paper",
    shim_gains: str = "paper",
    quiet: bool = False,
    gust_n: float = 1.0,
    estimator: str = "px4-sih",
    max_wall_minutes: float | None = None,
) -> int:
    """``backstop bench cave``: the exploration benchmark (``sitl_shim.harness.cave_bench``;
    imported here, inside the command, so the guard's own modules never import the harness).
    Prints the figures beside the paper's, or one JSON object with ``--json``."""
    try:
        from sitl_shim.harness.cave_bench import format_report, run_cave_bench, stderr_progress
    except ImportError as exc:  # pragma: no cover - without the sim extra
        msg = f"backstop bench cave needs the simulator (pip install '.[sim]'): {exc}"
        raise SystemExit(msg) from None
    import sys

    report = run_cave_bench(
        world,
        seed,
        minutes,
        None if quiet else stderr_progress(),
        preset=preset,
        shim_gains=shim_gains,
        out_dir=out_dir,
        gust_n=gust_n,
        estimator=estimator,
        max_wall_s=None if max_wall_minutes is None else 60.0 * max_wall_minutes,
    )
    if not quiet:
        print(file=sys.stderr)
    report["machine"] = _machine()
    if as_json:
        print(json.dumps(report, default=float))
    else:
        print(format_report(report))
    return 0


def run_campaign(argv: list[str]) -> int:
    """``backstop bench campaign``: the randomized scenario campaign
    (``sitl_shim.harness.campaign.bench_main``, which parses ``argv``; imported here, inside
    the command, so the guard's own modules never import the harness)."""
    try:
        from sitl_shim.harness.campaign import bench_main
    except ImportError as exc:  # pragma: no cover - without the sim extra
        msg = f"backstop bench campaign needs the simulator (pip install '.[sim]'): {exc}"
        raise SystemExit(msg) from None
    return bench_main(argv)
