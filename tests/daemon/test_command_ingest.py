"""Command ingest: setpoint kinds, P law, allow-list, Twist, sticks, timeout boundary."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.config import PilotConfig, PlannerConfig
from companion.daemon.command_ingest import MAX_KINDS, MORE_KINDS, CommandIngest

TIMEOUT_S = 0.5


def _ingest(**planner) -> CommandIngest:
    pilot = PilotConfig(manual_control=True)
    return CommandIngest(dataclasses.replace(PlannerConfig(), **planner), pilot, TIMEOUT_S)


def _sp(mask, frame=1, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), yr=0.0):
    return mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, frame, mask, *pos, *vel, *acc, 0.0, yr
    )


def test_local_ned_velocity_becomes_core_command():
    # GIVEN a MAVSDK-style velocity setpoint N 5, E 1, D -0.5, yaw rate 0.2 (frame 1, 0x05C7)
    ing = _ingest()
    out = ing.on_setpoint(_sp(0x05C7, vel=(5.0, 1.0, -0.5), yr=0.2), 245, 10.0, 0.0)
    # THEN accepted, and the core command is (n, -e, -d) with a counter-clockwise yaw rate
    assert out.accepted
    assert out.kind == "velocity"
    assert out.statustext is None
    cmd = ing.command(10.0, None)
    np.testing.assert_allclose(cmd.v_des, [5.0, -1.0, 0.5])
    assert cmd.yaw_rate == pytest.approx(-0.2)
    assert cmd.stamp_s == 10.0


def test_body_ned_velocity_is_rotated_by_the_vehicle_yaw():
    # GIVEN frame 8 forward 2 m/s with the vehicle facing east (NED yaw 90 deg)
    ing = _ingest()
    assert ing.on_setpoint(
        _sp(0x0DC7, frame=8, vel=(2.0, 0.0, 0.0)), 245, 0.0, math.pi / 2
    ).accepted
    # THEN the command is 2 m/s east: core -y
    np.testing.assert_allclose(ing.command(0.0, None).v_des, [0.0, -2.0, 0.0], atol=1e-12)
    # AND without a known yaw frame 8 is rejected, with one STATUSTEXT for that kind
    out = ing.on_setpoint(_sp(0x0DC7, frame=8, vel=(2.0, 0.0, 0.0)), 245, 0.0, None)
    assert not out.accepted
    assert out.statustext


def test_position_target_is_a_speed_limited_p_law_from_the_current_position():
    # GIVEN a position target 10 m north, gain 1/s, limit 2 m/s
    ing = _ingest(position_gain_per_s=1.0, position_max_speed_mps=2.0)
    assert ing.on_setpoint(_sp(0x0DF8, pos=(10.0, 0.0, -2.0)), 245, 0.0, 0.0).kind == "position"
    # WHEN far away THEN the speed is limited; WHEN close THEN proportional (evaluated now)
    far = ing.command(0.1, np.array([0.0, 0.0, -2.0]))
    np.testing.assert_allclose(far.v_des, [2.0, 0.0, 0.0])
    near = ing.command(0.2, np.array([9.5, 0.0, -2.0]))
    np.testing.assert_allclose(near.v_des, [0.5, 0.0, 0.0])
    assert ing.command(0.2, None) is None  # no position yet: nothing to steer with


@pytest.mark.parametrize(
    ("mask", "frame"),
    [(0x0C38, 1), (0x0DC1, 1), (0x05C7, 7), (0x05C7, 9), (0x0FFF, 1)],
    ids=["acceleration", "mixed-axes", "local-offset", "body-offset", "nothing"],
)
def test_other_kinds_are_dropped_once_per_kind(mask, frame):
    ing = _ingest()
    first = ing.on_setpoint(_sp(mask, frame=frame), 245, 0.0, 0.0)
    again = ing.on_setpoint(_sp(mask, frame=frame), 245, 0.0, 0.0)
    # THEN dropped both times, counted twice, STATUSTEXT only the first time
    assert not first.accepted
    assert first.statustext
    assert "dropped" in first.statustext
    assert not again.accepted
    assert again.statustext is None
    assert sum(ing.dropped_kinds.values()) == 2
    assert ing.command(0.0, None) is None


def test_a_sweep_of_type_masks_is_counted_but_announced_and_named_boundedly():
    # GIVEN a sender sweeping 2000 type masks in an unsupported frame (a fuzzer)
    ing = _ingest()
    texts = [ing.on_setpoint(_sp(mask, frame=7), 245, 0.0, 0.0).statustext for mask in range(2000)]
    # THEN every one is counted, at most MAX_KINDS kinds are named (the rest lumped) and at
    # most MAX_KINDS texts go out, the last saying the rest are only counted
    assert ing.counters["dropped_rejected"] == 2000
    assert sum(ing.dropped_kinds.values()) == 2000
    assert len(ing.dropped_kinds) == MAX_KINDS + 1
    assert ing.dropped_kinds[MORE_KINDS] == 2000 - MAX_KINDS
    announced = [t for t in texts if t]
    assert len(announced) == MAX_KINDS + 1
    assert "counted" in announced[-1]


def test_nan_velocity_is_rejected():
    ing = _ingest()
    out = ing.on_setpoint(_sp(0x0DC7, vel=(math.nan, 0.0, 0.0)), 245, 0.0, 0.0)
    assert not out.accepted
    assert ing.counters["dropped_rejected"] == 1


def test_unfiltered_setpoint_messages_are_dropped_once():
    ing = _ingest()
    assert ing.on_other_setpoint_message("SET_ATTITUDE_TARGET", 245).statustext
    assert ing.on_other_setpoint_message("SET_ATTITUDE_TARGET", 245).statustext is None
    assert ing.counters["dropped_message"] == 2


def test_allow_list():
    # GIVEN only system 245 allowed WHEN system 7 sends setpoints THEN dropped, one notice
    ing = _ingest(allowed_system_ids=(245,))
    first = ing.on_setpoint(_sp(0x0DC7, vel=(1.0, 0.0, 0.0)), 7, 0.0, 0.0)
    assert not first.accepted
    assert first.kind == "not_allowed"
    assert "7" in first.statustext
    assert ing.on_setpoint(_sp(0x0DC7, vel=(1.0, 0.0, 0.0)), 7, 0.0, 0.0).statustext is None
    assert ing.on_setpoint(_sp(0x0DC7, vel=(1.0, 0.0, 0.0)), 245, 0.0, 0.0).accepted
    assert ing.counters["not_allowed"] == 2


def test_timeout_boundary():
    # GIVEN a command at t = 1
    ing = _ingest()
    ing.on_setpoint(_sp(0x0DC7, vel=(1.0, 0.0, 0.0)), 245, 1.0, 0.0)
    # THEN an age equal to the timeout passes, one just beyond gives no command (v_des = 0)
    assert ing.command(1.0 + TIMEOUT_S, None) is not None
    assert ing.command(1.0 + TIMEOUT_S + 1e-9, None) is None
    # and a stamp from the future by more than the timeout is refused too
    assert ing.command(1.0 - TIMEOUT_S - 1e-9, None) is None
    assert ing.age_s(1.25) == pytest.approx(0.25)
    # the status names no source once the command has timed out (the last one is kept)
    assert ing.source_at(1.0 + TIMEOUT_S) != "none"
    assert ing.source_at(1.0 + TIMEOUT_S + 1e-9) == "none"
    assert ing.source_at(None) == "none"


def test_twist_flu_body_rotated_by_yaw():
    # GIVEN cmd_vel forward 1 m/s, turning left 0.5 rad/s, vehicle facing east
    ing = _ingest()
    out = ing.on_twist(np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.5]), 0.0, math.pi / 2)
    assert out.accepted
    assert ing.source == "zenoh"
    cmd = ing.command(0.0, None)
    np.testing.assert_allclose(cmd.v_des, [0.0, -1.0, 0.0], atol=1e-12)
    assert cmd.yaw_rate == pytest.approx(0.5)
    # a body-frame Twist without a known yaw is rejected and counted
    assert not ing.on_twist(np.ones(3), np.zeros(3), 0.0, None).accepted


def test_manual_control_like_position_mode():
    # GIVEN full forward pitch stick, centred throttle, vehicle facing north
    ing = _ingest()
    stick = mavlink.MAVLink_manual_control_message(1, 1000, 0, 500, 0, 0)
    assert ing.on_manual_control(stick, 255, 0.0, 0.0).accepted
    np.testing.assert_allclose(ing.command(0.0, None).v_des, [3.0, 0.0, 0.0], atol=1e-12)
    # WHEN the pilot mapping is off THEN sticks are ignored (counted)
    off = CommandIngest(PlannerConfig(), PilotConfig(manual_control=False), TIMEOUT_S)
    assert not off.on_manual_control(stick, 255, 0.0, 0.0).accepted
