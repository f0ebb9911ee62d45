"""Campaigns against the shim's truth: seeded scenario runs, and exploration in the cave.

Test harness (imports the shim and the companion on purpose); a benchmark, not a test.

Scenario campaign (the in-process campaign against PX4 v1.16)::

    python -m sitl_shim.harness.campaign --scenarios mixed --runs 500 --seed 0 [--json]
                                         [--workers N] [--records FILE] [--true-scan-pose]
    python -m sitl_shim.harness.campaign --refly corridor:37 [--json]

Each run is one :func:`~sitl_shim.harness.closed_loop.run_closed_loop` flight (the shim's
truth physics, lidar and PX4-like autopilot; the companion's ``SafetyFilter`` in process on
the simulated clock), by default the shim's ``px4-v1.16`` pairing (PX4 v1.16's PID with its
integral, SIH drag, the ``px4-sih`` estimator the autopilot flies on) guarded by the companion
preset ``px4-v1.16`` (position-hold backup) with the default ``FilterConfig``. The planner
commands one constant velocity for the whole run. Scenario types (``SCENARIOS``; scenes from
``sitl_shim.worlds.scenes``, each turned to a random heading; speed 1-5 m/s; 8-12 s guarded):

- ``wall``: a wall approached 0-70 deg off its normal (head-on to mostly along it);
- ``corridor``: a roofed 1.5 m corridor flown along its axis (start up to 0.15 m off the
  centre line, command up to 5 deg off the axis);
- ``corner``: a concave corner (walls 60-120 deg apart) flown into, up to 15 deg off its
  bisector;
- ``opening``: a window or a slot in a wall, half of them narrower than the vehicle's
  0.5 m diameter plus twice the 0.2 m hard margin (0.5-0.9 m: it must not pass), half wider
  (0.9-1.6 m), approached up to 20 deg off the normal, the course up to 0.15 m off centre.

Obstacles are placed so that the vehicle, at its commanded speed towards them, reaches them
1.5-4.5 s after the start (corridor: its mouth is 3 m ahead). ``mixed`` cycles through the
four types: run i is type i mod 4 with seed ``--seed`` + i; a run's parameters and the
simulation (estimator, lidar noise) follow from (type, seed) alone, so ``--refly TYPE:SEED``
flies it again and prints what happened around its minimum clearance.

Metrics per type and overall, from the shim's truth over the guarded flight: runs inside the
0.2 m hard margin (true clearance of the 0.25 m body sphere < 0.2 m) and with collisions
(< 0), the per-run minimum clearance's p0 / p1 / p50, and speed retention (DESIGN §6: mean
true speed / mean commanded speed, pooled over every guarded step). The text output is a
markdown table; ``--json`` prints everything, including one record per run with its seed.

Cave campaign (``--scenarios cave``, the default)::

    python -m sitl_shim.harness.campaign --json [--seeds 0 1 2] [--duration-s 60]
                                         [--presets px4 paper px4-v1.16]

``--presets`` names model pairings (``demo.PAIRINGS``): the shim's vehicle and the companion
preset guarding it; ``px4`` and ``paper`` fly the same name on both sides, ``px4-v1.16`` the
shim's PX4 v1.16 position control and biased estimator against the companion's ``px4``.

Planner: :class:`LongestFreeRayPlanner`, an aggressive greedy explorer that sees only what
the companion sees (the filter's cloud snapshot). Every 0.2 s it casts 36 horizontal rays
through the cloud (a ray is blocked by any point within ``half_width_m`` of it in a slab
of +-0.6 m around the vehicle's height, or by the edge of the region to explore, here the
cave's bounding box) and heads at ``speed_mps`` (5 m/s, the paper's
planner) along the one that scores best: free length (capped), minus a penalty for cells
already visited, plus a bonus for keeping its heading. Vertically it steers to mid-way
between the floor and the ceiling points above and below it. It never slows for
obstacles: keeping the vehicle safe is the filter's job, which is what is measured.

Metrics (DESIGN §6): speed retention = mean true speed / mean planner-commanded speed
(paper: 3.28 / 4.09 = 0.80); min clearance, collisions and violations from the shim's
truth over the guarded flight.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable

import numpy as np

from sitl_shim.harness.closed_loop import ConstantVelocity, ned_to_core, run_closed_loop
from sitl_shim.harness.demo import PAIRINGS

__all__ = [
    "SCENARIOS",
    "LongestFreeRayPlanner",
    "fly_scenario",
    "main",
    "markdown_table",
    "refly",
    "run_campaign",
    "run_scenarios",
    "scenario",
    "summarize",
]


class LongestFreeRayPlanner:
    """Greedy "longest free ray" explorer on the companion's cloud (core frame, z up)."""

    def __init__(
        self,
        speed_mps: float = 5.0,
        n_rays: int = 36,
        half_width_m: float = 0.7,
        max_range_m: float = 12.0,
        replan_s: float = 0.2,
        cell_m: float = 2.0,
        visit_penalty_m: float = 3.0,
        heading_bonus_m: float = 2.0,
        bounds_core_m: tuple[tuple[float, float], tuple[float, float]] | None = None,
        initial_heading_rad: float | None = None,
    ) -> None:
        self.speed_mps = float(speed_mps)
        ang = np.arange(n_rays) * (2.0 * math.pi / n_rays)
        self.dirs = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        self.half_width_m = float(half_width_m)
        self.max_range_m = float(max_range_m)
        self.replan_s = float(replan_s)
        self.cell_m = float(cell_m)
        self.visit_penalty_m = float(visit_penalty_m)
        self.heading_bonus_m = float(heading_bonus_m)
        self._points = np.empty((0, 3))
        self._visits: dict[tuple[int, int], int] = {}
        self.bounds_core_m = bounds_core_m
        self._heading: np.ndarray | None = None
        if initial_heading_rad is not None:
            self._heading = np.array([math.cos(initial_heading_rad), math.sin(initial_heading_rad)])
        self._next_plan_s = -math.inf
        self._last_cell: tuple[int, int] | None = None
        self.replans = 0

    def observe(self, points_core: np.ndarray, stamp_s: float) -> None:
        self._points = points_core

    def _cell(self, xy: np.ndarray) -> tuple[int, int]:
        return (int(math.floor(xy[0] / self.cell_m)), int(math.floor(xy[1] / self.cell_m)))

    def _free_lengths(self, pos: np.ndarray) -> np.ndarray:
        pts = self._points
        if pts.shape[0] == 0:
            return np.full(len(self.dirs), self.max_range_m)
        rel = pts - pos
        keep = (np.abs(rel[:, 2]) < 0.6) & (np.abs(rel[:, 0]) < self.max_range_m)
        keep &= np.abs(rel[:, 1]) < self.max_range_m
        rel = rel[keep, 0:2]
        along = rel @ self.dirs.T  # (M, R)
        lateral = np.abs(rel[:, 0:1] * self.dirs[:, 1] - rel[:, 1:2] * self.dirs[:, 0])
        blocked = (along > 0.0) & (lateral < self.half_width_m)
        dist = np.where(blocked, along, self.max_range_m)
        free = dist.min(axis=0) if dist.shape[0] else np.full(len(self.dirs), self.max_range_m)
        if self.bounds_core_m is not None:
            # The region to explore: a ray ends where it leaves the box.
            for axis, (lo, hi) in enumerate(self.bounds_core_m):
                u = self.dirs[:, axis]
                with np.errstate(divide="ignore"):
                    t_hi = np.where(u > 1e-9, (hi - pos[axis]) / u, np.inf)
                    t_lo = np.where(u < -1e-9, (lo - pos[axis]) / u, np.inf)
                free = np.minimum(free, np.maximum(np.minimum(t_hi, t_lo), 0.0))
        return free

    def _vertical(self, pos: np.ndarray) -> float:
        pts = self._points
        if pts.shape[0] == 0:
            return 0.0
        rel = pts - pos
        column = rel[(rel[:, 0] ** 2 + rel[:, 1] ** 2) < 1.0]
        below = column[column[:, 2] < 0.0, 2]
        above = column[column[:, 2] > 0.0, 2]
        if below.size == 0 or above.size == 0:
            return 0.0
        mid = 0.5 * (below.max() + above.min())
        return float(np.clip(1.5 * mid, -1.0, 1.0))

    def __call__(self, t_s: float, x_core: np.ndarray):
        pos = np.asarray(x_core[0:3], dtype=np.float64)
        cell = self._cell(pos[0:2])
        if cell != self._last_cell:
            self._visits[cell] = self._visits.get(cell, 0) + 1
            self._last_cell = cell
        if t_s >= self._next_plan_s or self._heading is None:
            self._next_plan_s = t_s + self.replan_s
            free = self._free_lengths(pos)
            score = np.minimum(free, 10.0)
            for i, u in enumerate(self.dirs):
                end = pos[0:2] + u * min(float(free[i]), 6.0)
                score[i] -= self.visit_penalty_m * self._visits.get(self._cell(end), 0)
            if self._heading is not None:
                score += self.heading_bonus_m * (self.dirs @ self._heading)
            self._heading = self.dirs[int(np.argmax(score))].copy()
            self.replans += 1
        v = np.zeros(3)
        v[0:2] = self.speed_mps * self._heading
        v[2] = self._vertical(pos)
        return v, 0.0


