"""Performance filter (DESIGN §3.6): properties (hypothesis) and hand-built geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core import _filter_kernels as fk
from companion.core.filter_config import FilterConfig
from companion.core.model import STOPPED_SPEED_MPS, PredictionModel
from companion.core.params import PRESETS, get_preset
from companion.core.performance_filter import BAND_MAX_M, BAND_TABLE_DV_MPS, PerformanceFilter
from companion.core.spatial_index import PointIndex
from tests.core import _worlds

RADIUS_M = 0.25
CFG = FilterConfig()
PF = PerformanceFilter(CFG, RADIUS_M)
TOL = 1e-7

# ---------------------------------------------------------------------------- strategies


@st.composite
def unit_vectors(draw):
    v = np.array([draw(st.floats(-1.0, 1.0, allow_nan=False)) for _ in range(3)], dtype=np.float64)
    n = np.linalg.norm(v)
    if n < 1e-3:
        v, n = np.array([1.0, 0.0, 0.0]), 1.0
    return v / n


@st.composite
def scenes(draw, min_clearance_m=0.01):
    """A few obstacle points around the origin within the filter's reach, and a command."""
    n = draw(st.integers(1, 4))
    reach = CFG.soft_margin_m + CFG.band_m
    pts = []
    for _ in range(n):
        u = draw(unit_vectors())
        c = draw(st.floats(min_clearance_m, reach - 1e-3))
        pts.append(u * (RADIUS_M + c))
    speed = draw(st.floats(0.0, 5.0))
    v = draw(unit_vectors()) * speed
    return np.array(pts), v


def approach(v, u):
    return max(float(v @ u), 0.0)


# ---------------------------------------------------------------------------- properties


@settings(max_examples=300, deadline=None)
@given(scenes())
def test_never_a_larger_approach_towards_any_close_obstacle(scene):
    # GIVEN obstacles around the vehicle and any command
    pts, v = scene
    # WHEN filtered
    r = PF.apply(np.zeros(3), v, pts)
    # THEN towards every obstacle direction, the output approaches no faster than the input
    for u in r.directions:
        assert approach(r.v_perf, u) <= approach(v, u) + TOL
    assert np.all(np.isfinite(r.v_perf))


@st.composite
def away_scenes(draw, min_clearance_m=0.01):
    """A command and 1-4 obstacle points, each at least cover_tilt_deg + ~0.6 deg behind the
    plane normal to the command (so the command points away from every one of them, and from
    every direction that covers them: a direction stands for surfaces leaning up to
    cover_tilt_deg from its plane, found by hypothesis with points 2 deg behind), within
    reach."""
    w = draw(unit_vectors())
    t = np.cross(w, (1.0, 0.0, 0.0) if abs(w[0]) < 0.9 else (0.0, 1.0, 0.0))
    t /= np.linalg.norm(t)
    b = np.cross(w, t)
    reach = CFG.soft_margin_m + CFG.band_m
    pts = []
    for _ in range(draw(st.integers(1, 4))):
        polar = draw(st.floats(0.0, 0.5 * math.pi - math.radians(CFG.cover_tilt_deg) - 0.01))
        az = draw(st.floats(0.0, 2.0 * math.pi))
        u = -math.cos(polar) * w + math.sin(polar) * (math.cos(az) * t + math.sin(az) * b)
        pts.append(u * (RADIUS_M + draw(st.floats(min_clearance_m, reach - 1e-3))))
    # (a speed of 0, or from 1 µm/s: below that, subnormal products round off the direction)
    return np.array(pts), draw(st.one_of(st.just(0.0), st.floats(1e-6, 5.0))) * w


@settings(max_examples=300, deadline=None)
@given(away_scenes(min_clearance_m=CFG.soft_margin_m))
def test_away_pointing_commands_pass_unchanged(scene):
    # GIVEN obstacles outside the soft margin and a command pointing away from all of them
    pts, v = scene
    # WHEN filtered
    r = PF.apply(np.zeros(3), v, pts)
    # THEN every obstacle direction found is one the command leaves, and it is returned exactly
    assert len(r.directions) >= 1
    assert np.all(r.directions @ v <= 0.0)
    assert np.array_equal(r.v_perf, v)
    assert not r.limited


