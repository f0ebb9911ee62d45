"""The cave explorer (sitl_shim.harness.explorer, issue 11 step 1): its parts, then one seeded
exploration of cave-small through the filter (slow)."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("pyoctomap")

from sitl_shim.harness.explorer import ExplorerConfig, FrontierExplorer  # noqa: E402
from sitl_shim.harness.explorer.frontiers import (  # noqa: E402
    choose_target,
    cluster_frontiers,
    frontier_mask,
)
from sitl_shim.harness.explorer.grid import FREE, OCCUPIED, UNKNOWN, combine_layers  # noqa: E402
from sitl_shim.harness.explorer.occupancy import OccupancyMap  # noqa: E402
from sitl_shim.harness.explorer.pursuit import SplinePursuit  # noqa: E402
from sitl_shim.harness.explorer.search import astar, passable, path_costs  # noqa: E402
from sitl_shim.harness.explorer.spline import smooth_path  # noqa: E402

RES = 0.2
INFLATE = ExplorerConfig().inflate_m


# -- frontiers ------------------------------------------------------------------------------
def test_frontier_is_free_next_to_unknown_only():
    lab = np.full((6, 8), UNKNOWN, dtype=np.int8)
    lab[1:5, 1:4] = FREE  # a free block; its rim touches unknown
    lab[1:5, 4] = OCCUPIED  # a wall on its east side
    lab[2:4, 2] = FREE
    mask = frontier_mask(lab)
    # the block's west, north and south rims are frontiers
    assert mask[1, 1]
    assert mask[4, 1]
    assert mask[2, 1]
    assert mask[1, 3]
    # interior cells (all 4-neighbours known) and cells next to the wall only are not
    assert not mask[2, 2]
    assert not mask[3, 2]
    assert not mask[2, 3]
    assert not mask[3, 3]
    # occupied and unknown cells are never frontiers
    assert not mask[:, 4].any()
    assert not mask[0].any()
    assert not mask[:, 5:].any()


def test_grid_edge_is_not_unknown():
    lab = np.full((3, 3), FREE, dtype=np.int8)
    assert not frontier_mask(lab).any()


def test_clusters_are_connected_components():
    mask = np.zeros((10, 10), dtype=bool)
    mask[1, 1:5] = True  # a line of 4
    mask[2, 5] = True  # diagonal neighbour of (1, 4): same cluster
    mask[7:9, 7:9] = True  # a separate block of 4
    ids, n = cluster_frontiers(mask)
    assert n == 2
    assert ids[1, 1] == ids[2, 5] != ids[7, 7]
    assert np.count_nonzero(ids == ids[1, 1]) == 5
    assert (ids[~mask] == -1).all()


def test_target_prefers_large_near_clusters_and_skips_unreachable():
    ids = np.full((1, 30), -1)
    ids[0, 5:7] = 0  # 2 cells, near: below min_cells
    ids[0, 10:20] = 1  # 10 cells at cost 10
    ids[0, 25:28] = 2  # 3 cells, unreachable
    cost = np.arange(30, dtype=float)[None, :]
    cost[0, 25:] = np.inf
    t = choose_target(ids, 3, cost, RES, min_cells=3)
    assert t is not None
    assert t.cluster_id == 1
    assert t.cell == (0, 10)
    assert t.cluster_cells == 10
    # a bigger cluster a little farther wins under the size heuristic
    ids[0, 21:25] = -1
    ids2 = np.full((1, 60), -1)
    ids2[0, 10:13] = 0  # 3 cells at cost 10
    ids2[0, 14:54] = 1  # 40 cells at cost 14
    cost2 = np.arange(60, dtype=float)[None, :]
    assert choose_target(ids2, 2, cost2, RES, min_cells=3, size_weight=0.5).cluster_id == 1
    assert choose_target(ids2, 2, cost2, RES, min_cells=3, size_weight=0.0).cluster_id == 0
    # nothing reachable -> None (the explorer's "done")
    assert choose_target(ids, 3, np.full((1, 30), np.inf), RES) is None


def test_layers_combine_occupied_first():
    lab = np.array(
        [
            [FREE, UNKNOWN, FREE, UNKNOWN],
            [OCCUPIED, UNKNOWN, FREE, FREE],
        ]
    )
    assert combine_layers(lab).tolist() == [OCCUPIED, UNKNOWN, FREE, FREE]


# -- A* ---------------------------------------------------------------------------------------
def _room(n=40):
    lab = np.full((n, n), FREE, dtype=np.int8)
    lab[0, :] = lab[-1, :] = lab[:, 0] = lab[:, -1] = OCCUPIED
    return lab


def test_astar_goes_around_an_obstacle():
    lab = _room()
    lab[0:25, 20] = OCCUPIED  # a wall with a 2.6 m way round at the bottom (i >= 25)
    ok = passable(lab, INFLATE, RES)
    path = astar(ok, (10, 10), (10, 30))
    assert len(path) > 0
    assert tuple(path[0]) == (10, 10)
    assert tuple(path[-1]) == (10, 30)
    assert ok[path[:, 0], path[:, 1]].all()
    steps = np.abs(np.diff(path, axis=0))
    assert steps.max() == 1  # 8-connected
    assert path[:, 0].max() >= 25  # went round the end of the wall
    # and the length is the optimum the Dijkstra costs give
    length = np.sum(np.where(steps.sum(axis=1) == 2, math.sqrt(2), 1.0))
    assert length == pytest.approx(path_costs(ok, (10, 10))[10, 30], rel=1e-9)


def test_astar_finds_no_path_through_a_gap_narrower_than_the_inflated_vehicle():
    # gap width in cells between two occupied cells: free cells = w, width (w + 1) * RES
    # between the occupied cells' centres
    need = 2 * INFLATE  # centre to centre
    for gap_cells, expect in ((int(need / RES) - 1, False), (int(need / RES) + 2, True)):
        lab = _room()
        lab[1:-1, 20] = OCCUPIED
        lab[18 : 18 + gap_cells, 20] = FREE
        width_m = (gap_cells + 1) * RES
        path = astar(passable(lab, INFLATE, RES), (20, 10), (20, 30))
        assert (len(path) > 0) == expect, (gap_cells, width_m)
        assert (width_m > need) == expect


def test_astar_unreachable_goal_and_bad_start():
    lab = _room()
    lab[1:-1, 20] = OCCUPIED
    ok = passable(lab, INFLATE, RES)
    assert len(astar(ok, (10, 10), (10, 30))) == 0
    assert math.isinf(path_costs(ok, (10, 10))[10, 30])
    with pytest.raises(ValueError, match="not passable"):
        astar(ok, (0, 0), (10, 10))


# -- spline and pursuit -----------------------------------------------------------------------
def _l_path():
    a = np.column_stack([np.linspace(0, 10, 51), np.zeros(51)])
    b = np.column_stack([np.full(50, 10.0), np.linspace(0.2, 10, 50)])
    return np.vstack([a, b])


def test_spline_is_smooth_and_keeps_the_ends():
    s = smooth_path(_l_path())
    assert np.allclose(s[0], [0, 0])
    assert np.allclose(s[-1], [10, 10])
    step = np.linalg.norm(np.diff(s, axis=0), axis=1)
    assert step.max() < 0.2
    # cuts the corner (10, 0) a little, never by more than the control spacing
    d_corner = np.min(np.linalg.norm(s - [10, 0], axis=1))
    assert 0.01 < d_corner < 0.6


def test_pursuit_never_reverses_and_caps_speed():
    s = smooth_path(_l_path())
    p = SplinePursuit(s, max_speed_mps=5.0)
    rng = np.random.default_rng(3)
    last = 0
    pos = np.array([0.0, 0.0])
    for k in range(1500):
        # a vehicle that sometimes is pushed back towards the start (the guard, a gust)
        v = p.command(pos)
        assert np.linalg.norm(v) <= 5.0 + 1e-9
        assert p.index >= last
        last = p.index
        back = k % 50 == 25
        pos = pos + (-2.0 * v / max(np.linalg.norm(v), 1e-9) if back else 0.02 * v)
        pos = pos + rng.normal(0, 0.05, 2)
    assert p.remaining_m < 0.5  # reached the end despite the pushes
    # placed back at the start, the progress point does not jump back
    p.command(np.array([0.0, 0.0]))
    assert p.index == last


def test_pursuit_aims_two_metres_ahead_at_five_mps_on_a_straight():
    s = np.column_stack([np.linspace(0, 30, 301), np.zeros(301)])
    p = SplinePursuit(s)
    v = p.command(np.array([5.0, 0.5]))
    assert np.allclose(p.carrot(), [7.0, 0.0], atol=0.11)
    assert np.linalg.norm(v) == pytest.approx(5.0)
    assert v[0] > 0
    assert v[1] < 0


# -- the map and the explorer on bad input ----------------------------------------------------
def test_map_rays_mark_free_and_ends_occupied():
    m = OccupancyMap((0.0, -5.0), (10.0, 5.0))
    wall = np.array([[6.0, y, z] for y in np.arange(-2, 2, 0.1) for z in (1.1, 1.5, 1.9)])
    assert m.insert(wall, [1.0, 0.0, 1.5]) == len(wall)
    assert m.labels_at(np.array([[3.0, 0.0, 1.5], [6.0, 0.0, 1.5], [8.0, 0.0, 1.5]])).tolist() == [
        FREE,
        OCCUPIED,
        UNKNOWN,
    ]
    lab = m.plan_labels()
    g = m.geometry
    assert lab[tuple(g.cell_of([3.0, 0.0]))] == FREE
    assert lab[tuple(g.cell_of([6.05, 0.05]))] == OCCUPIED


def test_explorer_survives_nan_empty_and_malformed_clouds():
    ex = FrontierExplorer((0.0, -10.0), (10.0, 0.0))
    x = np.zeros(16)
    x[:3] = (5.0, -5.0, 1.5)
    v, r = ex(0.0, x)
    assert np.all(np.isfinite(v))
    assert r == 0.0
    ex.observe(np.zeros((0, 3)), 0.0)
    ex.observe(np.full((100, 3), np.nan), 0.1)
    ex.observe(np.array([[np.inf, 0.0, 0.0], [6.0, -5.0, 1.5]]), 0.2)
    ex.observe(np.zeros((5, 2)), 0.3)
    ex.observe(np.zeros(0), 0.4)
    for t in np.arange(0.5, 3.0, 0.02):
        v, _ = ex(float(t), x)
        assert np.all(np.isfinite(v))
        assert np.linalg.norm(v) <= 5.0 + 1e-9
    bad = x.copy()
    bad[0] = np.nan
    assert np.allclose(ex(3.0, bad)[0], 0.0)


def test_explorer_heads_for_the_frontier_and_is_done_when_enclosed():
    # a closed 8 m x 4 m room seen from one end: the explorer must drive towards the unseen end
    rng = np.random.default_rng(0)
    ex = FrontierExplorer((0.0, -3.0), (12.0, 3.0))
    x = np.zeros(16)
    x[:3] = (1.5, 0.0, 1.5)
    ex(0.0, x)
    walls = []
    for px in np.arange(0.5, 9.0, 0.1):
        for z in np.arange(1.0, 2.05, 0.1):
            walls += [[px, -2.0, z], [px, 2.0, z]]
    for py in np.arange(-2.0, 2.05, 0.1):
        for z in np.arange(1.0, 2.05, 0.1):
            walls += [[0.5, py, z], [8.5, py, z]]
    walls = np.array(walls)
    near = walls[np.linalg.norm(walls[:, :2] - x[:2], axis=1) < 4.0]
    ex.observe(near + rng.normal(0, 0.01, near.shape), 0.0)
    v, _ = ex(1.0, x)  # the next plan (plans are at least 0.5 s apart)
    assert ex.target is not None
    assert v[0] > 1.0
    # the whole room seen (rays from the middle): nothing left to explore
    x[:3] = (4.5, 0.0, 1.5)
    ex(1.2, x)
    ex.observe(walls, 1.3)
    for t in np.arange(1.4, 5.0, 0.02):
        ex(float(t), x)
    assert ex.done
    assert np.allclose(ex(5.1, x)[0], 0.0)


def _first_target_centre(lo, hi):
    """The first plan's target (core x, y) in the half-seen room of the test above."""
    ex = FrontierExplorer(lo, hi)
    x = np.zeros(16)
    x[:3] = (1.5, 0.0, 1.5)
    ex(0.0, x)
    walls = [
        [px, py, z]
        for px in np.arange(0.5, 9.0, 0.1)
        for py in (-2.0, 2.0)
        for z in np.arange(1.0, 2.05, 0.1)
    ]
    walls = np.array(walls)
    ex.observe(walls[np.linalg.norm(walls[:, :2] - x[:2], axis=1) < 4.0], 0.0)
    ex(1.0, x)
    assert ex.target is not None
    return ex.map.geometry.centre_of(ex.target.cell), ex.pursuit.samples_m


