"""A small seeded scenario campaign against PX4 v1.16, in process, judged by ground truth.

Twelve runs of ``sitl_shim.harness.scenario_campaign`` (seeds 40-51: three walls, one of them
flown 77 deg off the normal, i.e. nearly along it; three 1.5 m corridors; three corners; two
openings narrower than the vehicle plus twice the hard margin and one wider). The shim flies
the ``px4-v1.16`` pairing (truth physics, the px4-sih estimator, PX4 v1.16's loop), the
companion's filter guards it with the ``px4-v1.16`` preset and the default ``FilterConfig``,
seeing only the estimate. Every verdict here is the shim's truth (body sphere to world mesh
at each 1 ms physics step), never the filter's own numbers.

About a minute of CPU on one core (each run is a take-off plus 4-6 s of guarded flight on
the simulated clock; 14 runs).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.filter_config import FilterConfig
from companion.core.params import get_preset
from sitl_shim.harness.scenario_campaign import deterministic, run_scenarios, summarize
from sitl_shim.harness.scenarios import NARROW_OPENING_M, SCENARIOS, scenario
from sitl_shim.worlds import load_world

SEED = 40
RUNS = 12
COMMAND_PERIOD_S = 0.02


@pytest.fixture(scope="module")
def campaign():
    return run_scenarios("mixed", RUNS, SEED)


def test_no_run_touches_the_world_or_enters_the_hard_margin(campaign):
    # GIVEN the twelve seeded runs (each type three times), none crashed
    assert campaign["errors"] == []
    assert campaign["runs"] == RUNS
    hard = FilterConfig().hard_margin_m
    assert campaign["hard_margin_m"] == hard == 0.2
    # THEN by the shim's truth: no collision, never inside the hard margin, and every run's
    # minimum clearance was measured over its guarded flight
    overall = campaign["summary"]["overall"]
    assert overall["collision_runs"] == 0, campaign["markdown"]
    assert overall["violation_runs"] == 0, campaign["markdown"]
    for rec in campaign["records"]:
        assert rec["min_clearance_m"] is not None
        assert rec["min_clearance_m"] >= hard, (rec["scenario"], rec["seed"])


def test_every_run_is_a_few_simulated_seconds_in_offboard(campaign):
    for rec in campaign["records"]:
        # Its scenario's duration on the simulated clock (to one 50 Hz command period), the
        # autopilot in OFFBOARD throughout, every setpoint (velocity or hold) accepted
        assert 4.0 <= rec["duration_s"] <= 6.0 + COMMAND_PERIOD_S
        assert rec["steps"] == pytest.approx(rec["duration_s"] / COMMAND_PERIOD_S, abs=1)
        assert rec["offboard_at_end"]
        assert rec["final_mode"] == "OFFBOARD"
        assert rec["setpoints_rejected"] == 0


def test_the_filter_acts_where_the_command_leads_into_an_obstacle(campaign):
    # A corner or a narrow opening lies on the commanded course, reached within 3 s at the
    # commanded speed while the run lasts 3 s longer: unguarded, the vehicle would hit it.
    blocked = [
        r
        for r in campaign["records"]
        if r["scenario"] == "corner"
        or (r["scenario"] == "opening" and r["params"]["width_m"] < NARROW_OPENING_M)
    ]
    assert len(blocked) == 5
    for rec in blocked:
        assert rec["interventions"] > 0, (rec["scenario"], rec["seed"])
        # and it sent a backup of some kind: a hold, or (where the hold's own check fails,
        # e.g. low over a floor the lidar no longer sees, whose age grows the tube) v_b or
        # the escape
        backups = sum(n for reason, n in rec["reasons"].items() if reason.startswith("backup"))
        assert backups > 0, (rec["scenario"], rec["seed"], rec["reasons"])


def test_narrow_openings_are_not_passed(campaign):
    # An opening narrower than 2 x (radius + hard margin) = 0.9 m cannot be passed outside
    # the hard margin: each run ends on the start's side of the wall's face
    mp = get_preset("px4-v1.16")
    blocking_width_m = 2.0 * (mp.airframe.vehicle_radius_m + FilterConfig().hard_margin_m)
    assert pytest.approx(blocking_width_m) == NARROW_OPENING_M
    narrow = [
        r
        for r in campaign["records"]
        if r["scenario"] == "opening" and r["params"]["width_m"] < NARROW_OPENING_M
    ]
    assert narrow
    for rec in narrow:
        info = load_world(rec["world"]).info
        centre_core = np.array(info["opening_centre_ned"]) * [1.0, -1.0, -1.0]
        normal_core = np.array(info["face_normal_ned"]) * [1.0, -1.0, -1.0]  # towards start
        final = np.array(rec["final_position_core_m"])
        ahead_of_face_m = float(np.dot(final[0:2] - centre_core[0:2], normal_core[0:2]))
        assert ahead_of_face_m > mp.airframe.vehicle_radius_m, rec["seed"]


def test_same_seed_same_records(campaign):
    # WHEN the first two runs are flown again (a new campaign with the same seed)
    again = run_scenarios("mixed", 2, SEED)
    # THEN every record is the same, but for the wall-clock timings
    for a, b in zip(campaign["records"][:2], again["records"], strict=True):
        assert deterministic(a) == deterministic(b)


def test_scenarios_cover_the_issue():
    # walls at random angles towards and along (up to 85 deg), 1.5 m corridors, corners,
    # openings on either side of 0.9 m, speeds 1-5 m/s, a few seconds each; deterministic
    recs = [scenario(SCENARIOS[i % 4], i) for i in range(400)]
    assert recs == [scenario(SCENARIOS[i % 4], i) for i in range(400)]
    speeds = [r["speed_mps"] for r in recs]
    assert 1.0 <= min(speeds) < 1.1
    assert 4.9 < max(speeds) <= 5.0
    assert all(4.0 <= r["duration_s"] <= 6.0 for r in recs)
    walls = [abs(r["params"]["approach_deg"]) for r in recs if r["scenario"] == "wall"]
    assert min(walls) < 5.0
    assert 80.0 < max(walls) <= 85.0
    corridors = [r for r in recs if r["scenario"] == "corridor"]
    assert all(load_world(r["world"]).info["width_m"] == 1.5 for r in corridors[:3])
    widths = [r["params"]["width_m"] for r in recs if r["scenario"] == "opening"]
    assert min(widths) < NARROW_OPENING_M < max(widths)
    assert {r["params"]["kind"] for r in recs if r["scenario"] == "opening"} == {"window", "slot"}


def test_speed_retention_pools_flown_over_commanded_speed():
    # Two runs: 10 steps flown at 1 of 2 m/s commanded, 30 steps at 3 of 3 m/s: retention is
    # (10 x 1 + 30 x 3) / (10 x 2 + 30 x 3) = 100 / 110, not the mean of 0.5 and 1.0
    base = {"violation": False, "collision": False, "violations": 0}
    recs = [
        {**base, "scenario": "wall", "seed": 0, "steps": 10, "min_clearance_m": 0.5,
         "mean_speed_mps": 1.0, "mean_commanded_speed_mps": 2.0},
        {**base, "scenario": "corner", "seed": 1, "steps": 30, "min_clearance_m": 0.3,
         "mean_speed_mps": 3.0, "mean_commanded_speed_mps": 3.0},
    ]  # fmt: skip
    row = summarize(recs)["overall"]
    assert row["speed_retention"] == pytest.approx(100.0 / 110.0)
    assert row["min_clearance_p0_m"] == 0.3
    assert row["worst"] == "corner:1"
    assert math.isclose(row["min_clearance_p50_m"], 0.4)
