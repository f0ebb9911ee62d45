"""MAVLink 2 bytes <-> pymavlink messages, sans I/O (DESIGN §2, §4 "MAVLink").

:class:`MavlinkCodec` wraps one ``pymavlink`` ``MAVLink(None)`` object (dialect ``common``,
MAVLink 2, imported from ``pymavlink.dialects.v20`` so the ``MAVLINK20`` / ``MAVLINK_DIALECT``
environment variables that ``mavutil`` reads cannot change it). One codec per link: it owns
that link's parse state, sequence number and signing state.

- ``feed(data)`` parses any number of frames and never raises: bad CRC, unknown message ids,
  truncated frames, garbage between frames, bad or missing signatures are counted in
  :attr:`MavlinkCodec.stats` and dropped.
- ``feed_raw(data)`` also returns each frame's bytes exactly as received
  (``msg.get_msgbuf()``), for verbatim forwarding.
- ``encode(msg)`` packs with this codec's system/component id (and signs when configured).

Datagram mode (the default, for UDP): each ``feed`` call is one datagram, and bytes left over
at its end (a truncated frame) are counted as ``truncated`` and discarded, so a damaged
datagram cannot swallow the start of the next one. Stream mode (``datagram=False``, for serial
and TCP) keeps a partial frame until the next call.

Signing (MAVLink 2 message signing): with ``signing_key`` set, incoming frames must carry a
valid signature, except message ids listed in ``allow_unsigned`` (or every id when it is
True). Outgoing frames are signed. The signing timestamp is in units of 10 microseconds since
2015-01-01 00:00 UTC; this module reads no clock, so the daemon calls
:meth:`MavlinkCodec.set_signing_time` with the wall time (at start and, say, once per second);
pymavlink then keeps it monotonic (+1 per signed frame sent, max with every accepted one).

The message builders below are pure functions returning message objects (pass them to
``encode``). Their field conventions follow the MAVLink common.xml definitions and PX4's
receiver (``src/modules/mavlink/mavlink_receiver.cpp``), checked in the sources noted beside
each builder.
"""

from __future__ import annotations

import hashlib
import hmac
import math
from collections.abc import Iterable, Sequence

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

__all__ = [
    "MAV_AUTOPILOT_INVALID",
    "MAV_COMP_ID_ONBOARD_COMPUTER",
    "MAV_TYPE_ONBOARD_CONTROLLER",
    "NEVER_UNSIGNED_IDS",
    "OBSTACLE_BINS",
    "SIGNING_EPOCH_UNIX_S",
    "STATS_KEYS",
    "POSITION_TYPE_MASK_YAW_RATE",
    "VELOCITY_TYPE_MASK_YAW_RATE",
    "MavlinkCodec",
    "heartbeat",
    "named_value_float",
    "obstacle_distance",
    "parse_signing_key",
    "passthrough_bytes",
    "set_message_interval",
    "statustext",
    "statustext_chunks",
    "timesync",
    "timesync_estimate",
    "timesync_reply",
    "position_setpoint",
    "velocity_setpoint",
]

MAV_TYPE_ONBOARD_CONTROLLER = mavlink.MAV_TYPE_ONBOARD_CONTROLLER  # 18
MAV_AUTOPILOT_INVALID = mavlink.MAV_AUTOPILOT_INVALID  # 8
MAV_COMP_ID_ONBOARD_COMPUTER = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191

# POSITION_TARGET_TYPEMASK: ignore x, y, z (0x007), ax, ay, az (0x1C0) and yaw (0x400);
# use vx, vy, vz and yaw_rate. PX4 treats a set bit as "this field is not a setpoint".
VELOCITY_TYPE_MASK_YAW_RATE = 0x05C7
# Position used, velocity, acceleration and yaw ignored, yaw rate used: a hold of a point.
POSITION_TYPE_MASK_YAW_RATE = 0x05F8

#: MAVLink signing epoch, 2015-01-01T00:00:00Z, in Unix seconds.
SIGNING_EPOCH_UNIX_S = 1_420_070_400

#: OBSTACLE_DISTANCE carries 72 distances (5 degree bins for a full circle).
OBSTACLE_BINS = 72

_UINT16_MAX = 65535
_STATUSTEXT_LEN = 50
_NAMED_VALUE_LEN = 10

