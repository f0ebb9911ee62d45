"""The bias tube: the peak deviation of the true vehicle from a plan per m/s of PX4's
velocity-estimate bias, horizontally and vertically apart (a cylinder), against the nonlinear
model kernel flown with biased estimates."""

from __future__ import annotations

import numpy as np
import pytest

from companion.core import _model_kernels as mk
from companion.core.bias_tube import bias_radii, biased_rollout, velocity_bias_blocks
from companion.core.model import PredictionModel
from companion.core.params import get_preset

DT_S = 0.01
N = 600  # the px4-v1.16 horizon, 6 s
VEL_STEPS = 21  # latency + commit steps at the defaults (0.01 s + 0.2 s)
P116 = get_preset("px4-v1.16")


@pytest.fixture(scope="module")
def tables():
    return velocity_bias_blocks(P116, DT_S, N, VEL_STEPS)


@pytest.mark.parametrize(("block", "gain"), [(0, "MPC_XY_P"), (3, "MPC_Z_P")])
def test_the_hold_settles_the_estimate_bias_over_k_p_short_of_its_point(tables, block, gain):
    # GIVEN the px4-v1.16 tables (hold after <= 21 velocity-controlled steps), horizontal
    # (per m/s of horizontal bias) and vertical (per m/s of vertical bias)
    g_vel, g_hold = tables[0][:, block], tables[1][:, block]
    k_p = getattr(P116.px4_loop, gain)
    # THEN velocity-controlled the deviation is at most the bias integrated (t) and not
    # much less: the plan charges the drag to the estimated speed, and its velocity loop's
    # answer to that takes back at most drag / (drag + K_v) of the drift (~0.37) for the
    # integral's time constant; and under the hold it levels off: at least 1 / K_p (PX4
    # regulates its estimate to the point, the true vehicle b / K_p away; with the drift
    # before the hold ~0.2 m more), and by 6 s no more than 1.5 / K_p: a ceiling chosen, not
    # derived (the offset, the <= 0.21 m of drift before the hold, and ~0.3 m for a damped
    # transient's overshoot); levelled off by 3 s is likewise a chosen 10 %
    t = np.arange(N + 1) * DT_S
    assert np.all(g_vel <= t + 1e-9)
    assert np.all(g_vel[1:] >= (1.0 - 0.37) * t[1:])
    np.testing.assert_array_equal(g_hold[: VEL_STEPS + 1], g_vel[: VEL_STEPS + 1])
    assert 1.0 / k_p <= g_hold[-1] <= 1.5 / k_p
    assert g_hold[-1] - g_hold[300] < 0.1 * g_hold[-1]  # levelled off by 3 s
    # and without a hold (the paper's zero-velocity backup) the plan is velocity-controlled
    # throughout: both tables are the integrated bias
    gv, gh = velocity_bias_blocks(get_preset("paper"), 0.02, 100, 5)
    np.testing.assert_array_equal(gv, gh)
    assert gv[-1, block] == pytest.approx(100 * 0.02, rel=0.1)


def test_the_cross_terms_are_small_under_the_hold(tables):
    # GIVEN the px4-v1.16 hold tables: THEN a horizontal bias barely moves the vehicle
    # vertically and a vertical one barely horizontally (the thrust's coupling through the
    # tilt; 0.05 m per m/s, 5 % of the ~1 m diagonal blocks, is a chosen ceiling, not
    # derived), so the cylinder's extents are the diagonal blocks' ...
    _, g_hold = tables
    assert g_hold[:, 1].max() < 0.05
    assert g_hold[:, 2].max() < 0.05
    # ... and with PX4 SIH's bounds (1.0 m/s horizontally, 0.6 vertically) the vertical
    # half-height is about beta_v / beta_h x MPC_XY_P / MPC_Z_P = 0.57 of the horizontal
    # radius (the offsets b / K_p dominate), not the sphere's 1.0: the bracket 0.5-0.65 is
    # chosen around that ratio
    r_h, r_v = bias_radii(g_hold, 1.0, 0.6)
    assert 0.5 * r_h[-1] < r_v[-1] < 0.65 * r_h[-1]


