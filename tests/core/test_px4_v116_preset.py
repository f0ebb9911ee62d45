"""The px4-v1.16 preset is PX4 v1.16's loop fitted to PX4's estimate (companion.core.px4_fit).

The recordings ship in tests/data/ (data/README.md): the v2 velocity recording and its diag
stream (the fit), the three position_brake runs (the check of the hold). Bounds come from the
physics of the loop (a PI velocity loop against linear drag), from PX4's and SIH's parameters,
from the estimator's measured error, or from the optimiser's own tolerances; none is the last
measured value. The figures they guard are in params.PX4_V116's docstring.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
import pytest

from companion.core import px4_fit
from companion.core.model import PredictionModel
from companion.core.params import get_preset
from sitl_shim.px4_recordings import read_position_brake_summary
from tests._data import (
    PX4_POSITION_BRAKE_RUNS,
    PX4_POSITION_BRAKE_SUMMARY,
    PX4_VELOCITY_V2_CSV,
    PX4_VELOCITY_V2_DIAG_CSV,
)

DT_S = 0.01
SPEEDS_MPS = (1.0, 3.0, 5.0)
# The end condition the filter's horizon must meet from steady flight.
END_SPEED_MPS = 0.3
# The shipped values are rounded to 4 decimals (params.PX4_V116).
SHIPPED_HALF_UNIT = 0.5e-4


@pytest.fixture(scope="module")
def phases():
    return px4_fit.load_v116_phases(PX4_VELOCITY_V2_CSV, PX4_VELOCITY_V2_DIAG_CSV)


@pytest.fixture(scope="module")
def residuals(phases):
    return {
        name: px4_fit.v116_residuals(params, phases)
        for name, params in (
            ("fitted", get_preset("px4-v1.16")),
            ("unfitted", px4_fit.v116_unfitted()),
            ("paper", get_preset("paper")),
        )
    }


@pytest.fixture(scope="module")
def brakes():
    return [c for run in PX4_POSITION_BRAKE_RUNS for c in px4_fit.load_position_brakes(*run)]


@pytest.fixture(scope="module")
def brake_noise_mps():
    """The estimate's horizontal velocity error (rms, m/s) over the position_brake runs."""
    return max(px4_fit.horizontal_velocity_error_rms(main) for main, _ in PX4_POSITION_BRAKE_RUNS)


def test_recording_is_parsed_into_its_phases(phases):
    # GIVEN the v2 recording THEN it holds the README's sequence: 3 settles, 6 horizontal steps
    # and their brakes, 1 m/s up and down with theirs
    kinds = [p.kind for p in phases]
    assert (kinds.count("settle"), kinds.count("step"), kinds.count("brake")) == (3, 6, 6)
    assert kinds.count("vertical") == 4
    by_name = {p.name: p for p in phases}
    # east in NED is -y in the core, up is +z
    np.testing.assert_array_equal(by_name["step_y_5"].cmd, [0.0, -5.0, 0.0, 0.0])
    np.testing.assert_array_equal(by_name["step_up_1"].cmd, [0.0, 0.0, 1.0, 0.0])
    # AND a brake starts from the estimate's speed at the end of its step, the integral charged
    # the way it pushed (north: +x) but not beyond the drag it carried (~1 s^-1 x v)
    brake = by_name["brake_x_5"]
    assert 3.5 < brake.v0_mps[0] < 5.0
    assert 0.0 < brake.integral0_mps2[0] < 1.2 * brake.v0_mps[0]
    # AND the reconstructed horizontal integral is continuous across the switch: the step's
    # last row and the brake's start agree within the rows' noise (a few 0.01 m/s^2; the
    # vertical one is referred to each phase's own hover offset)
    step = by_name["step_x_5"]
    np.testing.assert_allclose(step.integral_mps2[-1, :2], brake.integral0_mps2[:2], atol=0.15)


