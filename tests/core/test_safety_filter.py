"""Safety filter: h, h_b, h_T^Ω (eq. 9), λ (eqs. 22-23), the commit check, config, records.

The properties of the filter run once per model preset (``PRESET_NAMES``: every preset, so
presets added later are covered), each with its recommended horizon; scenes whose outcome
depends on how far the preset needs to stop are placed by its stopping distance.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core import _filter_kernels as fk
from companion.core.decision import Decision, Reason
from companion.core.filter_config import FIELD_SPECS, FilterConfig
from companion.core.integral_tube import (
    anti_windup_bounds_mps2,
    integral_sensitivity_per_axis,
)
from companion.core.model import PredictionModel
from companion.core.params import PRESETS, get_preset
from companion.core.safety_filter import CloudSnapshot, Command, SafetyFilter, VehicleState
from companion.core.spatial_index import PointIndex
from tests.core import _worlds
from tests.core._reference_model import ReferenceModel

PAPER = get_preset("paper")
MODEL = PredictionModel(PAPER)
RADIUS = PAPER.airframe.vehicle_radius_m
CFG = FilterConfig(horizon_s=2.0)
CFG_PX4 = FilterConfig()  # the px4 preset's recommended horizon
PRESET_NAMES = sorted(PRESETS)


def make_filter(cfg: FilterConfig = CFG) -> SafetyFilter:
    return SafetyFilter(cfg, PAPER)


# The estimator tube off: for tests of the barrier's and the commit rule's geometry, which the
# tube would shift (test_the_estimator_tube_grows_the_hover_barrier covers the tube).
EXACT_ESTIMATE = FilterConfig(
    estimate_position_error_m=0.0,
    estimate_position_drift_mps=0.0,
    estimate_position_error_max_m=0.0,
    estimate_velocity_bias_mps=0.0,
    integral_fallback_bound_mps2=0.0,  # the steady prior is PX4's integral at hover
)


def preset_rig(name: str, cfg: FilterConfig | None = None):
    """(filter with cfg or the preset's recommended horizon, its model) for a preset."""
    params = get_preset(name)
    return SafetyFilter(cfg or FilterConfig(), params), PredictionModel(params)


def stop_distance_m(name: str, speed_mps: float) -> float:
    """The preset's stopping distance from level flight at speed_mps (the backup)."""
    return PredictionModel(get_preset(name)).stopping_distance_m(speed_mps)


def _steady_integral(model: PredictionModel, x: np.ndarray) -> np.ndarray:
    """PX4's integral in steady flight at x's velocity (drag/mass x v; 0 without a PX4 loop)."""
    if model.params.loop != "px4":
        return np.zeros(3)
    c = model.params.airframe.drag_coeff_kgps / model.params.airframe.mass_kg
    return np.array([c * x[3], c * x[4], 0.0])


def wall_cloud(distance_m: float) -> CloudSnapshot:
    return CloudSnapshot(0.0, PointIndex.build(_worlds.wall(distance_m).points(0.05)))


def brute_barrier(
    traj, dt_s, pts, clear_radius, stop_speed, hb_time, coast_s, tube=(0.0,) * 6, k_vel=0,
    int_bound=0.0, int_g=None, int_bound_z=0.0, int_gz=None,
):  # fmt: skip
    """The definition of the tightened h_T^Ω, by querying every sample against every point;
    the estimator tube (rho0, rate, rho_max, beta, window, age): min(rho0 + rate w, rho_max)
    with w = age (+ the held time after k_vel steps, at most window) plus beta x the
    velocity-controlled time up to the sample, plus the integral tube int_bound x int_g[k] +
    int_bound_z x int_gz[k], grows every sample k."""
    rho0, rate, rho_max, beta, window, age = tube
    n = traj.shape[0] - 1
    speeds = np.linalg.norm(traj[:, 3:6], axis=1)
    d = np.concatenate(
        [
            np.sqrt(((chunk[:, None, 0:3] - pts[None, :, :]) ** 2).sum(axis=2)).min(axis=1)
            for chunk in np.array_split(traj, max(1, len(traj) // 64))
        ]
    )
    vmax = np.maximum(
        speeds, np.maximum(np.r_[speeds[0], speeds[:-1]], np.r_[speeds[1:], speeds[-1]])
    )
    c = clear_radius + 0.5 * dt_s * vmax
    k = np.arange(n + 1)
    w = age + np.minimum(np.maximum(k - k_vel, 0) * dt_s, window)
    c += np.minimum(rho0 + rate * w, rho_max) + beta * dt_s * np.minimum(k, k_vel)
    if int_g is not None:
        c += int_bound * np.asarray(int_g)[: n + 1]
    if int_gz is not None:
        c += int_bound_z * np.asarray(int_gz)[: n + 1]
    c[n] += coast_s * speeds[n]
    h_min = float((d - c).min())
    h_b = (stop_speed - speeds[n]) * hb_time
    return min(h_min, h_b), h_min, h_b


# ---------------------------------------------------------------------------- h_T^Ω


@settings(max_examples=60, deadline=None)
@given(
    st.integers(0, 2**31 - 1),
    st.integers(1, 300),
    st.floats(0.0, 8.0),
    st.floats(0.0, 3.0),
    st.one_of(st.none(), st.integers(1, 60)),
    st.tuples(
        st.floats(0.0, 0.3),
        st.floats(0.0, 1.0),
        st.floats(0.0, 1.5),
        st.floats(0.0, 1.0),
        st.floats(0.0, 2.0),
        st.floats(0.0, 1.0),
    ),
    st.integers(0, 70),
    st.floats(0.0, 2.0),
)
def test_pruned_barrier_equals_brute_force(
    seed, n_points, speed, coast_s, stop_at, tube, k_vel, int_bound
):
    # GIVEN a random cloud and a random smooth trajectory (positions and velocities)
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-3.0, 3.0, size=(n_points, 3))
    n = 60
    dt = 0.02
    traj = np.zeros((n + 1, 22))
    vel = rng.normal(size=3)
    vel *= speed / max(np.linalg.norm(vel), 1e-9)
    pos = rng.uniform(-1.0, 1.0, size=3)
    for k in range(n + 1):
        traj[k, 0:3] = pos
        traj[k, 3:6] = vel
        pos = pos + vel * dt
        vel = 0.93 * vel + rng.normal(scale=0.2, size=3)
    if stop_at is not None:
        traj[stop_at:, 0:3] = traj[stop_at, 0:3]  # a stationary tail
        traj[stop_at:, 3:6] = 0.0
    tree = PointIndex.build(pts).tree
    ck = np.zeros(n + 1)
    box = np.zeros(6)
    # WHEN the kernel evaluates it (with pruning) and the definition is evaluated directly
    # (the integral tube: a random per-sample g, as integral_tube's, rising to ~0.4 m/(m/s^2))
    # and a vertical g_z and half-width beside the horizontal ones)
    int_g = np.maximum.accumulate(rng.uniform(0.0, 0.4, size=n + 1) * np.linspace(0, 1, n + 1))
    int_gz = np.maximum.accumulate(rng.uniform(0.0, 0.1, size=n + 1))
    int_bound_z = 2.0 * int_bound + 0.1
    ref = brute_barrier(
        traj, dt, pts, 0.45, 0.3, 10.0, coast_s, tube, k_vel, int_bound, int_g, int_bound_z,
        int_gz,
    )  # fmt: skip
    tube = np.concatenate([tube, [int_bound, int_bound_z, 9 + n + 1], int_g, int_gz])
    assert (fk.TUBE_INT_BOUND, fk.TUBE_INT_BOUND_Z, fk.TUBE_INT_GZ_AT, fk.TUBE_INT_G) == (
        6, 7, 8, 9,
    )  # fmt: skip
    for tail_box_m in (0.0, 0.01):
        h_t, h_min, h_b, _, queries = fk.trajectory_barrier(
            traj, n, dt, tree, 0.45, 0.3, 10.0, coast_s, tube, k_vel, tail_box_m, 1e3, ck, box
        )
        # THEN they agree exactly (to rounding) without a tail box; with one, the result is
        # never above the definition and at most the box diagonal below it
        assert h_min <= ref[1] + 1e-12
        assert h_min >= ref[1] - tail_box_m - 1e-12
        assert h_b == pytest.approx(ref[2], abs=1e-12)
        assert h_t == pytest.approx(min(h_min, h_b), abs=1e-15)
        if tail_box_m == 0.0:
            assert h_t == pytest.approx(ref[0], abs=1e-12)
        # and pruning never costs more than querying every sample, one box per chunk of 8
        # and the tail box (the old bound n + 3 was beaten by a hypothesis example: one point,
        # a jittery slow trajectory, where most chunk boxes fail to prune)
        assert queries <= (n + 1) + (n + 8) // 8 + 1


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_hover_in_front_of_a_wall_h_equals_distance_minus_radius_and_margin(name):
    # GIVEN the vehicle hovering 1.0 m from a wall (its closest point straight ahead), the
    # estimate exact
    filt, model = preset_rig(name, EXACT_ESTIMATE)
    radius = model.params.airframe.vehicle_radius_m
    x = model.hover_state(np.zeros(3))
    d = filt.step(VehicleState(0.0, x), wall_cloud(1.0), Command(0.0, (0.0, 0.0, 0.0)), 0.0)
    # THEN h = 1.0 - (radius + hard margin), and h_T^Ω is that too (the backup holds still),
    # h_b = stop_speed * stop_barrier_time (at rest), and λ follows eq. (23)
    expected_h = 1.0 - (radius + filt.config.hard_margin_m)
    assert d.h_now_m == pytest.approx(expected_h, abs=1e-9)
    assert d.h_T_m == pytest.approx(expected_h, abs=1e-6)
    assert d.h_b == pytest.approx(
        filt.config.stop_speed_mps * filt.config.stop_barrier_time_s, abs=1e-6
    )
    assert d.lambda_ == pytest.approx(1.0 - math.exp(-3.0 * d.h_T_m / filt.config.margin_gap_m))
    np.testing.assert_allclose(d.nearest_point, (1.0, 0.0, 0.0), atol=1e-12)
    assert d.nearest_distance_m == pytest.approx(1.0)


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_the_estimator_tube_grows_the_hover_barrier(name):
    # GIVEN the vehicle hovering 1.0 m from a wall, a fresh cloud, and an estimator tube (the
    # preset's, or the px4-sih figures where the preset assumes an exact estimate)
    bounds = dict(
        estimate_position_error_m=0.05,
        estimate_position_drift_mps=0.25,
        estimate_position_error_max_m=1.1,
        estimate_velocity_bias_mps=0.5,
        estimate_window_s=0.3,
    )
    exact = get_preset(name).estimate_error.position_error_max_m == 0.0
    no_int = FilterConfig(integral_fallback_bound_mps2=0.0)  # test_the_integral_tube_...
    filt, model = preset_rig(name, no_int.replace(**bounds) if exact else no_int)
    e = filt.estimate_error
    radius = model.params.airframe.vehicle_radius_m
    x = model.hover_state(np.zeros(3))
    # WHEN the filter steps with no command (h_T^Ω is the backup's from now)
    d = filt.step(VehicleState(0.0, x), wall_cloud(1.0), Command(0.0, (0.0, 0.0, 0.0)), 0.0)
    # THEN h(x0) is the exact geometry, and h_T^Ω is it less the tube's largest growth along
    # the backup: the position error's change over the cloud's age (0) plus, while velocity-
    # controlled, beta x that time. A hold begins after the link latency and its window runs
    # on for window_s; a zero-velocity backup is velocity-controlled for all of T.
    h_exact = 1.0 - (radius + filt.config.hard_margin_m)
    assert d.h_now_m == pytest.approx(h_exact, abs=1e-9)
    if model.params.backup == "position_hold":
        t_vel, window = filt.latency_steps * filt.dt_s, e.window_s
    else:
        t_vel, window = (filt.latency_steps + filt.n_backup) * filt.dt_s, 0.0
    rho = min(e.position_error_m + e.position_drift_mps * window, e.position_error_max_m)
    assert d.h_T_m == pytest.approx(h_exact - rho - e.velocity_bias_mps * t_vel, abs=1e-6)


def test_the_integral_tube_grows_the_hover_barrier():
    # GIVEN px4-v1.16 hovering 12 m from a wall, the estimate exact, PX4's integral observed
    # with a fresh stream's interval (0.1 m/s^2), a stale one's (0.6), or not at all
    params = get_preset("px4-v1.16")
    filt = SafetyFilter(EXACT_ESTIMATE.replace(integral_fallback_bound_mps2=None), params)
    x = PredictionModel(params).hover_state(np.zeros(3))
    rows = filt.latency_steps + filt.commit_steps + filt.n_backup + 1
    g_xy, g_z = integral_sensitivity_per_axis(
        params, filt.dt_s, rows - 1, filt.latency_steps + filt.commit_steps
    )
    end = filt.n_backup + 1
    clear_m = params.airframe.vehicle_radius_m + filt.config.hard_margin_m
    h_exact = 2.5 - clear_m  # below h_b (stop speed x stop barrier time, at rest)
    stop = Command(0.0, (0.0, 0.0, 0.0))
    for bound in (0.0, 0.1, 0.6):
        d = filt.step(VehicleState(0.0, x, np.zeros(3), bound), wall_cloud(2.5), stop, 0.0)
        # THEN h_T^Ω is the geometry less bound x (g_xy + g_z) at the backup's end (the hold
        # stands still, and g only grows)
        assert d.h_T_m == pytest.approx(h_exact - bound * (g_xy[end] + g_z[end]), abs=1e-6)
    # and per axis (a dead-reckoned interval: tight horizontally, wide vertically) each
    # half-width takes its own g: b_xy g_xy + b_z g_z
    state = VehicleState(0.0, x, np.zeros(3), 1.5, (0.1, 0.2, 1.5))
    d = filt.step(state, wall_cloud(2.5), stop, 0.0)
    assert d.h_T_m == pytest.approx(h_exact - 0.2 * g_xy[end] - 1.5 * g_z[end], abs=1e-6)
    assert g_z[end] < 0.3 * g_xy[end]  # the vertical loop is the stiffer: b_z costs less
    # and without an interval the fallback is PX4's anti-windup bounds (g tan 45 deg and g
    # at rest): a tube of metres, finite
    h_exact = 12.0 - clear_m
    cloud = wall_cloud(12.0)
    d = filt.step(VehicleState(0.0, x), cloud, stop, 0.0)
    fb_xy, fb_z = anti_windup_bounds_mps2(params)
    tube = fb_xy * g_xy[end] + fb_z * g_z[end]
    assert d.h_T_m == pytest.approx(h_exact - tube, abs=1e-6)
    assert 5.0 < h_exact - d.h_T_m < 10.0
    # and an interval that says "unknown" (inf) is the fallback too
    d_inf = filt.step(VehicleState(0.0, x, np.zeros(3), math.inf), cloud, stop, 0.0)
    assert d_inf.h_T_m == pytest.approx(d.h_T_m, abs=1e-9)


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_h_b_is_negative_when_the_horizon_is_too_short_to_stop(name):
    # GIVEN a horizon far too short to stop from 5 m/s, in free space
    filt, model = preset_rig(name, FilterConfig(horizon_s=0.3))
    x = model.hover_state(np.zeros(3))
    x[3] = 5.0
    d = filt.step(VehicleState(0.0, x), wall_cloud(80.0), Command(0.0, (5.0, 0.0, 0.0)), 0.0)
    # THEN the end-set term fails, h_T^Ω <= 0, λ = 0 and the backup (v_b = 0) is sent
    assert d.h_b < 0.0
    assert d.h_T_m == d.h_b
    assert d.lambda_ == 0.0
    np.testing.assert_array_equal(d.v_safe, (0.0, 0.0, 0.0))
    assert d.reason in (Reason.BACKUP_BARRIER, Reason.BACKUP_COMMIT_ZERO)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_default_horizon_stops_each_preset_from_max_speed(name):
    # GIVEN a preset and the default (preset-recommended) horizon
    params = get_preset(name)
    cfg = FilterConfig()
    horizon = cfg.resolved_horizon_s(params)
    model = PredictionModel(params)
    x = model.hover_state(np.zeros(3))
    x[3] = cfg.max_speed_mps
    # WHEN the backup runs from max speed for the horizon
    traj = model.rollout(x, np.zeros(4), 0.0, horizon, cfg.dt_s)
    # THEN it has stopped (h_b >= 0 at T)
    assert np.linalg.norm(traj[-1, 3:6]) < cfg.stop_speed_mps
    # and the filter agrees in free space: h_T^Ω > 0 at max speed
    filt = SafetyFilter(cfg, params)
    d = filt.step(VehicleState(0.0, x), wall_cloud(200.0), Command(0.0, (5.0, 0.0, 0.0)), 0.0)
    assert d.h_b > 0.0
    assert d.h_T_m > 0.0


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_blend_follows_eqs_22_23_whenever_the_candidate_is_committed(name):
    # GIVEN the vehicle at 3 m/s towards a wall, at a range of distances from inside the
    # soft margin to about twice where the backup from 3 m/s reaches the hard margin
    filt, model = preset_rig(name)
    radius = model.params.airframe.vehicle_radius_m
    reach_m = radius + filt.config.hard_margin_m + stop_distance_m(name, 3.0)
    seen = set()
    for dist in np.linspace(0.8, 2.3 * reach_m, 33):
        filt.reset()
        x = model.hover_state(np.zeros(3))
        x[3] = 3.0
        # PX4's integral observed at its steady value (no integral tube: see the test of it)
        state = VehicleState(0.0, x, _steady_integral(model, x), 0.0)
        d = filt.step(state, wall_cloud(dist), Command(0.0, (4.0, 1.0, 0.0)), 0.0)
        seen.add(d.commit)
        lam = 0.0 if d.h_T_m <= 0 else 1.0 - math.exp(-3.0 * d.h_T_m / filt.config.margin_gap_m)
        # THEN λ is eq. (23) of h_T^Ω
        assert d.lambda_ == pytest.approx(lam, abs=1e-12)
        if d.commit == "candidate":
            # and v_safe is eq. (22)
            np.testing.assert_allclose(d.v_safe, lam * d.v_perf + (1 - lam) * d.v_b, atol=1e-12)
            assert d.yaw_rate_safe == pytest.approx(lam * d.yaw_rate_des)
            assert d.h_commit_m >= 0.0
        elif d.commit == "v_b":
            np.testing.assert_array_equal(d.v_safe, d.v_b)
            assert d.reason is Reason.BACKUP_COMMIT
        else:
            np.testing.assert_array_equal(d.v_safe, (0.0, 0.0, 0.0))
            assert d.reason is Reason.BACKUP_COMMIT_ZERO
    # the scan crosses from "pass" through blending to the commit fallback
    assert "candidate" in seen
    assert seen & {"v_b", "zero"}


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_commit_check_equals_a_python_rollout_of_the_plan(name):
    # GIVEN a decision whose candidate was committed (the wall 1.2 m beyond the stop from
    # the current 2 m/s and beyond the estimator tube's largest growth)
    filt, model = preset_rig(name)
    e = filt.estimate_error
    radius = model.params.airframe.vehicle_radius_m
    cfg = filt.config
    x = model.hover_state(np.zeros(3))
    x[3] = 2.0
    # PX4's integral observed at the steady prior to +-0.3 m/s^2: the integral tube
    # 0.3 g(t_k) (integral_tube; 0 for the cascade loops) grows every sample too
    c = model.params.airframe.drag_coeff_kgps / model.params.airframe.mass_kg
    prior = [c * x[3], c * x[4], 0.0] if model.params.loop == "px4" else [0.0, 0.0, 0.0]
    int_bound = 0.3
    rows = filt.latency_steps + filt.commit_steps + filt.n_backup + 1
    g_xy, g_z = integral_sensitivity_per_axis(
        model.params, cfg.dt_s, rows - 1, filt.latency_steps + filt.commit_steps
    )
    int_g = g_xy + g_z  # one bound on every axis
    tube_m = e.position_error_max_m + e.velocity_bias_mps * filt.n_backup * filt.dt_s
    tube_m += int_bound * int_g.max()
    cloud = wall_cloud(radius + cfg.hard_margin_m + stop_distance_m(name, 2.0) + 1.2 + tube_m)
    state = VehicleState(0.0, x, prior, int_bound)
    d = filt.step(state, cloud, Command(0.0, (3.0, 0.5, 0.0)), 0.0)
    assert d.commit == "candidate"
    # WHEN the plan (previous command = zero for the latency, candidate for one period, then
    # the backup for T) is rolled out step by step in Python and h_T^Ω evaluated by brute force
    # (the reference formulation, tests/core/_reference_model.py; PX4's integral starts at
    # the filter's steady-state prior, drag / mass x velocity, its derivative filter at rest)
    ref = ReferenceModel(model.params)
    xs = [*x.tolist(), *prior, *x[3:6].tolist()]
    traj = [xs]
    backup = None
    n_total = filt.latency_steps + filt.commit_steps + filt.n_backup
    for k in range(n_total):
        in_hold = filt.latency_steps <= k < filt.latency_steps + filt.commit_steps
        if k < filt.latency_steps:
            sp = [0.0] * 8
        elif in_hold:
            sp = [*d.command, 0.0, 0.0, 0.0, 0.0]
        elif backup is None:  # the backup begins here: zero velocity, or a hold of this point
            hold = model.params.backup == "position_hold"
            backup = [0.0, 0.0, 0.0, 0.0, *xs[0:3], 1.0] if hold else [0.0] * 8
            sp = backup
        else:
            sp = backup
        xs = ref.rk4(xs, sp, cfg.dt_s)
        traj.append(xs)
    e = filt.estimate_error  # the tube: velocity-controlled until the backup, if it holds
    k_vel = filt.latency_steps + filt.commit_steps
    if model.params.backup != "position_hold":
        k_vel = n_total
    tube = (
        e.position_error_m, e.position_drift_mps, e.position_error_max_m, e.velocity_bias_mps,
        e.window_s, 0.0,
    )  # fmt: skip
    ref_h = brute_barrier(
        np.array(traj), cfg.dt_s, cloud.index.points, radius + cfg.hard_margin_m,
        cfg.stop_speed_mps, cfg.stop_barrier_time_s, filt.coast_time_s, tube, k_vel,
        int_bound, int_g,
    )  # fmt: skip
    # THEN the filter's h_commit is that value (to the formulations' rounding)
    assert d.h_commit_m == pytest.approx(ref_h[0], abs=1e-7)
    # and the integral tube is in it: without, the samples' minimum would be higher
    ref_no_int = brute_barrier(
        np.array(traj), cfg.dt_s, cloud.index.points, radius + cfg.hard_margin_m,
        cfg.stop_speed_mps, cfg.stop_barrier_time_s, filt.coast_time_s, tube, k_vel,
    )  # fmt: skip
    if model.params.loop == "px4":
        assert ref_no_int[1] > ref_h[1] + 0.1 * int_bound * int_g.max()


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_in_flight_command_is_part_of_the_next_plan(name):
    # GIVEN two filters in the same state; one has just sent a fast command towards the wall
    (a, model), (b, _) = preset_rig(name), preset_rig(name)
    x = model.hover_state(np.zeros(3))
    cloud = wall_cloud(1.2)
    b.note_sent((5.0, 0.0, 0.0, 0.0))
    # WHEN both filter the same command
    da = a.step(VehicleState(0.0, x), cloud, Command(0.0, (0.0, 0.0, 0.0)), 0.0)
    db = b.step(VehicleState(0.0, x), cloud, Command(0.0, (0.0, 0.0, 0.0)), 0.0)
    # THEN the one with the fast command still in flight sees less margin
    assert db.h_T_m < da.h_T_m
    with pytest.raises(ValueError, match="command"):
        b.note_sent((math.nan, 0.0, 0.0, 0.0))


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_kernels_run_without_jit_and_agree(name):
    # GIVEN one filter step computed with numba and the same in plain Python
    script = (
        "import numpy as np, json\n"
        "from companion.core.filter_config import FilterConfig\n"
        "from companion.core.params import get_preset\n"
        "from companion.core.model import PredictionModel\n"
        "from companion.core.safety_filter import *\n"
        "from companion.core.spatial_index import PointIndex\n"
        "from tests.core import _worlds\n"
        f"p = get_preset({name!r}); m = PredictionModel(p)\n"
        "f = SafetyFilter(FilterConfig(horizon_s=0.5), p)\n"
        "x = m.hover_state(np.zeros(3)); x[3] = 2.0\n"
        "c = CloudSnapshot(0.0, PointIndex.build(_worlds.corner(1.2).points(0.1)))\n"
        "d = f.step(VehicleState(0.0, x), c, Command(0.0, (3.0, 2.0, 0.0)), 0.0)\n"
        "print(json.dumps([*d.v_safe, *d.v_perf, d.h_T_m, d.h_commit_m, d.lambda_]))\n"
    )
    out = {}
    for jit in ("0", "1"):
        env = dict(os.environ, NUMBA_DISABLE_JIT=jit)
        res = subprocess.run(
            [sys.executable, "-c", script], capture_output=True, text=True, env=env,
            cwd=os.path.dirname(os.path.dirname(os.path.dirname(__file__))), check=True,
        )  # fmt: skip
        out[jit] = json.loads(res.stdout.strip().splitlines()[-1])
    # THEN they agree
    np.testing.assert_allclose(out["0"], out["1"], atol=1e-9)


# ---------------------------------------------------------------------------- config


def test_config_defaults_validate_and_resolve_the_preset_horizon():
    cfg = FilterConfig().validate()
    assert cfg.horizon_s is None
    assert cfg.resolved_horizon_s(PAPER) == PAPER.recommended_horizon_s
    assert FilterConfig(horizon_s=1.5).resolved_horizon_s(PAPER) == 1.5
    assert set(FIELD_SPECS) <= {f for f in FilterConfig.__dataclass_fields__}


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("hard_margin_m", -0.1),
        ("soft_margin_m", math.nan),
        ("dt_s", 0.0),
        ("max_speed_mps", math.inf),
        ("max_directions", 0),
        ("max_directions", 2.5),
        ("horizon_s", 100.0),
        ("cloud_max_age_s", "soon"),
    ],
)
def test_config_out_of_range_names_key_value_and_range(key, value):
    with pytest.raises(ValueError, match=key) as err:
        FilterConfig.from_mapping({key: value})
    assert repr(value) in str(err.value) or str(value) in str(err.value)


