"""The cave benchmark (issue 11, the paper's §IV.D and §IV.F): the frontier explorer flies a
seeded cave through the companion's filter, in process on the simulated clock.

What runs: ``closed_loop.run_closed_loop`` (the shim's physics, autopilot and VLP-16 lidar,
the filter with ``FilterConfig()``'s defaults and the chosen model preset) with
:class:`~sitl_shim.harness.explorer.FrontierExplorer` as the planner, under the paper's
disturbance and the px4-sih estimator by default:

- a gusting force (``sitl_shim.disturbance``, kind ``gust``, seeded with the cave's seed:
  raised-cosine gusts of 1.5 s every 5 s on average, random 3-D directions) whose magnitude
  never exceeds ``gust_n`` = 1 N, so each axis stays within 1 N (the paper's bound, §IV.A);
  ``gust_n = 0`` turns it off;
- the shim's ``px4-sih`` estimator (``sitl_shim.estimator``: EKF2's measured velocity and
  position errors; the autopilot flies the estimate, the filter is given it, the clouds are
  placed with it) in place of the pairing's; ``estimator = "ideal"`` turns it off.

Reachable volume (how coverage is measured). From the world's own geometry, never from the
explorer's map: the surface distance of the cave mesh (``truth.TruthClearance``, unsigned)
is sampled at the centres of a 0.2 m plan raster (the explorer's, aligned with the octree's
cells) at the flight height. The vehicle's centre can be where that distance is at least
radius + hard margin (0.25 + 0.2 m); the cells so marked and 4-connected to the start cell
are the reachable centres C (a passage narrower than 2 x 0.45 m separates them). The
reachable cells are those within 0.45 m of C whose own distance to the mesh is at least half
a cell (not a wall cell): the space a vehicle that can reach C sweeps with its margin. The
reachable volume is that area times the flight band; coverage is the fraction of the
reachable cells x band layers (1.1 .. 1.9 m, every 0.2 m: the explorer's layers) that the
OctoMap knows (free or occupied) at the end, and ``coverage_plan`` the same share on the
explorer's 2.5-D plan raster (what the progress line shows).

Exploration time: when the explorer declared itself done (no reachable frontier left); the
flight ends there (``run_closed_loop``'s ``stop_when``). Else the whole flight, up to
``minutes`` of simulated time or ``max_wall_s`` of wall time, whichever comes first (the
report says which: ``ended_by``).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from sitl_shim.harness.explorer import ExplorerConfig, FrontierExplorer
from sitl_shim.harness.explorer.explorer import HARD_MARGIN_M, VEHICLE_RADIUS_M
from sitl_shim.harness.explorer.grid import UNKNOWN, GridGeometry
from sitl_shim.harness.explorer.search import dilate

PAPER = {
    "exploration_time_s": 28 * 60.0,
    "coverage": 1.0,
    "mean_desired_speed_mps": 4.09,
    "mean_filtered_speed_mps": 3.28,
    "speed_ratio": 0.80,
    "max_speed_mps": 5.0,
    "min_clearance_m": 0.2,
    "violations": 0,
    "collisions": 0,
}
"""The paper's figures (§IV.F): "just under 28 minutes", 4.09 and 3.28 m/s, planner cap 5 m/s,
never closer than the 0.2 m minimum distance (a positive barrier throughout)."""

GUST_N = 1.0
"""The gusting disturbance's bound (N): the paper's 1 N (§IV.A)."""
ESTIMATOR = "px4-sih"
"""The shim's estimator in the benchmark: PX4 EKF2's measured errors."""

Progress = Callable[[dict], None]


def cave_box_core(world) -> tuple[tuple[float, float], tuple[float, float]]:
    """The cave's plan box in the core frame (x = north 0..N, y = -east -E..0)."""
    n, e = world.info["size_m"]
    return (0.0, -float(e)), (float(n), 0.0)


def reachable_cells(world, geometry: GridGeometry, *, flight_height_m: float = 1.5) -> dict:
    """The reachable plan cells of ``world`` on ``geometry`` (see the module docstring)."""
    from sitl_shim.truth import TruthClearance
    from sitl_shim.worlds.cave import reachable_from

    clearance = TruthClearance(world, 0.0)
    xy = geometry.all_centres()
    floor_d = float(world.start_ned[2])
    query = np.column_stack([xy[:, 0], -xy[:, 1], np.full(len(xy), floor_d - flight_height_m)])
    dist = clearance.surface_distances_m(query).reshape(geometry.shape)
    r = VEHICLE_RADIUS_M + HARD_MARGIN_M
    start = geometry.cell_of(np.array([world.start_ned[0], -world.start_ned[1]]))
    centres = reachable_from(dist >= r, (int(start[0]), int(start[1])))
    swept = dilate(centres, r, geometry.resolution_m)
    cells = swept & (dist >= geometry.resolution_m / 2.0)
    area = float(np.count_nonzero(cells)) * geometry.resolution_m**2
    return {"cells": cells, "centres": centres, "area_m2": area}


