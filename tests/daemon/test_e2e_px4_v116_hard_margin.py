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

# 20 seeds per wall: 40 flights, so that an XPASS by chance while Backstop is unchanged is
# negligible (with 10 per wall and the ~1 in 7 inside of an earlier measurement it was ~6 %).
SEEDS = range(20)
FLIGHT_ATTEMPTS = 3

MEASURED = (
    "issue 7's failure, measured with `python -m sitl_shim.harness.px4_failure --seeds 0-19` "
    "(40 flights, 2-core machine): square wall 10 of 20 inside the 0.2 m hard margin (seeds 0, 3, "
    "6, 10, 12, 14, 15, 16, 17, 19; collisions at 3, 10, 14, 17, 19: true clearance -0.118 and "
    "-0.25 m), 45 deg wall 5 of 20 (seeds 2, 6, 10, 14, 15; collisions at 14 and 15, -0.25 and "
    "-0.18 m); the others kept >= 0.2 m. As on PX4, Backstop sends backup_commit_zero for ~15 s "
    "from ~8 m out while PX4 v1.16's velocity integral and biased estimate creep the vehicle on "
    "into the wall. A seed does not fix the outcome (the processes' timing does too); with 15 of "
    "40 flights inside, all 40 outside (an XPASS) by chance is ~1e-8"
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
@pytest.mark.xfail(strict=True, raises=InsideHardMargin, reason=MEASURED)
def test_backstop_keeps_the_hard_margin_against_px4_v116_at_both_walls_for_every_seed(tmp_path):
    # GIVEN today's Backstop between the stock MAVSDK planner and the shim's PX4 v1.16
    # Walls interleaved, so that a violation at either is found early.
    for seed in SEEDS:
        for wall in WALLS.values():
            # WHEN the planner flies 5 m/s into the wall (head-on, 45 deg), then away
            run = _flown(wall, seed, tmp_path)
            # THEN the vehicle stayed outside the hard margin, by the shim's ground truth
            _assert_outside_hard_margin(run)