def run_campaign(
    seeds=(0, 1, 2),
    presets=("px4", "paper"),
    duration_s: float = 60.0,
    world: str = "cave-small",
    *,
    true_motor_speeds: bool = False,
    matched: bool = False,
) -> dict:
    """One run per (pairing, seed): each of ``presets`` is a pairing of ``demo.PAIRINGS``
    (the companion preset and the shim vehicle it guards).

    ``true_motor_speeds``: a diagnostic, the filter gets the shim's motor speeds (the
    daemon only has kinematics and assumes hover speeds). ``matched``: a diagnostic, the
    shim flies the cross-checked paper pair (``crosscheck.comparable_shim_params`` of the
    paper gains, no drag) and the companion the identical model, so only what the
    filter cannot observe or model separates them; ``presets`` is then ignored.
    """
    from sitl_shim.harness import crosscheck as cc
    from sitl_shim.params import DEFAULT_AIRFRAME, PAPER_GAINS
    from sitl_shim.worlds import load_world

    runs = []
    if matched:
        presets = ("matched",)
    for preset in presets:
        for seed in seeds:
            w = load_world(world, seed=int(seed))
            size = w.info.get("size_m")
            # Core frame: x north in [0, N], y west in [-E, 0]; start heading = -yaw (NED).
            bounds = None if size is None else ((0.0, size[0]), (-size[1], 0.0))
            if matched:
                af, gains = cc.comparable_shim_params(DEFAULT_AIRFRAME, PAPER_GAINS)
                models = dict(
                    preset=cc.companion_params_from_shim(af, gains, name="matched"),
                    shim_gains=gains,
                    shim_airframe=af,
                )
            else:
                shim_pairing, companion_preset = PAIRINGS[preset]
                models = dict(preset=companion_preset, shim_gains=shim_pairing)
            t0 = time.perf_counter()
            r = run_closed_loop(
                w,
                LongestFreeRayPlanner(bounds_core_m=bounds, initial_heading_rad=-w.start_yaw_rad),
                duration_s=duration_s,
                seed=int(seed),
                true_motor_speeds=true_motor_speeds,
                **models,
            )
            r["wall_s"] = time.perf_counter() - t0
            r["pairing"] = preset  # px4-v1.16's companion preset is px4: keep which was run
            runs.append(r)
    summary = {}
    for preset in presets:
        rs = [r for r in runs if r["pairing"] == preset]
        ret = [r["speed_retention"] for r in rs if r["speed_retention"] is not None]
        clear = [r["min_clearance_m"] for r in rs if r["min_clearance_m"] is not None]
        summary[preset] = {
            "runs": len(rs),
            "speed_retention_mean": float(np.mean(ret)) if ret else None,
            "mean_speed_mps": float(np.mean([r["mean_speed_mps"] for r in rs])),
            "mean_commanded_speed_mps": float(np.mean([r["mean_commanded_speed_mps"] for r in rs])),
            "min_clearance_m": float(min(clear)) if clear else None,
            "collisions": int(sum(r["collisions"] for r in rs)),
            "violations": int(sum(r["violations"] for r in rs)),
            "distance_m": float(sum(r["distance_m"] for r in rs)),
            "step_us_p50": float(np.median([r["filter"]["step_us_p50"] for r in rs])),
            "step_us_p99": float(max(r["filter"]["step_us_p99"] for r in rs)),
        }
    keep = (
        "world", "pairing", "preset", "seed", "horizon_s", "duration_s", "distance_m",
        "mean_speed_mps", "mean_commanded_speed_mps", "speed_retention", "min_clearance_m",
        "collisions", "violations", "takeoff_min_clearance_m", "final_mode", "wall_s",
    )  # fmt: skip
    return {
        "benchmark": "cave_campaign",
        "world": world,
        "duration_s": duration_s,
        "planner": "longest_free_ray_5mps",
        "true_motor_speeds": bool(true_motor_speeds),
        "matched_models": bool(matched),
        "paper_speed_retention": round(3.28 / 4.09, 3),
        "summary": summary,
        "runs": [
            {**{k: r[k] for k in keep}, "filter": {k: v for k, v in r["filter"].items()}}
            for r in runs
        ],
    }


