"""Private benchmark of the safety-filter step (``backstop bench filter --json``).

Not a test: it measures wall time and returns numbers. The scene is lidar-like: a 32-channel
spinning sensor (±22.5° elevation) at the vehicle inside a room with a pillar, with 2 cm range
noise; larger "clouds" are more azimuth samples (as a rolling memory of several scans would
give). The vehicle flies at 1–4 m/s in varying directions with a 5 m/s command. Two rooms
(SCENES): "room", floor, ceiling and walls 0.5–3 m away, where the paper preset's steps mix
free passes, blending and commit fallbacks but px4-v1.16's estimator tube (a hold cylinder of
~1.25 m radius) fits nowhere, so every step is its worst case (no plan passes, the ranking
rolls out the kept commands); and "hall", the same three times larger (1.5–9 m), where the
paper preset mostly passes. px4-v1.16's steps are the worst case in the hall too (measured:
``least_unsafe_share`` 1.0 in both rooms), because of the remembered floor below: its points'
age grows their tube by up to 1.55 m vertically. Like the daemon's memory (DESIGN
§3.8), each cloud also holds the floor the lidar cannot see under the vehicle, remembered from
earlier scans with each point's age (``remembered_floor``), so the steps take the estimator
tube's per-point growth as the daemon's do. Garbage collection stays enabled (a
daemon has it too). Times are wall clock (``step_*``); ``step_cpu_p50_us`` is this thread's
CPU time, which shows how much of the wall time other processes took on a shared machine.
"""

from __future__ import annotations

import math
import time

import numpy as np

# The room around the vehicle (core frame, metres): x in [-6, 3], y in [-2, 1.2],
# z in [-0.5, 2.0]; a pillar of radius 0.3 m at (1.5, -1.0).
_ROOM_LO = np.array([-6.0, -2.0, -0.5])
_ROOM_HI = np.array([3.0, 1.2, 2.0])
_PILLAR_XY = (1.5, -1.0)
_PILLAR_R = 0.3
SCENES = {"room": 1.0, "hall": 3.0}
"""The benchmark's rooms: the scale of the room above (its pillar's position scales too)."""


def lidar_room_cloud(
    n_points: int, seed: int = 0, noise_m: float = 0.02, scale: float = 1.0
) -> np.ndarray:
    """(n_points, 3) ray-cast points of a 32-channel lidar at the origin inside the room,
    scaled by ``scale`` (SCENES)."""
    rng = np.random.default_rng(seed)
    n = int(n_points)
    channels = 32
    elev = np.deg2rad(np.linspace(-22.5, 22.5, channels))
    per = max(1, math.ceil(n / channels))
    az = np.linspace(0.0, 2.0 * math.pi, per, endpoint=False)
    az = az + rng.uniform(0.0, 2.0 * math.pi / per)
    ee, aa = np.meshgrid(elev, az, indexing="ij")
    dirs = np.stack(
        [np.cos(ee) * np.cos(aa), np.cos(ee) * np.sin(aa), np.sin(ee)], axis=-1
    ).reshape(-1, 3)[:n]
    # Distance to the room's box from inside, along each ray.
    with np.errstate(divide="ignore"):
        t_hi = np.where(dirs > 0, scale * _ROOM_HI / dirs, np.inf)
        t_lo = np.where(dirs < 0, scale * _ROOM_LO / dirs, np.inf)
    t = np.minimum(t_hi, t_lo).min(axis=1)
    # The pillar (vertical cylinder): smallest positive root of |o + t d - c|^2 = r^2 in xy.
    cx, cy = scale * _PILLAR_XY[0], scale * _PILLAR_XY[1]
    a = dirs[:, 0] ** 2 + dirs[:, 1] ** 2
    b = -2.0 * (dirs[:, 0] * cx + dirs[:, 1] * cy)
    c = cx * cx + cy * cy - _PILLAR_R**2
    disc = b * b - 4.0 * a * c
    ok = (disc >= 0.0) & (a > 1e-12)
    t_cyl = np.full(n, np.inf)
    t_cyl[ok] = (-b[ok] - np.sqrt(disc[ok])) / (2.0 * a[ok])
    t_cyl[t_cyl <= 0.0] = np.inf
    t = np.minimum(t, t_cyl)
    t = t + rng.normal(0.0, noise_m, size=n)
    return dirs * t[:, None]


LIDAR_ELEVATION_HALF_RAD = math.radians(22.5)
"""The bench lidar's vertical half field of view (``lidar_room_cloud``)."""
MEMORY_FLOOR_SPEED_MPS = 2.5
"""The flight that left the remembered floor behind: straight along +x at this speed (the
middle of the bench states' 1–4 m/s)."""
MEMORY_FLOOR_SHARE = 0.1
"""At most this share of a bench cloud is the remembered floor; its grid is never finer than
the memory's 0.1 m voxel."""


