"""Parametric test scenes for campaigns: a wall, a corridor, a concave corner, an opening.

Each builder returns a :class:`~sitl_shim.worlds.World` (NED, metres) over the built-ins'
ground plane, with the vehicle starting at the origin heading north (yaw 0), and the scene
turned by ``yaw_deg`` about the vertical: its own "forward" axis f = (cos yaw, sin yaw, 0)
points from the start at the obstacle, "right" r = (-sin yaw, cos yaw, 0). ``info`` says
where the obstacle is and ``approach_dir_ned``, the unit direction in which a run should fly
(towards, into or along the obstacle), so a campaign can pose the same flight at any angle.

- ``scene-wall``: a wall face ``distance_m`` ahead along f, approached at ``approach_deg``
  off its normal (0 head-on; 70 mostly along it), the face centred where that course meets
  it and ``half_width_m`` wide on each side of that point;
- ``scene-corridor``: a ``width_m`` (1.5 m) wide, ``height_m`` high roofed passage along f,
  its mouth ``mouth_m`` ahead, its centre line ``offset_m`` to the left of the start (so the
  start is ``offset_m`` right of the centre), flown ``approach_deg`` off its axis;
- ``scene-corner``: a concave corner whose vertex is ``distance_m`` ahead, its two walls
  ``opening_deg`` apart, symmetric about f, flown ``approach_deg`` off the bisector;
- ``scene-opening``: a wall ``distance_m`` ahead with an opening ``width_m`` wide, a
  ``window`` (square, centred ``centre_height_m`` up) or a ``slot`` (from the ground to the
  top), approached at ``approach_deg`` off the normal, the course passing ``offset_m`` right of
  the opening's centre.

``load_world("scene-wall:distance_m=8,yaw_deg=30,approach_deg=45")`` builds one by name with
keyword parameters, so the simulator's command line flies the same scene
(``sitl-shim --world 'scene-opening:width_m=0.8,kind=slot'``).

More scenes (pillar fields, thin poles, overhangs, low beams, cave stretches) are in
:mod:`sitl_shim.worlds.obstacle_scenes`; ``build_scene`` knows both.

Walls are closed boxes (``MeshBuilder``), 0.3 m thick (0.2 m for the corridor, as the
built-in one), 5 m high unless said otherwise.
"""

from __future__ import annotations

import math

import numpy as np

from sitl_shim.worlds.builtin import MeshBuilder

WALL_HEIGHT_M = 5.0
WALL_THICKNESS_M = 0.3


