"""Fuzz benchmark of Backstop's MAVLink endpoints (issue 12), on a running daemon.

It starts real processes on free loopback ports, as ``bench_latency`` does: ``sitl-shim``
(world ``wall``) whose autopilot link goes through an :class:`AutopilotSideRelay` in this
process, and ``backstop run`` on the example configuration ``deploy/backstop.toml`` (only the
ports, ``pilot.manual_control = true`` so that every setpoint kind is one the guard takes
in, and the speed limits the checks use are set). A MAVSDK client (through Backstop) takes
off and leaves the vehicle hovering in HOLD: the lidar then sees the wall, so fuzzed
setpoints reach the filter with a real cloud, and PX4's hold ignores whatever Backstop sends.

1. **Fuzz.** ``--frames`` fuzzed frames at each MAVLink endpoint at once: the autopilot port
   (from another local address, like the spoofer of issue 12) and the planner port. Made by
   :class:`FrameFuzzer`, seeded: SET_POSITION_TARGET_LOCAL_NED sweeping every type mask (all
   65 536) and frame value (the 22 MAV_FRAMEs and invalid ones) with hostile field values
   (NaN, ±inf, ±3.4e38, denormals, -0, large and small), the accepted velocity / position
   masks with hostile values, the other setpoint kinds (SET_POSITION_TARGET_GLOBAL_INT,
   SET_ATTITUDE_TARGET, SET_ACTUATOR_CONTROL_TARGET, MANUAL_CONTROL), every message id of the
   dialect (and unknown ones) with random payloads of random length and a valid checksum,
   MAVLink 1 frames, flipped bits, truncated frames, wrong lengths and flags, bogus
   signatures, frames concatenated in one datagram and cut at its end, garbage, spoofed ids
   (the autopilot's, Backstop's, the planner's, system 0, random ones), and exact copies of
   frames sent shortly before on either endpoint (loops). Messages that would command the
   vehicle (anything with a target field but the setpoints) are addressed to systems that do
   not exist: Backstop forwards them verbatim by design, so the vehicle's own command
   handling is not what this measures.
2. **Pacing, without loss.** After each batch of datagrams an endpoint sends a marker frame;
   Backstop forwards it to the other side, where this process sees it: the batch has been
   read. At most :data:`IN_FLIGHT_BATCHES` batches are unread at a time, which the daemon's
   socket buffer holds. The report gives the bytes the daemon's codec was fed and the
   datagrams the kernel dropped at the daemon's sockets (``socket_drops``, /proc/net/udp).
3. **Checks.** The relay parses every frame Backstop sends towards PX4 whose message id is a
   setpoint kind (:func:`setpoint_violation`): each must be Backstop's own
   SET_POSITION_TARGET_LOCAL_NED (system 1, component 191), velocity type mask 0x05C7 or a
   hold (0x05F8, 0x05C0) in LOCAL_NED and finite (else a guard violation: unfiltered or
   non-finite), and is also
   checked against ``filter.max_speed_mps`` and ``filter.max_yaw_rate_radps`` (reported per
   phase of the run: take-off, fuzz, landing, flight). Crashes: the daemon exiting, or a
   Python traceback in its log while it ran. The report carries the daemon's counters.
4. **A normal flight afterwards** through the same daemon: the client lands the vehicle,
   then the MAVSDK planner (``sitl_shim.harness.planner``) arms, takes off, flies offboard at
   the wall and away, and lands; the shim's ground truth counts collisions.

    python -m sitl_shim.harness.fuzz_mavlink --frames 1000000 --json

``--no-flight`` fuzzes the vehicle on the ground (no cloud: the filter's backup) and flies
nothing (a quick run, ``tests/harness/test_fuzz_mavlink.py``). Exit code 0 when there was no
crash, no guard violation and (with the flight) the planner succeeded without a collision.
Harness code: it starts ``companion`` as a process and never imports it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import copy
import json
import math
import random
import re
import select
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections import Counter, deque
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink
from pymavlink.generator.mavcrc import x25crc

from sitl_shim.harness.bench_latency import (
    READY_TIMEOUT_S,
    SetpointRelay,
    StatusReader,
    _frames,
    add_daemon_set_option,
    machine,
    stop_process,
)
from sitl_shim.harness.processes import (
    EXAMPLE_CONFIG,
    Ports,
    daemon_args,
    planner_args,
    shim_args,
    start_process,
)

#: Backstop's own MAVLink id (autopilot.source_system / source_component defaults)
BACKSTOP_ID = (1, 191)
AUTOPILOT_ID = (1, 1)
PLANNER_ID = (245, 190)  # MAVSDK's default as a ground station
MARKER_ID = (200, 200)  # the pacing markers' sender: no one else's id
VELOCITY_MASK = 0x05C7
#: Backstop's hold of a point (position only) and its moving hold (position + velocity)
HOLD_MASKS = frozenset({0x05F8, 0x05C0})
MAV_FRAME_LOCAL_NED = 1
#: the limits the checks apply, set on the daemon too (filter.max_speed_mps / _yaw_rate_)
MAX_SPEED_MPS = 5.0
MAX_YAW_RATE_RADPS = 2.0
#: datagrams per batch and unread batches per endpoint (see the module docstring, 2.)
BATCH_DATAGRAMS = 16
IN_FLIGHT_BATCHES = 2
MARKER_TIMEOUT_S = 2.0
KEEPALIVE_S = 1.0
DATAGRAM_MAX_BYTES = 1200

SETPOINT_IDS = frozenset(
    {
        mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
        mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT,
        mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
        mavlink.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET,
        mavlink.MAVLINK_MSG_ID_MANUAL_CONTROL,
    }
)

_F32_MAX = 3.4028234663852886e38
HOSTILE_FLOATS = (
    math.nan,
    -math.nan,
    math.inf,
    -math.inf,
    _F32_MAX,
    -_F32_MAX,
    1e-45,  # the smallest float32 denormal
    -0.0,
    0.0,
    1e9,
    -1e9,
    1e6,
    100.0,
    -100.0,
    31.0,
    5.0,
)
HOSTILE_INT16 = (-32768, 32767, 0, -1, 1000, -1000, 1001)
HOSTILE_INT32 = (-(2**31), 2**31 - 1, 0, -1, 900_000_000, -1_800_000_000)
#: every MAV_FRAME value (0..21) and invalid ones
FRAME_VALUES = (*range(22), 22, 23, 100, 254, 255)
#: type masks PX4 takes as velocity or position setpoints (and a few neighbours)
ACCEPTED_MASKS = (
    0x05C7,
    0x09C7,
    0x0DC7,
    0x0FC7,
    0x0DF8,
    0x0FF8,
    0x09F8,
    0x05F8,
    0x0DC0,
    0x0FC0,
    0x0C00,
    0x0000,
)
CATEGORIES = {
    "setpoint_sweep": 0.22,  # every type mask and frame, hostile or plain values
    "setpoint_hostile": 0.13,  # accepted masks and frames, hostile values
    "other_setpoint": 0.10,  # GLOBAL_INT, ATTITUDE, ACTUATOR_CONTROL, MANUAL_CONTROL
    "random_message": 0.20,  # any message id, random payload, valid checksum
    "mavlink1": 0.05,
    "mutated": 0.15,  # flipped, truncated, bad length/flags/signature, doubled
    "garbage": 0.05,
    "spoofed": 0.05,  # the autopilot's, Backstop's, the planner's, system 0
    "replayed": 0.05,  # an exact copy of a recent frame of either endpoint (a loop)
}

_TOKEN = re.compile(r"(\d*)([a-zA-Z?])")


def _field_offsets(cls) -> dict[str, int]:
    """Byte offset of each field in the wire payload of a pymavlink message class."""
    fmt = cls.unpacker.format.lstrip("<")
    offsets, at = {}, 0
    for name, (count, code) in zip(cls.ordered_fieldnames, _TOKEN.findall(fmt), strict=True):
        offsets[name] = at
        at += struct.calcsize("<" + (count or "") + code)
    return offsets


#: message id -> (class, full payload length, offset of its target field or None)
_DIALECT: dict[int, tuple[type, int, int | None]] = {}
for _msg_id, _cls in mavlink.mavlink_map.items():
    _offsets = _field_offsets(_cls)
    _target = _offsets.get("target_system", _offsets.get("target"))
    _DIALECT[_msg_id] = (_cls, _cls.unpacker.size, _target)
_DIALECT_IDS = sorted(_DIALECT)
_V1_IDS = [i for i in _DIALECT_IDS if i < 256]


def frame_v2(msg_id: int, payload: bytes, src: tuple[int, int], seq: int, flags: int = 0) -> bytes:
    """A MAVLink 2 frame with a valid checksum (CRC extra of the id, 0 if unknown)."""
    header = struct.pack(
        "<BBBBBBBHB", 0xFD, len(payload), flags, 0, seq, src[0], src[1], msg_id & 0xFFFF,
        msg_id >> 16,
    )  # fmt: skip
    return header + payload + _crc(header[1:] + payload, msg_id)


def frame_v1(msg_id: int, payload: bytes, src: tuple[int, int], seq: int) -> bytes:
    header = struct.pack("<BBBBBB", 0xFE, len(payload), seq, src[0], src[1], msg_id)
    return header + payload + _crc(header[1:] + payload, msg_id)


def _crc(data: bytes, msg_id: int) -> bytes:
    crc = x25crc(data)
    entry = _DIALECT.get(msg_id)
    crc.accumulate(bytes([entry[0].crc_extra if entry else 0]))
    return struct.pack("<H", crc.crc)


class FrameFuzzer:
    """Fuzzed MAVLink datagrams for one endpoint (reproducible from ``seed``).

    ``home`` is the id a sender on this endpoint would have (the autopilot's on the
    autopilot port, the planner's on a planner port), ``other`` the far side's;
    ``history`` is shared by the endpoints' fuzzers, so a frame sent to one may come back,
    exactly, on the other (a loop). :meth:`datagram` returns the bytes and the category of
    each frame in it; ``counts`` tallies them.
    """

    def __init__(self, seed: int, home: tuple[int, int], other: tuple[int, int], history: deque):
        self.rng = random.Random(seed)
        self.home, self.other = home, other
        self.history = history
        self.counts: Counter = Counter()
        self._sweep = 0
        self._mav = mavlink.MAVLink(None)
        self._make = {name: getattr(self, "_" + name) for name in CATEGORIES}
        self._names = list(CATEGORIES)
        self._weights = list(CATEGORIES.values())

    # ------------------------------------------------------------------ datagrams
    def frame(self, kind: str) -> bytes:
        """One frame of category ``kind`` (a key of :data:`CATEGORIES`)."""
        return self._make[kind]()

    def datagram(self, max_frames: int) -> tuple[bytes, list[str]]:
        """1..8 frames (at most ``max_frames``) concatenated, up to ~1200 bytes."""
        rng = self.rng
        n = min(max_frames, rng.randint(1, 8))
        parts: list[bytes] = []
        kinds: list[str] = []
        size = 0
        while len(parts) < n and size < DATAGRAM_MAX_BYTES:
            kind = rng.choices(self._names, self._weights)[0]
            frame = self._make[kind]()
            parts.append(frame)
            kinds.append(kind)
            size += len(frame)
        if len(parts) > 1 and rng.random() < 0.1:
            parts[-1] = parts[-1][: rng.randint(1, len(parts[-1]))]  # cut at the datagram's end
        self.counts.update(kinds)
        return b"".join(parts), kinds

    # ------------------------------------------------------------------ helpers
    def _source(self) -> tuple[int, int]:
        r = self.rng.random()
        if r < 0.4:
            return self.home
        if r < 0.5:
            return self.other
        return self.rng.randrange(256), self.rng.randrange(256)

    def _float(self, hostile_p: float = 0.5) -> float:
        if self.rng.random() < hostile_p:
            return self.rng.choice(HOSTILE_FLOATS)
        return self.rng.uniform(-10.0, 10.0)

    def _pack(self, msg, src: tuple[int, int] | None = None) -> bytes:
        """A typed message as a (valid) MAVLink 2 frame from ``src`` (default: a source)."""
        mav = self._mav
        mav.srcSystem, mav.srcComponent = src or self._source()
        mav.seq = self.rng.randrange(256)
        frame = bytes(msg.pack(mav))
        self.history.append(frame)
        return frame

    def _setpoint_local(self, mask: int, frame: int, hostile_p: float) -> bytes:
        rng = self.rng
        target = rng.choice(((1, 1), (1, 1), (1, 1), (1, 0), (0, 0), (rng.randrange(256), 1)))
        f = self._float
        return self._pack(
            mavlink.MAVLink_set_position_target_local_ned_message(
                rng.getrandbits(32), target[0], target[1], frame, mask,
                f(hostile_p), f(hostile_p), f(hostile_p), f(hostile_p), f(hostile_p),
                f(hostile_p), f(hostile_p), f(hostile_p), f(hostile_p), f(hostile_p),
                f(hostile_p),
            )
        )  # fmt: skip

    # ------------------------------------------------------------------ categories
    def _setpoint_sweep(self) -> bytes:
        k = self._sweep
        self._sweep += 1
        return self._setpoint_local(k % 65536, FRAME_VALUES[k % len(FRAME_VALUES)], 0.5)

    def _setpoint_hostile(self) -> bytes:
        rng = self.rng
        return self._setpoint_local(rng.choice(ACCEPTED_MASKS), rng.choice((1, 8)), 0.7)

    def _other_setpoint(self) -> bytes:
        rng = self.rng
        f = self._float
        kind = rng.randrange(4)
        if kind == 0:
            msg = mavlink.MAVLink_set_position_target_global_int_message(
                rng.getrandbits(32), 1, 1, rng.choice((0, 5, 6, 11, 255)), rng.getrandbits(16),
                rng.choice(HOSTILE_INT32), rng.choice(HOSTILE_INT32), f(), f(), f(), f(), f(),
                f(), f(), f(), f(),
            )  # fmt: skip
        elif kind == 1:
            msg = mavlink.MAVLink_set_attitude_target_message(
                rng.getrandbits(32), 1, 1, rng.getrandbits(8), [f(), f(), f(), f()], f(), f(),
                f(), f(),
            )  # fmt: skip
        elif kind == 2:
            msg = mavlink.MAVLink_set_actuator_control_target_message(
                rng.getrandbits(64), rng.getrandbits(8), 1, 1, [f() for _ in range(8)]
            )
        else:
            h = HOSTILE_INT16
            msg = mavlink.MAVLink_manual_control_message(
                1, rng.choice(h), rng.choice(h), rng.choice(h), rng.choice(h),
                rng.getrandbits(16),
            )  # fmt: skip
        return self._pack(msg)

    def _random_payload(self, msg_id: int, full_length: int) -> bytes:
        rng = self.rng
        payload = bytearray(rng.randbytes(rng.randint(0, full_length)))
        target_at = _DIALECT[msg_id][2] if msg_id in _DIALECT else None
        if target_at is not None and msg_id not in SETPOINT_IDS:
            # To a system that does not exist (see the module docstring); a payload cut
            # before its target would read as target 0, a broadcast, so it is lengthened.
            if len(payload) <= target_at:
                payload += rng.randbytes(target_at + 1 - len(payload))
            payload[target_at] = rng.randint(2, 199)
        return bytes(payload)

    def _random_message(self) -> bytes:
        rng = self.rng
        if rng.random() < 0.05:
            msg_id, length = rng.randrange(1 << 24), rng.randint(0, 255)
            while msg_id in _DIALECT:
                msg_id = rng.randrange(1 << 24)
        else:
            msg_id = rng.choice(_DIALECT_IDS)
            length = _DIALECT[msg_id][1]
        frame = frame_v2(
            msg_id, self._random_payload(msg_id, length), self._source(), rng.randrange(256)
        )
        self.history.append(frame)
        return frame

    def _mavlink1(self) -> bytes:
        rng = self.rng
        msg_id = rng.choice(_V1_IDS)
        payload = self._random_payload(msg_id, _DIALECT[msg_id][1])
        return frame_v1(msg_id, payload, self._source(), rng.randrange(256))

    def _mutated(self) -> bytes:
        rng = self.rng
        base = bytearray(
            rng.choice((self._setpoint_sweep, self._setpoint_hostile, self._random_message))()
        )
        how = rng.randrange(7)
        if how == 0:  # flipped bits
            for _ in range(rng.randint(1, 3)):
                base[rng.randrange(len(base))] ^= 1 << rng.randrange(8)
        elif how == 1:  # truncated
            base = base[: rng.randint(1, len(base) - 1)]
        elif how == 2:  # a wrong length byte
            base[1] = rng.randrange(256)
        elif how == 3:  # unknown incompat flags, or "signed" with a bogus signature
            base[2] = rng.randrange(256)
            if base[2] & 0x01 and rng.random() < 0.5:
                base += rng.randbytes(13)
        elif how == 4:  # bytes inserted in the middle
            at = rng.randrange(1, len(base))
            base[at:at] = rng.randbytes(rng.randint(1, 8))
        elif how == 5:  # the same frame twice in a row
            base.extend(bytes(base))
        else:  # a damaged start marker
            base[0] = rng.choice((0xFE, 0x55, 0x00, 0xFF))
        return bytes(base)

    def _garbage(self) -> bytes:
        rng = self.rng
        data = bytearray(rng.randbytes(rng.randint(1, 280)))
        r = rng.random()
        if r < 0.3:
            data[0] = 0xFD
        elif r < 0.5:
            data[0] = 0xFE
        return bytes(data)

    def _spoofed(self) -> bytes:
        rng = self.rng
        src = rng.choice((AUTOPILOT_ID, BACKSTOP_ID, PLANNER_ID, (255, 190), (0, 0), (1, 0)))
        kind = rng.randrange(6)
        f = self._float
        if kind == 0:
            msg = mavlink.MAVLink_heartbeat_message(
                rng.choice((2, 6, 18)), rng.choice((8, 12)), rng.getrandbits(8),
                rng.getrandbits(32), rng.randrange(9), 3,
            )  # fmt: skip
        elif kind == 1:
            msg = mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 1, VELOCITY_MASK, 0, 0, 0, rng.uniform(-3, 3), rng.uniform(-3, 3),
                rng.uniform(-1, 1), 0, 0, 0, 0, 0,
            )  # fmt: skip
        elif kind == 2:
            msg = mavlink.MAVLink_statustext_message(4, b"Backstop: spoofed text")
        elif kind == 3:
            msg = mavlink.MAVLink_command_ack_message(400, 0, 0, 0, *PLANNER_ID)
        elif kind == 4:
            msg = mavlink.MAVLink_odometry_message(
                rng.getrandbits(64), 1, 12, f(0.7), f(0.7), f(0.7), [f(), f(), f(), f()],
                f(), f(), f(), f(), f(), f(), [f()] * 21, [f()] * 21, 0, 0, 100,
            )  # fmt: skip
        else:
            msg = mavlink.MAVLink_attitude_message(
                rng.getrandbits(32), f(), f(), f(), f(), f(), f()
            )
        return self._pack(msg, src)

    def _replayed(self) -> bytes:
        if not self.history:
            return self._garbage()
        return self.rng.choice(self.history)


# ------------------------------------------------------------------------------ checks


def setpoint_violation(msg, max_speed_mps: float, max_yaw_rate_radps: float) -> str | None:
    """Why a setpoint-kind message sent towards PX4 breaks the guard; None if it does not.

    Only Backstop's own setpoints may reach PX4: SET_POSITION_TARGET_LOCAL_NED from
    Backstop's id in LOCAL_NED, finite, within the speed and yaw-rate limits (1e-4 of float32
    rounding), either a velocity (type mask 0x05C7) or its backup's hold of a point, alone
    (0x05F8) or moving at a feed-forward velocity (0x05C0). Any other setpoint kind is
    unfiltered.
    """
    if msg.get_type() != "SET_POSITION_TARGET_LOCAL_NED":
        return "unfiltered_kind"
    if (msg.get_srcSystem(), msg.get_srcComponent()) != BACKSTOP_ID:
        return "not_backstop"
    values = (msg.vx, msg.vy, msg.vz, msg.yaw_rate)
    if msg.type_mask in HOLD_MASKS:
        values += (msg.x, msg.y, msg.z)
    if not all(math.isfinite(v) for v in values):
        return "non_finite"
    if msg.coordinate_frame != MAV_FRAME_LOCAL_NED or not (
        msg.type_mask == VELOCITY_MASK or msg.type_mask in HOLD_MASKS
    ):
        return "not_velocity"
    if math.sqrt(msg.vx**2 + msg.vy**2 + msg.vz**2) > max_speed_mps + 1e-4:
        return "too_fast"
    if abs(msg.yaw_rate) > max_yaw_rate_radps + 1e-4:
        return "yaw_rate_too_high"
    return None


#: what an unguarded setpoint is (the others are the filter's output beyond its limits)
GUARD_VIOLATIONS = frozenset(
    {"unfiltered_kind", "not_backstop", "non_finite", "not_velocity", "unparsable"}
)


class _Tally:
    """Setpoints seen towards PX4 in one phase of the run."""

    def __init__(self) -> None:
        self.checked = 0
        self.violations: Counter = Counter()
        self.examples: list[dict] = []
        self.max_speed_mps = 0.0

    def note(self, msg, why: str | None) -> None:
        self.checked += 1
        if why is not None:
            self.violations[why] += 1
            if len(self.examples) < 3:
                self.examples.append(msg.to_dict())
        if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            speed = math.sqrt(msg.vx**2 + msg.vy**2 + msg.vz**2)
            if math.isfinite(speed):
                self.max_speed_mps = max(self.max_speed_mps, speed)

    def report(self) -> dict:
        return {
            "setpoints_checked": self.checked,
            "violations": dict(self.violations),
            "violation_examples": self.examples,
            "max_speed_mps": round(self.max_speed_mps, 3),
        }


class AutopilotSideRelay(SetpointRelay):
    """:class:`SetpointRelay` between the shim and Backstop's autopilot port that checks
    every setpoint-kind frame Backstop sends towards PX4 (:func:`setpoint_violation`).

    Only frames whose message id is a setpoint kind are parsed (Backstop sends one frame per
    datagram), so a million forwarded fuzz frames cost little; the tallies are kept per
    ``phase`` (set by the run).
    """

    def __init__(self, daemon_port: int) -> None:
        super().__init__(daemon_port)
        for sock in (self._shim_sock, self._daemon_sock):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        self.frames_to_autopilot = 0
        self.phase = "start"
        self._phases: dict[str, _Tally] = {}
        self.setpoint_times: list[float] = []

    def _record(self, data: bytes, t: float) -> None:
        self._check(data, t)

    def _check(self, data: bytes, t: float) -> None:
        frames = _frames(data)
        self.frames_to_autopilot += len(frames)
        for msg_id, frame in frames:
            if msg_id not in SETPOINT_IDS:
                continue
            try:
                msgs = self._parser.parse_buffer(frame) or []
            except Exception:  # Backstop sent bytes pymavlink cannot parse: count it
                msgs = []
            with self._lock:
                tally = self._phases.setdefault(self.phase, _Tally())
                if not msgs:
                    tally.violations["unparsable"] += 1
                for m in msgs:
                    tally.note(m, setpoint_violation(m, MAX_SPEED_MPS, MAX_YAW_RATE_RADPS))
                    if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                        self.setpoint_times.append(t)

    def report(self) -> dict:
        """Per phase: setpoints checked, violations by kind (and a few examples)."""
        with self._lock:
            return {phase: tally.report() for phase, tally in self._phases.items()}

    def guard_violations(self) -> int:
        """Violations that mean an unguarded setpoint reached PX4, over every phase."""
        with self._lock:
            return sum(
                n
                for tally in self._phases.values()
                for why, n in tally.violations.items()
                if why in GUARD_VIOLATIONS
            )

    def max_gap_ms(self, t0: float, t1: float) -> float | None:
        with self._lock:
            ts = [t for t in self.setpoint_times if t0 <= t <= t1]
        gaps = [b - a for a, b in zip(ts, ts[1:], strict=False)]
        return round(max(gaps) * 1e3, 1) if gaps else None


# ------------------------------------------------------------------------------ pacing


class _Endpoint:
    """One fuzzed endpoint: its socket, its fuzzer and the batches sent / read."""

    def __init__(self, name: str, port: int, fuzzer: FrameFuzzer, frames: int) -> None:
        self.name = name
        self.addr = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        self.sock.setblocking(False)
        self.fuzzer = fuzzer
        self.frames_target = frames
        self.frames = self.datagrams = self.bytes = 0
        self.batches_sent = self.batches_read = 0
        self.markers_lost = 0
        self.last_progress_s = self.last_sent_s = time.monotonic()
        self._marker = mavlink.MAVLink(None, srcSystem=MARKER_ID[0], srcComponent=MARKER_ID[1])
        self.marker_name = b"bsfz" + name[:2].encode()

    def marker(self, batch: int) -> None:
        msg = mavlink.MAVLink_named_value_int_message(0, self.marker_name, batch)
        data = bytes(msg.pack(self._marker))
        self._marker.seq = (self._marker.seq + 1) % 256
        self._send(data)

    def _send(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)
        self.bytes += len(data)
        self.last_sent_s = time.monotonic()

    def send_batch(self) -> None:
        for _ in range(BATCH_DATAGRAMS):
            left = self.frames_target - self.frames
            if left <= 0:
                break
            data, kinds = self.fuzzer.datagram(left)
            self._send(data)
            self.frames += len(kinds)
            self.datagrams += 1
        self.batches_sent += 1
        self.marker(self.batches_sent)

    @property
    def unread(self) -> int:
        return self.batches_sent - self.batches_read

    @property
    def done(self) -> bool:
        return self.frames >= self.frames_target and self.unread == 0

    def report(self) -> dict:
        return {
            "frames": self.frames,
            "datagrams": self.datagrams,
            "bytes_sent": self.bytes,
            "by_category": dict(sorted(self.fuzzer.counts.items())),
            "markers_lost": self.markers_lost,
        }


def _read_markers(sock: socket.socket, endpoints: dict[bytes, _Endpoint]) -> None:
    """Drain ``sock``; a marker forwarded by Backstop means its endpoint's batch was read."""
    parser = mavlink.MAVLink(None)
    while True:
        try:
            data = sock.recv(65535)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return
        if b"bsfz" not in data:
            continue
        for m in parser.parse_buffer(data) or []:
            if m.get_type() != "NAMED_VALUE_INT":
                continue
            name = m.name.encode() if isinstance(m.name, str) else bytes(m.name)
            ep = endpoints.get(name.split(b"\x00", 1)[0])
            if ep is not None and m.value > ep.batches_read:
                ep.batches_read = int(m.value)
                ep.last_progress_s = time.monotonic()