def test_config_relations_and_unknown_keys():
    with pytest.raises(ValueError, match="soft_margin_m"):
        FilterConfig(hard_margin_m=0.5, soft_margin_m=0.4).validate()
    with pytest.raises(ValueError, match="cloud_stale_soft_s"):
        FilterConfig(cloud_stale_soft_s=2.0, cloud_max_age_s=1.0).validate()
    with pytest.raises(ValueError, match="unknown filter key"):
        FilterConfig.from_mapping({"hard_margn_m": 0.2})
    with pytest.raises(ValueError, match="model_preset"):
        FilterConfig(model_preset="nope").validate()
    cfg = FilterConfig.from_mapping({"hard_margin_m": 0.3, "soft_margin_m": 1, "horizon_s": None})
    assert cfg.soft_margin_m == 1.0
    assert cfg.replace(band_m=0.5).band_m == 0.5


# ---------------------------------------------------------------------------- records


def test_decision_record_is_compact_json_and_intervening_is_right():
    filt = make_filter()
    x = MODEL.hover_state(np.zeros(3))
    free = filt.step(VehicleState(0.0, x), wall_cloud(50.0), Command(0.0, (1.0, 0.0, 0.0)), 0.0)
    assert free.reason is Reason.PASS
    assert not free.intervening
    near = filt.step(VehicleState(0.0, x), wall_cloud(0.6), Command(0.0, (1.0, 0.0, 0.0)), 0.0)
    assert near.intervening
    rec = near.to_record()
    text = json.dumps(rec)
    assert json.loads(text)["reason"] == near.reason.value
    assert set(rec) >= {"t", "reason", "v_des", "v_safe", "lam", "hT", "near", "commit"}
    missed = Decision.backup(1.0, Reason.DEADLINE_MISSED, (1.0, 2.0, 3.0))
    assert missed.intervening
    assert missed.is_failsafe
    np.testing.assert_array_equal(missed.command, np.zeros(4))
    json.dumps(missed.to_record())


