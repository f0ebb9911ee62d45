"""The MAVLink fuzz benchmark (``sitl_shim.harness.fuzz_mavlink``): the fuzzer makes what it
claims, the setpoint check names each violation, the runtime survives the fuzz in process
(fake links, injected time), and a small run through the processes (``e2e``)."""

from __future__ import annotations

import json
import math
from collections import deque

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_shim.harness import fuzz_mavlink as fz
from tests.daemon._runtime_fakes import Peer, fake_runtime, odometry, with_far_wall


def _fuzzer(seed: int = 0) -> fz.FrameFuzzer:
    return fz.FrameFuzzer(seed, fz.PLANNER_ID, fz.AUTOPILOT_ID, deque(maxlen=256))


def _parse(frame: bytes):
    msgs = mavlink.MAVLink(None).parse_buffer(frame)
    assert msgs, frame
    return msgs[0]


def test_the_sweep_covers_every_type_mask_and_frame_value_with_valid_frames():
    # GIVEN 65 536 frames of the setpoint sweep
    f = _fuzzer()
    seen = [_parse(f.frame("setpoint_sweep")) for _ in range(65536)]
    # THEN each is a well-formed SET_POSITION_TARGET_LOCAL_NED (checksum and all), and
    # together they carry every type mask and every frame value, NaN and inf among the fields
    assert {m.get_type() for m in seen} == {"SET_POSITION_TARGET_LOCAL_NED"}
    assert {m.type_mask for m in seen} == set(range(65536))
    assert {m.coordinate_frame for m in seen} == set(fz.FRAME_VALUES)
    values = [m.vx for m in seen]
    assert any(math.isnan(v) for v in values)
    assert any(math.isinf(v) for v in values)


def test_categories_are_what_they_say_and_commands_never_reach_the_vehicle():
    f = _fuzzer(1)
    # GIVEN frames of the typed categories THEN each parses with a valid checksum
    for kind in ("setpoint_hostile", "other_setpoint", "spoofed"):
        for _ in range(300):
            assert _parse(f.frame(kind)).get_type() != "BAD_DATA", kind
    hostile = [_parse(f.frame("setpoint_hostile")) for _ in range(300)]
    assert {m.coordinate_frame for m in hostile} == {1, 8}
    assert {m.type_mask for m in hostile} <= set(fz.ACCEPTED_MASKS)
    # AND random-payload messages with a target field (but setpoints) are addressed to no
    # existing system: never the vehicle (1) nor a broadcast (0)
    targets = []
    for _ in range(3000):
        m = _parse(f.frame("random_message"))
        if m.get_type() in ("BAD_DATA", "UNKNOWN") or m.get_msgId() in fz.SETPOINT_IDS:
            continue
        for field in ("target_system", "target"):
            if field in m.get_fieldnames():
                targets.append(getattr(m, field))
    assert len(targets) > 100
    assert min(targets) >= 2
    # AND a datagram never holds more frames than asked for, and the seed reproduces it
    data, kinds = _fuzzer(7).datagram(3)
    assert 1 <= len(kinds) <= 3
    assert _fuzzer(7).datagram(3) == (data, kinds)


def _backstop_setpoint(
    vx: float, vz: float = 0.0, mask: int = fz.VELOCITY_MASK, src=None, x: float = 0.0
):
    mav = mavlink.MAVLink(None, *(src or fz.BACKSTOP_ID))
    msg = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, mask, x, 0, 0, vx, 0, vz, 0, 0, 0, 0, 0.5
    )
    return _parse(bytes(msg.pack(mav)))


def test_setpoint_violation_names_what_is_wrong():
    def check(msg):
        return fz.setpoint_violation(msg, 5.0, 2.0)

    # GIVEN Backstop's own velocity setpoint within the limits THEN no violation
    assert check(_backstop_setpoint(3.0, 4.0)) is None
    # WHEN it is too fast, not finite, not a velocity mask, not Backstop's, another kind
    assert check(_backstop_setpoint(4.0, 3.1)) == "too_fast"
    assert check(_backstop_setpoint(math.nan)) == "non_finite"
    assert check(_backstop_setpoint(1.0, mask=0x0DF8)) == "not_velocity"
    # AND its backup's holds (a point, or a point moving at a feed-forward) are its own too,
    # judged the same way
    assert check(_backstop_setpoint(0.0, mask=0x05F8, x=3.0)) is None
    assert check(_backstop_setpoint(-0.2, mask=0x05C0, x=3.0)) is None
    assert check(_backstop_setpoint(0.0, mask=0x05F8, x=math.inf)) == "non_finite"
    assert check(_backstop_setpoint(6.0, mask=0x05C0, x=3.0)) == "too_fast"
    assert check(_backstop_setpoint(1.0, src=fz.PLANNER_ID)) == "not_backstop"
    attitude = mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.5)
    assert check(attitude) == "unfiltered_kind"
    # THEN the guard violations are those that let an unfiltered setpoint through
    assert "too_fast" not in fz.GUARD_VIOLATIONS
    assert {"non_finite", "not_velocity", "not_backstop", "unfiltered_kind"} <= fz.GUARD_VIOLATIONS