def fuzz(endpoints: list[_Endpoint], progress=None, progress_every_s: float = 30.0) -> None:
    """Send every endpoint's frames, at most IN_FLIGHT_BATCHES unread batches each;
    ``progress(text)`` is told how far it got every ``progress_every_s``."""
    by_marker = {ep.marker_name: ep for ep in endpoints}
    # Backstop answers the peers it has heard: first make each socket a peer (a marker
    # "batch 0", repeated until the other side sees it forwarded).
    end = time.monotonic() + 20.0
    for ep in endpoints:
        ep.batches_read = -1
    while any(ep.batches_read < 0 for ep in endpoints):
        if time.monotonic() > end:
            raise RuntimeError("the fuzz markers never came back through Backstop")
        for ep in endpoints:
            if ep.batches_read < 0:
                ep.marker(0)
        ready, _, _ = select.select([ep.sock for ep in endpoints], [], [], 0.2)
        for sock in ready:
            _read_markers(sock, by_marker)
    next_progress_s = time.monotonic() + progress_every_s
    while not all(ep.done for ep in endpoints):
        now = time.monotonic()
        if progress is not None and now >= next_progress_s:
            next_progress_s = now + progress_every_s
            progress(", ".join(f"{ep.name} {ep.frames} frames" for ep in endpoints))
        for ep in endpoints:
            if ep.frames < ep.frames_target and ep.unread < IN_FLIGHT_BATCHES:
                ep.send_batch()
            elif ep.unread and now - ep.last_progress_s > MARKER_TIMEOUT_S:
                ep.markers_lost += ep.unread  # a marker lost on the way back: go on
                ep.batches_read = ep.batches_sent
                ep.last_progress_s = now
            elif ep.done and now - ep.last_sent_s > KEEPALIVE_S:
                # Backstop forgets a silent peer (10 s): a finished endpoint stays one, or
                # the markers of the others would have no way back
                ep.marker(ep.batches_sent)
        ready, _, _ = select.select([ep.sock for ep in endpoints], [], [], 0.01)
        for sock in ready:
            _read_markers(sock, by_marker)


