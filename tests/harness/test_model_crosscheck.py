"""Cross-check: the companion's prediction model against the shim's truth physics + controller.

Both implement eqs. (13)-(21), independently (core z-up/FLU vs NED/FRD). With the same
numbers (``companion_params_from_shim``) and the shim's extra terms switched off
(``comparable_shim_params``) they must produce the same trajectories after frame conversion.

Tolerances. Stage-wise: both sides integrate the same ODE with the same RK4 scheme, so any
difference is floating-point rounding (measured ~1e-14 m over 13 s): 1e-8 is six orders
above that and far below any real disagreement (a wrong sign or gain shows up as centimetres
within a second). Zero-order hold: the shim's runtime holds voltages over each 1 ms step,
the companion re-evaluates the controller at every RK4 stage; the difference is O(dt)
(measured 2.7 mm / 5 mm/s over 13 s at 1 ms): 1 cm and 2 cm/s.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.params import get_preset
from sitl_shim.harness import crosscheck as cc
from sitl_shim.params import DEFAULT_AIRFRAME, PAPER_GAINS

TIGHT_M = 1e-8
AF, GAINS = cc.comparable_shim_params(DEFAULT_AIRFRAME, PAPER_GAINS)
X0 = cc.hover_state_ned(AF)


def _moving(vel_core, yaw_rad=0.0):
    x = X0.copy()
    x[3:6] = np.asarray(vel_core) * np.array([1.0, -1.0, -1.0])
    x[8] = yaw_rad
    return x


SCENARIOS = {
    "hover": (X0, [(2.0, [0, 0, 0, 0])]),
    "step_x": (X0, [(3.0, [5.0, 0, 0, 0])]),
    "step_y": (X0, [(3.0, [0, 3.0, 0, 0])]),
    "step_z": (X0, [(2.0, [0, 0, 1.5, 0]), (1.0, [0, 0, -1.0, 0])]),
    "yaw_rate": (X0, [(3.0, [0, 0, 0, 1.0])]),
    "yaw_then_fly": (X0, [(1.5, [0, 0, 0, 1.0]), (2.0, [2.0, 1.0, 0, 0])]),
    "brake_from_5": (_moving([5.0, 0, 0]), [(4.0, [0, 0, 0, 0])]),
    "brake_diagonal_yawed": (_moving([3.0, -3.0, 0.5], 0.7), [(4.0, [0, 0, 0, 0])]),
}


def _assert_tight(err: dict, tol: float = TIGHT_M) -> None:
    assert err["position_m"] < tol, err
    assert err["velocity_mps"] < tol, err
    assert err["euler_rad"] < tol, err
    assert err["rates_radps"] < 1e3 * tol, err
    assert err["motors_radps"] < 1e5 * tol, err  # ~500 rad/s magnitudes


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_rollouts_agree_stagewise(name):
    # GIVEN the shim's paper airframe and gains, drag off, and the same values in the companion
    x0, schedule = SCENARIOS[name]
    # WHEN both fly the same initial state and command sequence with RK4 at 5 ms
    err = cc.compare_rollouts(AF, GAINS, x0, schedule, 0.005)
    # THEN the trajectories agree to rounding after frame conversion
    _assert_tight(err)
    # and the scenario did something (so the agreement is not vacuous)
    traj = err["core_companion"]
    if name != "hover":
        assert np.ptp(traj[:, 3:6], axis=0).max() + np.ptp(traj[:, 8]) > 0.5


def test_step_scenarios_move_the_right_way():
    # GIVEN a 5 m/s step north (core +x) and a 3 m/s step west (core +y)
    # THEN both models reach most of the commanded speed in 3 s (a common sign error would fail)
    for name, axis, target in (("step_x", 3, 5.0), ("step_y", 4, 3.0)):
        err = cc.compare_rollouts(AF, GAINS, *SCENARIOS[name], 0.005)
        for traj in (err["core_companion"], err["core_shim"]):
            assert traj[-1, axis] > 0.8 * target


def test_rollouts_agree_with_matched_linear_drag():
    # GIVEN isotropic linear drag 0.35 N/(m/s) on both sides
    af, g = cc.comparable_shim_params(DEFAULT_AIRFRAME, PAPER_GAINS, drag_kgps=0.35)
    # WHEN both fly a step and a brake
    err = cc.compare_rollouts(af, g, X0, [(2.0, [4.0, 1.0, 0, 0]), (2.0, [0, 0, 0, 0])], 0.005)
    # THEN they agree to rounding
    _assert_tight(err)


def test_companion_paper_preset_flown_by_the_shim():
    # GIVEN the companion's paper preset mapped into shim parameters (the reverse mapping)
    af, g = cc.shim_params_from_companion(get_preset("paper"))
    x0 = cc.hover_state_ned(af)
    # WHEN both fly a step, a turn and a brake
    sched = [(1.5, [5.0, 0, 0, 0.5]), (2.0, [0, 0, 0, 0])]
    err = cc.compare_rollouts(af, g, x0, sched, 0.005)
    # THEN they agree to rounding
    _assert_tight(err)


def test_shim_runtime_zero_order_hold_agrees_to_order_dt():
    # GIVEN the shim's runtime classes (voltages held over each 1 ms step)
    sched = [(1.5, [5.0, 0, 0, 0]), (1.5, [0, 0, 0, 0])]
    # WHEN compared with the companion's stage-wise RK4 at 1 ms
    err = cc.compare_rollouts(AF, GAINS, X0, sched, 0.001, mode="zoh")
    # THEN they agree to the O(dt) effect of the hold
    assert err["position_m"] < 0.01, err
    assert err["velocity_mps"] < 0.02, err


@settings(max_examples=15, deadline=None)
@given(
    segments=st.lists(
        st.tuples(
            st.floats(0.1, 0.8),
            st.floats(-5.0, 5.0),
            st.floats(-5.0, 5.0),
            st.floats(-2.0, 2.0),
            st.floats(-1.5, 1.5),
        ),
        min_size=1,
        max_size=4,
    ),
    v0=st.tuples(st.floats(-4, 4), st.floats(-4, 4), st.floats(-1, 1)),
    yaw0=st.floats(-math.pi, math.pi),
)
def test_random_bounded_sequences_agree(segments, v0, yaw0):
    # GIVEN a random initial velocity and heading and a random bounded command sequence
    x0 = _moving(v0, yaw0)
    sched = [(d, [vx, vy, vz, r]) for d, vx, vy, vz, r in segments]
    # WHEN both models fly it
    err = cc.compare_rollouts(AF, GAINS, x0, sched, 0.01)
    # THEN the trajectories agree to rounding
    _assert_tight(err)


@settings(max_examples=40, deadline=None)
@given(
    vel=st.tuples(*[st.floats(-6, 6)] * 3),
    eul=st.tuples(st.floats(-0.6, 0.6), st.floats(-0.6, 0.6), st.floats(-3.1, 3.1)),
    rates=st.tuples(*[st.floats(-3, 3)] * 3),
    dmot=st.tuples(*[st.floats(-100, 100)] * 4),
    cmd=st.tuples(*[st.floats(-5, 5)] * 3, st.floats(-2, 2)),
)
def test_equations_agree_at_random_states(vel, eul, rates, dmot, cmd):
    # GIVEN a random state (shim layout) and command
    x = X0.copy()
    x[3:6], x[6:9], x[9:12] = vel, eul, rates
    x[12:16] += np.array(dmot)
    # WHEN both evaluate the controller (17)-(21) and the closed-loop derivative (13)-(16)
    d = cc.compare_derivatives(AF, GAINS, x, cmd)
    # THEN voltages and derivatives agree (core frame)
    np.testing.assert_allclose(d["volts_companion"], d["volts_shim"], rtol=1e-12, atol=1e-10)
    scale = 1.0 + np.abs(d["dx_shim"])
    assert np.all(np.abs(d["dx_companion"] - d["dx_shim"]) <= 1e-10 * scale)


def test_terms_the_companion_lacks_are_refused():
    # GIVEN the shim's default (quadratic) drag and a companion model on PX4's loop
    # THEN the mappings refuse them rather than silently comparing different models
    with pytest.raises(ValueError, match="drag"):
        cc.companion_params_from_shim(DEFAULT_AIRFRAME, GAINS)
    with pytest.raises(ValueError, match="loop"):
        cc.shim_params_from_companion(get_preset("px4-v1.16"))


def test_state_conversion_is_an_involution():
    x = np.arange(16, dtype=float)
    np.testing.assert_array_equal(cc.core_to_shim_state(cc.shim_to_core_state(x)), x)
    with pytest.raises(ValueError, match="finite"):
        cc.shim_to_core_state(np.full(16, np.nan))
