"""``backstop bench campaign``: the scenario campaign from the companion's command line (the
harness imported only inside the command)."""

from __future__ import annotations

import json

import pytest

from companion.cli import main
from sitl_shim.harness.scenario_faults import FAULTS


def test_bench_campaign_prints_one_json_object_with_every_run(capsys, tmp_path):
    # WHEN two seeded runs are flown from the command line (the default: every fault, the
    # command drawn from all three kinds), the plots written to a folder
    rc = main(
        ["bench", "campaign", "--runs", "2", "--seed", "5", "--json", "--quiet",
         "--scenarios", "pole,beam", "--out", str(tmp_path)]
    )  # fmt: skip
    captured = capsys.readouterr()
    # THEN stdout is one JSON object: the settings, a summary per mode and both records,
    # each with its faults, what they did and its command
    assert rc == 0, captured.err
    assert captured.err == ""  # --quiet: no progress bar
    out = json.loads(captured.out)
    assert out["modes"] == ["nominal"]
    assert out["faults"] == list(FAULTS)
    assert [(r["scenario"], r["seed"]) for r in out["records"]] == [("pole", 5), ("beam", 6)]
    for rec in out["records"]:
        assert rec["mode"] == "nominal"
        assert set(rec["faults"]) == set(FAULTS)
        # every setpoint went through the link: the guarded ones and 0.5 s before offboard
        assert rec["fault_counts"]["setpoints"] == pytest.approx(rec["steps"] + 25, abs=1)
        assert rec["command"]["kind"] in ("at", "along", "pilot")
    overall = out["summary"]["nominal"]["overall"]
    assert overall["runs"] == 2
    assert "Filter mode **nominal**" in out["markdown"]
    # AND the plots and the JSON are in the folder
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["campaign.json", "clearance_distribution.png", "retention_vs_clearance.png"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--runs", "0"], "--runs: 0 is outside [1, 100000]"),
        (["--faults", "wind"], "--faults: faults 'wind'"),
        (["--modes", "robust"], "filter mode 'robust'"),
        (["--scenarios", "tunnel"], "--scenarios: scenarios 'tunnel'"),
        (["--commands", "fast"], "--commands: commands 'fast'"),
        (["--gust-bound-n", "50"], "gust bound 50.0 N"),
    ],
)
def test_a_bad_value_is_a_clear_usage_error(capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "campaign", *argv])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_options_before_the_target_are_refused(capsys):
    assert main(["bench", "--json", "campaign"]) == 2
    assert "after 'campaign'" in capsys.readouterr().err