def remembered_floor(
    n_points: int, scale: float = 1.0, speed_mps: float = MEMORY_FLOOR_SPEED_MPS
) -> tuple[np.ndarray, np.ndarray]:
    """The floor under the vehicle that the lidar cannot see and the memory remembers:
    ``(points (K, 3), ages_s (K,))`` with K <= ``MEMORY_FLOOR_SHARE * n_points``.

    A lidar h metres above the floor sees it only beyond h / tan(elevation half-width), so the
    disc inside that radius was last seen when the disc's leading edge passed over it: for a
    vehicle flying along +x at ``speed_mps``, a point at (x, y) is (sqrt(r^2 - y^2) - x) /
    speed seconds old (0 at the leading edge, 2 r / speed at the trailing one). On a square
    grid of at least 0.1 m (the memory's voxel) inside the room."""
    floor_z = scale * _ROOM_LO[2]
    radius = -floor_z / math.tan(LIDAR_ELEVATION_HALF_RAD)
    budget = int(MEMORY_FLOOR_SHARE * int(n_points))
    if budget < 1:
        return np.empty((0, 3)), np.empty(0)
    spacing = max(0.1, math.sqrt(math.pi * radius * radius / budget))
    ticks = np.arange(-radius, radius + 1e-9, spacing)
    xx, yy = np.meshgrid(ticks, ticks, indexing="ij")
    x, y = xx.ravel(), yy.ravel()
    lo, hi = scale * _ROOM_LO, scale * _ROOM_HI
    keep = (x * x + y * y < radius * radius) & (x > lo[0]) & (x < hi[0])
    keep &= (y > lo[1]) & (y < hi[1])
    x, y = x[keep][:budget], y[keep][:budget]
    ages = (np.sqrt(radius * radius - y * y) - x) / float(speed_mps)
    points = np.column_stack([x, y, np.full(x.shape, floor_z)])
    return points, np.maximum(ages, 0.0)


def bench_cloud(
    n_points: int, seed: int = 0, scale: float = 1.0, memory_floor: bool = True
) -> tuple[np.ndarray, np.ndarray | None]:
    """``(points (n_points, 3), ages_s (n_points,) | None)``: the lidar scan
    (``lidar_room_cloud``) and, with ``memory_floor``, the remembered floor
    (``remembered_floor``) in place of as many of its points; ages 0 for the scan's."""
    if not memory_floor:
        return lidar_room_cloud(n_points, seed=seed, scale=scale), None
    floor, floor_ages = remembered_floor(n_points, scale)
    scan = lidar_room_cloud(int(n_points) - floor.shape[0], seed=seed, scale=scale)
    ages = np.concatenate([np.zeros(scan.shape[0]), floor_ages])
    return np.concatenate([scan, floor]), ages


# PX4's integral as the daemon hands it over with a fresh POSITION_TARGET_LOCAL_NED stream:
# the interval's median half-width (``python -m companion.core.integral_effect``).
FRESH_INTEGRAL_HALF_WIDTH_MPS2 = 0.26


def _state(params, x: np.ndarray):
    """The filter's input for x: with PX4's loop, the integral the steady flight carries
    (drag/mass x v horizontally) with a fresh stream's interval, as the daemon observes it."""
    from companion.core.decision import VehicleState

    if params.loop != "px4":
        return VehicleState(0.0, x)
    carried = params.airframe.drag_coeff_kgps / params.airframe.mass_kg * x[3:6]
    carried[2] = 0.0
    return VehicleState(0.0, x, carried, FRESH_INTEGRAL_HALF_WIDTH_MPS2)


