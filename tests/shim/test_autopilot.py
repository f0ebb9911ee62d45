"""The PX4-like autopilot state machine, driven with injected time and estimates (no physics).

The mode logic and the type-mask rules are shared by every pairing, so the tests that take the
``pairing`` fixture run for the default ``px4-v1.16`` one, whose autopilot also emits PX4
v1.16's trajectory setpoint (what its position controller receives), and for the ``paper``
cascade: :func:`_flown_velocity` reads the velocity each one flies.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_shim.autopilot import (
    FRAME_BODY_NED,
    FRAME_LOCAL_NED,
    LANDED_IN_AIR,
    LANDED_ON_GROUND,
    LANDED_TAKEOFF,
    PARAM_SPECS,
    RESULT_ACCEPTED,
    RESULT_TEMPORARILY_REJECTED,
    Autopilot,
    BrakeProfile,
    Estimate,
    ParamStore,
    PositionTarget,
    hold_point_distance_m,
)
from sitl_shim.control import PositionHold
from sitl_shim.pairings import DEFAULT_PAIRING
from sitl_shim.pairings import pairing as get_pairing
from sitl_shim.px4_modes import (
    FlightMode,
    MainMode,
    base_mode_flags,
    decode_custom_mode,
    encode_custom_mode,
    mode_from_numbers,
)
from sitl_shim.px4_position_control import POSITION_CONTROL_SPECS, airframe_specs


def _estimate(position=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0), yaw=0.0, landed=True):
    return Estimate(np.array(position, float), np.array(velocity, float), yaw, landed)


def _velocity_target(v, mask=0x05C7, frame=FRAME_LOCAL_NED, yaw=0.0, yaw_rate=0.0):
    return PositionTarget(frame, mask, velocity_ned=tuple(v), yaw_rad=yaw, yaw_rate_radps=yaw_rate)


PAIRINGS = ("px4-v1.16", "paper")


@pytest.fixture(params=PAIRINGS)
def pairing(request) -> str:
    return request.param


def _autopilot(pairing: str = DEFAULT_PAIRING, params: dict | None = None) -> Autopilot:
    """The autopilot as ``Simulation`` builds it for ``pairing``: its parameters (with PX4
    v1.16's position-control and airframe ones) and, for px4-v1.16, its trajectory output."""
    p = get_pairing(pairing)
    px4 = p.position_control == "px4-v1.16"
    specs = POSITION_CONTROL_SPECS + airframe_specs(p.airframe) if px4 else ()
    return Autopilot(ParamStore(params, specs), PositionHold(p.gains), px4_setpoints=px4)


def _flown_velocity(out) -> np.ndarray:
    """The velocity the pairing's controller is given: PX4 v1.16's trajectory setpoint where
    the autopilot emits one, else the cascade's velocity demand."""
    if out.trajectory is None:
        return out.velocity_ned
    return out.trajectory.velocity_ned


def _flying_autopilot(t_s: float = 10.0, pairing: str = DEFAULT_PAIRING) -> Autopilot:
    """An armed autopilot in Hold at 2.5 m, as after a takeoff."""
    ap = _autopilot(pairing)
    ap.update(0.0, _estimate())
    assert ap.arm(0.1).accepted
    ap.update(0.2, _estimate(landed=False, position=(0, 0, -0.5)))
    ap.update(t_s, _estimate(position=(0, 0, -2.5), landed=False))
    return ap


def _stream(ap: Autopilot, t0: float, t1: float, rate_hz: float, v=(1.0, 0.0, 0.0)) -> float:
    """Send setpoints from t0 to t1 at rate_hz, updating the autopilot; return the last time."""
    t = t0
    while t <= t1 + 1e-9:
        ap.offboard_setpoint(t, _velocity_target(v))
        ap.update(t, _estimate(position=(0, 0, -2.5), landed=False))
        t += 1.0 / rate_hz
    return t - 1.0 / rate_hz


# ---------------------------------------------------------------- modes


def test_custom_mode_encoding_matches_px4():
    # GIVEN PX4's custom mode layout (main << 16, sub << 24)
    # THEN offboard is 6 << 16 and AUTO.LOITER is 4 << 16 | 3 << 24
    assert FlightMode.OFFBOARD.custom_mode == 6 << 16
    assert FlightMode.HOLD.custom_mode == (4 << 16) | (3 << 24)
    assert FlightMode.TAKEOFF.custom_mode == (4 << 16) | (2 << 24)
    assert FlightMode.LAND.custom_mode == (4 << 16) | (6 << 24)
    assert FlightMode.RTL.custom_mode == (4 << 16) | (5 << 24)
    assert FlightMode.POSCTL.custom_mode == 3 << 16
    assert FlightMode.MANUAL.custom_mode == 1 << 16
    for mode in FlightMode:
        assert decode_custom_mode(mode.custom_mode) is mode
        assert mode_from_numbers(mode.main_mode, mode.sub_mode) is mode
    assert mode_from_numbers(MainMode.AUTO, 77) is None
    assert mode_from_numbers(math.nan, 0) is None
    with pytest.raises(ValueError, match="0..255"):
        encode_custom_mode(256, 0)
    assert base_mode_flags(FlightMode.HOLD, armed=True) & 128
    assert base_mode_flags(FlightMode.HOLD, armed=False) & 1


# ---------------------------------------------------------------- arming


def test_arming_needs_an_estimate_and_the_ground(pairing):
    # GIVEN an autopilot that has no estimate yet
    ap = _autopilot(pairing)
    # WHEN it is asked to arm THEN it refuses as commander does (temporarily rejected)
    assert ap.arm(0.0).result == RESULT_TEMPORARILY_REJECTED
    assert not ap.prearm_ok(0.0)
    # WHEN an estimate on the ground arrives THEN it is armable and arms
    ap.update(0.1, _estimate())
    assert ap.prearm_ok(0.1)
    assert ap.arm(0.2).result == RESULT_ACCEPTED
    assert ap.armed
    assert ap.mode is FlightMode.HOLD


def test_auto_disarm_when_no_takeoff_follows_arming(pairing):
    # GIVEN an armed vehicle that stays on the ground
    ap = _autopilot(pairing)
    ap.update(0.0, _estimate())
    ap.arm(0.0)
    # WHEN COM_DISARM_PRFLT (10 s) passes THEN it disarms by itself
    ap.update(9.9, _estimate())
    assert ap.armed
    ap.update(10.01, _estimate())
    assert not ap.armed


def test_takeoff_climbs_to_mis_takeoff_alt_then_holds(pairing):
    # GIVEN an armed vehicle on the ground
    ap = _autopilot(pairing)
    ap.update(0.0, _estimate())
    ap.arm(0.0)
    # WHEN takeoff is commanded THEN it demands a climb at no more than MPC_TKO_SPEED
    assert ap.takeoff(0.1).accepted
    out = ap.update(0.2, _estimate())
    assert out.armed
    assert -1.5 - 1e-9 <= _flown_velocity(out)[2] < 0.0
    assert ap.landed_state() == LANDED_TAKEOFF
    # WHEN the estimate reaches 2.5 m THEN it switches to Hold there
    ap.update(3.0, _estimate(position=(0, 0, -2.45), landed=False))
    assert ap.mode is FlightMode.HOLD
    assert ap.landed_state() == LANDED_IN_AIR
    out = ap.update(3.1, _estimate(position=(0, 0, -2.45), landed=False))
    assert out.velocity_ned[2] < 0.0  # still closing the last 5 cm
    if out.trajectory is not None:  # PX4 v1.16: Hold gives its position loop the point
        np.testing.assert_allclose(out.trajectory.position_ned, [0.0, 0.0, -2.5])
        np.testing.assert_allclose(out.trajectory.velocity_ned, 0.0)


def test_land_descends_and_disarms_after_touchdown(pairing):
    ap = _flying_autopilot(pairing=pairing)
    # WHEN land is commanded THEN it descends at MPC_LAND_SPEED
    assert ap.land(11.0).accepted
    out = ap.update(11.1, _estimate(position=(0, 0, -2.0), landed=False))
    assert _flown_velocity(out)[2] == pytest.approx(0.7)
    # WHEN it touches down THEN it disarms after COM_DISARM_LAND (2 s), not before
    ap.update(14.0, _estimate(landed=True))
    assert ap.landed_state() == LANDED_ON_GROUND
    ap.update(15.9, _estimate(landed=True))
    assert ap.armed
    ap.update(16.01, _estimate(landed=True))
    assert not ap.armed


def test_disarm_in_air_is_refused_unless_forced(pairing):
    ap = _flying_autopilot(pairing=pairing)
    assert ap.disarm(11.0).result == RESULT_TEMPORARILY_REJECTED
    assert ap.armed
    assert ap.disarm(11.0, force=True).accepted
    assert not ap.armed


# ---------------------------------------------------------------- offboard


def test_offboard_is_denied_without_a_setpoint_stream(pairing):
    # GIVEN a hovering vehicle and no setpoints
    ap = _flying_autopilot(pairing=pairing)
    # WHEN offboard is requested THEN it is refused and the mode is unchanged
    assert ap.set_mode(10.0, FlightMode.OFFBOARD).result == RESULT_TEMPORARILY_REJECTED
    assert ap.mode is FlightMode.HOLD
    # WHEN setpoints arrive at only 1 Hz THEN it is still refused
    for k in range(4):
        ap.offboard_setpoint(10.0 + k, _velocity_target((1, 0, 0)))
    assert ap.set_mode(13.0, FlightMode.OFFBOARD).result == RESULT_TEMPORARILY_REJECTED


def test_offboard_is_allowed_after_streaming_above_2hz(pairing):
    ap = _flying_autopilot(pairing=pairing)
    # GIVEN setpoints streaming at 4 Hz for one second
    t = _stream(ap, 10.0, 11.0, 4.0)
    # WHEN offboard is requested THEN it is accepted and the velocity is flown
    assert ap.set_mode(t, FlightMode.OFFBOARD).accepted
    out = ap.update(t + 0.01, _estimate(position=(0, 0, -2.5), landed=False))
    np.testing.assert_allclose(_flown_velocity(out), [1.0, 0.0, 0.0])


def test_offboard_stream_that_stopped_half_a_second_ago_is_not_enough(pairing):
    ap = _flying_autopilot(pairing=pairing)
    t = _stream(ap, 10.0, 11.0, 10.0)
    # WHEN the newest setpoint is older than 0.5 s THEN the switch is refused
    assert ap.set_mode(t + 0.51, FlightMode.OFFBOARD).result == RESULT_TEMPORARILY_REJECTED


@pytest.mark.parametrize("loss_timeout_s", [1.0, 0.3, 2.5])
def test_offboard_loss_failsafe_timing(loss_timeout_s, pairing):
    # GIVEN a vehicle in offboard with COM_OF_LOSS_T set
    ap = _autopilot(pairing, {"COM_OF_LOSS_T": loss_timeout_s})
    ap.update(0.0, _estimate())
    ap.arm(0.0)
    ap.update(1.0, _estimate(position=(0, 0, -2.5), landed=False))
    last = _stream(ap, 1.0, 2.0, 20.0)
    assert ap.set_mode(last, FlightMode.OFFBOARD).accepted
    eps = 1e-3
    hover = _estimate(position=(0, 0, -2.5), landed=False)
    # WHEN no setpoint arrives for COM_OF_LOSS_T - eps THEN it is still in offboard
    ap.update(last + loss_timeout_s - eps, hover)
    assert ap.mode is FlightMode.OFFBOARD
    assert not ap.in_failsafe
    # WHEN COM_OF_LOSS_T + eps has passed THEN it has fallen back to Hold (position hold)
    ap.update(last + loss_timeout_s + eps, hover)
    assert ap.mode is FlightMode.HOLD
    assert ap.in_failsafe
    assert ap.counters.offboard_losses == 1
    out = ap.update(last + loss_timeout_s + 0.1, hover)
    np.testing.assert_allclose(_flown_velocity(out), 0.0, atol=1e-9)
    assert any("Offboard signal lost" in text for _, text in ap.drain_statustexts())
    # WHEN setpoints resume THEN it is back in offboard (PX4: a mode fallback, the user's
    # intention stays offboard), and the velocity is flown again
    t = _stream(ap, last + 2.0, last + 2.5, 20.0)
    assert ap.mode is FlightMode.OFFBOARD
    assert not ap.in_failsafe
    out = ap.update(t + 0.01, hover)
    np.testing.assert_allclose(_flown_velocity(out), [1.0, 0.0, 0.0])


def test_a_mode_change_during_the_offboard_failsafe_ends_the_offboard_intention(pairing):
    ap = _flying_autopilot(pairing=pairing)
    last = _stream(ap, 10.0, 11.0, 20.0)
    assert ap.set_mode(last, FlightMode.OFFBOARD).accepted
    hover = _estimate(position=(0, 0, -2.5), landed=False)
    ap.update(last + 1.5, hover)
    assert ap.mode is FlightMode.HOLD
    # WHEN the user asks for Hold explicitly THEN returning setpoints no longer take over
    assert ap.set_mode(last + 1.6, FlightMode.HOLD).accepted
    _stream(ap, last + 2.0, last + 3.0, 20.0)
    assert ap.mode is FlightMode.HOLD


@pytest.mark.parametrize(("action", "mode"), [(4, FlightMode.LAND), (3, FlightMode.RTL)])
def test_offboard_loss_action_follows_com_obl_rc_act(action, mode, pairing):
    ap = _autopilot(pairing, {"COM_OBL_RC_ACT": action})
    ap.update(0.0, _estimate())
    ap.arm(0.0)
    last = _stream(ap, 1.0, 2.0, 20.0)
    ap.set_mode(last, FlightMode.OFFBOARD)
    ap.update(last + 1.1, _estimate(position=(20, 0, -2.5), landed=False))
    assert ap.mode is mode


def test_hold_brakes_to_the_pre_projected_stop_point():
    # (the cascade's Hold; PX4 v1.16's brakes along a jerk-limited profile, below)
    # GIVEN a vehicle flying north at 3 m/s in offboard
    ap = _flying_autopilot(pairing="paper")
    last = _stream(ap, 10.0, 11.0, 20.0, v=(3.0, 0.0, 0.0))
    ap.set_mode(last, FlightMode.OFFBOARD)
    # WHEN it switches to Hold at x = 5 m THEN it holds 3^2 / (2 MPC_ACC_HOR) = 1.5 m further
    ap.update(last + 0.01, _estimate(position=(5, 0, -2.5), velocity=(3, 0, 0), landed=False))
    ap.set_mode(last + 0.02, FlightMode.HOLD)
    out = ap.update(last + 0.03, _estimate(position=(6.5, 0, -2.5), landed=False))
    np.testing.assert_allclose(out.velocity_ned, 0.0, atol=1e-9)


def test_px4_v116_hold_brakes_along_a_jerk_limited_profile_to_its_stop_point():
    # GIVEN PX4 v1.16's autopilot flying north at 3 m/s in offboard
    ap = _flying_autopilot(pairing="px4-v1.16")
    last = _stream(ap, 10.0, 11.0, 20.0, v=(3.0, 0.0, 0.0))
    ap.set_mode(last, FlightMode.OFFBOARD)
    flying = _estimate(position=(5, 0, -2.5), velocity=(3, 0, 0), landed=False)
    t0 = last + 0.01
    ap.update(t0, flying)
    # WHEN it switches to Hold at x = 5 m (the brake starts from the newest estimate)
    ap.set_mode(t0, FlightMode.HOLD)
    start = ap.update(t0, flying).trajectory
    # THEN its position controller is given the brake from the current state: 3 m/s north
    np.testing.assert_allclose(start.position_ned, [5.0, 0.0, -2.5], atol=1e-9)
    np.testing.assert_allclose(start.velocity_ned, [3.0, 0.0, 0.0], atol=1e-9)
    # AND the brake ends at PX4's pre-projected stop point v (v / (2 MPC_ACC_HOR) + 0.6 s)
    # further on (3 m/s, 3 m/s^2: 1.5 + 1.8 m), at rest, and holds there
    accel = ap.params["MPC_ACC_HOR"]
    length = hold_point_distance_m(3.0, accel)
    assert length == pytest.approx(3.3)
    profile = BrakeProfile(3.0, accel, ap.params["MPC_JERK_AUTO"], length_m=length)
    end = ap.update(t0 + profile.duration_s + 0.01, flying).trajectory
    np.testing.assert_allclose(end.position_ned, [8.3, 0.0, -2.5], atol=1e-9)
    np.testing.assert_allclose(end.velocity_ned, 0.0, atol=1e-9)
    # AND on the way the speed falls monotonically (no overshoot of the brake)
    speeds = [
        ap.update(t0 + t, flying).trajectory.velocity_ned[0]
        for t in np.linspace(0.0, profile.duration_s, 20)
    ]
    assert all(b <= a + 1e-12 for a, b in zip(speeds, speeds[1:], strict=False))


# ---------------------------------------------------------------- type masks and frames


def _offboard_with(
    target: PositionTarget, yaw=0.0, position=(0.0, 0.0, -2.5), pairing=DEFAULT_PAIRING
):
    ap = _flying_autopilot(pairing=pairing)
    for k in range(5):
        assert ap.offboard_setpoint(10.0 + 0.05 * k, target).accepted
    assert ap.set_mode(10.2, FlightMode.OFFBOARD).accepted
    return ap, ap.update(10.21, _estimate(position=position, yaw=yaw, landed=False))


@pytest.mark.parametrize("mask", [0x05C7, 0x09C7, 0x0DC7])
def test_velocity_only_masks_fly_the_velocity(mask, pairing):
    target = _velocity_target((1.0, -2.0, 0.5), mask=mask, yaw=0.0, yaw_rate=0.3)
    _, out = _offboard_with(target, pairing=pairing)
    np.testing.assert_allclose(_flown_velocity(out), [1.0, -2.0, 0.5])
    if mask == 0x05C7:  # yaw ignored: the yaw rate is flown
        assert out.yaw_rate_radps == pytest.approx(0.3)
    else:  # yaw given (0x09C7) or both ignored (0x0DC7): hold/track heading 0
        assert out.yaw_rate_radps == pytest.approx(0.0)


def test_yaw_target_is_tracked_within_the_auto_yaw_rate_limit(pairing):
    target = _velocity_target((0.0, 0.0, 0.0), mask=0x09C7, yaw=1.0)
    _, out = _offboard_with(target, pairing=pairing)
    assert 0.0 < out.yaw_rate_radps <= math.radians(45.0) + 1e-12


def test_body_ned_rotates_velocity_by_yaw_only(pairing):
    # GIVEN a vehicle heading east (yaw 90 deg) and a body-frame forward velocity
    ap = _flying_autopilot(pairing=pairing)
    ap.update(10.0, _estimate(position=(0, 0, -2.5), yaw=math.pi / 2, landed=False))
    target = _velocity_target((2.0, 0.0, -0.5), frame=FRAME_BODY_NED, mask=0x0DC7)
    for k in range(5):
        ap.offboard_setpoint(10.0 + 0.05 * k, target)
    ap.set_mode(10.2, FlightMode.OFFBOARD)
    out = ap.update(10.21, _estimate(position=(0, 0, -2.5), yaw=math.pi / 2, landed=False))
    # THEN it flies east, and the vertical component is not rotated
    np.testing.assert_allclose(_flown_velocity(out), [0.0, 2.0, -0.5], atol=1e-9)


def test_position_target_goes_through_the_position_loop():
    # (the cascade's P law; PX4 v1.16 gets the fields themselves, next test)
    target = PositionTarget(FRAME_LOCAL_NED, 0x0DF8, position_ned=(3.0, 0.0, -2.5))
    _, out = _offboard_with(target, pairing="paper")
    expected = PositionHold(get_pairing("paper").gains).velocity_command(
        np.array([0.0, 0.0, -2.5]), np.array([3.0, 0.0, -2.5])
    )
    np.testing.assert_allclose(out.velocity_ned, expected)


_NAN3 = [math.nan] * 3


@pytest.mark.parametrize(
    ("mask", "position", "velocity", "acceleration"),
    [
        (0x0DC7, _NAN3, [1.0, -2.0, 0.5], _NAN3),  # velocity only (position NaN)
        (0x0DF8, [3.0, 1.0, -2.5], _NAN3, _NAN3),  # position only
        (0x0DC0, [3.0, 1.0, -2.5], [1.0, -2.0, 0.5], _NAN3),  # position + velocity ff
        (0x0C07, _NAN3, [1.0, -2.0, 0.5], [0.5, 0.25, -0.1]),  # velocity + acceleration ff
        (0x0DFB, [math.nan, math.nan, -2.5], _NAN3, _NAN3),  # altitude only
    ],
    ids=["velocity", "position", "position+velocity", "velocity+acceleration", "altitude"],
)
def test_px4_v116_gets_the_setpoint_fields_the_type_mask_uses(
    mask, position, velocity, acceleration
):
    # GIVEN PX4 v1.16's autopilot WHEN an offboard setpoint uses some fields by its type mask
    target = PositionTarget(
        FRAME_LOCAL_NED, mask, position_ned=(3.0, 1.0, -2.5), velocity_ned=(1.0, -2.0, 0.5),
        acceleration_ned=(0.5, 0.25, -0.1),
    )  # fmt: skip
    _, out = _offboard_with(target, pairing="px4-v1.16")
    # THEN its position controller gets exactly those, NaN where the mask ignores them
    np.testing.assert_array_equal(out.trajectory.position_ned, position)
    np.testing.assert_array_equal(out.trajectory.velocity_ned, velocity)
    np.testing.assert_array_equal(out.trajectory.acceleration_ned, acceleration)


@pytest.mark.parametrize(
    "target",
    [
        _velocity_target((math.nan, 0.0, 0.0)),
        _velocity_target((0.0, math.inf, 0.0)),
        _velocity_target((0.0, 0.0, 0.0), mask=0x05C7, yaw_rate=math.nan),
        _velocity_target((1.0, 0.0, 0.0), frame=6),
        _velocity_target((1.0, 0.0, 0.0), frame=7),  # LOCAL_OFFSET_NED: PX4 refuses it
        _velocity_target((1.0, 0.0, 0.0), frame=9),  # BODY_OFFSET_NED: PX4 refuses it
        PositionTarget(FRAME_LOCAL_NED, 0x0C3F | 512, acceleration_ned=(1.0, 0.0, 0.0)),
        PositionTarget(FRAME_BODY_NED, 0x0DF8, position_ned=(3.0, 0.0, -2.5)),
        PositionTarget(FRAME_LOCAL_NED, 0x0FFF),
    ],
)
def test_bad_setpoints_are_rejected_and_counted(target, pairing):
    ap = _autopilot(pairing)
    ap.update(0.0, _estimate())
    assert not ap.offboard_setpoint(0.0, target).accepted
    assert ap.counters.setpoints_rejected == 1
    assert not ap.offboard_available(0.0)


def test_body_ned_uses_velocity_only_when_all_three_components_are_given(pairing):
    # GIVEN a BODY_NED setpoint that ignores vz (PX4: then the whole velocity is ignored)
    ap = _autopilot(pairing)
    ap.update(0.0, _estimate())
    partial = _velocity_target((1.0, 0.0, 0.0), frame=FRAME_BODY_NED, mask=0x05C7 | 32)
    assert not ap.offboard_setpoint(0.0, partial).accepted
    # while LOCAL_NED keeps the components that are given
    partial_local = _velocity_target((1.0, 0.0, 0.0), frame=FRAME_LOCAL_NED, mask=0x05C7 | 32)
    assert ap.offboard_setpoint(0.0, partial_local).accepted
    # and a FORCE bit with no acceleration in use is harmless, as in PX4
    assert ap.offboard_setpoint(0.0, _velocity_target((1.0, 0.0, 0.0), mask=0x05C7 | 512)).accepted


def test_nan_in_an_ignored_field_is_fine(pairing):
    # PX4 ignores the fields the mask ignores, whatever they hold
    target = PositionTarget(
        FRAME_LOCAL_NED, 0x0DC7, position_ned=(math.nan,) * 3, velocity_ned=(1.0, 0.0, 0.0)
    )
    ap = _autopilot(pairing)
    ap.update(0.0, _estimate())
    assert ap.offboard_setpoint(0.0, target).accepted


@settings(max_examples=60, deadline=None)
@given(
    v=st.tuples(*[st.floats(-30, 30, allow_nan=False)] * 3),
    yaw=st.floats(-math.pi, math.pi),
    frame=st.sampled_from([FRAME_LOCAL_NED, FRAME_BODY_NED]),
)
def test_offboard_velocity_demand_respects_px4_speed_limits(v, yaw, frame):
    # (the cascade's demand; PX4 v1.16's position controller limits its own velocity setpoint)
    # GIVEN any velocity setpoint in either frame
    ap = _flying_autopilot(pairing="paper")
    ap.update(10.0, _estimate(position=(0, 0, -2.5), yaw=yaw, landed=False))
    target = _velocity_target(v, frame=frame, mask=0x05C7)
    for k in range(5):
        ap.offboard_setpoint(10.0 + 0.05 * k, target)
    ap.set_mode(10.2, FlightMode.OFFBOARD)
    out = ap.update(10.21, _estimate(position=(0, 0, -2.5), yaw=yaw, landed=False))
    # THEN the demand is finite and within MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP / _DN
    assert np.all(np.isfinite(out.velocity_ned))
    assert math.hypot(out.velocity_ned[0], out.velocity_ned[1]) <= 12.0 + 1e-9
    assert -3.0 - 1e-9 <= out.velocity_ned[2] <= 1.5 + 1e-9
    # and the horizontal speed is the commanded one when within the limit (yaw-only rotation)
    speed = math.hypot(v[0], v[1])
    if speed <= 12.0:
        assert math.hypot(*out.velocity_ned[:2]) == pytest.approx(speed, abs=1e-9)


# ---------------------------------------------------------------- position mode and params


def test_position_mode_needs_sticks_and_falls_back_to_hold_without_them(pairing):
    ap = _flying_autopilot(pairing=pairing)
    assert ap.set_mode(10.0, FlightMode.POSCTL).result == RESULT_TEMPORARILY_REJECTED
    ap.manual_control(10.0, 500.0, 0.0, 500.0, 0.0)  # half forward stick
    assert ap.set_mode(10.0, FlightMode.POSCTL).accepted
    out = ap.update(10.01, _estimate(position=(0, 0, -2.5), landed=False))
    assert _flown_velocity(out)[0] == pytest.approx(5.0)  # half of MPC_VEL_MANUAL
    ap.update(10.6, _estimate(position=(0, 0, -2.5), landed=False))
    assert ap.mode is FlightMode.HOLD


def test_manual_mode_is_refused(pairing):
    ap = _flying_autopilot(pairing=pairing)
    assert not ap.set_mode(10.0, FlightMode.MANUAL).accepted


def test_param_store_validates_names_and_ranges():
    store = ParamStore()
    assert store["MIS_TAKEOFF_ALT"] == 2.5
    assert store["COM_OF_LOSS_T"] == 1.0
    assert store.set("COM_OBL_RC_ACT", 4.4) == 4.0  # int32 parameters are whole numbers
    with pytest.raises(ValueError, match="MPC_XY_VEL_MAX"):
        store.set("MPC_XY_VEL_MAX", 1000.0)
    with pytest.raises(ValueError, match="MIS_TAKEOFF_ALT"):
        store.set("MIS_TAKEOFF_ALT", math.nan)
    with pytest.raises(KeyError, match="NOPE"):
        store.set("NOPE", 1.0)
    assert len({spec.name for spec in PARAM_SPECS}) == len(PARAM_SPECS)
    for spec in PARAM_SPECS:
        assert spec.low <= spec.default <= spec.high
        assert len(spec.name) <= 16  # MAVLink param_id


def test_px4_v116_parameters_are_validated_with_their_names_and_ranges():
    # GIVEN the parameter store of the px4-v1.16 pairing (PX4's MPC_* and SIH's airframe)
    store = _autopilot("px4-v1.16").params
    # THEN PX4 v1.16's defaults are there beside the common ones
    assert store["MPC_XY_VEL_P_ACC"] == 1.8
    assert store["MPC_XY_VEL_I_ACC"] == 0.4
    assert store["MPC_Z_VEL_I_ACC"] == 2.0
    assert store["MIS_TAKEOFF_ALT"] == 2.5
    # AND an out-of-range value or an unknown name is refused, naming it (and its range)
    with pytest.raises(ValueError, match=r"MPC_XY_VEL_I_ACC.*60"):
        store.set("MPC_XY_VEL_I_ACC", 100.0)
    with pytest.raises(KeyError, match="MPC_NOPE"):
        store.set("MPC_NOPE", 1.0)
    # AND every spec is consistent and fits a MAVLink param_id
    for spec in store.specs:
        assert spec.low <= spec.default <= spec.high, spec
        assert len(spec.name) <= 16
    # AND the paper's cascade does not know them
    assert "MPC_XY_VEL_I_ACC" not in _autopilot("paper").params