def _coverage_octree(explorer: FrontierExplorer, cells: np.ndarray) -> float:
    g = explorer.map.geometry
    ij = np.argwhere(cells)
    if len(ij) == 0:
        return 0.0
    xy = g.centre_of(ij)
    known = 0
    for z in explorer.map.layers_m:
        lab = explorer.map.labels_at(np.column_stack([xy, np.full(len(xy), z)]))
        known += int(np.count_nonzero(lab != UNKNOWN))
    return known / (len(ij) * len(explorer.map.layers_m))


def _coverage_plan(explorer: FrontierExplorer, cells: np.ndarray) -> float:
    n = int(np.count_nonzero(cells))
    if n == 0:
        return 0.0
    return float(np.count_nonzero(explorer.map.plan_labels()[cells] != UNKNOWN) / n)


class _Watched:
    """The explorer as the closed loop's planner, reporting progress every ``every_s``."""

    def __init__(self, explorer, cells, total_s, progress: Progress | None, every_s=5.0):
        self.explorer, self.cells, self.total_s = explorer, cells, total_s
        self.progress, self.every_s = progress, every_s
        self._next_s = 0.0
        self._speed = 0.0

    def observe(self, points_core, stamp_s):
        self.explorer.observe(points_core, stamp_s)

    def __call__(self, t_s, x_core):
        out = self.explorer(t_s, x_core)
        self._speed = float(np.linalg.norm(np.asarray(x_core)[3:6]))
        if self.progress is not None and t_s >= self._next_s:
            self._next_s = t_s + self.every_s
            self.progress(
                {
                    "t_s": float(t_s),
                    "total_s": self.total_s,
                    "coverage_plan": _coverage_plan(self.explorer, self.cells),
                    "speed_mps": self._speed,
                    "done": self.explorer.done,
                }
            )
        return out