#: Counters of :attr:`MavlinkCodec.stats` (all start at 0).
STATS_KEYS: tuple[str, ...] = (
    "frames",  # frames accepted and returned
    "bytes",  # bytes fed
    "garbage",  # runs of bytes that did not start a frame
    "bad_crc",  # frames whose checksum did not match (incl. unknown CRC-extra)
    "unknown_id",  # well-formed frames with an id outside the common dialect
    "truncated",  # datagram ended inside a frame
    "bad_length",  # header length inconsistent with the frame
    "bad_flags",  # unknown incompat_flags
    "unsigned_rejected",  # unsigned frame on a link that requires signatures
    "bad_signature",  # signed frame with a wrong key, or a replayed/old timestamp
    "malformed",  # any other decode failure (bad payload, header)
    "parser_error",  # pymavlink raised despite robust parsing; parse state was reset
)


#: Message ids never accepted unsigned on a signed link, whatever ``allow_unsigned`` says:
#: setpoints, pilot input and the commands that arm, switch modes or change keys.
NEVER_UNSIGNED_IDS = frozenset(
    {
        mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
        mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT,
        mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
        mavlink.MAVLINK_MSG_ID_MANUAL_CONTROL,
        mavlink.MAVLINK_MSG_ID_COMMAND_LONG,
        mavlink.MAVLINK_MSG_ID_COMMAND_INT,
        mavlink.MAVLINK_MSG_ID_SET_MODE,
        mavlink.MAVLINK_MSG_ID_SETUP_SIGNING,
    }
)


_ONE_MINUTE_10US = 60 * 100_000  # signing timestamps count 10 microsecond ticks


