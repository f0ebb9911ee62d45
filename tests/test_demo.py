"""The in-process demo flies its first legs without violating the hard margin (true clearance)."""

import json

from companion.demo_inprocess import run_demo


def test_demo_head_on_leg_keeps_the_hard_margin_and_writes_its_outputs(tmp_path):
    # GIVEN the demo's aggressive pilot and world, for the head-on leg and the slide along the wall
    # WHEN it runs for 10 simulated seconds
    rc = run_demo(duration_s=10.0, out_dir=str(tmp_path), quiet=True)
    summary = json.loads((tmp_path / "summary.json").read_text())
    # THEN the true clearance never fell below the hard margin and the outputs exist
    assert rc == 0
    assert summary["violations"] == 0
    assert summary["collisions"] == 0
    assert summary["min_clearance_m"] >= summary["hard_margin_m"]
    assert summary["interventions"] >= 1
    # AND the summary counts the setpoint chatter over its steps (companion.metrics)
    assert summary["chatter"]["eligible_steps"] > 0
    assert 0 <= summary["chatter"]["count"] <= summary["chatter"]["eligible_steps"]
    assert (tmp_path / "demo.png").stat().st_size > 10_000