def run_cave_bench(
    world: str = "cave-small",
    seed: int = 0,
    minutes: float = 5.0,
    progress: Progress | None = None,
    *,
    preset: str = "paper",
    shim_gains: str = "paper",
    out_dir: str | Path | None = None,
    config: ExplorerConfig | None = None,
    gust_n: float = GUST_N,
    estimator: str = ESTIMATOR,
    max_wall_s: float | None = None,
) -> dict:
    """Explore ``world`` (seed ``seed``) until done or for ``minutes`` of simulated time;
    return the figures (see the module docstring) beside the paper's, and write plots to
    ``out_dir`` if given.

    ``preset`` / ``shim_gains``: the filter's model and the shim's vehicle; "paper" by default
    because on the commit this was written against the default px4-v1.16 preset could not
    hold a hover in the cave's 3 m passages (see the report on issue 11). ``gust_n``: the
    gusting disturbance's bound in newtons (0: none). ``estimator``: the shim's estimator
    ("px4-sih", "ideal", or "POS,VEL,TAU"). ``max_wall_s``: end the flight after this much
    wall time (None: no cap)."""
    from sitl_shim.disturbance import DisturbanceProfile
    from sitl_shim.harness.closed_loop import run_closed_loop
    from sitl_shim.worlds import load_world

    if world not in ("cave", "cave-small"):
        raise ValueError(f"world must be cave or cave-small, got {world!r}")
    if not (math.isfinite(minutes) and 0.0 < minutes <= 60.0):
        raise ValueError(f"minutes = {minutes!r}: accepted (0, 60]")
    if not (math.isfinite(gust_n) and 0.0 <= gust_n <= 10.0):
        raise ValueError(f"gust_n = {gust_n!r}: accepted [0, 10] N")
    if max_wall_s is not None and not (math.isfinite(max_wall_s) and max_wall_s > 0.0):
        raise ValueError(f"max_wall_s = {max_wall_s!r}: accepted > 0 s, or None")
    wall0 = time.perf_counter()
    disturbance = (
        DisturbanceProfile(kind="gust", amplitude_n=gust_n, seed=int(seed)) if gust_n > 0 else None
    )
    w = load_world(world, seed=seed)
    lo, hi = cave_box_core(w)
    explorer = FrontierExplorer(lo, hi, config or ExplorerConfig())
    reach = reachable_cells(w, explorer.map.geometry, flight_height_m=explorer.config.altitude_m)
    duration_s = 60.0 * float(minutes)
    planner = _Watched(explorer, reach["cells"], duration_s, progress)
    wall_capped = False

    def stop_when(t_s: float) -> bool:
        nonlocal wall_capped
        if explorer.done:
            return True
        # a benchmark's budget, not part of the simulation: the loop itself has no wall clock
        wall_capped = max_wall_s is not None and time.perf_counter() - wall0 > max_wall_s
        return wall_capped

    result = run_closed_loop(
        w,
        planner,
        duration_s=duration_s,
        preset=preset,
        shim_gains=shim_gains,
        seed=seed,
        disturbance=disturbance,
        estimator=estimator,
        altitude_m=explorer.config.altitude_m,
        record_trace=True,
        stop_when=stop_when,
    )
    trace = result.pop("trace")
    v_des = np.linalg.norm(trace["v_des"], axis=1)
    v_safe = np.linalg.norm(trace["v_safe"], axis=1)
    v_true = np.linalg.norm(trace["vel"], axis=1)
    layers = explorer.map.layers_m
    band_m = float(layers[-1] - layers[0] + explorer.config.resolution_m)
    ours = {
        "exploration_time_s": explorer.done_t_s if explorer.done else result["duration_s"],
        "explored": bool(explorer.done),
        "ended_by": "done" if explorer.done else ("wall-time cap" if wall_capped else "minutes"),
        "flight_s": result["duration_s"],
        "coverage": _coverage_octree(explorer, reach["cells"]),
        "coverage_plan": _coverage_plan(explorer, reach["cells"]),
        "reachable_area_m2": reach["area_m2"],
        "reachable_volume_m3": reach["area_m2"] * band_m,
        "mean_desired_speed_mps": float(np.mean(v_des)),
        "mean_filtered_speed_mps": float(np.mean(v_safe)),
        "mean_true_speed_mps": float(np.mean(v_true)),
        "speed_ratio": float(np.mean(v_safe) / np.mean(v_des)) if np.mean(v_des) > 0 else None,
        "speed_retention": result["speed_retention"],
        "max_speed_mps": result["truth"]["max_speed_mps"],
        "min_clearance_m": result["min_clearance_m"],
        "violations": result["violations"],
        "collisions": result["collisions"],
        "wall_time_s": time.perf_counter() - wall0,
    }
    report = {
        "world": world,
        "seed": int(seed),
        "minutes": float(minutes),
        "preset": preset,
        "shim_gains": shim_gains,
        "filter_config": "FilterConfig() defaults",
        "disturbance": (
            None
            if disturbance is None
            else {"kind": "gust", "bound_n": disturbance.bound_n, "seed": disturbance.seed}
        ),
        "estimator": result["estimator"],
        "ours": ours,
        "paper": PAPER,
        "explorer": {
            "plans": len(explorer.plans),
            "no_go_marks": len(explorer.no_go_marks),
            "clouds_inserted": explorer.map.clouds_inserted,
            "points_inserted": explorer.map.points_inserted,
        },
        "closed_loop": {k: v for k, v in result.items() if k != "trace"},
    }
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        report["plots"] = write_plots(out, trace, result["t_start_s"], explorer, reach)
        (out / "cave_bench.json").write_text(json.dumps(report, indent=2, default=float))
    return report


