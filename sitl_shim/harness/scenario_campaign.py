"""The seeded scenario campaign: many :mod:`~sitl_shim.harness.scenarios` runs, one table.

Test harness; a benchmark, not a test (``tests/harness/test_campaign_px4_v116.py`` flies a
small one as a test). Run i of ``runs`` is type ``kinds[i % len(kinds)]`` (``mixed``: every
type of ``SCENARIOS`` in turn; or the types named) with seed ``seed + i``, and its command
(``scenario_commands``) and faults (``scenario_faults``) are drawn from that seed; its
record depends on (type, seed, options) alone, so a campaign is reproducible and any run can
be flown again (``--refly TYPE:SEED``). Every run is flown once per filter mode
(``modes``; today only "nominal", the default ``FilterConfig``), so the modes meet the
same runs.

Metrics per mode, per type (openings also split at 0.9 m), per command and overall, all
from the shim's ground truth over the guarded flight (the filter's own numbers are never
used):

- ``collisions``: runs whose body sphere touched the world (true clearance < 0 m);
- ``hard-margin violations``: runs whose true clearance went below the hard margin
  (``FilterConfig().hard_margin_m``, 0.2 m) at any 1 ms physics step;
- ``min clearance p0 / p1 / p50``: percentiles over runs of each run's minimum true
  clearance (linear interpolation: p1 of 500 runs lies between the 5th and 6th smallest);
- ``speed retention`` = mean flown speed / mean commanded speed, pooled over every guarded
  50 Hz step of every run in the row: sum |v_true| / sum |v_cmd|, with v_true the shim's
  true velocity and v_cmd the planner's command (before the filter). The paper's
  definition (DESIGN §6; 3.28 / 4.09 = 0.80 there); a run that the filter must stop (a
  narrow opening, a wall ahead) lowers it, as it should.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np

from sitl_shim.harness.scenario_commands import COMMANDS, command_plan
from sitl_shim.harness.scenario_faults import FAULTS, GUST_BOUND_N, fault_plan
from sitl_shim.harness.scenarios import (
    DEFAULT_PRESET,
    DEFAULT_SHIM_PAIRING,
    SCENARIOS,
    fly_scenario,
    mode_config,
    scenario,
    subtype,
)

__all__ = [
    "TIMING_FIELDS",
    "SchedulerError",
    "deterministic",
    "markdown_table",
    "markdown_tables",
    "parse_kinds",
    "run_scenarios",
    "summarize",
]

TIMING_FIELDS = ("step_us_p50", "step_us_p99", "wall_s")
"""A record's wall-clock measurements: everything else depends on (type, seed) alone."""


DASK_CONNECT_TIMEOUT_S = 30.0
"""How long the campaign waits for a Dask scheduler before it gives up with a clear error."""


class SchedulerError(RuntimeError):
    """The Dask scheduler given to the campaign cannot be reached or its address is invalid."""


def deterministic(record: dict) -> dict:
    """``record`` without its :data:`TIMING_FIELDS`: equal for equal (type, seed, options),
    wherever and however the run was flown."""
    return {k: v for k, v in record.items() if k not in TIMING_FIELDS}


Progress = Callable[[int, int, dict], None]
"""progress(runs done, runs in all, the record just finished)."""


def _fly_task(task: tuple) -> dict:
    kind, seed, options = task
    try:
        return fly_scenario(kind, seed, **options)
    except Exception as exc:  # a crashed run is reported, not lost
        rec = {**scenario(kind, seed), "mode": options.get("mode", "nominal")}
        return {**rec, "error": f"{type(exc).__name__}: {exc}"}


def parse_kinds(scenarios: str) -> tuple[str, ...]:
    """``"mixed"`` (every type of :data:`SCENARIOS`), one type, or a comma list of types (the
    order run i cycles through) -> the tuple of types."""
    if scenarios == "mixed":
        return SCENARIOS
    kinds = tuple(k.strip() for k in scenarios.split(",") if k.strip())
    if not kinds or any(k not in SCENARIOS for k in kinds):
        raise ValueError(
            f"scenarios {scenarios!r}: mixed, or one or more (comma list) of {', '.join(SCENARIOS)}"
        )
    return kinds