# ---------------------------------------------------------------------------------------------
# Scenario campaign

SCENARIOS = ("wall", "corridor", "corner", "opening")
"""The scenario types of ``--scenarios mixed``, in the order run i cycles through them."""

VEHICLE_DIAMETER_M = 0.5
HARD_MARGIN_M = 0.2
NARROW_OPENING_M = VEHICLE_DIAMETER_M + 2.0 * HARD_MARGIN_M
"""0.9 m: an opening narrower than this cannot be passed outside the hard margin."""

DEFAULT_SHIM_PAIRING = "px4-v1.16"
DEFAULT_PRESET = "px4-v1.16"
_SCAN_POSE_TRUTH = "truth"


def _reach_distance_m(rng: np.random.Generator, approach_speed_mps: float) -> float:
    """An obstacle distance the vehicle covers at ``approach_speed_mps`` in 1.5-4.5 s, plus
    1.5 m (never closer than 2 m to the start, where it takes off)."""
    return max(2.0, 1.5 + approach_speed_mps * float(rng.uniform(1.5, 4.5)))


def scenario(kind: str, seed: int) -> dict:
    """The parameters of run (``kind``, ``seed``): scene spec for ``load_world``, command,
    duration. Deterministic in (kind, seed)."""
    if kind not in SCENARIOS:
        raise ValueError(f"scenario {kind!r}: one of {', '.join(SCENARIOS)}")
    rng = np.random.default_rng([int(seed), SCENARIOS.index(kind), 0xCA4])
    speed = float(rng.uniform(1.0, 5.0))
    duration = float(rng.uniform(8.0, 12.0))
    yaw = float(rng.uniform(0.0, 360.0))
    params: dict[str, float | str]
    if kind == "wall":
        approach = float(rng.uniform(0.0, 70.0)) * float(rng.choice([-1.0, 1.0]))
        distance = _reach_distance_m(rng, speed * math.cos(math.radians(approach)))
        params = {"distance_m": distance, "yaw_deg": yaw, "approach_deg": approach}
    elif kind == "corridor":
        params = {
            "yaw_deg": yaw,
            "approach_deg": float(rng.uniform(-5.0, 5.0)),
            "offset_m": float(rng.uniform(-0.15, 0.15)),
        }
    elif kind == "corner":
        params = {
            "distance_m": _reach_distance_m(rng, speed),
            "yaw_deg": yaw,
            "opening_deg": float(rng.uniform(60.0, 120.0)),
            "approach_deg": float(rng.uniform(-15.0, 15.0)),
        }
    else:
        narrow = bool(rng.uniform() < 0.5)
        width = float(rng.uniform(0.5, NARROW_OPENING_M) if narrow else rng.uniform(0.9, 1.6))
        approach = float(rng.uniform(-20.0, 20.0))
        params = {
            "distance_m": _reach_distance_m(rng, speed * math.cos(math.radians(approach))),
            "yaw_deg": yaw,
            "width_m": width,
            "kind": "window" if rng.uniform() < 0.5 else "slot",
            "approach_deg": approach,
            "offset_m": float(rng.uniform(-0.15, 0.15)),
        }
    rounded = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in params.items()}
    spec = f"scene-{kind}:" + ",".join(f"{k}={v}" for k, v in rounded.items())
    return {
        "scenario": kind,
        "seed": int(seed),
        "world": spec,
        "params": rounded,
        "speed_mps": round(speed, 4),
        "duration_s": round(duration, 3),
    }


