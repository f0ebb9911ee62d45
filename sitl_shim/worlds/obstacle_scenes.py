"""More parametric campaign scenes: pillar fields, thin poles, overhangs, low beams, cave stretches.

The same conventions as :mod:`sitl_shim.worlds.scenes` (NED, metres; the vehicle starts at the
origin; the scene turned by ``yaw_deg``, forward f = (cos yaw, sin yaw, 0), right r; ``info``
carries ``approach_dir_ned``, the unit direction a run flies, and ``course_hit_m``, how far
along it from the start the obstacle on the course is: its near face for a pillar, a pole or
a beam, where the centre meets the underside for an overhang, where the body first touches a
wall for a cave):

- ``scene-pillars``: a field of octagonal pillars ``diameter_m`` across, ``spacing_m`` apart
  (jittered by ``layout_seed``), starting ``distance_m`` ahead; one pillar stands on the
  course ``distance_m`` ahead, ``offset_m`` right of it;
- ``scene-pole``: a ``diameter_m`` (4 cm) pole ``distance_m`` ahead, ``offset_m`` right of
  the course, and two more poles behind it (``layout_seed``); 5 m high;
- ``scene-overhang``: a 0.3 m thick slab whose underside is ``underside_m`` above the ground,
  its leading edge ``edge_m`` ahead, ``length_m`` deep, 20 m wide; the course climbs so that
  it meets the underside ``distance_m`` ahead (under the slab when ``distance_m > edge_m``);
- ``scene-beam``: a horizontal beam across the course ``distance_m`` ahead, from
  ``low_m`` to ``low_m + depth_m`` above the ground, 0.2 m thick along the course, 20 m long;
  the course is level at the flight height;
- ``scene-cave``: a stretch of the shim's procedural cave (``sitl_shim.worlds.cave``, seed
  ``cave_seed``, 30 m x 30 m, 0.75-4 m wide): the start is the centre-line sample whose
  straight course along the passage meets a wall nearest ``reach_m`` ahead, among those at
  least ``START_CLEARANCE_M`` from every wall; the cave is moved so that this sample's floor
  is the origin and turned so that the passage there points at ``yaw_deg``.

What the VLP-16 sees of thin geometry (checked in ``tests/shim/test_obstacle_scenes.py``): its
azimuth step is 0.2 deg, so a vertical pole of width w is hit by every ring within
w / tan(0.2 deg), 11.5 m for 4 cm; its 16 rings are 2 deg apart, so a horizontal beam of depth
t is hit by some ring within t / tan(2 deg), 8.6 m for the thinnest beam here (0.3 m). Beams
thinner than that would fall between the rings at the ranges a 5 m/s stop needs: not a fair
test of the filter, so they are not generated.
"""

from __future__ import annotations

import math

import numpy as np

from sitl_shim.worlds.builtin import MeshBuilder
from sitl_shim.worlds.scenes import WALL_HEIGHT_M, _axes, _ned, wall_from_face, yawed_box

FLIGHT_HEIGHT_M = 1.5
"""The campaign's take-off height above the start (``closed_loop.run_closed_loop``)."""
START_CLEARANCE_M = 1.0
"""A cave start's least plan distance to a wall: the take-off is the autopilot's own,
unguarded, so it must not begin next to the rock."""
CAVE_SIZE_M = (30.0, 30.0)
_SLAB_THICKNESS_M = 0.3
_BEAM_THICKNESS_M = 0.2
_SCENE_HALF_WIDTH_M = 10.0


def _pillar(m: MeshBuilder, centre_ne: np.ndarray, radius_m: float, height_m: float) -> None:
    m.prism(float(centre_ne[0]), float(centre_ne[1]), radius_m, -height_m)


