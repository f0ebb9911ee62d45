"""Worlds the simulated vehicle flies in: built-in test scenes, the procedural cave, mesh files.

Frame: NED (x north, y east, z down; metres). ``load_world(spec)`` takes a built-in name from
``BUILTIN_WORLDS``, a parametric scene ``scene-NAME[:key=value,...]`` (``sitl_shim.worlds.scenes``:
a wall, a corridor, a corner, an opening, at any distance, angle and heading), or the path of a
PLY/OBJ/STL mesh (z-up; mapped to NED as documented in ``sitl_shim.worlds.mesh_io``:
(x, y, z) -> (x, -y, -z)).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sitl_shim.worlds import builtin
from sitl_shim.worlds.mesh_io import MESH_SUFFIXES, read_mesh_ned

BUILTIN_WORLDS: dict[str, str] = {
    "wall": "a 20 m wide, 5 m high wall whose face is 10 m north of the start; ground plane",
    "corridor": "a 1.5 m wide, 3 m high, 40 m long roofed passage starting 3 m north",
    "pillars": "a field of 0.3 m pillars 2.5 m apart (seeded jitter) from 5 to 35 m north",
    "window": "a wall 10 m north with a 1.2 m square opening centred 1.5 m up",
    "overhang": "a ceiling slab 2.5 m above the ground from 5 to 15 m north, open sides",
    "cave": "the paper's cave: seeded branching passages over 240 m x 460 m, ~3 m high",
    "cave-small": "a seeded 40 m x 60 m cave for tests, same generator as 'cave'",
    "demo": "the demo course: side walls, a pillar gate, a window wall, an end wall",
}


@dataclass
class World:
    """A static triangle mesh in NED plus where the vehicle starts.

    ``info`` holds generator facts (may include numpy arrays such as ``centerline_ned``, the
    passage centre-line samples used by ``world_info`` to measure widths).
    """

    name: str
    vertices_ned: np.ndarray
    triangles: np.ndarray
    start_ned: np.ndarray
    start_yaw_rad: float
    description: str
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.vertices_ned = np.ascontiguousarray(self.vertices_ned, dtype=np.float64)
        self.triangles = np.ascontiguousarray(self.triangles, dtype=np.int32)
        self.start_ned = np.asarray(self.start_ned, dtype=np.float64).reshape(3)
        if self.vertices_ned.ndim != 2 or self.vertices_ned.shape[1] != 3:
            raise ValueError(f"vertices_ned must be (V, 3), got {self.vertices_ned.shape}")
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3:
            raise ValueError(f"triangles must be (T, 3), got {self.triangles.shape}")
        if len(self.triangles) == 0:
            raise ValueError(f"world {self.name!r} has no triangles")
        if not np.all(np.isfinite(self.vertices_ned)) or not np.all(np.isfinite(self.start_ned)):
            raise ValueError(f"world {self.name!r} has non-finite coordinates")
        if self.triangles.min() < 0 or self.triangles.max() >= len(self.vertices_ned):
            raise ValueError(f"world {self.name!r} has triangle indices out of range")


def _parse_start(start_ned) -> np.ndarray | None:
    if start_ned is None:
        return None
    if isinstance(start_ned, str):
        start_ned = [float(v) for v in start_ned.split(",")]
    start = np.asarray(start_ned, dtype=np.float64).reshape(-1)
    if start.shape != (3,) or not np.all(np.isfinite(start)):
        raise ValueError(f"start must be three finite numbers north,east,down (m), got {start_ned}")
    return start


def load_world(
    spec: str, *, seed: int = 0, start_ned: Sequence[float] | str | None = None
) -> World:
    """Load a built-in world by name, a parametric scene (``scene-wall:distance_m=8,...``, see
    ``sitl_shim.worlds.scenes``), or a PLY/OBJ/STL mesh file by path.

    ``seed`` selects the variant of seeded worlds (cave, cave-small, pillars, demo).
    ``start_ned`` (three numbers or "n,e,d") overrides the start position in NED metres. For a mesh
    file the default start is the centre of its bounding box in north/east at the bottom of the
    box (z_ned = max), heading north: give ``start_ned`` for anything but a closed room.
    """
    start_override = _parse_start(start_ned)
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"world spec must be a built-in name or a mesh path, got {spec!r}")
    if spec in BUILTIN_WORLDS:
        world = _load_builtin(spec, seed)
    elif spec.startswith("scene-"):
        from sitl_shim.worlds.scenes import scene_from_spec

        world = scene_from_spec(spec)
    elif Path(spec).suffix.lower() in MESH_SUFFIXES:
        vertices, triangles = read_mesh_ned(spec)
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        start = np.array([(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, hi[2]])
        world = World(
            name=Path(spec).name,
            vertices_ned=vertices,
            triangles=triangles,
            start_ned=start,
            start_yaw_rad=0.0,
            description=f"mesh file {Path(spec).name} (z-up, mapped to NED as (x, -y, -z))",
            info={"source": str(spec)},
        )
    else:
        raise ValueError(
            f"unknown world {spec!r}: use one of {sorted(BUILTIN_WORLDS)}, a scene "
            f"scene-NAME[:key=value,...] or a mesh file ending in {MESH_SUFFIXES}"
        )
    if start_override is not None:
        world.start_ned = start_override
    return world


def _load_builtin(name: str, seed: int) -> World:
    if name in ("cave", "cave-small"):
        from sitl_shim.worlds.cave import generate_cave

        if name == "cave":
            return generate_cave(seed)
        return generate_cave(seed, size_m=(40.0, 60.0), name="cave-small")
    builders = {
        "wall": builtin.build_wall,
        "corridor": builtin.build_corridor,
        "pillars": lambda: builtin.build_pillars(seed),
        "window": builtin.build_window,
        "overhang": builtin.build_overhang,
        "demo": lambda: builtin.build_demo(seed),
    }
    (vertices, triangles), info = builders[name]()
    start = np.array([-3.0, 0.0, 0.0]) if name == "corridor" else np.zeros(3)
    return World(
        name=name,
        vertices_ned=vertices,
        triangles=triangles,
        start_ned=start,
        start_yaw_rad=0.0,
        description=BUILTIN_WORLDS[name],
        info=info,
    )


def _percentiles(values: np.ndarray) -> dict | None:
    if len(values) == 0:
        return None
    qs = (0, 5, 25, 50, 75, 95, 100)
    p = np.percentile(values, qs)
    return {f"p{q}": round(float(v), 3) for q, v in zip(qs, p, strict=True)}


def _measure_sections(world: World) -> tuple[np.ndarray, np.ndarray]:
    """Wall-to-wall widths and floor-to-ceiling heights at the centre-line samples (ray cast)."""
    points = np.asarray(world.info.get("centerline_ned", np.zeros((0, 3))), dtype=np.float64)
    dirs = np.asarray(world.info.get("centerline_dir_ned", np.zeros((0, 3))), dtype=np.float64)
    if len(points) == 0:
        return np.zeros(0), np.zeros(0)
    from sitl_shim._o3d import import_open3d

    o3d = import_open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(world.vertices_ned.astype(np.float32)),
        o3d.core.Tensor(world.triangles.astype(np.uint32)),
    )
    horizontal = np.column_stack([dirs[:, 0], dirs[:, 1], np.zeros(len(dirs))])
    horizontal /= np.maximum(np.linalg.norm(horizontal, axis=1, keepdims=True), 1e-12)
    side = np.column_stack([-horizontal[:, 1], horizontal[:, 0], np.zeros(len(dirs))])
    down = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    ray_dirs = np.concatenate([side, -side, down, -down])
    rays = np.hstack([np.tile(points, (4, 1)), ray_dirs]).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(4, -1)
    widths = t_hit[0] + t_hit[1]
    heights = t_hit[2] + t_hit[3]
    return widths[np.isfinite(widths)], heights[np.isfinite(heights)]


def world_info(world: World) -> dict:
    """Size, passage length, width/height distributions, triangle count and start of a world.

    Widths and heights are measured on the mesh by casting rays sideways and vertically from the
    generator's centre-line samples (worlds without a centre line report ``None``). Widths at
    junctions read wider than the passages that meet there.
    """
    lo = world.vertices_ned.min(axis=0)
    hi = world.vertices_ned.max(axis=0)
    widths, heights = _measure_sections(world)
    info = {
        "name": world.name,
        "description": world.description,
        "bounding_size_m": [round(float(v), 3) for v in hi - lo],
        "bounding_min_ned_m": [round(float(v), 3) for v in lo],
        "bounding_max_ned_m": [round(float(v), 3) for v in hi],
        "triangle_count": int(len(world.triangles)),
        "vertex_count": int(len(world.vertices_ned)),
        "start_ned_m": [round(float(v), 3) for v in world.start_ned],
        "start_yaw_deg": round(float(np.degrees(world.start_yaw_rad)), 3),
        "passage_length_m": world.info.get("passage_length_m"),
        "width_m": _percentiles(widths),
        "height_m": _percentiles(heights),
    }
    for key, value in world.info.items():
        if key in info or key.startswith("centerline"):
            continue
        if isinstance(value, (int, float, str, bool)) or value is None:
            info[key] = value
        elif isinstance(value, (list, tuple)) and len(value) <= 16:
            info[key] = np.asarray(value).tolist()
    return info


def format_world_info(info: dict) -> str:
    """A human-readable multi-line rendering of ``world_info`` (for ``sitl-shim world-info``)."""
    n, e, d = info["bounding_size_m"]
    lines = [
        f"world        {info['name']}: {info['description']}",
        f"size         {n:.1f} m north x {e:.1f} m east x {d:.1f} m vertical (bounding box)",
        f"triangles    {info['triangle_count']} ({info['vertex_count']} vertices)",
        f"start        NED {info['start_ned_m']} m, heading {info['start_yaw_deg']:.1f} deg",
    ]
    if info.get("passage_length_m") is not None:
        lines.append(f"passages     {info['passage_length_m']:.1f} m of centre line")
    for key, label in (("width_m", "width"), ("height_m", "height")):
        dist = info.get(key)
        if dist:
            parts = ", ".join(f"{q} {v:.2f}" for q, v in dist.items())
            lines.append(f"{label:<12} {parts} (m, percentiles)")
    for key in ("boundary_openings", "exit_reachable", "seed"):
        if key in info:
            lines.append(f"{key.replace('_', ' '):<12} {info[key]}")
    return "\n".join(lines)
