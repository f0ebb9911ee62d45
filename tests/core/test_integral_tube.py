"""The integral tube g(t): the linearised loop's peak position deviation per m/s^2 of
initial-integral error, against the nonlinear model kernel with perturbed integrals."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from companion.core import _model_kernels as mk
from companion.core.integral_tube import (
    anti_windup_bound_mps2,
    anti_windup_bounds_mps2,
    integral_sensitivity_m_per_mps2,
    integral_sensitivity_per_axis,
)
from companion.core.model import PredictionModel
from companion.core.params import get_preset

DT_S = 0.01
N = 600  # the px4-v1.16 horizon, 6 s
VEL_STEPS = 21  # latency + commit steps at the defaults (0.01 s + 0.2 s)
P116 = get_preset("px4-v1.16")


@pytest.fixture(scope="module")
def g116():
    return integral_sensitivity_m_per_mps2(P116, DT_S, N, VEL_STEPS)


def _rollout(p, x, cmd, steps_vel):
    traj = np.zeros((N + 1, mk.MODEL_DIM))
    z = np.zeros(4)
    mk.rollout(x, cmd, steps_vel, z, 0, z, p, DT_S, N - steps_vel, traj, mk.UNIFORM, DT_S)
    return traj


def test_the_hold_backup_bounds_it_and_the_cascades_have_none(g116):
    # GIVEN the px4-v1.16 preset's table (hold backup after <= 21 velocity-controlled steps)
    # THEN it starts at 0, never decreases, and the hold winds the error out: the peak,
    # ~2 s in, is below 1 m per m/s^2 summed over the three axes (0.38 horizontally each)
    assert g116[0] == 0.0
    assert np.all(np.diff(g116) >= 0.0)
    assert 0.8 < g116[-1] < 1.6
    assert g116[300] == pytest.approx(g116[-1], rel=0.1)
    # and a model without an integral state (the paper cascade) has no integral tube
    for name in ("paper",):
        assert not integral_sensitivity_m_per_mps2(get_preset(name), DT_S, 50, 5).any()
    # and the fallback half-width is PX4's anti-windup bound: g tan(45 deg) (= g)
    assert anti_windup_bound_mps2(P116) == pytest.approx(P116.gravity_mps2, rel=1e-3)


@pytest.mark.parametrize("axis", [0, 1])
@pytest.mark.parametrize("speed_mps", [0.0, 1.0, 3.0, 4.0, 5.0])
@pytest.mark.parametrize("steps_vel", [0, 1, VEL_STEPS])
def test_the_nonlinear_model_stays_inside_it(g116, speed_mps, steps_vel, axis):
    # GIVEN the model in steady flight along x or y (integral at the drag, derivative filter
    # at rest), commanded to keep its speed or to stop, then the hold after steps_vel steps
    p = P116.as_array()
    c = P116.airframe.drag_coeff_kgps / P116.airframe.mass_kg
    x = np.zeros(mk.MODEL_DIM)
    x[0:16] = PredictionModel(P116).hover_state(np.zeros(3))
    x[3 + axis], x[mk.S_INT + axis], x[mk.S_VF + axis] = speed_mps, c * speed_mps, speed_mps
    for cmd_speed in {0.0, speed_mps}:
        cmd = np.zeros(4)
        cmd[axis] = cmd_speed
        nominal = _rollout(p, x, cmd, steps_vel)[:, 0:3]
        # WHEN the initial integral is off by b on every corner of the box
        for b in (0.1, 0.5, 2.0):
            for signs in itertools.product((-1.0, 0.0, 1.0), repeat=3):
                if not any(signs):
                    continue
                xp = x.copy()
                xp[mk.S_INT : mk.S_INT + 3] += b * np.array(signs)
                dp = np.linalg.norm(_rollout(p, xp, cmd, steps_vel)[:, 0:3] - nominal, axis=1)
                # THEN every sample moves by at most b g(t_k): within 2 % up to 0.5 m/s^2
                # (the observer's intervals; 1.01 measured), within 15 % + 2 mm at 2 m/s^2
                # (1.12 measured, 1.5 mm: more thrust along a tilted body is more horizontal
                # acceleration, a second-order term)
                tol = 1.02 if b <= 0.5 else 1.15
                assert np.all(dp <= tol * b * g116 + (2e-3 if b > 0.5 else 1e-4))


def test_per_axis_it_splits_into_horizontal_and_vertical_parts(g116):
    # GIVEN the per-axis tables of the same plans
    g_xy, g_z = integral_sensitivity_per_axis(P116, DT_S, N, VEL_STEPS)
    # THEN the envelope of the sum is at most the sum of the envelopes, and the vertical
    # column moves the vehicle much less than the horizontal ones (the stiffer vertical loop:
    # ~0.15 against ~0.8 m per m/s^2)
    assert np.all(g116 <= g_xy + g_z + 1e-12)
    assert np.all(np.diff(g_xy) >= 0.0)
    assert np.all(np.diff(g_z) >= 0.0)
    assert g_z.max() < 0.3 * g_xy.max()
    # and the fallback bounds are g tan(tilt max) horizontally and g vertically
    fb_xy, fb_z = anti_windup_bounds_mps2(P116)
    assert fb_z == P116.gravity_mps2
    assert fb_xy == pytest.approx(fb_z, rel=1e-3)


@pytest.mark.parametrize("speed_mps", [0.0, 3.0, 5.0])
@pytest.mark.parametrize("steps_vel", [0, VEL_STEPS])
def test_the_nonlinear_model_stays_inside_the_per_axis_tube(speed_mps, steps_vel):
    # GIVEN steady flight along x, kept or stopped, and a box tight horizontally and wide
    # vertically (a dead-reckoned interval with the stream cut: b_xy 0.1, b_z 0.5)
    g_xy, g_z = integral_sensitivity_per_axis(P116, DT_S, N, VEL_STEPS)
    p = P116.as_array()
    c = P116.airframe.drag_coeff_kgps / P116.airframe.mass_kg
    x = np.zeros(mk.MODEL_DIM)
    x[0:16] = PredictionModel(P116).hover_state(np.zeros(3))
    x[3], x[mk.S_INT], x[mk.S_VF] = speed_mps, c * speed_mps, speed_mps
    b = np.array([0.1, 0.1, 0.5])
    for cmd_speed in {0.0, speed_mps}:
        cmd = np.array([cmd_speed, 0.0, 0.0, 0.0])
        nominal = _rollout(p, x, cmd, steps_vel)[:, 0:3]
        # WHEN the initial integral is off on every corner of the box
        for signs in itertools.product((-1.0, 1.0), repeat=3):
            xp = x.copy()
            xp[mk.S_INT : mk.S_INT + 3] += b * np.array(signs)
            dp = np.linalg.norm(_rollout(p, xp, cmd, steps_vel)[:, 0:3] - nominal, axis=1)
            # THEN every sample moves by at most b_xy g_xy(t_k) + b_z g_z(t_k) (2 %)
            assert np.all(dp <= 1.02 * (b[0] * g_xy + b[2] * g_z) + 1e-4)