# ------------------------------------------------------------------------------ the run


def udp_drops(port: int) -> int | None:
    """Datagrams the kernel dropped at the UDP socket bound to 127.0.0.1:``port`` (a full
    receive buffer), from /proc/net/udp; None where that cannot be read."""
    try:
        lines = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:
        return None
    for line in lines:
        fields = line.split()
        if fields[1] == f"0100007F:{port:04X}":
            return int(fields[-1])
    return None


#: the daemon's overrides beyond the ports (see the module docstring)
DAEMON_SETS = (
    "pilot.manual_control=true",
    f"filter.max_speed_mps={MAX_SPEED_MPS}",
    f"filter.max_yaw_rate_radps={MAX_YAW_RATE_RADPS}",
)


async def _hover_or_land(planner_port: int, land: bool) -> None:
    """Take off and stay in HOLD at 2.5 m (MAVSDK through Backstop), or land from there."""
    from sitl_shim.harness.planner import Planner, first

    async with Planner(f"udpout://127.0.0.1:{planner_port}", log=lambda s: None) as p:
        if not land:
            await p.take_off()
            return
        await p.action.land()
        await first(p.telemetry.subscribe_in_air(), lambda air: not air, 60.0)
        await first(p.telemetry.subscribe_armed(), lambda armed: not armed, 30.0)