def test_recorded_brake_metrics_reproduce_the_summary(brakes):
    # GIVEN the stop-here brakes (variant a) read by px4_fit and the data set's summary.txt
    summary = read_position_brake_summary(PX4_POSITION_BRAKE_SUMMARY)
    for speed in SPEEDS_MPS:
        group = [c for c in brakes if c.speed_mps == speed]
        metrics = [px4_fit.recorded_brake_metrics(c) for c in group]
        row = summary[("est", "a", int(speed))]
        # THEN px4_fit's own loader finds the same cases and the same est t_fwd and excursion
        # ranges (summary.txt prints 2 decimals)
        assert len(group) == row["t_fwd"].n
        t_fwd = [m[0] for m in metrics]
        assert None not in t_fwd
        assert min(t_fwd) == pytest.approx(row["t_fwd"].lo, abs=0.006)
        assert max(t_fwd) == pytest.approx(row["t_fwd"].hi, abs=0.006)
        assert min(m[1] for m in metrics) == pytest.approx(row["excur"].lo, abs=0.006)
        assert max(m[1] for m in metrics) == pytest.approx(row["excur"].hi, abs=0.006)


@pytest.mark.skipif(
    os.environ.get("NUMBA_DISABLE_JIT") == "1", reason="a refit takes minutes without JIT"
)
def test_refitting_reproduces_the_shipped_preset(phases):
    # GIVEN the fit run again from the unfitted values
    fitted, rms, _ = px4_fit.fit_v116(phases)
    shipped = get_preset("px4-v1.16")
    # THEN it lands on the shipped values: the search stops when its simplex is within XATOL
    # of the best vertex (scaled coordinates), and the shipped values are that vertex rounded
    # to 4 decimals
    gap = (px4_fit.v116_fit_vector(fitted) - px4_fit.v116_fit_vector(shipped)) / px4_fit.V116_SCALE
    assert np.all(np.abs(gap) <= px4_fit.V116_XATOL + SHIPPED_HALF_UNIT / px4_fit.V116_SCALE)
    # AND the shipped values are as good: within the search's cost tolerance of its optimum
    assert px4_fit.v116_residuals(shipped, phases)["all"] <= rms + px4_fit.V116_FATOL
    # AND the fit kept everything else: the mass, PX4's gains and limits, the backup
    assert fitted.airframe.mass_kg == shipped.airframe.mass_kg
    assert fitted.px4_loop == shipped.px4_loop
    assert fitted.gains.max_tilt_rad == shipped.gains.max_tilt_rad
    assert fitted.backup == shipped.backup == "position_hold"


def test_fitted_preset_beats_the_unfitted_defaults_and_the_paper(residuals):
    fit, unfit, paper = residuals["fitted"], residuals["unfitted"], residuals["paper"]
    # GIVEN every phase replayed from PX4's estimated state THEN the fit lowers the overall
    # and the step error of the unfitted defaults (SIH's drag, the paper's attitude PD)
    assert fit["all"] < unfit["all"]
    assert fit["step"] < unfit["step"]
    # AND it costs the brakes and the vertical phases nothing beyond 1 mm/s
    assert fit["brake"] < unfit["brake"] + 1e-3
    assert fit["vertical"] < unfit["vertical"] + 1e-3
    # AND the paper's cascade, which has no integral, is off by several times as much
    for kind in ("all", "step", "brake"):
        assert fit[kind] < 0.5 * paper[kind], kind
    assert fit["vertical"] < paper["vertical"]


def test_model_integral_follows_the_reconstructed_one(residuals):
    # GIVEN the model's integral against PX4's (from the diag's acceleration setpoints) along
    # every phase. Both start equal; the model's integrates the model's velocity error, PX4's
    # the estimate's, so they part by at most I-gain x the velocity residual x the phase's
    # length (the bound for a residual of one sign over the whole phase)
    fit = residuals["fitted"]
    loop = get_preset("px4-v1.16").px4_loop
    ki_xy, ki_z = loop.MPC_XY_VEL_I_ACC, loop.MPC_Z_VEL_I_ACC
    # THEN steps (6 s) and brakes (5 s) stay within it, and the vertical phases (2-3 s, the
    # vertical gain) too
    assert fit["integral_step"] < ki_xy * fit["step"] * 6.0
    assert fit["integral_brake"] < ki_xy * fit["brake"] * 5.0
    assert fit["integral_vertical"] < ki_z * fit["vertical"] * 3.0