def test_bench_filter_runs_and_reports_every_size():
    from companion.core._bench import bench_filter, lidar_room_cloud

    pts = lidar_room_cloud(2000)
    assert pts.shape == (2000, 3)
    assert np.all(np.isfinite(pts))
    r = bench_filter(sizes=(500, 2000), repeats=4)
    assert r["horizon_s"] == 2.0
    assert r["dt_s"] == 0.01
    assert [row["points"] for row in r["sizes"]] == [500, 2000]
    for row in r["sizes"]:
        assert {"step_p50_us", "step_p99_us", "build_ms"} <= set(row)


def test_vehicle_state_from_kinematics_hovers_and_validates_shape():
    st = VehicleState.from_kinematics(1.5, (1.0, 2.0, 3.0), (0.5, 0.0, 0.0), model_params=PAPER)
    assert st.stamp_s == 1.5
    np.testing.assert_array_equal(st.position_m, (1.0, 2.0, 3.0))
    np.testing.assert_array_equal(st.velocity_mps, (0.5, 0.0, 0.0))
    np.testing.assert_allclose(st.x[12:16], MODEL.hover_state(np.zeros(3))[12:16])
    with pytest.raises(ValueError, match="shape"):
        VehicleState(0.0, np.zeros(15))
    with pytest.raises(ValueError, match="v_des"):
        Command(0.0, (1.0, 2.0))