@settings(max_examples=300, deadline=None)
@given(scenes(min_clearance_m=CFG.soft_margin_m))
def test_outside_the_soft_margin_never_faster(scene):
    # GIVEN every obstacle outside the soft margin
    pts, v = scene
    # WHEN filtered
    r = PF.apply(np.zeros(3), v, pts)
    # THEN the output speed does not exceed the input speed
    assert np.linalg.norm(r.v_perf) <= np.linalg.norm(v) + TOL


@settings(max_examples=300, deadline=None)
@given(scenes(), st.floats(0.01, CFG.soft_margin_m - 0.01), unit_vectors())
def test_inside_the_soft_margin_moves_away_from_the_nearest(scene, c_near, u_near):
    # GIVEN a nearest obstacle inside the soft margin, plus others
    pts, v = scene
    pts = np.vstack([u_near * (RADIUS_M + c_near), pts])
    # WHEN filtered
    r = PF.apply(np.zeros(3), v, pts)
    # THEN, unless another close direction lies on the far side (then pushing out of one
    # would approach the other), the output has a positive component away from the nearest
    u1 = r.directions[0]
    assert r.clearances_m[0] <= c_near + 1e-12 < CFG.soft_margin_m
    if np.all(r.directions[1:] @ u1 >= 0.0):
        assert r.v_perf @ u1 < 0.0
    # and in every case it does not approach any direction faster than the input did
    for u in r.directions:
        assert approach(r.v_perf, u) <= approach(v, u) + TOL