@pytest.mark.parametrize("speed", SPEEDS_MPS)
@pytest.mark.parametrize("axis", [0, 1])
def test_steady_integral_carries_the_drag(speed, axis):
    # GIVEN the fitted preset flying a constant velocity setpoint from hover
    params = get_preset("px4-v1.16")
    model = PredictionModel(params)
    drag_per_mass = params.airframe.drag_coeff_kgps / params.airframe.mass_kg
    loop = params.px4_loop
    # The PI loop against linear drag, v' = P e + I - c v, I' = I_gain e, has the poles of
    # s^2 + (P + c) s + I_gain; its slow one sets how long the integral needs to charge.
    slow = np.max(np.roots([1.0, loop.MPC_XY_VEL_P_ACC + drag_per_mass, loop.MPC_XY_VEL_I_ACC]))
    duration = 12.0 / -slow.real
    cmd = np.zeros(4)
    cmd[axis] = speed
    x0 = model.model_state(model.hover_state([0.0, 0.0, 10.0]))
    x = model.simulate(x0, cmd, duration, 0.05)[-1]
    # THEN at the steady state the integral alone carries the drag, I = (drag / m) v, and the
    # velocity has no standing error (the transient left is e^-12 of c v)
    assert x[16 + axis] == pytest.approx(drag_per_mass * speed, abs=1e-3)
    assert x[3 + axis] == pytest.approx(speed, abs=1e-3)


def test_fitted_drag_is_sihs_as_the_estimate_sees_it():
    # GIVEN SIH's linear drag SIH_KDV / SIH_MASS = 1 s^-1 on the truth. PX4 regulates its
    # estimate, whose horizontal error (rms sigma) shifts the speed the drag appears to act on
    # by up to sigma at the fastest step's speed
    params = get_preset("px4-v1.16")
    drag_per_mass = params.airframe.drag_coeff_kgps / params.airframe.mass_kg
    sigma = px4_fit.horizontal_velocity_error_rms(PX4_VELOCITY_V2_CSV)
    fastest = 4.0  # the 5 m/s steps reach 4.1-4.3 m/s (estimate) in their 6 s
    # THEN the fitted drag per mass is SIH's within sigma / v
    assert 0.2 < sigma < 0.6
    assert abs(drag_per_mass - px4_fit.SIH_DRAG_PER_MASS_PER_S) <= sigma / fastest
    # AND the mass is the default airframe's
    assert params.airframe.mass_kg == 1.5


def test_thrust_to_weight_does_not_matter_on_the_recording(phases):
    # GIVEN the fitted preset with SIH's thrust-to-weight (4 x 5 N on 1 kg, 2.04) instead of
    # the airframe's 3.8: the recording's largest demand is a 5 m/s step's ~9.3 m/s^2 at the
    # 45 deg tilt limit (1 / cos 45 deg = 1.41 weights) or 1 m/s climb's 4.5 m/s^2 (1.46
    # weights), below 2.04, and its least a descent's ~0.58 weights, above 2.04 x MPC_THR_MIN
    shipped = get_preset("px4-v1.16")
    assert px4_fit.thrust_to_weight(shipped) > 3.0
    sih = px4_fit.with_thrust_to_weight(shipped, px4_fit.SIH_THRUST_TO_WEIGHT)
    assert px4_fit.thrust_to_weight(sih) == pytest.approx(px4_fit.SIH_THRUST_TO_WEIGHT)
    # THEN no thrust limit is reached and the residual is the same
    a = px4_fit.v116_residuals(shipped, phases)
    b = px4_fit.v116_residuals(sih, phases)
    assert a["all"] == pytest.approx(b["all"], abs=1e-4)


