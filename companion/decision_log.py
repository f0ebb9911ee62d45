"""The decision log: every safety-filter step, with enough to re-run it offline.

``DecisionLogWriter`` appends records; ``read_log`` / ``LogReader`` read them back;
``companion.replay`` re-runs :meth:`SafetyFilter.step` on the logged inputs and compares.

Format (version 1)
------------------
Why binary: a step carries the full float64 inputs (the 16-state, the command) and the
compared outputs, so a replay can reproduce the filter bit for bit. As JSON with
round-trippable floats that is ~900 bytes per step; as packed little-endian structs it is
~300 bytes, and a record framed with its length and checksum makes a tail torn by a kill
detectable. Clouds are binary anyway (base64 would add a third).

A file starts with the 8-byte magic ``b"BSTPDLG1"``, then records::

    kind     u8       b"H" header, b"C" cloud, b"S" step, b"N" note-sent
    length   u32 LE   payload bytes
    payload  length bytes
    crc32    u32 LE   zlib.crc32 of kind + length + payload

A reader stops at the first record that is incomplete or fails its checksum (the daemon may be
killed mid-write); everything before it is valid. Each file is self-contained: it begins with a
header, the cloud(s) in use and the command last sent, also after rotation.

Payloads (all numbers little-endian; times are seconds on the vehicle time base, vectors in
the core world frame, z-up, SI units):

``H`` header, UTF-8 JSON object: ``format`` ("backstop-decision-log"), ``version`` (1),
``filter_config`` (every :class:`FilterConfig` field), ``model_preset`` (preset name),
``model_params`` (the preset's ``ModelParams.as_array()``, to detect a changed preset),
``reasons`` (the step reason codes: ``reasons[code]`` is the :class:`Reason` value),
``commits`` (the commit codes), ``file_index`` (0 for the first file of a writer, +1 per
rotation) and ``extra`` (caller's dict, e.g. daemon config and versions).

``C`` cloud: ``cloud_id u32, stamp_s f64, n_points u32, itemsize u8`` then zlib-compressed
coordinates: float32 (itemsize 4) when every coordinate is exactly a float32, else float64
(itemsize 8), so the logged points are always exactly the indexed points. Before compression
they are laid out as columns (N x, then N y, then N z, little-endian) and byte-shuffled (byte 0
of every value, then byte 1, ...; HDF5's "shuffle" filter). Log the points of the
``PointIndex`` the filter used (``index.points``, tree order): the replay rebuilds exactly
that tree from them. A daemon that rounds its cloud to float32 before indexing halves this
record. An index whose points carry ages (``PointIndex.ages_s``, some non-zero) appends a
second zlib stream after the first: the N ages as float64, in tree order (a reader finds it
in the first stream's unused data).

``S`` step: ``now_s f64, flags u16``, then these fields in this order, each present only if
its flag is set (bytes in parentheses):

- 0x001 state (136): ``stamp_s f64``, ``x`` 16 x f64 (the core state vector);
- 0x002 command (40): ``stamp_s f64``, ``v_des`` 3 x f64 m/s, ``yaw_rate f64`` rad/s;
- 0x004 cloud (4): ``cloud_id u32``, the cloud record whose stamp and points were used;
- 0x040 decision v_des (32): ``v_des`` 3 x f64, ``yaw_rate_des f64``; instead, flag 0x080
  says "exactly the command's", and neither flag says zero;
- 0x100 decision time (8): the Decision's ``now_s f64`` when it differs from the step's;
- always (50): ``reason u8``, ``commit u8`` (indices into the header's lists), ``v_safe`` 3 x
  f64 m/s, ``yaw_rate_safe f64`` rad/s, ``lambda f64``, ``h_T f64`` m: the compared outputs,
  exact;
- always (40): ``h_now, h_b, h_commit, nearest_distance`` 4 x f32 m, ``v_perf`` 3 x f32 and
  ``v_b`` 3 x f32 m/s (for reading, not compared);
- 0x008 nearest point (12): 3 x f32 m;
- 0x020 margin inflation (4): f32 m;
- 0x010 (no bytes): the command was clamped;
- 0x200 hold (24): the held point ``hold_position_m`` 3 x f64 m, when the setpoint sent is a
  position hold (exact: it is part of what was sent), after the f32 block.

A typical step (state, command, cloud and a nearest point) is 292 bytes, 301 with framing.

``N`` note-sent: ``now_s f64`` and the (4,) command ``[vx, vy, vz, yaw_rate]`` f64 that was sent
instead of the last step's decision (``SafetyFilter.note_sent``; a ``reset`` is all zeros).

Reading yields dicts: ``{"kind": "header", ...JSON...}``, ``{"kind": "cloud", "cloud_id",
"stamp_s", "points" (N, 3) float64, "ages_s" (N,) float64 | None, "views"
ObservedViews | None}``, ``{"kind": "sent",
"now_s", "command" (4,)}`` and
``{"kind": "step", "now_s", "state": {"stamp_s", "x"} | None, "command": {"stamp_s", "v_des",
"yaw_rate"} | None, "cloud_id": int | None, "decision": {...}}`` whose decision has the keys of
:meth:`Decision.to_record` (plus ``v_b``) at the stored precision, non-finite values kept as
floats (:func:`decision_json` turns them into None for JSON).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import struct
import threading
import zlib
from collections import OrderedDict
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from companion.core.decision import Command, Decision, Reason, VehicleState

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MAGIC",
    "DecisionLogError",
    "DecisionLogWriter",
    "LogReader",
    "read_log",
]

MAGIC = b"BSTPDLG1"
FORMAT_NAME = "backstop-decision-log"
FORMAT_VERSION = 1

KIND_HEADER = ord("H")
KIND_CLOUD = ord("C")
KIND_STEP = ord("S")
KIND_SENT = ord("N")
_KINDS = {KIND_HEADER: "header", KIND_CLOUD: "cloud", KIND_STEP: "step", KIND_SENT: "sent"}

F_STATE = 0x001
F_COMMAND = 0x002
F_CLOUD = 0x004
F_NEAREST = 0x008
F_CLAMPED = 0x010
F_INFLATION = 0x020
F_VDES_EXPLICIT = 0x040
F_VDES_COMMAND = 0x080
F_DECISION_TIME = 0x100
F_HOLD = 0x200

REASON_CODES: tuple[str, ...] = tuple(r.value for r in Reason)
COMMIT_CODES: tuple[str, ...] = ("candidate", "v_b", "zero", "none", "escape")
_REASON_INDEX = {r: REASON_CODES.index(r.value) for r in Reason}
_COMMIT_INDEX = {c: i for i, c in enumerate(COMMIT_CODES)}

_FRAME = struct.Struct("<BI")
_CRC = struct.Struct("<I")
_STEP_HEAD = struct.Struct("<dH")
_STATE = struct.Struct("<d16d")
_COMMAND = struct.Struct("<d3dd")
_CLOUD_ID = struct.Struct("<I")
_VEC4 = struct.Struct("<4d")
_VEC3 = struct.Struct("<3d")
_F64 = struct.Struct("<d")
_OUT_EXACT = struct.Struct("<BB6d")
_OUT_F32 = struct.Struct("<10f")
_F32x3 = struct.Struct("<3f")
_F32 = struct.Struct("<f")
_CLOUD_HEAD = struct.Struct("<IdIB")
_SENT = struct.Struct("<d4d")

# A record longer than this is garbage (a torn length field), not a cloud.
_MAX_PAYLOAD = 1 << 31


class DecisionLogError(ValueError):
    """The file is not a decision log (or cannot be opened as one)."""


def _frame(kind: int, payload: bytes) -> bytes:
    head = _FRAME.pack(kind, len(payload))
    return head + payload + _CRC.pack(zlib.crc32(payload, zlib.crc32(head)))


def _json_default(value: object) -> object:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    return repr(value)


_F32_MAX = 3.4028234663852886e38


def _f32(value: float) -> float:
    """``value`` as something struct's "f" accepts (huge finite values become ±inf)."""
    v = float(value)
    return v if abs(v) <= _F32_MAX or v != v else math.copysign(math.inf, v)


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