def _subtype(record: dict) -> str | None:
    if record["scenario"] != "opening":
        return None
    narrow = record["params"]["width_m"] < NARROW_OPENING_M
    return f"opening < {NARROW_OPENING_M:g} m" if narrow else f"opening >= {NARROW_OPENING_M:g} m"


def fly_scenario(
    kind: str,
    seed: int,
    *,
    shim_pairing: str = DEFAULT_SHIM_PAIRING,
    preset: str = DEFAULT_PRESET,
    true_scan_pose: bool = False,
    record_trace: bool = False,
) -> dict:
    """Fly run (``kind``, ``seed``) once; return its record (and the raw result's trace under
    ``trace`` when ``record_trace``)."""
    from companion.core.filter_config import FilterConfig
    from sitl_shim.worlds import load_world

    sc = scenario(kind, seed)
    world = load_world(sc["world"])
    direction_core = ned_to_core(world.info["approach_dir_ned"])
    command = direction_core * sc["speed_mps"]
    cfg = FilterConfig()
    t0 = time.perf_counter()
    r = run_closed_loop(
        world,
        ConstantVelocity(command.tolist()),
        duration_s=sc["duration_s"],
        preset=preset,
        shim_gains=shim_pairing,
        filter_config=cfg,
        seed=int(seed),
        true_scan_pose=true_scan_pose,
        record_trace=record_trace,
    )
    wall = time.perf_counter() - t0
    truth = r["truth"]
    t_min = truth.get("min_clearance_t_s")
    record = {
        **sc,
        "shim_pairing": shim_pairing,
        "preset": preset,
        "scan_pose": r["scan_pose"],
        "horizon_s": r["horizon_s"],
        "tube": {
            "estimate_position_error_m": cfg.estimate_position_error_m,
            "estimate_velocity_bias_mps": cfg.estimate_velocity_bias_mps,
        },
        "command_core_mps": [round(float(v), 4) for v in command],
        "min_clearance_m": r["min_clearance_m"],
        "min_clearance_t_s": None if t_min is None else round(t_min - r["t_start_s"], 3),
        "min_clearance_position_ned": truth.get("min_clearance_position_ned"),
        "violation": bool(r["violations"] > 0),
        "collision": bool(r["collisions"] > 0),
        "violations": r["violations"],
        "collisions": r["collisions"],
        "time_in_violation_s": truth.get("time_in_violation_s"),
        "distance_m": r["distance_m"],
        "mean_speed_mps": r["mean_speed_mps"],
        "mean_commanded_speed_mps": r["mean_commanded_speed_mps"],
        "speed_retention": r["speed_retention"],
        "steps": r["filter"]["steps"],
        "interventions": r["filter"]["interventions"],
        "holds_sent": r["filter"]["holds_sent"],
        "setpoints_rejected": r["setpoints_rejected"],
        "reasons": r["filter"]["reasons"],
        "step_us_p50": r["filter"]["step_us_p50"],
        "step_us_p99": r["filter"]["step_us_p99"],
        "takeoff_min_clearance_m": r["takeoff_min_clearance_m"],
        "final_mode": r["final_mode"],
        "offboard_at_end": r["offboard_at_end"],
        "wall_s": round(wall, 2),
        "refly": f"python -m sitl_shim.harness.campaign --refly {kind}:{int(seed)}"
        + (" --true-scan-pose" if true_scan_pose else ""),
    }
    if record_trace:
        record["trace"] = r["trace"]
        record["t_start_s"] = r["t_start_s"]
    return record