def pillars_scene(
    distance_m: float = 6.0,
    yaw_deg: float = 0.0,
    offset_m: float = 0.0,
    diameter_m: float = 0.3,
    spacing_m: float = 2.0,
    layout_seed: int = 0,
    depth_m: float = 12.0,
):
    """A pillar field, one pillar on the course ``distance_m`` ahead (see module)."""
    if not (2.0 <= distance_m <= 80.0 and 0.05 <= diameter_m <= 2.0 and 1.0 <= spacing_m <= 10.0):
        raise ValueError(
            f"pillars distance_m {distance_m} in [2, 80], diameter_m {diameter_m} in "
            f"[0.05, 2], spacing_m {spacing_m} in [1, 10]"
        )
    f, r = _axes(yaw_deg)
    rng = np.random.default_rng([int(layout_seed), 0x9111])
    radius = 0.5 * diameter_m
    on_course = distance_m * f + float(offset_m) * r
    m = MeshBuilder()
    m.ground()
    _pillar(m, on_course, radius, WALL_HEIGHT_M)
    count = 1
    rows = int(depth_m / spacing_m) + 1
    cols = int(_SCENE_HALF_WIDTH_M / spacing_m)
    for i in range(rows):
        for j in range(-cols, cols + 1):
            if i == 0 and j == 0:
                continue  # the pillar on the course stands there
            jitter = rng.uniform(-0.3, 0.3, 2) * spacing_m
            along = distance_m + i * spacing_m + jitter[0]
            across = float(offset_m) + j * spacing_m + jitter[1]
            # keep the start's surroundings and the on-course pillar's own clear
            if along < 2.0 or math.hypot(along - distance_m, across - offset_m) < spacing_m / 2:
                continue
            _pillar(m, along * f + across * r, radius, WALL_HEIGHT_M)
            count += 1
    info = {
        "scene": "pillars",
        "distance_m": float(distance_m),
        "diameter_m": float(diameter_m),
        "spacing_m": float(spacing_m),
        "pillar_count": count,
        "yaw_deg": float(yaw_deg),
        "on_course_pillar_ned": _ned(on_course),
        "approach_dir_ned": _ned(f),
        "course_hit_m": float(distance_m - radius),
    }
    return m, info


def pole_scene(
    distance_m: float = 6.0,
    yaw_deg: float = 0.0,
    offset_m: float = 0.0,
    diameter_m: float = 0.04,
    layout_seed: int = 0,
):
    """A thin pole on the course ``distance_m`` ahead and two behind it (see module)."""
    if not (2.0 <= distance_m <= 80.0 and 0.01 <= diameter_m <= 0.5):
        raise ValueError(f"pole distance_m {distance_m} in [2, 80], diameter_m in [0.01, 0.5]")
    f, r = _axes(yaw_deg)
    rng = np.random.default_rng([int(layout_seed), 0x901E])
    radius = 0.5 * diameter_m
    poles = [distance_m * f + float(offset_m) * r]
    for _ in range(2):
        poles.append(poles[0] + rng.uniform(1.5, 4.0) * f + rng.uniform(-1.5, 1.5) * r)
    m = MeshBuilder()
    m.ground()
    for p in poles:
        _pillar(m, p, radius, WALL_HEIGHT_M)
    info = {
        "scene": "pole",
        "distance_m": float(distance_m),
        "diameter_m": float(diameter_m),
        "offset_m": float(offset_m),
        "yaw_deg": float(yaw_deg),
        "poles_ned": [_ned(p) for p in poles],
        "approach_dir_ned": _ned(f),
        "course_hit_m": float(distance_m - radius),
    }
    return m, info


def overhang_scene(
    distance_m: float = 6.0,
    yaw_deg: float = 0.0,
    underside_m: float = 2.2,
    edge_m: float = 4.0,
    length_m: float = 6.0,
):
    """A slab overhead; the course climbs into its underside ``distance_m`` ahead (module)."""
    if not (2.0 <= distance_m <= 80.0 and FLIGHT_HEIGHT_M + 0.2 <= underside_m <= 6.0):
        raise ValueError(
            f"overhang distance_m {distance_m} in [2, 80], underside_m {underside_m} in "
            f"[{FLIGHT_HEIGHT_M + 0.2}, 6]"
        )
    if not (1.0 <= edge_m <= distance_m < edge_m + length_m and length_m <= 40.0):
        raise ValueError("overhang needs 1 <= edge_m <= distance_m < edge_m + length_m <= 40")
    f, _ = _axes(yaw_deg)
    m = MeshBuilder()
    m.ground()
    centre = (edge_m + 0.5 * length_m) * f
    top = -(underside_m + _SLAB_THICKNESS_M)
    yawed_box(
        m, centre, 0.5 * length_m, _SCENE_HALF_WIDTH_M, top, -underside_m, math.radians(yaw_deg)
    )
    climb = underside_m - FLIGHT_HEIGHT_M  # the centre reaches the underside at distance_m
    approach = np.array([f[0] * distance_m, f[1] * distance_m, -climb])
    length = float(np.linalg.norm(approach))
    info = {
        "scene": "overhang",
        "distance_m": float(distance_m),
        "underside_m": float(underside_m),
        "edge_m": float(edge_m),
        "length_m": float(length_m),
        "yaw_deg": float(yaw_deg),
        "climb_deg": math.degrees(math.atan2(climb, distance_m)),
        "approach_dir_ned": (approach / length).tolist(),
        "course_hit_m": length,
    }
    return m, info


