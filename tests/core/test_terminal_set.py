"""The backup's certified terminal set (companion.core.terminal_set; issue 9, item 3).

Bounds come from the maths: the Lyapunov residual from rounding, the travel ball from the
invariance argument (the trajectories must stay inside it, ratio <= 1), V from (I) (never
above its start), outside-ness from the quadratic form's maximum over the ellipsoid. None is
a last measured value.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.core import _model_kernels as mk
from companion.core import terminal_set as tset
from companion.core.params import get_preset

PRESETS = ("px4-v1.16", "paper")


@pytest.fixture(scope="module", params=PRESETS)
def case(request):
    return get_preset(request.param), tset.for_preset(request.param)


def test_p_is_symmetric_positive_definite_and_solves_lyapunov(case):
    # GIVEN the set of a preset
    _, ts = case
    a, p, q = ts.a_matrix, ts.p_matrix, ts.q_matrix
    # THEN P = P^T > 0 and A^T P + P A = -Q to rounding (a dense 441-unknown solve)
    assert np.array_equal(p, p.T)
    assert np.linalg.eigvalsh(p).min() > 0.0
    residual = a.T @ p + p @ a + q
    scale = np.abs(a).max() * np.abs(p).max()
    assert np.abs(residual).max() <= 1e-10 * scale


def test_solve_lyapunov_on_a_known_case():
    # GIVEN A = -k I: P = Q / (2 k) exactly
    a = -3.0 * np.eye(4)
    q = np.diag([1.0, 2.0, 3.0, 4.0])
    assert np.allclose(tset.solve_lyapunov(a, q), q / 6.0, rtol=1e-14, atol=0.0)


def test_linearisation_is_hurwitz_and_matches_the_nonlinear_rate(case):
    params, ts = case
    # THEN every pole is in the open left half plane
    assert np.linalg.eigvals(ts.a_matrix).real.max() < 0.0
    # AND A e approximates the nonlinear error rate to second order: halving e quarters
    # the relative mismatch (within a factor for the next term)
    rng = np.random.default_rng(0)
    e = tset.sample_errors(ts, [1e-4 * ts.level], rng)[0]
    sp = tset._backup_setpoint(ts.hold)
    p = params.as_array()
    x, dx = np.empty(mk.MODEL_DIM), np.empty(mk.MODEL_DIM)

    def mismatch(scale):
        out = np.empty(ts.n)
        tset._error_rate(scale * e, ts.index, ts.equilibrium, sp, p, x, dx, out)
        lin = ts.a_matrix @ (scale * e)
        return np.linalg.norm(out - lin) / np.linalg.norm(lin)

    assert mismatch(1.0) < 1e-2
    assert mismatch(0.5) < 0.5 * mismatch(1.0) + 1e-7


def test_the_level_is_capped_and_the_sampled_check_is_not_vacuous(case):
    params, ts = case
    # THEN c is at most the physical cap and below the first failing level by the margin
    assert 0.0 < ts.level <= ts.level_cap
    assert ts.level <= tset.LEVEL_MARGIN * ts.level_vdot
    # AND with fresh directions, dV/dt keeps at least the required share of the linear
    # decay at c (the linear part alone gives -1)
    assert tset.vdot_ratio(ts, params, ts.level, directions=1000, seed=11) <= -tset.VDOT_MARGIN
    # AND far out (30 x c) the same check fails: it can fail
    assert tset.vdot_ratio(ts, params, 30.0 * ts.level, directions=1000, seed=11) > (
        -tset.VDOT_MARGIN
    )


def test_travel_ball_encloses_sampled_nonlinear_trajectories(case):
    # GIVEN 300 states sampled in the set (a quarter on its boundary), random yaw and anchor
    params, ts = case
    # WHEN the model's backup is rolled out for the preset's horizon
    result = tset.validate_model(ts, params, samples=300, seed=7)
    # THEN V never rises above its start and no trajectory leaves its travel ball
    assert result.non_finite == 0
    assert result.v_failures == 0
    assert result.radius_failures == 0
    assert result.worst_v_ratio <= 1.0 + tset.V_RISE_TOL
    assert result.worst_distance_ratio <= 1.0 + tset.RADIUS_TOL


def test_the_validator_catches_a_too_large_level():
    # GIVEN the paper set with c twenty times too large (past the tilt cap: saturated)
    params = get_preset("paper")
    ts = tset.for_preset("paper")
    bad = dataclasses.replace(ts, level=20.0 * ts.level)
    # THEN the trajectory check reports V rising and trajectories leaving the ball
    result = tset.validate_model(bad, params, samples=200, seed=3)
    assert result.v_failures > 0
    assert result.radius_failures > 0


def test_the_validator_catches_a_wrong_lyapunov_matrix():
    # GIVEN the px4 set with P replaced by Q (not a Lyapunov function of the loop)
    params = get_preset("px4-v1.16")
    ts = tset.for_preset("px4-v1.16")
    bad = dataclasses.replace(ts, p_matrix=ts.q_matrix.copy())
    # THEN V is seen rising along the rollouts
    assert tset.validate_model(bad, params, samples=50, seed=3).v_failures > 0


def test_membership_outside_and_inside(case):
    _, ts = case
    anchor = np.array([3.0, -2.0, 10.0])
    hover = ts.equilibrium.copy()
    hover[0:3] = anchor
    # GIVEN the hover at the anchor: inside, V = 0
    assert ts.contains(hover, anchor)
    assert ts.value(hover, anchor) == 0.0
    # GIVEN a state whose distance from its centre exceeds the travel radius at c: outside,
    # since |p - centre| <= travel_radius_m(V) for every state (max of |G e| on V = const)
    far = hover.copy()
    if ts.hold:
        far[0] += 1.01 * ts.travel_radius_m(ts.level)
    else:
        # the rest point is p - G e: a velocity whose stopping travel exceeds the radius
        v = 1.0
        while np.linalg.norm(ts.centre_m(_moving(hover, v), anchor) - anchor) <= (
            ts.travel_radius_m(ts.level)
        ):
            v *= 1.5
        far = _moving(hover, v)
    assert np.linalg.norm(ts.centre_m(far, anchor) - far[0:3]) > ts.travel_radius_m(ts.level)
    assert not ts.contains(far, anchor)
    # AND a fast state is outside
    assert not ts.contains(_moving(hover, 5.0), anchor)


def _moving(x, speed_mps):
    y = x.copy()
    y[3] = speed_mps
    y[19] = speed_mps  # filtered velocity caught up
    return y


def test_value_is_invariant_under_yaw_and_translation(case):
    # GIVEN a state in the set and the same state rotated about the anchor by 1.1 rad and
    # moved with its anchor: V is the same (module doc, "Invariances")
    _, ts = case
    rng = np.random.default_rng(4)
    e = tset.sample_errors(ts, [0.5 * ts.level], rng)[0]
    a1, a2 = np.array([1.0, 2.0, 3.0]), np.array([-7.0, 4.0, 9.0])
    x1 = tset.state_from_error(ts, e, a1, 0.3)
    x2 = tset.state_from_error(ts, e, a2, 1.4)
    assert math.isclose(ts.value(x1, a1), 0.5 * ts.level, rel_tol=1e-12)
    assert math.isclose(ts.value(x2, a2), ts.value(x1, a1), rel_tol=1e-12)


def test_packed_form_matches(case):
    _, ts = case
    rng = np.random.default_rng(9)
    pk = ts.packed()
    assert pk[tset.PK_N] == ts.n
    for e in tset.sample_errors(ts, ts.level * rng.uniform(0, 1, 20), rng):
        anchor = rng.uniform(-5.0, 5.0, 3)
        x = tset.state_from_error(ts, e, anchor, rng.uniform(-3.0, 3.0))
        centre = np.empty(3)
        v = tset.packed_value(x, anchor, pk, centre)
        assert math.isclose(v, ts.value(x, anchor), rel_tol=1e-12, abs_tol=1e-15)
        assert np.allclose(centre, ts.centre_m(x, anchor), rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("name", PRESETS)
def test_shim_closed_loop_stays_in_the_travel_ball(name):
    # GIVEN states sampled in the set, flown in the matching shim pairing (exact estimate)
    # under the backup (a hold at the anchor; the paper's zero velocity)
    from sitl_shim.harness.terminal_set_check import check

    result = check(name, samples=12, seed=5)
    # THEN the true position never leaves the travel ball
    assert result.failures == 0
    assert result.worst_distance_ratio <= 1.0
