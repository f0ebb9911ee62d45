"""The PX4 v1.16 + SIH recordings load, and their metrics reproduce the data set's figures.

The figures come from the data set's README (`tests/data/README.md` points to it) and from
`px4_sih_v1.16_position_brake.summary.txt`; where this module's exact definitions give a
slightly different number than the README's prose, the measured value is pinned and the
comment says why.
"""

from __future__ import annotations

import gzip
import json
import math
import shutil

import numpy as np
import pytest

from sitl_shim import px4_recordings as rec
from sitl_shim import px4_replay
from sitl_shim.estimator import PX4_SIH, simulate_errors
from tests._data import (
    PX4_POSITION_BRAKE_RUNS,
    PX4_POSITION_BRAKE_SUMMARY,
    PX4_VELOCITY_ACCFF_V2_CSV,
    PX4_VELOCITY_ACCFF_V2_DIAG_CSV,
    PX4_VELOCITY_V2_CSV,
    PX4_VELOCITY_V2_DIAG_CSV,
)


@pytest.fixture(scope="module")
def v2():
    return rec.load_velocity_recording(PX4_VELOCITY_V2_CSV, PX4_VELOCITY_V2_DIAG_CSV)


@pytest.fixture(scope="module")
def accff():
    return rec.load_velocity_recording(PX4_VELOCITY_ACCFF_V2_CSV, PX4_VELOCITY_ACCFF_V2_DIAG_CSV)


@pytest.fixture(scope="module")
def brake_runs():
    return [rec.load_position_brake_recording(main, diag) for main, diag in PX4_POSITION_BRAKE_RUNS]


def _by_phase(records):
    return {r.phase: r for r in records}


# --- loading ---------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["v2", "accff"])
def test_velocity_recordings_have_every_phase_and_command(which, request):
    flight = request.getfixturevalue(which)
    names = [p.name for p in flight.phases]
    steps = ["x_1", "y_1", "x_3", "y_3", "x_5", "y_5", "up_1", "down_1"]
    assert [n for n in names if n.startswith("step_")] == [f"step_{s}" for s in steps]
    assert [n for n in names if n.startswith("brake_")] == [f"brake_{s}" for s in steps]
    assert names.count("settle") == 3
    assert all(
        a.end_s == b.start_s for a, b in zip(flight.phases[:-1], flight.phases[1:], strict=True)
    )
    step_x_3 = flight.phase("step_x_3")  # the 3 m/s steps go south and west
    np.testing.assert_array_equal(step_x_3.command.velocity_ned, [-3.0, 0.0, 0.0])
    assert step_x_3.direction == "s"
    assert flight.phase("brake_y_3").direction == "w"
    np.testing.assert_allclose(flight.phase("brake_y_3").direction_ned, [0, -1, 0], atol=1e-12)
    assert flight.phase("step_up_1").direction == "up"
    for ph in flight.phases:
        assert ph.command.kind == ("velocity_accff" if which == "accff" else "velocity")
        if which == "accff":  # feed-forward 1.0 x the velocity setpoint (README)
            np.testing.assert_array_equal(ph.command.acceleration_ned, ph.command.velocity_ned)
            assert ph.command.type_mask == rec.MASK_VELOCITY_ACCFF
        else:
            assert np.all(np.isnan(ph.command.acceleration_ned))
            assert ph.command.type_mask == rec.MASK_VELOCITY
        if ph.kind == "brake":
            np.testing.assert_array_equal(ph.command.velocity_ned, np.zeros(3))
    # Time series: NED, the diag's PX4 setpoints and attitude, no origin in these files.
    assert flight.truth_pos_ned.shape == (flight.truth_t_s.size, 3)
    assert flight.est_vel_ned.shape == (flight.est_t_s.size, 3)
    assert flight.acc_sp_ned.shape == flight.vel_sp_ned.shape == (flight.pos_sp_t_s.size, 3)
    assert flight.att_euler_rad.shape == (flight.att_t_s.size, 3)
    assert np.all(np.isnan(flight.origin_lla))
    assert np.all(np.isnan(flight.pos_sp_pos_ned))


