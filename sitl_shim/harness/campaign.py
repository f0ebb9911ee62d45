"""Campaigns against the shim's truth: seeded scenario runs, and exploration in the cave.

Test harness (imports the shim and the companion on purpose); a benchmark, not a test.

Scenario campaign (``sitl_shim.harness.scenarios``, ``sitl_shim.harness.scenario_campaign``;
also ``backstop bench campaign``, the same options with ``--scenarios mixed`` by default):
seeded in-process closed-loop runs of the shim's ``px4-v1.16`` pairing (truth physics, lidar,
the px4-sih estimator, PX4 v1.16's loop) guarded by the companion's filter with the
``px4-v1.16`` preset and the default ``FilterConfig``: walls at random angles (towards and
along), 1.5 m corridors, corners, windows and slots, cave stretches, pillar fields, 4 cm
poles, overhangs, low beams, speeds 1-5 m/s; commands at the obstacle, along it, or a pilot
with stick noise (``scenario_commands``); gusts, the estimator, lidar noise and dropout and
latency spikes on the command link (``scenario_faults``)::

    python -m sitl_shim.harness.campaign --scenarios mixed --runs 500 [--seed S] [--workers N]
                                         [--scheduler ADDRESS] [--json [PATH]] [--out DIR]
                                         [--modes nominal] [--commands all] [--faults all]
                                         [--gust-bound-n 1] [--records FILE] [--quiet]
    python -m sitl_shim.harness.campaign --refly corridor:37 [--json]

prints a markdown table per filter mode (runs, collisions, hard-margin violations, min
clearance p0 / p1 / p50, speed retention = mean flown speed / mean commanded speed;
definitions in ``scenario_campaign``), a progress bar on stderr (``campaign_report``), and
with ``--json`` everything, including one record per run (to PATH, or stdout without one);
``--out DIR`` writes the plots (the clearance distribution, retention against clearance) and
the JSON there; ``--records`` writes the records as JSON lines. ``--scenarios`` also takes a
comma list of types (the cycle order): ``--scenarios wall,corridor,corner,opening --commands
at --faults estimator`` is the campaign as it was before the new types, commands and faults.
``--scheduler ADDRESS`` flies the runs on a Dask distributed cluster (e.g.
``tcp://10.0.0.5:8786``; its workers need this repository's packages) instead of a local
process pool: the records are the same, apart from their wall-clock fields. The filter gets the
autopilot's velocity integral (the shim exposes it); ``--integral-prior`` leaves it unknown
(the filter's prior, as the daemon today). Diagnostic: ``--true-scan-pose`` (place scans with
the true pose). Exit status 1 if a run crashed.

Cave campaign (``--scenarios cave``, the default)::

    python -m sitl_shim.harness.campaign --json [--seeds 0 1 2] [--duration-s 60]
                                         [--presets px4-v1.16 paper]

``--presets`` names model pairings (``demo.PAIRINGS``): the shim's vehicle and the companion
preset guarding it (``px4-v1.16``: the shim's PX4 v1.16 position control and biased estimator
against the companion's ``px4-v1.16`` preset).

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
import sys
import time
from pathlib import Path

import numpy as np

from sitl_shim.harness.closed_loop import run_closed_loop
from sitl_shim.harness.demo import PAIRINGS

__all__ = ["LongestFreeRayPlanner", "main", "run_campaign"]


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
    presets=("px4-v1.16", "paper"),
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
            r["pairing"] = preset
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


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _dump_json(obj, path: str) -> None:
    """JSON to ``path`` ("-": stdout)."""
    if path == "-":
        json.dump(_jsonable(obj), sys.stdout, indent=2)
        sys.stdout.write("\n")
        return
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(_jsonable(obj), fh, indent=2)
        fh.write("\n")


def _argument_type(parse):
    """An argparse type from a parser that raises ValueError with a clear message."""

    def convert(text: str):
        try:
            return parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    convert.__name__ = parse.__name__
    return convert


def _count(low: int, high: int):
    def count(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise ValueError(f"{text!r} is not an integer") from None
        if not low <= n <= high:
            raise ValueError(f"{n} is outside [{low}, {high}]")
        return n

    return _argument_type(count)


def _modes(text: str) -> tuple[str, ...]:
    from sitl_shim.harness.scenarios import mode_config

    modes = tuple(m.strip() for m in text.split(",") if m.strip())
    if not modes or len(set(modes)) != len(modes):
        raise ValueError(f"modes {text!r}: a comma list of filter modes, each once")
    for mode in modes:
        mode_config(mode)
    return modes


def _scenario_kinds(text: str) -> str:
    from sitl_shim.harness.scenario_campaign import parse_kinds

    parse_kinds(text)
    return text


def _gust_bound(text: str) -> float:
    from sitl_shim.harness.scenario_faults import fault_plan

    value = float(text)
    fault_plan(0, ("gust",), value)
    return value


def _add_scenario_options(ap: argparse.ArgumentParser) -> None:
    """The scenario campaign's options (``python -m sitl_shim.harness.campaign`` and
    ``backstop bench campaign``)."""
    from sitl_shim.harness.scenario_commands import parse_commands
    from sitl_shim.harness.scenario_faults import parse_faults
    from sitl_shim.harness.scenario_refly import parse_refly
    from sitl_shim.harness.scenarios import DEFAULT_PRESET, DEFAULT_SHIM_PAIRING

    ap.add_argument(
        "--json",
        nargs="?",
        const="-",
        metavar="PATH",
        help="write the result as JSON to PATH (no PATH: stdout instead of the table)",
    )
    ap.add_argument("--runs", type=_count(1, 100_000), default=20, help="runs per filter mode")
    ap.add_argument("--seed", type=int, default=0, help="run i has seed+i")
    ap.add_argument("--workers", type=_count(1, 256), default=1, help="local processes")
    ap.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="fly on the Dask distributed cluster at this scheduler address",
    )
    ap.add_argument(
        "--modes",
        type=_argument_type(_modes),
        default=("nominal",),
        help="comma list of filter modes, each flying every run: nominal (the default "
        "FilterConfig), observed (the same with filter.escape_within_observed on)",
    )
    ap.add_argument(
        "--commands",
        type=_argument_type(parse_commands),
        default="all",
        help="all, or a comma list of at, along, pilot: the kinds each run's command is drawn from",
    )
    ap.add_argument(
        "--faults",
        type=_argument_type(parse_faults),
        default="all",
        help="all, none, or a comma list of gust, estimator, lidar, latency",
    )
    ap.add_argument(
        "--gust-bound-n",
        type=_argument_type(_gust_bound),
        default=1.0,
        help="the gusts' force bound, N (the paper's 1 N)",
    )
    ap.add_argument("--out", metavar="DIR", help="write the plots and campaign.json here")
    ap.add_argument("--records", metavar="FILE", help="the records as JSON lines")
    ap.add_argument(
        "--refly", type=parse_refly, metavar="TYPE:SEED", help="fly one scenario run again"
    )
    ap.add_argument("--shim-pairing", default=DEFAULT_SHIM_PAIRING, help="the shim's vehicle")
    ap.add_argument("--preset", default=DEFAULT_PRESET, help="the companion's model preset")
    ap.add_argument(
        "--true-scan-pose",
        action="store_true",
        help="diagnostic: transform scans with the true pose (the daemon has the estimate)",
    )
    ap.add_argument(
        "--integral-prior",
        action="store_true",
        help="leave PX4's velocity integral unknown (the filter's prior, what the daemon "
        "sends today) instead of the shim autopilot's",
    )
    ap.add_argument(
        "--no-cover-point-age",
        action="store_true",
        help="diagnostic: the filter's estimate_cover_point_age off (the memory's out-of-view "
        "points do not grow the estimator tube by their own age)",
    )
    ap.add_argument("--quiet", action="store_true", help="no progress bar on stderr")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m sitl_shim.harness.campaign",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument(
        "--scenarios",
        default="cave",
        type=_argument_type(lambda t: t if t == "cave" else _scenario_kinds(t)),
        help="cave: the exploration campaign; mixed, a type or a comma list of types: the "
        "scenario campaign",
    )
    _add_scenario_options(ap)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="cave campaign")
    ap.add_argument(
        "--presets",
        nargs="+",
        default=["px4-v1.16", "paper"],
        choices=sorted(PAIRINGS),
        help="cave",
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
    return ap


def bench_main(argv: list[str] | None = None) -> int:
    """``backstop bench campaign``: the scenario campaign alone (mixed types by default)."""
    from sitl_shim.harness.scenarios import SCENARIOS

    ap = argparse.ArgumentParser(
        prog="backstop bench campaign",
        description="The randomized scenario campaign: seeded closed-loop runs of the shim's "
        f"truth physics and lidar ({', '.join(SCENARIOS)}; commands at, along and a "
        "stick-noise pilot; gusts, the estimator, lidar noise and dropout, latency spikes) "
        "with the companion's filter in process. Prints a table per filter mode.",
    )
    ap.add_argument(
        "--scenarios",
        default="mixed",
        type=_argument_type(_scenario_kinds),
        help="mixed (every type in turn), a type, or a comma list of types",
    )
    _add_scenario_options(ap)
    args = ap.parse_args(argv)
    return _run_scenario_args(args)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.scenarios != "cave" or args.refly is not None:
        return _run_scenario_args(args)
    out = run_campaign(
        tuple(args.seeds),
        tuple(args.presets),
        args.duration_s,
        args.world,
        true_motor_speeds=args.true_motor_speeds,
        matched=args.matched,
    )
    if args.json is not None:
        _dump_json(out, args.json)
    if args.json != "-":
        for preset, s in out["summary"].items():
            print(
                f"{preset}: retention {s['speed_retention_mean']:.2f}, min clearance "
                f"{s['min_clearance_m']:.3f} m, collisions {s['collisions']}, "
                f"violations {s['violations']}, distance {s['distance_m']:.0f} m"
            )
    return 0


def _run_scenario_args(args) -> int:
    """A scenario campaign (or ``--refly``) from parsed options."""
    options = {
        "shim_pairing": args.shim_pairing,
        "preset": args.preset,
        "true_scan_pose": args.true_scan_pose,
        "autopilot_integral": not args.integral_prior,
        "cover_point_age": False if args.no_cover_point_age else None,
        "commands": args.commands,
        "faults": args.faults,
        "gust_bound_n": args.gust_bound_n,
    }
    if args.refly is not None:
        from sitl_shim.harness.scenario_refly import format_refly, refly

        out = refly(*args.refly, mode=args.modes[0], **options)
        if args.json is not None:
            _dump_json(out, args.json)
        if args.json != "-":
            print(format_refly(out))
        return 0
    return _main_scenarios(args, options)


def _main_scenarios(args, options: dict) -> int:
    from sitl_shim.harness.campaign_report import ProgressBar, write_plots
    from sitl_shim.harness.scenario_campaign import SchedulerError, run_scenarios

    try:
        out = run_scenarios(
            args.scenarios,
            args.runs,
            args.seed,
            workers=args.workers,
            progress=None if args.quiet else ProgressBar(),
            scheduler=args.scheduler,
            modes=args.modes,
            **options,
        )
    except SchedulerError as exc:
        print(f"campaign: {exc}", file=sys.stderr)
        return 2
    if args.records:
        with open(args.records, "w", encoding="utf-8") as fh:
            for rec in out["records"]:
                fh.write(json.dumps(_jsonable(rec)) + "\n")
    if args.out:
        out["plots"] = write_plots(out["records"], out["hard_margin_m"], args.out)
        _dump_json(out, str(Path(args.out) / "campaign.json"))
    if args.json is not None:
        _dump_json(out, args.json)
    if args.json == "-":
        return 1 if out["errors"] else 0
    print(
        f"{out['runs']} runs ({args.scenarios}, seeds {args.seed}-{args.seed + out['runs'] - 1};"
        f" commands {','.join(out['commands'])}; faults {','.join(out['faults']) or 'none'};"
        f" modes {','.join(out['modes'])}),"
        f" shim {out['shim_pairing']} / preset {out['preset']}, scan pose {out['scan_pose']},"
        f" integral {out['integral']}: {out['wall_s']:.0f} s wall on "
        + (f"Dask {out['scheduler']}," if out["scheduler"] else f"{out['workers']} worker(s),")
        + f" {out['sim_s']:.0f} s guarded flight\n"
    )
    print(out["markdown"])
    for mode in out["modes"]:
        bad = [r for r in out["records"] if r.get("violation") and r["mode"] == mode]
        if bad:
            runs = " ".join(f"{r['scenario']}:{r['seed']}" for r in bad)
            print(f"\n{mode}, inside the hard margin: {runs}")
    for path in out.get("plots", []):
        print(f"plot: {path}")
    for rec in out["errors"]:
        print(f"error {rec['scenario']}:{rec['seed']}: {rec['error']}")
    return 1 if out["errors"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
