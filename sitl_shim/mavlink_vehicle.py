"""The shim's MAVLink side, sans-I/O: bytes in -> autopilot calls, vehicle state -> bytes out.

One :class:`MavlinkVehicle` is one MAVLink link of the vehicle (PX4 runs one ``mavlink``
instance per link, each with its own stream rates). It speaks MAVLink 2, dialect ``common``,
as system 1 / component 1 (MAV_COMP_ID_AUTOPILOT1), and answers the way PX4 SITL does, so
that MAVSDK and pymavlink clients work unchanged:

- HEARTBEAT 1 Hz: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4 (12), base mode with
  CUSTOM_MODE_ENABLED and SAFETY_ARMED, PX4 custom mode (``px4_modes``), system status.
- SYS_STATUS with present/enabled/health bits: gyro, accel, mag, baro, GPS, AHRS, the
  control loops, battery and MAV_SYS_STATUS_PREARM_CHECK. MAVSDK derives its Health from
  these bits (gyro/accel/mag calibration from present+health; global and local position
  from GPS present+health) and ``is_armable`` from the PREARM_CHECK health bit; home position
  ok comes from HOME_POSITION, which MAVSDK also requests with MAV_CMD_REQUEST_MESSAGE until
  it has one. ``health_all_ok`` needs all of these.
- EXTENDED_SYS_STATE (landed state: MAVSDK's in_air), HOME_POSITION, GLOBAL_POSITION_INT
  (MAVSDK's position and velocity_ned), LOCAL_POSITION_NED, ODOMETRY (LOCAL_NED pose, FRD
  body velocity and rates as PX4 sends it, with the pose and velocity covariance actually
  used by the estimator-noise fault), ATTITUDE, ATTITUDE_QUATERNION, ALTITUDE, VFR_HUD,
  BATTERY_STATUS, GPS_RAW_INT (3D fix, 10 satellites).
- COMMAND_ACK for every COMMAND_LONG / COMMAND_INT addressed to us; unknown commands get
  MAV_RESULT_UNSUPPORTED; the legacy SET_MODE message is answered like DO_SET_MODE.
  AUTOPILOT_VERSION on REQUEST_MESSAGE and on the old
  REQUEST_AUTOPILOT_CAPABILITIES. SET_MESSAGE_INTERVAL (-1 disables, 0 restores the default).
- PARAM protocol for the autopilot's small parameter set, PX4 encoding: REAL32 values as
  floats, INT32 values byte-wise in the float field.
- TIMESYNC: a request (tc1 = 0) is answered with tc1 = our time in ns and the request's ts1.
- Bad input (garbage, truncated frames, bad CRC, NaN setpoint fields) is counted and
  dropped; nothing a peer sends raises out of :meth:`MavlinkVehicle.receive`.

Global positions use a flat-earth projection around PX4 SITL's default origin
(47.397742 N, 8.545594 E, 488 m AMSL), which is the local NED origin of the shim's world.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sitl_shim.autopilot import (
    RESULT_ACCEPTED,
    RESULT_DENIED,
    RESULT_UNSUPPORTED,
    Autopilot,
    CommandOutcome,
    PositionTarget,
)
from sitl_shim.physics import euler_to_quaternion_wxyz, rotation_ned_from_frd
from sitl_shim.px4_modes import (
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    base_mode_flags,
    decode_custom_mode,
    mode_from_numbers,
)

# PX4 SITL's default home (ROMFS init.d-posix: PX4_HOME_LAT/LON/ALT).
PX4_SITL_HOME_LAT_DEG = 47.397742
PX4_SITL_HOME_LON_DEG = 8.545594
PX4_SITL_HOME_ALT_M = 488.0
EARTH_RADIUS_M = 6371000.0  # PX4's CONSTANTS_RADIUS_OF_EARTH

# PX4 v1.16.0 release: major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE_OFFICIAL.
PX4_FLIGHT_SW_VERSION = (1 << 24) | (16 << 16) | (0 << 8) | 255
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)

_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
)
_CONTROLS = (
    mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
)
_PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK

# Default stream rates (Hz) per link mode; PX4's "onboard" link streams faster than "normal".
ONBOARD_RATES_HZ = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "HOME_POSITION": 0.5,
    "GLOBAL_POSITION_INT": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "ODOMETRY": 50.0,
    "ATTITUDE": 50.0,
    "ATTITUDE_QUATERNION": 50.0,
    "ALTITUDE": 10.0,
    "VFR_HUD": 10.0,
    "BATTERY_STATUS": 1.0,
    "GPS_RAW_INT": 5.0,
    "POSITION_TARGET_LOCAL_NED": 10.0,
}
NORMAL_RATES_HZ = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "HOME_POSITION": 0.5,
    "GLOBAL_POSITION_INT": 5.0,
    "LOCAL_POSITION_NED": 5.0,
    "ODOMETRY": 0.0,
    "ATTITUDE": 20.0,
    "ATTITUDE_QUATERNION": 0.0,
    "ALTITUDE": 1.0,
    "VFR_HUD": 4.0,
    "BATTERY_STATUS": 0.5,
    "GPS_RAW_INT": 1.0,
    "POSITION_TARGET_LOCAL_NED": 1.5,
}
STREAM_IDS = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in ONBOARD_RATES_HZ}
_ID_TO_STREAM = {v: k for k, v in STREAM_IDS.items()}
# Messages that a REQUEST_MESSAGE may ask for beyond the streams.
_ONE_SHOT = {"AUTOPILOT_VERSION": mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION}

_MAX_STATUSTEXT = 50


@dataclass(frozen=True)
class VehicleState:
    """What the telemetry reports: the autopilot's estimate (NED, FRD, SI)."""

    position_ned: np.ndarray
    velocity_ned: np.ndarray
    euler_rad: np.ndarray  # roll, pitch, yaw
    body_rates_frd: np.ndarray
    position_std_m: float | tuple[float, float, float] = 0.0  # per NED axis, or one for all
    velocity_std_mps: float | tuple[float, float, float] = 0.0  # per body FRD axis, or one
    # The position controller's own setpoint (POSITION_TARGET_LOCAL_NED): position, velocity,
    # acceleration (NED; NaN where not controlled); None while it does not run (disarmed).
    position_target: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    throttle: float = 0.0  # 0..1
    battery_voltage_v: float = 16.2
    battery_remaining_pct: int = 100