class _StrictSigningMAVLink(mavlink.MAVLink):
    """pymavlink's parser with a stricter signature check.

    - pymavlink asks ``allow_unsigned_callback`` about unsigned frames and also about frames
      whose signature failed; here a frame with a wrong signature is never admitted.
    - pymavlink records a stream's timestamp before comparing the signature, so one forged
      frame with a far-future timestamp would make every later genuine frame of that stream
      look replayed. Here the signature is verified first (in constant time) and only a
      genuine frame moves the stream's timestamp.

    Rules otherwise as the MAVLink 2 signing spec: per (link id, system, component) stream the
    timestamp must increase; a new stream may be at most one minute behind our timestamp.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._signature_checked = False

    def decode(self, msgbuf: bytearray) -> mavlink.MAVLink_message:
        self._signature_checked = False
        return super().decode(msgbuf)

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        self._signature_checked = True
        key = self.signing.secret_key
        if key is None or len(msgbuf) < mavlink.MAVLINK_SIGNATURE_BLOCK_LEN + 1:
            return False
        expected = hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            return False
        link_id = msgbuf[-13]
        timestamp = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
        stream = (link_id, srcSystem, srcComponent)
        last = self.signing.stream_timestamps.get(stream)
        if last is not None:
            if timestamp <= last:
                return False  # replayed or reordered
        elif timestamp + _ONE_MINUTE_10US < self.signing.timestamp:
            return False  # a "new" stream from the past
        self.signing.stream_timestamps[stream] = timestamp
        self.signing.timestamp = max(int(self.signing.timestamp), timestamp)
        return True


def parse_signing_key(text: str | bytes) -> bytes:
    """A 32-byte MAVLink signing key from 64 hex digits (or 32 raw bytes).

    Raises ValueError naming what is wrong (never echoes the key itself).
    """
    if isinstance(text, (bytes, bytearray)):
        if len(text) != 32:
            raise ValueError(f"a signing key is 32 bytes, got {len(text)}")
        return bytes(text)
    s = str(text).strip()
    if s.lower().startswith("0x"):
        s = s[2:]
    if len(s) != 64:
        raise ValueError(f"a signing key is 64 hex digits, got {len(s)} characters")
    try:
        return bytes.fromhex(s)
    except ValueError:
        raise ValueError("a signing key must contain only hex digits 0-9, a-f") from None


class MavlinkCodec:
    """One MAVLink 2 link's parser/packer (see the module docstring).

    Args:
        source_system: system id written into encoded frames (1..255).
        source_component: component id of encoded frames (1..255; 191 = onboard computer).
        signing_key: 32-byte key (or 64 hex digits); None disables signing.
        allow_unsigned: with a key, accept unsigned frames anyway (True), or only those whose
            message id is in this iterable (e.g. ``{mavlink.MAVLINK_MSG_ID_RADIO_STATUS}``).
            Ids in :data:`NEVER_UNSIGNED_IDS` (setpoints, MANUAL_CONTROL, commands) and frames
            with a wrong signature are rejected regardless.
        link_id: signing link id written into outgoing signatures (0..255).
        datagram: True for UDP (each feed is a whole datagram), False for byte streams.
    """

    def __init__(
        self,
        source_system: int = 1,
        source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER,
        signing_key: bytes | str | None = None,
        allow_unsigned: bool | Iterable[int] = False,
        *,
        link_id: int = 0,
        datagram: bool = True,
    ) -> None:
        for name, value in (
            ("source_system", source_system),
            ("source_component", source_component),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 255:
                raise ValueError(f"{name} must be an integer in [1, 255], got {value!r}")
        if isinstance(link_id, bool) or not isinstance(link_id, int) or not 0 <= link_id <= 255:
            raise ValueError(f"link_id must be an integer in [0, 255], got {link_id!r}")
        self._mav = _StrictSigningMAVLink(
            None, srcSystem=source_system, srcComponent=source_component
        )
        self._mav.robust_parsing = True
        self.datagram = bool(datagram)
        self.stats: dict[str, int] = dict.fromkeys(STATS_KEYS, 0)
        self._signed = signing_key is not None
        if signing_key is not None:
            key = parse_signing_key(signing_key)
            self._mav.signing.secret_key = key
            self._mav.signing.link_id = link_id
            self._mav.signing.sign_outgoing = True
            if allow_unsigned is True:
                self._allowed_unsigned: frozenset[int] | None = None  # any id
            elif allow_unsigned is False:
                self._allowed_unsigned = frozenset()
            else:
                self._allowed_unsigned = frozenset(int(i) for i in allow_unsigned)
            self._mav.signing.allow_unsigned_callback = self._admit_unsigned
        self.source_system = source_system
        self.source_component = source_component

    def _admit_unsigned(self, mav: _StrictSigningMAVLink, msgid: int) -> bool:
        if mav._signature_checked or msgid in NEVER_UNSIGNED_IDS:
            return False
        return self._allowed_unsigned is None or msgid in self._allowed_unsigned

    @staticmethod
    def was_signed(msg: mavlink.MAVLink_message) -> bool:
        """True if ``msg`` arrived with a signature this codec verified."""
        return bool(getattr(msg, "_signed", False))

    # -- properties -------------------------------------------------------------------------

    @property
    def signing(self) -> bool:
        """True when this link signs outgoing frames and checks incoming signatures."""
        return self._signed

    @property
    def mav(self) -> mavlink.MAVLink:
        """The underlying pymavlink object (for its ``*_encode`` message constructors)."""
        return self._mav

    @property
    def signing_timestamp(self) -> int:
        """Current signing timestamp, 10 us units since 2015-01-01 UTC (0 before any)."""
        return int(self._mav.signing.timestamp)

    def set_signing_time(self, unix_time_s: float) -> None:
        """Advance the signing timestamp to the given wall time (never moves it back)."""
        t = float(unix_time_s)
        if not math.isfinite(t) or t < SIGNING_EPOCH_UNIX_S:
            raise ValueError(f"unix_time_s must be a finite time after 2015-01-01, got {t!r}")
        stamp = int((t - SIGNING_EPOCH_UNIX_S) * 100_000)
        self._mav.signing.timestamp = max(int(self._mav.signing.timestamp), stamp)

    # -- parsing ----------------------------------------------------------------------------

    def feed(self, data: bytes | bytearray | memoryview) -> list[mavlink.MAVLink_message]:
        """Parse bytes; return the accepted messages in order. Never raises."""
        return [msg for msg, _raw in self.feed_raw(data)]

    def feed_raw(
        self, data: bytes | bytearray | memoryview
    ) -> list[tuple[mavlink.MAVLink_message, bytes]]:
        """Like :meth:`feed`, with each message's frame bytes exactly as received."""
        out: list[tuple[mavlink.MAVLink_message, bytes]] = []
        try:
            chunk = bytes(data)
        except (TypeError, ValueError):
            self.stats["malformed"] += 1
            return out
        self.stats["bytes"] += len(chunk)
        first = True
        while True:
            try:
                msg = self._mav.parse_char(chunk if first else b"")
            except Exception:  # pymavlink can still raise on some inputs: reset and go on
                self.stats["parser_error"] += 1
                self._reset_parser()
                break
            first = False
            if msg is None:
                break
            self._accept_or_count(msg, out)
        if self.datagram and self._mav.buf_len() > 0:
            self.stats["truncated"] += 1
            self._reset_parser()
        return out

    def _accept_or_count(
        self, msg: mavlink.MAVLink_message, out: list[tuple[mavlink.MAVLink_message, bytes]]
    ) -> None:
        if isinstance(msg, mavlink.MAVLink_bad_data):
            self.stats[self._bad_data_kind(msg)] += 1
            return
        if isinstance(msg, mavlink.MAVLink_unknown):
            self.stats["unknown_id"] += 1
            return
        self.stats["frames"] += 1
        out.append((msg, bytes(msg.get_msgbuf())))

    @staticmethod
    def _bad_data_kind(msg: mavlink.MAVLink_bad_data) -> str:
        reason = str(getattr(msg, "reason", ""))
        if reason == "Bad prefix":
            return "garbage"
        if "CRC" in reason:
            return "bad_crc"
        if "signature" in reason:
            raw = bytes(msg.get_msgbuf())
            signed = len(raw) > 2 and raw[0] == mavlink.PROTOCOL_MARKER_V2 and raw[2] & 0x01
            return "bad_signature" if signed else "unsigned_rejected"
        if "incompat_flags" in reason:
            return "bad_flags"
        if "length" in reason:
            return "bad_length"
        return "malformed"

    def _reset_parser(self) -> None:
        self._mav.buf = bytearray()
        self._mav.buf_index = 0
        self._mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        self._mav.have_prefix_error = False

    # -- packing ----------------------------------------------------------------------------

    def encode(self, msg: mavlink.MAVLink_message) -> bytes:
        """Pack one message with this codec's ids and sequence number (signed if configured)."""
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        self._mav.total_packets_sent += 1
        self._mav.total_bytes_sent += len(buf)
        return bytes(buf)