def _plan_h(filt: SafetyFilter, x: np.ndarray, cloud: CloudSnapshot, cmd4) -> float:
    """h_T^Ω of the plan "zero in flight for the latency, cmd4 for one period, then backup"."""
    ws = filt._ws
    cfg = filt.config
    x_model = PredictionModel(filt.model_params).model_state(x)
    h, *_ = fk.plan_barrier(
        x_model, np.zeros(4), filt.latency_steps, np.asarray(cmd4, dtype=float),
        filt.commit_steps, filt._p, filt.dt_s, filt.n_backup, np.zeros(4), ws["tube"],
        ws["traj"], cloud.index.tree, RADIUS + cfg.hard_margin_m, cfg.stop_speed_mps,
        cfg.stop_barrier_time_s, filt.coast_time_s, cfg.tail_box_m, 1e3, ws["ck"], ws["box"],
    )  # fmt: skip
    return float(h)


@pytest.mark.parametrize(
    ("preset", "wall_m", "speed"),
    [("paper", 0.5, 0.2), ("paper", 0.55, 0.5), ("paper", 0.6, 1.0), ("px4", 0.55, 0.3),
     ("px4", 0.6, 0.1), ("paper", 0.55, 3.0)],
)  # fmt: skip
def test_when_no_plan_passes_the_least_unsafe_is_sent(preset, wall_m, speed):
    # GIVEN the vehicle too fast too close to a wall (inside the soft margin, so v_b pushes
    # out): no plan can keep the hard margin
    params = get_preset(preset)
    filt = SafetyFilter(FilterConfig(horizon_s=2.0) if preset == "paper" else CFG_PX4, params)
    x = PredictionModel(params).hover_state(np.zeros(3))
    x[3] = speed
    cloud = wall_cloud(wall_m)
    # WHEN the filter decides
    d = filt.step(VehicleState(0.0, x), cloud, Command(0.0, (speed, 0.0, 0.0)), 0.0)
    # THEN it says no plan passed and sends the least unsafe: v_b if its plan's h beats
    # zero's by more than the tolerance and keeps the body off the wall (h > -hard margin),
    # else zero
    assert d.least_unsafe
    assert d.h_commit_m < 0.0
    assert d.v_b[0] < 0.0  # v_b pushes away from the wall
    hard = filt.config.hard_margin_m
    h_zero = _plan_h(filt, x, cloud, np.zeros(4))
    h_vb = _plan_h(filt, x, cloud, [*d.v_b, 0.0])
    v_b_wins = h_vb > max(h_zero + fk.LEAST_UNSAFE_TOL_M, -hard)
    assert d.commit == ("v_b" if v_b_wins else "zero")
    assert d.h_commit_m == pytest.approx(h_vb if v_b_wins else h_zero, abs=1e-9)
    if d.commit == "v_b":
        np.testing.assert_array_equal(d.v_safe, d.v_b)
        assert d.reason is Reason.BACKUP_COMMIT
    else:
        np.testing.assert_array_equal(d.v_safe, (0.0, 0.0, 0.0))
        assert d.reason is Reason.BACKUP_COMMIT_ZERO
    assert d.to_record()["least_unsafe"] is True


