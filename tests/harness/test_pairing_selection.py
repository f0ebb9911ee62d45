"""The px4-v1.16 pairing is selectable everywhere a pairing is: the demo, the in-process closed
loop, the campaign; and the harness's command lines say what they run (no processes here)."""

from __future__ import annotations

from pathlib import Path

import pytest

from sitl_shim import pairings
from sitl_shim.estimator import IDEAL, PX4_SIH
from sitl_shim.harness import demo
from sitl_shim.harness.campaign import run_campaign
from sitl_shim.harness.closed_loop import shim_vehicle
from sitl_shim.harness.processes import EXAMPLE_CONFIG, Ports, daemon_args, shim_args
from sitl_shim.params import DEFAULT_AIRFRAME, PAPER_GAINS
from sitl_shim.sim import Simulation


def _sets(argv: list[str]) -> list[str]:
    return [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]


def test_demo_pairings_fly_a_shim_pairing_against_a_daemon_preset():
    # GIVEN the demo's pairings THEN each names a pairing the shim knows and the daemon's
    # preset of the same name: px4-v1.16 against px4-v1.16, paper against paper
    assert demo.PAIRINGS == {"px4-v1.16": ("px4-v1.16", "px4-v1.16"), "paper": ("paper", "paper")}
    for shim_pairing, _preset in demo.PAIRINGS.values():
        assert shim_pairing in pairings.PAIRINGS
    # AND the obstacle course's default is the shim's default pairing, a cave's the paper's
    assert demo.parse_args([]).pairing == pairings.DEFAULT_PAIRING == "px4-v1.16"
    assert demo.parse_args(["--world", "cave-small"]).pairing == "paper"
    assert demo.parse_args(["--pairing", "paper"]).pairing == "paper"
    assert demo.parse_args(["--world", "cave-small", "--pairing", "px4-v1.16"]).pairing == (
        "px4-v1.16"
    )
    # AND the legacy px4 pairing is gone
    for name in ("px4", "px4-v9"):
        with pytest.raises(SystemExit):
            demo._parser().parse_args(["--pairing", name])


def test_the_shim_and_daemon_command_lines_change_only_what_they_say():
    ports = Ports()
    # GIVEN the shim's command line for a pairing THEN it names the pairing and the ports
    shim = shim_args(ports, "wall", "px4-v1.16", Path("s.json"), ["--seed", "3"])
    assert shim[shim.index("--pairing") + 1] == "px4-v1.16"
    assert shim[shim.index("--api-port") + 1] == str(ports.autopilot)
    assert shim[-2:] == ["--seed", "3"]
    # AND the daemon's, without extra sets, changes the shipped configuration's ports only
    daemon = daemon_args(ports, EXAMPLE_CONFIG)
    assert daemon[:5] == ["-m", "companion.cli", "run", "--config", str(EXAMPLE_CONFIG)]
    keys = [s.split("=", 1)[0] for s in _sets(daemon)]
    assert keys == ["autopilot.url", "planner.endpoints", "zenoh.connect", "zenoh.listen"]
    assert str(ports.planner) in _sets(daemon)[1]
    # AND extra sets come after the ports
    assert _sets(daemon_args(ports, EXAMPLE_CONFIG, ['filter.model_preset="paper"']))[-1] == (
        'filter.model_preset="paper"'
    )


def test_closed_loop_shim_gains_take_a_pairing_name():
    # GIVEN the closed loop's vehicle from a pairing name THEN it is that pairing's vehicle
    v116 = shim_vehicle("px4-v1.16")
    assert v116 == pairings.pairing("px4-v1.16").simulation_kwargs()
    assert v116["position_control"] == "px4-v1.16"
    assert v116["estimator"] == PX4_SIH
    assert v116["airframe"] == pairings.SIH_AIRFRAME
    # AND paper keeps its vehicle: the paper's cascade on the default airframe, exact estimate
    paper = shim_vehicle("paper")
    assert (paper["gains"], paper["airframe"], paper["estimator"]) == (
        PAPER_GAINS,
        DEFAULT_AIRFRAME,
        IDEAL,
    )
    assert paper["position_control"] == "cascade"
    assert shim_vehicle(PAPER_GAINS) == {"airframe": DEFAULT_AIRFRAME, "gains": PAPER_GAINS}
    # AND estimator_noise replaces the pairing's estimator; shim_airframe its airframe
    noisy = shim_vehicle("px4-v1.16", estimator_noise=(0.2, 0.3))
    assert noisy["estimator"].position_std_m == (0.2, 0.2, 0.2)
    assert noisy["estimator"].velocity_std_mps == (0.3, 0.3, 0.3)
    assert shim_vehicle("px4-v1.16", shim_airframe=DEFAULT_AIRFRAME)["airframe"] is (
        DEFAULT_AIRFRAME
    )
    # AND an unknown name is refused, naming the known ones
    for name in ("px4-v9", "px4"):  # px4: the legacy pairing, removed
        with pytest.raises(ValueError, match="px4-v1.16"):
            shim_vehicle(name)
    # AND the Simulation it builds flies PX4 v1.16's position control on the px4-sih estimate
    sim = Simulation(**v116, lidar=None, truth=False, mavlink=False)
    assert sim.px4_control is not None
    assert sim.estimator.model == PX4_SIH


@pytest.mark.slow
def test_campaign_runs_the_px4_v116_pairing_against_the_px4_v116_preset():
    # GIVEN a one-seed campaign of the px4-v1.16 pairing, a moment long, in the wall world
    out = run_campaign(seeds=(0,), presets=("px4-v1.16",), duration_s=0.5, world="wall")
    # THEN its run is the px4-v1.16 preset guarding the shim's px4-v1.16, under its name
    (run,) = out["runs"]
    assert (run["pairing"], run["preset"]) == ("px4-v1.16", "px4-v1.16")
    assert list(out["summary"]) == ["px4-v1.16"]
    assert out["summary"]["px4-v1.16"]["runs"] == 1