def _fly_task(task: tuple) -> dict:
    kind, seed, options = task
    try:
        return fly_scenario(kind, seed, **options)
    except Exception as exc:  # a crashed run is reported, not lost
        return {**scenario(kind, seed), "error": f"{type(exc).__name__}: {exc}"}


def _quantile(values: list[float], q: float) -> float | None:
    # np.percentile's default (linear): p1 of 125 runs lies between the two smallest.
    return float(np.percentile(values, q)) if values else None


def summarize(records: list[dict]) -> dict:
    """Per-type rows (openings split at 0.9 m as well) and an ``overall`` row."""
    groups: dict[str, list[dict]] = {}
    for rec in records:
        if "error" in rec:
            continue
        groups.setdefault(rec["scenario"], []).append(rec)
        sub = _subtype(rec)
        if sub is not None:
            groups.setdefault(sub, []).append(rec)
    order = [k for k in SCENARIOS if k in groups]
    order += sorted(k for k in groups if k not in SCENARIOS)
    rows = {k: _row(groups[k]) for k in order}
    rows["overall"] = _row([r for r in records if "error" not in r])
    return rows


def _row(rs: list[dict]) -> dict:
    clear = [r["min_clearance_m"] for r in rs if r["min_clearance_m"] is not None]
    steps = [r["steps"] for r in rs]
    true_sum = sum(r["mean_speed_mps"] * n for r, n in zip(rs, steps, strict=True))
    cmd_sum = sum(r["mean_commanded_speed_mps"] * n for r, n in zip(rs, steps, strict=True))
    worst = min(rs, key=lambda r: r["min_clearance_m"], default=None)
    return {
        "runs": len(rs),
        "violation_runs": sum(r["violation"] for r in rs),
        "collision_runs": sum(r["collision"] for r in rs),
        "violation_events": sum(r["violations"] for r in rs),
        "min_clearance_p0_m": _quantile(clear, 0),
        "min_clearance_p1_m": _quantile(clear, 1),
        "min_clearance_p50_m": _quantile(clear, 50),
        "speed_retention": (true_sum / cmd_sum) if cmd_sum > 0 else None,
        "mean_speed_mps": true_sum / max(sum(steps), 1),
        "mean_commanded_speed_mps": cmd_sum / max(sum(steps), 1),
        "worst": None if worst is None else f"{worst['scenario']}:{worst['seed']}",
    }