def test_least_unsafe_prefers_the_push_out_when_it_keeps_the_body_off():
    # GIVEN 0.2 m/s towards a wall 0.5 m ahead (clearance 0.25 m, inside the soft margin):
    # every plan enters the hard margin but none touches the wall
    filt = make_filter()
    x = MODEL.hover_state(np.zeros(3))
    x[3] = 0.2
    d = filt.step(VehicleState(0.0, x), wall_cloud(0.5), Command(0.0, (0.2, 0.0, 0.0)), 0.0)
    # THEN no plan passes, v_b's push away from the wall is the least unsafe and is sent
    assert d.least_unsafe
    assert d.commit == "v_b"
    assert d.v_safe[0] < 0.0
    assert -CFG.hard_margin_m < d.h_commit_m < 0.0


def test_least_unsafe_sends_zero_when_every_plan_hits():
    # GIVEN the px4 preset creeping at 0.5 m/s with the wall 0.6 m ahead: every plan's
    # rollout reaches the wall, where h saturates and ranking plans means nothing
    params = get_preset("px4")
    filt = SafetyFilter(CFG_PX4, params)
    x = PredictionModel(params).hover_state(np.zeros(3))
    x[3] = 0.5
    d = filt.step(VehicleState(0.0, x), wall_cloud(0.6), Command(0.0, (0.5, 0.0, 0.0)), 0.0)
    # THEN the paper's backup, zero, is sent
    assert d.least_unsafe
    assert d.h_commit_m <= -CFG_PX4.hard_margin_m
    assert d.commit == "zero"
    np.testing.assert_array_equal(d.v_safe, (0.0, 0.0, 0.0))


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_a_failing_blend_with_a_passing_zero_plan_is_not_least_unsafe(name):
    # GIVEN a fine scan towards a wall across the distance where the blend starts failing:
    # from where h_T^Ω of the backup from 3 m/s is 0 (h_T^Ω moves 1:1 with a wall straight
    # ahead, so one step at the level-flight stopping distance locates it), 15 cm on
    filt, model = preset_rig(name)
    radius = model.params.airframe.vehicle_radius_m
    x = model.hover_state(np.zeros(3))
    x[3] = 3.0
    probe_m = radius + filt.config.hard_margin_m + stop_distance_m(name, 3.0)
    go = Command(0.0, (5.0, 0.0, 0.0))
    wall_h0_m = probe_m - filt.step(VehicleState(0.0, x), wall_cloud(probe_m), go, 0.0).h_T_m
    seen = 0
    for dist in np.linspace(wall_h0_m - 0.01, wall_h0_m + 0.14, 31):
        filt.reset()
        d = filt.step(VehicleState(0.0, x), wall_cloud(dist), go, 0.0)
        if d.commit in ("v_b", "zero") and d.h_T_m >= 0.0:
            # THEN a fallback whose plan passes is not flagged as least unsafe
            assert not d.least_unsafe
            assert d.h_commit_m >= 0.0
            seen += 1
        if d.least_unsafe:
            assert d.h_T_m < 0.0
    assert seen > 0


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_a_passing_plan_is_not_least_unsafe(name):
    # GIVEN free space THEN the candidate passes and the decision is not a fallback
    filt, model = preset_rig(name)
    x = model.hover_state(np.zeros(3))
    d = filt.step(VehicleState(0.0, x), wall_cloud(50.0), Command(0.0, (1.0, 0.0, 0.0)), 0.0)
    assert d.commit == "candidate"
    assert not d.least_unsafe
    assert "least_unsafe" not in d.to_record()


