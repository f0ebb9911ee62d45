"""Spatial index: every query against a brute-force numpy answer (DESIGN §7)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numba import njit

from companion.core import _index_kernels as k
from companion.core.spatial_index import PointIndex, bench_index, lidar_like_cloud, warm_up

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

KINDS = ("uniform", "clustered", "plane", "line", "duplicates", "grid", "single", "empty")


def make_cloud(kind: str, n: int, seed: int) -> np.ndarray:
    """Random clouds, including degenerate ones (coplanar, collinear, repeated, tied)."""
    rng = np.random.default_rng(seed)
    if kind == "empty":
        return np.empty((0, 3))
    if kind == "single":
        return rng.uniform(-3, 3, size=(1, 3))
    if kind == "uniform":
        return rng.uniform(-5, 5, size=(n, 3))
    if kind == "clustered":
        centers = rng.uniform(-5, 5, size=(4, 3))
        return centers[rng.integers(0, 4, size=n)] + rng.normal(0, 0.05, size=(n, 3))
    if kind == "plane":
        pts = rng.uniform(-5, 5, size=(n, 3))
        pts[:, 2] = 1.25
        return pts
    if kind == "line":
        t = rng.uniform(-5, 5, size=n)
        return np.column_stack([t, 0.5 * t, np.full(n, -2.0)])
    if kind == "duplicates":
        base = rng.uniform(-2, 2, size=(3, 3))
        return base[rng.integers(0, 3, size=n)]
    # "grid": small integer lattice, many exactly tied distances
    return rng.integers(-3, 4, size=(n, 3)).astype(np.float64)


clouds = st.builds(
    make_cloud,
    st.sampled_from(KINDS),
    st.integers(min_value=1, max_value=400),
    st.integers(min_value=0, max_value=2**32 - 1),
)
coords = st.floats(min_value=-8.0, max_value=8.0, allow_nan=False)
queries = st.tuples(coords, coords, coords).map(np.array)


def brute_point(points: np.ndarray, q: np.ndarray) -> np.ndarray:
    return np.sqrt(((points - q) ** 2).sum(axis=1))


def brute_box(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    gap = np.maximum(0.0, np.maximum(lo - points, points - hi))
    return np.sqrt((gap**2).sum(axis=1))


# ------------------------------------------------------------------------------------------
# nearest_to_point
# ------------------------------------------------------------------------------------------


@SETTINGS
@given(cloud=clouds, q=queries)
def test_nearest_point_is_exact_argmin(cloud, q):
    # GIVEN an index over a random (possibly degenerate) cloud
    index = PointIndex.build(cloud)
    # WHEN the nearest point to q is asked with no bound
    d, i = index.nearest(q)
    # THEN it is the brute-force minimum distance, and the index is an argmin (ties allowed)
    if cloud.shape[0] == 0:
        assert (d, i) == (math.inf, -1)
        return
    bf = brute_point(index.points, q)
    assert d == pytest.approx(bf.min(), abs=1e-12)
    assert 0 <= i < index.size
    assert bf[i] == pytest.approx(bf.min(), abs=1e-12)


@SETTINGS
@given(cloud=clouds, q=queries, frac=st.floats(min_value=0.0, max_value=2.0))
def test_nearest_point_upper_bound_semantics(cloud, q, frac):
    # GIVEN an index and an upper bound that is a random fraction of the true distance
    index = PointIndex.build(cloud)
    true_d = brute_point(index.points, q).min() if index.size else 1.0
    upper = frac * true_d
    # WHEN the query is bounded by upper
    d, i = index.nearest(q, upper)
    # THEN a point strictly closer than upper is found exactly, otherwise (upper, -1)
    if index.size and true_d < upper:
        assert d == pytest.approx(true_d, abs=1e-12)
        assert brute_point(index.points, q)[i] == pytest.approx(true_d, abs=1e-12)
    else:
        assert (d, i) == (upper, -1)


@SETTINGS
@given(cloud=clouds.filter(lambda c: c.shape[0] > 0), q=queries)
def test_upper_bound_exactly_at_the_true_distance(cloud, q):
    # GIVEN the exact nearest distance d*
    index = PointIndex.build(cloud)
    true_d, _ = index.nearest(q)
    # WHEN upper_m == d* THEN nothing is strictly closer; with the next float up, d* is found
    assert index.nearest(q, true_d) == (true_d, -1)
    d, i = index.nearest(q, np.nextafter(true_d, math.inf))
    assert d == true_d
    assert i >= 0


def test_nearest_point_non_positive_upper_and_empty():
    # GIVEN a one-point index and an empty one
    index = PointIndex.build(np.array([[1.0, 2.0, 3.0]]))
    empty = PointIndex.empty()
    # WHEN queried on the point itself with upper 0, or on the empty index
    # THEN no point is "strictly closer than 0" and the empty index knows no obstacle
    assert index.nearest([1.0, 2.0, 3.0], 0.0) == (0.0, -1)
    assert index.nearest([1.0, 2.0, 3.0]) == (0.0, 0)
    assert empty.is_empty
    assert empty.nearest([0.0, 0.0, 0.0]) == (math.inf, -1)
    assert empty.nearest([0.0, 0.0, 0.0], 2.5) == (2.5, -1)
    assert empty.nearest_box(np.zeros(3), np.ones(3)) == (math.inf, -1)
    assert empty.within([0.0, 0.0, 0.0], 10.0).shape == (0,)


# ------------------------------------------------------------------------------------------
# nearest_to_box
# ------------------------------------------------------------------------------------------


@SETTINGS
@given(
    cloud=clouds,
    q=queries,
    half=st.tuples(*[st.floats(min_value=0.0, max_value=3.0)] * 3).map(np.array),
    frac=st.one_of(st.just(math.inf), st.floats(min_value=0.0, max_value=2.0)),
)
def test_nearest_box_matches_brute_force(cloud, q, half, frac):
    # GIVEN a random box (possibly containing points) and an optional bound
    index = PointIndex.build(cloud)
    lo, hi = q - half, q + half
    true_d = brute_box(index.points, lo, hi).min() if index.size else math.inf
    upper = math.inf if math.isinf(frac) else frac * (true_d if index.size else 1.0)
    # WHEN the nearest point to the box is asked
    d, i = index.nearest_box(lo, hi, upper)
    # THEN it matches brute force under the same upper-bound semantics
    if index.size and true_d < upper:
        assert d == pytest.approx(true_d, abs=1e-12)
        assert brute_box(index.points, lo, hi)[i] == pytest.approx(true_d, abs=1e-12)
    else:
        assert (d, i) == (upper, -1)


def brute_cylinder(points: np.ndarray, lo: np.ndarray, hi: np.ndarray, rh: float, rv: float):
    """The least signed distance from a cylinder (rh, rv) centred anywhere in [lo, hi] to each
    point: per-axis gaps to the box, then sqrt(max(e_h, 0)^2 + max(e_v, 0)^2) outside and
    max(e_h, e_v) inside, e_h = |gap_xy| - rh, e_v = gap_z - rv."""
    gap = np.maximum(0.0, np.maximum(lo - points, points - hi))
    e_h = np.sqrt(gap[:, 0] ** 2 + gap[:, 1] ** 2) - rh
    e_v = gap[:, 2] - rv
    outside = np.sqrt(np.maximum(e_h, 0.0) ** 2 + np.maximum(e_v, 0.0) ** 2)
    return np.where((e_h <= 0.0) & (e_v <= 0.0), np.maximum(e_h, e_v), outside)


@SETTINGS
@given(
    cloud=clouds,
    q=queries,
    half=st.one_of(st.just(np.zeros(3)), st.tuples(*[st.floats(0.0, 1.0)] * 3).map(np.array)),
    rh=st.floats(0.0, 3.0),
    rv=st.floats(0.0, 3.0),
    frac=st.one_of(st.just(math.inf), st.floats(-0.5, 2.0)),
)
def test_nearest_to_a_cylinder_matches_brute_force(cloud, q, half, rh, rv, frac):
    # GIVEN a random cylinder (radius rh, half-height rv), centred at a point or anywhere in
    # a box, and an optional bound (negative ones too: the distance is signed inside)
    index = PointIndex.build(cloud)
    lo, hi = q - half, q + half
    ref = brute_cylinder(index.points, lo, hi, rh, rv)
    true_d = ref.min() if index.size else math.inf
    upper = math.inf if math.isinf(frac) else frac * (abs(true_d) if index.size else 1.0)
    # WHEN the kernel is asked
    if not half.any():
        d, i = k.nearest_to_cylinder(index.tree, q[0], q[1], q[2], rh, rv, upper)
    else:
        d, i = k.nearest_to_box_cylinder(index.tree, lo, hi, rh, rv, upper)
    # THEN it matches brute force under the same upper-bound semantics
    if index.size and true_d < upper:
        assert d == pytest.approx(true_d, abs=1e-9)
        assert ref[i] == pytest.approx(true_d, abs=1e-9)
    else:
        assert (d, i) == (upper, -1)
    # AND a distance found is never below the cylinder's centre depth, -min(rh, rv)
    if i >= 0:
        assert d >= -min(rh, rv) - 1e-12


@SETTINGS
@given(
    cloud=clouds,
    q=queries,
    half=st.one_of(st.just(np.zeros(3)), st.tuples(*[st.floats(0.0, 1.0)] * 3).map(np.array)),
    rh=st.floats(0.0, 2.0),
    rv=st.floats(0.0, 2.0),
    old=st.floats(0.0, 1.0),
    frac=st.one_of(st.just(math.inf), st.floats(-0.5, 2.0)),
    seed=st.integers(0, 1000),
)
def test_points_with_their_own_growth_match_brute_force(cloud, q, half, rh, rv, old, frac, seed):
    # GIVEN a cloud in which a fraction of the points is older (random ages up to 30 s) and
    # so grows the query's cylinder by min(rate age, cap), each point by its own
    rng = np.random.default_rng(seed)
    ages = np.where(rng.uniform(size=cloud.shape[0]) < old, rng.uniform(0, 30, cloud.shape[0]), 0)
    index = PointIndex.build(cloud, ages_s=ages)
    # (every point fresh: the index keeps no ages)
    assert (index.ages_s is None) == (not np.any(ages[np.all(np.isfinite(cloud), axis=1)]))
    tree_ages = np.zeros(index.size) if index.ages_s is None else index.ages_s
    tree = k.with_growth(index.tree, tree_ages, 0.25, 1.05, 0.27, 1.55)
    g_h = np.minimum(0.25 * tree_ages, 1.05)
    g_v = np.minimum(0.27 * tree_ages, 1.55)
    lo, hi = q - half, q + half
    ref = brute_cylinder(index.points, lo, hi, rh + g_h, rv + g_v)  # each point its own
    true_d = ref.min() if index.size else math.inf
    upper = math.inf if math.isinf(frac) else frac * (abs(true_d) if index.size else 1.0)
    # WHEN the kernel is asked
    d, i = k.nearest_to_box_cylinder(tree, lo, hi, rh, rv, upper)
    # THEN it matches brute force over the grown cylinders, under the same bound semantics
    if index.size and true_d < upper:
        assert d == pytest.approx(true_d, abs=1e-9)
        assert ref[i] == pytest.approx(true_d, abs=1e-9)
    else:
        assert (d, i) == (upper, -1)
    # AND the ages are in tree order: the growth is that of the point's own age
    finite = np.all(np.isfinite(cloud), axis=1)
    _, perm = k.build_tree_with_perm(np.ascontiguousarray(cloud[finite]))
    np.testing.assert_array_equal(tree_ages, ages[finite][perm])


def test_a_nan_age_grows_by_the_caps_and_ages_need_their_points():
    pts = np.array([[1.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    index = PointIndex.build(pts, ages_s=[np.nan, 0.0])
    tree = k.with_growth(index.tree, index.ages_s, 0.25, 1.05, 0.27, 1.55)
    # the point 1 m away, its age unknown, is 1 - 1.05 away from a point query (inside)
    assert k.nearest_to_cylinder(tree, 0.0, 0.0, 0.0, 0.0, 0.0, math.inf)[0] == pytest.approx(-0.05)
    with pytest.raises(ValueError, match="entries"):
        PointIndex.build(pts, ages_s=[0.0])
    with pytest.raises(ValueError, match="voxel_m"):
        PointIndex.build(pts, ages_s=[0.0, 0.0], voxel_m=0.1)


def test_a_cylinder_of_zero_size_is_the_point_query():
    # GIVEN a cloud WHEN asked with rh = rv = 0 THEN the Euclidean nearest, bit for bit
    index = PointIndex.build(make_cloud("uniform", 300, 7))
    for q in np.random.default_rng(1).uniform(-6, 6, size=(50, 3)):
        assert k.nearest_to_cylinder(index.tree, *q, 0.0, 0.0, math.inf) == index.nearest(q)


def test_a_cylinder_sees_a_floor_by_its_half_height_and_a_wall_by_its_radius():
    # GIVEN a floor 1 m below and a wall 1 m ahead, and a cylinder 1.2 m wide, 0.6 m high
    grid = np.linspace(-3, 3, 25)
    floor = np.array([[x, y, -1.0] for x in np.linspace(-3, 0.5, 15) for y in grid])
    wall = np.array([[1.0, y, z] for y in grid for z in np.linspace(-0.5, 3, 15)])
    tree = PointIndex.build(floor).tree
    # THEN the floor is 1 - 0.6 away, the wall 1 - 1.2 (inside: 0.2 m deep)
    assert k.nearest_to_cylinder(tree, 0.0, 0.0, 0.0, 1.2, 0.6, math.inf)[0] == pytest.approx(0.4)
    tree = PointIndex.build(wall).tree
    assert k.nearest_to_cylinder(tree, 0.0, 0.0, 0.0, 1.2, 0.6, math.inf)[0] == pytest.approx(-0.2)


@SETTINGS
@given(cloud=clouds.filter(lambda c: c.shape[0] > 0), q=queries)
def test_degenerate_box_equals_point_query(cloud, q):
    # GIVEN a box with lo == hi
    index = PointIndex.build(cloud)
    # WHEN queried as a box and as a point THEN the distances are identical
    d_box, i_box = index.nearest_box(q, q)
    d_pt, _ = index.nearest(q)
    assert d_box == d_pt
    assert brute_point(index.points, q)[i_box] == pytest.approx(d_pt, abs=1e-12)


def test_box_containing_a_point_has_zero_distance():
    # GIVEN a cloud with one point strictly inside a box and one on its face
    index = PointIndex.build(np.array([[0.5, 0.5, 0.5], [5.0, 5.0, 5.0]]))
    on_face = PointIndex.build(np.array([[1.0, 0.2, 0.3]]))
    # WHEN the box [0, 1]^3 is queried THEN the distance is exactly zero
    assert index.nearest_box(np.zeros(3), np.ones(3)) == (0.0, index.within([0.5] * 3, 0.0)[0])
    assert on_face.nearest_box(np.zeros(3), np.ones(3))[0] == 0.0


# ------------------------------------------------------------------------------------------
# points_within
# ------------------------------------------------------------------------------------------


@SETTINGS
@given(cloud=clouds, q=queries, radius=st.floats(min_value=0.0, max_value=6.0))
def test_within_is_set_equal_to_brute_force(cloud, q, radius):
    # GIVEN an index and a ball
    index = PointIndex.build(cloud)
    # WHEN all points in the ball are asked
    got = index.within(q, radius)
    # THEN they are exactly the points with squared distance <= radius**2
    want = np.nonzero(((index.points - q) ** 2).sum(axis=1) <= radius * radius)[0]
    assert sorted(got.tolist()) == want.tolist()


def test_points_within_reports_total_beyond_capacity():
    # GIVEN 50 points in a ball and a 10-slot buffer
    index = PointIndex.build(np.random.default_rng(3).uniform(-0.1, 0.1, size=(50, 3)))
    out = np.full(10, -7, dtype=np.int64)
    # WHEN the kernel fills it
    n = k.points_within(index.tree, 0.0, 0.0, 0.0, 1.0, out)
    # THEN it reports all 50 and wrote 10 valid distinct indices
    assert n == 50
    assert len(set(out.tolist())) == 10
    assert out.min() >= 0


# ------------------------------------------------------------------------------------------
# Cloud preparation
# ------------------------------------------------------------------------------------------


@SETTINGS
@given(cloud=clouds, voxel=st.sampled_from([0.05, 0.1, 0.3, 1.0, 2.5]))
def test_voxel_downsample_covers_and_is_unique(cloud, voxel):
    # GIVEN a random cloud
    # WHEN it is voxel down-sampled
    reps = k.voxel_downsample(cloud, voxel)
    # THEN there is one representative per occupied voxel, each inside its own voxel ...
    occupied = {tuple(v) for v in np.floor(cloud / voxel).astype(np.int64).tolist()}
    rep_voxels = [tuple(v) for v in np.floor(reps / voxel).astype(np.int64).tolist()]
    assert len(rep_voxels) == len(set(rep_voxels)) == len(occupied)
    assert set(rep_voxels) == occupied
    # ... every input point lies within one voxel diagonal of a representative ...
    if cloud.shape[0]:
        nearest = PointIndex.build(reps)
        diag = voxel * math.sqrt(3.0)
        assert all(nearest.nearest(p)[0] <= diag * (1 + 1e-12) for p in cloud)
    # ... and the result is deterministic
    np.testing.assert_array_equal(reps, k.voxel_downsample(cloud, voxel))


def test_voxel_representative_is_the_centroid():
    # GIVEN three points in one 1 m voxel and one point in another
    pts = np.array([[0.1, 0.1, 0.1], [0.3, 0.2, 0.9], [0.2, 0.6, 0.5], [3.5, 0.5, 0.5]])
    # WHEN down-sampled THEN the first voxel's representative is the mean of its points
    reps = k.voxel_downsample(pts, 1.0)
    np.testing.assert_allclose(reps[0], pts[:3].mean(axis=0), atol=1e-15)
    np.testing.assert_array_equal(reps[1], pts[3])


@SETTINGS
@given(cloud=clouds, c=queries, radius=st.floats(min_value=0.0, max_value=8.0))
def test_crop_sphere_matches_brute_force(cloud, c, radius):
    # WHEN a cloud is cropped to a sphere THEN exactly the points inside remain, in order
    got = k.crop_sphere(cloud, c, radius)
    want = cloud[((cloud - c) ** 2).sum(axis=1) <= radius * radius]
    np.testing.assert_array_equal(got, want)


def test_build_with_crop_and_voxel():
    # GIVEN a cloud with NaN/inf rows, far points and duplicates
    pts = np.array(
        [[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [np.nan, 0, 0], [0, np.inf, 0], [50.0, 0, 0]]
    )
    # WHEN built with a crop and a voxel size
    index = PointIndex.build(pts, voxel_m=0.1, center=[0, 0, 0], crop_radius_m=10.0)
    # THEN non-finite rows are dropped and counted, far points cropped, duplicates merged
    assert index.rejected_count == 2
    assert index.size == 1
    np.testing.assert_allclose(index.points[0], [0.015, 0.015, 0.015])


# ------------------------------------------------------------------------------------------
# Validation and safe results
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [np.zeros((5, 2)), np.zeros(3), np.zeros((2, 3, 1)), np.array([["a", "b", "c"]]), None],
)
def test_build_rejects_wrong_shapes_and_dtypes(bad):
    with pytest.raises(ValueError, match="points"):
        PointIndex.build(bad)


def test_wrappers_reject_bad_arguments():
    index = PointIndex.build(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="finite"):
        index.nearest([np.nan, 0, 0])
    with pytest.raises(ValueError, match=r"\(3,\)"):
        index.nearest([0, 0])
    with pytest.raises(ValueError, match="lo <= hi"):
        index.nearest_box([1, 0, 0], [0, 1, 1])
    with pytest.raises(ValueError, match="NaN"):
        index.nearest([0, 0, 0], math.nan)
    with pytest.raises(ValueError, match="radius"):
        index.within([0, 0, 0], -1.0)
    with pytest.raises(ValueError, match="voxel_m"):
        PointIndex.build(np.zeros((3, 3)), voxel_m=0.0)
    with pytest.raises(ValueError, match="together"):
        PointIndex.build(np.zeros((3, 3)), center=[0, 0, 0])
    with pytest.raises(ValueError, match="voxels"):
        PointIndex.build(np.array([[0.0, 0, 0], [1e6, 0, 0]]), voxel_m=0.1)


def test_all_nan_cloud_gives_an_empty_index():
    index = PointIndex.build(np.full((4, 3), np.nan))
    assert index.is_empty
    assert index.rejected_count == 4


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_build_kernel_refuses_non_finite_points(bad):
    # GIVEN a cloud with one non-finite coordinate passed straight to the kernel
    pts = np.random.default_rng(0).uniform(size=(100, 3))
    pts[37, 1] = bad
    # WHEN built THEN it raises instead of building a tree with undefined distances (or hanging)
    with pytest.raises(ValueError, match="finite"):
        k.build_tree(pts)


@pytest.mark.parametrize(
    "pts", [np.array([[0.0, 0, 0], [np.nan, 0, 0]]), np.array([[0.0, 0, 0], [1e6, 0, 0]])]
)
def test_voxel_kernel_refuses_to_drop_points_silently(pts):
    with pytest.raises(ValueError, match="voxel_downsample"):
        k.voxel_downsample(pts, 0.1)


def test_select_terminates_on_nan_keys():
    key = np.array([np.nan] * 40 + [1.0, 2.0])
    k._select(key, np.arange(42), 0, 42, 20, np.empty(k._SAMPLE_SIZE))


def test_kernels_give_conservative_answers_to_non_finite_queries():
    # GIVEN an index; WHEN a kernel gets a NaN query or an inverted box
    tree = PointIndex.build(np.ones((4, 3))).tree
    # THEN it certifies no clearance at all rather than "no obstacle"
    assert k.nearest_to_point(tree, np.nan, 0.0, 0.0, np.inf) == (0.0, -1)
    assert k.nearest_to_box(tree, np.ones(3), np.zeros(3), np.inf) == (0.0, -1)


# ------------------------------------------------------------------------------------------
# Use from inside a numba kernel (how the filter calls it)
# ------------------------------------------------------------------------------------------


@njit
def _min_along(tree, path):
    best = np.inf
    best_i = -1
    for j in range(path.shape[0]):
        d, i = k.nearest_to_point(tree, path[j, 0], path[j, 1], path[j, 2], best)
        if i >= 0:
            best = d
            best_i = i
    return best, best_i


def test_running_minimum_from_inside_njit_matches_brute_force():
    # GIVEN a lidar-like cloud and a straight path 0.5-3 m from its surfaces
    cloud = lidar_like_cloud(5000, seed=4)
    index = PointIndex.build(cloud)
    s = np.linspace(0, 1, 200)[:, None]
    path = np.array([0.0, 2.0, 0.5]) + s * np.array([4.0, -2.5, 1.0])
    # WHEN an njit loop folds the running minimum into upper_m
    best, best_i = _min_along(index.tree, path)
    # THEN the result equals the brute-force minimum over the path
    all_d = np.sqrt(((index.points[None, :, :] - path[:, None, :]) ** 2).sum(axis=2))
    assert best == pytest.approx(all_d.min(), abs=1e-12)
    assert all_d[:, best_i].min() == pytest.approx(all_d.min(), abs=1e-12)


@SETTINGS
@given(
    keys=st.lists(
        st.one_of(st.floats(-5, 5, allow_nan=False), st.sampled_from([0.0, 1.0, -2.0])),
        min_size=1,
        max_size=1500,
    ),
    data=st.data(),
)
def test_select_places_the_kth_smallest(keys, data):
    # GIVEN keys with many ties and a target rank
    key = np.array(keys)
    orig = key.copy()
    k_rank = data.draw(st.integers(0, key.shape[0] - 1))
    perm = np.arange(key.shape[0])
    # WHEN the build's selection runs
    k._select(key, perm, 0, key.shape[0], k_rank, np.empty(k._SAMPLE_SIZE))
    # THEN key[k] is the k-th smallest, split around it, and perm tracks every move
    assert key[k_rank] == np.sort(orig)[k_rank]
    assert np.all(key[:k_rank] <= key[k_rank])
    assert np.all(key[k_rank:] >= key[k_rank])
    np.testing.assert_array_equal(orig[perm], key)


@SETTINGS
@given(
    keys=st.lists(st.integers(-1, 2**62), max_size=600),
    small=st.lists(st.integers(-1, 40), max_size=600),
)
def test_radix_argsort_is_a_stable_sort(keys, small):
    for values in (np.array(keys, dtype=np.int64), np.array(small, dtype=np.int64)):
        np.testing.assert_array_equal(k._radix_argsort(values), np.argsort(values, kind="stable"))


def test_tree_structure_invariants():
    # GIVEN a built tree
    pts = lidar_like_cloud(3000, seed=1)
    (points, bounds, start, end, grow, node_grow), perm = k.build_tree_with_perm(pts)
    # THEN it is a permutation of the input, leaves are small, and boxes enclose their points
    np.testing.assert_array_equal(points, pts[perm])
    assert sorted(perm.tolist()) == list(range(3000))
    first_leaf = (bounds.shape[0] - 1) // 2
    sizes = end[first_leaf:] - start[first_leaf:]
    assert sizes.max() <= k.LEAF_SIZE
    assert sizes.sum() == 3000
    for node in range(bounds.shape[0]):
        seg = points[start[node] : end[node]]
        if seg.shape[0]:
            np.testing.assert_array_equal(bounds[node, :3], seg.min(axis=0))
            np.testing.assert_array_equal(bounds[node, 3:], seg.max(axis=0))


def test_bench_index_runs_and_reports_every_size():
    out = bench_index((200, 500), n_queries=20, repeats=3)
    assert [row["points"] for row in out["sizes"]] == [200, 500]
    assert all(row["build_ms_p50"] > 0 for row in out["sizes"])


def test_tiny_upper_bounds_whose_square_underflows():
    # GIVEN a point at the query and one 1e-170 m away (its square underflows to zero)
    index = PointIndex.build(np.array([[0.0, 0.0, 0.0]]))
    tiny = PointIndex.build(np.array([[1e-170, 0.0, 0.0]]))
    # WHEN bounded by the smallest positive double, or by 2e-170 m
    # THEN the point is still found, and an underflowing distance errs low (conservative)
    assert index.nearest([0.0, 0.0, 0.0], 5e-324) == (0.0, 0)
    d, i = tiny.nearest([0.0, 0.0, 0.0], 2e-170)
    assert i == 0
    assert d <= 1e-170


def test_warm_up_runs():
    warm_up()