def passthrough_bytes(msg: mavlink.MAVLink_message) -> bytes:
    """The frame bytes of a parsed message exactly as received (for verbatim forwarding)."""
    return bytes(msg.get_msgbuf())


# -- message builders -------------------------------------------------------------------------


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def _uint(name: str, value: int, hi: int) -> int:
    if isinstance(value, bool) or int(value) != value or not 0 <= int(value) <= hi:
        raise ValueError(f"{name} must be an integer in [0, {hi}], got {value!r}")
    return int(value)


def heartbeat(system_status: int = mavlink.MAV_STATE_ACTIVE) -> mavlink.MAVLink_message:
    """Backstop's HEARTBEAT: type 18 (ONBOARD_CONTROLLER), autopilot 8 (INVALID), DESIGN §4.

    MAV_AUTOPILOT_INVALID tells GCSs this component is not a flight controller, so they do
    not create a second vehicle for it.
    """
    return mavlink.MAVLink_heartbeat_message(
        MAV_TYPE_ONBOARD_CONTROLLER,
        MAV_AUTOPILOT_INVALID,
        0,
        0,
        _uint("system_status", system_status, 8),
        3,
    )


def velocity_setpoint(
    time_boot_ms: int,
    target_system: int,
    target_component: int,
    velocity_ned_mps: Sequence[float],
    yaw_rate_radps: float = 0.0,
) -> mavlink.MAVLink_message:
    """SET_POSITION_TARGET_LOCAL_NED velocity + yaw-rate setpoint in MAV_FRAME_LOCAL_NED.

    Type mask 0x05C7 (position, acceleration and yaw ignored). Velocity (north, east, down)
    in m/s, yaw rate in rad/s (NED: positive clockwise seen from above). PX4 copies each
    non-ignored field into its trajectory setpoint (mavlink_receiver.cpp,
    handle_message_set_position_target_local_ned). ``time_boot_ms`` wraps at 2^32.
    """
    v = _vec3("velocity_ned_mps", velocity_ned_mps)
    return _local_ned_target(
        time_boot_ms, target_system, target_component, VELOCITY_TYPE_MASK_YAW_RATE,
        (0.0, 0.0, 0.0), v, yaw_rate_radps,
    )  # fmt: skip


