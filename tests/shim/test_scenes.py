"""The parametric campaign scenes (``sitl_shim.worlds.scenes``): where their surfaces are.

Each check measures the built mesh (ray casts and the truth's clearance), not the builder's
own numbers: a wall where the approach meets it, a corridor's walls at +-width/2 about its
centre line, a corner's two faces meeting at the vertex, an opening exactly as wide as asked.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_shim._o3d import import_open3d
from sitl_shim.truth import TruthClearance
from sitl_shim.worlds import load_world
from sitl_shim.worlds.scenes import build_scene

FLIGHT = np.array([0.0, 0.0, -1.5])  # the take-off height above the start


def _cast(world, origin, direction) -> float:
    o3d = import_open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(world.vertices_ned.astype(np.float32)),
        o3d.core.Tensor(world.triangles.astype(np.uint32)),
    )
    rays = np.array([[*origin, *direction]], dtype=np.float32)
    return float(scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()[0])


@pytest.mark.parametrize("yaw_deg", [0.0, 37.0, 200.0])
@pytest.mark.parametrize("approach_deg", [0.0, 45.0, -70.0])
def test_the_approach_meets_the_wall_at_distance_over_cos(yaw_deg, approach_deg):
    # GIVEN a wall 6 m ahead, turned by yaw, approached off its normal
    w = load_world(f"scene-wall:distance_m=6,yaw_deg={yaw_deg},approach_deg={approach_deg}")
    # WHEN a ray flies the approach direction from the take-off point
    hit = _cast(w, FLIGHT, w.info["approach_dir_ned"])
    # THEN it meets the face after distance / cos(approach), and the start is clear
    assert hit == pytest.approx(6.0 / math.cos(math.radians(approach_deg)), abs=1e-3)
    assert TruthClearance(w).clearance_m(FLIGHT) > 1.0


def test_corridor_walls_are_width_apart_about_the_centre_line():
    # GIVEN a 1.5 m corridor at 120 deg whose centre line is 0.1 m left of the start
    w = build_scene("scene-corridor", yaw_deg=120.0, offset_m=0.1)
    f = np.array(w.info["axis_dir_ned"])
    right = np.array([-f[1], f[0], 0.0])
    inside = FLIGHT + 10.0 * f
    # THEN from 10 m along the axis: 0.85 m to the left wall, 0.65 m to the right one, the
    # roof 1.5 m up, and the axis itself is open for the corridor's length
    assert _cast(w, inside, -right) == pytest.approx(0.85, abs=1e-3)
    assert _cast(w, inside, right) == pytest.approx(0.65, abs=1e-3)
    assert _cast(w, inside, [0.0, 0.0, -1.0]) == pytest.approx(1.5, abs=1e-3)
    assert math.isinf(_cast(w, FLIGHT, f))


@pytest.mark.parametrize("opening_deg", [60.0, 90.0, 120.0])
def test_corner_faces_meet_at_the_vertex(opening_deg):
    # GIVEN a concave corner 5 m ahead
    w = build_scene("scene-corner", distance_m=5.0, yaw_deg=-30.0, opening_deg=opening_deg)
    vertex = np.array(w.info["vertex_ned"]) + FLIGHT
    bisector = np.array(w.info["bisector_ned"])
    truth = TruthClearance(w, body_radius_m=0.0)
    # THEN the bisector reaches the vertex, and a point 1 m inside it is sin(opening / 2) m
    # from both faces (no gap, no bulge at the vertex)
    assert _cast(w, FLIGHT, -bisector) == pytest.approx(5.0, abs=1e-3)
    expected = math.sin(math.radians(opening_deg / 2.0))
    assert truth.clearance_m(vertex + bisector) == pytest.approx(expected, abs=1e-4)


@pytest.mark.parametrize("kind", ["window", "slot"])
@pytest.mark.parametrize("width_m", [0.6, 1.3])
def test_opening_is_as_wide_as_asked(kind, width_m):
    # GIVEN a wall 4 m ahead at 75 deg with an opening, the course 0.1 m right of its centre
    w = build_scene(
        "scene-opening", distance_m=4.0, yaw_deg=75.0, width_m=width_m, kind=kind, offset_m=0.1
    )
    centre = np.array(w.info["opening_centre_ned"])
    centre[2] = FLIGHT[2]
    normal = np.array(w.info["face_normal_ned"])
    right = np.array([-normal[1], normal[0], 0.0])  # along the face
    truth = TruthClearance(w, body_radius_m=0.0)
    # THEN the flown course passes the wall, and in the opening's plane its centre is
    # width / 2 from the edges (a window's sill and lintel too, at 1.5 m up)
    assert math.isinf(_cast(w, FLIGHT, w.info["approach_dir_ned"]))
    assert truth.clearance_m(centre - 0.15 * normal) == pytest.approx(width_m / 2.0, abs=1e-4)
    assert _cast(w, centre - 0.15 * normal, right) == pytest.approx(width_m / 2.0, abs=1e-3)
    up = _cast(w, centre - 0.15 * normal, [0.0, 0.0, -1.0])
    assert up == pytest.approx(width_m / 2.0, abs=1e-3) if kind == "window" else up > 3.0


def test_scene_specs_name_their_parameters():
    w = load_world("scene-opening:width_m=0.8,kind=slot,distance_m=5")
    assert w.info["kind"] == "slot"
    assert w.info["width_m"] == 0.8
    assert load_world(w.name).info == w.info  # the name is a spec that builds it again
    with pytest.raises(ValueError, match="unknown scene"):
        load_world("scene-tunnel")
    with pytest.raises(ValueError, match="key=value"):
        load_world("scene-wall:distance_m")
    with pytest.raises(ValueError, match="scene 'scene-wall'"):
        load_world("scene-wall:depth_m=3")
    with pytest.raises(ValueError, match="opening kind"):
        load_world("scene-opening:kind=door")
