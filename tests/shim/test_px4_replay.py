"""The shim's px4-v1.16 pairing against the PX4 v1.16 SIH recordings (the README's fit table).

Every phase of both v2 velocity recordings and of the three position-brake runs is replayed
through the shim's autopilot, physics and estimator (``sitl_shim.px4_replay``), and judged by
the same metrics as the recording (``sitl_shim.px4_recordings``) against the bounds of the
issue "The shim must fail the way a real PX4 fails". The checks that miss are pinned, each with
its measured figures and why: the test fails if one of them starts to pass (update the README's
table and this list) or if any other check stops passing.
"""

from __future__ import annotations

import numpy as np
import pytest

from sitl_shim import px4_recordings as rec
from sitl_shim import px4_replay
from tests._data import DATA_DIR

# (group, item) -> why it misses. Measured with `python -m sitl_shim.px4_replay`, seed 0.
KNOWN_MISSES = {
    # The 1 m/s brakes travel 0.4-1.3 m in 5 s; the shim's 1.0-1.5 m. At 1 m/s the drag the
    # integral carries is 1 m/s^2, of the order of the estimator's own velocity error
    # (0.13-0.38 m/s rms) times the P gain, so the sample path decides the distance; 15 % of
    # 0.4 m is 6 cm.
    ("velocity truth", "brake_x_1: distance in 5 s (m)"): "1.32 m recorded, 1.52 shim",
    ("velocity truth", "brake_y_1: distance in 5 s (m)"): "0.40 m recorded, 1.00 shim",
    ("velocity est", "brake_x_1: distance in 5 s (m)"): "1.24 m recorded, 1.44 shim",
    ("velocity est", "brake_y_1: distance in 5 s (m)"): "0.69 m recorded, 1.29 shim",
    # PX4 Hold from 1 m/s, estimate rows: PX4's estimate creeps on below 0.1 m/s for longer
    # (2.42 s median); the truth rows of the same brakes are within 20 % (1.42 / 1.17 s).
    ("position brakes est", "c 1 m/s: t_fwd median (s)"): "2.42 s recorded, 1.29 shim",
    # 1 m/s truth rows: the 0.1 m/s threshold of "forward motion ended" is within the
    # estimator's error; the estimate rows of the same brakes are within 20 %.
    ("position brakes truth", "b 1 m/s: t_fwd median (s)"): "1.50 s recorded, 1.17 shim",
    ("position brakes truth", "d 1 m/s: t_fwd median (s)"): "3.43 s recorded, 2.32 shim",
}


@pytest.fixture(scope="module")
def checks():
    return px4_replay.fit_report(DATA_DIR, seed=0)


@pytest.mark.slow
def test_the_fit_table_holds_and_its_misses_are_the_pinned_ones(checks):
    missed = {(c.group, c.item) for c in checks if not c.passed}
    assert missed == set(KNOWN_MISSES), px4_replay.format_checks(checks)
    # every kind of acceptance figure is there
    groups = {c.group for c in checks}
    assert groups == {
        "velocity truth",
        "velocity est",
        "accff truth",
        "estimator",
        "position brakes truth",
        "position brakes est",
    }
    assert len(checks) == 94


@pytest.mark.slow
def test_the_headline_figures_the_backup_depends_on(checks):
    by_item = {(c.group, c.item): c for c in checks}
    # the 5 m/s velocity-only brakes: distance and the speed still left after 5 s
    for phase in ("brake_x_5", "brake_y_5"):
        assert by_item[("velocity truth", f"{phase}: distance in 5 s (m)")].passed
        assert by_item[("velocity truth", f"{phase}: speed left after 5 s (m/s)")].passed
        assert by_item[("velocity truth", f"{phase}: integral 0.5-5 s, max |error| (m/s^2)")].passed
    # zero velocity never stops a 3 or 5 m/s vehicle within 6 s, in PX4 and in the shim
    for speed in (3, 5):
        c = by_item[("position brakes truth", f"d {speed} m/s: t_fwd median (s)")]
        assert c.recorded is None
        assert c.shim is None
    # a position setpoint at the estimated position stops it within ~1 s
    c = by_item[("position brakes truth", "a 5 m/s: t_fwd median (s)")]
    assert c.passed
    assert c.shim < 1.3


def test_playback_flies_on_the_recorded_estimate_error():
    # GIVEN the v2 recording replayed with its own estimate error played back
    flight = rec.load_velocity_recording(
        DATA_DIR / "px4_sih_v1.16_velocity_v2.csv", DATA_DIR / "px4_sih_v1.16_velocity_v2.diag.csv"
    )
    replayed = px4_replay.replay(flight, estimator="playback")
    # THEN the replay's estimate - truth is the recording's, at the same recording times
    t_r, vel_r, _ = rec.estimator_errors_ned(flight)
    t_s, vel_s, _ = rec.estimator_errors_ned(replayed)
    inside = (t_s > t_r[0] + 1.0) & (t_s < t_r[-1] - 1.0)
    for axis in range(3):
        expected = np.interp(t_s[inside], t_r, vel_r[:, axis])
        assert np.max(np.abs(vel_s[inside, axis] - expected)) < 0.05
    # AND the replay covers every phase with PX4's own setpoint telemetry
    assert replayed.est_t_s[0] == pytest.approx(flight.phases[0].start_s, abs=0.05)
    assert replayed.est_t_s[-1] == pytest.approx(flight.phases[-1].end_s, abs=0.05)
    assert np.isfinite(replayed.acc_sp_ned).all()


@pytest.mark.parametrize("extra", [[], ["--estimate-errors"]])
def test_the_fit_tool_refuses_a_missing_folder_with_a_message(tmp_path, capsys, extra):
    assert px4_replay.main(["--data", str(tmp_path / "nowhere"), *extra]) == 2
    assert "nowhere" in capsys.readouterr().err


def test_a_flight_without_phases_cannot_be_replayed():
    flight = rec.load_velocity_recording(
        DATA_DIR / "px4_sih_v1.16_velocity_v2.csv", DATA_DIR / "px4_sih_v1.16_velocity_v2.diag.csv"
    )
    from dataclasses import replace

    with pytest.raises(ValueError, match="no phases"):
        px4_replay.replay(replace(flight, phases=()))