def _vec3(name: str, value: Sequence[float]) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return v


def _local_ned_target(
    time_boot_ms, target_system, target_component, type_mask, position, velocity, yaw_rate_radps
) -> mavlink.MAVLink_message:
    """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED; fields the mask ignores are 0."""
    r = _finite("yaw_rate_radps", yaw_rate_radps)
    return mavlink.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF,
        _uint("target_system", target_system, 255),
        _uint("target_component", target_component, 255),
        mavlink.MAV_FRAME_LOCAL_NED,
        type_mask,
        *(float(c) for c in position),
        *(float(c) for c in velocity),
        0.0,
        0.0,
        0.0,
        0.0,
        r,
    )


def position_setpoint(
    time_boot_ms: int,
    target_system: int,
    target_component: int,
    position_ned_m: Sequence[float],
    yaw_rate_radps: float = 0.0,
) -> mavlink.MAVLink_message:
    """SET_POSITION_TARGET_LOCAL_NED position + yaw-rate setpoint in MAV_FRAME_LOCAL_NED.

    Type mask 0x05F8 (velocity, acceleration and yaw ignored): PX4 v1.16 flies it as
    v_sp = MPC_XY_P (p_sp - p) with no feed-forward, i.e. it holds the point. Position
    (north, east, down) in m, yaw rate in rad/s (NED).
    """
    p = _vec3("position_ned_m", position_ned_m)
    return _local_ned_target(
        time_boot_ms, target_system, target_component, POSITION_TYPE_MASK_YAW_RATE,
        p, (0.0, 0.0, 0.0), yaw_rate_radps,
    )  # fmt: skip


def set_message_interval(
    target_system: int,
    target_component: int,
    message_id: int,
    rate_hz: float,
    confirmation: int = 0,
) -> mavlink.MAVLink_message:
    """COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL (511): stream ``message_id`` at ``rate_hz``.

    param1 = message id, param2 = interval in microseconds (rate 0 sends -1 = disable),
    param7 = 0 (response target: the requester). The autopilot answers with COMMAND_ACK.
    """
    rate = _finite("rate_hz", rate_hz)
    if rate < 0.0 or rate > 10_000.0:
        raise ValueError(f"rate_hz must be in [0, 10000], got {rate_hz!r}")
    interval_us = -1.0 if rate == 0.0 else round(1e6 / rate)
    return mavlink.MAVLink_command_long_message(
        _uint("target_system", target_system, 255),
        _uint("target_component", target_component, 255),
        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
        _uint("confirmation", confirmation, 255),
        float(_uint("message_id", message_id, 16_777_215)),
        float(interval_us),
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
    )


def timesync(tc1_ns: int, ts1_ns: int) -> mavlink.MAVLink_message:
    """TIMESYNC. A request has tc1 = 0 and ts1 = our time (ns); the peer answers with tc1 set
    to its time and ts1 echoed, so round trip and offset follow from the reply.
    """
    tc1 = int(tc1_ns)
    ts1 = int(ts1_ns)
    for name, v in (("tc1_ns", tc1), ("ts1_ns", ts1)):
        if not -(2**63) <= v < 2**63:
            raise ValueError(f"{name} must fit in int64, got {v!r}")
    return mavlink.MAVLink_timesync_message(tc1, ts1)


def timesync_reply(msg: mavlink.MAVLink_message, now_ns: int) -> mavlink.MAVLink_message | None:
    """The answer to a peer's TIMESYNC request (tc1 == 0): tc1 = our time, ts1 echoed.

    PX4 sends such requests to every link and estimates its offset to us from the answers.
    Returns None for a reply (tc1 != 0), which :func:`timesync_estimate` consumes instead.
    """
    if int(msg.tc1) != 0:
        return None
    return timesync(int(now_ns), int(msg.ts1))