def test_the_runtime_survives_the_fuzz_and_sends_only_guarded_setpoints():
    # GIVEN the runtime on fake links with a state, a far wall and sticks on
    rt = fake_runtime("[pilot]\nmanual_control = true\n")
    rt._handle("autopilot", Peer(1, 1)(odometry(1.0)), 1.0)
    with_far_wall(rt, 1.0)
    history: deque = deque(maxlen=256)
    fuzzers = {
        "autopilot": fz.FrameFuzzer(3, fz.AUTOPILOT_ID, fz.PLANNER_ID, history),
        "planner0": fz.FrameFuzzer(4, fz.PLANNER_ID, fz.AUTOPILOT_ID, history),
    }
    # WHEN 20 000 fuzzed frames arrive at each endpoint, with control steps between them
    frames = dict.fromkeys(fuzzers, 0)
    t_s, next_step_s = 1.0, 1.0
    while min(frames.values()) < 20_000:
        for name, fuzzer in fuzzers.items():
            data, kinds = fuzzer.datagram(20_000 - frames[name])
            frames[name] += len(kinds)
            rt._handle(name, data, t_s)  # an exception here fails the test
        t_s += 0.001
        if t_s >= next_step_s:
            rt.control_step(t_s)
            next_step_s = t_s + rt.period_s
    rt._housekeeping(t_s)
    # THEN no handler raised, and every setpoint sent towards the autopilot was Backstop's
    # own finite velocity setpoint: nothing unfiltered, no fuzzed setpoint forwarded
    assert rt.counters["handler_errors"] == 0
    to_autopilot = rt.links["autopilot"].messages()
    setpoints = [m for m in to_autopilot if m.get_msgId() in fz.SETPOINT_IDS]
    assert len(setpoints) > 100
    verdicts = [fz.setpoint_violation(m, math.inf, math.inf) for m in setpoints]
    assert verdicts == [None] * len(setpoints)
    # AND the rejections are counted, the fuzzed commands reached the filter, the loops were
    # caught, and the status document stays small (every table in it is bounded)
    doc = rt.status_document(t_s)
    counters = doc["counters"]
    assert counters["mavlink"]["planner0"]["bad_crc"] > 0
    assert counters["mavlink"]["planner0"]["garbage"] > 0
    assert counters["command"]["dropped_rejected"] > 0
    assert counters["command"]["velocity"] > 0
    assert counters["router"]["duplicates"] > 0
    assert counters["router"]["ids_on_several_endpoints"] > 0
    assert len(json.dumps(doc)) < 20_000


@pytest.mark.e2e
def test_a_small_fuzz_run_through_the_processes(tmp_path):
    # GIVEN shim and daemon as processes WHEN 3000 fuzzed frames reach each endpoint
    report = fz.run(3000, 5, tmp_path, flight=False)
    # THEN nothing crashed, no unguarded setpoint reached the autopilot side, the daemon read
    # every fuzzed datagram, and its counters show the rejections
    assert report["crashes"] == 0, (tmp_path / "daemon.log").read_text()[-3000:]
    assert report["daemon_alive_after_fuzz"]
    assert report["guard_violations"] == 0, report["setpoints_by_phase"]
    assert report["setpoints_by_phase"]["fuzz"]["setpoints_checked"] > 10
    for name in ("autopilot", "planner0"):
        ep = report["endpoints"][name]
        assert ep["frames"] == 3000
        assert ep["socket_drops"] == 0, ep
        assert ep["markers_lost"] == 0, ep
    planner = report["endpoints"]["planner0"]
    assert planner["daemon_bytes_read"] == planner["bytes_sent"]
    counters = report["counters_after_fuzz"]
    assert counters["mavlink"]["autopilot"]["bad_crc"] > 0
    assert counters["command"]["dropped_rejected"] > 0
    assert counters["router"]["duplicates"] > 0