@settings(max_examples=100, deadline=None)
@given(scenes(), st.randoms(use_true_random=False))
def test_deterministic_and_independent_of_point_order(scene, rnd):
    # GIVEN a scene and the same scene with its points shuffled
    pts, v = scene
    perm = list(range(len(pts)))
    rnd.shuffle(perm)
    # WHEN both are filtered
    a = PF.apply(np.zeros(3), v, pts)
    b = PF.apply(np.zeros(3), v, pts[perm])
    # THEN the answers agree
    np.testing.assert_allclose(a.v_perf, b.v_perf, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(unit_vectors(), min_size=1, max_size=6),
    st.lists(st.floats(-1.0, 3.0), min_size=6, max_size=6),
    unit_vectors(),
)
def test_projection_is_feasible_and_no_farther_than_any_feasible_point(dirs, bs, v):
    # GIVEN half-spaces containing 0 (b >= 0 rows) and a point v
    d = np.array(dirs)
    b = np.maximum(np.array(bs[: len(dirs)]), 0.0)
    out = np.zeros(3)
    v = 4.0 * v
    # WHEN projected
    ok = fk.project_halfspaces(v, d, b, len(d), out)
    # THEN it is feasible and at least as close as 0 and as a crude feasible point
    assert ok
    assert np.all(d @ out <= b + 1e-7)
    assert np.linalg.norm(out - v) <= np.linalg.norm(v) + 1e-9
    for s in np.linspace(0.0, 1.0, 11):
        cand = s * v
        if np.all(d @ cand <= b + 1e-12):
            assert np.linalg.norm(out - v) <= np.linalg.norm(cand - v) + 1e-9


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 400), st.integers(0, 4))
def test_nearest_uncovered_search_equals_brute_force(seed, n_points, k):
    # GIVEN a random cloud and k random covering planes
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-2.0, 2.0, size=(n_points, 3))
    dirs = rng.normal(size=(max(k, 1), 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    planes = rng.uniform(0.2, 1.5, size=max(k, 1))
    tilt = 0.1
    tree = PointIndex.build(pts).tree
    stack = np.empty(256, dtype=np.int64)
    # WHEN the tree search and a brute-force scan look for the nearest uncovered point
    d, i = fk.nearest_uncovered(tree, 0.0, 0.0, 0.0, 1.8, dirs, planes, k, tilt, stack)
    q = tree[0]
    r = np.linalg.norm(q, axis=1)
    s = q @ dirs[:k].T if k else np.zeros((len(q), 0))
    lat = np.sqrt(np.maximum(r[:, None] ** 2 - s**2, 0.0))
    covered = np.any(s >= planes[:k] - tilt * lat, axis=1) if k else np.zeros(len(q), bool)
    free = np.nonzero(~covered & (r < 1.8))[0]
    # THEN they agree
    if free.size == 0:
        assert i == -1
    else:
        assert d == pytest.approx(r[free].min(), abs=1e-12)
        assert not covered[i]


# ---------------------------------------------------------------------------- geometry


def test_band_removes_approach_progressively_and_soft_margin_pushes_out():
    # GIVEN a wall ahead
    pts = _worlds.wall(2.0).points(0.05)
    v = np.array([5.0, 0.0, 0.0])
    out = []
    # WHEN the vehicle is at decreasing clearances
    for clearance in (1.6, 1.2, 0.8, 0.5, CFG.soft_margin_m, 0.3):
        x = 2.0 - RADIUS_M - clearance
        out.append(PF.apply((x, 0.0, 0.0), v, pts).v_perf[0])
    # THEN the approach is unchanged beyond the band, shrinks monotonically through it, is
    # zero at the soft margin and negative (pushing out) inside
    assert out[0] == pytest.approx(5.0)
    assert out[0] > out[1] > out[2] > out[3] > 0.0
    assert abs(out[4]) < 1e-6
    assert out[5] < 0.0


def test_corner_constrains_both_walls_and_frees_the_way_out():
    # GIVEN a corner at (1, 1) and the vehicle close to both walls (clearance 0.45 each)
    pts = _worlds.corner(1.0).points(0.05)
    pos = np.array([1.0 - RADIUS_M - 0.45, 1.0 - RADIUS_M - 0.45, 0.0])
    # WHEN commanded into the corner
    r = PF.apply(pos, (3.0, 3.0, 0.0), pts)
    # THEN two directions are constrained and almost nothing goes towards either wall: the
    # squared law's share, or the glide's approach_rate x (0.45 - soft margin), 0.1 m/s
    assert len(r.directions) >= 2
    glide = CFG.approach_rate_per_s * (0.45 - CFG.soft_margin_m)
    band_share = (1.0 - (CFG.soft_margin_m + CFG.band_m - 0.45) / CFG.band_m) ** 2 * 3.0
    allowed = max(glide, band_share) + 1e-9
    assert r.v_perf[0] < allowed
    assert r.v_perf[1] < allowed
    assert allowed < 0.15
    # WHEN commanded along one wall, away from the other
    r2 = PF.apply(pos, (-3.0, 0.0, 0.0), pts)
    # THEN it passes unchanged
    np.testing.assert_array_equal(r2.v_perf, (-3.0, 0.0, 0.0))


def test_corridor_command_along_it_is_unchanged():
    # GIVEN a 1.5 m corridor along x, vehicle centred
    pts = _worlds.corridor(1.5).points(0.05)
    # WHEN commanded along it at 5 m/s
    r = PF.apply((3.02, 0.0, 0.013), (5.0, 0.0, 0.0), pts)
    # THEN both walls are seen, as exactly opposite directions, and the command passes
    assert len(r.directions) == 2
    assert r.directions[0] @ r.directions[1] == pytest.approx(-1.0)
    np.testing.assert_allclose(r.v_perf, (5.0, 0.0, 0.0), atol=1e-9)


def test_narrow_corridor_inside_both_soft_margins_does_not_approach_either():
    # GIVEN a corridor so narrow that the vehicle is inside the soft margin of both walls
    pts = _worlds.corridor(1.0).points(0.05)
    # WHEN commanded sideways into one wall, off-centre
    r = PF.apply((3.0, 0.05, 0.0), (0.0, 2.0, 0.0), pts)
    # THEN it approaches neither wall
    for u in r.directions:
        assert r.v_perf @ u <= 1e-9


def test_no_ping_pong_between_two_walls_in_a_kinematic_loop():
    # GIVEN a wedge of two walls and a kinematic vehicle (position += v dt)
    pts = _worlds.corner(1.0).points(0.05)
    pos = np.array([-0.5, -0.2, 0.0])
    v_cmd = np.array([2.0, 2.6, 0.0])
    lateral = []
    # WHEN the filtered command is flown for 6 s at 50 Hz
    for _ in range(300):
        v = PF.apply(pos, v_cmd, pts).v_perf
        pos = pos + 0.02 * v
        lateral.append(v[0] - v[1])
    # THEN it settles: the velocity across the bisector does not keep changing sign
    late = np.array(lateral[150:])
    assert np.abs(late).max() < 0.05
    assert np.count_nonzero(np.diff(np.sign(np.round(late, 3))) != 0) <= 2


def test_non_finite_points_ignored_bad_inputs_raise():
    pts = np.array([[1.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [np.inf, 1.0, 1.0]])
    r = PF.apply(np.zeros(3), (1.0, 0.0, 0.0), pts)
    assert len(r.directions) == 1
    with pytest.raises(ValueError, match="v_des_mps"):
        PF.apply(np.zeros(3), (math.nan, 0.0, 0.0), pts)
    with pytest.raises(ValueError, match="points_m"):
        PF.apply(np.zeros(3), (1.0, 0.0, 0.0), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="position_m"):
        PF.apply((0.0, 0.0), (1.0, 0.0, 0.0), pts)


def test_no_obstacles_passes_and_empty_cloud_is_free_space():
    r = PF.apply(np.zeros(3), (4.0, 1.0, -1.0), np.empty((0, 3)))
    np.testing.assert_array_equal(r.v_perf, (4.0, 1.0, -1.0))
    assert r.directions.shape == (0, 3)


# ---------------------------------------------------------------------------- braking curve
#
# Every braking-curve test runs once per model preset (sorted(PRESETS): presets added later
# are covered).

CFG_BRAKE = FilterConfig(band_stop_factor=1.0)
BRAKE_PRESETS = sorted(PRESETS)
DV = BAND_TABLE_DV_MPS
# The band table's own sampling of the stopping distance (performance_filter.band_table).
TABLE_DT_S, TABLE_HORIZON_S = 0.02, 30.0


@pytest.fixture(scope="module", params=BRAKE_PRESETS)
def brake(request):
    """(preset name, model, the braking-curve filter, the raw stopping-distance table)."""
    params = get_preset(request.param)
    model = PredictionModel(params)
    n = int(math.ceil(CFG_BRAKE.max_speed_mps / DV - 1e-9)) + 1
    raw = np.array(
        [0.0]
        + [model.stopping_distance_m(i * DV, TABLE_DT_S, TABLE_HORIZON_S) for i in range(1, n)]
    )
    return request.param, model, PerformanceFilter(CFG_BRAKE, RADIUS_M, params), raw


@st.composite
def wide_scenes(draw, reach_m):
    """Obstacle points up to the braking filter's reach, and a command."""
    n = draw(st.integers(1, 4))
    pts = []
    for _ in range(n):
        u = draw(unit_vectors())
        c = draw(st.floats(0.01, reach_m - RADIUS_M - 1e-3))
        pts.append(u * (RADIUS_M + c))
    v = draw(unit_vectors()) * draw(st.floats(0.0, 5.0))
    return np.array(pts), v


@pytest.mark.parametrize("name", BRAKE_PRESETS)
def test_the_braking_curve_is_off_by_default_and_without_a_model(name):
    # GIVEN the default config (band_stop_factor = 0) with a model, and a factor without one
    pts = _worlds.wall(4.0).points(0.1)
    with_model = PerformanceFilter(CFG, RADIUS_M, get_preset(name))
    no_model = PerformanceFilter(CFG_BRAKE, RADIUS_M)
    # THEN both are the fixed-band filter
    assert with_model.band_table.size == 0
    assert no_model.band_table.size == 0
    for x in (0.0, 2.0, 2.5, 3.0):
        v = PF.apply((x, 0.0, 0.0), (5.0, 1.0, 0.0), pts).v_perf
        np.testing.assert_array_equal(
            with_model.apply((x, 0.0, 0.0), (5.0, 1.0, 0.0), pts).v_perf, v
        )
        np.testing.assert_array_equal(no_model.apply((x, 0.0, 0.0), (5.0, 1.0, 0.0), pts).v_perf, v)
    with pytest.raises(ValueError, match="model_params"):
        PerformanceFilter(CFG_BRAKE, RADIUS_M, name)


@settings(max_examples=75, deadline=None)
@given(data=st.data())
def test_braking_curve_never_a_larger_approach_nor_faster(brake, data):
    # GIVEN obstacles within the braking filter's reach and any command
    _, _, pf, _ = brake
    pts, v = data.draw(wide_scenes(pf.reach_m))
    # WHEN filtered with the preset's braking curve
    r = pf.apply(np.zeros(3), v, pts)
    # THEN no direction is approached faster than by the input, and outside the soft margin
    # the output is no faster than the input
    assert np.all(np.isfinite(r.v_perf))
    for u in r.directions:
        assert approach(r.v_perf, u) <= approach(v, u) + TOL
    if np.all(r.clearances_m >= CFG.soft_margin_m):
        assert np.linalg.norm(r.v_perf) <= np.linalg.norm(v) + TOL


@pytest.mark.parametrize("clearance_m", [0.6, 1.0, 2.0, 4.0, 7.0])
def test_braking_curve_keeps_the_approach_stoppable_and_the_parallel_speed(brake, clearance_m):
    # GIVEN the preset's braking curve and a wall ahead at a clearance within its reach
    _, model, pf, raw = brake
    wall_x = 10.0
    pts = _worlds.wall(wall_x, -12.0, 12.0).points(0.1)
    x = wall_x - RADIUS_M - clearance_m
    # WHEN commanded 5 m/s at 45 deg to the wall
    diag = 5.0 / math.sqrt(2.0)
    r = pf.apply((x, 0.0, 0.0), (diag, diag, 0.0), pts)
    # THEN the approach is at most one the model can stop from before the soft margin (up to
    # the table's interpolation), less than the fixed band would allow beyond it, and the
    # speed along the wall is kept
    approach_mps = float(r.v_perf[0])
    assert approach_mps <= PF.apply((x, 0.0, 0.0), (diag, diag, 0.0), pts).v_perf[0] + TOL
    stop_m = model.stopping_distance_m(max(approach_mps, 0.0), TABLE_DT_S, TABLE_HORIZON_S)
    # Linear interpolation between table speeds under-estimates a curve by at most
    # |f''| dv^2 / 8, and |f''| dv^2 is the table's second difference around the approach;
    # the stop is detected on a dt grid: STOPPED_SPEED_MPS * dt of travel.
    i = min(int(approach_mps / DV), len(raw) - 2)
    second_diff = np.abs(np.diff(raw, 2)[max(i - 1, 0) : i + 1]).max()
    tol_m = second_diff / 8.0 + STOPPED_SPEED_MPS * TABLE_DT_S
    assert stop_m <= max(clearance_m - CFG.soft_margin_m, 0.0) + tol_m
    assert r.v_perf[1] == pytest.approx(diag, abs=1e-6)


def test_braking_curve_ignores_the_ground_ring_below(brake):
    # GIVEN a ring of ground points 40 deg below horizontal (how a lidar sees the ground)
    _, _, pf, _ = brake
    az = np.linspace(0.0, 2.0 * math.pi, 24, endpoint=False)
    el = math.radians(-40.0)
    ring = 2.5 * np.stack(
        [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.full(az.size, math.sin(el))], axis=1
    )
    # WHEN commanded horizontally at 5 m/s
    r = pf.apply(np.zeros(3), (5.0, 0.0, 0.0), ring)
    # THEN the braking curve leaves those steep directions to the fixed band: unchanged
    np.testing.assert_allclose(r.v_perf, PF.apply(np.zeros(3), (5.0, 0.0, 0.0), ring).v_perf)
    np.testing.assert_allclose(r.v_perf, (5.0, 0.0, 0.0), atol=1e-9)


def test_stopping_distance_grows_with_speed(brake):
    # GIVEN the preset's stopping distance from level flight at each table speed
    _, _, _, raw = brake
    # THEN a faster start never stops shorter (what PX4 and the paper cascade do)
    drops = [(i * DV, raw[i], raw[i + 1]) for i in range(len(raw) - 1) if raw[i + 1] < raw[i]]
    assert drops == []


def test_band_table_is_the_least_non_decreasing_cover_of_the_stopping_distance(brake):
    # GIVEN the preset's scaled stopping-distance table (the filter's braking curve) and the
    # model's stopping distances at the same speeds, capped at the widest band
    _, _, pf, raw = brake
    table = pf.band_table
    needed = np.minimum(CFG_BRAKE.band_stop_factor * raw, BAND_MAX_M)
    # THEN it starts at 0, never shrinks as the approach grows (braking_speed inverts it by
    # bisection), never under-estimates the stop at a table speed, and is no wider than the
    # stop from that speed or a lower one requires
    assert table.shape == needed.shape
    assert table[0] == 0.0
    assert np.all(np.diff(table) >= 0.0)
    assert np.all(table >= needed)
    for i in range(len(table)):
        assert table[i] == needed[: i + 1].max()


def test_braking_speed_allows_only_speeds_that_stop_in_time(brake):
    # GIVEN the preset's braking curve and clearances across its range
    _, _, pf, raw = brake
    table = pf.band_table
    needed = np.minimum(CFG_BRAKE.band_stop_factor * raw, BAND_MAX_M)
    speeds = DV * np.arange(len(table))
    for dist_m in np.linspace(0.0, 1.1 * table[-1], 97):
        v = fk.braking_speed(float(dist_m), table, DV)
        # THEN from every table speed up to the allowed one the model stops within it ...
        assert np.all(needed[speeds <= v] <= dist_m + 1e-12), (dist_m, v)
        # ... and every table speed from which it and all slower ones stop in time is allowed
        ok = np.nonzero(np.maximum.accumulate(needed) <= dist_m)[0]
        assert v >= speeds[ok[-1]] - 1e-9


def test_braking_speed_inverts_the_table(brake):
    # GIVEN the preset's scaled stopping-distance table
    _, _, pf, _ = brake
    table = pf.band_table
    # THEN braking_speed is its piecewise-linear inverse, 0 at 0 and unbounded beyond its end
    assert fk.braking_speed(0.0, table, DV) == 0.0
    assert fk.braking_speed(table[-1] + 0.1, table, DV) == math.inf
    for i in range(1, len(table) - 1):
        if table[i + 1] > table[i]:  # on a flat stretch it answers the stretch's last speed
            assert fk.braking_speed(float(table[i]), table, DV) == pytest.approx(i * DV)
    # AND the band is the fixed one at rest and the table's entry (if wider) at a table speed
    assert pf.band_m(0.0) == CFG.band_m
    assert pf.band_m(3.0) == pytest.approx(max(CFG.band_m, table[round(3.0 / DV)]))


# ---------------------------------------------------------------------------- push-out speed


def _ground_ring(elevation_deg: float, n: int = 12, clearance_m: float = 0.1) -> np.ndarray:
    """Ground points all round below the vehicle at a shallow angle, inside the soft margin
    (what a lidar sees of the ground just before touch-down)."""
    el = math.radians(elevation_deg)
    r = RADIUS_M + clearance_m
    return np.array(
        [
            [r * math.cos(a) * math.cos(el), r * math.sin(a) * math.cos(el), -r * math.sin(el)]
            for a in np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
        ]
    )


@pytest.mark.parametrize("elevation_deg", [10.0, 1.0, 0.05])
def test_push_out_from_a_shallow_ring_of_directions_is_bounded(elevation_deg):
    # GIVEN a descent at 0.5 m/s and 12 obstacle directions all round at a shallow angle
    # below, inside the soft margin: meeting every push exactly needs push / sin(angle)
    # upwards (687 m/s at 0.05 deg before this bound; a landing in the fuzz benchmark sent a
    # 2e7 m/s setpoint)
    n = 12
    dirs = _ground_ring(elevation_deg, n) / (RADIUS_M + 0.1)
    v = np.array([0.0, 0.0, -0.5])
    out = np.zeros(3)
    scratch = [np.zeros(n) for _ in range(3)]
    fk.constrain_velocity(
        v, dirs, np.full(n, 0.1), n, CFG.soft_margin_m, CFG.band_m, np.zeros(0), 0.1,
        np.zeros(n), CFG.approach_tolerance_mps, CFG.approach_rate_per_s, CFG.push_gain_per_s,
        CFG.push_max_mps, *scratch, out,
    )  # fmt: skip
    # THEN the pushes are scaled down to at most push_max per orthogonal direction on top of
    # the command, and the output still points out (up)
    cap = math.sqrt(float(v @ v) + 3.0 * CFG.push_max_mps**2)
    assert np.all(np.isfinite(out))
    assert np.linalg.norm(out) <= cap + TOL
    assert out[2] > 1.0


@pytest.mark.parametrize("elevation_deg", [10.0, 3.0, 1.0, 0.3, 0.05])
def test_the_performance_filter_output_near_a_shallow_ring_is_bounded(elevation_deg):
    v = np.array([0.0, 0.0, -0.5])
    r = PF.apply(np.zeros(3), v, _ground_ring(elevation_deg))
    cap = math.sqrt(float(v @ v) + 3.0 * CFG.push_max_mps**2)
    assert np.all(np.isfinite(r.v_perf))
    assert np.linalg.norm(r.v_perf) <= cap + TOL


@settings(max_examples=300, deadline=None)
@given(scenes(min_clearance_m=0.0))
def test_the_output_is_never_faster_than_the_command_plus_the_push_bound(scene):
    pts, v = scene
    r = PF.apply(np.zeros(3), v, pts)
    cap = math.sqrt(float(v @ v) + 3.0 * CFG.push_max_mps**2)
    assert np.all(np.isfinite(r.v_perf))
    assert np.linalg.norm(r.v_perf) <= cap + TOL


@pytest.mark.parametrize("x_m", [-0.6, -0.4, -0.2, -0.1])
def test_a_corridors_mouth_does_not_stop_the_vehicle(x_m):
    # GIVEN the vehicle x_m before the mouth of a 1.5 m corridor (its two edges at y = ±0.75
    # m, 0.5 m of clearance each side once inside), commanded 2 m/s straight in
    edges = np.array([[0.0, 0.75, 0.0], [0.0, -0.75, 0.0]])
    position = np.array([x_m, 0.0, 0.0])
    u = edges - position
    clear = np.linalg.norm(u, axis=1)
    u /= clear[:, None]
    clear -= RADIUS_M
    v = np.array([2.0, 0.0, 0.0])
    glide = PF.apply_directions(v, u, clear)
    plain = PerformanceFilter(CFG.replace(approach_rate_per_s=0.0), RADIUS_M)
    squared = plain.apply_directions(v, u, clear)
    # THEN the approach towards each edge is allowed up to approach_rate x (clearance - soft
    # margin), a glide that reaches the soft margin only asymptotically ...
    for j in range(2):
        allowed = min(float(v @ u[j]), CFG.approach_rate_per_s * (clear[j] - CFG.soft_margin_m))
        assert float(glide.v_perf @ u[j]) >= allowed - 1e-9
    # ... so the vehicle enters at no less than the glide's speed (the two edges' sideways
    # components cancel), where the squared law alone (its allowance scales with the approach,
    # which vanishes as an edge turns sideways) would hold it at a crawl
    forward = min(2.0, CFG.approach_rate_per_s * (clear[0] - CFG.soft_margin_m) / u[0, 0])
    assert glide.v_perf[0] >= forward - 1e-9
    assert glide.v_perf[0] >= 0.45
    assert squared.v_perf[0] < 0.3