def timesync_estimate(reply: mavlink.MAVLink_message, now_ns: int) -> tuple[int, int]:
    """(offset_ns, round_trip_ns) from a reply to our request sent at ``reply.ts1``.

    offset = remote clock - local clock, assuming a symmetric path:
    tc1 - (ts1 + now) / 2. Raises ValueError if the reply is not plausible (tc1 == 0, or
    received before it was sent).
    """
    tc1, ts1, now = int(reply.tc1), int(reply.ts1), int(now_ns)
    if tc1 == 0:
        raise ValueError("a TIMESYNC with tc1 = 0 is a request, not a reply")
    rtt = now - ts1
    if rtt < 0:
        raise ValueError(f"TIMESYNC reply arrived before its request (round trip {rtt} ns)")
    return tc1 - (ts1 + now) // 2, rtt


def _ascii(text: str) -> bytes:
    return str(text).encode("ascii", errors="replace")


def statustext(
    text: str, severity: int = mavlink.MAV_SEVERITY_INFO, chunk_id: int = 1, max_chunks: int = 8
) -> list[mavlink.MAVLink_message]:
    """STATUSTEXT messages for ``text``: one if it fits in 50 characters, else chunks.

    MAVLink 2 chunking: every chunk carries the same non-zero ``id`` and ``chunk_seq`` = 0, 1,
    ...; a chunk shorter than 50 characters (NUL-terminated) is the last one, so a text whose
    length is a multiple of 50 gets an extra empty chunk. ``id`` = 0 means "single message".
    Non-ASCII characters become "?". Texts longer than ``max_chunks`` * 50 are cut, ending
    in "...".
    """
    sev = _uint("severity", severity, 7)
    data = _ascii(text)
    if len(data) <= _STATUSTEXT_LEN:
        return [mavlink.MAVLink_statustext_message(sev, data, 0, 0)]
    cid = _uint("chunk_id", chunk_id, 65535)
    if cid == 0:
        raise ValueError("chunk_id must be in [1, 65535] for a chunked text")
    if int(max_chunks) < 2:
        raise ValueError(f"max_chunks must be >= 2, got {max_chunks!r}")
    limit = int(max_chunks) * _STATUSTEXT_LEN - 1
    if len(data) > limit:
        data = data[: limit - 3] + b"..."
    chunks = [data[i : i + _STATUSTEXT_LEN] for i in range(0, len(data), _STATUSTEXT_LEN)]
    if len(chunks[-1]) == _STATUSTEXT_LEN:
        chunks.append(b"")
    return [
        mavlink.MAVLink_statustext_message(sev, chunk, cid, seq) for seq, chunk in enumerate(chunks)
    ]


def statustext_chunks(messages: Iterable[mavlink.MAVLink_message]) -> str:
    """Reassemble the text of STATUSTEXT messages (one text; chunks in any order)."""
    parts: dict[int, bytes] = {}
    for m in messages:
        raw = m.text if isinstance(m.text, bytes) else str(m.text).encode("ascii", "replace")
        parts[int(m.chunk_seq)] = raw.split(b"\x00", 1)[0]
    return b"".join(parts[k] for k in sorted(parts)).decode("ascii", errors="replace")


def named_value_float(time_boot_ms: int, name: str, value: float) -> mavlink.MAVLink_message:
    """NAMED_VALUE_FLOAT with a name of at most 10 ASCII characters (e.g. "bs_lambda").

    A non-finite value is sent as NaN (the field is a float; GCSs plot it as a gap).
    """
    raw = _ascii(name)
    if not 1 <= len(raw) <= _NAMED_VALUE_LEN:
        raise ValueError(f"name must be 1..10 ASCII characters, got {name!r}")
    v = float(value)
    if not math.isfinite(v):
        v = float("nan")
    return mavlink.MAVLink_named_value_float_message(int(time_boot_ms) & 0xFFFFFFFF, raw, v)