def _steady(speed_mps):
    p = P116.as_array()
    c = P116.airframe.drag_coeff_kgps / P116.airframe.mass_kg
    x = np.zeros(mk.MODEL_DIM)
    x[0:16] = PredictionModel(P116).hover_state(np.zeros(3))
    x[3], x[mk.S_INT], x[mk.S_VF] = speed_mps, c * speed_mps, speed_mps
    return p, x


@pytest.mark.parametrize("speed_mps", [0.0, 1.5, 4.0, 5.0])
@pytest.mark.parametrize("steps_vel", [0, 7, VEL_STEPS])
def test_the_nonlinear_model_with_a_biased_estimate_stays_inside_it(tables, speed_mps, steps_vel):
    # GIVEN steady flight along x (integral at the drag), commanded to keep its speed or to
    # stop, then the hold after steps_vel steps, planned with an exact estimate
    g_vel, g_hold = tables
    p, x = _steady(speed_mps)
    rng = np.random.default_rng(int(10 * speed_mps) + steps_vel)
    plan = np.zeros((N + 1, mk.MODEL_DIM))
    flown = np.zeros((N + 1, mk.MODEL_DIM))
    k = np.arange(N + 1)
    blocks = np.where((k <= steps_vel)[:, None], g_vel, g_hold)
    for cmd_speed in {0.0, speed_mps}:
        cmd = np.array([cmd_speed, 0.0, 0.0, 0.0])
        biased_rollout(p, x, cmd, steps_vel, N, DT_S, np.zeros(3), plan)
        # WHEN PX4's velocity estimate is off by b (0.3 and 1 m/s, along the axes and in
        # random directions)
        dirs = [*np.eye(3), *-np.eye(3), *rng.normal(size=(6, 3))]
        for size in (0.3, 1.0):
            for u in dirs:
                b = size * u / np.linalg.norm(u)
                biased_rollout(p, x, cmd, steps_vel, N, DT_S, b, flown)
                off = flown[:, 0:3] - plan[:, 0:3]
                dp = np.linalg.norm(off, axis=1)
                # THEN every sample is inside the cylinder of the bias's own horizontal and
                # vertical sizes (2 % + 1 mm for the limits the larger bias touches when
                # braking from 5 m/s)
                r_h, r_v = bias_radii(blocks, np.linalg.norm(b[0:2]), abs(b[2]))
                assert np.all(np.linalg.norm(off[:, 0:2], axis=1) <= 1.02 * r_h + 1e-3)
                assert np.all(np.abs(off[:, 2]) <= 1.02 * r_v + 1e-3)
                # and the hold really leaves it b / K_p off its point (it is not slack)
                if size == 1.0 and abs(u[0]) == 1.0 and steps_vel == 0 and speed_mps == 0.0:
                    assert dp[-1] == pytest.approx(1.0 / P116.px4_loop.MPC_XY_P, rel=0.05)


@pytest.mark.parametrize("axis", [0, 2])
@pytest.mark.parametrize("steps_vel", [0, VEL_STEPS])
def test_the_hold_answers_a_bias_monotonically_so_a_varying_bias_stays_inside(axis, steps_vel):
    # GIVEN px4-v1.16 hovering, the hold under way (or beginning after the commit hold)
    p, x = _steady(0.0)
    plus = np.zeros((N + 1, mk.MODEL_DIM))
    minus = np.zeros((N + 1, mk.MODEL_DIM))
    cmd = np.zeros(4)
    # WHEN the response Phi(t) of the position to a bias step on one axis is differentiated
    e = np.zeros(3)
    e[axis] = 0.01
    biased_rollout(p, x, cmd, steps_vel, N, DT_S, e, plus)
    biased_rollout(p, x, cmd, steps_vel, N, DT_S, -e, minus)
    phi = (plus[:, axis] - minus[:, axis]) / 0.02
    # THEN it never turns back (its total variation is its peak): by superposition a bias
    # that varies within |b| <= beta (PX4's decorrelates in 3-5 s, within the horizon) moves
    # the vehicle by at most beta x the total variation, so the constant-bias tube covers it
    # (1 % + 1 mm per m/s: room for the central differences' rounding and the nonlinear
    # model's curvature over +-0.01 m/s, not for a turn back, which would add its depth twice)
    variation = np.abs(np.diff(phi)).sum()
    assert variation <= 1.01 * np.abs(phi).max() + 1e-3, (variation, np.abs(phi).max())