def beam_scene(
    distance_m: float = 6.0,
    yaw_deg: float = 0.0,
    low_m: float = 1.2,
    depth_m: float = 0.4,
):
    """A horizontal beam across the level course ``distance_m`` ahead (see module)."""
    if not (2.0 <= distance_m <= 80.0 and 0.3 <= depth_m <= 3.0 and 0.1 <= low_m <= 5.0):
        raise ValueError(
            f"beam distance_m {distance_m} in [2, 80], depth_m {depth_m} in [0.3, 3] (thinner "
            f"falls between the lidar's rings), low_m {low_m} in [0.1, 5]"
        )
    f, r = _axes(yaw_deg)
    face = distance_m * f
    m = MeshBuilder()
    m.ground()
    half = _SCENE_HALF_WIDTH_M
    wall_from_face(
        m, face - half * r, face + half * r, f, _BEAM_THICKNESS_M, -(low_m + depth_m), -low_m
    )
    info = {
        "scene": "beam",
        "distance_m": float(distance_m),
        "low_m": float(low_m),
        "depth_m": float(depth_m),
        "yaw_deg": float(yaw_deg),
        "face_point_ned": _ned(face, -(low_m + 0.5 * depth_m)),
        "approach_dir_ned": _ned(f),
        "course_hit_m": float(distance_m),
    }
    return m, info


def _first_hit_m(start: np.ndarray, direction: np.ndarray, walls: np.ndarray, reach_m: float):
    """The distance along the straight course from ``start`` (2,) in the unit ``direction``
    at which the plan distance to the nearest wall point (W, 2) first falls below the body's
    radius; inf if not within ``2 reach_m``."""
    step_m = 0.1
    s = np.arange(0.0, 2.0 * reach_m + step_m, step_m)
    course = start + s[:, None] * direction
    d2 = ((course[:, None, :] - walls[None, :, :]) ** 2).sum(axis=2).min(axis=1)
    inside = np.nonzero(d2 < 0.25**2)[0]
    return float(s[inside[0]]) if len(inside) else math.inf


def _floor_and_headroom(v, is_wall, starts, mid_d: float):
    """Per start (S, 2): the floor's depth under it (NED d, the mean of the floor grid's
    vertices within 0.8 m: one 1 m grid node at least) and the least height of the ceiling
    grid above that floor within ``START_CLEARANCE_M`` (the take-off climbs under it, with
    the estimator's vertical error)."""
    grid = v[~is_wall]
    below = grid[:, 2] > mid_d
    floors = np.zeros(len(starts))
    headroom = np.zeros(len(starts))
    for k, start in enumerate(starts):
        plan = np.linalg.norm(grid[:, 0:2] - start, axis=1)
        floor = grid[below & (plan < 0.8), 2]
        ceiling = grid[~below & (plan < START_CLEARANCE_M), 2]
        if len(floor) == 0 or len(ceiling) == 0:
            continue  # no room measured: never chosen
        floors[k] = float(np.mean(floor))
        headroom[k] = floors[k] - float(np.min(ceiling))
    return floors, headroom


CAVE_ATTEMPTS = 20
"""Caves tried (seeds cave_seed, cave_seed + 1, ...) until one has a passage to start in."""