def obstacle_distance(
    points_body: np.ndarray,
    time_usec: int,
    *,
    convention: str = "frd",
    min_distance_m: float = 0.2,
    max_distance_m: float = 40.0,
    max_abs_z_m: float = 1.0,
    increment_deg: float = 5.0,
    angle_offset_deg: float = 0.0,
    unknown_bins: Sequence[bool] | None = None,
) -> mavlink.MAVLink_message:
    """OBSTACLE_DISTANCE (72 bins) from obstacle points relative to the vehicle, for QGC.

    ``points_body``: (N, 3) offsets from the vehicle in its body frame, FRD (x forward,
    y right, z down; default) or FLU (``convention="flu"``). Points farther than
    ``max_abs_z_m`` above or below the vehicle are ignored (a ceiling is not a wall), the
    rest are projected on the horizontal plane.

    Message semantics (MAVLink common.xml OBSTACLE_DISTANCE, also PX4's
    msg/ObstacleDistance.msg): frame MAV_FRAME_BODY_FRD (12, vehicle-front aligned),
    sensor type MAV_DISTANCE_SENSOR_LASER, distances in cm, bin ``i`` looks at
    ``angle_offset_deg + i * increment_deg`` degrees clockwise from the nose and covers half
    an increment either side; value = nearest distance in the bin (clamped up to
    ``min_distance``), ``max_distance + 1`` = "no obstacle" (nothing within range),
    UINT16_MAX = "unknown / not used" (``unknown_bins[i]`` True, e.g. outside the sensor's
    field of view; PX4's collision prevention then refuses to move that way unless
    CP_GO_NO_DATA is set). ``increment_f`` carries the float increment, ``increment`` its
    rounded integer for old receivers.
    """
    conv = str(convention).lower()
    if conv not in ("frd", "flu"):
        raise ValueError(f"convention must be 'frd' or 'flu', got {convention!r}")
    pts = np.asarray(points_body, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_body must have shape (N, 3), got {pts.shape}")
    lo = _finite("min_distance_m", min_distance_m)
    hi = _finite("max_distance_m", max_distance_m)
    if not (0.0 <= lo < hi and hi * 100.0 + 1.0 < _UINT16_MAX):
        raise ValueError(
            f"need 0 <= min_distance_m < max_distance_m < 655.3 m, got {min_distance_m!r}, "
            f"{max_distance_m!r}"
        )
    zmax = _finite("max_abs_z_m", max_abs_z_m)
    inc = _finite("increment_deg", increment_deg)
    if not 360.0 / OBSTACLE_BINS - 1e-9 <= inc <= 360.0:
        raise ValueError(f"increment_deg must be in [5, 360] (72 bins), got {increment_deg!r}")
    offset = _finite("angle_offset_deg", angle_offset_deg)
    min_cm = int(math.floor(lo * 100.0))
    max_cm = int(math.ceil(hi * 100.0))
    distances = np.full(OBSTACLE_BINS, max_cm + 1, dtype=np.int64)
    used_bins = min(OBSTACLE_BINS, int(math.floor(360.0 / inc + 1e-9)))
    distances[used_bins:] = _UINT16_MAX
    if conv == "flu":
        pts = pts * np.array([1.0, -1.0, -1.0])
    keep = np.all(np.isfinite(pts), axis=1) & (np.abs(pts[:, 2]) <= zmax)
    pts = pts[keep]
    if len(pts):
        rng = np.hypot(pts[:, 0], pts[:, 1])
        near = rng <= hi
        pts, rng = pts[near], rng[near]
    if len(pts):
        bearing_deg = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))  # clockwise from the nose
        rel = (bearing_deg - offset) / inc
        idx = np.floor(rel + 0.5).astype(np.int64) % int(round(360.0 / inc))
        ok = idx < used_bins
        cm = np.clip(np.round(rng[ok] * 100.0).astype(np.int64), min_cm, max_cm)
        best = np.full(OBSTACLE_BINS, np.iinfo(np.int64).max, dtype=np.int64)
        np.minimum.at(best, idx[ok], cm)
        hit = best < np.iinfo(np.int64).max
        distances[hit] = best[hit]
    if unknown_bins is not None:
        mask = np.asarray(unknown_bins, dtype=bool)
        if mask.shape != (OBSTACLE_BINS,):
            raise ValueError(f"unknown_bins must have {OBSTACLE_BINS} entries, got {mask.shape}")
        distances[mask] = _UINT16_MAX
    return mavlink.MAVLink_obstacle_distance_message(
        int(time_usec) & 0xFFFFFFFFFFFFFFFF,
        mavlink.MAV_DISTANCE_SENSOR_LASER,
        [int(d) for d in distances],
        min(255, int(round(inc))),
        min_cm,
        max_cm,
        inc,
        offset,
        mavlink.MAV_FRAME_BODY_FRD,
    )
