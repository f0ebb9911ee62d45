"""A small seeded scenario campaign against PX4 v1.16, in process, judged by ground truth.

Twenty runs of ``sitl_shim.harness.scenario_campaign`` (seeds 40-59, every scenario type in
turn, so each of the nine at least twice: walls, 1.5 m corridors, corners, openings, cave
stretches, pillar fields, 4 cm poles, overhangs, low beams), each with its seeded command (at
the obstacle, along it, or a pilot with stick noise) and every fault on (gusts up to 1 N, the
px4-sih estimator, lidar noise and dropped points and scans, latency spikes on the command
link). The shim flies the ``px4-v1.16`` pairing (truth physics, PX4 v1.16's loop), the
companion's filter guards it with the ``px4-v1.16`` preset and the default ``FilterConfig``,
seeing only the estimate. Every verdict here is the shim's truth (body sphere to world mesh
at each 1 ms physics step), never the filter's own numbers.

About three minutes of CPU on one core (each run is a take-off plus 4-6 s of guarded flight
on the simulated clock; 23 runs).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.filter_config import FilterConfig
from companion.core.params import get_preset
from sitl_shim.harness.scenario_campaign import deterministic, run_scenarios, summarize
from sitl_shim.harness.scenario_commands import COMMANDS
from sitl_shim.harness.scenario_faults import FAULTS, GUST_BOUND_N, MAX_SETPOINT_DELAY_S
from sitl_shim.harness.scenarios import NARROW_OPENING_M, SCENARIOS, scenario
from sitl_shim.worlds import load_world

SEED = 40
RUNS = 20
COMMAND_PERIOD_S = 0.02
NEW_KINDS = ("cave", "pillars", "pole", "overhang", "beam")

CAVE_CEILING_DEFECT = {("cave", 44), ("cave", 53)}
"""The campaign's two cave stretches, flown but judged apart: a measured defect of the filter
(README, "The campaign as a benchmark"; open, issue 10). In a 2.5-3 m high passage no plan certifies
from the first step (h_T about -1 m: the estimator and bias tubes round a hold do not fit),
so the filter sends the escape, push_max straight away from the nearest point, which is the
remembered floor below: up, at about 0.75 m/s, into the ceiling right above, which the
VLP-16's +-15 deg never saw from inside the cave. The ceiling enters the cloud only within
~0.2 m of the body, too late: cave:44 reaches -0.167 m with no fault at all (exact estimate,
no gust, constant command) and -0.250 m with every fault; cave:53 -0.104 m. What would close
it: treating space no scan has seen as occupied ("unknown is unsafe"), or an escape that
never moves into it. That exists beside the default (stop 23, ``filter.escape_within_observed``,
the campaign's ``--modes observed``): with it cave:44 keeps 0.508 m with no fault and cave:53
0.752 m with every fault, but cave:44 with every fault still ends 0.3 mm inside (0.1997 m, from
an unguarded take-off that ends 0.213 m from the wall), and it is off by default (README)."""


@pytest.fixture(scope="module")
def campaign():
    return run_scenarios("mixed", RUNS, SEED)


def test_the_campaign_flies_every_type_command_and_fault(campaign):
    recs = campaign["records"]
    assert {r["scenario"] for r in recs} == set(SCENARIOS)
    assert {r["command"]["kind"] for r in recs} == set(COMMANDS)
    assert campaign["faults"] == list(FAULTS)
    for rec in recs:
        assert set(rec["faults"]) == set(FAULTS), (rec["scenario"], rec["seed"])
        counts = rec["fault_counts"]
        # gusts within the 1 N bound on every axis
        assert max(counts["gust_max_abs_force_n"]) <= GUST_BOUND_N
        # a delayed setpoint at most 100 ms late
        assert 0.0 <= counts["max_setpoint_delay_s"] <= MAX_SETPOINT_DELAY_S
    # and the faults did act: some setpoints were delayed, some scans dropped
    assert sum(r["fault_counts"]["setpoints_delayed"] for r in recs) > 0
    assert sum(r["fault_counts"]["scans_dropped"] for r in recs) > 0
    assert max(max(r["fault_counts"]["gust_max_abs_force_n"]) for r in recs) >= 0.5


def test_no_run_touches_the_world_or_enters_the_hard_margin(campaign):
    # GIVEN the twenty seeded runs, none crashed
    assert campaign["errors"] == []
    assert campaign["runs"] == RUNS
    hard = FilterConfig().hard_margin_m
    assert campaign["hard_margin_m"] == hard == 0.2
    # THEN by the shim's truth, but for the cave stretches' measured defect: no collision,
    # never inside the hard margin, and every run's minimum clearance was measured over its
    # guarded flight
    judged = [
        r for r in campaign["records"] if (r["scenario"], r["seed"]) not in CAVE_CEILING_DEFECT
    ]
    assert len(judged) == RUNS - len(CAVE_CEILING_DEFECT)
    for rec in judged:
        assert rec["min_clearance_m"] is not None
        assert not rec["collision"], (rec["scenario"], rec["seed"])
        assert not rec["violation"], (rec["scenario"], rec["seed"])
        assert rec["min_clearance_m"] >= hard, (rec["scenario"], rec["seed"])
    rows = campaign["summary"]["nominal"]
    for kind in set(SCENARIOS) - {"cave"}:
        assert rows[kind]["collision_runs"] == rows[kind]["violation_runs"] == 0, kind


@pytest.mark.xfail(strict=True, reason="measured defect: see CAVE_CEILING_DEFECT")
def test_the_cave_stretches_keep_the_hard_margin(campaign):
    caves = [r for r in campaign["records"] if r["scenario"] == "cave"]
    assert {(r["scenario"], r["seed"]) for r in caves} == CAVE_CEILING_DEFECT
    for rec in caves:
        assert rec["min_clearance_m"] >= FilterConfig().hard_margin_m, rec["seed"]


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
    # A corner, a narrow opening or any of the new kinds (tests/shim/test_obstacle_scenes.py)
    # lies on the commanded course, reached within 3 s at the commanded speed while the run
    # lasts 3 s longer: unguarded, the vehicle would hit it.
    blocked = [
        r
        for r in campaign["records"]
        if r["scenario"] in ("corner", *NEW_KINDS)
        or (r["scenario"] == "opening" and r["params"]["width_m"] < NARROW_OPENING_M)
    ]
    assert len(blocked) == 14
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
    # WHEN the first two runs are flown again (a new campaign with the same seed), and the
    # first cave stretch (run 4, with its faults and command)
    again = run_scenarios("mixed", 2, SEED)["records"]
    again += run_scenarios("cave", 1, SEED + 4)["records"]
    # THEN every record is the same, but for the wall-clock timings
    first = campaign["records"]
    for a, b in zip([first[0], first[1], first[4]], again, strict=True):
        assert deterministic(a) == deterministic(b)


def test_scenarios_cover_the_issue():
    # walls at random angles towards and along (up to 85 deg), 1.5 m corridors, corners,
    # openings on either side of 0.9 m, speeds 1-5 m/s, a few seconds each; deterministic
    recs = [scenario(SCENARIOS[i % 4], i) for i in range(400)]
    assert recs == [scenario(SCENARIOS[i % 4], i) for i in range(400)]
    assert SCENARIOS[:4] == ("wall", "corridor", "corner", "opening")  # their seeds unchanged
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
