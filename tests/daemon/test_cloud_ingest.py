"""Cloud ingest: decode -> extrinsics -> pose at the stamp -> memory -> index; bad clouds."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.config import CloudConfig
from companion.core import frames
from companion.daemon.cloud_ingest import CloudIngest, stamp_to_vehicle
from companion.daemon.state_ingest import PoseHistory
from sitl_shim.pointcloud2 import encode_pointcloud2  # harness side: tests may use both

IDENTITY_Q = [1.0, 0.0, 0.0, 0.0]


def _poses() -> PoseHistory:
    # GIVEN the vehicle at core (0, 0, 2) facing north at t = 0, then at core (1, 0, 2)
    # facing east (NED yaw +90 deg) at t = 1
    h = PoseHistory()
    h.add(0.0, [0.0, 0.0, 2.0], IDENTITY_Q)
    h.add(1.0, [1.0, 0.0, 2.0], frames.ned_euler_to_quaternion(0.0, 0.0, math.pi / 2))
    return h


def _cfg(**kw) -> CloudConfig:
    return dataclasses.replace(CloudConfig(), voxel_m=0.01, **kw)


def test_point_ahead_lands_where_the_pose_at_its_stamp_says():
    # GIVEN a sensor-frame (FLU) point 3 m straight ahead, stamped t = 1 (facing east)
    ing = CloudIngest(_cfg())
    cdr = encode_pointcloud2(np.array([[3.0, 0.0, 0.0]], np.float32), 1.0)
    # WHEN ingested at vehicle time 1.05
    res = ing.ingest(cdr, _poses(), 1.05)
    # THEN it is 3 m east of (1, 0, 2): core (1, -3, 2) (y is west)
    assert res.accepted
    np.testing.assert_allclose(ing.snapshot_points, [[1.0, -3.0, 2.0]], atol=0.01)
    assert ing.snapshot.stamp_s == 1.0
    assert len(ing.snapshot.index) == 1


def test_indexed_points_are_float32_values_so_the_log_stores_them_in_half_the_bytes():
    from companion.daemon.cloud_ingest import round_to_float32
    from companion.decision_log import encode_cloud

    # GIVEN a scan ingested with an interpolated pose (world coordinates not float32 values)
    ing = CloudIngest(_cfg())
    pts = np.random.default_rng(3).uniform(-10.0, 10.0, (500, 3)).astype(np.float32)
    assert ing.ingest(encode_pointcloud2(pts, 0.37), _poses(), 0.4).accepted
    got = ing.snapshot_points
    # THEN the indexed points (snapshot and tree) are float32 values
    np.testing.assert_array_equal(got, got.astype(np.float32).astype(np.float64))
    indexed = ing.snapshot.index.points  # tree order
    np.testing.assert_array_equal(indexed, indexed.astype(np.float32).astype(np.float64))
    # AND the decision log's cloud record holds them as float32 (itemsize 4)
    payload = encode_cloud(1, 0.37, ing.snapshot.index.points)
    assert payload[16] == 4
    # while coordinates far from the origin (float32 off by mm there) are left as float64
    far = np.array([[1.0e4 + 0.1, 0.0, 0.0]])
    assert round_to_float32(far)[0, 0] == far[0, 0]


def test_extrinsics_and_interpolated_pose():
    # GIVEN a sensor mounted 0.5 m forward, yawed 90 deg left, and a point 1 m along sensor x
    ing = CloudIngest(_cfg(translation_m=(0.5, 0.0, 0.0), yaw_deg=90.0))
    cdr = encode_pointcloud2(np.array([[1.0, 0.0, 0.0]], np.float32), 0.0)
    # WHEN stamped at t = 0 (facing north at the origin)
    assert ing.ingest(cdr, _poses(), 0.0).accepted
    # THEN body (0.5, 1, 0) -> world (0.5, 1, 2)
    np.testing.assert_allclose(ing.snapshot_points, [[0.5, 1.0, 2.0]], atol=0.01)


def test_frd_sensor_convention():
    ing = CloudIngest(_cfg(frame_convention="frd"))
    cdr = encode_pointcloud2(np.array([[0.0, 1.0, 1.0]], np.float32), 0.0)  # right, down
    assert ing.ingest(cdr, _poses(), 0.0).accepted
    np.testing.assert_allclose(ing.snapshot_points, [[0.0, -1.0, 1.0]], atol=0.01)


def test_malformed_oversized_nan_no_pose_are_counted_and_last_good_kept():
    ing = CloudIngest(_cfg(max_points=1000))
    good = encode_pointcloud2(np.array([[3.0, 0.0, 0.0]], np.float32), 0.5)
    assert ing.ingest(good, _poses(), 0.5).accepted
    kept = ing.snapshot
    # WHEN garbage, a too-big scan, an all-NaN scan, a scan with no pose and a future stamp
    cases = {
        "malformed": (b"\x00\x01garbage", 0.6),
        "oversized": (encode_pointcloud2(np.ones((1001, 3), np.float32), 0.6), 0.6),
        "non_finite": (encode_pointcloud2(np.full((5, 3), np.nan, np.float32), 0.6), 0.6),
        "no_pose": (encode_pointcloud2(np.ones((5, 3), np.float32), 1.5), 1.5),
        "bad_stamp": (encode_pointcloud2(np.ones((5, 3), np.float32), 3.0), 1.0),
    }
    for reason, (cdr, now) in cases.items():
        res = ing.ingest(cdr, _poses(), now)
        # THEN each is rejected with its reason, counted, and the last good snapshot stays
        assert not res.accepted
        assert res.reason == reason
        assert ing.counters[reason] == 1
        assert ing.snapshot is kept
    assert ing.counters["received"] == 6
    assert ing.counters["accepted"] == 1


def test_nan_points_are_dropped_and_the_rest_used():
    ing = CloudIngest(_cfg())
    pts = np.array([[3.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [np.inf, 1.0, 1.0]], np.float32)
    assert ing.ingest(encode_pointcloud2(pts, 0.0), _poses(), 0.0).accepted
    assert ing.counters["points_rejected"] == 2
    assert len(ing.snapshot.index) == 1


def test_empty_scan_is_not_evidence_of_free_space_by_default():
    # GIVEN a good scan at t = 0.2, then an empty one (nothing within range: blocked or dead?)
    ing = CloudIngest(_cfg())
    good = encode_pointcloud2(np.array([[3.0, 0.0, 0.0]], np.float32), 0.2)
    assert ing.ingest(good, _poses(), 0.2).accepted
    empty = encode_pointcloud2(np.empty((0, 3), np.float32), 0.5)
    # WHEN the empty scan is ingested
    res = ing.ingest(empty, _poses(), 0.5)
    # THEN it is rejected and counted, and the cloud's age keeps growing from the good scan
    assert not res.accepted
    assert res.reason == "empty"
    assert ing.counters["empty"] == 1
    assert ing.snapshot.stamp_s == 0.2


def test_empty_scan_is_an_observation_when_configured():
    # GIVEN cloud.empty_scan_is_observation WHEN an empty scan is ingested THEN it refreshes
    ing = CloudIngest(_cfg(empty_scan_is_observation=True))
    assert ing.ingest(encode_pointcloud2(np.empty((0, 3), np.float32), 0.5), _poses(), 0.5)
    assert ing.snapshot.stamp_s == 0.5
    assert len(ing.snapshot.index) == 0


def test_no_time_base_rejects():
    ing = CloudIngest(_cfg())
    res = ing.ingest(encode_pointcloud2(np.ones((2, 3), np.float32), 0.5), _poses(), None)
    assert res.reason == "bad_stamp"


def test_wall_clock_stamps_are_moved_to_the_vehicle_time_base():
    assert stamp_to_vehicle(12.5, None) == 12.5
    assert stamp_to_vehicle(1.7e9 + 3.0, 1.7e9) == pytest.approx(3.0)
    assert stamp_to_vehicle(1.7e9, None) is None
    assert stamp_to_vehicle(math.nan, 0.0) is None


def test_memory_keeps_earlier_scans_until_they_age_out():
    # GIVEN two scans of different points 0.5 s apart and a 2 s memory
    ing = CloudIngest(_cfg(memory_max_age_s=2.0))
    ing.ingest(encode_pointcloud2(np.array([[3.0, 0, 0]], np.float32), 0.0), _poses(), 0.0)
    ing.ingest(encode_pointcloud2(np.array([[0, 3.0, 0]], np.float32), 0.5), _poses(), 0.5)
    # THEN both are indexed; after the first ages out only the second remains
    assert len(ing.snapshot.index) == 2
    ing.rebuild(2.25, [0.0, 0.0, 2.0])
    assert len(ing.snapshot.index) == 1


def _hover_poses(until_s: float) -> PoseHistory:
    h = PoseHistory()
    for k in range(int(until_s * 10) + 2):
        h.add(k * 0.1, [0.0, 0.0, 1.5], IDENTITY_Q)
    return h


def _floor_patch_in_sensor_frame(half_m: float, height_m: float) -> np.ndarray:
    xs = np.arange(-half_m, half_m, 0.1) + 0.05
    xx, yy = np.meshgrid(xs, xs)
    return np.column_stack([xx.ravel(), yy.ravel(), np.full(xx.size, -height_m)])


def test_floor_under_a_hover_is_kept_while_outside_the_field_of_view():
    # GIVEN a VLP-16-like sensor (+-15 deg) hovering 1.5 m over a floor it saw once at t = 0
    ing = CloudIngest(dataclasses.replace(CloudConfig(), voxel_m=0.1))
    poses = _hover_poses(10.0)
    below = _floor_patch_in_sensor_frame(1.0, 1.5)
    ring = _floor_patch_in_sensor_frame(12.0, 1.5)
    ring = ring[np.hypot(ring[:, 0], ring[:, 1]) > 6.0]  # what a +-15 deg scan returns
    assert ing.ingest(encode_pointcloud2(below.astype(np.float32), 0.0), poses, 0.0).accepted
    # WHEN it hovers for 5 s (well past the 2 s memory age), scans returning only the far ring
    for k in range(1, 51):
        t = k * 0.1
        assert ing.ingest(encode_pointcloud2(ring.astype(np.float32), t), poses, t).accepted
    # THEN the floor right under it is still in the filter's cloud
    near_mask = np.hypot(ing.snapshot_points[:, 0], ing.snapshot_points[:, 1]) < 1
    near = ing.snapshot_points[near_mask]
    assert near.shape[0] >= 300
    assert np.allclose(near[:, 2], 0.0, atol=0.06)
    # AND it carries its age, 5 s at the snapshot's stamp, the ring (seen now) none: the
    # filter's estimator tube grows by it (estimate_cover_point_age)
    index = ing.snapshot.index
    assert ing.snapshot.stamp_s == pytest.approx(5.0)
    near_in_tree = np.hypot(index.points[:, 0], index.points[:, 1]) < 1
    np.testing.assert_allclose(index.ages_s[near_in_tree], 5.0)
    np.testing.assert_array_equal(
        index.ages_s[np.hypot(index.points[:, 0], index.points[:, 1]) > 6.5], 0.0
    )
