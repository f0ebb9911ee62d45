"""The interval tube (``companion.core.interval_tube``): trajectories from the initial box
under forces in the bound stay inside it at every sample, in the prediction model itself
(both loops) and in the shim's truth model (the paper pairing); and the checks can fail:
without the force bound, or without the integration-error enclosure, trajectories leave it."""

from __future__ import annotations

import numpy as np
import pytest

from companion.core import _model_kernels as mk
from companion.core.interval_tube import TubeBounds, flight_state, propagate_tube
from companion.core.params import get_preset

DT_S = 0.005
TRUTH_DT_S = 0.001


def _model_runs(params, bounds, x0, horizon_s, runs, seed, force_n):
    """Trajectories of the prediction model itself (RK4 at 1 ms under the backup), from
    states in the tube's initial box (every fourth at a corner) under piecewise-constant
    forces in |F_i| <= force_n switching every 50 ms on average: (runs, n + 1, MODEL_DIM)
    at the tube's samples."""
    p = params.as_array()
    e_lo, e_hi = bounds.initial_box(p, x0)
    rng = np.random.default_rng(seed)
    sp = np.zeros(mk.SETPOINT_DIM)
    if p[mk.P_BACKUP_HOLD] > 0.5:
        sp[4:7] = x0[0:3]
        sp[7] = 1.0
    every = int(round(DT_S / TRUTH_DT_S))
    n = int(round(horizon_s / DT_S))
    out = np.empty((runs, n + 1, mk.MODEL_DIM))
    for r in range(runs):
        u = rng.integers(0, 2, mk.MODEL_DIM) if r % 4 == 0 else rng.uniform(size=mk.MODEL_DIM)
        x = x0 + e_lo + u * (e_hi - e_lo)
        force = np.zeros(3)
        out[r, 0] = x
        for k in range(n * every):
            if rng.uniform() < TRUTH_DT_S / 0.05:
                force = force_n * rng.choice([-1.0, 1.0], 3)
            mk.rk4_step(x, sp, p, force, TRUTH_DT_S)
            if (k + 1) % every == 0:
                out[r, (k + 1) // every] = x
    return out


def _outside(tube, runs) -> int:
    """How many runs leave the tube at some sample (lo <= x <= hi, every state)."""
    inside = (runs >= tube.lo[None]) & (runs <= tube.hi[None])
    return int(np.count_nonzero(~inside.all(axis=(1, 2))))


@pytest.mark.parametrize(
    ("preset", "speed_mps", "horizon_s", "force_n"),
    [("paper", 0.0, 0.8, 1.0), ("paper", 5.0, 0.6, 1.0), ("px4-v1.16", 0.0, 0.3, 0.25)],
)
def test_model_trajectories_stay_in_the_tube(preset, speed_mps, horizon_s, force_n):
    # GIVEN the preset's tube from level flight, motor speeds hover +- 2 %, the force bound
    # (px4-v1.16 with its integral's box, without the estimate's error box, which its tube
    # cannot carry yet)
    params = get_preset(preset)
    over = {"motor_fraction": 0.02, "force_n": (force_n,) * 3}
    if preset == "px4-v1.16":
        over.update(position_m=(0.0, 0.0), velocity_mps=(0.0, 0.0), attitude_rad=(0.0, 0.0))
    bounds = TubeBounds.for_params(params, **over)
    x0 = flight_state(params, speed_mps)
    tube = propagate_tube(x0, params, bounds, horizon_s, DT_S)
    assert tube.ok, tube.status
    # WHEN the model flies from the initial box under gusts within the bound
    runs = _model_runs(params, bounds, x0, horizon_s, 60, seed=7, force_n=force_n)
    # THEN every run is inside the tube at every sample, and the tube is not vacuous
    assert _outside(tube, runs) == 0
    spread = runs[:, -1, 0:3].max(axis=0) - runs[:, -1, 0:3].min(axis=0)
    width = tube.hi[-1, 0:3] - tube.lo[-1, 0:3]
    assert np.all(width < 10.0 * spread + 0.05), (width, spread)


def test_without_the_force_bound_gusts_leave_the_tube():
    # GIVEN a tube that leaves the force out
    params = get_preset("paper")
    bounds = TubeBounds.for_params(params, motor_fraction=0.02, force_n=(0.0, 0.0, 0.0))
    x0 = flight_state(params, 0.0)
    tube = propagate_tube(x0, params, bounds, 0.5, DT_S)
    # WHEN the vehicle meets 1 N gusts
    runs = _model_runs(params, bounds, x0, 0.5, 20, seed=3, force_n=1.0)
    # THEN they leave it
    assert _outside(tube, runs) > 10


def test_without_the_integration_error_enclosure_the_flow_leaves_the_tube():
    # GIVEN the plain first-order step of affine forms (no a-priori box, no reference
    # motion), what interval Euler does, on the same bounds
    params = get_preset("paper")
    bounds = TubeBounds.for_params(params, motor_fraction=0.02, force_n=(0.0, 0.0, 0.0))
    x0 = flight_state(params, 5.0)
    euler = propagate_tube(x0, params, bounds, 0.5, DT_S, validated=False)
    validated = propagate_tube(x0, params, bounds, 0.5, DT_S)
    # WHEN the model flies from the initial box without any force
    runs = _model_runs(params, bounds, x0, 0.5, 20, seed=5, force_n=0.0)
    # THEN the validated tube holds every run and the Euler one does not
    assert _outside(validated, runs) == 0
    assert _outside(euler, runs) > 0


def test_the_shim_truth_stays_in_the_tube():
    # GIVEN the paper pairing's truth (the shim's physics and controller, its parameters the
    # companion's), 1 kHz, gusts switching within 1 N
    from sitl_shim.harness.tube_containment import containment

    params = get_preset("paper")
    bounds = TubeBounds.for_params(params, motor_fraction=0.02)
    # WHEN 300 seeded runs fly the backup for 0.8 s
    record = containment(300, seed=11, bounds=bounds, horizon_s=0.8, dt_s=DT_S)
    # THEN none leaves the tube at any 1 ms sample (between the tube's samples: the step's box)
    assert record["violating_runs"] == 0
    assert record["tightest_margin_fraction_of_half_width"] >= 0.0


def test_the_tube_starts_at_its_box_and_holds_the_nominal():
    params = get_preset("paper")
    bounds = TubeBounds.for_params(params)
    x0 = flight_state(params, 2.0)
    tube = propagate_tube(x0, params, bounds, 0.2, DT_S)
    e_lo, e_hi = bounds.initial_box(params.as_array(), x0)
    assert np.all(tube.lo[0] <= x0 + e_lo)
    assert np.all(x0 + e_hi <= tube.hi[0])
    assert np.all(tube.lo[: tube.n_valid + 1] <= tube.nominal[: tube.n_valid + 1])
    assert np.all(tube.nominal[: tube.n_valid + 1] <= tube.hi[: tube.n_valid + 1])
    # the motor box: hover +- 2 % by default, within the steady speeds of the ESC's limits
    hover = mk.hover_motor_speed(params.as_array(), 1.0)
    assert e_hi[12] == pytest.approx(0.02 * hover)


def test_bad_bounds_are_refused():
    with pytest.raises(ValueError, match="finite and >= 0"):
        TubeBounds(force_n=(-1.0, 0.0, 0.0)).validate()
    with pytest.raises(ValueError, match="motor_fraction"):
        TubeBounds(motor_fraction=1.5).validate()


def test_the_papers_nominal_feedback_tube_misses_the_closed_loop_vehicle():
    # GIVEN the paper's choice: the controller fed the nominal trajectory, only the plant in
    # intervals (an enclosure of the plant under the nominal's voltages)
    from sitl_shim.harness.tube_containment import containment

    bounds = TubeBounds.for_params(get_preset("paper"), motor_fraction=0.02)
    # WHEN the truth's controller closes the loop on its own state
    record = containment(40, seed=2, bounds=bounds, horizon_s=1.0, feedback="nominal")
    # THEN its motors answer the gusts and leave that tube (positions stay in its metres)
    assert record["violating_runs"] > 0
    assert record["tightest_margin"]["motor_radps"] < 0.0


def test_the_interval_tube_is_far_tighter_than_a_gronwall_bound():
    from companion.core.interval_tube import gronwall_half_width

    params = get_preset("paper")
    bounds = TubeBounds.for_params(params)
    tube = propagate_tube(flight_state(params, 0.0), params, bounds, 0.5, DT_S)
    gronwall = gronwall_half_width(tube, params, bounds)
    # the logarithmic norm of the stiff loop (motors, rates) grows e^(mu t) at tens per second
    assert np.all(gronwall[-1, 0:3] > 100.0 * tube.position_half_width_m()[-1])
