"""The PX4 failure measurement's own parts (no processes): seeds, walls, the per-run judgement
from the shim's truth and the report. The flights are in
``tests/daemon/test_e2e_px4_v116_hard_margin.py``."""

from __future__ import annotations

import pytest

from sitl_shim.harness import px4_failure as pf


def test_seed_lists_and_ranges_parse_in_order_each_once():
    assert pf.parse_seeds("0-9") == list(range(10))
    assert pf.parse_seeds("3, 1,3,0-1") == [3, 1, 0]
    for bad in ("", "a", "5-2", "1-x"):
        with pytest.raises(ValueError, match="seeds"):
            pf.parse_seeds(bad)


def test_walls_are_the_square_one_head_on_and_the_45_degree_one():
    square, diag = pf.parse_walls("square,45")
    assert (square.heading_deg, square.shim_extra) == (0.0, ())
    # the 45 degree course starts 18 m west so that it meets the 20 m wall 8 m west of its
    # centre: a slide along it cannot reach the edge (that would measure a corner)
    assert diag.heading_deg == 45.0
    assert diag.shim_extra == ("--start", "0,-18,0")
    with pytest.raises(ValueError, match="walls"):
        pf.parse_walls("square,60")


def _truth(t: float, north: float, clearance: float, mode: str = "OFFBOARD") -> dict:
    return {"_rx": t, "mode": mode, "clearance_m": clearance, "position_ned": [north, 0, -2]}


def test_offboard_figures_come_from_the_truth_while_backstop_flew():
    truth = [
        _truth(0.0, 0.0, 0.21, mode="AUTO.TAKEOFF"),  # PX4's own take-off: not Backstop's
        _truth(1.0, 5.0, 2.0),
        _truth(2.0, 9.4, 0.35),
        _truth(3.0, 9.3, 0.45),
    ]
    closest = pf._offboard_closest(truth)
    assert closest["offboard_min_clearance_position_ned"] == [9.4, 0, -2]
    assert closest["offboard_max_north_m"] == 9.4
    status = [{"_rx": 0.5, "reason": "pass"}, {"_rx": 1.5, "reason": "backup_commit_zero"}]
    status.append({"_rx": 2.5, "reason": "backup_commit_zero"})
    assert pf._offboard_reasons(status, truth) == {"backup_commit_zero": 2}


def _run(wall: str, seed: int, inside: bool | None, clearance: float | None) -> dict:
    return {"wall": wall, "seed": seed, "outcome": "done", "inside_margin": inside,
            "collisions": 1 if clearance is not None and clearance < 0 else 0,
            "offboard_min_clearance_m": clearance, "min_clearance_m": 0.2005}  # fmt: skip


def test_report_counts_the_runs_inside_the_margin_per_wall():
    runs = [
        _run("square", 0, True, -0.14),
        _run("square", 1, False, 0.54),
        _run("45", 0, True, 0.12),
    ]
    out = pf.report(runs, stopped_early=False)
    assert out["walls"]["square"]["inside_margin"] == 1
    assert out["walls"]["square"]["seeds_inside_margin"] == [0]
    assert out["walls"]["square"]["runs_with_collision"] == 1
    assert out["walls"]["square"]["offboard_min_clearance_m"] == [-0.14, 0.54]
    assert out["walls"]["45"]["seeds_inside_margin"] == [0]
    assert out["pairing"] == "px4-v1.16"
    assert "INSIDE" in pf.format_row({**runs[0], "violations": 1})