def test_planning_in_the_known_window_equals_planning_on_the_whole_raster():
    # GIVEN the same scene in a tight box and in a 200 m x 200 m box (whose raster is mostly
    # unknown: the planner works in the window round what it knows)
    small, path_small = _first_target_centre((0.0, -3.0), (12.0, 3.0))
    large, path_large = _first_target_centre((-100.0, -100.0), (100.0, 100.0))
    # THEN the target and the path are the same, in world coordinates
    assert np.allclose(small, large)
    assert np.allclose(path_small, path_large)


# -- the reachable volume ----------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1])
def test_most_of_the_small_cave_is_reachable_at_the_vehicles_width(seed):
    # GIVEN a small cave, whose passages narrower than the vehicle's 0.9 m are only dead ends
    from sitl_shim.harness.cave_bench import cave_box_core, reachable_cells
    from sitl_shim.harness.explorer.grid import GridGeometry
    from sitl_shim.worlds import load_world

    world = load_world("cave-small", seed=seed)
    lo, hi = cave_box_core(world)
    # WHEN the reachable cells are measured from the mesh (distance field, flood fill)
    reach = reachable_cells(world, GridGeometry.covering(lo, hi, RES))
    # THEN most of the free plan area is reachable (seed 0 was 11 of 399 m^2 when every
    # passage could narrow to 0.75 m), and the swept cells never exceed the free area
    free_m2 = world.info["free_area_m2"]
    assert 0.5 * free_m2 < reach["area_m2"] <= free_m2


