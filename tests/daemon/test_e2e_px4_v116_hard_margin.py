"""End to end, issue 7's failure pinned: today's Backstop against the shim's px4-v1.16 pairing.

Real processes over loopback, as a user runs them (``sitl_shim.harness.px4_failure``):
``sitl-shim --world wall --pairing px4-v1.16 --seed S`` (PX4 v1.16's position and velocity
PID with its integral, SIH's drag, the px4-sih biased estimator), ``backstop run`` with the
shipped ``deploy/backstop.toml`` changed only in its ports (the daemon's default px4 preset,
the filter untouched), and the stock MAVSDK planner flying 5 m/s into the ``wall`` world's
wall head-on and at 45 degrees for 20 s, then 5 m/s away for 5 s.

The claim is Backstop's: in every one of those flights the vehicle stays outside the hard
margin, by the shim's ground truth. Today it does not (as on a real PX4: issue 7, "Why"), so
the test is a strict xfail; the next issue makes Backstop safe against this pairing, the test
then XPASSes, and strict turns that into a failure that says to remove the mark.

To keep the time bounded the flights stop at the first one that comes inside the margin: that
decides the assertion. When none does, every flight is flown. Only that outcome is the
expected failure (``raises=InsideHardMargin``): a flight that did not complete, or left no
ground truth, fails the test as a real error.
"""

from __future__ import annotations

import importlib.util

import pytest

from sitl_shim.harness.demo import HARD_MARGIN_M
from sitl_shim.harness.px4_failure import WALLS, format_row, run_one

SEEDS = range(10)

MEASURED = (
    "issue 7's failure, measured with `python -m sitl_shim.harness.px4_failure --seeds 0-9` "
    "(20 flights; 2-core machine shared with other jobs): square wall 2 of 10 inside the 0.2 m "
    "hard margin, seeds 0 and 6, both collisions (true clearance -0.035 and -0.079 m); 45 deg "
    "wall 1 of 10, seed 6 (0.073 m); the other 17 kept 0.24-1.04 m (20 Hz truth while Backstop "
    "flew). As on PX4, Backstop sends backup_commit_zero for ~15 s from ~8 m out while PX4 "
    "v1.16's velocity integral and biased estimate creep the vehicle on at 0.3 falling to "
    "0.05 m/s into the wall. A seed does not fix the outcome (the processes' timing does too): "
    "square seed 0 measured -0.142, -0.035 and +0.42 m in three runs, an earlier 10-seed square "
    "set 1 of 10 (seed 0); so with ~13 % of flights inside, all 20 outside (an XPASS) has a "
    "~6 % chance today"
)


class InsideHardMargin(AssertionError):
    """The shim's ground truth puts the vehicle inside the hard margin (the expected failure)."""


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
    if inside:
        raise InsideHardMargin(f"{format_row(run)}; logs in {run['log_dir']}")


@pytest.mark.e2e
@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("mavsdk") is None, reason="needs MAVSDK-Python")
@pytest.mark.xfail(strict=True, raises=InsideHardMargin, reason=MEASURED)
def test_backstop_keeps_the_hard_margin_against_px4_v116_at_both_walls_for_every_seed(tmp_path):
    # GIVEN today's Backstop between the stock MAVSDK planner and the shim's PX4 v1.16
    for wall in WALLS.values():
        for seed in SEEDS:
            # WHEN the planner flies 5 m/s into the wall (head-on, 45 deg), then away
            run = run_one(wall, seed, tmp_path)
            print(format_row(run))
            # THEN the vehicle stayed outside the hard margin, by the shim's ground truth
            _assert_outside_hard_margin(run)