# --------------------------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------------------------


def encode_header(
    filter_config: object, model_preset: str, extra: dict | None, file_index: int = 0
) -> bytes:
    """The header payload (UTF-8 JSON); ``filter_config`` is a ``FilterConfig``."""
    if dataclasses.is_dataclass(filter_config) and not isinstance(filter_config, type):
        config = dataclasses.asdict(filter_config)
    else:
        config = dict(filter_config)  # type: ignore[call-overload]
    model_params: list[float] | None = None
    try:
        from companion.core import params as _params

        model_params = [float(v) for v in _params.get_preset(model_preset).as_array()]
    except ValueError:
        model_params = None
    doc = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "filter_config": config,
        "model_preset": model_preset,
        "model_params": model_params,
        "reasons": list(REASON_CODES),
        "commits": list(COMMIT_CODES),
        "file_index": int(file_index),
        "extra": extra or {},
    }
    return json.dumps(doc, default=_json_default, separators=(",", ":")).encode()


def encode_cloud(
    cloud_id: int, stamp_s: float, points: object, level: int = 1, views: object = None
) -> bytes:
    """The cloud payload: float32 when lossless, else float64; shuffled, zlib ``level``.

    Then, as further zlib streams: the points' ages (f64, when any is not 0 or when views
    follow), and the views (``ObservedViews``: V rows of origin x, y, z, tan_up, tan_down,
    range, f64)."""
    pts = getattr(points, "points", points)  # a PointIndex logs its indexed points
    arr = np.asarray(pts, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {arr.shape}")
    as32 = arr.astype(np.float32)
    with np.errstate(invalid="ignore"):
        lossless = bool(np.array_equal(as32.astype(np.float64), arr))
    data = as32 if lossless else arr
    itemsize = data.dtype.itemsize
    # Columns (all x, all y, all z), then the byte shuffle: lidar coordinates share their
    # sign/exponent bytes, which then sit together; zlib alone saves 5-10 % of raw floats,
    # shuffled ~20-30 %, and runs ~2x faster on the more regular stream.
    cols = np.ascontiguousarray(data.T, dtype=data.dtype.newbyteorder("<"))
    shuffled = np.ascontiguousarray(cols.reshape(-1).view(np.uint8).reshape(-1, itemsize).T)
    head = _CLOUD_HEAD.pack(int(cloud_id), float(stamp_s), arr.shape[0], itemsize)
    out = head + zlib.compress(shuffled.tobytes(), level)
    ages = getattr(points, "ages_s", None)
    if views is not None and ages is None:
        ages = np.zeros(arr.shape[0])
    if ages is not None and (views is not None or np.any(np.asarray(ages) != 0.0)):
        ages = np.ascontiguousarray(ages, dtype="<f8")
        if ages.shape != (arr.shape[0],):
            raise ValueError(f"ages_s must have shape ({arr.shape[0]},), got {ages.shape}")
        out += zlib.compress(ages.tobytes(), level)
    if views is not None:
        rows = np.ascontiguousarray(views.as_rows(), dtype="<f8")
        out += zlib.compress(rows.tobytes(), level)
    return out


def encode_step(
    now_s: float,
    state: VehicleState | None,
    command: Command | None,
    cloud_id: int | None,
    decision: Decision,
) -> bytes:
    """The step payload (see the module docstring for the layout)."""
    # Plain Python floats throughout (``tolist``): indexing numpy arrays element by element
    # costs more than the packing itself, and this runs once per control step.
    now = float(now_s)
    flags = 0
    parts: list[bytes] = []
    if state is not None:
        flags |= F_STATE
        parts.append(_STATE.pack(state.stamp_s, *state.x.tolist()))
    cmd_v = None
    if command is not None:
        flags |= F_COMMAND
        cmd_v = command.v_des.tolist()
        parts.append(_COMMAND.pack(command.stamp_s, *cmd_v, command.yaw_rate))
    if cloud_id is not None:
        flags |= F_CLOUD
        parts.append(_CLOUD_ID.pack(int(cloud_id)))
    d = decision
    vd = d.v_des.tolist()
    yd = float(d.yaw_rate_des)
    if cmd_v is not None and yd == command.yaw_rate and vd == cmd_v:
        flags |= F_VDES_COMMAND
    elif not (yd == 0.0 and vd == [0.0, 0.0, 0.0]):
        flags |= F_VDES_EXPLICIT
        parts.append(_VEC4.pack(*vd, yd))
    if float(d.now_s) != now:
        flags |= F_DECISION_TIME
        parts.append(_F64.pack(d.now_s))
    parts.append(
        _OUT_EXACT.pack(
            _REASON_INDEX[d.reason],
            _COMMIT_INDEX.get(d.commit, 3),
            *d.v_safe.tolist(), d.yaw_rate_safe, d.lambda_, d.h_T_m,
        )
    )  # fmt: skip
    f32 = [d.h_now_m, d.h_b, d.h_commit_m, d.nearest_distance_m, *d.v_perf.tolist(),
           *d.v_b.tolist()]  # fmt: skip
    if d.nearest_point is not None:
        flags |= F_NEAREST
        f32 += np.asarray(d.nearest_point, dtype=np.float64).tolist()
    if d.margin_inflation_m:
        flags |= F_INFLATION
        f32.append(d.margin_inflation_m)
    if d.command_clamped:
        flags |= F_CLAMPED
    parts.append(struct.pack(f"<{len(f32)}f", *[_f32(v) for v in f32]))
    if d.hold_position_m is not None:
        flags |= F_HOLD
        parts.append(_VEC3.pack(*np.asarray(d.hold_position_m, dtype=np.float64).tolist()))
    return _STEP_HEAD.pack(now, flags) + b"".join(parts)


def encode_sent(now_s: float, command: object) -> bytes:
    c = np.asarray(command, dtype=np.float64).reshape(-1)
    if c.shape != (4,):
        raise ValueError(f"command must have shape (4,), got {np.shape(command)}")
    return _SENT.pack(float(now_s), *c)


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------


class DecisionLogWriter:
    """Append-only decision log with size-based rotation; never raises into the caller.

    Args:
        path: the log file. An existing file is rotated away first (kept as ``path.1``), so
            every file starts with a header. Its folder is created if missing.
        rotate_bytes: when the records after a file's preamble reach this size, the file
            becomes ``path.1`` (older ones shift to ``path.2`` ...) and a new file starts
            with the preamble: the header, the current cloud(s) and the last sent command,
            so each file replays on its own.
        keep: rotated files kept besides the current one (the oldest is deleted).
        flush_bytes: records are buffered in memory up to this many bytes, then written with
            one system call. Call :meth:`flush` regularly (about 1 Hz) and at shutdown; a
            kill loses at most the buffer, never corrupts what was written.
        retry_every: after a write error (disk full, permission), records are dropped and
            counted; every this many dropped records a fresh file is tried.
        cloud_zlib_level: zlib level of cloud records (0 stores them, 1 is fast, 9 small).

    Counters (also in :meth:`stats`): ``steps``, ``clouds``, ``records``, ``bytes_written``,
    ``errors`` (failed writes or encodings), ``dropped`` (records lost to errors),
    ``rotations``, ``last_error``. Thread-safe (one lock).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        rotate_bytes: int = 64 * 1024 * 1024,
        keep: int = 5,
        flush_bytes: int = 8192,
        retry_every: int = 256,
        cloud_zlib_level: int = 1,
    ) -> None:
        if int(rotate_bytes) < 1024:
            raise ValueError(f"rotate_bytes must be >= 1024, got {rotate_bytes!r}")
        if int(keep) < 0:
            raise ValueError(f"keep must be >= 0, got {keep!r}")
        self.path = Path(path)
        self.rotate_bytes = int(rotate_bytes)
        self.keep = int(keep)
        self.flush_bytes = max(0, int(flush_bytes))
        self.retry_every = max(1, int(retry_every))
        if not 0 <= int(cloud_zlib_level) <= 9:
            raise ValueError(f"cloud_zlib_level must be in [0, 9], got {cloud_zlib_level!r}")
        self.cloud_zlib_level = int(cloud_zlib_level)
        self.steps = 0
        self.clouds = 0
        self.records = 0
        self.bytes_written = 0
        self.errors = 0
        self.dropped = 0
        self.rotations = 0
        self.last_error: str | None = None
        self._lock = threading.Lock()
        self._file = None  # raw (unbuffered) binary file
        self._size = 0  # bytes of whole records in the current file
        self._preamble_bytes = 0  # magic + header + clouds + sent at its start
        self._buf = bytearray()
        self._buf_records = 0
        self._file_index = 0
        self._header: tuple | None = None  # (filter_config, preset, extra)
        self._clouds: OrderedDict[int, bytes] = OrderedDict()  # newest last, at most 2
        self._last_sent: bytes | None = None  # encoded N payload, None = zeros (fresh)
        self._dropped_since_retry = 0
        self._closed = False
        with self._lock:
            self._guard(self._open_fresh)

    # ---------------------------------------------------------------- public API

    def write_header(self, filter_config: object, model_preset: str, extra: dict) -> None:
        """Record the filter configuration and model preset (once, before the first step)."""
        with self._lock:
            self._header = (filter_config, str(model_preset), dict(extra or {}))
            self._guard(lambda: self._append(KIND_HEADER, self._header_payload()))

    def write_cloud(
        self, cloud_id: int, stamp_s: float, points: object, views: object = None
    ) -> None:
        """Record a cloud the filter is about to use (call when it changes).

        ``stamp_s`` must be the ``CloudSnapshot.stamp_s`` the filter sees; ``points`` the
        indexed points (``index.points``) or the ``PointIndex`` itself; ``views`` its
        ``CloudSnapshot.views``. Compression runs
        outside the lock, so a cloud thread never holds up the control loop's steps.
        """
        payload = self._encode(
            encode_cloud, cloud_id, stamp_s, points, self.cloud_zlib_level, views
        )
        if payload is None:
            return
        with self._lock:

            def go() -> None:
                self._clouds[int(cloud_id)] = payload
                self._clouds.move_to_end(int(cloud_id))
                while len(self._clouds) > 2:
                    self._clouds.popitem(last=False)
                if self._append(KIND_CLOUD, payload, flush=True):
                    self.clouds += 1

            self._guard(go)

    def write_step(
        self,
        now_s: float,
        state: VehicleState | None,
        command: Command | None,
        cloud_id: int | None,
        decision: Decision,
    ) -> None:
        """Record one ``SafetyFilter.step(state, cloud, command, now_s)`` and its Decision.

        ``state``, ``command`` and ``cloud_id`` (the cloud record of the ``CloudSnapshot``;
        None: no cloud) must be exactly what was passed to the filter. Log the Decision that
        was sent; if something else was sent (a missed deadline), log that Decision (e.g.
        ``Decision.backup``) or call :meth:`write_sent` right after.
        """
        payload = self._encode(encode_step, now_s, state, command, cloud_id, decision)
        if payload is None:
            return
        sent = self._encode(encode_sent, now_s, decision.command)
        if sent is None:
            return
        with self._lock:

            def go() -> None:
                if self._append(KIND_STEP, payload, sent=sent):
                    self.steps += 1

            self._guard(go)

    def write_sent(self, now_s: float, command: object) -> None:
        """Record ``SafetyFilter.note_sent(command)`` (or ``reset()``: all zeros), (4,)."""
        payload = self._encode(encode_sent, now_s, command)
        if payload is None:
            return
        with self._lock:
            self._guard(lambda: self._append(KIND_SENT, payload, sent=payload))

    def flush(self) -> None:
        """Write the buffered records to the file (one system call)."""
        with self._lock:
            self._guard(self._write_out)

    def close(self) -> None:
        """Flush and close; later writes are counted as dropped."""
        with self._lock:
            if self._closed:
                return
            self._guard(self._write_out)
            self._close_file()
            self._closed = True

    def stats(self) -> dict:
        return {
            "path": str(self.path),
            "steps": self.steps,
            "clouds": self.clouds,
            "records": self.records,
            "bytes_written": self.bytes_written,
            "errors": self.errors,
            "dropped": self.dropped,
            "rotations": self.rotations,
            "last_error": self.last_error,
        }

    def __enter__(self) -> DecisionLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- internals

    def _encode(self, fn, *args) -> bytes | None:
        """``fn(*args)``, or None with the error counted (bad input never raises)."""
        try:
            return fn(*args)
        except Exception as exc:  # deliberately broad, see _guard
            with self._lock:
                self.errors += 1
                self.dropped += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
            return None

    def _guard(self, fn) -> None:
        # Logging must never take the control loop down: every failure is counted.
        try:
            fn()
        except Exception as exc:  # deliberately broad, see above
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"

    def _header_payload(self) -> bytes:
        assert self._header is not None
        cfg, preset, extra = self._header
        return encode_header(cfg, preset, extra, self._file_index)

    def _append(
        self, kind: int, payload: bytes, *, flush: bool = False, sent: bytes | None = None
    ) -> bool:
        """Buffer one record; False if it was dropped (closed, or no file until a retry).

        ``sent``: the note-sent payload this record implies (what is in flight after it); it
        becomes the preamble's last command for any file opened after this record.
        """
        if self._closed:
            self._lost(sent)
            return False
        if self._file is None:
            self._dropped_since_retry += 1
            if self._dropped_since_retry < self.retry_every:
                self._lost(sent)
                return False
            self._dropped_since_retry = 0
            try:
                self._open_fresh()
            except Exception:
                self._lost(sent)
                raise
        self._buf += _frame(kind, payload)
        self._buf_records += 1
        if sent is not None:
            self._last_sent = sent
        if flush or len(self._buf) >= self.flush_bytes:
            self._write_out()
        return True

    def _lost(self, sent: bytes | None) -> None:
        self.dropped += 1
        if sent is not None:  # the record is lost, but the command was still sent
            self._last_sent = sent

    def _write_out(self, *, may_rotate: bool = True) -> None:
        if self._file is None or not self._buf:
            return
        data = bytes(self._buf)
        n_records = self._buf_records
        self._buf.clear()
        self._buf_records = 0
        try:
            view = memoryview(data)
            while view:
                n = self._file.write(view)
                if not n:
                    raise OSError("short write")
                view = view[n:]
        except OSError:
            # Cut the partial record off so the file stays readable to its last whole record,
            # then stop writing until a retry opens a fresh file.
            self.dropped += n_records
            with contextlib.suppress(OSError):
                self._file.truncate(self._size)
            self._close_file()
            raise
        self._size += len(data)
        self.bytes_written += len(data)
        self.records += n_records
        if may_rotate and self._size - self._preamble_bytes >= self.rotate_bytes:
            self._rotate()

    def _close_file(self) -> None:
        f, self._file = self._file, None
        if f is not None:
            with contextlib.suppress(OSError):
                f.close()

    def _shift_files(self) -> None:
        """path -> path.1 -> path.2 ...; the oldest beyond ``keep`` is deleted."""
        if not self.path.exists():
            return
        if self.keep == 0:
            self.path.unlink()
            return
        oldest = self.path.with_name(f"{self.path.name}.{self.keep}")
        if oldest.exists():
            oldest.unlink()
        for i in range(self.keep - 1, 0, -1):
            src = self.path.with_name(f"{self.path.name}.{i}")
            if src.exists():
                src.rename(self.path.with_name(f"{self.path.name}.{i + 1}"))
        self.path.rename(self.path.with_name(f"{self.path.name}.1"))

    def _open_fresh(self) -> None:
        """Start a new file: magic, header, current clouds, last sent command."""
        self._close_file()
        self.dropped += self._buf_records
        self._buf.clear()
        self._buf_records = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._shift_files()
        self._file = open(self.path, "wb", buffering=0)  # noqa: SIM115 - owned by self
        self._file.write(MAGIC)
        self._size = len(MAGIC)
        self.bytes_written += len(MAGIC)
        preamble = []
        if self._header is not None:
            preamble.append(_frame(KIND_HEADER, self._header_payload()))
        preamble += [_frame(KIND_CLOUD, payload) for payload in self._clouds.values()]
        if self._last_sent is not None:
            preamble.append(_frame(KIND_SENT, self._last_sent))
        self._buf += b"".join(preamble)
        self._buf_records = len(preamble)
        # The preamble alone never triggers a rotation (a cloud may exceed rotate_bytes).
        self._write_out(may_rotate=False)
        self._preamble_bytes = self._size

    def _rotate(self) -> None:
        self.rotations += 1
        self._file_index += 1
        self._open_fresh()


# --------------------------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------------------------


def _decode_step(p: bytes, reasons: list[str], commits: list[str]) -> dict:
    now, flags = _STEP_HEAD.unpack_from(p, 0)
    off = _STEP_HEAD.size
    state = command = cloud_id = None
    if flags & F_STATE:
        vals = _STATE.unpack_from(p, off)
        off += _STATE.size
        state = {"stamp_s": vals[0], "x": np.array(vals[1:], dtype=np.float64)}
    if flags & F_COMMAND:
        vals = _COMMAND.unpack_from(p, off)
        off += _COMMAND.size
        command = {
            "stamp_s": vals[0],
            "v_des": np.array(vals[1:4], dtype=np.float64),
            "yaw_rate": vals[4],
        }
    if flags & F_CLOUD:
        (cloud_id,) = _CLOUD_ID.unpack_from(p, off)
        off += _CLOUD_ID.size
    if flags & F_VDES_EXPLICIT:
        vals = _VEC4.unpack_from(p, off)
        off += _VEC4.size
        v_des, yr_des = list(vals[0:3]), vals[3]
    elif flags & F_VDES_COMMAND and command is not None:
        v_des, yr_des = [float(c) for c in command["v_des"]], command["yaw_rate"]
    else:
        v_des, yr_des = [0.0, 0.0, 0.0], 0.0
    t = now
    if flags & F_DECISION_TIME:
        (t,) = _F64.unpack_from(p, off)
        off += _F64.size
    r_code, c_code, *exact = _OUT_EXACT.unpack_from(p, off)
    off += _OUT_EXACT.size
    f32 = _OUT_F32.unpack_from(p, off)
    off += _OUT_F32.size
    near = None
    if flags & F_NEAREST:
        near = list(_F32x3.unpack_from(p, off))
        off += _F32x3.size
    infl = 0.0
    if flags & F_INFLATION:
        (infl,) = _F32.unpack_from(p, off)
        off += _F32.size
    hold = None
    if flags & F_HOLD:
        hold = list(_VEC3.unpack_from(p, off))
        off += _VEC3.size
    if off != len(p):
        raise ValueError(f"step record has {len(p) - off} unexpected trailing bytes")
    decision = {
        "t": t,
        "reason": reasons[r_code] if r_code < len(reasons) else f"code{r_code}",
        "v_des": v_des,
        "yr_des": yr_des,
        "v_perf": list(f32[4:7]),
        "v_safe": list(exact[0:3]),
        "yr_safe": exact[3],
        "lam": exact[4],
        "h": f32[0],
        "hT": exact[5],
        "hb": f32[1],
        "hc": f32[2],
        "near": near,
        "d": f32[3],
        "commit": commits[c_code] if c_code < len(commits) else f"code{c_code}",
        "v_b": list(f32[7:10]),
    }
    if infl:
        decision["infl"] = infl
    if hold is not None:
        decision["hold"] = hold
    if flags & F_CLAMPED:
        decision["clamped"] = True
    return {
        "kind": "step",
        "now_s": now,
        "state": state,
        "command": command,
        "cloud_id": cloud_id,
        "decision": decision,
    }


def _decode_cloud(p: bytes) -> dict:
    cloud_id, stamp, n, itemsize = _CLOUD_HEAD.unpack_from(p, 0)
    if itemsize not in (4, 8):
        raise ValueError(f"cloud itemsize {itemsize} is not 4 or 8")
    stream = zlib.decompressobj()
    raw = stream.decompress(p[_CLOUD_HEAD.size :]) + stream.flush()
    ages = views = None
    if stream.unused_data:
        ages_stream = zlib.decompressobj()
        ages_raw = ages_stream.decompress(stream.unused_data) + ages_stream.flush()
        ages = np.frombuffer(ages_raw, dtype="<f8").astype(np.float64)
        if ages.shape[0] != n:
            raise ValueError(f"cloud {cloud_id}: {ages.shape[0]} ages for {n} points")
        if not np.any(ages != 0.0):
            ages = None
        if ages_stream.unused_data:
            from companion.core.observed_space import ObservedViews

            rows = np.frombuffer(zlib.decompress(ages_stream.unused_data), dtype="<f8")
            if rows.shape[0] % 6:
                raise ValueError(f"cloud {cloud_id}: views of {rows.shape[0]} values")
            views = ObservedViews.from_rows(rows.reshape(-1, 6))
    if len(raw) != n * 3 * itemsize:
        raise ValueError(f"cloud {cloud_id}: {len(raw)} bytes for {n} points")
    dtype = np.dtype("<f4") if itemsize == 4 else np.dtype("<f8")
    unshuffled = np.frombuffer(raw, dtype=np.uint8).reshape(itemsize, -1).T
    cols = np.ascontiguousarray(unshuffled).view(dtype).reshape(3, n)
    points = np.ascontiguousarray(cols.T, dtype=np.float64)
    return {
        "kind": "cloud",
        "cloud_id": cloud_id,
        "stamp_s": stamp,
        "points": points,
        "ages_s": ages,
        "views": views,
    }


class LogReader:
    """Iterate over the records of one log file; stops cleanly at a torn or corrupt tail.

    Raises :class:`DecisionLogError` (or ``OSError``) when iteration starts on a file that is
    not a decision log. After iteration, ``tail_error`` says why reading stopped early (None
    when the file ended on a record boundary), ``tail_offset`` where, and ``records`` how many
    were read.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.tail_error: str | None = None
        self.tail_offset: int | None = None
        self.records = 0

    def __iter__(self) -> Iterator[dict]:
        with open(self.path, "rb") as f:
            data = f.read()
        if data[: len(MAGIC)] != MAGIC:
            raise DecisionLogError(f"{self.path}: not a decision log (bad magic)")
        reasons = list(REASON_CODES)
        commits = list(COMMIT_CODES)
        off = len(MAGIC)
        end = len(data)
        while off < end:
            if end - off < _FRAME.size + _CRC.size:
                self._stop(off, "truncated record frame")
                return
            kind, length = _FRAME.unpack_from(data, off)
            body = off + _FRAME.size
            if kind not in _KINDS or length > _MAX_PAYLOAD:
                self._stop(off, f"bad record kind {kind} or length {length}")
                return
            if body + length + _CRC.size > end:
                self._stop(off, "truncated record")
                return
            payload = data[body : body + length]
            (crc,) = _CRC.unpack_from(data, body + length)
            if crc != zlib.crc32(payload, zlib.crc32(data[off:body])):
                self._stop(off, "checksum mismatch")
                return
            try:
                if kind == KIND_HEADER:
                    rec = json.loads(payload.decode())
                    rec["kind"] = "header"
                    reasons = list(rec.get("reasons", reasons))
                    commits = list(rec.get("commits", commits))
                elif kind == KIND_CLOUD:
                    rec = _decode_cloud(payload)
                elif kind == KIND_STEP:
                    rec = _decode_step(payload, reasons, commits)
                else:
                    vals = _SENT.unpack(payload)
                    rec = {"kind": "sent", "now_s": vals[0], "command": np.array(vals[1:])}
            except (ValueError, struct.error, zlib.error, UnicodeDecodeError) as exc:
                self._stop(off, f"undecodable {_KINDS[kind]} record: {exc}")
                return
            off = body + length + _CRC.size
            self.records += 1
            yield rec

    def _stop(self, offset: int, why: str) -> None:
        self.tail_offset = offset
        self.tail_error = why


def read_log(path: str | os.PathLike) -> Iterator[dict]:
    """The records of a decision log, in order; a truncated tail is silently ignored."""
    return iter(LogReader(path))


def decision_json(decision: dict) -> dict:
    """A decision dict from :func:`read_log` with non-finite numbers as None (JSON-safe)."""
    out: dict = {}
    for key, value in decision.items():
        if isinstance(value, float):
            out[key] = _finite_or_none(value)
        elif isinstance(value, list):
            out[key] = [_finite_or_none(float(v)) for v in value]
        else:
            out[key] = value
    return out