@dataclass
class LinkCounters:
    """What a link has seen; ``bad_*`` and ``rejected_*`` are dropped input, never a crash."""

    messages_in: int = 0
    messages_out: int = 0
    bad_data: int = 0
    errors: int = 0
    not_for_us: int = 0
    ignored: int = 0
    commands: int = 0
    commands_unsupported: int = 0
    setpoints_accepted: int = 0
    setpoints_rejected: int = 0
    unsupported_setpoints: int = 0
    by_type: dict[str, int] = field(default_factory=dict)


@dataclass
class _Stream:
    name: str
    default_interval_s: float
    interval_s: float  # <= 0: off
    next_t_s: float = 0.0


def ned_to_global(
    position_ned, origin=(PX4_SITL_HOME_LAT_DEG, PX4_SITL_HOME_LON_DEG, PX4_SITL_HOME_ALT_M)
) -> tuple[float, float, float]:
    """Flat-earth (equirectangular) NED offset -> (lat deg, lon deg, alt m AMSL)."""
    lat0, lon0, alt0 = origin
    n, e, d = (float(v) for v in position_ned)
    lat = lat0 + math.degrees(n / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon, alt0 - d


def global_to_ned(
    lat_deg: float,
    lon_deg: float,
    alt_m: float,
    origin=(PX4_SITL_HOME_LAT_DEG, PX4_SITL_HOME_LON_DEG, PX4_SITL_HOME_ALT_M),
) -> np.ndarray:
    """Inverse of :func:`ned_to_global`."""
    lat0, lon0, alt0 = origin
    n = math.radians(lat_deg - lat0) * EARTH_RADIUS_M
    e = math.radians(lon_deg - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return np.array([n, e, alt0 - alt_m])


def int32_as_param_float(value: int) -> float:
    """PX4's byte-wise encoding of an INT32 parameter in PARAM_VALUE.param_value."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def param_float_as_int32(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", float(value)))[0]


def _int32(value: float) -> int:
    return _clamp_int(value, -(2**31), 2**31 - 1)


def _clamp_int(value: float, low: int, high: int) -> int:
    if not math.isfinite(value):
        return low
    return int(max(low, min(high, round(value))))


class MavlinkVehicle:
    """One MAVLink link of the simulated PX4 vehicle (see the module docstring)."""

    def __init__(
        self,
        autopilot: Autopilot,
        *,
        system_id: int = 1,
        component_id: int = 1,
        link_mode: str = "onboard",
        origin_lla: tuple[float, float, float] = (
            PX4_SITL_HOME_LAT_DEG,
            PX4_SITL_HOME_LON_DEG,
            PX4_SITL_HOME_ALT_M,
        ),
    ) -> None:
        if link_mode not in ("onboard", "normal"):
            raise ValueError(f"link_mode = {link_mode!r}: accepted values are onboard, normal")
        self.autopilot = autopilot
        self.system_id = int(system_id)
        self.component_id = int(component_id)
        self.origin_lla = tuple(float(v) for v in origin_lla)
        self.counters = LinkCounters()
        self._mav = mavlink.MAVLink(None, srcSystem=self.system_id, srcComponent=self.component_id)
        self._mav.robust_parsing = True
        rates = ONBOARD_RATES_HZ if link_mode == "onboard" else NORMAL_RATES_HZ
        self._streams: dict[int, _Stream] = {}
        for name, rate_hz in rates.items():
            interval = 1.0 / rate_hz if rate_hz > 0 else 0.0
            self._streams[STREAM_IDS[name]] = _Stream(name, interval, interval)
        self._pending: list[bytes] = []
        self._one_shots: list[int] = []
        self._t_s = 0.0
        self._warned: set[str] = set()

    # ----------------------------------------------------------------- rates
    def stream_interval_s(self, name: str) -> float:
        """Current interval of a stream (0 = off)."""
        return self._streams[STREAM_IDS[name]].interval_s

    def set_stream_rate(self, name: str, rate_hz: float) -> None:
        """Set a stream's rate (0 turns it off); ValueError for an unknown stream."""
        if name not in STREAM_IDS:
            raise ValueError(f"unknown stream {name!r}; streams: {', '.join(STREAM_IDS)}")
        if not (math.isfinite(rate_hz) and 0.0 <= rate_hz <= 1000.0):
            raise ValueError(f"rate_hz = {rate_hz!r} must be in [0, 1000]")
        self._streams[STREAM_IDS[name]].interval_s = 1.0 / rate_hz if rate_hz > 0 else 0.0

    # ----------------------------------------------------------------- input
    def receive(self, data: bytes, t_s: float) -> None:
        """Parse one datagram from a peer and act on every complete message. Never raises.

        Over UDP a MAVLink frame never spans datagrams, so bytes left over at the end of a
        datagram (a truncated frame, a wrong length field) are dropped and counted instead of
        swallowing the next datagram.
        """
        self._t_s = float(t_s)
        try:
            messages = self._mav.parse_buffer(bytes(data)) or []
        except Exception:  # pymavlink raises on some malformed input despite robust parsing
            self.counters.errors += 1
            self._mav = self._fresh_parser()
            return
        if self._mav.buf_len() > 0:
            self.counters.bad_data += 1
            self._mav = self._fresh_parser()
        for msg in messages:
            try:
                self._dispatch(msg, t_s)
            except Exception:
                self.counters.errors += 1

    def queue_statustext(self, severity: int, text: str) -> None:
        """Send a STATUSTEXT on the next poll (text cut to 50 characters)."""
        raw = text.encode("ascii", "replace")[:_MAX_STATUSTEXT]
        self._pending.append(self._encode(mavlink.MAVLink_statustext_message(int(severity), raw)))

    # ----------------------------------------------------------------- output
    def poll(self, t_s: float, state: VehicleState | Callable[[], VehicleState]) -> list[bytes]:
        """Replies and every stream due at ``t_s``; ``state`` may be a callable (built lazily)."""
        self._t_s = float(t_s)
        out = self._pending
        self._pending = []
        due = [s for s in self._streams.values() if s.interval_s > 0 and t_s >= s.next_t_s]
        if due or self._one_shots:
            snapshot = state() if callable(state) else state
            for msg_id in self._one_shots:
                self._append_built(out, msg_id, snapshot, t_s)
            self._one_shots = []
            for stream in due:
                self._append_built(out, STREAM_IDS[stream.name], snapshot, t_s)
                # Keep the phase, but never burst to catch up after a long pause.
                stream.next_t_s = max(stream.next_t_s + stream.interval_s, t_s)
                if stream.next_t_s <= t_s:
                    stream.next_t_s = t_s + stream.interval_s
        self.counters.messages_out += len(out)
        return out

    def next_due_s(self) -> float:
        """Earliest time a stream is due (inf if all are off)."""
        times = [s.next_t_s for s in self._streams.values() if s.interval_s > 0]
        return min(times) if times else math.inf

    # ----------------------------------------------------------------- internals
    def _append_built(self, out: list, msg_id: int, snapshot: VehicleState, t_s: float) -> None:
        try:
            frame = self._build(msg_id, snapshot, t_s)
            if frame is not None:
                out.append(frame)
        except (ValueError, OverflowError, struct.error):  # a state no field can carry
            self.counters.errors += 1

    def _fresh_parser(self) -> mavlink.MAVLink:
        mav = mavlink.MAVLink(None, srcSystem=self.system_id, srcComponent=self.component_id)
        mav.robust_parsing = True
        mav.seq = self._mav.seq
        return mav

    def _encode(self, msg) -> bytes:
        buf = bytes(msg.pack(self._mav))
        self._mav.seq = (self._mav.seq + 1) % 256
        return buf

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        if target_system not in (0, self.system_id):
            return False
        return target_component is None or target_component in (0, self.component_id)

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.queue_statustext(mavlink.MAV_SEVERITY_WARNING, text)

    def _dispatch(self, msg, t_s: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.counters.bad_data += 1
            return
        self.counters.messages_in += 1
        self.counters.by_type[kind] = self.counters.by_type.get(kind, 0) + 1
        handler = _HANDLERS.get(kind)
        if handler is None:
            self.counters.ignored += 1
            return
        handler(self, msg, t_s)

    # Handlers ------------------------------------------------------------
    def _on_command(self, msg, t_s: float, is_int: bool) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.counters.not_for_us += 1
            return
        self.counters.commands += 1
        params = [msg.param1, msg.param2, msg.param3, msg.param4]
        if is_int:
            params += [msg.x, msg.y, float(msg.z)]
        else:
            params += [msg.param5, msg.param6, msg.param7]
        outcome = self._command(int(msg.command), params, t_s, is_int)
        if outcome.result == RESULT_UNSUPPORTED:
            self.counters.commands_unsupported += 1
        ack = mavlink.MAVLink_command_ack_message(
            int(msg.command),
            int(outcome.result),
            0,
            0,
            msg.get_srcSystem(),
            msg.get_srcComponent(),
        )
        self._pending.append(self._encode(ack))

    def _on_command_long(self, msg, t_s: float) -> None:
        self._on_command(msg, t_s, is_int=False)

    def _on_command_int(self, msg, t_s: float) -> None:
        self._on_command(msg, t_s, is_int=True)

    def _command(self, command: int, p: list, t_s: float, is_int: bool) -> CommandOutcome:
        ap = self.autopilot
        m = mavlink
        if command == m.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                return ap.arm(t_s)
            if p[0] == 0.0:
                return ap.disarm(t_s, force=(p[1] == 21196.0))
            return CommandOutcome(RESULT_DENIED, "param1 must be 0 or 1")
        if command == m.MAV_CMD_NAV_TAKEOFF:
            alt_amsl = p[6]
            height = None
            if math.isfinite(alt_amsl):
                home = ap.home_ned
                home_alt = self.origin_lla[2] - (home[2] if home is not None else 0.0)
                height = alt_amsl - home_alt
                if height <= 0.0:
                    return CommandOutcome(RESULT_DENIED, "takeoff altitude below home")
            return ap.takeoff(t_s, height)
        if command == m.MAV_CMD_NAV_LAND:
            return ap.land(t_s)
        if command == m.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return ap.return_to_launch(t_s)
        if command == m.MAV_CMD_NAV_LOITER_UNLIM:
            return ap.hold(t_s)
        if command == m.MAV_CMD_DO_SET_MODE:
            base = p[0]
            if not math.isfinite(base) or not (int(base) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                return CommandOutcome(RESULT_DENIED, "only custom (PX4) modes are supported")
            mode = mode_from_numbers(p[1], p[2])
            if mode is None:
                return CommandOutcome(RESULT_DENIED, "unknown PX4 mode")
            return ap.set_mode(t_s, mode)
        if command == m.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_message_interval(p[0], p[1])
        if command == m.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(p[0])
        if command == m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            if p[0] == 1.0:
                self._one_shots.append(m.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
                return CommandOutcome(RESULT_ACCEPTED)
            return CommandOutcome(RESULT_ACCEPTED)
        if command == m.MAV_CMD_GET_HOME_POSITION:
            self._one_shots.append(m.MAVLINK_MSG_ID_HOME_POSITION)
            return CommandOutcome(RESULT_ACCEPTED)
        if command == m.MAV_CMD_DO_SET_HOME:
            return self._set_home(p, is_int)
        return CommandOutcome(RESULT_UNSUPPORTED, f"command {command} not supported")

    def _set_message_interval(self, msg_id: float, interval_us: float) -> CommandOutcome:
        if not (math.isfinite(msg_id) and math.isfinite(interval_us)):
            return CommandOutcome(RESULT_DENIED, "non-finite parameter")
        stream = self._streams.get(int(msg_id))
        if stream is None:
            return CommandOutcome(RESULT_UNSUPPORTED, f"message {int(msg_id)} is not streamed")
        if interval_us < 0:
            stream.interval_s = 0.0
        elif interval_us == 0:
            stream.interval_s = stream.default_interval_s
        else:
            stream.interval_s = max(interval_us * 1e-6, 0.001)
            stream.next_t_s = min(stream.next_t_s, self._t_s + stream.interval_s)
        return CommandOutcome(RESULT_ACCEPTED)

    def _request_message(self, msg_id: float) -> CommandOutcome:
        if not math.isfinite(msg_id):
            return CommandOutcome(RESULT_DENIED, "non-finite message id")
        msg_id = int(msg_id)
        if msg_id in self._streams or msg_id in _ONE_SHOT.values():
            self._one_shots.append(msg_id)
            return CommandOutcome(RESULT_ACCEPTED)
        return CommandOutcome(RESULT_UNSUPPORTED, f"message {msg_id} not available")

    def _set_home(self, p: list, is_int: bool) -> CommandOutcome:
        ap = self.autopilot
        est = ap.estimate
        if est is None:
            return CommandOutcome(RESULT_DENIED, "no position estimate")
        if p[0] == 1.0:
            ap.home_ned = np.array(est.position_ned, dtype=float)
            return CommandOutcome(RESULT_ACCEPTED)
        lat, lon, alt = p[4], p[5], p[6]
        if is_int:
            lat, lon = lat * 1e-7, lon * 1e-7
        if not all(math.isfinite(v) for v in (lat, lon, alt)):
            return CommandOutcome(RESULT_DENIED, "non-finite home")
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and -1000.0 <= alt <= 20000.0):
            return CommandOutcome(RESULT_DENIED, "home outside lat/lon/alt ranges")
        ned = global_to_ned(lat, lon, alt, self.origin_lla)
        if not np.all(np.abs(ned) <= 1.0e6):
            return CommandOutcome(RESULT_DENIED, "home more than 1000 km away")
        ap.home_ned = ned
        return CommandOutcome(RESULT_ACCEPTED)

    def _on_set_position_target_local_ned(self, msg, t_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.counters.not_for_us += 1
            return
        target = PositionTarget(
            frame=int(msg.coordinate_frame),
            type_mask=int(msg.type_mask),
            position_ned=(msg.x, msg.y, msg.z),
            velocity_ned=(msg.vx, msg.vy, msg.vz),
            acceleration_ned=(msg.afx, msg.afy, msg.afz),
            yaw_rad=msg.yaw,
            yaw_rate_radps=msg.yaw_rate,
        )
        outcome = self.autopilot.offboard_setpoint(t_s, target)
        if outcome.accepted:
            self.counters.setpoints_accepted += 1
        else:
            self.counters.setpoints_rejected += 1

    def _on_set_mode(self, msg, t_s: float) -> None:
        """The legacy SET_MODE message (MAVROS uses it); PX4 turns it into DO_SET_MODE and
        acknowledges that command."""
        if not self._for_us(msg.target_system):
            self.counters.not_for_us += 1
            return
        self.counters.commands += 1
        if not msg.base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            outcome = CommandOutcome(RESULT_DENIED, "only custom (PX4) modes are supported")
        else:
            mode = decode_custom_mode(msg.custom_mode)
            if mode is None:
                outcome = CommandOutcome(RESULT_DENIED, "unknown PX4 mode")
            else:
                outcome = self.autopilot.set_mode(t_s, mode)
        ack = mavlink.MAVLink_command_ack_message(
            mavlink.MAV_CMD_DO_SET_MODE,
            int(outcome.result),
            0,
            0,
            msg.get_srcSystem(),
            msg.get_srcComponent(),
        )
        self._pending.append(self._encode(ack))

    def _on_unsupported_setpoint(self, msg, t_s: float) -> None:
        self.counters.unsupported_setpoints += 1
        kind = msg.get_type()
        self._warn_once(kind, f"{kind} is not supported by the shim: ignored")

    def _on_manual_control(self, msg, t_s: float) -> None:
        if not self._for_us(msg.target):
            self.counters.not_for_us += 1
            return
        self.autopilot.manual_control(t_s, msg.x, msg.y, msg.z, msg.r)

    def _on_timesync(self, msg, t_s: float) -> None:
        if msg.tc1 != 0:
            return  # a reply to someone else's request
        now_ns = int(round(t_s * 1e9))
        reply = mavlink.MAVLink_timesync_message(now_ns, int(msg.ts1))
        self._pending.append(self._encode(reply))

    def _param_value(self, name: str) -> bytes:
        store = self.autopilot.params
        spec = store.spec(name)
        value = store[name]
        if spec.kind == "int32":
            encoded = int32_as_param_float(int(value))
            ptype = mavlink.MAV_PARAM_TYPE_INT32
        else:
            encoded = float(value)
            ptype = mavlink.MAV_PARAM_TYPE_REAL32
        names = store.names()
        msg = mavlink.MAVLink_param_value_message(
            name.encode("ascii"), encoded, ptype, len(names), names.index(name)
        )
        return self._encode(msg)

    def _on_param_request_list(self, msg, t_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.counters.not_for_us += 1
            return
        for name in self.autopilot.params.names():
            self._pending.append(self._param_value(name))

    @staticmethod
    def _param_name(raw) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode("ascii", "replace")
        return str(raw).split("\x00", 1)[0]

    def _on_param_request_read(self, msg, t_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.counters.not_for_us += 1
            return
        store = self.autopilot.params
        names = store.names()
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._pending.append(self._param_value(names[msg.param_index]))
            return
        name = self._param_name(msg.param_id)
        if name in store:
            self._pending.append(self._param_value(name))

    def _on_param_set(self, msg, t_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.counters.not_for_us += 1
            return
        store = self.autopilot.params
        name = self._param_name(msg.param_id)
        if name not in store:
            return  # PX4 stays silent on unknown names; the client times out
        spec = store.spec(name)
        if spec.kind == "int32" and msg.param_type != mavlink.MAV_PARAM_TYPE_REAL32:
            value: float = float(param_float_as_int32(msg.param_value))
        else:
            value = float(msg.param_value)
        try:
            store.set(name, value)
        except ValueError as exc:
            self.queue_statustext(mavlink.MAV_SEVERITY_ERROR, str(exc)[:_MAX_STATUSTEXT])
        self._pending.append(self._param_value(name))

    def _on_mission_request_list(self, msg, t_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        reply = mavlink.MAVLink_mission_count_message(
            msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
        )
        self._pending.append(self._encode(reply))

    def _on_mission_clear_all(self, msg, t_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        self._mission_ack(msg, mavlink.MAV_MISSION_ACCEPTED)

    def _on_mission_count(self, msg, t_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        self._mission_ack(msg, mavlink.MAV_MISSION_UNSUPPORTED)

    def _mission_ack(self, msg, result: int) -> None:
        reply = mavlink.MAVLink_mission_ack_message(
            msg.get_srcSystem(), msg.get_srcComponent(), result, msg.mission_type
        )
        self._pending.append(self._encode(reply))

    def _on_heartbeat(self, msg, t_s: float) -> None:
        pass  # peers' heartbeats need no answer; PX4 uses them for link-loss only

    # Builders ------------------------------------------------------------
    def _build(self, msg_id: int, s: VehicleState, t_s: float) -> bytes | None:
        """The encoded message, or None when there is nothing to send (as PX4 sends
        POSITION_TARGET_LOCAL_NED only while its position controller runs)."""
        name = _ID_TO_STREAM.get(msg_id)
        if name is None:
            name = next(k for k, v in _ONE_SHOT.items() if v == msg_id)
        msg = getattr(self, f"_msg_{name.lower()}")(s, t_s)
        return None if msg is None else self._encode(msg)

    def _msg_position_target_local_ned(self, s: VehicleState, t_s: float):
        if s.position_target is None:
            return None
        values = [float(v) for part in s.position_target for v in part]
        mask = 0
        for i, value in enumerate(values):
            if not math.isfinite(value):
                mask |= 1 << i  # IGNORE_PX ... IGNORE_AZ are bits 0-8 in field order
        return mavlink.MAVLink_position_target_local_ned_message(
            self._boot_ms(t_s),
            mavlink.MAV_FRAME_LOCAL_NED,
            mask | 0x0800,  # yaw rate is not reported
            *values,
            float(s.euler_rad[2]),
            0.0,
        )

    def _boot_ms(self, t_s: float) -> int:
        return int(t_s * 1000.0) & 0xFFFFFFFF

    def _msg_heartbeat(self, s: VehicleState, t_s: float):
        ap = self.autopilot
        if ap.estimate is None:
            status = mavlink.MAV_STATE_BOOT
        elif ap.in_failsafe:
            status = mavlink.MAV_STATE_CRITICAL
        elif ap.armed:
            status = mavlink.MAV_STATE_ACTIVE
        else:
            status = mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR,
            mavlink.MAV_AUTOPILOT_PX4,
            base_mode_flags(ap.mode, ap.armed),
            ap.mode.custom_mode,
            status,
            3,
        )

    def _msg_sys_status(self, s: VehicleState, t_s: float):
        ap = self.autopilot
        has_estimate = ap.estimate is not None
        present = _SENSORS | _CONTROLS | _PREARM
        enabled = _SENSORS | _PREARM | (_CONTROLS if ap.armed else 0)
        health = _SENSORS | _CONTROLS
        if not has_estimate:
            health &= ~(mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_AHRS)
        if ap.prearm_ok(t_s):
            health |= _PREARM
        return mavlink.MAVLink_sys_status_message(
            present,
            enabled,
            health,
            250,
            _clamp_int(s.battery_voltage_v * 1000.0, 0, 65535),
            -1,
            _clamp_int(s.battery_remaining_pct, -1, 100),
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def _msg_extended_sys_state(self, s: VehicleState, t_s: float):
        return mavlink.MAVLink_extended_sys_state_message(
            mavlink.MAV_VTOL_STATE_UNDEFINED, self.autopilot.landed_state()
        )

    def _msg_home_position(self, s: VehicleState, t_s: float):
        home = self.autopilot.home_ned
        if home is None:
            home = np.zeros(3)
        lat, lon, alt = ned_to_global(home, self.origin_lla)
        return mavlink.MAVLink_home_position_message(
            _int32(lat * 1e7),
            _int32(lon * 1e7),
            _int32(alt * 1000.0),
            float(home[0]),
            float(home[1]),
            float(home[2]),
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            int(t_s * 1e6),
        )

    def _msg_global_position_int(self, s: VehicleState, t_s: float):
        lat, lon, alt = ned_to_global(s.position_ned, self.origin_lla)
        home = self.autopilot.home_ned
        home_d = float(home[2]) if home is not None else 0.0
        v = s.velocity_ned
        hdg = math.degrees(float(s.euler_rad[2])) % 360.0
        return mavlink.MAVLink_global_position_int_message(
            self._boot_ms(t_s),
            _int32(lat * 1e7),
            _int32(lon * 1e7),
            _int32(alt * 1000.0),
            _int32((home_d - float(s.position_ned[2])) * 1000.0),
            _clamp_int(v[0] * 100.0, -32768, 32767),
            _clamp_int(v[1] * 100.0, -32768, 32767),
            _clamp_int(v[2] * 100.0, -32768, 32767),
            _clamp_int(hdg * 100.0, 0, 35999),
        )

    def _msg_local_position_ned(self, s: VehicleState, t_s: float):
        p, v = s.position_ned, s.velocity_ned
        return mavlink.MAVLink_local_position_ned_message(
            self._boot_ms(t_s), *(float(x) for x in p), *(float(x) for x in v)
        )

    def _msg_odometry(self, s: VehicleState, t_s: float):
        roll, pitch, yaw = (float(a) for a in s.euler_rad)
        rot = rotation_ned_from_frd(roll, pitch, yaw)
        v_body = rot.T @ np.asarray(s.velocity_ned, dtype=float)
        pos_var = [max(v * v, 1e-6) for v in np.broadcast_to(s.position_std_m, 3).tolist()]
        vel_var = [max(v * v, 1e-6) for v in np.broadcast_to(s.velocity_std_mps, 3).tolist()]
        att_var = 1e-4
        # Upper-right triangle, row-major, of the 6x6 (x, y, z, roll, pitch, yaw) covariance;
        # the velocity block is in the child frame (body FRD), where the estimator's velocity
        # error is modelled.
        pose_cov = [0.0] * 21
        vel_cov = [0.0] * 21
        for k, idx in enumerate((0, 6, 11, 15, 18, 20)):
            pose_cov[idx] = pos_var[k] if k < 3 else att_var
            vel_cov[idx] = vel_var[k] if k < 3 else att_var
        rates = s.body_rates_frd
        return mavlink.MAVLink_odometry_message(
            int(t_s * 1e6),
            mavlink.MAV_FRAME_LOCAL_NED,
            mavlink.MAV_FRAME_BODY_FRD,
            *(float(x) for x in s.position_ned),
            euler_to_quaternion_wxyz(roll, pitch, yaw).tolist(),
            *(float(x) for x in v_body),
            float(rates[0]),
            float(rates[1]),
            float(rates[2]),
            pose_cov,
            vel_cov,
            0,
            mavlink.MAV_ESTIMATOR_TYPE_GPS_INS,
            100,
        )

    def _msg_attitude(self, s: VehicleState, t_s: float):
        r = s.body_rates_frd
        return mavlink.MAVLink_attitude_message(
            self._boot_ms(t_s),
            *(float(a) for a in s.euler_rad),
            float(r[0]),
            float(r[1]),
            float(r[2]),
        )

    def _msg_attitude_quaternion(self, s: VehicleState, t_s: float):
        r = s.body_rates_frd
        q = euler_to_quaternion_wxyz(*(float(a) for a in s.euler_rad)).tolist()
        return mavlink.MAVLink_attitude_quaternion_message(
            self._boot_ms(t_s), *q, float(r[0]), float(r[1]), float(r[2]), [0.0, 0.0, 0.0, 0.0]
        )

    def _msg_altitude(self, s: VehicleState, t_s: float):
        _, _, alt = ned_to_global(s.position_ned, self.origin_lla)
        home = self.autopilot.home_ned
        home_d = float(home[2]) if home is not None else 0.0
        d = float(s.position_ned[2])
        return mavlink.MAVLink_altitude_message(
            int(t_s * 1e6), alt, alt, -d, home_d - d, math.nan, math.nan
        )

    def _msg_vfr_hud(self, s: VehicleState, t_s: float):
        v = s.velocity_ned
        speed = math.hypot(float(v[0]), float(v[1]))
        _, _, alt = ned_to_global(s.position_ned, self.origin_lla)
        hdg = int(math.degrees(float(s.euler_rad[2])) % 360.0)
        return mavlink.MAVLink_vfr_hud_message(
            speed, speed, hdg, _clamp_int(s.throttle * 100.0, 0, 100), alt, -float(v[2])
        )

    def _msg_battery_status(self, s: VehicleState, t_s: float):
        voltages = [_clamp_int(s.battery_voltage_v * 1000.0, 0, 65534)] + [65535] * 9
        return mavlink.MAVLink_battery_status_message(
            0,
            mavlink.MAV_BATTERY_FUNCTION_ALL,
            mavlink.MAV_BATTERY_TYPE_LIPO,
            32767,
            voltages,
            -1,
            -1,
            -1,
            _clamp_int(s.battery_remaining_pct, -1, 100),
            0,
            mavlink.MAV_BATTERY_CHARGE_STATE_OK,
            [0, 0, 0, 0],
            0,
            0,
        )

    def _msg_gps_raw_int(self, s: VehicleState, t_s: float):
        lat, lon, alt = ned_to_global(s.position_ned, self.origin_lla)
        v = s.velocity_ned
        speed = math.hypot(float(v[0]), float(v[1]))
        cog = math.degrees(math.atan2(float(v[1]), float(v[0]))) % 360.0 if speed > 0.1 else 0.0
        return mavlink.MAVLink_gps_raw_int_message(
            int(t_s * 1e6),
            mavlink.GPS_FIX_TYPE_3D_FIX,
            _int32(lat * 1e7),
            _int32(lon * 1e7),
            _int32(alt * 1000.0),
            80,
            120,
            _clamp_int(speed * 100.0, 0, 65534),
            _clamp_int(cog * 100.0, 0, 35999),
            10,
            _int32(alt * 1000.0),
            500,
            800,
            200,
            0,
            0,
        )

    def _msg_autopilot_version(self, s: VehicleState, t_s: float):
        return mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES,
            PX4_FLIGHT_SW_VERSION,
            PX4_FLIGHT_SW_VERSION,
            0,
            0,
            b"\x00" * 8,
            b"\x00" * 8,
            b"\x00" * 8,
            0,
            0,
            self.system_id,
            [0] * 18,
        )


_HANDLERS: dict[str, Callable[[MavlinkVehicle, object, float], None]] = {
    "COMMAND_LONG": MavlinkVehicle._on_command_long,
    "COMMAND_INT": MavlinkVehicle._on_command_int,
    "SET_POSITION_TARGET_LOCAL_NED": MavlinkVehicle._on_set_position_target_local_ned,
    "SET_POSITION_TARGET_GLOBAL_INT": MavlinkVehicle._on_unsupported_setpoint,
    "SET_ATTITUDE_TARGET": MavlinkVehicle._on_unsupported_setpoint,
    "SET_ACTUATOR_CONTROL_TARGET": MavlinkVehicle._on_unsupported_setpoint,
    "MANUAL_CONTROL": MavlinkVehicle._on_manual_control,
    "SET_MODE": MavlinkVehicle._on_set_mode,
    "TIMESYNC": MavlinkVehicle._on_timesync,
    "PARAM_REQUEST_LIST": MavlinkVehicle._on_param_request_list,
    "PARAM_REQUEST_READ": MavlinkVehicle._on_param_request_read,
    "PARAM_SET": MavlinkVehicle._on_param_set,
    "MISSION_REQUEST_LIST": MavlinkVehicle._on_mission_request_list,
    "MISSION_CLEAR_ALL": MavlinkVehicle._on_mission_clear_all,
    "MISSION_COUNT": MavlinkVehicle._on_mission_count,
    "HEARTBEAT": MavlinkVehicle._on_heartbeat,
}

__all__ = [
    "CAPABILITIES",
    "PX4_SITL_HOME_ALT_M",
    "PX4_SITL_HOME_LAT_DEG",
    "PX4_SITL_HOME_LON_DEG",
    "LinkCounters",
    "MavlinkVehicle",
    "VehicleState",
    "global_to_ned",
    "int32_as_param_float",
    "ned_to_global",
    "param_float_as_int32",
]
