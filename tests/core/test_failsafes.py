"""Fail-safes of the safety filter at their exact boundaries, with injected time (DESIGN §5).

Convention (documented in safety_filter): an age equal to its maximum still passes; the
maximum plus 1e-9 s fails. Ages are now_s - stamp_s; a stamp that far in the future fails
the same way. The boundary tests use now_s = 0 so that the ages are exact in floating point.
Every test that runs the filter runs it once per model preset (``sorted(PRESETS)``, so presets
added later are covered), each with its recommended horizon.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.decision import FAILSAFE_REASONS, Decision, Reason
from companion.core.filter_config import FilterConfig
from companion.core.model import PredictionModel
from companion.core.params import PRESETS, get_preset
from companion.core.safety_filter import CloudSnapshot, Command, SafetyFilter, VehicleState
from companion.core.spatial_index import PointIndex
from tests.core import _worlds

CFG = FilterConfig()  # the fail-safe fields do not depend on the preset; the horizon does
EPS = 1e-9
FAR_WALL = PointIndex.build(_worlds.wall(30.0).points(0.2))
NEAR_WALL = PointIndex.build(_worlds.wall(1.5).points(0.05))
GO = (2.0, 0.0, 0.0)


class Rig:
    """One preset's filter (CFG, the preset's recommended horizon) and hover state."""

    def __init__(self, name: str) -> None:
        self.params = get_preset(name)
        self.filt = SafetyFilter(CFG, self.params)
        self.hover = PredictionModel(self.params).hover_state(np.zeros(3))

    def new_filter(self) -> SafetyFilter:
        return SafetyFilter(CFG, self.params)

    def step(self, state_stamp=0.0, cloud_stamp=0.0, cmd_stamp=0.0, now=0.0, *, x=None, v=GO,
             yaw=0.0, cloud=FAR_WALL, filt=None):  # fmt: skip
        """One filter step from a fresh filter state (``filt``: that filter, as it is)."""
        if filt is None:
            filt = self.filt
            filt.reset()
        return filt.step(
            VehicleState(state_stamp, self.hover if x is None else x),
            None if cloud is None else CloudSnapshot(cloud_stamp, cloud),
            None if v is None else Command(cmd_stamp, v, yaw),
            now,
        )


@pytest.fixture(scope="module", params=sorted(PRESETS))
def rig(request) -> Rig:
    return Rig(request.param)


def assert_backup(d, reason):
    assert d.reason is reason
    np.testing.assert_array_equal(d.v_safe, (0.0, 0.0, 0.0))
    assert d.yaw_rate_safe == 0.0
    assert d.lambda_ == 0.0
    assert d.intervening


# ---------------------------------------------------------------------------- cloud


def test_no_cloud_commands_the_backup(rig):
    # GIVEN no cloud yet WHEN a command arrives THEN backup, NO_CLOUD, v_des recorded
    d = rig.step(cloud=None)
    assert_backup(d, Reason.NO_CLOUD)
    np.testing.assert_array_equal(d.v_des, GO)


def test_cloud_age_exactly_at_max_passes_and_just_over_fails(rig):
    now = 0.0  # ages are then exact: now - (now - a) == a
    # GIVEN a cloud exactly cloud_max_age_s old THEN the filter runs (inflated margins)
    ok = rig.step(now, now - CFG.cloud_max_age_s, now, now)
    assert ok.reason is not Reason.STALE_CLOUD
    assert ok.commit == "candidate"
    # GIVEN a cloud 1e-9 s older THEN backup, STALE_CLOUD
    assert_backup(rig.step(now, now - CFG.cloud_max_age_s - EPS, now, now), Reason.STALE_CLOUD)
    # GIVEN a stamp that far in the future THEN also STALE_CLOUD
    assert_backup(rig.step(now, now + CFG.cloud_max_age_s + EPS, now, now), Reason.STALE_CLOUD)


def test_stale_cloud_resumes_when_a_fresh_one_arrives(rig):
    filt = rig.new_filter()
    stale = rig.step(5.0, 0.0, 5.0, 5.0, filt=filt)
    assert stale.reason is Reason.STALE_CLOUD
    fresh = rig.step(5.0, 5.0, 5.0, 5.0, filt=filt)
    assert fresh.reason is Reason.PASS
    np.testing.assert_array_equal(fresh.v_safe, GO)


def test_ageing_cloud_inflates_margins_linearly_beyond_the_soft_age(rig):
    now = 0.0
    # GIVEN the same scene with a cloud at the soft age and older
    at_soft = rig.step(now, now - CFG.cloud_stale_soft_s, now, now, cloud=NEAR_WALL)
    older = rig.step(now, now - CFG.cloud_stale_soft_s - 0.2, now, now, cloud=NEAR_WALL)
    # THEN no inflation at the soft age, (age - soft) * rate beyond, and h shrinks by it
    assert at_soft.margin_inflation_m == 0.0
    assert older.margin_inflation_m == pytest.approx(0.2 * CFG.stale_margin_rate_mps)
    assert older.h_now_m == pytest.approx(at_soft.h_now_m - older.margin_inflation_m)
    assert older.h_T_m < at_soft.h_T_m


def test_empty_cloud_is_free_space(rig):
    d = rig.step(cloud=PointIndex.empty())
    assert d.reason is Reason.PASS
    assert d.nearest_point is None
    assert d.nearest_distance_m == math.inf


def test_cloud_without_an_index_counts_as_no_cloud(rig):
    d = rig.filt.step(
        VehicleState(0.0, rig.hover), CloudSnapshot(0.0, object()), Command(0.0, GO), 0.0
    )
    assert_backup(d, Reason.NO_CLOUD)


# ---------------------------------------------------------------------------- state


def test_state_age_exactly_at_max_passes_and_just_over_fails(rig):
    now = 0.0
    ok = rig.step(now - CFG.state_max_age_s, now, now, now)
    assert ok.reason is Reason.PASS
    assert_backup(rig.step(now - CFG.state_max_age_s - EPS, now, now, now), Reason.STALE_STATE)
    assert_backup(rig.step(now + CFG.state_max_age_s + EPS, now, now, now), Reason.STALE_STATE)


@pytest.mark.parametrize(
    ("index", "value"),
    [
        (0, math.nan),
        (3, math.inf),
        (8, -math.inf),
        (1, 1e9),
        (4, 1e9),
        (7, 0.5 * math.pi),
        (6, 4.0),
        (10, 1e4),
        (13, 1e9),
    ],
)
def test_invalid_state_commands_zero_velocity(rig, index, value):
    # GIVEN a NaN/inf/absurd state component (or a pitch at the Euler singularity)
    x = rig.hover.copy()
    x[index] = value
    # THEN zero velocity, INVALID_STATE
    assert_backup(rig.step(x=x), Reason.INVALID_STATE)


def test_state_with_non_finite_stamp_is_invalid(rig):
    assert_backup(rig.step(state_stamp=math.nan), Reason.INVALID_STATE)


def test_none_state_is_invalid(rig):
    d = rig.filt.step(None, CloudSnapshot(0.0, FAR_WALL), Command(0.0, GO), 0.0)
    assert_backup(d, Reason.INVALID_STATE)


# ---------------------------------------------------------------------------- command


def test_no_command_means_zero_desired_velocity(rig):
    d = rig.step(v=None)
    assert d.reason is Reason.NO_COMMAND
    np.testing.assert_array_equal(d.v_des, (0.0, 0.0, 0.0))
    np.testing.assert_array_equal(d.v_safe, (0.0, 0.0, 0.0))
    assert not d.intervening


def test_command_age_exactly_at_timeout_passes_and_just_over_times_out(rig):
    now = 0.0
    ok = rig.step(now, now, now - CFG.command_timeout_s, now)
    assert ok.reason is Reason.PASS
    np.testing.assert_array_equal(ok.v_safe, GO)
    late = rig.step(now, now, now - CFG.command_timeout_s - EPS, now)
    assert late.reason is Reason.NO_COMMAND
    np.testing.assert_array_equal(late.v_des, (0.0, 0.0, 0.0))
    future = rig.step(now, now, now + CFG.command_timeout_s + EPS, now)
    assert future.reason is Reason.NO_COMMAND


def test_no_command_near_a_wall_inside_the_soft_margin_pushes_out(rig):
    # GIVEN the vehicle 0.3 m from a wall (inside the soft margin), no command (each preset
    # with its estimator tube)
    d = rig.step(v=None, cloud=PointIndex.build(_worlds.wall(0.55).points(0.05)))
    # THEN v_des = 0 and the backup target v_b moves it away from the wall: through the
    # blend, or (px4-v1.16: its tube grows 0.2 m over the commit hold, so no plan passes this
    # close, the hold's neither) as the least unsafe, the escape (push_max straight back)
    # dipping less than v_b's push and the hold
    np.testing.assert_array_equal(d.v_des, (0.0, 0.0, 0.0))
    if d.least_unsafe:
        assert d.commit == "escape"
        assert d.reason is Reason.BACKUP_COMMIT
        assert d.hold_position_m is None
    else:
        assert d.reason is Reason.NO_COMMAND
    assert d.v_safe[0] < 0.0
    assert d.intervening


@pytest.mark.parametrize(
    "v", [(math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (1e9, 0.0, 0.0), (0.0, 0.0, -101.0)]
)
def test_invalid_command_gets_the_backup_and_says_so(rig, v):
    d = rig.step(v=v)
    assert d.reason is Reason.INVALID_COMMAND
    np.testing.assert_array_equal(d.v_des, (0.0, 0.0, 0.0))
    np.testing.assert_array_equal(d.v_safe, (0.0, 0.0, 0.0))
    assert np.all(np.isfinite(d.command))


def test_non_finite_yaw_rate_is_invalid(rig):
    d = rig.step(yaw=math.nan)
    assert d.reason is Reason.INVALID_COMMAND
    assert d.yaw_rate_safe == 0.0


def test_fast_finite_commands_are_clamped_to_max_speed_and_yaw_rate(rig):
    d = rig.step(v=(6.0, 8.0, 0.0), yaw=-5.0)
    assert d.command_clamped
    assert np.linalg.norm(d.v_des) == pytest.approx(CFG.max_speed_mps)
    np.testing.assert_allclose(d.v_des, (3.0, 4.0, 0.0))
    assert d.yaw_rate_des == -CFG.max_yaw_rate_radps
    assert np.linalg.norm(d.v_safe) <= CFG.max_speed_mps + 1e-9


# ---------------------------------------------------------------------------- time and misc


def test_non_finite_now_is_a_caller_bug(rig):
    with pytest.raises(ValueError, match="now_s"):
        rig.filt.step(VehicleState(0.0, rig.hover), None, None, math.nan)


def test_deadline_missed_decision_is_the_backup():
    # GIVEN a missed deadline, with a non-finite desired velocity and yaw rate on record
    d = Decision.backup(1.25, Reason.DEADLINE_MISSED, (math.nan, 0.0, 0.0), math.inf)
    # THEN it is the backup (zero velocity), it counts as a fail-safe, the filter did not run
    assert_backup(d, Reason.DEADLINE_MISSED)
    assert d.is_failsafe
    assert Reason.DEADLINE_MISSED in FAILSAFE_REASONS
    assert d.commit == "none"
    assert d.now_s == 1.25
    np.testing.assert_array_equal(d.command, np.zeros(4))
    # AND the non-finite inputs are recorded as zeros, so the decision record stays finite
    np.testing.assert_array_equal(d.v_des, (0.0, 0.0, 0.0))
    assert d.yaw_rate_des == 0.0
    rec = d.to_record()
    assert rec["reason"] == "deadline_missed"
    assert rec["v_des"] == [0.0, 0.0, 0.0]
    assert rec["yr_des"] == 0.0


_any_float = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-10.0, 10.0),
    st.sampled_from([0.0, 1e9, -1e9, 1e308]),
)


@settings(max_examples=150, deadline=None)
@given(
    st.lists(_any_float, min_size=16, max_size=16),
    st.lists(_any_float, min_size=3, max_size=3),
    _any_float,
    st.floats(-2.0, 2.0),
)
def test_any_garbage_gives_a_finite_bounded_command(rig, x_vals, v_vals, yaw, skew_s):
    # GIVEN arbitrary (often non-finite or absurd) state and command values and clock skews
    x = rig.hover.copy()
    for i, val in enumerate(x_vals):
        if i % 3 == 0:  # keep some components physical so the filter sometimes runs
            x[i] = val
    d = rig.filt.step(
        VehicleState(skew_s, x), CloudSnapshot(0.0, NEAR_WALL), Command(-skew_s, v_vals, yaw), 0.0
    )
    # THEN the command sent is finite and within max speed (plus the push-out speed)
    assert np.all(np.isfinite(d.command))
    assert np.linalg.norm(d.v_safe) <= CFG.max_speed_mps + CFG.push_max_mps + 1e-9
    assert abs(d.yaw_rate_safe) <= CFG.max_yaw_rate_radps
    if d.reason in FAILSAFE_REASONS:
        np.testing.assert_array_equal(d.v_safe, (0.0, 0.0, 0.0))
    json_ready = d.to_record()
    assert json_ready["reason"] == d.reason.value
