"""Worlds: built-ins, the seeded cave, mesh files and their axis mapping, world_info."""

from __future__ import annotations

import numpy as np
import pytest

from sitl_shim.worlds import BUILTIN_WORLDS, World, format_world_info, load_world, world_info
from sitl_shim.worlds.cave import generate_cave, reachable_from

SMALL_BUILTINS = ["wall", "corridor", "pillars", "window", "overhang", "demo"]


@pytest.mark.parametrize("name", SMALL_BUILTINS)
def test_builtin_worlds_have_a_ground_plane_under_the_start(name):
    # GIVEN a built-in test world
    world = load_world(name)
    # WHEN we look straight down from 1 m above the start
    from sitl_shim.truth import TruthClearance

    truth = TruthClearance(world, body_radius_m=0.0)
    # THEN the ground is 1 m below (the vehicle takes off from z_ned = 0)
    assert truth.clearance_m(world.start_ned + [0.0, 0.0, -1.0]) == pytest.approx(1.0, abs=1e-5)
    assert world.start_ned[2] == 0.0
    assert name in BUILTIN_WORLDS


def test_every_builtin_name_loads():
    # GIVEN the documented names; WHEN each loads; THEN each is a non-empty World
    for name in BUILTIN_WORLDS:
        if name == "cave":
            continue  # the full cave is covered by its own test
        world = load_world(name)
        assert isinstance(world, World)
        assert len(world.triangles) > 0
        assert world.description