def _quantile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def summarize(records: list[dict]) -> dict:
    """Per-type rows (openings split at 0.9 m as well), per-command rows ("command at", ...,
    when the runs have more than one) and an ``overall`` row, over ``records`` of one mode."""
    ok = [r for r in records if "error" not in r]
    groups: dict[str, list[dict]] = {}
    for rec in ok:
        groups.setdefault(rec["scenario"], []).append(rec)
        sub = subtype(rec)
        if sub is not None:
            groups.setdefault(sub, []).append(rec)
    order = [k for k in SCENARIOS if k in groups]
    order += sorted(k for k in groups if k not in SCENARIOS)
    commands: dict[str, list[dict]] = {}
    for rec in ok:
        if "command" in rec:
            commands.setdefault(f"command {rec['command']['kind']}", []).append(rec)
    rows = {k: _row(groups[k]) for k in order}
    if len(commands) > 1:
        rows.update({k: _row(commands[k]) for k in sorted(commands)})
    rows["overall"] = _row(ok)
    return rows


def _row(rs: list[dict]) -> dict:
    clear = [r["min_clearance_m"] for r in rs if r["min_clearance_m"] is not None]
    steps = [r["steps"] for r in rs]
    true_sum = sum(r["mean_speed_mps"] * n for r, n in zip(rs, steps, strict=True))
    cmd_sum = sum(r["mean_commanded_speed_mps"] * n for r, n in zip(rs, steps, strict=True))
    worst = min(rs, key=lambda r: r["min_clearance_m"], default=None)
    return {
        "runs": len(rs),
        "collision_runs": sum(r["collision"] for r in rs),
        "violation_runs": sum(r["violation"] for r in rs),
        "violation_events": sum(r["violations"] for r in rs),
        "min_clearance_p0_m": _quantile(clear, 0),
        "min_clearance_p1_m": _quantile(clear, 1),
        "min_clearance_p50_m": _quantile(clear, 50),
        "speed_retention": (true_sum / cmd_sum) if cmd_sum > 0 else None,
        "mean_speed_mps": true_sum / max(sum(steps), 1),
        "mean_commanded_speed_mps": cmd_sum / max(sum(steps), 1),
        "worst": None if worst is None else f"{worst['scenario']}:{worst['seed']}",
    }


def markdown_tables(summaries: dict, hard_margin_m: float = 0.2) -> str:
    """One markdown table per filter mode (``summaries``: mode -> :func:`summarize`)."""
    return "\n\n".join(
        f"Filter mode **{mode}**:\n\n{markdown_table(summary, hard_margin_m)}"
        for mode, summary in summaries.items()
    )


def markdown_table(summary: dict, hard_margin_m: float = 0.2) -> str:
    """The summary as a markdown table (what the README shows)."""
    lines = [
        f"| scenario | runs | collisions (< 0 m) | hard-margin violations (< {hard_margin_m:g} m) "
        "| min clearance p0 / p1 / p50 (m) | speed retention | worst run |",
        "|---|---|---|---|---|---|---|",
    ]

    def f(v: float | None) -> str:
        return "—" if v is None else f"{v:.3f}"

    for name, row in summary.items():
        label = f"**{name}**" if name == "overall" else name
        lines.append(
            f"| {label} | {row['runs']} | {row['collision_runs']} | {row['violation_runs']} "
            f"| {f(row['min_clearance_p0_m'])} / {f(row['min_clearance_p1_m'])} / "
            f"{f(row['min_clearance_p50_m'])} | {f(row['speed_retention'])} "
            f"| {row['worst'] or '—'} |"
        )
    return "\n".join(lines)


def _load_average() -> float | None:
    """The machine's 1-minute load average (other jobs slow the campaign's wall time)."""
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def _single_threaded_children() -> None:
    """Each worker process owns one core: no BLAS/OpenMP/numba thread pools of its own."""
    for key in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ.setdefault(key, "1")


def _fly_on_dask(tasks: list[tuple], scheduler: str, progress: Progress | None) -> list[dict]:
    """Fly the tasks on the Dask distributed cluster at ``scheduler`` (its workers need this
    repository's packages), in any order; the records come back in run order."""
    from distributed import Client, as_completed

    records: list[dict | None] = [None] * len(tasks)
    try:
        client = Client(scheduler, timeout=DASK_CONNECT_TIMEOUT_S)
    except (OSError, ValueError, TypeError) as exc:
        raise SchedulerError(f"cannot use the Dask scheduler at {scheduler!r}: {exc}") from exc
    with client:
        # pure=False: every task is flown, never taken from a cache of an earlier result
        futures = client.map(_fly_task, tasks, pure=False)
        index = {fut.key: i for i, fut in enumerate(futures)}
        for done, fut in enumerate(as_completed(futures), start=1):
            i = index[fut.key]
            records[i] = fut.result()
            if progress is not None:
                progress(done, len(tasks), records[i])
    return [r for r in records if r is not None]