def test_a_phase_starts_at_the_first_row_of_either_file(v2):
    # step_x_1: the diag's first pos_sp row of the step (17.381 s) precedes the main file's.
    assert v2.phase("step_x_1").start_s == pytest.approx(17.3811460)
    assert v2.phase("brake_x_5").start_s < 69.3779 < v2.phase("brake_x_5").start_s + 1e-3


def test_position_brake_runs_have_all_28_cases_with_their_commands(brake_runs):
    origins = set()
    for flight in brake_runs:
        brakes = [p for p in flight.phases if p.kind == "brake"]
        assert len(brakes) == 28
        for variant in "abcd":
            cases = {(p.direction, p.speed_mps) for p in brakes if p.variant == variant}
            assert cases == {("n", 1), ("e", 1), ("n", 3), ("e", 3), ("n", 5), ("e", 5), ("ne", 5)}
        for ph in brakes:
            cmd = ph.command
            assert np.all(np.isfinite(ph.switch_est_pos_ned))
            if ph.variant in "ab":
                assert cmd.kind == "position"
                assert cmd.type_mask == rec.MASK_POSITION
                assert np.all(np.isfinite(cmd.position_ned))
            elif ph.variant == "c":
                assert cmd.kind == "hold"
                assert cmd.type_mask is None
                assert np.all(np.isfinite(cmd.position_ned))  # PX4's own hold point (tgt)
            else:
                assert cmd.kind == "velocity"
                np.testing.assert_array_equal(cmd.velocity_ned, np.zeros(3))
            if ph.variant == "a":  # the hold point is the estimate at the switch
                np.testing.assert_allclose(cmd.position_ned, ph.switch_est_pos_ned, atol=1e-9)
        steps = [p for p in flight.phases if p.kind == "step"]
        assert all(p.command.kind == "velocity" for p in steps)
        ne = next(p for p in steps if p.direction == "ne")
        np.testing.assert_allclose(ne.command.velocity_ned, [3.5355339, 3.5355339, 0.0])
        settles = [p for p in flight.phases if p.kind == "settle"]
        assert all(p.command.kind == "position" for p in settles)
        assert flight.phases[-1].kind == "other"
        assert np.all(np.isfinite(flight.origin_lla))
        origins.add(tuple(flight.origin_lla))
        # PX4's own position setpoint: NaN while it flies a velocity setpoint (steps, d).
        for ph in flight.phases[:-1]:
            inside = (flight.pos_sp_t_s > ph.start_s + 0.3) & (flight.pos_sp_t_s < ph.end_s)
            finite = np.isfinite(flight.pos_sp_pos_ned[inside]).all(axis=1)
            by_velocity = ph.command.kind == "velocity"
            assert (not finite.any()) if by_velocity else finite.all(), ph.name
    assert len(origins) == 3  # each run has its own EKF origin (and time base, order of cases)
    assert brake_runs[0].phases[1].name != brake_runs[1].phases[1].name


def test_truth_is_in_the_estimate_frame(v2, brake_runs):
    # With the EKF origin the truth needs no fitting: estimate - truth averages ~0 (< 0.1 m).
    for flight in brake_runs:
        _, _, dp = rec.estimator_errors(flight)
        assert np.all(np.abs(dp.mean(axis=0)) < 0.1)
        assert np.all(flight.truth_offset_ned == 0.0)
    # Without it (v2) the fitted constant offset makes the mean error zero by construction.
    _, _, dp = rec.estimator_errors(v2)
    assert np.all(np.abs(dp.mean(axis=0)) < 0.01)
    assert np.all(np.isfinite(v2.truth_offset_ned))


# --- rise times ------------------------------------------------------------------------------


