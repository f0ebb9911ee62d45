"""The estimator model: Gauss-Markov errors with the configured statistics, in the right frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_shim.estimator import PX4_SIH, Estimator, EstimatorModel
from sitl_shim.physics import rotation_ned_from_frd


def _series(model: EstimatorModel, seconds: float, dt_s: float = 0.02, seed: int = 1):
    est = Estimator(model, seed)
    n = int(seconds / dt_s)
    pos = np.empty((n, 3))
    vel = np.empty((n, 3))
    for k in range(n):
        est.advance(dt_s)
        pos[k] = est.position_error_ned
        vel[k] = est.velocity_error_frd
    return pos, vel


def _autocorrelation(x: np.ndarray, lag: int) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))


def test_velocity_error_has_the_configured_rms_and_correlation_time_per_body_axis():
    # GIVEN the px4-sih statistics, sampled over many correlation times
    _, vel = _series(PX4_SIH, seconds=4000.0)
    rms = np.sqrt((vel**2).mean(axis=0))
    # THEN each body axis has its sigma (4000 s / 4 s = 1000 correlation times: ~3 % spread)
    assert rms == pytest.approx(PX4_SIH.velocity_std_mps, rel=0.1)
    # AND the autocorrelation at one correlation time is 1/e
    lag = int(PX4_SIH.velocity_tau_s / 0.02)
    for axis in range(3):
        assert _autocorrelation(vel[:, axis], lag) == pytest.approx(math.exp(-1.0), abs=0.07)


def test_position_error_is_its_own_process_not_the_integral_of_the_velocity_error():
    pos, vel = _series(PX4_SIH, seconds=6000.0)
    assert np.sqrt((pos**2).mean(axis=0)) == pytest.approx(PX4_SIH.position_std_m, rel=0.12)
    # the integral of a 0.33 m/s bias over 2000 s would wander by tens of metres
    assert np.abs(pos).max() < 6 * max(PX4_SIH.position_std_m)
    drift = np.cumsum(vel[:, 1]) * 0.02
    assert np.abs(drift).max() > 10 * np.abs(pos[:, 1]).max()


def test_the_velocity_error_turns_with_the_body():
    model = EstimatorModel(velocity_std_mps=(0.0, 0.5, 0.0), velocity_tau_s=5.0).validate()
    est = Estimator(model, seed=3)
    est.advance(0.02)
    # heading east, the body's right axis is south
    rot = rotation_ned_from_frd(0.0, 0.0, math.pi / 2)
    e = est.velocity_error_ned(rot)
    assert e[0] == pytest.approx(-est.velocity_error_frd[1])
    assert e[1] == pytest.approx(0.0, abs=1e-12)


def test_the_error_starts_stationary_and_the_seed_reproduces_it():
    a, _ = _series(PX4_SIH, 1.0, seed=7)
    b, _ = _series(PX4_SIH, 1.0, seed=7)
    c, _ = _series(PX4_SIH, 1.0, seed=8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    starts = np.array([Estimator(PX4_SIH, s).velocity_error_frd for s in range(400)])
    assert starts.std(axis=0) == pytest.approx(PX4_SIH.velocity_std_mps, rel=0.15)


def test_ideal_estimate_is_the_truth():
    est = Estimator(EstimatorModel.from_spec("ideal"))
    state = np.arange(16.0)
    est.advance(0.1)
    out = np.empty(16)
    est.estimate_into(state, out)
    assert np.array_equal(out, state)


def test_the_estimate_adds_the_errors_with_the_velocity_error_in_the_body_frame():
    est = Estimator(PX4_SIH, seed=5)
    est.advance(0.1)
    state = np.zeros(16)
    state[8] = 0.7  # yaw
    state[6] = 0.2  # roll
    out = np.empty(16)
    vel_err_ned = est.estimate_into(state, out)
    rot = rotation_ned_from_frd(0.2, 0.0, 0.7)
    assert vel_err_ned == pytest.approx(rot @ est.velocity_error_frd)
    assert out[0:3] == pytest.approx(est.position_error_ned)
    assert out[3:6] == pytest.approx(vel_err_ned)
    assert out[6:] == pytest.approx(state[6:])


@pytest.mark.parametrize(
    ("spec", "needle"),
    [
        ("-0.1,0.2,1", ">= 0"),
        ("0.1,-0.2,1", ">= 0"),
        ("0.1,0.2,0", "> 0 s"),
        ("0.1,0.2", "POS,VEL,TAU"),
        ("kalman", "ideal | px4-sih"),
        ("0.1,nan,1", ">= 0"),
    ],
)
def test_nonsense_estimator_settings_are_refused(spec, needle):
    with pytest.raises(ValueError, match="estimator") as info:
        EstimatorModel.from_spec(spec)
    assert needle in str(info.value)


def test_a_model_with_a_zero_correlation_time_or_negative_sigma_is_refused():
    with pytest.raises(ValueError, match="velocity_tau_s"):
        EstimatorModel(velocity_tau_s=0.0).validate()
    with pytest.raises(ValueError, match="position_std_m"):
        EstimatorModel(position_std_m=(0.1, -0.1, 0.1)).validate()
