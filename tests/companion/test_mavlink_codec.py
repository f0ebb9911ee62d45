"""MavlinkCodec framing, robustness, signing and message builders (sans I/O, fake links)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from companion.codecs import mavlink_codec as mc
from companion.codecs.mavlink_codec import MavlinkCodec

KEY = bytes(range(32))
NOW_UNIX_S = 1.75e9


def _planner(**kwargs) -> MavlinkCodec:
    return MavlinkCodec(245, 190, **kwargs)


def _unknown_id_frame() -> bytes:
    # A MAVLink 2 frame with message id 0x00FFFE (not in common.xml); CRC is not checked for
    # ids the receiver does not know (it has no CRC-extra for them).
    payload = b"\x01\x02"
    header = bytes([0xFD, len(payload), 0, 0, 7, 42, 1]) + (0xFFFE).to_bytes(3, "little")
    return header + payload + b"\x00\x00"


# -- framing ----------------------------------------------------------------------------------


def test_several_frames_in_one_datagram_are_all_returned():
    # GIVEN a planner-side codec that packs three messages into one datagram
    tx, rx = _planner(), MavlinkCodec()
    datagram = b"".join(
        tx.encode(m)
        for m in (
            mc.heartbeat(),
            mc.velocity_setpoint(1000, 1, 1, [1.0, -2.0, 0.5], 0.25),
            mc.named_value_float(5, "bs_lambda", 0.5),
        )
    )
    # WHEN the daemon feeds the datagram
    msgs = rx.feed(datagram)
    # THEN all three come out in order, with the sender's ids, and nothing is counted as bad
    assert [m.get_type() for m in msgs] == [
        "HEARTBEAT",
        "SET_POSITION_TARGET_LOCAL_NED",
        "NAMED_VALUE_FLOAT",
    ]
    assert all(m.get_srcSystem() == 245 and m.get_srcComponent() == 190 for m in msgs)
    assert rx.stats["frames"] == 3
    assert sum(v for k, v in rx.stats.items() if k not in ("frames", "bytes")) == 0


def test_encode_advances_the_sequence_number():
    # GIVEN a codec WHEN it encodes two messages THEN their sequence numbers are consecutive
    tx, rx = MavlinkCodec(), MavlinkCodec()
    a, b = rx.feed(tx.encode(mc.heartbeat()) + tx.encode(mc.heartbeat()))
    assert (b.get_seq() - a.get_seq()) % 256 == 1


def test_bad_crc_is_counted_and_the_next_frame_survives():
    # GIVEN two frames where a payload byte of the first is corrupted
    tx, rx = _planner(), MavlinkCodec()
    first = bytearray(tx.encode(mc.heartbeat()))
    second = tx.encode(mc.velocity_setpoint(1, 1, 1, [0.0, 0.0, 0.0]))
    first[12] ^= 0xFF
    # WHEN fed as one datagram
    msgs = rx.feed(bytes(first) + second)
    # THEN the corrupted frame is dropped and counted, the second one is returned
    assert [m.get_type() for m in msgs] == ["SET_POSITION_TARGET_LOCAL_NED"]
    assert rx.stats["bad_crc"] == 1


def test_unknown_message_id_is_counted_and_dropped():
    rx = MavlinkCodec()
    tx = _planner()
    msgs = rx.feed(_unknown_id_frame() + tx.encode(mc.heartbeat()))
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"]
    assert rx.stats["unknown_id"] == 1


def test_truncated_frame_in_a_datagram_does_not_swallow_the_next_datagram():
    # GIVEN a datagram that ends in the middle of a frame
    tx, rx = _planner(), MavlinkCodec()
    whole = tx.encode(mc.heartbeat())
    # WHEN it is fed, followed by a complete datagram
    first = rx.feed(whole + whole[:5])
    second = rx.feed(tx.encode(mc.heartbeat()))
    # THEN the partial frame is counted as truncated and the next datagram parses cleanly
    assert len(first) == 1
    assert rx.stats["truncated"] == 1
    assert len(second) == 1


def test_stream_mode_reassembles_frames_split_across_reads():
    # GIVEN a serial-like stream codec and one frame split in three reads
    tx, rx = _planner(), MavlinkCodec(datagram=False)
    frame = tx.encode(mc.velocity_setpoint(7, 1, 1, [3.0, 0.0, 0.0]))
    # WHEN the pieces arrive one by one
    out = rx.feed(frame[:4]) + rx.feed(frame[4:20]) + rx.feed(frame[20:])
    # THEN exactly one message comes out, nothing is counted as truncated
    assert len(out) == 1
    assert out[0].vx == pytest.approx(3.0)
    assert rx.stats["truncated"] == 0


def test_garbage_before_a_frame_is_counted():
    tx, rx = _planner(), MavlinkCodec()
    msgs = rx.feed(b"hello world" + tx.encode(mc.heartbeat()))
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"]
    assert rx.stats["garbage"] >= 1


def test_passthrough_bytes_are_the_received_frame_verbatim():
    # GIVEN frames from a planner, one of them signed by a signing planner
    plain = _planner()
    signer = _planner(signing_key=KEY)
    signer.set_signing_time(NOW_UNIX_S)
    frames = [plain.encode(mc.heartbeat()), signer.encode(mc.heartbeat())]
    rx = MavlinkCodec()
    # WHEN the daemon parses them with feed_raw
    got = rx.feed_raw(b"".join(frames))
    # THEN each raw buffer equals the bytes that were sent, signature included
    assert [raw for _msg, raw in got] == frames
    assert [mc.passthrough_bytes(m) for m, _ in got] == frames


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_random_bytes_never_raise(data):
    # GIVEN any bytes WHEN fed THEN feed returns a list and counts what it saw
    rx = MavlinkCodec(signing_key=KEY)
    out = rx.feed(data)
    assert isinstance(out, list)
    assert rx.stats["bytes"] == len(data)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=80), st.integers(min_value=0, max_value=200), st.integers(0, 255))
def test_corrupted_valid_stream_never_raises(prefix, position, value):
    tx = _planner()
    stream = bytearray(
        prefix
        + tx.encode(mc.heartbeat())
        + tx.encode(mc.velocity_setpoint(0, 1, 1, [1.0, 1.0, 1.0]))
        + tx.encode(mc.statustext("x" * 60)[0])
    )
    stream[position % len(stream)] = value
    rx = MavlinkCodec(datagram=False)
    for i in range(0, len(stream), 17):
        assert isinstance(rx.feed(bytes(stream[i : i + 17])), list)


# -- signing ----------------------------------------------------------------------------------


def _signed_link(**rx_kwargs):
    good = _planner(signing_key=KEY)
    good.set_signing_time(NOW_UNIX_S)
    rx = MavlinkCodec(signing_key=KEY, **rx_kwargs)
    rx.set_signing_time(NOW_UNIX_S)
    return good, rx


def test_signed_link_accepts_correct_signatures_and_rejects_wrong_ones():
    # GIVEN a daemon link with a key, a correctly signed planner and one with another key
    good, rx = _signed_link()
    wrong = _planner(signing_key=bytes(32))
    wrong.set_signing_time(NOW_UNIX_S)
    setpoint = mc.velocity_setpoint(0, 1, 1, [5.0, 0.0, 0.0])
    # WHEN each sends a setpoint
    accepted = rx.feed(good.encode(setpoint))
    rejected = rx.feed(wrong.encode(setpoint))
    # THEN only the correctly signed one is returned; the other is counted as a bad signature
    assert len(accepted) == 1
    assert accepted[0].vx == pytest.approx(5.0)
    assert rejected == []
    assert rx.stats["bad_signature"] == 1


def test_signed_link_rejects_unsigned_setpoints():
    _good, rx = _signed_link()
    out = rx.feed(_planner().encode(mc.velocity_setpoint(0, 1, 1, [5.0, 0.0, 0.0])))
    assert out == []
    assert rx.stats["unsigned_rejected"] == 1


def test_signed_link_rejects_a_replayed_frame():
    # GIVEN a correctly signed frame that was accepted once
    good, rx = _signed_link()
    frame = good.encode(mc.velocity_setpoint(0, 1, 1, [1.0, 0.0, 0.0]))
    assert len(rx.feed(frame)) == 1
    # WHEN an attacker replays the same bytes THEN its old timestamp gets it rejected
    assert rx.feed(frame) == []
    assert rx.stats["bad_signature"] == 1


def test_forged_future_timestamp_cannot_lock_out_the_genuine_planner():
    # GIVEN an attacker using the planner's ids, a wrong key and a timestamp years ahead
    good, rx = _signed_link()
    forger = _planner(signing_key=bytes(32))
    forger.set_signing_time(NOW_UNIX_S + 10 * 365 * 86400)
    # WHEN the forged frame arrives before the planner's next genuine one
    assert rx.feed(forger.encode(mc.heartbeat())) == []
    out = rx.feed(good.encode(mc.velocity_setpoint(0, 1, 1, [1.0, 0.0, 0.0])))
    # THEN the genuine frame is still accepted (the forgery did not move the stream's clock)
    assert len(out) == 1
    assert rx.stats["bad_signature"] == 1


def test_new_stream_more_than_a_minute_old_is_rejected():
    # GIVEN a receiver whose signing clock is at NOW and a sender 2 minutes behind
    _good, rx = _signed_link()
    late = _planner(signing_key=KEY)
    late.set_signing_time(NOW_UNIX_S - 120.0)
    assert rx.feed(late.encode(mc.heartbeat())) == []
    # WHEN it is only 30 s behind THEN it is a plausible new stream and accepted
    recent = MavlinkCodec(246, 190, signing_key=KEY)
    recent.set_signing_time(NOW_UNIX_S - 30.0)
    assert len(rx.feed(recent.encode(mc.heartbeat()))) == 1


def test_allow_unsigned_whitelist_admits_only_listed_ids():
    # GIVEN a link that admits unsigned RADIO_STATUS only
    _good, rx = _signed_link(allow_unsigned={mavlink.MAVLINK_MSG_ID_RADIO_STATUS})
    plain = _planner()
    radio = mavlink.MAVLink_radio_status_message(200, 180, 50, 10, 12, 0, 0)
    # WHEN unsigned RADIO_STATUS and an unsigned setpoint arrive
    out = rx.feed(plain.encode(radio)) + rx.feed(
        plain.encode(mc.velocity_setpoint(0, 1, 1, [1.0, 0.0, 0.0]))
    )
    # THEN only RADIO_STATUS passes
    assert [m.get_type() for m in out] == ["RADIO_STATUS"]


def test_allow_unsigned_never_admits_setpoints_or_wrong_signatures():
    # GIVEN a signed link that admits unsigned frames (migration setting)
    _good, rx = _signed_link(allow_unsigned=True)
    wrong = _planner(signing_key=bytes(32))
    wrong.set_signing_time(NOW_UNIX_S)
    plain = _planner()
    setpoint = mc.velocity_setpoint(0, 1, 1, [1.0, 0.0, 0.0])
    # WHEN an unsigned heartbeat, an unsigned setpoint and a wrongly signed heartbeat arrive
    out = rx.feed(plain.encode(mc.heartbeat()))
    out += rx.feed(plain.encode(setpoint))
    out += rx.feed(wrong.encode(mc.heartbeat()))
    # THEN only the unsigned heartbeat passes, and it is marked as not signed
    assert [m.get_type() for m in out] == ["HEARTBEAT"]
    assert not MavlinkCodec.was_signed(out[0])
    assert rx.stats["unsigned_rejected"] == 1
    assert rx.stats["bad_signature"] == 1


def test_verified_frames_are_marked_signed():
    good, rx = _signed_link()
    (msg,) = rx.feed(good.encode(mc.heartbeat()))
    assert MavlinkCodec.was_signed(msg)


def test_signed_codec_signs_outgoing_frames():
    tx = MavlinkCodec(signing_key=KEY)
    tx.set_signing_time(NOW_UNIX_S)
    frame = tx.encode(mc.heartbeat())
    assert frame[2] & 0x01  # MAVLINK_IFLAG_SIGNED
    assert tx.signing
    assert tx.signing_timestamp > 0


def test_signing_time_never_moves_back():
    tx = MavlinkCodec(signing_key=KEY)
    tx.set_signing_time(NOW_UNIX_S)
    stamp = tx.signing_timestamp
    tx.set_signing_time(NOW_UNIX_S - 100.0)
    assert tx.signing_timestamp == stamp
    with pytest.raises(ValueError, match="after 2015"):
        tx.set_signing_time(1.0e9)


def test_parse_signing_key():
    assert mc.parse_signing_key(KEY.hex()) == KEY
    assert mc.parse_signing_key("0x" + KEY.hex().upper()) == KEY
    with pytest.raises(ValueError, match="64 hex digits"):
        mc.parse_signing_key("abcd")
    with pytest.raises(ValueError, match="hex digits"):
        mc.parse_signing_key("z" * 64)


@pytest.mark.parametrize("kwargs", [{"source_system": 0}, {"source_component": 256}])
def test_bad_ids_raise(kwargs):
    with pytest.raises(ValueError, match="must be an integer"):
        MavlinkCodec(**kwargs)


# -- builders ---------------------------------------------------------------------------------


def _round_trip(msg):
    (out,) = MavlinkCodec().feed(MavlinkCodec(source_component=191).encode(msg))
    return out


def test_heartbeat_is_an_onboard_controller_not_an_autopilot():
    hb = _round_trip(mc.heartbeat())
    assert hb.type == 18
    assert hb.autopilot == 8
    assert hb.get_srcComponent() == 191
    assert hb.system_status == mavlink.MAV_STATE_ACTIVE


def test_velocity_setpoint_fields():
    sp = _round_trip(mc.velocity_setpoint(2**32 + 5, 1, 1, [1.5, -2.0, 0.25], -0.5))
    assert sp.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
    assert sp.type_mask == 0x05C7
    assert sp.time_boot_ms == 5  # wraps at 2^32
    assert (sp.vx, sp.vy, sp.vz, sp.yaw_rate) == pytest.approx((1.5, -2.0, 0.25, -0.5))
    with pytest.raises(ValueError, match="finite"):
        mc.velocity_setpoint(0, 1, 1, [math.nan, 0.0, 0.0])


def test_position_setpoint_is_a_hold_or_a_moving_hold():
    # A hold: position and yaw rate used, velocity ignored (PX4: MPC_XY_P (p_sp - p))
    hold = _round_trip(mc.position_setpoint(7, 1, 1, [1.0, -2.0, -3.0], 0.25))
    assert hold.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
    assert hold.type_mask == 0x05F8
    assert (hold.x, hold.y, hold.z, hold.yaw_rate) == pytest.approx((1.0, -2.0, -3.0, 0.25))
    # A moving hold: the velocity is used too, as the feed-forward
    moving = _round_trip(mc.position_setpoint(7, 1, 1, [1.0, -2.0, -3.0], 0.0, [-0.2, 0.1, 0.0]))
    assert moving.type_mask == 0x05C0
    assert (moving.vx, moving.vy, moving.vz) == pytest.approx((-0.2, 0.1, 0.0))
    with pytest.raises(ValueError, match="finite"):
        mc.position_setpoint(0, 1, 1, [0.0, 0.0, 0.0], 0.0, [math.inf, 0.0, 0.0])


def test_set_message_interval_asks_for_the_rate_in_microseconds():
    cmd = _round_trip(mc.set_message_interval(1, 1, mavlink.MAVLINK_MSG_ID_ODOMETRY, 100.0))
    assert cmd.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL == 511
    assert cmd.param1 == mavlink.MAVLINK_MSG_ID_ODOMETRY
    assert cmd.param2 == pytest.approx(10_000.0)
    off = mc.set_message_interval(1, 1, mavlink.MAVLINK_MSG_ID_ODOMETRY, 0.0)
    assert off.param2 == -1.0


def test_timesync_round_trip():
    ts = _round_trip(mc.timesync(0, 123_456_789_000))
    assert (ts.tc1, ts.ts1) == (0, 123_456_789_000)


def test_timesync_request_reply_and_offset():
    # GIVEN our request sent at local t = 1000 ns and a peer whose clock is 5000 ns ahead
    request = _round_trip(mc.timesync(0, 1_000))
    # WHEN the peer answers at its time 6100 (local 1100) and the reply lands at local 1200
    reply = mc.timesync_reply(request, 6_100)
    # THEN the estimate recovers the offset and the round trip
    offset, rtt = mc.timesync_estimate(_round_trip(reply), 1_200)
    assert (offset, rtt) == (5_000, 200)
    assert mc.timesync_reply(reply, 7_000) is None  # replies are not answered
    with pytest.raises(ValueError, match="request"):
        mc.timesync_estimate(request, 1_200)
    with pytest.raises(ValueError, match="before"):
        mc.timesync_estimate(reply, 500)


def test_short_statustext_is_one_unchunked_message():
    (msg,) = mc.statustext("Backstop: intervention", mavlink.MAV_SEVERITY_WARNING)
    out = _round_trip(msg)
    assert out.id == 0
    assert out.severity == mavlink.MAV_SEVERITY_WARNING
    assert mc.statustext_chunks([out]) == "Backstop: intervention"


@pytest.mark.parametrize(("length", "chunks"), [(50, 1), (51, 2), (100, 3), (120, 3)])
def test_long_statustext_is_chunked_and_reassembles(length, chunks):
    # GIVEN a text of `length` characters
    text = "".join(chr(ord("a") + i % 26) for i in range(length))
    # WHEN it is split and sent
    msgs = [_round_trip(m) for m in mc.statustext(text, chunk_id=7)]
    # THEN the chunk count follows the NUL-termination rule, ids agree, text reassembles
    assert len(msgs) == chunks
    if chunks > 1:
        assert {m.id for m in msgs} == {7}
        assert [m.chunk_seq for m in msgs] == list(range(chunks))
    assert mc.statustext_chunks(reversed(msgs)) == text


def test_statustext_is_capped():
    msgs = mc.statustext("y" * 5000, max_chunks=4)
    assert len(msgs) == 4
    assert mc.statustext_chunks(msgs).endswith("...")


def test_named_value_float():
    out = _round_trip(mc.named_value_float(10, "bs_h", 1.25))
    assert out.name == "bs_h"
    assert out.value == pytest.approx(1.25)
    assert math.isnan(_round_trip(mc.named_value_float(10, "bs_h", math.inf)).value)
    with pytest.raises(ValueError, match="10 ASCII"):
        mc.named_value_float(0, "much_too_long_name", 0.0)


def test_obstacle_distance_bins_points_by_bearing():
    # GIVEN obstacles 2 m ahead, 3 m to the right, 1.41 m behind-left (FRD body frame)
    pts = np.array([[2.0, 0.0, 0.0], [0.0, 3.0, 0.2], [-1.0, -1.0, -0.5], [2.5, 0.1, 0.0]])
    # WHEN the message is built
    od = _round_trip(mc.obstacle_distance(pts, 1_000_000, max_distance_m=40.0))
    # THEN bins are clockwise from the nose, 5 degrees wide, nearest point per bin, in cm
    assert od.frame == mavlink.MAV_FRAME_BODY_FRD
    assert od.sensor_type == mavlink.MAV_DISTANCE_SENSOR_LASER
    assert od.increment_f == pytest.approx(5.0)
    assert od.angle_offset == 0.0
    assert len(od.distances) == 72
    assert od.distances[0] == 200
    assert od.distances[18] == 300  # 90 deg: right
    assert od.distances[45] == 141  # -135 deg = 225 deg
    empty = [i for i in range(72) if i not in (0, 18, 45)]
    assert all(od.distances[i] == od.max_distance + 1 for i in empty)


def test_obstacle_distance_ignores_points_above_and_below_and_beyond_range():
    pts = np.array([[1.0, 0.0, -3.0], [60.0, 0.0, 0.0], [math.nan, 0.0, 0.0]])
    od = mc.obstacle_distance(pts, 0, max_distance_m=40.0, max_abs_z_m=1.0)
    assert set(od.distances) == {4001}


def test_obstacle_distance_flu_input_and_unknown_bins_and_min_clamp():
    # GIVEN a point 0.05 m to the LEFT in FLU and bin 10 marked unknown
    unknown = np.zeros(72, dtype=bool)
    unknown[10] = True
    od = mc.obstacle_distance(
        np.array([[0.0, 0.05, 0.0]]), 0, convention="flu", min_distance_m=0.2, unknown_bins=unknown
    )
    # THEN it lands in the 270 degree bin, clamped to min_distance; bin 10 reads UINT16_MAX
    assert od.distances[54] == 20
    assert od.distances[10] == 65535


def test_obstacle_distance_rejects_bad_arguments():
    with pytest.raises(ValueError, match="shape"):
        mc.obstacle_distance(np.zeros((3, 2)), 0)
    with pytest.raises(ValueError, match="max_distance_m"):
        mc.obstacle_distance(np.zeros((0, 3)), 0, max_distance_m=700.0)


def test_stats_keys_are_documented_counters():
    assert set(MavlinkCodec().stats) == set(mc.STATS_KEYS)