# ---------------------------------------------------------------------------- recovery


def _fly(filt: SafetyFilter, params, x, cloud, v_cmd, duration_s: float):
    """A small closed loop on the prediction model: step the filter every command period and
    fly its v_safe for one period (the cloud is re-stamped: always fresh). Returns
    (decisions, states)."""
    model = PredictionModel(params)
    n_sub = max(1, int(round(filt.config.command_period_s / filt.dt_s)))
    decisions, states = [], [x.copy()]
    t = 0.0
    for _ in range(int(round(duration_s / filt.config.command_period_s))):
        fresh = CloudSnapshot(t, cloud.index)
        d = filt.step(VehicleState(t, x), fresh, Command(t, v_cmd), t)
        cmd = np.array([*d.v_safe, d.yaw_rate_safe])
        for _ in range(n_sub):
            x = model.step(x, cmd, filt.dt_s)
        t += filt.config.command_period_s
        decisions.append(d)
        states.append(x.copy())
    return decisions, np.array(states)


@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_inside_the_hard_margin_a_command_away_is_sent_and_the_vehicle_leaves(preset):
    # GIVEN the vehicle hovering 0.15 m (clearance) from a wall, inside the 0.2 m hard margin
    params = get_preset(preset)
    filt = SafetyFilter(EXACT_ESTIMATE, params)
    x = PredictionModel(params).hover_state(np.zeros(3))
    cloud = wall_cloud(params.airframe.vehicle_radius_m + 0.15)
    # WHEN the command points away from the wall
    d = filt.step(VehicleState(0.0, x), cloud, Command(0.0, (-2.0, 0.0, 0.0)), 0.0)
    # THEN the filter recovers: the away command passes the recovery rule and is sent
    assert d.h_now_m == pytest.approx(-0.05)
    assert d.recovering
    assert not d.least_unsafe
    assert d.commit == "candidate"
    np.testing.assert_allclose(d.v_safe, (-2.0, 0.0, 0.0))
    assert d.to_record()["recovering"] is True
    # AND flown in closed loop on the model, the vehicle leaves the hard margin and keeps going
    filt.reset()
    decisions, xs = _fly(filt, params, x, cloud, (-2.0, 0.0, 0.0), 2.0)
    assert xs[-1, 0] < -0.5
    assert decisions[-1].h_now_m > 0.0
    assert not decisions[-1].recovering
    assert np.all(np.diff(xs[:, 0]) <= 1e-9)  # never towards the wall