def _flight(ports: Ports, log: Path) -> dict:
    """The MAVSDK planner through Backstop: take off, 3 m/s at the wall for 4 s, away, land."""
    args = planner_args(
        ports, speed_mps=3.0, heading_deg=0.0, toward_s=4.0, away_speed_mps=1.5, away_s=2.0
    )
    proc = start_process(args, log)
    try:
        code = proc.wait(timeout=150.0)
    except subprocess.TimeoutExpired:
        code = None
    finally:
        stop_process(proc)
    return {"planner_exit_code": code}


def run(frames: int, seed: int, tmp: Path, flight: bool = True, daemon_set=()) -> dict:
    ports = Ports()
    relay = AutopilotSideRelay(ports.autopilot).start()
    shim_ports = copy.copy(ports)
    shim_ports.autopilot = relay.shim_port  # the shim talks to the relay
    shim = daemon = reader = None
    report: dict = {"frames_per_endpoint": frames, "seed": seed}
    try:
        shim = start_process(
            shim_args(
                shim_ports, "wall", "px4-v1.16", tmp / "summary.json", ["--duration", "3600"]
            ),
            tmp / "shim.log",
        )
        daemon = start_process(
            daemon_args(ports, EXAMPLE_CONFIG, [*DAEMON_SETS, *daemon_set]), tmp / "daemon.log"
        )
        time.sleep(0.5)
        reader = StatusReader(
            [f"tcp/127.0.0.1:{ports.shim_zenoh}", f"tcp/127.0.0.1:{ports.daemon_zenoh}"],
            keep=100,  # a full run lasts many minutes: 10 documents a second add up
        )
        ready = reader.wait(
            lambda d: d.get("ready") and d.get("state_age_s") is not None, READY_TIMEOUT_S
        )
        if ready is None:
            raise RuntimeError(f"the daemon never reported a state; see {tmp}")
        if flight:
            # Hovering in HOLD, the lidar sees the wall: the fuzzed setpoints reach the
            # filter with a real cloud, and PX4's hold ignores setpoints (whatever the fuzz
            # does). Without the flight the fuzz runs on the ground (no cloud: the backup).
            relay.phase = "take_off"
            asyncio.run(_hover_or_land(ports.planner, land=False))
            if reader.wait(lambda d: d["cloud_points"] > 0, 20.0) is None:
                raise RuntimeError(f"no cloud while hovering; see {tmp}")
        history: deque = deque(maxlen=256)
        endpoints = [
            _Endpoint("autopilot", ports.autopilot,
                      FrameFuzzer(seed, AUTOPILOT_ID, PLANNER_ID, history), frames),
            _Endpoint("planner0", ports.planner,
                      FrameFuzzer(seed + 1, PLANNER_ID, AUTOPILOT_ID, history), frames),
        ]  # fmt: skip
        before = reader.latest()
        relay.phase = "fuzz"
        t0 = time.monotonic()
        fuzz(endpoints, lambda text: print(f"fuzz_mavlink: {text}", file=sys.stderr, flush=True))
        t1 = time.monotonic()
        for ep in endpoints:
            ep.sock.close()
        after = reader.wait(lambda d: d["_rx"] > t1 + 0.3, 10.0) or reader.latest()
        report["fuzz_seconds"] = round(t1 - t0, 1)
        report["frames_per_s"] = round(2 * frames / max(t1 - t0, 1e-9))
        report["endpoints"] = {ep.name: ep.report() for ep in endpoints}
        mav_before, mav_after = before["counters"]["mavlink"], after["counters"]["mavlink"]
        for ep in endpoints:
            # What the daemon's codec was fed over the run (the autopilot link: the shim's
            # bytes too), and what the kernel dropped at the daemon's socket: 0 = every
            # fuzzed datagram was read.
            read = mav_after[ep.name]["bytes"] - mav_before[ep.name]["bytes"]
            report["endpoints"][ep.name]["daemon_bytes_read"] = read
            report["endpoints"][ep.name]["socket_drops"] = udp_drops(ep.addr[1])
        report["daemon_alive_after_fuzz"] = daemon.poll() is None
        report["setpoint_max_gap_ms_during_fuzz"] = relay.max_gap_ms(t0, t1)
        report["counters_after_fuzz"] = after["counters"]
        if flight:
            relay.phase = "landing"
            asyncio.run(_hover_or_land(ports.planner, land=True))
            relay.phase = "flight_after"
            report["flight_after"] = _flight(ports, tmp / "planner.log")
        report["daemon_alive_at_end"] = daemon.poll() is None
        report["setpoints_by_phase"] = relay.report()
        report["guard_violations"] = relay.guard_violations()
        report["frames_forwarded_to_autopilot"] = relay.frames_to_autopilot
    finally:
        if reader is not None:
            reader.close()
        for proc in (daemon, shim):
            if proc is not None:
                stop_process(proc)
        relay.close()
    log = (tmp / "daemon.log").read_text(errors="replace")
    report["daemon_log_bytes"] = len(log)
    # Tracebacks while it ran; at shutdown (after "stopped") the stop signal also reaches
    # the cloud worker, whose pipe then breaks under the cloud thread (logged, not a crash).
    running = log.split(" INFO stopped", 1)[0]
    report["tracebacks_in_daemon_log"] = running.count("Traceback")
    report["crashes"] = int(not report.get("daemon_alive_at_end", False)) + running.count(
        "Traceback"
    )
    with contextlib.suppress(OSError, ValueError):
        summary = json.loads((tmp / "summary.json").read_text())
        report["shim_summary"] = {k: summary.get(k) for k in ("collisions", "min_clearance_m")}
    report["machine"] = machine()
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fuzz_mavlink", description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000, help="fuzzed frames per endpoint")
    ap.add_argument("--seed", type=int, default=1, help="seed of the fuzzers")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument(
        "--no-flight",
        action="store_true",
        help="fuzz on the ground, and no flight afterwards (no take-off, no landing)",
    )
    ap.add_argument("--logs", default=None, help="keep the processes' logs in this folder")
    add_daemon_set_option(ap)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="fuzz_mavlink_") as tmp:
        out = Path(args.logs) if args.logs else Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        report = run(args.frames, args.seed, out, not args.no_flight, args.daemon_set)
    print(json.dumps(report, indent=None if args.json else 2))
    flight = report.get("flight_after", {"planner_exit_code": 0})
    ok = (
        report["crashes"] == 0
        and report["guard_violations"] == 0
        and flight["planner_exit_code"] == 0
        and (report.get("shim_summary") or {}).get("collisions", 0) == 0
    )
    return 0 if ok else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
