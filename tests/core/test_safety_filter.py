"""Safety filter: h, h_b, h_T^Ω (eq. 9), λ (eqs. 22-23), the commit check, config, records.

The properties of the filter run once per model preset (``PRESET_NAMES``: every preset, so
presets added later are covered), each with its recommended horizon; scenes whose outcome
depends on how far the preset needs to stop are placed by its stopping distance.
"""

from __future__ import annotations

import itertools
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
from companion.core import _model_kernels as mk
from companion.core.bias_tube import bias_radii, velocity_bias_blocks
from companion.core.cloud_memory import voxel_point_error_m
from companion.core.decision import Decision, Reason
from companion.core.filter_config import FIELD_SPECS, FilterConfig
from companion.core.integral_tube import (
    anti_windup_bounds_mps2,
    integral_sensitivity_per_axis,
)
from companion.core.model import PredictionModel
from companion.core.observed_space import ObservedViews
from companion.core.params import DEFAULT_PRESET, PRESETS, PX4_SIH_ESTIMATE, get_preset
from companion.core.safety_filter import (
    CloudSnapshot,
    Command,
    SafetyFilter,
    VehicleState,
)
from companion.core.spatial_index import PointIndex
from tests.core import _worlds
from tests.core._reference_model import ReferenceModel

PAPER = get_preset("paper")
MODEL = PredictionModel(PAPER)
RADIUS = PAPER.airframe.vehicle_radius_m
CFG = FilterConfig(horizon_s=2.0)
CFG_PX4 = FilterConfig()  # the px4-v1.16 preset's recommended horizon
PRESET_NAMES = sorted(PRESETS)
TAN_15 = math.tan(math.radians(15.0))  # a VLP-16's band


def make_filter(cfg: FilterConfig = CFG) -> SafetyFilter:
    return SafetyFilter(cfg, PAPER)


# The estimator tube off: for tests of the barrier's and the commit rule's geometry, which the
# tube would shift (test_the_estimator_tube_grows_the_hover_barrier covers the tube).
EXACT_ESTIMATE = FilterConfig(
    estimate_position_error_m=0.0,
    estimate_position_drift_mps=0.0,
    estimate_position_error_max_m=0.0,
    estimate_velocity_bias_mps=0.0,
    estimate_velocity_bias_z_mps=0.0,
    integral_fallback_bound_mps2=0.0,  # the steady prior is PX4's integral at hover
)


# The paper's blend and commit: eq. (22) scales the whole command, and eq. (23)'s candidate
# is the only blend judged (no graded commit).
PAPER_BLEND = FilterConfig(directional_blend=0, graded_commit=0)


def preset_rig(name: str, cfg: FilterConfig | None = None, *, exact_h: bool = False):
    """(filter with cfg or the preset's recommended horizon, its model) for a preset."""
    params = get_preset(name)
    return SafetyFilter(cfg or FilterConfig(), params, exact_h=exact_h), PredictionModel(params)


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


def sample_times(dt_or_times, n: int) -> np.ndarray:
    """t_k of n + 1 samples: k dt for a step dt, else the given times (a filter's schedule)."""
    if np.ndim(dt_or_times) == 0:
        return np.arange(n + 1) * float(dt_or_times)
    return np.asarray(dt_or_times, dtype=float)[: n + 1]


