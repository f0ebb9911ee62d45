"""The observed column (companion.core.observed_space) against SensorView.sees as the oracle."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.cloud_memory import CloudMemory, SensorView
from companion.core.observed_space import ObservedViews, observed_column_m, upright_band_tans

RADIUS_M = 0.25
TAN15 = math.tan(math.radians(15.0))


def _views(origins, tan_up=TAN15, tan_down=TAN15, range_m=100.0) -> ObservedViews:
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    n = len(o)
    return ObservedViews(o, np.full(n, tan_up), np.full(n, tan_down), np.full(n, range_m))


def test_a_hovering_lidar_knows_only_its_own_body_above_and_below():
    # GIVEN every scan from where the vehicle hovers (a +-15 deg lidar)
    views = _views([[0.0, 0.0, 1.5]] * 3)
    # THEN straight up and down only the body's own sphere is observed
    up, down = observed_column_m([0.0, 0.0, 1.5], views, RADIUS_M, 20.0)
    assert up == pytest.approx(RADIUS_M)
    assert down == pytest.approx(RADIUS_M)


def test_a_scan_from_ten_metres_back_saw_the_column_up_to_its_band():
    # GIVEN a scan taken 10 m back at the same height
    views = _views([[-10.0, 0.0, 1.5]])
    up, down = observed_column_m([0.0, 0.0, 1.5], views, RADIUS_M, 20.0)
    # THEN the column is observed up to 10 tan(15 deg) either way (2.68 m)
    assert up == pytest.approx(10.0 * TAN15)
    assert down == pytest.approx(10.0 * TAN15)
    # AND capped at the range asked for, and nothing beyond the scan's range
    assert observed_column_m([0.0, 0.0, 1.5], views, RADIUS_M, 1.0) == (1.0, 1.0)
    short = _views([[-10.0, 0.0, 1.5]], range_m=5.0)
    assert observed_column_m([0.0, 0.0, 1.5], short, RADIUS_M, 20.0) == (RADIUS_M, RADIUS_M)


def test_a_vertical_climb_knows_the_column_it_climbed_and_a_gap_ends_it():
    # GIVEN scans every 0.1 m of a climb from 0.1 m to 1.5 m (each origin's body sphere)
    climb = [[0.0, 0.0, z] for z in np.arange(0.1, 1.51, 0.1)]
    up, down = observed_column_m([0.0, 0.0, 1.5], _views(climb), RADIUS_M, 20.0)
    # THEN below it is observed down to the lowest origin's sphere, above only its own sphere
    assert down == pytest.approx(1.4 + RADIUS_M)
    assert up == pytest.approx(RADIUS_M)
    # AND scans 0.6 m apart leave gaps between their spheres: the column ends at the first
    sparse = [[0.0, 0.0, 1.5], [0.0, 0.0, 0.9]]
    assert observed_column_m([0.0, 0.0, 1.5], _views(sparse), RADIUS_M, 20.0)[1] == (
        pytest.approx(RADIUS_M)
    )


def test_a_sensor_tilted_past_its_band_contributes_nothing_and_a_smaller_tilt_narrows_it():
    def rotation(tilt_deg):
        t = math.radians(tilt_deg)
        return np.array([[math.cos(t), 0.0, math.sin(t)], [0.0, 1.0, 0.0], [-math.sin(t), 0.0,
                         math.cos(t)]])  # fmt: skip

    fov = (-math.radians(15.0), math.radians(15.0))
    assert upright_band_tans(rotation(20.0), *fov) == (0.0, 0.0)
    up, down = upright_band_tans(rotation(5.0), *fov)
    assert up == pytest.approx(math.tan(math.radians(10.0)))
    assert down == pytest.approx(math.tan(math.radians(10.0)))


@settings(max_examples=200, deadline=None)
@given(
    origins=st.lists(
        st.tuples(st.floats(-12.0, 12.0), st.floats(-12.0, 12.0), st.floats(-3.0, 3.0)),
        min_size=1,
        max_size=8,
    ),
    position=st.tuples(st.floats(-2.0, 2.0), st.floats(-2.0, 2.0), st.floats(-1.0, 1.0)),
)
def test_the_column_is_observed_below_its_ends_and_not_just_past_them(origins, position):
    # GIVEN upright +-15 deg scans (range 8 m) from random origins
    views = [SensorView(o, np.eye(3), max_range_m=8.0) for o in origins]
    ov = _views(origins, range_m=8.0)
    p = np.asarray(position)
    up, down = observed_column_m(p, ov, RADIUS_M, 20.0)

    def observed(z: float) -> bool:
        q = np.array([[p[0], p[1], z]])
        near = np.linalg.norm(np.asarray(origins) - q, axis=1).min() <= RADIUS_M + 1e-9
        mine = abs(z - p[2]) <= RADIUS_M + 1e-9
        return bool(near or mine or any(v.sees(q)[0] for v in views))

    # THEN every point of the column within the reported ends is observed by some scan (or a
    # body sphere), and the points just past each end are not (unless capped)
    for z in np.linspace(p[2] - down, p[2] + up, 41)[1:-1]:
        assert observed(float(z)), z
    if up < 20.0:
        assert not observed(p[2] + up + 1e-6)
    if down < 20.0:
        assert not observed(p[2] - down - 1e-6)


def test_the_memory_remembers_views_merges_a_hover_and_forgets_them_with_the_blind_age():
    memory = CloudMemory(max_age_s=2.0, blind_max_age_s=30.0)
    assert memory.observed_views(0.0) is None
    wall = np.array([[5.0, y, z] for y in np.arange(-1, 1, 0.1) for z in (0.5, 1.0, 1.5)])
    for k in range(5):  # a hover: one view
        memory.insert(wall, 0.1 * k, view=SensorView((0.0, 0.0, 1.5), np.eye(3)))
    memory.insert(wall, 1.0, view=SensorView((2.0, 0.0, 1.5), np.eye(3)))
    views = memory.observed_views(1.0)
    assert len(views) == 2
    np.testing.assert_allclose(views.origins_m, [[0.0, 0.0, 1.5], [2.0, 0.0, 1.5]])
    np.testing.assert_allclose(views.tan_up, TAN15)
    # AND a scan without a view adds none; 30 s later (the blind age) only the newer is left
    memory.insert(wall, 20.0)
    assert len(memory.observed_views(20.0)) == 2
    assert len(memory.observed_views(30.5)) == 1
    assert memory.observed_views(31.5) is None
