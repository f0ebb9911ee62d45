"""The backup study (``sitl_shim.harness.backup_study``) shows what the PX4 recordings show.

From 5 m/s a position setpoint at the estimated position ends the true forward motion within
about a second, while zero velocity lets the vehicle run on. The bounds are the recordings'
(``tests/data/px4_sih_v1.16_position_brake.summary.txt``, truth rows, 5 m/s: position at the
estimate ends forward motion after 0.98-1.17 s and 2.03-2.55 m; zero velocity is still moving
forward 6 s after the switch in 8 of 9 brakes, the ninth ending after 4.24 s, after 3.45-8.22
m), with margin: within 2 s and 4 m; zero velocity not stopped within 4 s, and further than
the position setpoint. The same must hold when the integral has charged for 20 s before the
switch (the study's own protocol): a longer cruise only adds to what carries the vehicle on.
"""

from __future__ import annotations

import json

import pytest

from sitl_shim import px4_recordings as rec
from sitl_shim.harness import backup_study as bs
from tests._data import DATA_DIR, PX4_POSITION_BRAKE_SUMMARY

# The recordings' figures the bounds come from (summary.txt, truth, 5 m/s).
POSITION_T_FWD_MAX_S = 2.0  # recorded 0.98-1.17 s (to < 0.1 m/s; to <= 0 a little later)
POSITION_EXCURSION_MAX_M = 4.0  # recorded 2.03-2.55 m
ZERO_VELOCITY_STILL_MOVING_S = 4.0  # recorded: never within 6 s in 8 of 9, else 4.24 s


@pytest.fixture(scope="module")
def from_5_mps():
    runs = bs.fly(5.0, seed=0, candidates=("a", "b"))
    return {(r.protocol, r.candidate): r.figures for r in runs}


@pytest.mark.parametrize("protocol", [bs.RECORDED.name, bs.STEADY.name])
def test_a_position_setpoint_stops_where_zero_velocity_runs_on(from_5_mps, protocol):
    zero = from_5_mps[(protocol, "a")]
    here = from_5_mps[(protocol, "b")]
    assert 4.0 < here.v0_mps < 5.5  # the 5 m/s step was flown (recorded v0 4.09-4.57)
    assert here.t_fwd_s is not None
    assert here.t_fwd_s <= POSITION_T_FWD_MAX_S
    assert here.excursion_m < POSITION_EXCURSION_MAX_M
    assert zero.t_fwd_s is None or zero.t_fwd_s > ZERO_VELOCITY_STILL_MOVING_S
    assert zero.excursion_m > here.excursion_m


def test_the_recordings_figures_are_the_summary_files():
    """The study's letters map onto the recordings' (a position at the estimate is their a),
    and the excursions it computes are summary.txt's."""
    runs = bs.recording_runs(DATA_DIR)
    summary = rec.read_position_brake_summary(PX4_POSITION_BRAKE_SUMMARY)
    for their, ours in bs.FROM_RECORDING_VARIANT.items():
        for speed in (1, 3, 5):
            values = [
                r.figures.excursion_m for r in runs if r.candidate == ours and r.speed_mps == speed
            ]
            expected = summary[("truth", their, speed)]["excur"]
            assert len(values) == expected.n
            assert min(values) == pytest.approx(expected.lo, abs=0.006)
            assert max(values) == pytest.approx(expected.hi, abs=0.006)


def test_the_command_line_prints_json_and_recommends(capsys):
    argv = ["--json", "--seeds", "1", "--speeds", "5", "--candidates", "a,b", "--no-recordings"]
    assert bs.main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    assert {(r["protocol"], r["candidate"]) for r in report["runs"]} == {
        (p, c) for p in ("recorded", "steady") for c in ("a", "b")
    }
    rec_ = report["recommendation"]
    assert (rec_["speed_mps"], rec_["candidate"], rec_["unreliable"]) == (5.0, "b", ["a"])
    bad_args = (["--speeds", "fast"], ["--speeds", "0"], ["--seeds", "0"], ["--candidates", "z"])
    for bad in bad_args:
        with pytest.raises(SystemExit):
            bs.main(bad)
