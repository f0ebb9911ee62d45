"""Cloud memory (DESIGN §3.8): ageing, de-duplication, bounds and bad input, time injected."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.core.cloud_memory import CloudMemory, SensorView
from companion.core.spatial_index import PointIndex

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def voxels_of(points: np.ndarray, voxel_m: float) -> set[tuple[int, ...]]:
    return {tuple(v) for v in np.floor(points / voxel_m).astype(np.int64).tolist()}


# ------------------------------------------------------------------------------------------
# Ageing
# ------------------------------------------------------------------------------------------


def test_snapshot_ageing_at_the_exact_boundary():
    # GIVEN one scan at t = 10 s and max_age = 2 s
    mem = CloudMemory(voxel_m=0.1, max_age_s=2.0)
    mem.insert(np.array([[1.05, 0.05, 0.05]]), 10.0)
    # WHEN snapshots are taken exactly at the age limit and one ulp later
    at_limit, newest, oldest = mem.snapshot(12.0, [0, 0, 0])
    past, newest_past, _ = mem.snapshot(np.nextafter(12.0, math.inf), [0, 0, 0])
    # THEN age == max_age is still kept, anything older is dropped (and stamps fail closed)
    assert at_limit.shape == (1, 3)
    assert (newest, oldest) == (10.0, 10.0)
    assert past.shape == (0, 3)
    assert newest_past == -math.inf


def test_insert_evicts_voxels_aged_against_the_newest_scan():
    # GIVEN a voxel seen at t = 10 s
    mem = CloudMemory(voxel_m=0.1, max_age_s=2.0)
    mem.insert(np.array([[0.05, 0.05, 0.05]]), 10.0)
    # WHEN a scan elsewhere arrives exactly at the age limit, then one just past it
    mem.insert(np.array([[5.05, 0.05, 0.05]]), 12.0)
    size_at_limit = mem.size
    mem.insert(np.array([[9.05, 0.05, 0.05]]), np.nextafter(12.0, math.inf))
    # THEN the first voxel survives the first and is evicted by the second
    assert size_at_limit == 2
    assert mem.size == 2
    assert mem.evicted == 1
    pts, _, _ = mem.snapshot(12.5, [5, 0, 0], radius_m=100.0)
    assert voxels_of(pts, 0.1) == {(50, 0, 0), (90, 0, 0)}


def test_scan_older_than_newest_by_more_than_max_age_is_rejected():
    # GIVEN a scan at t = 10 s
    mem = CloudMemory(voxel_m=0.1, max_age_s=2.0)
    mem.insert(np.zeros((1, 3)) + 0.05, 10.0)
    # WHEN scans arrive stamped exactly max_age older, and older still
    accepted = mem.insert(np.array([[1.05, 0.05, 0.05]]), 8.0)
    rejected = mem.insert(np.array([[2.05, 0.05, 0.05], [3.05, 0, 0]]), np.nextafter(8.0, 0.0))
    # THEN the first is accepted, the second rejected as a whole and counted
    assert accepted == 1
    assert rejected == 0
    assert mem.rejected_scans == 1
    assert mem.rejected == 2
    assert mem.size == 2
    assert mem.newest_stamp_s == 10.0


# ------------------------------------------------------------------------------------------
# De-duplication
# ------------------------------------------------------------------------------------------


def test_dedup_keeps_the_newest_observation():
    # GIVEN a voxel observed at t = 1 s
    mem = CloudMemory(voxel_m=0.1, max_age_s=5.0)
    assert mem.insert(np.array([[0.01, 0.01, 0.01], [0.03, 0.01, 0.01]]), 1.0) == 1
    # WHEN the same voxel is seen again at t = 2 s, then a late scan from t = 1.5 s arrives
    assert mem.insert(np.array([[0.09, 0.09, 0.09]]), 2.0) == 1
    late = mem.insert(np.array([[0.05, 0.05, 0.05], [1.05, 0.05, 0.05]]), 1.5)
    # THEN the voxel keeps the t = 2 s point and stamp; the late scan only adds its new voxel
    assert late == 1
    assert mem.size == 2
    pts, newest, oldest = mem.snapshot(2.0, [0, 0, 0])
    assert (newest, oldest) == (2.0, 1.5)
    np.testing.assert_array_equal(pts[0], [0.09, 0.09, 0.09])
    assert mem.inserted == 3
    # AND a refresh resets the voxel's age: first seen 2.9 s ago, refreshed 1.9 s ago, kept
    short = CloudMemory(voxel_m=0.1, max_age_s=2.0)
    short.insert(np.array([[0.01, 0.01, 0.01]]), 1.0)
    short.insert(np.array([[0.09, 0.09, 0.09]]), 2.0)
    kept, _, _ = short.snapshot(3.9, [0, 0, 0])
    np.testing.assert_array_equal(kept, [[0.09, 0.09, 0.09]])


def test_voxel_representative_is_the_scan_centroid_in_that_voxel():
    mem = CloudMemory(voxel_m=1.0)
    mem.insert(np.array([[0.2, 0.2, 0.2], [0.4, 0.6, 0.8]]), 0.0)
    pts, _, _ = mem.snapshot(0.0, [0, 0, 0])
    np.testing.assert_allclose(pts, [[0.3, 0.4, 0.5]], atol=1e-15)


# ------------------------------------------------------------------------------------------
# Bounds
# ------------------------------------------------------------------------------------------


def test_storage_bound_evicts_oldest_then_farthest():
    # GIVEN a memory for 5 points per snapshot (10 stored) and 8 voxels seen at t = 0 ...
    mem = CloudMemory(voxel_m=1.0, max_age_s=10.0, max_points=5)
    old = np.array([[x + 0.5, 0.5, 0.5] for x in range(8)])
    mem.insert(old, 0.0, origin_m=[0, 0, 0])
    # WHEN 6 new voxels arrive at t = 1 with origin near x = 0
    new = np.array([[0.5, y + 1.5, 0.5] for y in range(6)])
    mem.insert(new, 1.0, origin_m=[0, 0, 0])
    # THEN storage holds 10: all 6 new, plus the 4 old ones nearest the origin
    assert mem.size == 10
    assert mem.evicted == 4
    pts, _, _ = mem.snapshot(1.0, [0, 0, 0], radius_m=100.0)
    assert pts.shape == (5, 3)
    # AND the snapshot (5) keeps the 5 newest nearest the snapshot centre
    assert voxels_of(pts, 1.0) == {(0, y + 1, 0) for y in range(5)}


def test_snapshot_bound_uses_the_snapshot_center():
    # GIVEN 8 equally old voxels along x and a 4-point snapshot bound
    mem = CloudMemory(voxel_m=1.0, max_age_s=10.0, max_points=4)
    mem.insert(np.array([[x + 0.5, 0.5, 0.5] for x in range(8)]), 0.0)
    # WHEN a snapshot is centred at the far end
    pts, _, _ = mem.snapshot(0.0, [8.0, 0.5, 0.5], radius_m=100.0)
    # THEN it keeps the 4 nearest to that centre
    assert voxels_of(pts, 1.0) == {(x, 0, 0) for x in range(4, 8)}


def test_snapshot_radius_and_build_index():
    mem = CloudMemory(voxel_m=0.1, radius_m=5.0)
    mem.insert(np.array([[1.05, 0.05, 0.05], [7.05, 0.05, 0.05]]), 0.0)
    default, _, _ = mem.snapshot(0.0, [0, 0, 0])
    wide, _, _ = mem.snapshot(0.0, [0, 0, 0], radius_m=10.0)
    index = mem.build_index(0.0, [0, 0, 0], crop_radius_m=3.0)
    assert default.shape[0] == 1
    assert wide.shape[0] == 2
    assert isinstance(index, PointIndex)
    assert index.size == 1
    assert index.nearest([0.0, 0.0, 0.0])[0] == pytest.approx(math.hypot(1.05, 0.05, 0.05))


# ------------------------------------------------------------------------------------------
# Bad input
# ------------------------------------------------------------------------------------------


def test_non_finite_points_are_rejected_and_counted():
    mem = CloudMemory()
    n = mem.insert(np.array([[np.nan, 0, 0], [0.05, 0.05, 0.05], [0, -np.inf, 0]]), 0.0)
    assert n == 1
    assert mem.rejected == 2
    assert mem.size == 1


def test_a_scan_without_usable_points_does_not_age_out_the_memory():
    # GIVEN a voxel seen at t = 0 s
    mem = CloudMemory(max_age_s=2.0)
    mem.insert(np.array([[0.05, 0.05, 0.05]]), 0.0)
    # WHEN an all-NaN scan stamped t = 10 s arrives
    assert mem.insert(np.full((5, 3), np.nan), 10.0) == 0
    # THEN it is counted but neither advances time nor evicts the voxel
    assert mem.rejected == 5
    assert mem.newest_stamp_s == 0.0
    assert mem.size == 1


def test_points_beyond_the_key_range_are_rejected_and_counted():
    mem = CloudMemory(voxel_m=0.1)
    n = mem.insert(np.array([[2e5, 0, 0], [0.05, 0.05, 0.05]]), 0.0)
    assert n == 1
    assert mem.rejected == 1


@pytest.mark.parametrize("bad", [np.zeros((3, 2)), np.zeros(3), np.array([["x", "y", "z"]])])
def test_wrong_shapes_raise(bad):
    with pytest.raises(ValueError, match="points_world"):
        CloudMemory().insert(bad, 0.0)


def test_bad_times_and_parameters_raise():
    mem = CloudMemory()
    with pytest.raises(ValueError, match="stamp_s"):
        mem.insert(np.zeros((1, 3)), math.nan)
    with pytest.raises(ValueError, match="now_s"):
        mem.snapshot(math.inf, [0, 0, 0])
    with pytest.raises(ValueError, match="center_m"):
        mem.snapshot(0.0, [0, 0])
    for kwargs in ({"voxel_m": 0.0}, {"max_age_s": -1.0}, {"max_points": 0}, {"radius_m": 0}):
        with pytest.raises(ValueError, match=next(iter(kwargs))):
            CloudMemory(**kwargs)


def test_empty_memory_and_clear():
    mem = CloudMemory()
    pts, newest, oldest = mem.snapshot(0.0, [0, 0, 0])
    assert pts.shape == (0, 3)
    assert newest == oldest == -math.inf
    assert mem.insert(np.empty((0, 3)), 1.0) == 0
    mem.insert(np.ones((1, 3)), 2.0)
    mem.clear()
    assert mem.size == 0
    assert mem.newest_stamp_s == -math.inf
    assert mem.build_index(5.0, [0, 0, 0], 10.0).is_empty


# ------------------------------------------------------------------------------------------
# Property: against a dictionary reference model
# ------------------------------------------------------------------------------------------

scans = st.lists(
    st.tuples(
        st.lists(st.tuples(*[st.integers(min_value=-4, max_value=4)] * 3), min_size=0, max_size=12),
        st.integers(min_value=0, max_value=12),  # stamp in half-seconds
    ),
    min_size=1,
    max_size=10,
)


@SETTINGS
@given(scans=scans, now_half_s=st.integers(min_value=0, max_value=16))
def test_matches_a_dictionary_reference(scans, now_half_s):
    # GIVEN a sequence of scans on a 1 m lattice (points at voxel centres), stamps in any order
    voxel = 1.0
    max_age = 2.0
    mem = CloudMemory(voxel_m=voxel, max_age_s=max_age, max_points=10_000)
    ref: dict[tuple[int, int, int], float] = {}
    newest = -math.inf
    for cells, half_s in scans:
        stamp = 0.5 * half_s
        pts = np.array(cells, dtype=np.float64).reshape(-1, 3) + 0.5
        # WHEN each is inserted
        changed = mem.insert(pts, stamp)
        # THEN the reference model agrees on what changed
        if newest - stamp > max_age or not cells:
            assert changed == 0
            continue
        newest = max(newest, stamp)
        expected = 0
        for cell in set(cells):
            if cell not in ref or ref[cell] <= stamp:
                ref[cell] = stamp
                expected += 1
        ref = {c: s for c, s in ref.items() if newest - s <= max_age}
        assert changed == expected
        assert mem.size == len(ref)
    # AND a snapshot holds exactly the reference voxels that are young at `now`
    now = 0.5 * now_half_s
    pts, new_s, old_s = mem.snapshot(now, [0, 0, 0], radius_m=100.0)
    young = {c: s for c, s in ref.items() if now - s <= max_age}
    assert voxels_of(pts, voxel) == set(young)
    if young:
        assert (new_s, old_s) == (max(young.values()), min(young.values()))
    else:
        assert (new_s, old_s) == (-math.inf, -math.inf)


# ------------------------------------------------------------------------------------------
# Why the memory exists (DESIGN §3.8): a +-15 degree lidar cannot see the floor below it
# ------------------------------------------------------------------------------------------


def vlp16_scan_in_corridor(position: np.ndarray) -> np.ndarray:
    """Ray-cast 16 rings (-15..+15 deg) x 360 azimuths against floor z=-1, ceiling z=1.5,
    walls y=+-3 (world frame, z up), from ``position``."""
    el = np.deg2rad(np.linspace(-15.0, 15.0, 16))[:, None]
    az = np.deg2rad(np.arange(0.0, 360.0, 1.0))[None, :]
    d = np.stack(
        [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) * np.ones_like(az)],
        axis=-1,
    ).reshape(-1, 3)
    with np.errstate(divide="ignore"):
        t_z = np.where(d[:, 2] < 0, (-1.0 - position[2]) / d[:, 2], (1.5 - position[2]) / d[:, 2])
        t_y = np.where(d[:, 1] < 0, (-3.0 - position[1]) / d[:, 1], (3.0 - position[1]) / d[:, 1])
    t = np.minimum(np.where(t_z > 0, t_z, np.inf), np.where(t_y > 0, t_y, np.inf))
    t = np.minimum(t, 100.0)
    return position + t[:, None] * d


def test_memory_recovers_the_floor_a_single_scan_cannot_see():
    # GIVEN a vehicle flying at 2 m/s down a corridor, 1 m above the floor, scanning at 10 Hz
    mem = CloudMemory(voxel_m=0.05, max_age_s=2.0)
    position = np.zeros(3)
    for step in range(21):
        stamp = 0.1 * step
        position = np.array([2.0 * stamp, 0.0, 0.0])
        scan = vlp16_scan_in_corridor(position)
        mem.insert(scan, stamp, origin_m=position)
    # WHEN the nearest obstacle is asked from the last scan alone and from the memory
    single = PointIndex.build(scan).nearest(position)[0]
    remembered = mem.build_index(stamp, position, crop_radius_m=10.0).nearest(position)[0]
    # THEN the single scan sees only the walls (every hit is >= 3 m away: the walls are at
    # y = +-3 m, and the -15 deg ring meets the floor 1 / sin(15 deg) = 3.9 m out); the
    # memory knows the floor 1 m below
    assert single >= 3.0 - 1e-9
    assert remembered == pytest.approx(1.0, abs=0.05 * math.sqrt(3.0))


@SETTINGS
@given(
    scans=st.lists(
        st.lists(st.tuples(*[st.integers(-6, 6)] * 3), min_size=1, max_size=15),
        min_size=1,
        max_size=8,
    ),
    max_points=st.integers(1, 12),
    center=st.tuples(*[st.integers(-6, 6)] * 3),
)
def test_bounds_keep_the_newest_voxels(scans, max_points, center):
    # GIVEN scans at increasing stamps and a small size bound
    mem = CloudMemory(voxel_m=1.0, max_age_s=100.0, max_points=max_points)
    last_seen: dict[tuple[int, int, int], float] = {}
    for step, cells in enumerate(scans):
        mem.insert(np.array(cells, dtype=np.float64) + 0.5, float(step))
        for cell in cells:
            last_seen[cell] = float(step)
        # THEN storage never exceeds twice the snapshot bound
        assert mem.size <= 2 * max_points
    # WHEN a snapshot is taken
    pts, newest, oldest = mem.snapshot(float(len(scans)), np.array(center) + 0.5, 1e3)
    kept = voxels_of(pts, 1.0)
    # THEN it respects the bound, and nothing left out is newer than anything kept
    assert len(kept) == min(max_points, mem.size)
    dropped = [s for c, s in last_seen.items() if c not in kept]
    if dropped and kept:
        assert max(dropped) <= oldest
    # AND the newest scan's voxels are all present when they fit
    newest_cells = set(scans[-1])
    if len(newest_cells) <= max_points:
        assert newest_cells <= kept


# ------------------------------------------------------------------------------------------
# Blind zones: what the sensor could not see is not evidence of free space (SensorView)
# ------------------------------------------------------------------------------------------


def _vlp16_view(origin) -> SensorView:
    return SensorView(origin_m=origin, rotation_world_from_sensor=np.eye(3))


def _floor_patch(half_m: float) -> np.ndarray:
    xs = np.arange(-half_m, half_m, 0.1) + 0.05
    xx, yy = np.meshgrid(xs, xs)
    return np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])


def _hover_over_floor(mem: CloudMemory, *, with_view: bool, until_s: float) -> None:
    # The floor under the vehicle was seen from afar at t = 0; hovering 1.5 m above it, a
    # +-15 degree lidar only returns floor points farther than 1.5 / tan(15 deg) = 5.6 m.
    origin = np.array([0.0, 0.0, 1.5])
    mem.insert(_floor_patch(2.0), 0.0)
    ring = _floor_patch(12.0)
    ring = ring[np.hypot(ring[:, 0], ring[:, 1]) > 6.0]
    for k in range(1, int(round(until_s / 0.1)) + 1):
        view = _vlp16_view(origin) if with_view else None
        mem.insert(ring, k * 0.1, origin, view=view)


def test_blind_floor_under_a_hovering_lidar_is_remembered_with_a_view():
    # GIVEN the floor under a hovering VLP-16, seen once, then outside its field of view
    mem = CloudMemory(voxel_m=0.1, max_age_s=2.0, blind_max_age_s=30.0)
    # WHEN the vehicle hovers for 10 s, each scan inserted with its SensorView
    _hover_over_floor(mem, with_view=True, until_s=10.0)
    points, _, _ = mem.snapshot(10.0, [0.0, 0.0, 1.5], radius_m=4.0)
    # THEN the floor beneath it is still there (the filter will not let it descend through)
    assert points.shape[0] == 1600
    assert np.allclose(points[:, 2], 0.0)


def test_the_blind_floor_carries_its_age_since_it_was_seen():
    # GIVEN the floor under a hover, seen at t = 0 only, and the ring around it every scan
    mem = CloudMemory(voxel_m=0.1, max_age_s=2.0, blind_max_age_s=30.0)
    _hover_over_floor(mem, with_view=True, until_s=10.0)
    # WHEN the snapshot is taken with the points' ages
    points, ages, newest, _ = mem.snapshot_with_ages(10.0, [0.0, 0.0, 1.5], radius_m=12.0)
    below = np.abs(points[:, :2]).max(axis=1) < 2.0
    # THEN the floor beneath is as old as its one scan (10 s at the newest scan's stamp),
    # while the ring, seen by the newest scan, is fresh: the filter's tube grows by that age
    assert newest == pytest.approx(10.0)
    assert below.sum() == 1600
    np.testing.assert_allclose(ages[below], 10.0)
    np.testing.assert_array_equal(ages[~below], 0.0)
    # AND the plain snapshot is the same points
    plain, _, _ = mem.snapshot(10.0, [0.0, 0.0, 1.5], radius_m=12.0)
    np.testing.assert_array_equal(plain, points)


def test_without_a_view_plain_time_ageing_forgets_the_blind_floor():
    # GIVEN the same hover WHEN scans are inserted without a view
    mem = CloudMemory(voxel_m=0.1, max_age_s=2.0)
    _hover_over_floor(mem, with_view=False, until_s=10.0)
    points, _, _ = mem.snapshot(10.0, [0.0, 0.0, 1.5], radius_m=4.0)
    # THEN the floor patch is gone: this is the hazard the view exists for
    assert points.shape[0] == 0


def test_blind_voxels_age_out_at_blind_max_age():
    # GIVEN a floor seen at t = 0 and blind ever since, blind_max_age = 5 s
    mem = CloudMemory(voxel_m=0.1, max_age_s=2.0, blind_max_age_s=5.0)
    _hover_over_floor(mem, with_view=True, until_s=5.0)
    # WHEN snapshots are taken exactly at the cap and just past it
    at_cap, _, _ = mem.snapshot(5.0, [0.0, 0.0, 1.5], radius_m=4.0)
    past_cap, _, _ = mem.snapshot(5.0 + 1e-9, [0.0, 0.0, 1.5], radius_m=4.0)
    # THEN the blind memory lasts blind_max_age_s since it was seen, not forever
    assert at_cap.shape[0] == 1600
    assert past_cap.shape[0] == 0


def test_a_visible_voxel_that_is_no_longer_returned_ages_out_at_max_age():
    # GIVEN an obstacle 5 m ahead in the field of view, seen at t = 0, then gone
    mem = CloudMemory(voxel_m=0.1, max_age_s=2.0, blind_max_age_s=30.0)
    origin = np.array([0.0, 0.0, 1.5])
    mem.insert(np.array([[5.05, 0.05, 1.55]]), 0.0, origin, view=_vlp16_view(origin))
    far_wall = np.array([[50.05, 0.05, 1.55]])
    # WHEN later scans (with views that include the obstacle's place) do not return it
    for k in range(1, 21):
        mem.insert(far_wall, k * 0.1, origin, view=_vlp16_view(origin))
    kept_at_2s, _, _ = mem.snapshot(2.0, origin, radius_m=10.0)
    for k in range(21, 31):
        mem.insert(far_wall, k * 0.1, origin, view=_vlp16_view(origin))
    kept_at_3s, _, _ = mem.snapshot(3.0, origin, radius_m=10.0)
    # THEN it is evidence of free space: the obstacle ages out after max_age_s as before
    assert kept_at_2s.shape[0] == 1
    assert kept_at_3s.shape[0] == 0


def test_sensor_view_rejects_bad_geometry():
    with pytest.raises(ValueError, match="rotation"):
        SensorView(origin_m=(0, 0, 0), rotation_world_from_sensor=np.ones((3, 3)))
    with pytest.raises(ValueError, match="elevation"):
        SensorView((0, 0, 0), np.eye(3), elevation_min_rad=0.3, elevation_max_rad=0.1)
    with pytest.raises(ValueError, match="blind_max_age_s"):
        CloudMemory(max_age_s=2.0, blind_max_age_s=1.0)