def cave_scene(cave_seed: int = 0, yaw_deg: float = 0.0, reach_m: float = 6.0):
    """A stretch of the procedural cave, started on a passage and turned (see module)."""
    if not (2.0 <= reach_m <= 40.0):
        raise ValueError(f"cave reach_m {reach_m} in [2, 40]")
    for attempt in range(CAVE_ATTEMPTS):
        found = _cave_start(int(cave_seed) + attempt, reach_m)
        if found is not None:
            break
    else:
        raise ValueError(f"cave seeds {cave_seed}+{CAVE_ATTEMPTS}: no passage to start in")
    cave, start_ne, dir_ne, floor_d, facts = found
    v = cave.vertices_ned
    turn = math.radians(float(yaw_deg)) - math.atan2(float(dir_ne[1]), float(dir_ne[0]))
    c, s = math.cos(turn), math.sin(turn)
    rot = np.array([[c, -s], [s, c]])
    moved = np.column_stack([(v[:, 0:2] - start_ne) @ rot.T, v[:, 2] - floor_d])
    f, _ = _axes(yaw_deg)
    m = MeshBuilder()
    m.add(moved, cave.triangles)
    info = {
        "scene": "cave",
        "cave_seed": int(cave_seed),
        "cave_seed_used": int(cave_seed) + attempt,
        "cave_size_m": list(CAVE_SIZE_M),
        "yaw_deg": float(yaw_deg),
        "reach_m": float(reach_m),
        "start_in_cave_ned": [float(start_ne[0]), float(start_ne[1]), floor_d],
        **facts,
        "approach_dir_ned": _ned(f),
    }
    return m, info


def _cave_start(seed: int, reach_m: float):
    """The cave of ``seed`` and its start (see module), or None if no passage sample has the
    room: (cave, start (2,), direction (2,), floor d, facts for ``info``)."""
    from sitl_shim.worlds.cave import generate_cave

    cave = generate_cave(seed, size_m=CAVE_SIZE_M, max_width_m=4.0, name="cave-stretch")
    centre = np.asarray(cave.info["centerline_ned"], dtype=np.float64)
    heading = np.asarray(cave.info["centerline_dir_ned"], dtype=np.float64)[:, 0:2]
    heading /= np.maximum(np.linalg.norm(heading, axis=1, keepdims=True), 1e-9)
    v = cave.vertices_ned
    mid_d = float(np.median(centre[:, 2]))
    # Wall points at mid-height: the walls are vertical extrusions, so their plan trace is
    # the vertices' plan positions; the floor and ceiling grids lie above and below.
    is_wall = np.zeros(len(v), dtype=bool)
    tri = cave.triangles
    normals = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    vertical = np.abs(normals[:, 2]) < 1e-6 * np.linalg.norm(normals, axis=1) + 1e-12
    is_wall[tri[vertical].ravel()] = True
    walls = np.unique(np.round(v[is_wall, 0:2], 6), axis=0)  # each wall row's plan trace
    # Both ways along the passage are candidate courses.
    starts = np.vstack([centre[:, 0:2], centre[:, 0:2]])
    dirs = np.vstack([heading, -heading])
    clear = np.sqrt(((starts[:, None, :] - walls[None, :, :]) ** 2).sum(axis=2).min(axis=1))
    floors, headroom = _floor_and_headroom(v, is_wall, starts, mid_d)
    room = (clear >= START_CLEARANCE_M) & (headroom >= FLIGHT_HEIGHT_M + START_CLEARANCE_M)
    if not np.any(room):
        return None
    hits = np.full(len(starts), math.inf)
    for k in np.nonzero(room)[0]:
        hits[k] = _first_hit_m(starts[k], dirs[k], walls, reach_m)
    # the course that meets a wall nearest reach_m ahead (any roomy one if none meets one)
    k = int(np.argmin(np.where(room, np.abs(hits - reach_m), math.inf)))
    if not np.isfinite(hits[k]):
        k = int(np.nonzero(room)[0][0])
    facts = {
        "start_clearance_m": float(clear[k]),
        "start_headroom_m": float(headroom[k]),
        "course_hit_m": float(hits[k]),
    }
    return cave, starts[k], dirs[k], float(floors[k]), facts


OBSTACLE_SCENES = {
    "scene-pillars": (pillars_scene, "a field of pillars, one on the course"),
    "scene-pole": (pole_scene, "a 4 cm pole on the course, two more behind it"),
    "scene-overhang": (overhang_scene, "a slab overhead, the course climbing into it"),
    "scene-beam": (beam_scene, "a horizontal beam across the course at flight height"),
    "scene-cave": (cave_scene, "a 30 m x 30 m stretch of the procedural cave, turned"),
}

__all__ = [
    "FLIGHT_HEIGHT_M",
    "OBSTACLE_SCENES",
    "START_CLEARANCE_M",
    "beam_scene",
    "cave_scene",
    "overhang_scene",
    "pillars_scene",
    "pole_scene",
]