def test_rise_times_of_the_velocity_only_recording(v2):
    truth = _by_phase(rec.step_rise_times(v2, "truth"))
    horizontal = [r for r in truth.values() if r.direction not in ("up", "down")]
    assert len(horizontal) == 6
    # README: 63 % in 0.4-1.2 s with one outlier ...
    outlier = truth[rec.RISE_TIME_OUTLIER_PHASE]
    assert outlier.t63_s == pytest.approx(2.15, abs=0.02)
    others = [r.t63_s for r in horizontal if r.phase != rec.RISE_TIME_OUTLIER_PHASE]
    assert min(others) >= 0.4
    assert max(others) <= 1.2
    # ... of 2.8 s: the README measured to 63 % of the setpoint itself, not of the change.
    absolute = _by_phase(rec.step_rise_times(v2, "truth", relative_to_start=False))
    assert absolute["step_x_1"].t63_s == pytest.approx(2.8, abs=0.05)
    # Vertical (README 0.27-0.29 s, first sample past 63 %; interpolated here: 0.24, 0.28).
    assert 0.2 <= truth["step_up_1"].t63_s <= 0.3
    assert 0.2 <= truth["step_down_1"].t63_s <= 0.3
    # The estimate that PX4 regulates has no outlier: every horizontal step in 0.9-1.15 s.
    est = rec.step_rise_times(v2, "est")
    assert all(0.9 <= r.t63_s <= 1.15 for r in est if r.direction not in ("up", "down"))


def test_with_drag_fed_forward_the_steps_rise_faster(v2, accff):
    def median(flight):
        return np.median(
            [
                r.t63_s
                for r in rec.step_rise_times(flight, "est")
                if r.direction not in ("up", "down")
            ]
        )

    assert median(accff) < 0.7 < 0.9 < median(v2)


def test_rise_time_of_a_synthetic_step_is_its_time_constant():
    t = np.arange(0.0, 6.0, 0.01)
    u0, tau = 0.5, 0.8
    vel = np.zeros((t.size, 3))
    vel[:, 0] = 3.0 + (u0 - 3.0) * np.exp(-t / tau)
    flight = _synthetic_flight(t, vel, np.array([3.0, 0.0, 0.0]))
    (rise,) = rec.step_rise_times(flight, "truth")
    assert rise.t63_s == pytest.approx(tau * math.log(1.0 / 0.37), abs=0.005)


# --- velocity brakes -------------------------------------------------------------------------


def test_velocity_only_brakes_do_not_stop(v2):
    truth = _by_phase(rec.brake_metrics(v2, "truth"))
    assert set(truth) == {f"brake_{a}_{s}" for a in "xy" for s in (1, 3, 5)}
    fast = [truth["brake_x_5"], truth["brake_y_5"]]
    # README: braking from ~4.2-4.3 m/s ...
    assert all(4.2 <= b.v0_mps <= 4.3 for b in fast)
    # ... 4.5-5.6 m travelled in 5 s: the path length (4.52, 5.70 m); along the step direction
    # 5.51 and 4.15 m (brake_y_5 drifts 1.3 m sideways, north, while braking east).
    assert [round(b.path_5s_m, 2) for b in fast] == pytest.approx([5.70, 4.52], abs=0.02)
    assert [round(b.distance_5s_m, 2) for b in fast] == pytest.approx([5.51, 4.15], abs=0.02)
    # ... still 0.4-0.7 m/s of true motion after 5 s, never below 0.1 m/s along the step.
    assert all(0.4 <= b.speed_horizontal_5s_mps <= 0.75 for b in fast)
    assert all(b.t_fwd_s is None and b.min_speed_along_mps > 0.25 for b in fast)
    # PX4's integral pushes forward: +3.0..+3.2 m/s^2 at the start, +0.9..+1.3 after 5 s ...
    for b in fast:
        assert 3.0 <= b.integral_along_mps2[0] <= 3.25
        assert 0.9 <= b.integral_along_mps2[-1] <= 1.3
        assert np.all(np.diff(b.integral_along_mps2[1:]) < 0.2)  # unwinding slowly
        # ... while the acceleration setpoint itself starts strongly negative (P on 4 m/s)
        # and turns forward once the estimate has slowed down.
        assert b.acc_sp_along_mps2[0] < -4.0
        assert b.acc_sp_along_mps2[-1] > 0.4
    est = _by_phase(rec.brake_metrics(v2, "est"))
    assert all(0.3 <= est[p].speed_along_5s_mps <= 0.45 for p in ("brake_x_5", "brake_y_5"))