@settings(max_examples=15, deadline=None)
@given(
    st.floats(0.02, 0.19),
    st.floats(-math.pi / 2.5, math.pi / 2.5),
    st.floats(0.1, 5.0),
    st.sampled_from(PRESET_NAMES),
)
def test_inside_the_hard_margin_a_command_into_the_wall_never_approaches(
    clearance_m, angle_rad, speed_mps, preset
):
    # GIVEN the vehicle hovering inside the hard margin of a wall
    params = get_preset(preset)
    filt = SafetyFilter(EXACT_ESTIMATE, params)
    x = PredictionModel(params).hover_state(np.zeros(3))
    cloud = wall_cloud(params.airframe.vehicle_radius_m + clearance_m)
    # WHEN the command points into the wall (up to 72 deg off its normal)
    v = speed_mps * np.array([math.cos(angle_rad), math.sin(angle_rad), 0.0])
    decisions, xs = _fly(filt, params, x, cloud, v, 0.6)
    # THEN every decision inside the hard margin recovers, and the vehicle never gets closer
    assert decisions[0].recovering
    assert decisions[0].v_safe[0] < 0.0
    for d in decisions:
        assert d.recovering == (d.h_now_m < 0.0)
    assert xs[:, 0].max() <= 1e-6
    assert min(d.h_now_m for d in decisions) >= decisions[0].h_now_m - 1e-6


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_exactly_at_the_hard_margin_the_commit_rule_is_unchanged(name):
    # GIVEN the vehicle at rest with h exactly 0 (one obstacle point at radius + hard margin),
    # the estimate exact
    filt, model = preset_rig(name, EXACT_ESTIMATE)
    radius = model.params.airframe.vehicle_radius_m
    x = model.hover_state(np.zeros(3))
    px = radius + filt.config.hard_margin_m
    cloud = CloudSnapshot(0.0, PointIndex.build(np.array([[px, 0.0, 0.0]])))
    # WHEN the command points away
    d = filt.step(VehicleState(0.0, x), cloud, Command(0.0, (-2.0, 0.0, 0.0)), 0.0)
    # THEN the discrete-time commit rule of h >= 0 applies, as before the recovery rule: the
    # moving plans' sampled bound dips below 0 and zero (h stays at 0) is sent
    assert d.h_now_m == 0.0
    assert not d.recovering
    assert d.commit == "zero"
    assert d.reason is Reason.BACKUP_COMMIT_ZERO
    np.testing.assert_array_equal(d.v_safe, (0.0, 0.0, 0.0))
    assert "recovering" not in d.to_record()
    # AND a hair inside the margin the recovery rule takes over and sends the command
    cloud_in = CloudSnapshot(0.0, PointIndex.build(np.array([[px - 1e-6, 0.0, 0.0]])))
    filt.reset()
    d_in = filt.step(VehicleState(0.0, x), cloud_in, Command(0.0, (-2.0, 0.0, 0.0)), 0.0)
    assert d_in.recovering
    assert d_in.commit == "candidate"
    np.testing.assert_allclose(d_in.v_safe, (-2.0, 0.0, 0.0))
