"""End to end: Backstop keeps the hard margin against the shim's px4-v1.16 pairing.

Real processes over loopback, as a user runs them (``sitl_shim.harness.px4_failure``):
``sitl-shim --world wall --pairing px4-v1.16 --seed S`` (PX4 v1.16's position and velocity
PID with its integral, SIH's drag, the px4-sih biased estimator: the shim's default),
``backstop run`` with the shipped ``deploy/backstop.toml`` changed only in its ports (the
daemon's default px4-v1.16 preset), and the stock MAVSDK planner flying 5 m/s into the
``wall`` world's wall head-on and at 45 degrees for 20 s, then 5 m/s away for 5 s.

The claim is Backstop's: in every one of those flights the vehicle stays outside the hard
margin, by the shim's ground truth. Issue 7 pinned the opposite (a strict xfail: 15 of 40
flights inside, 7 collisions, as on a real PX4); issue 8 turned it round. A seed does not fix
the outcome (the processes' timing does too), so more seeds are more evidence: CI flies
SEEDS per wall, the issue's 20 per wall are ``python -m sitl_shim.harness.px4_failure --seeds
0-19`` (figures in the README).

A flight that did not complete, or left no ground truth, is flown again (a MAVSDK time-out on
a loaded machine decides nothing); the last attempt counts.
"""

from __future__ import annotations

import importlib.util

import pytest

from sitl_shim.harness.demo import HARD_MARGIN_M
from sitl_shim.harness.px4_failure import WALLS, format_row, run_one

SEEDS = range(3)
FLIGHT_ATTEMPTS = 3


def _assert_outside_hard_margin(run: dict) -> None:
    """The flight's ground truth: no collision, no hard-margin violation (both counted by the
    shim at every physics step), and no truth sample inside the margin while Backstop flew."""
    assert run["outcome"] == "done", run  # a flight that did not complete decides nothing
    assert run["min_clearance_m"] is not None, run  # nor one without the shim's summary
    inside = (
        run["collisions"] > 0
        or run["violations"] > 0
        or run["min_clearance_m"] < HARD_MARGIN_M
        or run["offboard_min_clearance_m"] < HARD_MARGIN_M
    )
    assert not inside, f"{format_row(run)}; logs in {run['log_dir']}"


def _flown(wall, seed: int, tmp_path) -> dict:
    """One flight, flown again if it did not complete (a MAVSDK time-out on a loaded
    machine: such a flight decides nothing either way); the last attempt's result."""
    for attempt in range(FLIGHT_ATTEMPTS):
        run = run_one(wall, seed, tmp_path / f"attempt{attempt}")
        print(format_row(run))
        if run["outcome"] == "done":
            break
    return run


@pytest.mark.e2e
@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("mavsdk") is None, reason="needs MAVSDK-Python")
def test_backstop_keeps_the_hard_margin_against_px4_v116_at_both_walls_for_every_seed(tmp_path):
    # GIVEN Backstop (its shipped configuration) between the stock MAVSDK planner and the
    # shim's PX4 v1.16. Walls interleaved, so that a violation at either is found early.
    for seed in SEEDS:
        for wall in WALLS.values():
            # WHEN the planner flies 5 m/s into the wall (head-on, 45 deg), then away
            run = _flown(wall, seed, tmp_path)
            # THEN the vehicle stayed outside the hard margin, by the shim's ground truth
            _assert_outside_hard_margin(run)
            # AND it did fly at the wall (face 10 m north): a guard that keeps the vehicle
            # from moving is not safe but broken; 6 m leaves 3.75 m of clearance, more than
            # the 5 m/s hold's 2.9 m excursion plus the soft margin
            assert run["offboard_max_north_m"] > 6.0, format_row(run)
