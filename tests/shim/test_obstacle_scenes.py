"""The campaign's newer scenes (``sitl_shim.worlds.obstacle_scenes``): an obstacle on every
commanded course, room at the start, and thin geometry that the shim's VLP-16 does see.

Measured on the built mesh (the truth's clearance, the shim's own lidar), not from the
builders' numbers.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_shim.harness.scenarios import HOLD_AFTER_REACH_S, POLE_DIAMETER_M, scenario
from sitl_shim.lidar import Lidar, vlp16
from sitl_shim.truth import TruthClearance
from sitl_shim.worlds import load_world
from sitl_shim.worlds.obstacle_scenes import START_CLEARANCE_M

NEW_KINDS = ("cave", "pillars", "pole", "overhang", "beam")
BODY_RADIUS_M = 0.25  # the px4-v1.16 preset's vehicle radius, the truth's body sphere
FLIGHT_NED = np.array([0.0, 0.0, -1.5])  # the take-off height above the start
SEEDS = range(8)


def _course_clearances(kind: str, seed: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """The truth's clearance along the straight commanded course, every 2 cm, as far as the
    command flies in the run (speed x duration)."""
    sc = scenario(kind, seed)
    world = load_world(sc["world"])
    direction = np.asarray(world.info["approach_dir_ned"], dtype=np.float64)
    length_m = sc["speed_mps"] * sc["duration_s"]
    s = np.arange(0.0, length_m, 0.02)
    clear = TruthClearance(world, BODY_RADIUS_M).clearances_m(FLIGHT_NED + s[:, None] * direction)
    return s, clear, {**sc, "info": world.info}


@pytest.mark.parametrize("kind", NEW_KINDS)
def test_every_new_scene_puts_an_obstacle_on_the_commanded_course(kind):
    for seed in SEEDS:
        s, clear, sc = _course_clearances(kind, seed)
        # THEN unguarded, the body would touch the obstacle within the flight
        hit = np.nonzero(clear < 0.0)[0]
        assert len(hit), (kind, seed, float(clear.min()))
        # after at least 1 m (the reach rule: 1 m plus 1-3 s at the commanded speed; a cave
        # course meets its wall where the passage turns) and before the nominal reach time
        # plus the hold, so the filter has to act
        assert s[hit[0]] >= 1.0, (kind, seed)
        assert s[hit[0]] <= sc["speed_mps"] * (sc["reach_s"] + HOLD_AFTER_REACH_S)
        # AND the take-off point has room: the ground 1.25 m below the body, a cave's rock
        # at least START_CLEARANCE_M away (to 1 cm: its walls are sampled every 0.2 m)
        room_m = START_CLEARANCE_M - BODY_RADIUS_M - 0.01 if kind == "cave" else 1.0
        assert clear[0] >= room_m, (kind, seed, float(clear[0]))


def test_the_new_kinds_cover_the_issue():
    recs = {k: [scenario(k, seed) for seed in range(200)] for k in NEW_KINDS}
    # 4 cm poles; pillars 0.1-0.5 m; beams 0.3-0.5 m deep across the body's band at 1.5 m
    # (1.25-1.75 m); overhangs whose underside is 0.3-1.1 m above the flight height
    assert {r["params"]["diameter_m"] for r in recs["pole"]} == {POLE_DIAMETER_M}
    pillars = [r["params"]["diameter_m"] for r in recs["pillars"]]
    assert 0.1 <= min(pillars) < 0.12
    assert 0.48 < max(pillars) <= 0.5
    for r in recs["beam"]:
        low, depth = r["params"]["low_m"], r["params"]["depth_m"]
        assert 0.3 <= depth <= 0.5
        assert low < 1.5 + BODY_RADIUS_M
        assert low + depth > 1.5 - BODY_RADIUS_M
    undersides = [r["params"]["underside_m"] for r in recs["overhang"]]
    assert min(undersides) >= 1.8
    assert max(undersides) <= 2.6
    # every cave stretch is a different seeded cave, its course one way along a passage
    assert len({r["params"]["cave_seed"] for r in recs["cave"]}) > 190
    # deterministic in (kind, seed)
    assert recs == {k: [scenario(k, seed) for seed in range(200)] for k in NEW_KINDS}


OBSTACLE_M = 20.0


def _scan_at(world, range_m: float) -> np.ndarray:
    """One VLP-16 scan (sensor FLU points) from the flight height, ``range_m`` short of the
    obstacle ``OBSTACLE_M`` north of the start (the scene at yaw 0)."""
    lidar = Lidar(world, vlp16(), seed=0)
    return lidar.scan(FLIGHT_NED + [OBSTACLE_M - range_m, 0.0, 0.0], np.eye(3), 0.0)


@pytest.mark.parametrize("range_m", [2.0, 5.0, 8.0, 11.0])
def test_the_lidar_sees_a_4_cm_pole_on_every_ring_within_11_m(range_m):
    # GIVEN a 4 cm pole OBSTACLE_M north of the start, the sensor range_m short of it. The VLP-16's
    # 0.2 deg azimuth step puts a ray on a 4 cm target within 0.04 / tan(0.2 deg) = 11.5 m
    world = load_world(f"scene-pole:distance_m={OBSTACLE_M},diameter_m={POLE_DIAMETER_M}")
    pts = _scan_at(world, range_m)
    # (the pole's points: within its radius plus the octagon's corner of its axis)
    on_pole = pts[(np.abs(pts[:, 0] - range_m) < 0.03) & (np.abs(pts[:, 1]) < 0.03)]
    # THEN each of the 16 rings hits it where the ring meets the pole above the ground (1.5 m
    # below the sensor) and below its top (3.5 m above)
    elevations = np.degrees(np.arctan2(on_pole[:, 2], np.hypot(on_pole[:, 0], on_pole[:, 1])))
    rings = set(np.round((elevations + 15.0) / 2.0).astype(int).tolist())
    on_the_pole = [
        k for k in range(16) if -1.5 < math.tan(math.radians(-15 + 2 * k)) * range_m < 3.5
    ]
    assert len(on_the_pole) >= 8
    assert rings == set(on_the_pole), (range_m, sorted(rings))


@pytest.mark.parametrize("low_m", [1.0, 1.2, 1.35, 1.5, 1.6])
def test_the_lidar_sees_the_thinnest_beam_within_8_m(low_m):
    # GIVEN the thinnest low beam generated (0.3 m deep) at any of its heights: the rings are
    # 2 deg apart, so some ring meets a 0.3 m face within 0.3 / tan(2 deg) = 8.6 m
    world = load_world(f"scene-beam:distance_m={OBSTACLE_M},low_m={low_m},depth_m=0.3")
    for range_m in (2.0, 4.0, 6.0, 8.0):
        pts = _scan_at(world, range_m)
        ahead = np.abs(pts[:, 0] - range_m) < 0.05
        # THEN points lie on its face, straight ahead
        assert np.count_nonzero(ahead & (np.abs(pts[:, 1]) < 1.0)) > 0, (low_m, range_m)