def test_unknown_world_and_bad_start_are_rejected():
    with pytest.raises(ValueError, match="unknown world"):
        load_world("moon")
    with pytest.raises(ValueError, match="start"):
        load_world("wall", start_ned=[0.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="start"):
        load_world("wall", start_ned="1,2")


def test_start_override_from_string():
    world = load_world("wall", start_ned="1.5,-2,0")
    np.testing.assert_allclose(world.start_ned, [1.5, -2.0, 0.0])


def test_cave_generation_is_deterministic_per_seed():
    # GIVEN two generations with the same seed and one with another seed
    a = load_world("cave-small", seed=3)
    b = load_world("cave-small", seed=3)
    c = load_world("cave-small", seed=4)
    # THEN the same seed gives the same mesh, another seed another mesh
    np.testing.assert_array_equal(a.vertices_ned, b.vertices_ned)
    np.testing.assert_array_equal(a.triangles, b.triangles)
    np.testing.assert_array_equal(a.start_ned, b.start_ned)
    assert a.vertices_ned.shape != c.vertices_ned.shape or not np.array_equal(
        a.vertices_ned, c.vertices_ned
    )


def test_pillars_are_seeded():
    np.testing.assert_array_equal(
        load_world("pillars", seed=1).vertices_ned, load_world("pillars", seed=1).vertices_ned
    )
    assert not np.array_equal(
        load_world("pillars", seed=1).vertices_ned, load_world("pillars", seed=2).vertices_ned
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_small_cave_info_is_sane(seed):
    # GIVEN a small seeded cave
    world = load_world("cave-small", seed=seed)
    # WHEN we measure it
    info = world_info(world)
    # THEN it has the shape the generator promises
    north, east, _ = info["bounding_size_m"]
    assert 0.7 * 40.0 <= north <= 40.0 + 1e-6
    assert east == pytest.approx(60.0, abs=0.01)
    assert info["boundary_openings"] == 2  # one entrance and one exit
    assert 2.3 <= info["height_m"]["p50"] <= 3.7
    # (narrower than the through network's 2 m only in dead ends, which a small cave may
    # lack: the full cave's test keeps the paper's 0.75 m)
    assert info["width_m"]["p0"] >= 0.6  # the min-width core keeps passages flyable
    assert info["passage_length_m"] > 60.0
    assert info["triangle_count"] == len(world.triangles)
    assert info["start_yaw_deg"] == pytest.approx(90.0)
    # AND the exit is reachable from the entrance through free space, at the vehicle's width
    # too (radius + hard margin from the rock all the way), and so is most of the cave
    assert info["exit_reachable"] is True
    assert world.info["exit_reachable_at_vehicle_width"] is True
    assert world.info["vehicle_reachable_fraction"] >= 0.8
    text = format_world_info(info)
    assert "triangles" in text
    assert "width" in text


def test_flood_fill_follows_4_connectivity():
    # GIVEN two free regions joined only diagonally
    free = np.zeros((5, 5), dtype=bool)
    free[0:2, 0:2] = True
    free[2:5, 2:5] = True
    # WHEN filling from the first
    reach = reachable_from(free, (0, 0))
    # THEN the second is not reached (a diagonal touch is not a passage)
    assert reach.sum() == 4
    assert not reach[4, 4]
    free[1, 2] = True  # a 4-connected bridge
    assert reachable_from(free, (0, 0))[4, 4]
    assert not reachable_from(free, (0, 4)).any()  # seeded in rock
    with pytest.raises(ValueError, match="outside"):
        reachable_from(free, (9, 0))


def test_small_cave_start_is_inside_free_space_near_the_floor():
    from sitl_shim.truth import TruthClearance

    world = load_world("cave-small", seed=0)
    truth = TruthClearance(world, body_radius_m=0.0)
    # GIVEN the start 1.5 m above the floor THEN walls and ceiling are at least ~0.5 m away
    assert truth.clearance_m(world.start_ned + [0.0, 0.0, -1.5]) > 0.5
    # AND the floor is right under the start
    assert truth.clearance_m(world.start_ned + [0.0, 0.0, -0.1]) == pytest.approx(0.1, abs=0.05)


def test_full_cave_matches_the_paper():
    # GIVEN the default cave (paper §IV.F: 240 m x 460 m, ~3 m high, widths down to 0.75 m)
    world = load_world("cave", seed=0)
    info = world_info(world)
    north, east, _ = info["bounding_size_m"]
    # THEN its size, height, widths, openings and triangle budget match
    assert 0.9 * 240.0 <= north <= 1.1 * 240.0
    assert 0.9 * 460.0 <= east <= 1.1 * 460.0
    assert 2.7 <= info["height_m"]["p50"] <= 3.3
    assert info["width_m"]["p0"] <= 0.8
    assert info["width_m"]["p95"] >= 4.0
    assert info["boundary_openings"] == 2
    assert info["exit_reachable"] is True
    assert world.info["exit_reachable_at_vehicle_width"] is True
    assert info["passage_length_m"] > 1000.0
    assert info["triangle_count"] <= 2_000_000


def test_cave_rejects_bad_parameters():
    with pytest.raises(ValueError, match="size_m"):
        generate_cave(0, size_m=(5.0, 60.0))
    with pytest.raises(ValueError, match="size_m"):
        generate_cave(0, size_m=(900.0, 900.0))
    with pytest.raises(ValueError, match="height_m"):
        generate_cave(0, size_m=(40.0, 60.0), height_m=float("nan"))
    with pytest.raises(ValueError, match="min_width_m"):
        generate_cave(0, size_m=(40.0, 60.0), min_width_m=3.0, max_width_m=2.0)
    with pytest.raises(ValueError, match="passable_width_m"):
        generate_cave(0, size_m=(40.0, 60.0), passable_width_m=0.5)


def test_only_dead_ends_narrow_below_the_passable_width():
    # GIVEN the same seed with the through network held at 2 m, or (as before) everything
    # allowed down to the paper's 0.75 m
    wide = generate_cave(0, size_m=(40.0, 60.0))
    narrow = generate_cave(0, size_m=(40.0, 60.0), passable_width_m=0.75)
    # THEN only the held network keeps the exit reachable at the vehicle's width
    assert wide.info["exit_reachable_at_vehicle_width"] is True
    assert narrow.info["exit_reachable_at_vehicle_width"] is False
    assert wide.info["vehicle_reachable_fraction"] > narrow.info["vehicle_reachable_fraction"]


# A 2 m (x) x 4 m (y) x 1 m (z) box with its minimum corner at the origin, z-up.
_BOX_V = np.array(
    [[x, y, z] for z in (0.0, 1.0) for y in (0.0, 4.0) for x in (0.0, 2.0)], dtype=np.float64
)
_BOX_T = np.array(
    [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
     [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]]
)  # fmt: skip


def _write_ply(path):
    lines = ["ply", "format ascii 1.0", f"element vertex {len(_BOX_V)}"]
    lines += ["property float x", "property float y", "property float z"]
    lines += [f"element face {len(_BOX_T)}", "property list uchar int vertex_indices"]
    lines += ["end_header"]
    lines += [f"{x} {y} {z}" for x, y, z in _BOX_V]
    lines += [f"3 {a} {b} {c}" for a, b, c in _BOX_T]
    path.write_text("\n".join(lines) + "\n")


def _write_obj(path):
    lines = [f"v {x} {y} {z}" for x, y, z in _BOX_V]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in _BOX_T]
    path.write_text("\n".join(lines) + "\n")


def _write_stl(path):
    lines = ["solid box"]
    for tri in _BOX_T:
        a, b, c = _BOX_V[tri]
        normal = np.cross(b - a, c - a)
        normal /= np.linalg.norm(normal)
        lines += [f"facet normal {normal[0]} {normal[1]} {normal[2]}", "outer loop"]
        lines += [f"vertex {v[0]} {v[1]} {v[2]}" for v in (a, b, c)]
        lines += ["endloop", "endfacet"]
    lines.append("endsolid box")
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(("suffix", "writer"), [(".ply", _write_ply), (".obj", _write_obj),
                                                (".stl", _write_stl)])  # fmt: skip
def test_mesh_files_load_with_the_documented_axis_mapping(tmp_path, suffix, writer):
    # GIVEN a z-up box 2 m along x, 4 m along y, 1 m along z, written as a mesh file
    path = tmp_path / f"box{suffix}"
    writer(path)
    # WHEN loaded as a world
    world = load_world(str(path))
    lo, hi = world.vertices_ned.min(axis=0), world.vertices_ned.max(axis=0)
    # THEN x -> north, y -> west (east = -y), z up -> down = -z
    np.testing.assert_allclose(lo, [0.0, -4.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(hi, [2.0, 0.0, 0.0], atol=1e-6)
    # AND the default start is the bottom centre of the box; --start overrides it
    np.testing.assert_allclose(world.start_ned, [1.0, -2.0, 0.0], atol=1e-6)
    moved = load_world(str(path), start_ned=[0.5, -0.5, -0.2])
    np.testing.assert_allclose(moved.start_ned, [0.5, -0.5, -0.2])
    assert world_info(world)["triangle_count"] == 12


def test_bad_mesh_files_are_rejected(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        load_world(str(tmp_path / "missing.ply"))
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing\n")
    with pytest.raises(ValueError, match="no triangles"):
        load_world(str(empty))