def markdown_table(summary: dict) -> str:
    """The summary as a markdown table (what the README shows)."""
    lines = [
        "| scenario | runs | inside hard margin (< 0.2 m) | collisions (< 0 m) "
        "| min clearance p0 / p1 / p50 m | speed retention | worst run |",
        "|---|---|---|---|---|---|---|",
    ]

    def f(v: float | None) -> str:
        return "—" if v is None else f"{v:.3f}"

    for name, row in summary.items():
        label = f"**{name}**" if name == "overall" else name
        lines.append(
            f"| {label} | {row['runs']} | {row['violation_runs']} | {row['collision_runs']} "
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


def run_scenarios(
    scenarios: str = "mixed",
    runs: int = 20,
    seed: int = 0,
    *,
    workers: int = 1,
    shim_pairing: str = DEFAULT_SHIM_PAIRING,
    preset: str = DEFAULT_PRESET,
    true_scan_pose: bool = False,
    progress: Callable[[int, int, dict], None] | None = None,
) -> dict:
    """``runs`` seeded runs of ``scenarios`` ("mixed" or one of :data:`SCENARIOS`): run i is
    type ``SCENARIOS[i % 4]`` (or the one type) with seed ``seed + i``. ``workers`` > 1 flies
    them in a process pool. Returns the summary, a markdown table and every run's record."""
    kinds = SCENARIOS if scenarios == "mixed" else (scenarios,)
    for k in kinds:
        if k not in SCENARIOS:
            raise ValueError(f"scenarios {scenarios!r}: mixed or one of {', '.join(SCENARIOS)}")
    if not 1 <= int(runs) <= 100_000 or not 1 <= int(workers) <= 256:
        raise ValueError(f"runs = {runs!r} in [1, 100000], workers = {workers!r} in [1, 256]")
    options = {"shim_pairing": shim_pairing, "preset": preset, "true_scan_pose": true_scan_pose}
    tasks = [(kinds[i % len(kinds)], int(seed) + i, options) for i in range(int(runs))]
    load_start = _load_average()
    t0 = time.perf_counter()
    records: list[dict | None] = [None] * len(tasks)
    if workers == 1:
        for i, task in enumerate(tasks):
            records[i] = _fly_task(task)
            if progress is not None:
                progress(i + 1, len(tasks), records[i])
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        _single_threaded_children()
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=int(workers), mp_context=ctx) as pool:
            futures = {pool.submit(_fly_task, task): i for i, task in enumerate(tasks)}
            for done, fut in enumerate(as_completed(futures), start=1):
                records[futures[fut]] = fut.result()
                if progress is not None:
                    progress(done, len(tasks), records[futures[fut]])
    wall = time.perf_counter() - t0
    recs = [r for r in records if r is not None]
    summary = summarize(recs)
    return {
        "benchmark": "scenario_campaign",
        "scenarios": scenarios,
        "runs": len(recs),
        "seed": int(seed),
        "workers": int(workers),
        "shim_pairing": shim_pairing,
        "preset": preset,
        "scan_pose": _SCAN_POSE_TRUTH if true_scan_pose else "estimate",
        "hard_margin_m": HARD_MARGIN_M,
        "wall_s": round(wall, 1),
        "runs_per_s": round(len(recs) / wall, 4) if wall > 0 else None,
        "load_average_1min": {"start": load_start, "end": _load_average()},
        "sim_s": round(sum(r.get("duration_s", 0.0) for r in recs), 1),
        "errors": [r for r in recs if "error" in r],
        "summary": summary,
        "markdown": markdown_table(summary),
        "records": recs,
    }


_WINDOW_BEFORE_S = 3.0
_WINDOW_AFTER_S = 0.6
_WINDOW_EVERY_S = 0.1