def test_with_drag_fed_forward_the_brakes_stop(accff):
    for source in ("truth", "est"):
        brakes = _by_phase(rec.brake_metrics(accff, source))
        for name in ("brake_x_5", "brake_y_5"):
            b = brakes[name]
            assert b.v0_mps > 4.9
            # README: stops in 1.2-1.7 s and 2.9-3.3 m; these definitions give forward motion
            # ending (u < 0.1 m/s) after 1.19-1.54 s and excursions of 2.70-3.23 m.
            assert 1.15 <= b.t_fwd_s <= 1.6
            assert 2.65 <= b.excursion_m <= 3.3
            # peak deceleration 8.3-9.1 m/s^2 (0.2 s window), then back by up to 0.4 m/s.
            assert 8.3 <= b.peak_decel_mps2 <= 9.1
            assert -0.45 <= b.min_speed_along_mps < 0.0
            # The integral no longer carries the drag: |I| < 0.8 m/s^2 after the first second.
            assert max(abs(v) for v in b.integral_along_mps2[2:]) < 0.8


# --- estimator error -------------------------------------------------------------------------


def test_estimator_error_statistics_match_the_readme(v2, accff):
    stats = [rec.estimator_error_stats(f) for f in (v2, accff)]
    rms = np.array([s.velocity_body.rms for s in stats])
    tau = np.array([s.velocity_body.tau_s for s in stats])
    # README: 0.13 (N), 0.30-0.38 (E), 0.15-0.21 (D) m/s rms, mean ~0, correlated over 3-5 s.
    assert np.all((rms[:, 0] >= 0.12) & (rms[:, 0] <= 0.16))
    assert np.all((rms[:, 1] >= 0.30) & (rms[:, 1] <= 0.38))
    assert np.all((rms[:, 2] >= 0.15) & (rms[:, 2] <= 0.24))
    assert np.all(np.abs(np.array([s.velocity_body.mean for s in stats])) < 0.11)
    assert np.all((tau[:, :2] >= 3.0) & (tau[:, :2] <= 5.0))
    assert np.all((tau[:, 2] >= 3.0) & (tau[:, 2] <= 6.5))  # accff's vertical: 6.1 s
    # The position estimate stays within ~0.2 m rms of the truth (about the fitted offset).
    pos = np.array([s.position_ned.std for s in stats])
    assert np.all((pos[:, :2] >= 0.1) & (pos[:, :2] <= 0.3))
    assert np.all(pos[:, 2] <= 0.45)


def test_estimator_error_in_the_position_brake_runs(brake_runs):
    for flight in brake_runs:
        s = rec.estimator_error_stats(flight)
        assert s.t_end_s - s.t_start_s > 400.0
        assert np.all((s.velocity_body.rms >= 0.15) & (s.velocity_body.rms <= 0.32))
        assert np.all((s.velocity_body.tau_s >= 3.0) & (s.velocity_body.tau_s <= 4.5))
        assert np.all(s.position_ned.std[:2] <= 0.22)


def _gauss_markov(tau_s, dt_s, duration_s, seed):
    rng = np.random.default_rng(seed)
    n = int(duration_s / dt_s)
    a = math.exp(-dt_s / tau_s)
    drive = rng.standard_normal(n) * math.sqrt(1.0 - a * a)
    x = np.empty(n)
    x[0] = rng.standard_normal()
    for i in range(1, n):
        x[i] = a * x[i - 1] + drive[i]
    return np.arange(n) * dt_s, x