def brute_h(
    traj, dt_s, pts, clear_radius, tube=(0.0,) * 7, k_vel=0, int_bound=0.0, int_g=None,
    int_bound_z=0.0, int_gz=None, bias=None, rollout_per_m=0.0, rollout_chord=0.0,
    rho_z=(0.0, 0.0),
):  # fmt: skip
    """The tightened h of every sample, by querying every sample against every point (dt_s:
    the step, or the samples' times t_k). Sample k stands for its box: the hull of it and the
    midpoints of its chords to its neighbours (the polyline through the samples); the
    estimator tube (rho0, rate, rho_max, beta, window, age, point; beta unused: the radii
    carry it): min(rho0 + rate w, rho_max) with w = age (+ the held time after sample k_vel,
    at most window) plus the cloud's point error, plus the integral tube int_bound x int_g[k]
    + int_bound_z x int_gz[k], plus rollout_per_m x the path to the box's far end and
    rollout_chord x the larger |dv| dt of its two intervals, grows every sample k; the bias
    tube, ``bias`` = (r_h_vel, r_h_hold, r_v_vel, r_v_hold) (the velocity-controlled tables
    up to k_vel, the held ones after), makes each sample a
    z-aligned cylinder, centred anywhere in the box: a point's signed distance to it is
    sqrt(max(0, e_h)^2 + max(0, e_v)^2) outside, max(e_h, e_v) inside, e_h = |gap_xy| - r_h,
    e_v = |gap_z| - r_v, with the point's per-axis gaps to the box. ``rho_z`` = (rate_z,
    max_z): the vertical change min(rho0 + rate_z w, max_z), whose excess over the round one
    lengthens the cylinder."""
    rho0, rate, rho_max, _beta, window, age, point = tube
    n = traj.shape[0] - 1
    k = np.arange(n + 1)
    t = sample_times(dt_s, n)
    w = age + np.minimum(np.maximum(t - t[min(max(k_vel, 0), n)], 0.0), window)
    rho = np.minimum(rho0 + rate * w, rho_max)
    r_h = np.zeros(n + 1)
    r_v = np.maximum(0.0, np.minimum(rho0 + rho_z[0] * w, rho_z[1]) - rho)
    if bias is not None:
        h_vel, h_hold, v_vel, v_hold = (np.asarray(t)[: n + 1] for t in bias)
        r_h = np.where(k <= k_vel, h_vel, h_hold)
        r_v = r_v + np.where(k <= k_vel, v_vel, v_hold)
    p = traj[:, 0:3]
    mid_prev = np.r_[p[:1], 0.5 * (p[1:] + p[:-1])]
    mid_next = np.r_[0.5 * (p[1:] + p[:-1]), p[-1:]]
    lo = np.minimum(p, np.minimum(mid_prev, mid_next))
    hi = np.maximum(p, np.maximum(mid_prev, mid_next))
    parts = []
    for idx in np.array_split(k, max(1, len(traj) // 64)):
        gap = np.maximum(
            0.0, np.maximum(lo[idx, None, :] - pts[None, :, :], pts[None, :, :] - hi[idx, None, :])
        )
        e_h = np.sqrt(gap[:, :, 0] ** 2 + gap[:, :, 1] ** 2) - r_h[idx, None]
        e_v = gap[:, :, 2] - r_v[idx, None]
        outside = np.sqrt(np.maximum(e_h, 0.0) ** 2 + np.maximum(e_v, 0.0) ** 2)
        inside = np.maximum(e_h, e_v)  # <= 0: minus the depth to the surface
        parts.append(np.where((e_h <= 0.0) & (e_v <= 0.0), inside, outside).min(axis=1))
    d = np.concatenate(parts)
    chords = np.linalg.norm(np.diff(p, axis=0), axis=1)
    path_far = np.r_[0.0, np.cumsum(chords)] + 0.5 * np.r_[chords, 0.0]
    bend = np.linalg.norm(np.diff(traj[:, 3:6], axis=0), axis=1) * np.diff(t)
    bend_k = np.maximum(np.r_[0.0, bend], np.r_[bend, 0.0])
    c = clear_radius + rho + point
    c += rollout_per_m * path_far + rollout_chord * bend_k
    if int_g is not None:
        c += int_bound * np.asarray(int_g)[: n + 1]
    if int_gz is not None:
        c += int_bound_z * np.asarray(int_gz)[: n + 1]
    return d - c


def filter_bias_radii(filt: SafetyFilter) -> tuple:
    """The bias tube's four radius tables in a filter's tube (r_h_vel, r_h_hold, r_v_vel,
    r_v_hold; bias_tube.bias_radii of its preset's bounds)."""
    tube = filt._ws.tube
    rows = filt._ws.ck.shape[1]
    at = int(tube[fk.TUBE_BIAS_AT])
    return tuple(tube[at + i * rows : at + (i + 1) * rows].copy() for i in range(4))


def kernel_tube(
    tube7, int_bound, int_bound_z, int_g, int_gz, bias, times, rollout_per_m=0.0,
    rollout_chord=0.0,
):  # fmt: skip
    """The kernel's packed tube (fk.TUBE_*) for n + 1 = len(times) samples: the estimator
    tube's seven scalars, the integral tube's bounds and tables, the four bias radius tables,
    the samples' times (K_FINE and DT_COARSE: a rollout's, unused by the barrier) and the
    rollout's error bounds (per metre of path, per |dv| dt)."""
    rows = len(times)
    tube = np.zeros(fk.TUBE_INT_G + 7 * rows)
    tube[0:7] = tube7
    tube[fk.TUBE_OBSERVED_UP] = math.inf
    tube[fk.TUBE_INT_BOUND] = int_bound
    tube[fk.TUBE_INT_BOUND_Z] = int_bound_z
    tube[fk.TUBE_INT_GZ_AT] = fk.TUBE_INT_G + rows
    tube[fk.TUBE_BIAS_AT] = fk.TUBE_INT_G + 2 * rows
    tube[fk.TUBE_T_AT] = fk.TUBE_INT_G + 6 * rows
    tube[fk.TUBE_K_FINE] = mk.UNIFORM
    tube[fk.TUBE_ROLLOUT] = rollout_per_m
    tube[fk.TUBE_CHORD] = rollout_chord
    tables = [int_g, int_gz, *bias, times]
    for i, table in enumerate(tables):
        tube[fk.TUBE_INT_G + i * rows : fk.TUBE_INT_G + (i + 1) * rows] = table
    return tube


def filter_tables(filt: SafetyFilter) -> dict:
    """A filter's per-sample tube tables and schedule: its integral tables ``int_g`` (g_xy)
    and ``int_gz``, the four bias radius tables ``bias``, ``rollout_per_m`` and
    ``rollout_chord``, as brute_h takes them, plus the samples' times ``times``."""
    tube = filt._ws.tube
    rows = filt._ws.ck.shape[1]
    gz_at = int(tube[fk.TUBE_INT_GZ_AT])
    return dict(
        int_g=tube[fk.TUBE_INT_G : fk.TUBE_INT_G + rows].copy(),
        int_gz=tube[gz_at : gz_at + rows].copy(),
        bias=filter_bias_radii(filt),
        rollout_per_m=float(tube[fk.TUBE_ROLLOUT]),
        rollout_chord=float(tube[fk.TUBE_CHORD]),
        times=filt.sample_times_s.copy(),
    )


def zero_plan_end(filt: SafetyFilter) -> int:
    """The last sample of every plan (the zero plan's backup runs to it from the latency)."""
    return filt.latency_steps + filt.commit_steps + filt.n_backup


def brute_barrier(
    traj, dt_s, pts, clear_radius, stop_speed, hb_time, tube=(0.0,) * 7, k_vel=0, **integral
):
    """The definition of the tightened h_T^Ω (see brute_h): (h_T, h_min, h_b)."""
    h_min = float(brute_h(traj, dt_s, pts, clear_radius, tube, k_vel, **integral).min())
    h_b = (stop_speed - np.linalg.norm(traj[-1, 3:6])) * hb_time
    return min(h_min, h_b), h_min, h_b


def first_below(h: np.ndarray, level: float) -> int:
    """The first sample of h below level (n + 1 if none): at ENTER_H_M, a plan's entry into
    the hard margin."""
    below = np.flatnonzero(h < level)
    return int(below[0]) if below.size else h.shape[0]


# ---------------------------------------------------------------------------- h_T^Ω


@settings(max_examples=60, deadline=None)
@given(
    st.integers(0, 2**31 - 1),
    st.integers(1, 300),
    st.floats(0.0, 8.0),
    st.one_of(st.none(), st.integers(1, 60)),
    st.tuples(
        st.floats(0.0, 0.3),
        st.floats(0.0, 1.0),
        st.floats(0.0, 1.5),
        st.floats(0.0, 1.0),
        st.floats(0.0, 2.0),
        st.floats(0.0, 1.0),
        st.floats(0.0, 0.2),
    ),
    st.integers(0, 70),
    st.floats(0.0, 2.0),
    st.floats(0.2, 4.0),
)
def test_pruned_barrier_equals_brute_force(
    seed, n_points, speed, stop_at, tube, k_vel, int_bound, jitter
):
    # GIVEN a random cloud and a random trajectory (positions and velocities), smooth or
    # jagged (turns whose chords' midpoints lie along different axes: the samples' boxes
    # reach to their corners)
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-3.0, 3.0, size=(n_points, 3))
    n = 60
    dt = 0.02
    # a two-rate schedule: dt up to a random sample, a random multiple of it after
    k_fine = int(rng.integers(0, n + 1))
    steps = np.where(np.arange(n) < k_fine, dt, dt * int(rng.integers(1, 6)))
    times = np.r_[0.0, np.cumsum(steps)]
    rollout_per_m = float(rng.uniform(0.0, 0.01))
    rollout_chord = float(rng.uniform(0.0, 0.5))
    traj = np.zeros((n + 1, 22))
    vel = rng.normal(size=3)
    vel *= speed / max(np.linalg.norm(vel), 1e-9)
    pos = rng.uniform(-1.0, 1.0, size=3)
    for k in range(n + 1):
        traj[k, 0:3] = pos
        traj[k, 3:6] = vel
        if k < n:
            pos = pos + vel * steps[k]
        vel = 0.93 * vel + rng.normal(scale=jitter, size=3)
    if stop_at is not None:
        traj[stop_at:, 0:3] = traj[stop_at, 0:3]  # a stationary tail
        traj[stop_at:, 3:6] = 0.0
    tree = PointIndex.build(pts).tree
    ck = np.zeros((3, n + 1))
    box = np.zeros(6)
    # WHEN the kernel evaluates it (with pruning) and the definition is evaluated directly
    # (the integral tube: a random per-sample g, as integral_tube's, rising to ~0.4 m/(m/s^2))
    # and a vertical g_z and half-width beside the horizontal ones)
    int_g = np.maximum.accumulate(rng.uniform(0.0, 0.4, size=n + 1) * np.linspace(0, 1, n + 1))
    int_gz = np.maximum.accumulate(rng.uniform(0.0, 0.1, size=n + 1))
    int_bound_z = 2.0 * int_bound + 0.1
    # (and the bias tube: random radius tables, the hold's rising to a plateau like
    # bias_tube's, the vertical ones a random fraction of the horizontal, or above them)
    h_vel = np.maximum.accumulate(rng.uniform(0.0, 2 * dt, size=n + 1)).cumsum()
    h_hold = np.minimum(h_vel * rng.uniform(0.5, 1.0), rng.uniform(0.0, 1.3))
    ratio = rng.uniform(0.0, 1.5)
    bias = (h_vel, h_hold, ratio * h_vel, ratio * h_hold)
    integral = dict(
        int_bound=int_bound, int_g=int_g, int_bound_z=int_bound_z, int_gz=int_gz, bias=bias,
        rollout_per_m=rollout_per_m, rollout_chord=rollout_chord,
    )  # fmt: skip
    ref = brute_barrier(traj, times, pts, 0.45, 0.3, 10.0, tube, k_vel, **integral)
    h_ref = brute_h(traj, times, pts, 0.45, tube, k_vel, **integral)
    tube = kernel_tube(
        tube, int_bound, int_bound_z, int_g, int_gz, bias, times, rollout_per_m, rollout_chord
    )
    for tail_box_m in (0.0, 0.01):
        h_t, h_min, h_b, _, queries, k_enter = fk.trajectory_barrier(
            traj, n, tree, 0.45, 0.3, 10.0, tube, k_vel, tail_box_m, 1e3, ck, box, math.inf
        )
        # THEN they agree exactly (to rounding) without a tail box; with one, the result is
        # never above the definition and at most the box diagonal below it
        assert h_min <= ref[1] + 1e-12
        assert h_min >= ref[1] - tail_box_m - 1e-12
        assert h_b == pytest.approx(ref[2], abs=1e-12)
        assert h_t == pytest.approx(min(h_min, h_b), abs=1e-15)
        # and the first sample below ENTER_H_M (the plan enters the hard margin) is the
        # definition's, although the pruning skips samples: exactly without a tail box; with
        # one never later, and no earlier than the first below ENTER_H_M + the box diagonal
        # (the tail's bound is that much low at most)
        if tail_box_m == 0.0:
            assert h_t == pytest.approx(ref[0], abs=1e-12)
            assert k_enter == first_below(h_ref, fk.ENTER_H_M)
        else:
            lo = first_below(h_ref, fk.ENTER_H_M + tail_box_m)
            assert lo <= k_enter <= first_below(h_ref, fk.ENTER_H_M)
        # and pruning never costs more than querying every sample, one box per chunk of 8
        # and the tail box (the old bound n + 3 was beaten by a hypothesis example: one point,
        # a jittery slow trajectory, where most chunk boxes fail to prune)
        assert queries <= (n + 1) + (n + 8) // 8 + 1
    # AND with a floor (the commit checks' "feasible or not": does every sample pass at
    # h >= floor?), a plan at or above it reports the floor (its entry exact for a floor at or
    # above ENTER_H_M); one below reports a value below the floor and not below the minimum
    # (the first sample found there), its entry not sought
    for floor_m in (0.0, fk.ENTER_H_M, float(rng.uniform(-0.5, 1.5)), ref[1] - 1e-9):
        h_t, h_min, h_b, _, queries, k_enter = fk.trajectory_barrier(
            traj, n, tree, 0.45, 0.3, 10.0, tube, k_vel, 0.0, 1e3, ck, box, floor_m
        )
        assert h_t == min(h_min, h_b)
        assert h_b == pytest.approx(ref[2], abs=1e-12)
        if ref[1] >= floor_m + 1e-12:
            assert h_min == floor_m
            if floor_m >= fk.ENTER_H_M:
                assert k_enter == first_below(h_ref, fk.ENTER_H_M)
        elif ref[1] < floor_m - 1e-12:
            assert ref[1] - 1e-12 <= h_min < floor_m
            assert k_enter == -2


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
    sih = PX4_SIH_ESTIMATE
    bounds = dict(
        estimate_position_error_m=sih.position_error_m,
        estimate_position_drift_mps=sih.position_drift_mps,
        estimate_position_error_max_m=sih.position_error_max_m,
        estimate_velocity_bias_mps=0.5 * sih.velocity_bias_mps,
        estimate_velocity_bias_z_mps=0.5 * sih.velocity_bias_z_mps,
        estimate_window_s=sih.window_s,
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
    # the backup: the position error's change over the cloud's age (0) plus the bias's
    # effect, the bias tube's horizontal radius at its peak (the wall is straight ahead at
    # the vehicle's height). A hold begins after the link latency, its window runs on for
    # window_s, and the estimate settles up to beta / MPC_XY_P short of the point (plus the
    # drift before it); a zero-velocity backup is velocity-controlled for all of T (beta x
    # ~T).
    h_exact = 1.0 - (radius + filt.config.hard_margin_m)
    assert d.h_now_m == pytest.approx(h_exact, abs=1e-9)
    # (the tables on the fine grid, to the backup's end time)
    t_end = filt.sample_times_s[zero_plan_end(filt)]
    f_end = int(round(t_end / filt.dt_s))
    g_vel, g_hold = velocity_bias_blocks(
        model.params, filt.dt_s, f_end, filt.latency_steps + filt.commit_steps
    )
    if model.params.backup == "position_hold":
        window, g = e.window_s, g_hold
        k_p = model.params.px4_loop.MPC_XY_P
        # at least the offset plus the latency's drift; 1.5 / K_p is a chosen ceiling (as in
        # test_bias_tube), not derived
        assert 1.0 / k_p + filt.latency_steps * filt.dt_s <= g_hold[f_end, 0] <= 1.5 / k_p
    else:
        window, g = 0.0, g_vel
        assert g_vel[f_end, 0] == pytest.approx(t_end, rel=0.1)
    r_h_peak = bias_radii(g, e.velocity_bias_mps, e.velocity_bias_z_mps)[0][f_end]
    rho = min(e.position_error_m + e.position_drift_mps * window, e.position_error_max_m)
    assert d.h_T_m == pytest.approx(h_exact - rho - r_h_peak, abs=1e-6)


def test_a_floor_seen_long_ago_grows_the_tube_by_its_age_when_covered():
    # GIVEN px4-v1.16 hovering 4 m over a floor, its integral tube off, once with the floor
    # just seen and once with the floor 10 s old (the memory keeps it out of view)
    no_int = FilterConfig(integral_fallback_bound_mps2=0.0, estimate_cover_point_age=0)
    covered = no_int.replace(estimate_cover_point_age=1)
    grid = np.arange(-3.0, 3.01, 0.1)
    floor = np.array([[x, y, 0.0] for x in grid for y in grid])
    fresh = CloudSnapshot(0.0, PointIndex.build(floor, ages_s=np.zeros(len(floor))))
    old = CloudSnapshot(0.0, PointIndex.build(floor, ages_s=np.full(len(floor), 10.0)))

    def h_T(cfg, cloud):
        filt, model = preset_rig("px4-v1.16", cfg, exact_h=True)
        x = model.hover_state(np.array([0.0, 0.0, -4.0]))
        return filt, filt.step(VehicleState(0.0, x), cloud, Command(0.0, (0.0,) * 3), 0.0)

    filt, off_fresh = h_T(no_int, fresh)
    _, off_old = h_T(no_int, old)
    _, on_fresh = h_T(covered, fresh)
    _, on_old = h_T(covered, old)
    e = filt.estimate_error
    # THEN uncovered, the age changes nothing (the gap the README lists)
    assert off_old.h_T_m == off_fresh.h_T_m
    # AND covered, the fresh floor costs the vertical excess over the round rho at the
    # hold's window (0.27 vs 0.25 m/s over 0.3 s), and the old floor the vertical change's
    # full growth on top, min(0.27 x 10, 1.6 - 0.05) = 1.55 m (the floor is straight below)
    excess = (e.position_drift_z_mps - e.position_drift_mps) * e.window_s
    assert off_fresh.h_T_m - on_fresh.h_T_m == pytest.approx(excess, abs=1e-9)
    growth = min(e.position_drift_z_mps * 10.0, e.position_error_z_max_m - e.position_error_m)
    assert growth == pytest.approx(1.55)
    assert on_fresh.h_T_m - on_old.h_T_m == pytest.approx(growth, abs=1e-9)
    # AND the grown tree is made once per cloud, ahead of the step when asked (the daemon's
    # cloud thread does), and the step uses it
    filt, _ = preset_rig("px4-v1.16", covered, exact_h=True)
    filt.prepare_cloud(old)
    prepared = old.index._grown[1]
    assert prepared is not old.index.tree
    assert old.index.grown_tree(filt._age_growth) is prepared
    # AND h(x0) is the geometry, less a covered point's own growth (as far as it is known)
    assert on_fresh.h_now_m == off_old.h_now_m == off_fresh.h_now_m
    assert on_old.h_now_m == pytest.approx(off_fresh.h_now_m - growth, abs=1e-9)


def _old_floor(age_s: float) -> CloudSnapshot:
    """A 6 m square floor at z = 0, points 0.1 m apart, every one age_s old."""
    grid = np.arange(-3.0, 3.01, 0.1)
    floor = np.array([[x, y, 0.0] for x in grid for y in grid])
    return CloudSnapshot(0.0, PointIndex.build(floor, ages_s=np.full(len(floor), age_s)))


@pytest.mark.parametrize("height_m", [1.6, 2.2, 3.0])
def test_the_escape_from_an_old_floor_is_no_faster_than_the_performance_filter_allows(height_m):
    # GIVEN px4-v1.16 hovering over a floor 10 s old, low enough that the floor's grown tube
    # (1.55 m of vertical growth) takes the backup into the hard margin, 0.05-1.45 m of the
    # distance left
    old = _old_floor(age_s=10.0)
    filt, model = preset_rig("px4-v1.16")
    x = model.hover_state(np.array([0.0, 0.0, height_m]))
    d = filt.step(VehicleState(0.0, x), old, Command(0.0, (0.0,) * 3), 0.0)
    escape = filt._ws.out[fk.O_V_ESC : fk.O_V_ESC + 3].copy()
    # THEN the escape is sent, away from the nearest point and up, at push_max through the
    # performance filter, whose push-outs add at most sqrt(3) push_max (its cap): the grown
    # distance of the query is not the vector's length (once it was taken for it, and the
    # escape grew as 1 / (distance - growth): 33 m/s at 1.6 m, hundreds in a cave)
    assert d.commit == "escape"
    np.testing.assert_array_equal(d.v_safe, escape)
    push_max = filt.config.push_max_mps
    assert push_max - 1e-9 <= np.linalg.norm(escape) <= 2.0 * push_max
    assert float(escape @ (d.nearest_point - x[0:3])) < 0.0
    assert escape[2] > 0.5 * push_max


@pytest.mark.parametrize("height_m", [0.7, 1.0])
def test_inside_an_old_floors_grown_tube_the_vehicle_is_sent_up(height_m):
    # GIVEN px4-v1.16 hovering so low over a floor 10 s old that it is inside the floor's
    # grown tube (1.55 m of vertical growth: the query's distance is negative), as a take-off
    # that the biased estimate ended low leaves it (3 of 500 campaign runs)
    old = _old_floor(age_s=10.0)
    filt, model = preset_rig("px4-v1.16")
    x = model.hover_state(np.array([0.0, 0.0, height_m]))
    # WHEN the planner asks for nothing
    d = filt.step(VehicleState(0.0, x), old, Command(0.0, (0.0,) * 3), 0.0)
    # THEN it is inside the hard margin by the filter's own measure, and a command up is sent
    # (a push-out or the escape: the direction to the nearest point is the point's own, not
    # the grown distance's; once a zero vector, and a zero velocity was held while the
    # estimate's drift sank the vehicle 1-3 cm into the true hard margin)
    assert d.h_now_m < 0.0
    assert d.commit != "zero"
    push_max = filt.config.push_max_mps
    assert d.v_safe[2] > 0.5 * push_max
    assert np.linalg.norm(d.v_safe) <= 2.0 * push_max


@pytest.mark.parametrize("height_m", [0.7, 1.0, 1.6])
def test_the_filter_sends_the_vehicle_up_only_into_space_a_scan_has_seen(height_m):
    # GIVEN px4-v1.16 hovering over a floor 10 s old (inside its grown tube, or near it, so
    # that a push-out or the escape moves away from it: up), with nothing above in the cloud
    # (filter.escape_within_observed on; off by default, README "Safety claims")
    old = _old_floor(age_s=10.0)
    observed = FilterConfig(escape_within_observed=1)
    filt, model = preset_rig("px4-v1.16", observed)
    x = model.hover_state(np.array([0.0, 0.0, height_m]))
    here = ObservedViews(x[None, 0:3], [TAN_15], [TAN_15], [100.0])
    # WHEN every scan was taken from where it hovers (a +-15 deg lidar never sees above it)
    blind = CloudSnapshot(old.stamp_s, old.index, views=here)
    d = filt.step(VehicleState(0.0, x), blind, Command(0.0, (0.0,) * 3), 0.0)
    # THEN nothing the filter sends climbs: the space over its head was never observed
    assert d.v_safe[2] <= 1e-9
    # AND once a scan from 10 m back saw that space (2.7 m of it), the same step climbs
    back = ObservedViews(
        np.array([x[0:3], x[0:3] - [10.0, 0.0, 0.0]]), [TAN_15] * 2, [TAN_15] * 2, [100.0] * 2
    )
    seen = CloudSnapshot(old.stamp_s, old.index, views=back)
    filt2, _ = preset_rig("px4-v1.16", observed)
    d2 = filt2.step(VehicleState(0.0, x), seen, Command(0.0, (0.0,) * 3), 0.0)
    assert d2.v_safe[2] > 0.5 * filt2.config.push_max_mps
    # AND the planner's own climb is not the filter's to stop there (the barrier judges it)
    filt3, _ = preset_rig("px4-v1.16", observed)
    d3 = filt3.step(VehicleState(0.0, x), blind, Command(0.0, (0.0, 0.0, 1.0)), 0.0)
    assert d3.v_perf[2] >= 1.0 - 1e-9
    # AND with the option off (the default) the blind step climbs, as before
    legacy, _ = preset_rig("px4-v1.16")
    d4 = legacy.step(VehicleState(0.0, x), blind, Command(0.0, (0.0,) * 3), 0.0)
    assert d4.v_safe[2] > 0.5 * legacy.config.push_max_mps


def test_under_a_hold_a_push_out_moves_the_held_point_and_an_approach_ends_the_hold():
    # GIVEN px4-v1.16 holding its point 0.3 m (clearance) from a wall, the estimate exact
    filt, model = preset_rig("px4-v1.16", EXACT_ESTIMATE)
    period = filt.config.command_period_s
    x = model.hover_state(np.zeros(3))
    cloud = wall_cloud(model.params.airframe.vehicle_radius_m + 0.3)
    filt.note_sent(np.zeros(4), hold_position_m=x[0:3])
    # WHEN the planner pushes into the wall and the performance filter turns it into a
    # push-out (inside the soft margin)
    d = filt.step(VehicleState(0.0, x), cloud, Command(0.0, (1.0, 0.0, 0.0)), 0.0)
    # THEN the push-out is sent as the held point moving at it (position + feed-forward), not
    # as a bare velocity that PX4's velocity bias could undo
    assert d.reason is Reason.PERF_LIMITED
    assert d.v_safe[0] < 0.0
    np.testing.assert_allclose(d.hold_position_m, x[0:3] + d.v_safe * period, atol=1e-12)
    # AND the next one moves on from there
    d2 = filt.step(VehicleState(period, x), cloud, Command(period, (1.0, 0.0, 0.0)), period)
    np.testing.assert_allclose(d2.hold_position_m, d.hold_position_m + d2.v_safe * period)
    # AND with the wall far, the planner's command passes unchanged and ends the hold
    far = wall_cloud(30.0)
    d3 = filt.step(VehicleState(2 * period, x), far, Command(2 * period, (1.0, 0.0, 0.0)), 0.04)
    assert d3.reason is Reason.PASS
    assert d3.hold_position_m is None
    # AND a limited command towards the wall ends a hold too (its plan carries the bias)
    filt.note_sent(np.zeros(4), hold_position_m=x[0:3])
    mid = wall_cloud(model.params.airframe.vehicle_radius_m + 1.0)
    d4 = filt.step(VehicleState(0.06, x), mid, Command(0.06, (3.0, 0.0, 0.0)), 0.06)
    assert d4.reason is Reason.PERF_LIMITED
    assert 0.0 < d4.v_safe[0] < 3.0
    assert d4.hold_position_m is None


def test_a_voxel_clouds_point_error_grows_every_sample():
    # GIVEN the vehicle hovering 1.0 m from a wall, the estimate exact, and the same cloud
    # as its points and as a 0.1 m voxel memory's snapshot (each point within the voxel
    # diagonal of the surface point it stands for)
    filt, model = preset_rig(DEFAULT_PRESET, EXACT_ESTIMATE)
    x = model.hover_state(np.zeros(3))
    exact = wall_cloud(1.0)
    voxels = CloudSnapshot(0.0, exact.index, point_error_m=voxel_point_error_m(0.1))
    cmd = Command(0.0, (0.0, 0.0, 0.0))
    # WHEN the filter steps on each
    d_exact = filt.step(VehicleState(0.0, x), exact, cmd, 0.0)
    filt.reset()
    d_voxels = filt.step(VehicleState(0.0, x), voxels, cmd, 0.0)
    # THEN h(x0) is the geometry either way and h_T^Ω is lower by the diagonal, 0.1 sqrt 3
    assert d_voxels.h_now_m == d_exact.h_now_m
    assert d_voxels.h_T_m == pytest.approx(d_exact.h_T_m - 0.1 * math.sqrt(3.0), abs=1e-9)
    # AND a cloud saying its points may be anywhere is refused, not trusted
    with pytest.raises(ValueError, match="point_error_m"):
        CloudSnapshot(0.0, exact.index, point_error_m=math.nan)


def test_the_integral_tube_grows_the_hover_barrier():
    # GIVEN px4-v1.16 hovering 12 m from a wall, the estimate exact, PX4's integral observed
    # with a fresh stream's interval (0.1 m/s^2), a stale one's (0.6), or not at all
    params = get_preset("px4-v1.16")
    filt = SafetyFilter(EXACT_ESTIMATE.replace(integral_fallback_bound_mps2=None), params)
    x = PredictionModel(params).hover_state(np.zeros(3))
    # (the tables on the fine grid, to the backup's end time)
    end = int(round(filt.sample_times_s[zero_plan_end(filt)] / filt.dt_s))
    g_xy, g_z = integral_sensitivity_per_axis(
        params, filt.dt_s, end, filt.latency_steps + filt.commit_steps
    )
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
    # GIVEN the paper's blend and commit (eq. 22, one candidate: PAPER_BLEND), the vehicle at
    # 3 m/s towards a wall, at a range of distances from inside the soft margin to about
    # twice where the backup from 3 m/s reaches the hard margin
    filt, model = preset_rig(name, PAPER_BLEND)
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
        # THEN the blend sent is eq. (23)'s of h_T^Ω (0 when no blend is sent)
        blend_sent = d.commit == "candidate" and not (lam == 0.0 and np.any(d.v_safe != d.v_b))
        assert d.lambda_ == pytest.approx(lam if blend_sent else 0.0, abs=1e-12)
        if d.commit == "candidate" and lam == 0.0 and np.any(d.v_safe != d.v_b):
            # (the escape of safety_filter step 4: at λ = 0, v_perf itself)
            np.testing.assert_array_equal(d.v_safe, d.v_perf)
            assert d.yaw_rate_safe == 0.0
        elif d.commit == "candidate":
            # and v_safe is eq. (22)
            np.testing.assert_allclose(d.v_safe, lam * d.v_perf + (1 - lam) * d.v_b, atol=1e-12)
            assert d.yaw_rate_safe == pytest.approx(lam * d.yaw_rate_des)
            assert d.h_commit_m >= 0.0
        elif d.commit == "v_b":
            np.testing.assert_array_equal(d.v_safe, d.v_b)
            assert d.reason is Reason.BACKUP_COMMIT
        elif d.commit == "escape":
            # (everything else failed where the backup enters the hard margin: push_max
            # straight back from the wall)
            np.testing.assert_allclose(d.v_safe, (-filt.config.push_max_mps, 0.0, 0.0))
            assert d.reason is Reason.BACKUP_COMMIT
        else:
            np.testing.assert_array_equal(d.v_safe, (0.0, 0.0, 0.0))
            assert d.reason is Reason.BACKUP_COMMIT_ZERO
    # the scan crosses from "pass" through blending to the commit fallback
    assert "candidate" in seen
    assert seen & {"v_b", "zero"}


def _scan_at_45_degrees(cfg: FilterConfig) -> list[tuple[float, Decision]]:
    # paper preset (exact estimate): at 3 m/s towards a wall straight ahead (+x), the pilot
    # commanding 5 m/s at 45° to it, from where the backup enters the hard margin to where
    # the command passes unblended
    filt, model = preset_rig("paper", cfg)
    out = []
    for dist in np.linspace(1.8, 3.2, 29):
        filt.reset()
        x = model.hover_state(np.zeros(3))
        x[3] = 3.0
        state = VehicleState(0.0, x, _steady_integral(model, x), 0.0)
        out.append((dist, filt.step(state, wall_cloud(dist), Command(0.0, (3.5, 3.5, 0.0)), 0.0)))
    return out


def test_the_graded_commit_sends_a_smaller_blend_where_the_paper_commit_falls_back():
    cfg = FilterConfig()
    decay = math.exp(-cfg.barrier_decay_rate_per_s * cfg.commit_hold_s)
    graded = _scan_at_45_degrees(cfg)
    paper = _scan_at_45_degrees(PAPER_BLEND)
    fell_back = 0
    kept = 0
    approach = []
    for (dist, g), (_, p) in zip(graded, paper, strict=True):
        assert g.h_T_m == p.h_T_m  # the same state and cloud
        lam_23 = 0.0 if g.h_T_m <= 0 else 1.0 - math.exp(-3.0 * g.h_T_m / cfg.margin_gap_m)
        # THEN every plan sent is safe, and the blend is never above eq. (23)'s
        assert g.h_commit_m >= 0.0
        assert g.lambda_ <= lam_23 + 1e-12
        if g.commit == "candidate" and g.lambda_ > 0.0:
            # a graded blend keeps the discrete-time barrier condition: its plan keeps
            # (1 - γ) of h_T^Ω (the zero plan's: the tail of the plan under way)
            assert g.h_commit_m >= decay * g.h_T_m - 1e-12
            approach.append((dist, g.v_safe[0]))
            # and the directional blend keeps more of the motion along the wall than eq. (22)
            # (λ of it), all of it where the wall's normal is the only direction bound (a
            # plan through the wall adds the direction to its point, at a slant)
            assert g.v_safe[1] >= g.lambda_ * g.v_perf[1] - 1e-9
            kept += g.v_safe[1] == pytest.approx(g.v_perf[1], abs=1e-9)
        if p.commit in ("zero", "v_b") and p.h_T_m > 0.0:
            # where the paper's commit falls back to the backup, the graded one still sends a
            # command of the pilot's (no bang-bang between it and the backup)
            fell_back += 1
            assert g.commit == "candidate"
            assert g.v_safe[1] > 0.1 * p.v_perf[1]
    assert fell_back >= 3
    # AND the approach speed sent grows with the distance to the wall (graded, not 0 or 5)
    speeds = [v for _, v in approach]
    assert len(speeds) >= 8
    assert kept >= len(speeds) // 2
    assert all(b >= a - 1e-9 for a, b in itertools.pairwise(speeds))
    assert 0.0 < speeds[0] < 0.5 * speeds[-1]


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_feasible_or_not_commit_checks_decide_as_the_exact_ones(name):
    # GIVEN the default filter (its commit checks ask only "feasible or not") and one that
    # evaluates them exactly, at a wall from inside the hard margin to far beyond the stop,
    # at speeds towards it, along it and away, with commands of every kind, and a hold
    # under way
    fast, model = preset_rig(name)
    exact, _ = preset_rig(name, exact_h=True)
    rng = np.random.default_rng(3)
    seen = set()
    queries = [0, 0]
    for trial in range(160):
        dist = float(rng.uniform(0.3, 6.0))
        cloud = wall_cloud(dist)
        x = model.hover_state(np.zeros(3))
        x[3:5] = rng.uniform(-4.0, 4.0, size=2)
        cmd = Command(0.0, (*rng.uniform(-5.0, 5.0, size=2), 0.0), float(rng.uniform(-1, 1)))
        state = VehicleState(0.0, x, _steady_integral(model, x), float(rng.uniform(0.0, 0.5)))
        in_flight = (*rng.uniform(-3.0, 3.0, size=2), 0.0, 0.0)
        held = rng.uniform(-0.5, 0.5, size=3)
        decisions = []
        for filt in (fast, exact):
            filt.reset()
            if trial % 3 == 1:  # something in flight
                filt.note_sent(in_flight)
            elif trial % 3 == 2:  # a hold under way
                filt.note_sent(np.zeros(4), hold_position_m=held)
            decisions.append(filt.step(state, cloud, cmd, 0.0))
        a, b = decisions
        queries[0] += fast.last_queries
        queries[1] += exact.last_queries
        seen.add((b.commit, b.least_unsafe, b.recovering))
        # THEN they send the same, for the same reason, with the same h_T^Ω and λ
        np.testing.assert_array_equal(a.v_safe, b.v_safe)
        assert (a.commit, a.reason, a.least_unsafe, a.recovering) == (
            b.commit, b.reason, b.least_unsafe, b.recovering,
        )  # fmt: skip
        assert a.h_T_m == b.h_T_m
        assert a.lambda_ == b.lambda_
        # and the committed plan's h is on the same side of the check's threshold (0
        # outside the hard margin): the threshold itself for a pass, a value below it and not
        # below the exact minimum for the least unsafe (zero's is h_T^Ω, exact in both)
        if b.commit == "zero":
            assert a.h_commit_m == b.h_commit_m == b.h_T_m
        elif not b.recovering and b.h_commit_m >= 0.0:
            # (the threshold a check passed: 0, or the graded commit's target; the graded
            # fallbacks report their exact h)
            assert 0.0 <= a.h_commit_m <= b.h_commit_m + 1e-12
        elif not b.recovering:
            assert b.h_commit_m - 1e-12 <= a.h_commit_m < 0.0
    # (the scan saw passes, fallbacks, least-unsafe steps and recovery)
    assert ("candidate", False, False) in seen
    assert any(least for _, least, _ in seen)
    assert any(rec for _, _, rec in seen)
    # and feasibility costs fewer queries than exact minima
    assert queries[0] < queries[1]


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_commit_check_equals_a_python_rollout_of_the_plan(name):
    # GIVEN a decision whose candidate was committed (the wall 1.2 m beyond the stop from
    # the current 2 m/s and beyond the estimator tube's largest growth), its h exact
    filt, model = preset_rig(name, exact_h=True)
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
    tables = filter_tables(filt)  # the filter's per-sample tables and schedule
    times = tables["times"]
    int_g = tables["int_g"] + tables["int_gz"]  # one bound on every axis
    tube_m = e.position_error_max_m + e.velocity_bias_mps * times[zero_plan_end(filt)]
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
        xs = ref.rk4(xs, sp, times[k + 1] - times[k])  # the filter's two-rate schedule
        traj.append(xs)
    e = filt.estimate_error  # the tube: velocity-controlled until the backup, if it holds
    k_vel = filt.latency_steps + filt.commit_steps
    if model.params.backup != "position_hold":
        k_vel = n_total
    tube = (
        e.position_error_m, e.position_drift_mps, e.position_error_max_m, e.velocity_bias_mps,
        e.window_s, 0.0, 0.0,
    )  # fmt: skip
    bias = filter_bias_radii(filt)
    ref_h = brute_barrier(
        np.array(traj), times, cloud.index.points, radius + cfg.hard_margin_m,
        cfg.stop_speed_mps, cfg.stop_barrier_time_s, tube, k_vel, int_bound=int_bound,
        int_g=int_g, bias=bias, rollout_per_m=tables["rollout_per_m"],
        rollout_chord=tables["rollout_chord"],
    )  # fmt: skip
    # THEN the filter's h_commit is that value (to the formulations' rounding)
    assert d.h_commit_m == pytest.approx(ref_h[0], abs=1e-7)
    # and the integral tube is in it: without, the samples' minimum would be higher
    ref_no_int = brute_barrier(
        np.array(traj), times, cloud.index.points, radius + cfg.hard_margin_m,
        cfg.stop_speed_mps, cfg.stop_barrier_time_s, tube, k_vel, bias=bias,
        rollout_per_m=tables["rollout_per_m"],
        rollout_chord=tables["rollout_chord"],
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
    from companion.core._bench import SCENES, bench_filter, lidar_room_cloud

    pts = lidar_room_cloud(2000)
    assert pts.shape == (2000, 3)
    assert np.all(np.isfinite(pts))
    r = bench_filter(sizes=(500, 2000), repeats=4)
    # the configuration users run: the default preset, its horizon, the default dt
    assert r["preset"] == DEFAULT_PRESET
    assert r["horizon_s"] == get_preset(DEFAULT_PRESET).recommended_horizon_s
    assert r["dt_s"] == FilterConfig().dt_s
    assert [row["points"] for row in r["sizes"]] == [500, 2000]
    for row in r["sizes"]:
        assert {"step_p50_us", "step_p99_us", "build_ms", "least_unsafe_share"} <= set(row)
    # and the hall is the room three times larger, named in the result; an unknown room is
    # a clear error
    assert r["scene"] == "room"
    hall = lidar_room_cloud(2000, scale=SCENES["hall"])
    ranges = np.linalg.norm(pts, axis=1), np.linalg.norm(hall, axis=1)
    assert np.median(ranges[1]) == pytest.approx(3.0 * np.median(ranges[0]), rel=0.05)
    assert bench_filter(sizes=(500,), repeats=2, scene="hall")["scene"] == "hall"
    with pytest.raises(ValueError, match="scene"):
        bench_filter(sizes=(500,), repeats=2, scene="cave")
    # and the clouds hold the remembered floor with its ages, as the daemon's memory does,
    # unless told otherwise
    assert r["memory_floor"] is True
    assert all(row["aged_points"] > 0 for row in r["sizes"])
    bare = bench_filter(sizes=(500,), repeats=2, memory_floor=False)
    assert bare["memory_floor"] is False
    assert bare["sizes"][0]["aged_points"] == 0


def test_bench_remembered_floor_is_the_lidars_blind_disc_aged_by_the_flight():
    from companion.core._bench import (
        LIDAR_ELEVATION_HALF_RAD,
        MEMORY_FLOOR_SPEED_MPS,
        SCENES,
        bench_cloud,
        remembered_floor,
    )

    scale = SCENES["hall"]
    floor, ages = remembered_floor(30000, scale)
    # the floor 1.5 m below the lidar is unseen within 1.5 / tan(22.5 deg) = 3.62 m
    radius = 1.5 / math.tan(LIDAR_ELEVATION_HALF_RAD)
    assert 0 < floor.shape[0] <= 3000
    np.testing.assert_allclose(floor[:, 2], -1.5)
    assert np.all(np.hypot(floor[:, 0], floor[:, 1]) < radius)
    # a point was last seen when the blind disc's leading edge (flying +x) passed it: the
    # leading edge is fresh, the trailing edge 2 r / v old, the centre line r / v at x = 0
    assert ages.min() >= 0.0
    assert ages.max() == pytest.approx(2.0 * radius / MEMORY_FLOOR_SPEED_MPS, rel=0.1)
    centre = np.abs(floor[:, 1]) < 0.1
    np.testing.assert_allclose(
        ages[centre], (radius - floor[centre, 0]) / MEMORY_FLOOR_SPEED_MPS, atol=0.05
    )
    # the bench cloud replaces as many scan points, whose age is 0
    pts, all_ages = bench_cloud(30000, scale=scale)
    assert pts.shape == (30000, 3)
    assert all_ages.shape == (30000,)
    np.testing.assert_array_equal(all_ages[-floor.shape[0] :], ages)
    assert not np.any(all_ages[: -floor.shape[0]])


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


def _brute_plans(filt: SafetyFilter, d: Decision, cloud: CloudSnapshot) -> dict:
    """The plans the least-unsafe rule ranks for decision ``d`` of a fresh filter (nothing in
    flight, no hold under way), rolled out with the model and judged by brute force (every
    sample against every point): {name: {h_T, enter, h_min, never, approach}}.

    h_T: h_T^Ω of its commit-check plan (the command for the commit hold, then the backup;
    zero's is d.h_T_m). enter, h_min: the ranking's plan (the command kept after the latency
    for the commit hold and the horizon; zero: the backup from x0), with one estimator tube
    for all (velocity-controlled through the latency and the commit hold under a hold backup,
    throughout otherwise); enter is the first sample below ENTER_H_M (1 mm
    inside the hard margin), ``never`` (n + 1) if none.
    approach: the command's speed towards the nearest point."""
    cfg = filt.config
    ws_tube = filt._ws.tube  # the estimator tube of this step (the cloud's age in it)
    tube = tuple(ws_tube[: fk.TUBE_POINT + 1])
    gz_at = int(ws_tube[fk.TUBE_INT_GZ_AT])
    integral = dict(  # and the integral's interval, per sample
        int_bound=ws_tube[fk.TUBE_INT_BOUND],
        int_g=ws_tube[fk.TUBE_INT_G : gz_at],
        int_bound_z=ws_tube[fk.TUBE_INT_BOUND_Z],
        int_gz=ws_tube[gz_at : int(ws_tube[fk.TUBE_BIAS_AT])],
        bias=filter_bias_radii(filt),
        rollout_per_m=ws_tube[fk.TUBE_ROLLOUT],
        rollout_chord=ws_tube[fk.TUBE_CHORD],
        rho_z=(ws_tube[fk.TUBE_RHO_RATE_Z], ws_tube[fk.TUBE_RHO_MAX_Z]),
    )
    times = filt.sample_times_s  # the rollouts' schedule
    x0 = filt._x.copy()  # the step's model state (the loop's integral prior included)
    lat, hold, n_b = filt.latency_steps, filt.commit_steps, filt.n_backup
    clear = filt.vehicle_radius_m + cfg.hard_margin_m
    pts = cloud.index.points
    towards = (d.nearest_point - x0[0:3]) / d.nearest_distance_m
    n = lat + hold + n_b
    k_rank = lat + hold if filt.holds_position else n

    def rollout(v, steps_b, n_backup):
        traj = np.zeros((n + 1, x0.shape[0]))
        cmd = np.array([*v, 0.0])
        m = fk.plan_rollout(
            x0, np.zeros(4), lat, cmd, steps_b, np.zeros(4), filt._p, filt.dt_s, n_backup, traj,
            ws_tube,
        )  # fmt: skip
        return traj[: m + 1]

    plans = {"zero": np.zeros(3)}
    if np.any(d.v_b != 0.0):
        plans["v_b"] = d.v_b
    if np.any(d.v_perf != 0.0) and np.abs(d.v_perf - d.v_b).sum() > fk._SAME_MPS:
        plans["candidate"] = d.v_perf
    escape = filt._ws.out[fk.O_V_ESC : fk.O_V_ESC + 3].copy()  # zero unless it was tried
    if np.any(escape != 0.0):
        plans["escape"] = escape
    out = {}
    for name, v in plans.items():
        if name == "zero":
            h_t = d.h_T_m
            kept = rollout(v, 0, hold + n_b)
        else:
            traj = rollout(v, hold, n_b)
            k_vel = lat + hold if filt.holds_position else n
            h = brute_h(traj, times, pts, clear, tube, k_vel, **integral)
            h_b = (cfg.stop_speed_mps - np.linalg.norm(traj[n, 3:6])) * cfg.stop_barrier_time_s
            h_t = min(float(h.min()), h_b)
            kept = rollout(v, hold + n_b, 0)
        h_kept = brute_h(kept, times, pts, clear, tube, k_rank, **integral)
        out[name] = {
            "h_T": h_t,
            "enter": first_below(h_kept, fk.ENTER_H_M),
            "h_min": float(h_kept.min()),
            "never": n + 1,
            "approach": float(np.dot(v, towards)),
            "v": v,
        }
    return out


def _ranks_above(a: dict, b: dict) -> bool:
    """The least-unsafe rule of safety_filter step 4, written out for two brute-force plans."""
    if a["enter"] != b["enter"]:
        return a["enter"] > b["enter"]  # enters the hard margin later (never is latest)
    if abs(a["h_min"] - b["h_min"]) > fk.LEAST_UNSAFE_TOL_M:
        return a["h_min"] > b["h_min"]  # on the same sample: the shallower dip
    return a["approach"] < b["approach"] - fk.LEAST_UNSAFE_TOL_MPS  # the slower approach


def _least_unsafe_by_the_rule(plans: dict) -> str:
    best = "zero"
    for name in ("v_b", "candidate", "escape"):  # a complete tie keeps the earlier
        if name in plans and _ranks_above(plans[name], plans[best]):
            best = name
    return best


def _creeping_at_a_wall(preset: str, wall_m: float, speed: float, v_cmd, cfg=None):
    """A fresh filter's decision for the vehicle flying at ``speed`` straight at a wall
    ``wall_m`` ahead, commanded ``v_cmd``; (filter, decision, cloud). With PX4's loop, its
    integral is observed exactly, at what the steady flight carries (drag/mass x v): these
    are tests of the ranking; the integral's interval has its own."""
    params = get_preset(preset)
    filt = SafetyFilter(cfg or FilterConfig(), params, exact_h=True)  # h_commit exact
    x = PredictionModel(params).hover_state(np.zeros(3))
    x[3] = speed
    state = VehicleState(0.0, x)
    if params.loop == "px4":
        carried = params.airframe.drag_coeff_kgps / params.airframe.mass_kg * speed
        state = VehicleState(0.0, x, (carried, 0.0, 0.0), 0.0)
    cloud = wall_cloud(wall_m)
    return filt, filt.step(state, cloud, Command(0.0, v_cmd), 0.0), cloud


_SENT = {"zero": Reason.BACKUP_COMMIT_ZERO, "v_b": Reason.BACKUP_COMMIT}


_NO_ESCAPE = FilterConfig(push_max_mps=0.0)  # no push-outs: v_b and the escape are zero
# and no glide: v_perf's approach is the band's squared law alone (2.5 mm/s at 0.45 m)
_NO_GLIDE = _NO_ESCAPE.replace(approach_rate_per_s=0.0)


@pytest.mark.parametrize(
    ("preset", "wall_m", "speed", "v_cmd", "cfg", "sent", "by"),
    [
        # inside the soft margin, commanded on: v_perf is v_b's push-out; the escape (1 m/s
        # straight back) dips less than it and than zero
        ("paper", 0.55, 0.5, (0.5, 0.0, 0.0), None, "escape", "h_min"),
        ("paper", 0.6, 1.0, (0.5, 1.0, 0.0), None, "escape", "h_min"),
        # px4-v1.16 commanded on along the wall: every plan enters on the same sample (the
        # estimator tube grows them alike), the escape dips least; without it the hold and
        # the slide along the wall dip alike (within LEAST_UNSAFE_TOL_M, neither approaching):
        # a tie, which keeps the hold
        ("px4-v1.16", 0.6, 0.5, (0.5, 1.0, 0.0), None, "escape", "h_min"),
        ("px4-v1.16", 0.6, 0.5, (0.5, 1.0, 0.0), _NO_ESCAPE, "zero", "order"),
        ("px4-v1.16", 0.6, 1.0, (1.0, 0.0, 0.0), None, "escape", "h_min"),
        # outside the soft margin (v_b = 0), commanded on: the escape enters later; without
        # it v_perf still approaches: at the glide's 0.1 m/s it dips lower, and cut to the
        # squared law's 2.5 mm/s it ties on the minimum and approaches: zero wins either way
        ("paper", 0.7, 1.0, (1.0, 0.0, 0.0), None, "escape", "entry"),
        ("paper", 0.7, 1.0, (1.0, 0.0, 0.0), _NO_ESCAPE, "zero", "h_min"),
        ("paper", 0.7, 1.0, (1.0, 0.0, 0.0), _NO_GLIDE, "zero", "approach"),
        # px4-v1.16 there: v_perf is cut to 2.5 mm/s towards, and kept it dips less than the
        # hold, whose overshoot from 1 m/s is larger (same entry sample); the escape less still
        ("px4-v1.16", 0.7, 1.0, (1.0, 0.0, 0.0), None, "escape", "h_min"),
        ("px4-v1.16", 0.7, 1.0, (1.0, 0.0, 0.0), _NO_ESCAPE, "candidate", "h_min"),
        ("paper", 1.5, 3.0, (4.0, 1.0, 0.0), None, "escape", "h_min"),
        ("paper", 1.5, 3.0, (4.0, 1.0, 0.0), _NO_ESCAPE, "zero", "entry"),
        # commanded away: the command is sent (straight away, it is the escape: one plan),
        # or the escape where it dips less (px4-v1.16's tube: 1 m/s straight back gains more
        # than 0.7 m/s back and 0.7 along)
        ("paper", 0.6, 1.0, (-1.0, 0.0, 0.0), None, "candidate", "h_min"),
        ("paper", 0.7, 2.0, (-0.7, 0.7, 0.0), None, "candidate", "h_min"),
        ("px4-v1.16", 0.6, 1.0, (-0.7, 0.7, 0.0), None, "escape", "h_min"),
        ("px4-v1.16", 0.7, 0.5, (-1.0, 0.0, 0.0), None, "candidate", "h_min"),
        ("px4-v1.16", 0.75, 1.0, (-1.0, 0.0, 0.0), None, "candidate", "h_min"),
    ],
)  # fmt: skip
def test_when_no_plan_passes_the_least_unsafe_is_sent(preset, wall_m, speed, v_cmd, cfg, sent, by):
    # GIVEN the vehicle too fast too close to a wall, outside the hard margin (each preset
    # with its estimator tube)
    filt, d, cloud = _creeping_at_a_wall(preset, wall_m, speed, v_cmd, cfg)
    assert d.h_now_m >= 0.0
    assert not d.recovering
    # WHEN every plan (v_perf, v_b, zero, the escape; recomputed by brute force) fails the
    # commit check
    plans = _brute_plans(filt, d, cloud)
    assert all(p["h_T"] < 0.0 for p in plans.values())
    # THEN the decision says so and sends the plan that ranks first by the rule (each command
    # kept: the latest entry into the hard margin, then the highest minimum of h, then the
    # slowest approach); here the expected one, decided by the expected criterion
    assert d.least_unsafe
    assert d.commit == _least_unsafe_by_the_rule(plans) == sent
    assert d.least_unsafe_by == by
    assert d.h_commit_m == pytest.approx(plans[sent]["h_T"], abs=1e-9)
    k = plans[sent]["enter"]
    t_k = filt.sample_times_s[k] if k < plans[sent]["never"] else math.inf
    assert d.t_entry_s == t_k
    expected_v = {"zero": np.zeros(3), "v_b": d.v_b, "candidate": d.v_perf}.get(sent)
    if sent == "escape":
        expected_v = plans["escape"]["v"]
    np.testing.assert_array_equal(d.v_safe, expected_v)
    assert d.yaw_rate_safe == 0.0
    assert d.reason is _SENT.get(sent, Reason.BACKUP_COMMIT)
    assert (d.hold_position_m is not None) == (sent == "zero" and filt.holds_position)
    # AND what it sent does not rank below what it did not
    for name, p in plans.items():
        assert not _ranks_above(p, plans[sent]), name
    rec = d.to_record()
    assert rec["least_unsafe"] is True
    assert rec["ranked_by"] == by
    json.dumps(rec)


def test_least_unsafe_ranks_past_saturation():
    # GIVEN px4-v1.16 at 5 m/s towards a wall 2.5 m ahead, commanded away: every commit plan
    # runs into the wall, the hold's h_T^Ω a little higher than the command away's (so the
    # old rule, by h_T^Ω, sent the hold); kept, the hold runs deeper into the tube's
    # cylinder, the command away turns before: it enters no earlier (on the same sample of
    # the 80 ms coarse grid, at 0.41 s; a sample later on 10 ms samples) and dips less by
    # more than the ranking's tolerance (0.17 m measured)
    filt, d, cloud = _creeping_at_a_wall("px4-v1.16", 2.5, 5.0, (-1.0, 0.0, 0.0))
    plans = _brute_plans(filt, d, cloud)
    assert all(p["h_T"] < 0.0 for p in plans.values())
    assert plans["zero"]["h_T"] > plans["candidate"]["h_T"]  # ranking by h_T^Ω: zero
    assert plans["candidate"]["enter"] >= plans["zero"]["enter"]
    assert plans["candidate"]["h_min"] > plans["zero"]["h_min"] + fk.LEAST_UNSAFE_TOL_M
    # THEN the command away is sent, not the hold
    assert d.least_unsafe
    by = "entry" if plans["candidate"]["enter"] > plans["zero"]["enter"] else "h_min"
    assert d.least_unsafe_by == by
    assert d.commit == "candidate"
    np.testing.assert_array_equal(d.v_safe, (-1.0, 0.0, 0.0))
    assert d.hold_position_m is None


def test_least_unsafe_on_a_tie_sends_the_slower_approach_not_zero():
    # GIVEN the paper preset at 3 m/s at a wall 0.6 m ahead, commanded on: v_perf is v_b's
    # push-out (-0.1 m/s), and the escape is 1 m/s back; both too weak to change the entry
    # sample or the minimum of h (every plan crosses the wall's points) by a millimetre
    filt, d, cloud = _creeping_at_a_wall("paper", 0.6, 3.0, (3.0, 0.0, 0.0))
    plans = _brute_plans(filt, d, cloud)
    np.testing.assert_allclose(d.v_perf, d.v_b, atol=1e-12)
    assert set(plans) == {"zero", "v_b", "escape"}
    for name in ("v_b", "escape"):
        assert plans[name]["enter"] == plans["zero"]["enter"] < plans["zero"]["never"]
        assert abs(plans[name]["h_min"] - plans["zero"]["h_min"]) <= fk.LEAST_UNSAFE_TOL_M
    # THEN the slowest approach is sent: the escape, then the push-out, each above zero
    assert d.least_unsafe
    assert d.least_unsafe_by == "approach"
    assert d.commit == "escape"
    np.testing.assert_allclose(d.v_safe, (-filt.config.push_max_mps, 0.0, 0.0), atol=1e-12)
    assert _ranks_above(plans["v_b"], plans["zero"])
    assert _ranks_above(plans["escape"], plans["v_b"])


@pytest.mark.parametrize("v_away", [(-1.0, 0.0, 0.0), (-0.6, 0.8, 0.0)])
@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_creeping_at_a_wall_inside_the_stopping_distance_the_command_away_is_sent(preset, v_away):
    # GIVEN the vehicle creeping at 0.5 m/s towards a wall 0.5 m ahead, 5 cm outside the hard
    # margin and so inside its stopping distance, with the preset's backup (a hold for
    # px4-v1.16) and estimator tube; the planner commands away from the wall
    filt, d, cloud = _creeping_at_a_wall(preset, 0.5, 0.5, v_away)
    assert d.h_now_m == pytest.approx(0.05)
    assert d.h_now_m < stop_distance_m(preset, 0.5)
    assert not d.recovering
    # WHEN no plan passes: zero (the hold for position-hold presets), v_b and the command
    # away all fail the commit check (brute force)
    plans = _brute_plans(filt, d, cloud)
    assert set(plans) >= {"zero", "v_b", "candidate"}
    assert all(p["h_T"] < 0.0 for p in plans.values())
    assert d.least_unsafe
    # THEN a command away is sent, not zero, not a hold, not v_b's push: the command as
    # commanded, or the escape (1 m/s straight back) where that ranks above it (an oblique
    # command away gains less clearance)
    assert d.commit in ("candidate", "escape")
    if d.commit == "candidate":
        np.testing.assert_allclose(d.v_safe, v_away, atol=1e-12)
    else:
        np.testing.assert_allclose(d.v_safe, (-filt.config.push_max_mps, 0.0, 0.0), atol=1e-12)
        assert _ranks_above(plans["escape"], plans["candidate"])
    assert d.v_safe[0] < 0.0
    assert d.hold_position_m is None
    assert d.reason is Reason.BACKUP_COMMIT
    # AND both the command away and what was sent rank above zero, the old rule's choice
    assert _ranks_above(plans["candidate"], plans["zero"])
    assert _ranks_above(plans[d.commit], plans["zero"])


# Flight times: until the vehicle is far enough out that a hold passes again (its clearance
# must cover the bias tube's ~1.25 m under a hold: 1.5 m at 1 m/s away after 3 s, at 0.6 m/s
# after 5 s).
@pytest.mark.parametrize(("v_away", "flight_s"), [((-1.0, 0.0, 0.0), 3.0), ((-0.6, 0.8, 0.0), 5.0)])
def test_creeping_px4_v116_flown_in_closed_loop_turns_away_and_leaves(v_away, flight_s):
    # GIVEN px4-v1.16 (its hold backup and estimator tube, not an exact estimate) creeping at
    # 0.5 m/s (its setpoint in flight) towards a wall 0.5 m ahead: clearance 0.25 m, 5 cm
    # outside the hard margin, inside its 0.17 m stopping distance plus the tube
    preset, v0 = "px4-v1.16", 0.5
    params = get_preset(preset)
    model = PredictionModel(params)
    filt = SafetyFilter(FilterConfig(), params)
    radius = params.airframe.vehicle_radius_m
    x = model.hover_state(np.zeros(3))
    x[3] = v0
    cloud = wall_cloud(0.5)
    # WHEN the planner commands away for flight_s, flown in closed loop on the model (latency,
    # the holds the filter sends, PX4's integral)
    decisions, trace, ts = _fly(filt, params, x, cloud, v_away, flight_s, sent=(v0, 0, 0, 0))
    clearance = 0.5 - trace[:, 0] - radius  # the wall is the plane x = 0.5
    # THEN the first setpoint is the command away, as commanded, or the escape straight back
    # (no plan passes)
    assert decisions[0].least_unsafe
    first = decisions[0].v_safe
    escape_v = (-filt.config.push_max_mps, 0.0, 0.0)
    assert np.allclose(first, v_away, atol=1e-12) or np.allclose(first, escape_v, atol=1e-12)
    # AND while no plan passes (the escape), every setpoint sent points away from the wall by
    # at least v_b's push: never zero, never a hold (the planner's command, or v_b's
    # push-out where that ranks first)
    escape = [d for d in decisions if d.least_unsafe]
    assert len(escape) >= 10
    for d in escape:
        assert d.hold_position_m is None
        assert d.commit != "zero"
        assert d.v_safe[0] < 0.0  # the wall's normal is +x
        assert d.v_safe[0] <= d.v_b[0] + 1e-12
    # AND the vehicle stops approaching no later than the backup would have stopped it from
    # 0.5 m/s (its stopping time), goes no deeper than the backup would have (the latency at
    # 0.5 m/s, then the backup's stopping distance), and from the turn on the clearance never
    # decreases while the escape lasts, nor falls below the turn's afterwards
    k_turn = int(np.argmax(trace[:, 3] <= 0.0))
    assert trace[k_turn, 3] <= 0.0
    assert ts[k_turn] <= model.stopping_time_s(v0)
    c0 = clearance[0]
    assert clearance.min() >= c0 - v0 * filt.config.link_latency_s - model.stopping_distance_m(v0)
    k_end = 2 * filt.period_steps * max(i for i, d in enumerate(decisions) if d.least_unsafe)
    assert k_end > k_turn
    assert np.all(np.diff(clearance[k_turn : k_end + 1]) >= -1e-9)
    assert clearance[k_turn:].min() >= clearance[k_turn] - 1e-9
    # AND it leaves the hard margin, where a plan passes again
    assert decisions[-1].h_now_m > 0.0
    assert not decisions[-1].least_unsafe


def test_when_every_other_plan_fails_and_the_escape_passes_it_is_sent():
    # GIVEN the paper preset at 0.2 m/s towards a wall 0.5 m ahead, inside the soft margin,
    # commanded on: the blend, v_b's push-out (-0.3 m/s), zero and v_perf all fail the commit
    # check (brute force)
    filt, d, cloud = _creeping_at_a_wall("paper", 0.5, 0.2, (0.2, 0.0, 0.0))
    plans = _brute_plans(filt, d, cloud)
    assert d.h_now_m >= 0.0
    for name in ("zero", "v_b"):
        assert plans[name]["h_T"] < 0.0, name
    # THEN the escape, 1 m/s straight back from the wall, whose plan passes, is sent: not
    # least unsafe, its commit plan's h_T^Ω >= 0
    assert plans["escape"]["h_T"] >= 0.0
    assert d.commit == "escape"
    assert not d.least_unsafe
    np.testing.assert_allclose(d.v_safe, (-filt.config.push_max_mps, 0.0, 0.0), atol=1e-12)
    assert d.h_commit_m == pytest.approx(plans["escape"]["h_T"], abs=1e-9)
    assert d.reason is Reason.BACKUP_COMMIT
    assert d.hold_position_m is None


def test_when_zero_fails_and_the_command_away_passes_it_is_sent():
    # GIVEN the paper preset creeping at 0.5 m/s towards a wall 0.62 m ahead, the estimate
    # exact: the backup (zero) would enter the hard margin, so λ = 0 and the blend is v_b
    # (a weak push-out), whose plan fails too
    filt, d, cloud = _creeping_at_a_wall("paper", 0.62, 0.5, (-1.0, 0.0, 0.0), EXACT_ESTIMATE)
    plans = _brute_plans(filt, d, cloud)
    assert d.h_T_m < 0.0
    assert d.lambda_ == 0.0
    assert plans["v_b"]["h_T"] < 0.0
    # THEN the command away, whose plan passes the commit check, is sent (the escape; not
    # least unsafe)
    assert plans["candidate"]["h_T"] >= 0.0
    assert not d.least_unsafe
    assert d.least_unsafe_by == ""
    assert d.commit == "candidate"
    np.testing.assert_array_equal(d.v_safe, (-1.0, 0.0, 0.0))
    assert d.h_commit_m == pytest.approx(plans["candidate"]["h_T"], abs=1e-9)
    assert d.hold_position_m is None
    assert d.reason is Reason.BACKUP_BARRIER


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_a_failing_blend_with_a_passing_zero_plan_is_not_least_unsafe(name):
    # GIVEN a fine scan towards a wall across the distance where the blend starts failing:
    # from where h_T^Ω of the backup from 3 m/s is 0 (h_T^Ω moves 1:1 with a wall straight
    # ahead once the wall is outside the tube's cylinder, so a few steps from the
    # level-flight stopping distance locate it), 15 cm on; the paper's commit (one
    # candidate), whose fallbacks this scan reaches (the graded commit finds smaller blends)
    filt, model = preset_rig(name, PAPER_BLEND)
    radius = model.params.airframe.vehicle_radius_m
    x = model.hover_state(np.zeros(3))
    x[3] = 3.0
    probe_m = radius + filt.config.hard_margin_m + stop_distance_m(name, 3.0)
    go = Command(0.0, (5.0, 0.0, 0.0))
    wall_h0_m = probe_m
    for _ in range(4):
        filt.reset()
        wall_h0_m -= filt.step(VehicleState(0.0, x), wall_cloud(wall_h0_m), go, 0.0).h_T_m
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


def _fly(filt: SafetyFilter, params, x, cloud, v_cmd, duration_s: float, sent=None):
    """A small closed loop on the prediction model (the plant), from the 16-state x: the
    filter steps every command period (the cloud re-stamped: always fresh); what it sends
    acts after the link latency (the setpoint before it until then; ``sent`` (4,) at the
    start, the filter is told), holds flown as position setpoints; the plant carries PX4's
    velocity integral, from its steady state for x's velocity (the filter's prior), and the
    filter observes it. Returns (decisions, positions and velocities (n, 6) at every dt,
    times (n,))."""
    plant = PredictionModel(params)
    xs = plant.model_state(x)
    if params.loop == "px4":
        xs[16:18] = params.airframe.drag_coeff_kgps / params.airframe.mass_kg * x[3:5]
    xs[19:22] = x[3:6]  # the derivative filter at rest
    sent = np.zeros(4) if sent is None else np.asarray(sent, dtype=float)
    filt.note_sent(sent)
    lat, per, dt = filt.latency_steps, filt.period_steps, filt.dt_s
    hold_sent = None
    decisions, trace, ts = [], [xs[0:6].copy()], [0.0]
    t = 0.0
    for _ in range(int(round(duration_s / (per * dt)))):
        state = VehicleState(t, xs[0:16], velocity_integral_mps2=xs[16:19], integral_bound_mps2=0)
        d = filt.step(state, CloudSnapshot(t, cloud.index), Command(t, v_cmd), t)
        decisions.append(d)
        for j in range(per):
            cmd, hold = (sent, hold_sent) if j < lat else (d.command, d.hold_position_m)
            xs = plant.step(xs, cmd, dt, hold_position_m=hold)
            trace.append(xs[0:6].copy())
            ts.append(ts[-1] + dt)
        sent, hold_sent = d.command, d.hold_position_m
        t += per * dt
    return decisions, np.array(trace), np.array(ts)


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
    decisions, xs, _ = _fly(filt, params, x, cloud, (-2.0, 0.0, 0.0), 2.0)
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
    # GIVEN the vehicle hovering inside the hard margin of a wall (the preset's estimator tube)
    params = get_preset(preset)
    filt = SafetyFilter(FilterConfig(), params)
    x = PredictionModel(params).hover_state(np.zeros(3))
    cloud = wall_cloud(params.airframe.vehicle_radius_m + clearance_m)
    # WHEN the command points into the wall (up to 72 deg off its normal)
    v = speed_mps * np.array([math.cos(angle_rad), math.sin(angle_rad), 0.0])
    decisions, xs, _ = _fly(filt, params, x, cloud, v, 0.6)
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
    assert "recovering" not in d.to_record()
    if d.least_unsafe:
        # (px4: its hover settles by ~1e-14 m, so zero's h_T^Ω rounds to a hair below 0 and
        # no plan passes) the ranking sends the command away, not zero: no plan enters the
        # margin by a millimetre, their minima tie, and it approaches slowest
        assert d.h_T_m > -1e-9
        assert d.least_unsafe_by == "approach"
        assert d.commit == "candidate"
        np.testing.assert_allclose(d.v_safe, (-2.0, 0.0, 0.0))
    else:
        assert d.commit == "zero"
        assert d.reason is Reason.BACKUP_COMMIT_ZERO
        np.testing.assert_array_equal(d.v_safe, (0.0, 0.0, 0.0))
    # AND a hair inside the margin the recovery rule takes over and sends the command
    cloud_in = CloudSnapshot(0.0, PointIndex.build(np.array([[px - 1e-6, 0.0, 0.0]])))
    filt.reset()
    d_in = filt.step(VehicleState(0.0, x), cloud_in, Command(0.0, (-2.0, 0.0, 0.0)), 0.0)
    assert d_in.recovering
    assert d_in.commit == "candidate"
    np.testing.assert_allclose(d_in.v_safe, (-2.0, 0.0, 0.0))