def refly(kind: str, seed: int, **options) -> dict:
    """Fly (``kind``, ``seed``) again with a trace and describe it: the record, the first
    backup, how often a hold was released, and the steps from 3 s before to 0.6 s after the
    minimum true clearance (true and estimated state, clearance, reason, commit, the sent
    velocity or hold, h, and the autopilot's true velocity integral beside the filter's
    prior for it, drag x estimated velocity)."""
    from companion.core.params import get_preset

    rec = fly_scenario(kind, seed, record_trace=True, **options)
    tr = rec.pop("trace")
    t_start = rec.pop("t_start_s")
    t = np.asarray(tr["t_s"]) - t_start
    mp = get_preset(rec["preset"])
    drag_per_mass = mp.airframe.drag_coeff_kgps / mp.airframe.mass_kg
    reasons = list(tr["reason"])
    holding = [bool(np.all(np.isfinite(h))) for h in tr["hold"]]
    releases = sum(1 for a, b in zip(holding, holding[1:], strict=False) if a and not b)
    backup = [i for i, r in enumerate(reasons) if r.startswith("backup")]
    t_min = rec["min_clearance_t_s"]
    steps = []
    if t_min is not None and len(t):
        every = max(1, int(round(_WINDOW_EVERY_S / 0.02)))
        lo = np.searchsorted(t, t_min - _WINDOW_BEFORE_S)
        hi = np.searchsorted(t, t_min + _WINDOW_AFTER_S)
        for i in range(int(lo), int(hi), every):

            def v(name: str, i: int = i) -> list[float]:
                return [round(float(x), 3) for x in tr[name][i]]

            steps.append(
                {
                    "t_s": round(float(t[i]), 2),
                    "clearance_m": round(float(tr["clearance_m"][i]), 3),
                    "pos": v("pos"),
                    "est_pos": v("est_pos"),
                    "vel": v("vel"),
                    "est_vel": v("est_vel"),
                    "reason": reasons[i],
                    "commit": tr["commit"][i],
                    "v_safe": v("v_safe"),
                    "hold": v("hold") if holding[i] else None,
                    "h_T_m": round(float(tr["h_T_m"][i]), 3),
                    "h_commit_m": round(float(tr["h_commit_m"][i]), 3),
                    "integral_true": v("integral_true"),
                    "integral_prior": [
                        round(drag_per_mass * float(tr["est_vel"][i][0]), 3),
                        round(drag_per_mass * float(tr["est_vel"][i][1]), 3),
                        0.0,
                    ],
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


def _format_refly(out: dict) -> str:
    rec = out["record"]
    lines = [
        f"{rec['scenario']}:{rec['seed']}  world {rec['world']}",
        f"  command {rec['command_core_mps']} m/s (core) for {rec['duration_s']} s; "
        f"min clearance {rec['min_clearance_m']:.3f} m at t = {rec['min_clearance_t_s']} s, "
        f"NED {rec['min_clearance_position_ned']}",
        f"  violation {rec['violation']}, collision {rec['collision']}, retention "
        f"{rec['speed_retention']}, reasons {rec['reasons']}",
        f"  first backup at {out['first_backup_t_s']} s, {out['hold_steps']} hold steps, "
        f"{out['hold_releases']} hold releases; tube {rec['tube']}",
        "  t_s   clear  pos (true, core)         est_pos                 vel (true)"
        "              est_vel                 reason / commit / sent",
    ]
    for s in out["window"]:
        sent = f"hold {s['hold']}" if s["hold"] is not None else f"v {s['v_safe']}"
        lines.append(
            f"  {s['t_s']:5.2f} {s['clearance_m']:6.3f} {s['pos']} {s['est_pos']} {s['vel']} "
            f"{s['est_vel']} {s['reason']} / {s['commit']} / {sent} hT {s['h_T_m']} "
            f"int {s['integral_true'][:2]} prior {s['integral_prior'][:2]}"
        )
    return "\n".join(lines)


def _parse_refly(text: str) -> tuple[str, int]:
    kind, sep, seed = text.partition(":")
    if not sep or kind not in SCENARIOS:
        raise argparse.ArgumentTypeError(f"--refly {text!r}: TYPE:SEED, TYPE one of {SCENARIOS}")
    try:
        return kind, int(seed)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--refly {text!r}: the seed must be an integer") from None


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m sitl_shim.harness.campaign",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    ap.add_argument(
        "--scenarios",
        default="cave",
        choices=("cave", "mixed", *SCENARIOS),
        help="cave: the exploration campaign; mixed or one type: the scenario campaign",
    )
    ap.add_argument("--runs", type=int, default=20, help="scenario campaign: number of runs")
    ap.add_argument("--seed", type=int, default=0, help="scenario campaign: run i has seed+i")
    ap.add_argument("--workers", type=int, default=1, help="scenario campaign: processes")
    ap.add_argument("--records", metavar="FILE", help="scenario campaign: JSON lines per run")
    ap.add_argument(
        "--refly", type=_parse_refly, metavar="TYPE:SEED", help="fly one scenario run again"
    )
    ap.add_argument("--shim-pairing", default=DEFAULT_SHIM_PAIRING, help="scenario campaign")
    ap.add_argument("--preset", default=DEFAULT_PRESET, help="scenario campaign: companion")
    ap.add_argument(
        "--true-scan-pose",
        action="store_true",
        help="diagnostic: transform scans with the true pose (the daemon has the estimate)",
    )
    ap.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="cave campaign")
    ap.add_argument(
        "--presets", nargs="+", default=["px4", "paper"], choices=sorted(PAIRINGS), help="cave"
    )
    ap.add_argument("--duration-s", type=float, default=60.0, help="cave campaign")
    ap.add_argument("--world", default="cave-small", help="cave campaign")
    ap.add_argument(
        "--true-motor-speeds",
        action="store_true",
        help="diagnostic: give the filter the true motor speeds (the daemon cannot)",
    )
    ap.add_argument(
        "--matched",
        action="store_true",
        help="diagnostic: the shim and the companion fly the identical (cross-checked) model",
    )
    args = ap.parse_args(argv)
    if args.refly is not None:
        kind, seed = args.refly
        out = refly(
            kind,
            seed,
            shim_pairing=args.shim_pairing,
            preset=args.preset,
            true_scan_pose=args.true_scan_pose,
        )
        if args.json:
            json.dump(_jsonable(out), sys.stdout, indent=2)
            sys.stdout.write("\n")
        else:
            print(_format_refly(out))
        return 0
    if args.scenarios != "cave":
        return _main_scenarios(args)
    out = run_campaign(
        tuple(args.seeds),
        tuple(args.presets),
        args.duration_s,
        args.world,
        true_motor_speeds=args.true_motor_speeds,
        matched=args.matched,
    )
    if args.json:
        json.dump(out, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        for preset, s in out["summary"].items():
            print(
                f"{preset}: retention {s['speed_retention_mean']:.2f}, min clearance "
                f"{s['min_clearance_m']:.3f} m, collisions {s['collisions']}, "
                f"violations {s['violations']}, distance {s['distance_m']:.0f} m"
            )
    return 0


def _main_scenarios(args) -> int:
    def progress(done: int, total: int, rec: dict) -> None:
        if args.quiet:
            return
        if "error" in rec:
            text = rec["error"]
        else:
            text = f"min clearance {rec['min_clearance_m']:.3f} m" + (
                " VIOLATION" if rec["violation"] else ""
            )
        print(f"[{done}/{total}] {rec['scenario']}:{rec['seed']} {text}", file=sys.stderr)

    out = run_scenarios(
        args.scenarios,
        args.runs,
        args.seed,
        workers=args.workers,
        shim_pairing=args.shim_pairing,
        preset=args.preset,
        true_scan_pose=args.true_scan_pose,
        progress=progress,
    )
    if args.records:
        with open(args.records, "w", encoding="utf-8") as fh:
            for rec in out["records"]:
                fh.write(json.dumps(_jsonable(rec)) + "\n")
    if args.json:
        json.dump(_jsonable(out), sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(
            f"{out['runs']} runs ({args.scenarios}, seeds {args.seed}-"
            f"{args.seed + out['runs'] - 1}),"
            f" shim {out['shim_pairing']} / preset {out['preset']}, scan pose "
            f"{out['scan_pose']}: {out['wall_s']:.0f} s wall on {out['workers']} worker(s), "
            f"{out['runs_per_s']:.3f} runs/s, {out['sim_s']:.0f} s guarded flight\n"
        )
        print(out["markdown"])
        bad = [r for r in out["records"] if r.get("violation")]
        if bad:
            print(
                "\ninside the hard margin: " + " ".join(f"{r['scenario']}:{r['seed']}" for r in bad)
            )
        for rec in out["errors"]:
            print(f"error {rec['scenario']}:{rec['seed']}: {rec['error']}")
    return 1 if out["errors"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