def _crossing_decel(t, vel, unit, t_fwd):
    """The deceleration along unit (m/s^2) where the speed along it falls below 0.1 m/s."""
    u = vel @ unit
    k = int(round(t_fwd / DT_S)) - 1
    return float(-(u[k] - u[k - 5]) / (t[k] - t[k - 5]))


@pytest.mark.parametrize("speed", SPEEDS_MPS)
def test_hold_stops_forward_motion_like_the_recordings(brakes, brake_noise_mps, speed):
    # GIVEN the recorded stop-here brakes at this speed (3 runs x 2-3 directions), est rows,
    # and the fitted model holding the same point from each recorded state
    params = get_preset("px4-v1.16")
    group = [c for c in brakes if c.speed_mps == speed]
    recorded = [px4_fit.recorded_brake_metrics(c) for c in group]
    t_lo, t_hi = min(r[0] for r in recorded), max(r[0] for r in recorded)
    x_lo, x_hi = min(r[1] for r in recorded), max(r[1] for r in recorded)
    sigma = brake_noise_mps
    for case in group:
        for integral in ("recorded", "steady"):
            t, pos, vel = px4_fit.model_brake_trajectory(params, case, integral)
            t_fwd, excursion = px4_fit.recorded_brake_metrics(
                dataclasses.replace(case, t_s=t, pos_m=pos, vel_mps=vel)
            )
            assert t_fwd is not None, (case.name, integral)
            # THEN forward motion ends within the recordings' t_fwd range widened by the
            # estimator's noise: a velocity error sigma moves the 0.1 m/s crossing by
            # sigma / (the deceleration there)
            decel = _crossing_decel(t, vel, case.unit, t_fwd)
            assert decel > 0.0
            widen_t = sigma / decel
            assert t_lo - widen_t <= t_fwd <= t_hi + widen_t, (case.name, integral, t_fwd)
            # AND the excursion within the recordings' range widened by the position error
            # the velocity error accumulates until then, sigma x t_fwd
            widen_x = sigma * t_fwd
            assert x_lo - widen_x <= excursion <= x_hi + widen_x, (case.name, integral)
        # AND the steady integral (drag per mass x v: 6 s of step do not charge it fully)
        # is the conservative side: it goes on forward at least as long and as far
        drag_per_mass = params.airframe.drag_coeff_kgps / params.airframe.mass_kg
        if case.integral0_mps2 @ case.unit <= drag_per_mass * (case.v0_mps @ case.unit):
            steady = px4_fit.model_brake_metrics(params, case, "steady")
            rec = px4_fit.model_brake_metrics(params, case, "recorded")
            assert steady[0] >= rec[0] - DT_S, case.name
            assert steady[1] >= rec[1] - 1e-3, case.name


def test_hold_from_steady_flight_ends_inside_the_recommended_horizon():
    # GIVEN the fitted preset's hold from steady 5 m/s, integral charged
    params = get_preset("px4-v1.16")
    times = (2.0, 3.0, 4.0, 5.0, 6.0)
    at, excursion, t_settle = px4_fit.hold_from_steady_flight(params, 5.0, times)
    # THEN it goes beyond the distance the tilt limit alone allows, v^2 / (2 (g tan 45 deg +
    # c v)), and comes back towards its point, so |v| below END_SPEED_MPS for good takes
    # seconds; the recommended horizon covers it with 10 % to spare
    c = params.airframe.drag_coeff_kgps / params.airframe.mass_kg
    a_max = params.gravity_mps2 * math.tan(math.radians(45.0)) + c * 5.0
    assert excursion > 5.0**2 / (2.0 * a_max)
    assert t_settle is not None
    assert t_settle < 0.9 * params.recommended_horizon_s
    assert at[-1] < END_SPEED_MPS
