"""The px4 preset never brakes shorter than a PX4 vehicle (safety, not fit quality).

Two references, both braking to a zero velocity setpoint:
- the shim's former PX4-like autopilot (its legacy ``px4`` pairing, removed), braking from
  30 s of steady flight, as measured for the fit (companion.core.px4_fit.SHIM_BRAKE_TARGETS_M);
- the PX4 v1.16 SIH recording's brake phases (truth rows), whose residual drift after 5 s is
  extrapolated with its observed decay (companion.core.px4_fit.truth_brake_targets).
A test may import both sides (DESIGN §2: only the packages never import each other).
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.core import px4_fit
from companion.core.model import PredictionModel
from companion.core.params import get_preset
from tests._data import PX4_RESPONSE_CSV

SPEEDS_MPS = (1.0, 2.0, 3.0, 4.0, 5.0)


@pytest.fixture(scope="module")
def shim_travel():
    """The travel (m) of the shim's former PX4-like autopilot (its legacy ``px4`` pairing, now
    removed) braking from steady speed, as measured when the preset was fitted and kept as the
    fit's targets (px4_fit.SHIM_BRAKE_TARGETS_M)."""
    return dict(px4_fit.SHIM_BRAKE_TARGETS_M)


@pytest.fixture(scope="module")
def truth_targets():
    return px4_fit.truth_brake_targets(px4_fit.load_phases(PX4_RESPONSE_CSV))


@pytest.mark.parametrize("speed", SPEEDS_MPS)
def test_px4_preset_brakes_at_least_as_far_as_the_shim(shim_travel, speed):
    # GIVEN the px4 preset and the shim's PX4-like vehicle at the same speed
    travel_model, _ = px4_fit.brake_travel(get_preset("px4"), speed)
    travel_shim = shim_travel[speed]
    # THEN the prediction model travels at least as far before it stops
    assert travel_model >= travel_shim, (speed, travel_model, travel_shim)


def test_px4_preset_brakes_at_least_as_far_as_the_recording(truth_targets):
    # GIVEN every horizontal brake phase of the PX4 recording, drift extrapolated
    assert len(truth_targets) == 6
    model = get_preset("px4")
    for name, speed, travel_truth in truth_targets:
        # WHEN the model brakes from the recorded initial speed
        travel_model, _ = px4_fit.brake_travel(model, speed)
        # THEN it travels at least as far as PX4 did
        assert travel_model >= travel_truth, (name, speed, travel_model, travel_truth)


def test_envelope_holds_at_every_speed_between(shim_travel, truth_targets):
    # GIVEN any speed in 1..5 m/s: a vehicle braking from v goes at least as far as from any
    # lower speed, so the lower references bound it from below (shim measured at integers,
    # the recording at its phases' speeds)
    model = get_preset("px4")
    for speed in np.linspace(1.0, 5.0, 17):
        lower = [d for v, d in shim_travel.items() if v <= speed + 1e-9]
        lower += [d for _, v, d in truth_targets if v <= speed + 1e-9]
        travel_model, _ = px4_fit.brake_travel(model, float(speed))
        # THEN the model's travel exceeds every one of them
        assert travel_model >= max(lower, default=0.0), (speed, travel_model, max(lower))


def test_recommended_horizon_stops_the_backup_from_max_speed():
    # GIVEN the px4 preset's recommended horizon
    params = get_preset("px4")
    model = PredictionModel(params)
    # THEN the backup from 5 m/s is below 0.1 m/s inside it, with 10 % to spare
    _, t_stop = px4_fit.brake_travel(params, 5.0)
    assert t_stop < 0.9 * params.recommended_horizon_s
    assert model.stopping_time_s(5.0) < 0.9 * params.recommended_horizon_s


def test_truth_extrapolation_adds_the_residual_drift(truth_targets):
    # GIVEN the recording's brakes THEN the extrapolated travel exceeds the 5 s travel
    # (README: 5.7-7 m in 5 s from 4.5-4.75 m/s, still drifting 0.4-0.5 m/s)
    fast = [d for name, _, d in truth_targets if name.endswith("_5")]
    assert len(fast) == 2
    assert all(d > 7.2 for d in fast)
    assert all(d < 12.0 for d in fast)