def _states(model, rng: np.random.Generator, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for _ in range(count):
        heading = rng.uniform(0.0, 2.0 * math.pi)
        speed = rng.uniform(1.0, 4.0)
        x = model.hover_state(rng.uniform(-0.2, 0.2, size=3))
        x[3] = speed * math.cos(heading)
        x[4] = speed * math.sin(heading)
        x[5] = rng.uniform(-0.3, 0.3)
        cmd_heading = heading + rng.normal(0.0, 0.5)
        cmd = np.array([5.0 * math.cos(cmd_heading), 5.0 * math.sin(cmd_heading), 0.0])
        out.append((x, cmd))
    return out


def bench_filter(
    sizes: tuple[int, ...] = (1000, 10000, 30000, 100000, 300000),
    repeats: int = 2000,
    *,
    horizon_s: float | None = None,
    dt_s: float | None = None,
    preset: str | None = None,
    perf_voxel_m: float = 0.1,
    seed: int = 0,
    scene: str = "room",
    memory_floor: bool = True,
) -> dict:
    """Time ``SafetyFilter.step`` on lidar-like clouds of the given sizes.

    Returns ``{"horizon_s", "dt_s", "preset", "repeats", "sizes": [{"points", "step_p50_us",
    "step_p99_us", "step_max_us", "build_ms", "queries_mean", "intervening_share",
    "least_unsafe_share", "aged_points"}, ...]}``, in the room ``scene`` (SCENES), the cloud
    holding the remembered floor with its ages unless ``memory_floor`` is False (``bench_cloud``).
    The defaults are what users run: the default preset (``params.DEFAULT_PRESET``), its
    recommended horizon and FilterConfig's dt (``horizon_s`` / ``dt_s`` override them).
    ``build_ms`` is the full-resolution index (the barrier's); the performance filter's
    voxel index (``perf_voxel_m``) is built beside it, reported as ``perf_index_build_ms``.
    """
    from companion.core.decision import CloudSnapshot, Command
    from companion.core.filter_config import FilterConfig
    from companion.core.model import PredictionModel
    from companion.core.params import DEFAULT_PRESET, get_preset
    from companion.core.safety_filter import SafetyFilter
    from companion.core.spatial_index import PointIndex

    if scene not in SCENES:
        raise ValueError(f"scene = {scene!r}; known: {', '.join(SCENES)}")
    preset = DEFAULT_PRESET if preset is None else preset
    params = get_preset(preset)
    cfg = FilterConfig(horizon_s=horizon_s)
    if dt_s is not None:
        cfg = cfg.replace(dt_s=dt_s)
    filt = SafetyFilter(cfg, params)
    filt.warm_up()
    model = PredictionModel(params)
    rng = np.random.default_rng(seed)
    scenes = _states(model, rng, 64)
    rows = []
    for n in sizes:
        pts, ages = bench_cloud(int(n), seed=seed, scale=SCENES[scene], memory_floor=memory_floor)
        CloudSnapshot.from_points(0.0, pts[:64], perf_voxel_m=perf_voxel_m)  # warm kernels
        builds = []
        perf_builds = []
        for _ in range(5):
            t0 = time.perf_counter()
            index = PointIndex.build(pts, ages_s=ages)
            t1 = time.perf_counter()
            perf_index = PointIndex.build(index.points, voxel_m=perf_voxel_m)
            builds.append(t1 - t0)
            perf_builds.append(time.perf_counter() - t1)
        cloud = CloudSnapshot(0.0, index, perf_index)
        filt.prepare_cloud(cloud)  # as the daemon's cloud thread: the grown tree, built once
        inputs = [(_state(params, x), Command(0.0, c)) for x, c in scenes]
        for state, cmd in inputs[:8]:
            filt.step(state, cloud, cmd, 0.0)
        times = np.empty(repeats)
        cpu = np.empty(repeats)
        queries = 0
        intervening = 0
        least_unsafe = 0
        for i in range(repeats):
            state, cmd = inputs[i % len(inputs)]
            filt.reset()
            c0 = time.thread_time()
            t0 = time.perf_counter()
            d = filt.step(state, cloud, cmd, 0.0)
            times[i] = time.perf_counter() - t0
            cpu[i] = time.thread_time() - c0
            queries += filt.last_queries
            intervening += d.intervening
            least_unsafe += d.least_unsafe
        us = times * 1e6
        rows.append(
            {
                "points": int(index.size),
                "step_p50_us": round(float(np.percentile(us, 50)), 1),
                "step_p99_us": round(float(np.percentile(us, 99)), 1),
                "step_max_us": round(float(us.max()), 1),
                "step_cpu_p50_us": round(float(np.percentile(cpu * 1e6, 50)), 1),
                "build_ms": round(float(np.median(builds)) * 1e3, 2),
                "perf_index_build_ms": round(float(np.median(perf_builds)) * 1e3, 2),
                "perf_index_points": int(perf_index.size),
                "queries_mean": round(queries / repeats, 1),
                "intervening_share": round(intervening / repeats, 3),
                "least_unsafe_share": round(least_unsafe / repeats, 3),
                "aged_points": int(0 if ages is None else np.count_nonzero(ages > 0.0)),
            }
        )
    return {
        "horizon_s": filt.horizon_s,
        "dt_s": filt.dt_s,
        "preset": preset,
        "scene": scene,
        "memory_floor": bool(memory_floor),
        "perf_voxel_m": perf_voxel_m,
        "repeats": repeats,
        "sizes": rows,
    }