def _axes(yaw_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(forward, right) horizontal unit vectors (north, east) of a scene turned by yaw."""
    y = math.radians(float(yaw_deg))
    return np.array([math.cos(y), math.sin(y)]), np.array([-math.sin(y), math.cos(y)])


def _turn(v: np.ndarray, deg: float) -> np.ndarray:
    """(north, east) vector turned by ``deg`` towards the east (clockwise seen from above)."""
    a = math.radians(float(deg))
    c, s = math.cos(a), math.sin(a)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def _ned(v_ne: np.ndarray, d: float = 0.0) -> list[float]:
    return [float(v_ne[0]), float(v_ne[1]), float(d)]


def yawed_box(
    m: MeshBuilder,
    centre_ne: np.ndarray,
    half_along_m: float,
    half_across_m: float,
    top_d_m: float,
    bottom_d_m: float,
    yaw_rad: float,
) -> None:
    """A box standing on the vertical from ``top_d_m`` (< ``bottom_d_m``, NED down) to
    ``bottom_d_m``, its long horizontal axis at ``yaw_rad`` (from north towards east)."""
    if not (half_along_m > 0.0 and half_across_m > 0.0 and top_d_m < bottom_d_m):
        raise ValueError(
            f"box needs positive half sizes and top < bottom, got {half_along_m}, "
            f"{half_across_m}, {top_d_m}, {bottom_d_m}"
        )
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    along = np.array([c, s])
    across = np.array([-s, c])
    corners = []
    for i in range(8):
        a = half_along_m if i & 1 else -half_along_m
        b = half_across_m if i & 2 else -half_across_m
        d = bottom_d_m if i & 4 else top_d_m
        ne = centre_ne + a * along + b * across
        corners.append([ne[0], ne[1], d])
    # Same corner numbering as the unit cube's (bit 0 along, bit 1 across, bit 2 down);
    # the winding of a box is irrelevant to ray casting and unsigned distance.
    from sitl_shim.worlds.builtin import _CUBE_TRIANGLES

    m.add(np.array(corners), _CUBE_TRIANGLES)


def wall_from_face(
    m: MeshBuilder,
    a_ne: np.ndarray,
    b_ne: np.ndarray,
    into_ne: np.ndarray,
    thickness_m: float = WALL_THICKNESS_M,
    top_d_m: float = -WALL_HEIGHT_M,
    bottom_d_m: float = 0.0,
) -> None:
    """A wall whose face is the segment a -> b, ``thickness_m`` deep in direction ``into_ne``
    (a horizontal unit vector normal to the face, away from the side it is seen from)."""
    a = np.asarray(a_ne, dtype=np.float64)
    b = np.asarray(b_ne, dtype=np.float64)
    d = b - a
    length = float(np.linalg.norm(d))
    centre = 0.5 * (a + b) + 0.5 * thickness_m * np.asarray(into_ne, dtype=np.float64)
    yaw = math.atan2(float(d[1]), float(d[0]))
    yawed_box(m, centre, 0.5 * length, 0.5 * thickness_m, top_d_m, bottom_d_m, yaw)


def wall_scene(
    distance_m: float = 8.0,
    yaw_deg: float = 0.0,
    approach_deg: float = 0.0,
    half_width_m: float = 40.0,
    height_m: float = WALL_HEIGHT_M,
):
    """A wall ``distance_m`` ahead, approached ``approach_deg`` off its normal (see module)."""
    if not (0.5 <= distance_m <= 80.0 and 0.0 <= abs(approach_deg) <= 85.0):
        raise ValueError(f"wall distance_m {distance_m} in [0.5, 80], |approach_deg| <= 85")
    f, r = _axes(yaw_deg)
    hit = distance_m * f + distance_m * math.tan(math.radians(approach_deg)) * r
    m = MeshBuilder()
    m.ground()
    wall_from_face(m, hit - half_width_m * r, hit + half_width_m * r, f, top_d_m=-height_m)
    approach = _turn(f, approach_deg)
    info = {
        "scene": "wall",
        "distance_m": float(distance_m),
        "approach_deg": float(approach_deg),
        "yaw_deg": float(yaw_deg),
        "face_point_ned": _ned(hit),
        "face_normal_ned": _ned(-f),
        "approach_dir_ned": _ned(approach),
    }
    return m, info


def corridor_scene(
    yaw_deg: float = 0.0,
    approach_deg: float = 0.0,
    offset_m: float = 0.0,
    width_m: float = 1.5,
    height_m: float = 3.0,
    length_m: float = 70.0,
    mouth_m: float = 3.0,
):
    """A roofed passage along f, its mouth ``mouth_m`` ahead (see module)."""
    if not (0.6 <= width_m <= 10.0 and 1.0 <= height_m <= 20.0 and 1.0 <= length_m <= 190.0):
        raise ValueError(f"corridor width_m {width_m}, height_m {height_m}, length_m {length_m}")
    f, r = _axes(yaw_deg)
    thick = 0.2
    centre = -float(offset_m) * r  # the start is offset_m right of the centre line
    p0 = centre + mouth_m * f
    p1 = p0 + length_m * f
    half = 0.5 * width_m
    m = MeshBuilder()
    m.ground()
    wall_from_face(m, p0 - half * r, p1 - half * r, -r, thick, -height_m)
    wall_from_face(m, p0 + half * r, p1 + half * r, r, thick, -height_m)
    roof_centre = 0.5 * (p0 + p1)
    yaw = math.radians(yaw_deg)
    yawed_box(m, roof_centre, 0.5 * length_m, half + thick, -height_m - thick, -height_m, yaw)
    info = {
        "scene": "corridor",
        "width_m": float(width_m),
        "height_m": float(height_m),
        "length_m": float(length_m),
        "mouth_m": float(mouth_m),
        "offset_m": float(offset_m),
        "approach_deg": float(approach_deg),
        "yaw_deg": float(yaw_deg),
        "axis_dir_ned": _ned(f),
        "mouth_centre_ned": _ned(p0),
        "approach_dir_ned": _ned(_turn(f, approach_deg)),
    }
    return m, info


def corner_scene(
    distance_m: float = 8.0,
    yaw_deg: float = 0.0,
    opening_deg: float = 90.0,
    approach_deg: float = 0.0,
    height_m: float = WALL_HEIGHT_M,
):
    """A concave corner ``distance_m`` ahead, walls ``opening_deg`` apart (see module)."""
    if not (0.5 <= distance_m <= 80.0 and 20.0 <= opening_deg <= 160.0):
        raise ValueError(f"corner distance_m {distance_m} in [0.5, 80], opening_deg in [20, 160]")
    f, _ = _axes(yaw_deg)
    vertex = distance_m * f
    half = 0.5 * float(opening_deg)
    length = distance_m / math.cos(math.radians(half)) + 10.0
    m = MeshBuilder()
    m.ground()
    for sign in (-1.0, 1.0):
        d = _turn(-f, sign * half)  # along the face, from the vertex back past the start
        into = _turn(d, sign * 90.0)  # away from the inside of the corner
        # Each face runs a thickness past the vertex, into the other wall: a closed corner.
        wall_from_face(
            m, vertex - WALL_THICKNESS_M * d, vertex + length * d, into, top_d_m=-height_m
        )
    info = {
        "scene": "corner",
        "distance_m": float(distance_m),
        "opening_deg": float(opening_deg),
        "approach_deg": float(approach_deg),
        "yaw_deg": float(yaw_deg),
        "vertex_ned": _ned(vertex),
        "bisector_ned": _ned(-f),
        "approach_dir_ned": _ned(_turn(f, approach_deg)),
    }
    return m, info


OPENING_KINDS = ("window", "slot")


def opening_scene(
    distance_m: float = 8.0,
    yaw_deg: float = 0.0,
    width_m: float = 1.2,
    kind: str = "window",
    approach_deg: float = 0.0,
    offset_m: float = 0.0,
    centre_height_m: float = 1.5,
    half_width_m: float = 20.0,
    height_m: float = WALL_HEIGHT_M,
):
    """A wall ``distance_m`` ahead with a window or a slot ``width_m`` wide (see module)."""
    if kind not in OPENING_KINDS:
        raise ValueError(f"opening kind {kind!r}: one of {', '.join(OPENING_KINDS)}")
    if not (0.5 <= distance_m <= 80.0 and 0.05 <= width_m <= 10.0):
        raise ValueError(f"opening distance_m {distance_m} in [0.5, 80], width_m in [0.05, 10]")
    low = centre_height_m - 0.5 * width_m
    high = centre_height_m + 0.5 * width_m
    if kind == "window" and not (low > 0.0 and high < height_m):
        raise ValueError(f"window of {width_m} m at {centre_height_m} m leaves the wall")
    f, r = _axes(yaw_deg)
    course = distance_m * f + distance_m * math.tan(math.radians(approach_deg)) * r
    centre = course - float(offset_m) * r  # the course passes offset_m right of the centre
    half = 0.5 * width_m
    m = MeshBuilder()
    m.ground()
    wall_from_face(m, centre - half_width_m * r, centre - half * r, f, top_d_m=-height_m)
    wall_from_face(m, centre + half * r, centre + half_width_m * r, f, top_d_m=-height_m)
    if kind == "window":
        # Sill and lintel span the gap (a little into the side walls: no seam).
        a, b = centre - (half + 0.05) * r, centre + (half + 0.05) * r
        wall_from_face(m, a, b, f, top_d_m=-low, bottom_d_m=0.0)
        wall_from_face(m, a, b, f, top_d_m=-height_m, bottom_d_m=-high)
    info = {
        "scene": "opening",
        "kind": kind,
        "distance_m": float(distance_m),
        "width_m": float(width_m),
        "approach_deg": float(approach_deg),
        "offset_m": float(offset_m),
        "centre_height_m": float(centre_height_m),
        "yaw_deg": float(yaw_deg),
        "opening_centre_ned": _ned(centre, -centre_height_m if kind == "window" else 0.0),
        "face_normal_ned": _ned(-f),
        "approach_dir_ned": _ned(_turn(f, approach_deg)),
    }
    return m, info


SCENES = {
    "scene-wall": (wall_scene, "a wall at any distance, angle and heading"),
    "scene-corridor": (corridor_scene, "a roofed passage (1.5 m wide by default), any heading"),
    "scene-corner": (corner_scene, "a concave corner, walls opening_deg apart"),
    "scene-opening": (opening_scene, "a wall with a window or a slot of any width"),
}


def _parse_params(text: str) -> dict:
    params: dict = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        key, sep, value = part.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"scene parameter {part!r}: expected key=value")
        value = value.strip()
        try:
            params[key.strip()] = float(value)
        except ValueError:
            params[key.strip()] = value
    return params


def build_scene(name: str, **params):
    """The World of scene ``name`` (a key of :data:`SCENES`) with keyword parameters."""
    from sitl_shim.worlds import World
    from sitl_shim.worlds.obstacle_scenes import OBSTACLE_SCENES

    table = {**SCENES, **OBSTACLE_SCENES}
    if name not in table:
        raise ValueError(f"unknown scene {name!r}: one of {', '.join(table)}")
    builder, description = table[name]
    try:
        m, info = builder(**params)
    except TypeError as exc:
        raise ValueError(f"scene {name!r}: {exc}") from None
    vertices, triangles = m.build()
    args = ",".join(
        f"{k}={v:.10g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items()
    )
    return World(
        name=f"{name}:{args}" if args else name,
        vertices_ned=vertices,
        triangles=triangles,
        start_ned=np.zeros(3),
        start_yaw_rad=0.0,
        description=description,
        info=info,
    )


def scene_from_spec(spec: str):
    """``"scene-NAME"`` or ``"scene-NAME:key=value,key=value"`` -> World (see module)."""
    name, _, rest = spec.partition(":")
    return build_scene(name, **_parse_params(rest))


__all__ = [
    "OPENING_KINDS",
    "SCENES",
    "build_scene",
    "corner_scene",
    "corridor_scene",
    "opening_scene",
    "scene_from_spec",
    "wall_from_face",
    "wall_scene",
    "yawed_box",
]