@pytest.mark.parametrize("tau_s", [0.5, 4.0])
def test_correlation_time_recovers_a_gauss_markov_tau(tau_s):
    t, x = _gauss_markov(tau_s, 0.02, 2000.0, seed=7)
    assert rec.correlation_time_s(t, x) == pytest.approx(tau_s, rel=0.1)
    # Irregular sampling (like the recordings' arrival times) changes little.
    rng = np.random.default_rng(3)
    keep = np.sort(rng.choice(t.size, size=t.size * 2 // 3, replace=False))
    assert rec.correlation_time_s(t[keep], x[keep]) == pytest.approx(tau_s, rel=0.1)


def test_correlation_time_edge_cases():
    rng = np.random.default_rng(0)
    t = np.arange(5000) * 0.01
    assert rec.correlation_time_s(t, rng.standard_normal(t.size)) < 0.02  # white noise
    assert rec.correlation_time_s(t, np.ones(t.size)) is None  # no variation
    with pytest.raises(ValueError, match="same length"):
        rec.correlation_time_s(t, np.ones(3))
    with pytest.raises(ValueError, match="non-decreasing"):
        rec.correlation_time_s(t[::-1], t)


# --- estimator error distributions (the filter's estimator tube) ----------------------------


@pytest.fixture(scope="module")
def error_distribution(v2, accff, brake_runs):
    return rec.recorded_error_distribution([v2, accff, *brake_runs])


# p99.9 of |b_p(t + tau) - b_p(t)| over all five recordings (1421 s), m: (horizontal, vertical).
# The sources of the tube's position term rho (`python -m sitl_shim.px4_replay
# --estimate-errors`).
RECORDED_INCREMENT_P999 = {
    0.1: (0.039, 0.035),
    0.2: (0.068, 0.069),
    0.5: (0.157, 0.166),
    1.0: (0.277, 0.310),
    2.0: (0.480, 0.528),
    4.0: (0.734, 0.903),
    8.0: (1.056, 1.238),
    16.0: (1.038, 1.509),
}


def test_the_recorded_estimate_error_figures(error_distribution):
    d = error_distribution
    assert d.series == 5
    assert d.seconds == pytest.approx(1421.0, abs=2.0)
    for tau, (h, v) in RECORDED_INCREMENT_P999.items():
        q = d.position_increments[tau]
        assert q.horizontal[2] == pytest.approx(h, rel=0.02), tau
        assert q.vertical[2] == pytest.approx(v, rel=0.02), tau
    # the increment saturates: from 8 s on it is the difference of two nearly independent errors
    assert d.position_increments[16.0].horizontal[3] < 1.5 * d.position.horizontal[3]
    # |b_v|, p99.9: the source of the tube's velocity term beta (m/s)
    assert d.velocity.horizontal[2] == pytest.approx(0.973, rel=0.02)
    assert d.velocity.vertical[2] == pytest.approx(0.598, rel=0.02)
    # beta = 1.0 m/s horizontally, 0.6 m/s vertically: beta tau bounds the p99.9 of the
    # integral of b_v over every window (the correlated bias partly averages out over long ones)
    for tau, q in d.velocity_integrals.items():
        assert q.horizontal[2] <= 1.0 * tau, tau
        assert q.vertical[2] <= 0.6 * tau, tau


def test_the_px4_sih_model_matches_the_recorded_velocity_error(error_distribution):
    """The shim's px4-sih velocity error (2000 s, seed 0) against the recordings, p99 within
    +-30 %: |b_v| and its integral over 0.1-8 s (model/recording 0.87-1.17; 0.86-1.27 over
    seeds 0-7).

    Not compared, because they do not agree: the integral over 16 s, horizontal (model 1.54 x
    the recording's: the recorded bias averages out faster over long windows), and the
    position error. The model's position error is a first-order Gauss-Markov process, rough at
    short lags (increments ~ sqrt(tau)); PX4's is smooth (~ tau). Its p99 increments are
    4.2 / 3.4 / 2.3 / 1.75 / 1.34 x the recording's at 0.1 / 0.2 / 0.5 / 1 / 2 s horizontally
    (3.8 / 2.7 / 1.8 / 1.33 vertically up to 1 s), and vertically 0.84 / 0.71 / 0.72 x at
    4 / 8 / 16 s (the model's 0.24 m vertical sigma is the v2 recording's; the others' are
    0.31-0.42 m). The same for seeds 0-7.
    """
    model = rec.error_distribution([simulate_errors(PX4_SIH, 2000.0, seed=0)])
    pairs = [(error_distribution.velocity, model.velocity, "|b_v|")]
    pairs += [
        (error_distribution.velocity_integrals[tau], model.velocity_integrals[tau], tau)
        for tau in rec.ERROR_WINDOWS_S
        if tau <= 8.0
    ]
    for recorded, modelled, what in pairs:
        for axis in ("horizontal", "vertical"):
            a, b = getattr(recorded, axis)[1], getattr(modelled, axis)[1]
            assert b == pytest.approx(a, rel=0.30), (what, axis, a, b)


def test_the_estimate_error_report_prints_and_serialises(v2, accff, brake_runs):
    report = px4_replay.estimate_error_report([v2, accff, *brake_runs], model_seconds=100.0)
    text = px4_replay.format_estimate_errors(report)
    assert "5 recordings (1421 s)" in text
    assert "px4-sih model (100 s simulated, seed 0)" in text
    assert text.count("|b_p(t+tau) - b_p(t)| (m)") == 2 * len(rec.ERROR_WINDOWS_S)
    assert "PX4 tilt error in hover" in text
    data = json.loads(json.dumps(report.as_dict()))
    assert data["model"]["name"] == "px4-sih"
    assert set(data["recordings"]["velocity_integrals"]) == {f"{w:g}" for w in rec.ERROR_WINDOWS_S}
    assert data["tilt_error_deg"]["p99"] == pytest.approx(4.02, abs=0.05)


def test_error_distribution_definitions():
    t = np.arange(0.0, 20.001, 0.05)
    zero = np.zeros_like(t)
    # position error a ramp of 0.1 m/s north, 0.2 m/s down; velocity error 0.3 east, 0.4 up
    dp = np.stack([0.1 * t, zero, 0.2 * t], axis=1)
    dv = np.stack([zero, 0.3 + zero, -0.4 + zero], axis=1)
    d = rec.error_distribution([(t, dv, dp), (t[:10], dv[:10], dp[:10])], windows_s=(1.0, 4.0))
    assert d.series == 2
    assert d.seconds == pytest.approx(20.0 + 0.44, abs=0.03)
    for tau in (1.0, 4.0):
        assert d.position_increments[tau].horizontal == pytest.approx((0.1 * tau,) * 4)
        assert d.position_increments[tau].vertical == pytest.approx((0.2 * tau,) * 4)
        assert d.velocity_integrals[tau].horizontal == pytest.approx((0.3 * tau,) * 4)
        assert d.velocity_integrals[tau].vertical == pytest.approx((0.4 * tau,) * 4)
    assert d.velocity.horizontal == pytest.approx((0.3,) * 4)
    assert d.position.vertical[3] == pytest.approx(4.0)
    # (a pair across the two series would not be 0.1 tau: pairs stay within a series)
    assert d.as_dict()["position_increments"]["4"]["vertical"]["p99.9"] == pytest.approx(0.8)


def test_the_model_error_series_has_the_model_statistics():
    t, dv, dp = simulate_errors(PX4_SIH, 2000.0, seed=1)
    assert t[1] - t[0] == pytest.approx(0.02)
    assert t[-1] == pytest.approx(2000.0)
    assert dv.std(axis=0) == pytest.approx(PX4_SIH.velocity_std_mps, rel=0.15)
    assert dp.std(axis=0) == pytest.approx(PX4_SIH.position_std_m, rel=0.25)
    again = simulate_errors(PX4_SIH, 2000.0, seed=1)
    assert np.array_equal(again[2], dp)


def test_the_hover_tilt_error_is_a_few_degrees(v2, accff, brake_runs):
    # Indirect (no true attitude is recorded): PX4's estimated body z against the true thrust
    # direction while the vehicle hovers. p50 1.49, p99 4.02, max 4.60 deg over all recordings.
    tilt = np.concatenate([rec.hover_tilt_errors_deg(f) for f in (v2, accff, *brake_runs)])
    assert tilt.size > 10000
    assert 1.0 < np.median(tilt) < 2.0
    assert 3.0 < np.percentile(tilt, 99) < 5.0
    assert tilt.max() < 5.0


# --- position brakes -------------------------------------------------------------------------


def test_position_brakes_reproduce_summary_txt(brake_runs):
    summary = rec.read_position_brake_summary(PX4_POSITION_BRAKE_SUMMARY)
    assert len(summary) == 24  # truth and est x 4 variants x 3 speeds
    for source in ("truth", "est"):
        records = [r for f in brake_runs for r in rec.position_brake_metrics(f, source)]
        assert len(records) == 84
        ranges = rec.position_brake_ranges(records)
        for (variant, speed), row in ranges.items():
            expected = summary[(source, variant, speed)]
            for column, got in row.items():
                want = expected[column]
                where = f"{source} {variant} {speed} m/s {column}"
                assert got.n == want.n, where
                assert got.never == want.never, where
                if want.lo is None:
                    assert got.lo is None, where
                    continue
                # The file rounds to 0.01; all agree to 0.005 but c 5 m/s truth over (0.012) and
                # end_off (0.010): the Hold point placed in the truth frame differs slightly.
                assert got.lo == pytest.approx(want.lo, abs=0.02), where
                assert got.hi == pytest.approx(want.hi, abs=0.02), where


def test_position_brake_figures_of_the_readme(brake_runs):
    truth = [r for f in brake_runs for r in rec.position_brake_metrics(f, "truth")]
    fast = {v: [r for r in truth if r.variant == v and r.speed_mps == 5] for v in "abcd"}
    # (a) forward motion ends within 1.0-1.2 s, after 2.0-2.6 m, all of it past the point.
    assert all(0.95 <= r.t_fwd_s <= 1.2 and 2.0 <= r.excursion_m <= 2.6 for r in fast["a"])
    assert all(abs(r.overshoot_m - r.excursion_m) < 0.1 for r in fast["a"])
    # (b) overshoot past p + v|v|/8 of 1.1-1.7 m; (c) gentlest and longest; (d) no stop.
    assert all(1.1 <= r.overshoot_m <= 1.7 for r in fast["b"])
    assert max(r.peak_decel_mps2 for r in fast["c"]) <= 3.15
    assert min(r.excursion_m for r in fast["c"]) > max(r.excursion_m for r in fast["b"])
    assert sum(r.t_fwd_s is None for r in fast["d"]) == 8
    # Hold point distances (summary.txt's last two blocks): PX4 Hold 5.76..6.28 m ahead at
    # 5 m/s, 0.65..0.78 at 1 m/s; stop-there commanded 2.28..2.51 m at 5 m/s.
    est = [r for f in brake_runs for r in rec.position_brake_metrics(f, "est")]
    for variant, speed, lo, hi in (
        ("c", 1, 0.65, 0.78),
        ("c", 3, 2.76, 2.92),
        ("c", 5, 5.76, 6.28),
        ("b", 1, 0.07, 0.11),
        ("b", 3, 0.81, 0.95),
        ("b", 5, 2.28, 2.51),
    ):
        ahead = [r.hold_ahead_m for r in est if r.variant == variant and r.speed_mps == speed]
        assert min(ahead) == pytest.approx(lo, abs=0.006)
        assert max(ahead) == pytest.approx(hi, abs=0.006)
    assert all(r.hold_ahead_m is None for r in est if r.variant == "d")


# --- bad input and the command line ----------------------------------------------------------


def _write(path, text):
    path.write_text(text)
    return path


def test_bad_input_is_refused_with_the_file_and_the_problem(tmp_path):
    diag = PX4_VELOCITY_V2_DIAG_CSV
    with pytest.raises(ValueError, match=r"empty\.csv: empty file"):
        rec.load_velocity_recording(_write(tmp_path / "empty.csv", ""), diag)
    header = "source,t_s,a,b,c,vn_mps,ve_mps,vd_mps,sp_vn,sp_ve,phase\n"
    with pytest.raises(ValueError, match=r"cols\.csv: missing column\(s\) sp_vd"):
        rec.load_velocity_recording(_write(tmp_path / "cols.csv", header + "truth,1,2\n"), diag)
    full = "source,t_s,a,b,c,vn_mps,ve_mps,vd_mps,sp_vn,sp_ve,sp_vd,phase\n"
    with pytest.raises(ValueError, match=r"rows\.csv: no data rows"):
        rec.load_velocity_recording(_write(tmp_path / "rows.csv", full), diag)
    no_est = _write(tmp_path / "est.csv", full + "truth,1,47,8,500,0,0,0,0,0,0,settle\n" * 2)
    with pytest.raises(ValueError, match=r"est\.csv: needs truth and est rows"):
        rec.load_velocity_recording(no_est, diag)
    rows = full + "truth,1,x,8,500,0,0,0,0,0,0,settle\n" * 2 + "est,1,0,0,0,0,0,0,0,0,0,s\n" * 2
    bad = _write(tmp_path / "bad.csv", rows)
    with pytest.raises(ValueError, match=r"bad\.csv: a truth row has a missing or non-numeric"):
        rec.load_velocity_recording(bad, diag)
    with pytest.raises(ValueError, match=r"missing\.csv: no such file"):
        rec.load_velocity_recording(tmp_path / "missing.csv", diag)
    no_att = _write(
        tmp_path / "d.diag.csv",
        "kind,t_s,time_boot_ms,c1,c2,c3,c4,c5,c6,phase\npos_sp,1,0,0,0,0,0,0,0,settle\n",
    )
    with pytest.raises(ValueError, match=r"d\.diag\.csv: no 'att' rows"):
        rec.load_velocity_recording(PX4_VELOCITY_V2_CSV, no_att)
    # A position_brake diag without its EKF origin cannot place the truth.
    brake_rows = (
        full.rstrip("\n")
        + ",sp_n,sp_e,sp_d\n"
        + "truth,1,47,8,500,0,0,0,0,0,0,step_a_n_1,nan,nan,nan\n" * 2
        + "est,1,0,0,0,0,0,0,0,0,0,step_a_n_1,nan,nan,nan\n" * 2
    )
    main = _write(tmp_path / "pb.csv", brake_rows)
    diag_rows = "kind,t_s,time_boot_ms,c1,c2,c3,c4,c5,c6,phase\n" + "".join(
        f"{kind},1,0,0,0,0,0,0,0,step_a_n_1\n" for kind in ("att", "pos_sp")
    )
    with gzip.open(tmp_path / "o.diag.csv.gz", "wt") as fh:
        fh.write(diag_rows)
    with pytest.raises(ValueError, match=r"o\.diag\.csv\.gz: no 'origin' row"):
        rec.load_position_brake_recording(main, tmp_path / "o.diag.csv.gz")
    with gzip.open(tmp_path / "s.diag.csv.gz", "wt") as fh:
        fh.write(diag_rows.replace("step_a_n_1", "brake_a_n_1") + "origin,1,0,47,8,500,0,0,0,\n")
    brake = _write(tmp_path / "b.csv", brake_rows.replace("step_a_n_1", "brake_a_n_1"))
    with pytest.raises(ValueError, match=r"s\.diag\.csv\.gz: brake 'brake_a_n_1' has no 'switch'"):
        rec.load_position_brake_recording(brake, tmp_path / "s.diag.csv.gz")
    with pytest.raises(ValueError, match="source must be"):
        rec.step_rise_times(rec.load_velocity_recording(PX4_VELOCITY_V2_CSV, diag), "gps")


def test_the_command_line_prints_the_tables(tmp_path, capsys):
    for path in (PX4_VELOCITY_V2_CSV, PX4_VELOCITY_V2_DIAG_CSV):
        shutil.copy(path, tmp_path / path.name)
    assert rec.main([str(tmp_path / PX4_VELOCITY_V2_CSV.name)]) == 0
    out = capsys.readouterr().out
    (outlier_line,) = [line for line in out.splitlines() if "(outlier)" in line]
    assert "step_x_1" in outlier_line
    assert "velocity brakes, truth" in out
    assert "brake_y_5" in out
    assert "estimator error" in out
    assert rec.main([str(tmp_path / "nothing.csv")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert rec.main([]) == 2


# --- helpers ---------------------------------------------------------------------------------


def _synthetic_flight(t, vel, step_velocity):
    """A one-step flight whose truth and estimate are both ``vel``."""
    unit = step_velocity / np.linalg.norm(step_velocity)
    nan3 = np.full(3, np.nan)
    command = rec.PhaseCommand("velocity", step_velocity, nan3, nan3, rec.MASK_VELOCITY)
    step = rec.Phase("step_x_3", float(t[0]), float(t[-1]), "step", command, 3.0, "n", unit)
    series = (t, np.zeros_like(vel), vel)
    return rec.flight_from_series("synthetic", [step], series, series)