def write_plots(out: Path, trace: dict, t0_s: float, explorer, reach: dict) -> list[str]:
    """Fig. 1-like speeds, a Fig. 6-like top view (path coloured by lambda), clearance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = trace["t_s"] - t0_s
    names = []
    fig, ax = plt.subplots(figsize=(10, 4))
    ax.plot(t, np.linalg.norm(trace["v_des"], axis=1), lw=0.8, label="desired (planner)")
    ax.plot(t, np.linalg.norm(trace["v_safe"], axis=1), lw=0.8, label="filtered (sent)")
    ax.plot(t, np.linalg.norm(trace["vel"], axis=1), lw=0.6, alpha=0.7, label="true")
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("speed (m/s)")
    ax.legend(loc="upper right")
    names.append(_save(fig, out, "speeds.png"))

    g = explorer.map.geometry
    labels = explorer.map.plan_labels()
    img = np.where(labels == UNKNOWN, 0.0, np.where(labels == 0, 0.35, 1.0))
    img[reach["cells"] & (labels == UNKNOWN)] = 0.15
    extent = [
        g.origin_m[1],
        g.origin_m[1] + g.shape[1] * g.resolution_m,
        g.origin_m[0],
        g.origin_m[0] + g.shape[0] * g.resolution_m,
    ]
    aspect = g.shape[0] / g.shape[1]
    fig, ax = plt.subplots(figsize=(10, max(4.0, 10 * aspect)))
    ax.imshow(img, origin="lower", extent=extent, cmap="gray_r", vmin=0, vmax=1)
    pos = trace["pos"]
    sc = ax.scatter(pos[:, 1], pos[:, 0], c=trace["lambda"], s=1.5, cmap="viridis", vmin=0, vmax=1)
    fig.colorbar(sc, ax=ax, label="lambda", shrink=0.7)
    ax.set_xlabel("core y = west (m)")
    ax.set_ylabel("core x = north (m)")
    ax.set_title("map (grey free, black occupied, dark: reachable but unmapped), path by lambda")
    ax.set_aspect("equal")
    names.append(_save(fig, out, "top_view.png"))

    fig, ax = plt.subplots(figsize=(10, 4))
    ax.plot(t, trace["clearance_m"], lw=0.8, label="true clearance (body sphere)")
    ax.axhline(HARD_MARGIN_M, color="r", ls="--", lw=0.8, label="hard margin")
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("clearance (m)")
    ax.legend(loc="upper right")
    names.append(_save(fig, out, "clearance.png"))
    return names


def _save(fig, out: Path, name: str) -> str:
    """Lay out, write and close one figure; its file name."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
    return name


def format_report(report: dict) -> str:
    """The figures, ours beside the paper's, one per line."""
    o, p = report["ours"], report["paper"]
    rows = [
        ("exploration time (s)", o["exploration_time_s"], p["exploration_time_s"]),
        ("reachable volume mapped", o["coverage"], p["coverage"]),
        ("  on the plan raster", o["coverage_plan"], None),
        ("mean desired speed (m/s)", o["mean_desired_speed_mps"], p["mean_desired_speed_mps"]),
        ("mean filtered speed (m/s)", o["mean_filtered_speed_mps"], p["mean_filtered_speed_mps"]),
        ("filtered / desired", o["speed_ratio"], p["speed_ratio"]),
        ("mean true speed (m/s)", o["mean_true_speed_mps"], None),
        ("max speed (m/s)", o["max_speed_mps"], p["max_speed_mps"]),
        ("min true clearance (m)", o["min_clearance_m"], p["min_clearance_m"]),
        ("hard-margin violations", o["violations"], p["violations"]),
        ("collisions", o["collisions"], p["collisions"]),
        ("wall time (s)", o["wall_time_s"], None),
    ]
    gust = report["disturbance"]
    gust_text = "off" if gust is None else f"<= {gust['bound_n']:g} N"
    head = (
        f"cave bench: {report['world']} seed {report['seed']}, up to {report['minutes']} min,"
        f" preset {report['preset']}, shim {report['shim_gains']}, {report['filter_config']},"
        f" gust {gust_text},"
        f" estimator {report['estimator']}; ended by {o['ended_by']};"
        f" reachable {o['reachable_area_m2']:.0f} m^2"
    )
    lines = [head, f"{'':28} {'ours':>10} {'paper':>10}"]
    for name, a, b in rows:
        fa = "-" if a is None else (f"{a:10.3f}" if isinstance(a, float) else f"{a:>10}")
        fb = "-" if b is None else (f"{b:10.3f}" if isinstance(b, float) else f"{b:>10}")
        lines.append(f"{name:28} {fa:>10} {fb:>10}")
    return "\n".join(lines)


def stderr_progress(stream=None) -> Progress:
    """A one-line progress bar: simulated time, coverage (plan raster), speed."""
    import sys

    stream = stream or sys.stderr

    def show(p: dict) -> None:
        frac = min(1.0, p["t_s"] / max(p["total_s"], 1e-9))
        bar = "#" * int(30 * frac)
        stream.write(
            f"\r[{bar:<30}] sim {p['t_s']:7.1f}/{p['total_s']:.0f} s  coverage"
            f" {100 * p['coverage_plan']:5.1f} %  speed {p['speed_mps']:4.2f} m/s"
            f"{'  done' if p['done'] else ''}"
        )
        stream.flush()

    return show