# -- one exploration of cave-small, through the filter ---------------------------------------
COVERAGE_MIN = 0.95
"""Full coverage of the reachable volume, less 5 % for discretisation: a 0.2 m cell at the
reachable region's rim (within a cell of a wall) may be unknown in one of the five band
layers because no beam crossed it there; not the last measured value."""


def _assert_explored_fully_and_safely(report: dict) -> None:
    ours = report["ours"]
    assert ours["collisions"] == 0
    assert ours["violations"] == 0
    assert ours["min_clearance_m"] >= 0.2
    assert ours["max_speed_mps"] <= 5.5  # the planner caps at 5 m/s; the autopilot overshoots
    assert ours["explored"], "the explorer should find no reachable frontier left"
    assert ours["ended_by"] == "done"  # and the flight ended there, not at the time limit
    assert ours["exploration_time_s"] < 4.0 * 60.0
    assert ours["coverage"] >= COVERAGE_MIN, ours


@pytest.mark.slow
def test_explores_cave_small_fully_and_safely_without_disturbance_or_estimate_error():
    # GIVEN cave-small seed 1, the paper preset and shim, the exact estimate and no gust
    # (was a strict xfail: the generator let through passages narrow to 0.75 m, and at 1.5 m
    # the explorer still found no path through most of them)
    from sitl_shim.harness.cave_bench import run_cave_bench

    # WHEN the explorer flies it through the filter
    report = run_cave_bench("cave-small", seed=1, minutes=4.0, gust_n=0.0, estimator="ideal")
    # THEN it maps the reachable volume, stops when done, and keeps the hard margin
    _assert_explored_fully_and_safely(report)


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason=(
        "open in issue 11 (the paper's conditions): measured on seed 1, the paper preset and"
        " shim with FilterConfig()'s defaults: explored in 122 s, coverage 0.998, filtered /"
        " desired speed 0.73, but 4 violations and 1 collision (min true clearance -0.023 m,"
        " 0.83 m above the start's floor): the paper preset's estimator tube is zero, so the"
        " px4-sih estimate's error is not in its margins"
    ),
)
def test_explores_cave_small_fully_and_safely_under_the_gust_and_the_px4_sih_estimator():
    # GIVEN the benchmark's defaults: a gust bounded by 1 N and the px4-sih estimator
    from sitl_shim.harness.cave_bench import run_cave_bench

    report = run_cave_bench("cave-small", seed=1, minutes=4.0)
    assert report["disturbance"]["bound_n"] == 1.0
    assert report["estimator"] == "px4-sih"
    _assert_explored_fully_and_safely(report)