def _fly_all(
    tasks: list[tuple], workers: int, progress: Progress | None, scheduler: str | None = None
) -> list[dict]:
    if scheduler:
        return _fly_on_dask(tasks, scheduler, progress)
    records: list[dict | None] = [None] * len(tasks)
    if workers == 1:
        for i, task in enumerate(tasks):
            records[i] = _fly_task(task)
            if progress is not None:
                progress(i + 1, len(tasks), records[i])
        return [r for r in records if r is not None]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    _single_threaded_children()
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = {pool.submit(_fly_task, task): i for i, task in enumerate(tasks)}
        for done, fut in enumerate(as_completed(futures), start=1):
            records[futures[fut]] = fut.result()
            if progress is not None:
                progress(done, len(tasks), records[futures[fut]])
    return [r for r in records if r is not None]


def run_scenarios(
    scenarios: str = "mixed",
    runs: int = 20,
    seed: int = 0,
    *,
    workers: int = 1,
    shim_pairing: str = DEFAULT_SHIM_PAIRING,
    preset: str = DEFAULT_PRESET,
    true_scan_pose: bool = False,
    autopilot_integral: bool = True,
    cover_point_age: bool | None = None,
    progress: Progress | None = None,
    scheduler: str | None = None,
    modes: tuple[str, ...] = ("nominal",),
    commands: tuple[str, ...] = COMMANDS,
    faults: tuple[str, ...] = FAULTS,
    gust_bound_n: float = GUST_BOUND_N,
) -> dict:
    """``runs`` seeded runs of ``scenarios`` (:func:`parse_kinds`) for each filter mode of
    ``modes``, flown in order (``workers`` > 1: a process pool; ``scheduler``: the address of
    a Dask distributed scheduler, whose workers fly them instead; records keep the run order
    either way). ``commands`` / ``faults``: the command kinds each run's own is drawn from,
    and the faults on (``scenario_commands``, ``scenario_faults``). Returns the settings, the
    summary per mode, its markdown tables and every run's record."""
    from companion.core.filter_config import FilterConfig

    kinds = parse_kinds(scenarios)
    if not (1 <= int(runs) <= 100_000 and 1 <= int(workers) <= 256):
        raise ValueError(f"runs = {runs!r} in [1, 100000], workers = {workers!r} in [1, 256]")
    if not modes or len(set(modes)) != len(modes):
        raise ValueError(f"modes {modes!r}: one or more filter modes, each once")
    for mode in modes:
        mode_config(mode)  # a clear error before any run is flown
    command_plan(0, tuple(commands))  # likewise for the commands and the faults
    fault_plan(0, tuple(faults), gust_bound_n)
    base = {
        "shim_pairing": shim_pairing,
        "preset": preset,
        "true_scan_pose": true_scan_pose,
        "autopilot_integral": autopilot_integral,
        "cover_point_age": cover_point_age,
        "commands": tuple(commands),
        "faults": tuple(faults),
        "gust_bound_n": float(gust_bound_n),
    }
    tasks = [
        (kinds[i % len(kinds)], int(seed) + i, {**base, "mode": mode})
        for mode in modes
        for i in range(int(runs))
    ]
    load_start = _load_average()
    t0 = time.perf_counter()
    recs = _fly_all(tasks, int(workers), progress, scheduler)
    wall = time.perf_counter() - t0
    summary = {mode: summarize([r for r in recs if r["mode"] == mode]) for mode in modes}
    hard_margin = FilterConfig().hard_margin_m
    return {
        "benchmark": "scenario_campaign",
        "scenarios": scenarios,
        "modes": list(modes),
        "commands": list(commands),
        "faults": list(faults),
        "gust_bound_n": float(gust_bound_n),
        "runs": int(runs),
        "seed": int(seed),
        "workers": int(workers),
        "scheduler": scheduler or None,
        "shim_pairing": shim_pairing,
        "preset": preset,
        "scan_pose": "truth" if true_scan_pose else "estimate",
        "integral": "autopilot" if autopilot_integral else "prior",
        "cover_point_age": cover_point_age is not False,
        "hard_margin_m": hard_margin,
        "wall_s": round(wall, 1),
        "runs_per_s": round(len(recs) / wall, 4) if wall > 0 else None,
        "load_average_1min": {"start": load_start, "end": _load_average()},
        "sim_s": round(sum(r.get("duration_s", 0.0) for r in recs), 1),
        "errors": [r for r in recs if "error" in r],
        "summary": summary,
        "markdown": markdown_tables(summary, hard_margin),
        "records": recs,
    }
