"""The explorer process's pure parts: where a scan lands, the box, the command line. The flight
itself is ``tests/harness/test_demo_e2e.py::test_the_cave_demo_explores_...``."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("pyoctomap")

from sitl_shim.harness.explorer.process import (  # noqa: E402
    box_core,
    main,
    rotation_ned_from_frd,
    scan_to_core,
)


def test_a_point_ahead_of_a_vehicle_facing_east_lands_east_of_it_in_the_core_frame():
    # GIVEN a vehicle at N 10, E 20, 1.5 m up (D -1.5), yawed 90 deg (facing east), level
    rot = rotation_ned_from_frd(0.0, 0.0, math.radians(90.0))
    position = np.array([10.0, 20.0, -1.5])
    # WHEN its lidar (FLU) sees a point 2 m ahead, one 1 m to its left and one 0.5 m above
    pts = scan_to_core(np.array([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.5]]), position, rot)
    # THEN in the core frame (x north, y west, z up): ahead is east (y more negative),
    # left is north, above is up
    assert np.allclose(pts[0], [10.0, -22.0, 1.5])
    assert np.allclose(pts[1], [11.0, -20.0, 1.5])
    assert np.allclose(pts[2], [10.0, -20.0, 2.0])


def test_a_pitched_vehicle_sees_the_point_ahead_lower():
    # GIVEN nose down by 10 deg, facing north
    rot = rotation_ned_from_frd(0.0, math.radians(-10.0), 0.0)
    p = scan_to_core(np.array([[5.0, 0.0, 0.0]]), np.zeros(3), rot)[0]
    # THEN the point 5 m along the sensor's axis is below the vehicle's height
    assert p[0] == pytest.approx(5.0 * math.cos(math.radians(10.0)))
    assert p[2] == pytest.approx(-5.0 * math.sin(math.radians(10.0)))


def test_the_box_maps_to_the_core_frame_and_bad_boxes_are_refused():
    assert box_core((0.0, 0.0, 40.0, 60.0)) == ((0.0, -60.0), (40.0, 0.0))
    with pytest.raises(ValueError, match="box"):
        box_core((0.0, 0.0, -1.0, 60.0))
    with pytest.raises(SystemExit):
        main(["--zenoh", "tcp/127.0.0.1:1", "--box", "0,0,40"])
    with pytest.raises(SystemExit):
        main(["--zenoh", "tcp/127.0.0.1:1", "--box", "0,10,40,5"])