def test_bench_cave_command_line():
    from companion.cli import _build_parser

    args = _build_parser().parse_args(
        ["bench", "cave", "--json", "--seed", "3", "--minutes", "2", "--world", "cave"]
    )
    assert (args.target, args.seed, args.minutes, args.world, args.json) == (
        "cave",
        3,
        2.0,
        "cave",
        True,
    )
    # by default the paper's 1 N gust and the px4-sih estimator, no wall-time cap
    assert (args.gust_n, args.estimator, args.max_wall_minutes) == (1.0, "px4-sih", None)
    off = _build_parser().parse_args(
        ["bench", "cave", "--gust-n", "0", "--estimator", "ideal", "--max-wall-minutes", "15"]
    )
    assert (off.gust_n, off.estimator, off.max_wall_minutes) == (0.0, "ideal", 15.0)


def test_bench_refuses_a_gust_or_wall_cap_out_of_range_before_flying():
    from sitl_shim.harness.cave_bench import run_cave_bench

    with pytest.raises(ValueError, match="gust_n"):
        run_cave_bench("cave-small", gust_n=-1.0)
    with pytest.raises(ValueError, match="max_wall_s"):
        run_cave_bench("cave-small", max_wall_s=0.0)


def test_guard_does_not_import_the_explorer():
    import subprocess
    import sys

    code = (
        "import sys, companion.cli, companion.bench, companion.core.safety_filter;"
        "print(any(m.startswith('sitl_shim') for m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
