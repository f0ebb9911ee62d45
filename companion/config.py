"""The daemon's configuration: one TOML file, validated at start (DESIGN §2, §4 "CLI").

Every key has a unit, a default, an accepted range (or choices) and a one-line meaning in
:data:`KEY_SPECS`, the single table the loader, ``check-config``, the example file
``deploy/backstop.toml`` and the docs read. ``[filter]`` is passed to
:meth:`companion.core.filter_config.FilterConfig.from_mapping`, whose ``FIELD_SPECS`` hold
its ranges (not repeated here).

``load_config(path, overrides)`` returns a :class:`DaemonConfig` of frozen dataclasses, one
per section. ``overrides`` are ``section.key=value`` strings (``--set`` on the command line),
the value parsed as a TOML value (``2.5``, ``true``, ``["a", "b"]``, ``"text"``) or, when
that fails, taken as a bare string (``autopilot.url=udpin:0.0.0.0:14540``). Unknown sections
or keys, wrong types and out-of-range values raise :class:`ConfigError` whose message names
``section.key``, the value and what is accepted.

Relations checked across sections:
- ``filter.command_period_s`` defaults to 1 / ``planner.setpoint_rate_hz``; if both are given
  they must agree (one command period everywhere).
- ``watchdog.step_deadline_ms`` must fit in one setpoint period.
- ``zenoh.config_file`` excludes the inline ``zenoh`` session keys.
- planner endpoints must be loopback addresses unless ``planner.allow_non_loopback``.
- a system id is pinned to one side only: not in both ``autopilot.system_ids`` and
  ``planner.allowed_system_ids``.
"""

from __future__ import annotations

import argparse
import ipaddress
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path

from companion.core.filter_config import FilterConfig

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib

__all__ = [
    "KEY_SPECS",
    "AutopilotConfig",
    "CloudConfig",
    "ConfigError",
    "DaemonConfig",
    "KeySpec",
    "LogConfig",
    "PilotConfig",
    "PlannerConfig",
    "RouterConfig",
    "SecurityConfig",
    "ServiceConfig",
    "WatchdogConfig",
    "ZenohConfig",
    "check_config_main",
    "describe_keys",
    "example_toml",
    "load_config",
    "load_config_text",
    "parse_mavlink_url",
    "resolve_signing_key",
]


class ConfigError(ValueError):
    """Bad configuration; the message names the key, the value and what is accepted."""


@dataclass(frozen=True)
class KeySpec:
    """One configuration key.

    kind: "float", "int", "bool", "str", "choice", "str_list", "int_list", "vec3",
    "mavlink_url", "mavlink_url_list", "signing_key".
    """

    kind: str
    default: object
    unit: str
    meaning: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] = ()

    def accepted(self) -> str:
        """Human-readable accepted values, for messages and docs."""
        if self.kind == "choice":
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.kind == "bool":
            return "true or false"
        if self.kind in ("float", "int"):
            noun = "an integer" if self.kind == "int" else "a number"
            return f"{noun} in [{_fmt(self.lo)}, {_fmt(self.hi)}]"
        if self.kind == "vec3":
            return f"3 numbers, each in [{_fmt(self.lo)}, {_fmt(self.hi)}]"
        if self.kind == "int_list":
            return f"a list of integers in [{_fmt(self.lo)}, {_fmt(self.hi)}]"
        if self.kind == "str_list":
            return "a list of strings"
        if self.kind == "mavlink_url":
            return "a pymavlink URL: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or /dev/..."
        if self.kind == "mavlink_url_list":
            return "a list of udpin:HOST:PORT / udpout:HOST:PORT / tcp:HOST:PORT URLs"
        if self.kind == "signing_key":
            return '"" (off), 64 hex digits, or "file:PATH" (file holding 64 hex digits)'
        return "a string"


def _fmt(v: float | None) -> str:
    if v is None:
        return "-inf"
    if float(v).is_integer() and abs(v) < 1e15:
        return str(int(v))
    return repr(float(v))


S = KeySpec  # short alias for the table

#: section -> key -> spec. Units are also in the key names where the key carries one.
KEY_SPECS: dict[str, dict[str, KeySpec]] = {
    "autopilot": {
        "url": S(
            "mavlink_url",
            "udpin:127.0.0.1:14540",
            "",
            "link to PX4 (PX4 SITL sends its API stream to 14540; a serial port on hardware)",
        ),
        "baud": S("int", 921600, "baud", "serial speed (serial URLs only)", 1200, 4_000_000),
        "heartbeat_hz": S("float", 1.0, "Hz", "rate of Backstop's own HEARTBEAT", 0.2, 10.0),
        "state_rate_hz": S(
            "float",
            100.0,
            "Hz",
            "rate asked for ODOMETRY/ATTITUDE/LOCAL_POSITION_NED/POSITION_TARGET_LOCAL_NED",
            50.0,
            1000.0,
        ),
        "timesync_hz": S(
            "float", 1.0, "Hz", "rate of TIMESYNC requests for time alignment (0 = off)", 0.0, 10.0
        ),
        "source_system": S(
            "int",
            1,
            "",
            "MAVLink system id Backstop sends with (the vehicle's, by convention)",
            1,
            255,
        ),
        "source_component": S(
            "int",
            191,
            "",
            "MAVLink component id of Backstop (191 = MAV_COMP_ID_ONBOARD_COMPUTER)",
            1,
            255,
        ),
        "target_system": S("int", 1, "", "system id of the autopilot", 1, 255),
        "target_component": S(
            "int", 1, "", "component id of the autopilot (1 = MAV_COMP_ID_AUTOPILOT1)", 1, 255
        ),
        "system_ids": S(
            "int_list",
            (),
            "",
            "system ids pinned to the autopilot link: frames claiming one on a planner endpoint "
            "are dropped and counted; empty = not pinned",
            1,
            255,
        ),
        "link_timeout_s": S(
            "float",
            3.0,
            "s",
            "no HEARTBEAT from the autopilot for this long = link lost",
            0.5,
            60.0,
        ),
    },
    "planner": {
        "endpoints": S(
            "mavlink_url_list",
            ("udpout:127.0.0.1:14541",),
            "",
            "where planners/GCSs reach Backstop as if it were PX4 (MAVSDK: udp://:14541)",
        ),
        "allow_non_loopback": S(
            "bool", False, "", "allow planner endpoints on addresses other than 127.0.0.0/8 and ::1"
        ),
        "allowed_system_ids": S(
            "int_list",
            (),
            "",
            "system ids of the planners: only their setpoints are accepted, and they are pinned "
            "to the planner endpoints (frames claiming one on the autopilot link are dropped "
            "and counted); empty = any, not pinned",
            1,
            255,
        ),
        "setpoint_rate_hz": S(
            "float",
            50.0,
            "Hz",
            "rate of Backstop's own setpoints to PX4 (PX4 needs > 2 Hz)",
            10.0,
            250.0,
        ),
        "position_gain_per_s": S(
            "float",
            1.0,
            "1/s",
            "P gain turning position setpoints into velocity commands",
            0.05,
            10.0,
        ),
        "position_max_speed_mps": S(
            "float", 2.0, "m/s", "speed limit of the position P law", 0.1, 30.0
        ),
    },
    "router": {
        "route_max_age_s": S(
            "float",
            5.0,
            "s",
            "a learned route (system/component heard on an endpoint) expires after this long "
            "without a frame from it; messages to it then go to every other endpoint",
            1.0,
            3600.0,
        ),
        "duplicate_window_s": S(
            "float",
            0.5,
            "s",
            "a frame whose exact bytes were already received within this long, on any "
            "endpoint, is a looped copy: dropped and counted; 0 = off",
            0.0,
            10.0,
        ),
    },
    "pilot": {
        "manual_control": S(
            "bool", False, "", "map MANUAL_CONTROL (GCS joystick) to filtered velocity commands"
        ),
        "max_xy_mps": S("float", 3.0, "m/s", "horizontal speed at full stick", 0.1, 30.0),
        "max_z_mps": S(
            "float", 1.0, "m/s", "vertical speed at full throttle deflection", 0.1, 10.0
        ),
        "max_yaw_rate_degps": S("float", 90.0, "deg/s", "yaw rate at full yaw stick", 1.0, 720.0),
        "deadband": S(
            "float",
            0.1,
            "",
            "stick deadzone, fraction of full deflection (PX4 MPC_HOLD_DZ)",
            0.0,
            0.5,
        ),
    },
    "zenoh": {
        "config_file": S(
            "str",
            "",
            "",
            "Zenoh JSON5 session config file; when set, the inline session keys must be absent",
        ),
        "mode": S("choice", "peer", "", "Zenoh session mode", choices=("peer", "client", "router")),
        "listen": S("str_list", (), "", "Zenoh endpoints to listen on, e.g. tcp/127.0.0.1:7448"),
        "connect": S(
            "str_list",
            ("tcp/127.0.0.1:7447",),
            "",
            "Zenoh endpoints to connect to (the lidar publisher / router)",
        ),
        "multicast_scouting": S(
            "bool", False, "", "UDP multicast discovery (off: explicit endpoints only)"
        ),
        "key_convention": S(
            "choice", "rmw_zenoh", "", "key layout of ROS 2 topics", choices=("rmw_zenoh", "bridge")
        ),
        "domain_id": S("int", 0, "", "ROS_DOMAIN_ID (rmw_zenoh keys)", 0, 232),
        "bridge_namespace": S(
            "str", "/", "", "zenoh-bridge-ros2dds namespace prefix (bridge keys)"
        ),
        "cloud_topic": S(
            "str", "lidar/points", "", "ROS topic of the sensor_msgs/PointCloud2 scans"
        ),
        "cmd_vel_topic": S(
            "str", "cmd_vel", "", "ROS topic of geometry_msgs/Twist commands; empty = off"
        ),
        "cmd_vel_convention": S(
            "choice",
            "flu_body",
            "",
            "frame of cmd_vel (see companion.codecs.twist)",
            choices=("flu_body", "frd_body", "enu_world", "ned_world", "nwu_world"),
        ),
        "status_key": S("str", "backstop/status", "", "Zenoh key of the JSON status"),
        "status_hz": S("float", 10.0, "Hz", "rate of the JSON status", 10.0, 100.0),
    },
    "cloud": {
        "frame_convention": S(
            "choice",
            "flu",
            "",
            "axes of the sensor's points (ROS sensors: flu)",
            choices=("flu", "frd"),
        ),
        "translation_m": S(
            "vec3",
            (0.0, 0.0, 0.0),
            "m",
            "sensor origin in the body frame (axes of frame_convention)",
            -10.0,
            10.0,
        ),
        "roll_deg": S(
            "float",
            0.0,
            "deg",
            "sensor roll in the body frame (R = Rz(yaw) Ry(pitch) Rx(roll))",
            -180.0,
            180.0,
        ),
        "pitch_deg": S("float", 0.0, "deg", "sensor pitch in the body frame", -180.0, 180.0),
        "yaw_deg": S("float", 0.0, "deg", "sensor yaw in the body frame", -180.0, 180.0),
        "max_points": S(
            "int", 500_000, "points", "a scan with more points is rejected", 1000, 10_000_000
        ),
        "max_bytes": S(
            "int",
            64 * 1024 * 1024,
            "bytes",
            "a scan message larger than this is rejected",
            1024,
            1024**3,
        ),
        "min_range_m": S(
            "float",
            0.1,
            "m",
            "points nearer the sensor are dropped (self-returns, zero 'no return' points)",
            0.0,
            5.0,
        ),
        "max_range_m": S(
            "float", 200.0, "m", "points farther from the sensor are dropped", 1.0, 10_000.0
        ),
        "voxel_m": S(
            "float",
            0.1,
            "m",
            "voxel of the rolling cloud memory (a point stands for its voxel)",
            0.01,
            1.0,
        ),
        "memory_max_age_s": S(
            "float",
            2.0,
            "s",
            "scans older than this leave the memory (0 = latest scan only)",
            0.0,
            60.0,
        ),
        "memory_max_points": S(
            "int", 200_000, "points", "bound on the memory's snapshot size", 1000, 10_000_000
        ),
        "crop_radius_m": S(
            "float", 20.0, "m", "points farther from the vehicle are not indexed", 1.0, 500.0
        ),
        "fov_elevation_min_deg": S(
            "float", -15.0, "deg", "lowest elevation the sensor sees (VLP-16: -15)", -90.0, 0.0
        ),
        "fov_elevation_max_deg": S(
            "float", 15.0, "deg", "highest elevation the sensor sees (VLP-16: +15)", 0.0, 90.0
        ),
        "fov_azimuth_deg": S(
            "float",
            360.0,
            "deg",
            "horizontal field of view, centred on the sensor's x axis",
            1.0,
            360.0,
        ),
        "memory_blind_max_age_s": S(
            "float",
            30.0,
            "s",
            "memory outside the sensor's field of view (e.g. the floor under a hover) is kept "
            "this long after it was last seen",
            0.0,
            600.0,
        ),
        "pose_wait_s": S(
            "float",
            0.1,
            "s",
            "a scan waits up to this long for a vehicle pose at or after its stamp (then the "
            "newest pose is used); 0: never wait",
            0.0,
            1.0,
        ),
        "empty_scan_is_observation": S(
            "bool",
            False,
            "",
            "a scan with no point in range counts as a fresh look at free space; false: it is "
            "not evidence (a blocked or dead sensor then ends in the stale-cloud backup)",
        ),
    },
    "log": {
        "decision_log": S(
            "str", "", "", "decision log file (one record per filter step); empty = off"
        ),
        "decision_log_clouds": S(
            "bool",
            True,
            "",
            "the decision log keeps every cloud the filter used, so that `backstop replay` "
            "re-runs the steps (~2 MB/s); false: steps only, a few kB/s (replay then counts "
            "them as missing clouds; --dump still prints them)",
        ),
        "rotate_bytes": S(
            "int",
            64 * 1024 * 1024,
            "bytes",
            "rotate the decision log at this size",
            1024 * 1024,
            16 * 1024**3,
        ),
        "rotate_keep": S("int", 5, "files", "rotated decision logs kept", 1, 100),
        "level": S(
            "choice", "info", "", "daemon log level", choices=("debug", "info", "warning", "error")
        ),
    },
    "security": {
        "autopilot_signing_key": S(
            "signing_key", "", "", "MAVLink 2 signing key of the autopilot link"
        ),
        "autopilot_allow_unsigned": S(
            "bool", False, "", "with a key: still accept unsigned frames from the autopilot"
        ),
        "planner_signing_key": S(
            "signing_key", "", "", "MAVLink 2 signing key of the planner links"
        ),
        "planner_allow_unsigned": S(
            "bool", False, "", "with a key: still accept unsigned planner frames (never setpoints)"
        ),
    },
    "watchdog": {
        "step_deadline_ms": S(
            "float",
            0.0,
            "ms",
            "a filter step slower than this is replaced by the backup; 0 = 75 % of one setpoint"
            " period; at most one period",
            0.0,
            1000.0,
        ),
    },
    "service": {
        "realtime_priority": S(
            "int",
            0,
            "",
            "SCHED_FIFO priority of the control-loop thread alone (needs LimitRTPRIO= or "
            "CAP_SYS_NICE, see deploy/backstop.service); 0 = off; a refusal is logged and "
            "counted (realtime_refused), the loop then runs at normal priority",
            0,
            99,
        ),
        "cloud_worker_nice": S(
            "int",
            10,
            "",
            "niceness added to the cloud worker process, so that scan processing yields the "
            "CPU to the control loop; 0 = the daemon's own priority",
            0,
            19,
        ),
    },
}
del S

#: the section passed to FilterConfig.from_mapping
FILTER_SECTION = "filter"
SECTIONS = (*KEY_SPECS, FILTER_SECTION)


# -- section dataclasses (fields mirror KEY_SPECS; a test keeps them in step) ------------------


@dataclass(frozen=True)
class AutopilotConfig:
    url: str = "udpin:127.0.0.1:14540"
    baud: int = 921600
    heartbeat_hz: float = 1.0
    state_rate_hz: float = 100.0
    timesync_hz: float = 1.0
    source_system: int = 1
    source_component: int = 191
    target_system: int = 1
    target_component: int = 1
    system_ids: tuple[int, ...] = ()
    link_timeout_s: float = 3.0


@dataclass(frozen=True)
class PlannerConfig:
    endpoints: tuple[str, ...] = ("udpout:127.0.0.1:14541",)
    allow_non_loopback: bool = False
    allowed_system_ids: tuple[int, ...] = ()
    setpoint_rate_hz: float = 50.0
    position_gain_per_s: float = 1.0
    position_max_speed_mps: float = 2.0

    @property
    def setpoint_period_s(self) -> float:
        return 1.0 / self.setpoint_rate_hz


@dataclass(frozen=True)
class RouterConfig:
    route_max_age_s: float = 5.0
    duplicate_window_s: float = 0.5


@dataclass(frozen=True)
class PilotConfig:
    manual_control: bool = False
    max_xy_mps: float = 3.0
    max_z_mps: float = 1.0
    max_yaw_rate_degps: float = 90.0
    deadband: float = 0.1

    @property
    def max_yaw_rate_radps(self) -> float:
        return math.radians(self.max_yaw_rate_degps)


@dataclass(frozen=True)
class ZenohConfig:
    config_file: str = ""
    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    multicast_scouting: bool = False
    key_convention: str = "rmw_zenoh"
    domain_id: int = 0
    bridge_namespace: str = "/"
    cloud_topic: str = "lidar/points"
    cmd_vel_topic: str = "cmd_vel"
    cmd_vel_convention: str = "flu_body"
    status_key: str = "backstop/status"
    status_hz: float = 10.0

    def session_config(self) -> dict:
        """The inline session keys as a Zenoh JSON5-compatible dict (config_file unset)."""
        return {
            "mode": self.mode,
            "listen": {"endpoints": list(self.listen)},
            "connect": {"endpoints": list(self.connect)},
            "scouting": {"multicast": {"enabled": self.multicast_scouting}},
        }


@dataclass(frozen=True)
class CloudConfig:
    frame_convention: str = "flu"
    translation_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0
    max_points: int = 500_000
    max_bytes: int = 64 * 1024 * 1024
    min_range_m: float = 0.1
    max_range_m: float = 200.0
    voxel_m: float = 0.1
    memory_max_age_s: float = 2.0
    memory_max_points: int = 200_000
    crop_radius_m: float = 20.0
    fov_elevation_min_deg: float = -15.0
    fov_elevation_max_deg: float = 15.0
    fov_azimuth_deg: float = 360.0
    memory_blind_max_age_s: float = 30.0
    pose_wait_s: float = 0.1
    empty_scan_is_observation: bool = False

    def extrinsics(self):
        """The sensor pose as :class:`companion.codecs.pointcloud2.Extrinsics`."""
        from companion.codecs.pointcloud2 import Extrinsics

        return Extrinsics(self.translation_m, self.roll_deg, self.pitch_deg, self.yaw_deg)


@dataclass(frozen=True)
class LogConfig:
    decision_log: str = ""
    decision_log_clouds: bool = True
    rotate_bytes: int = 64 * 1024 * 1024
    rotate_keep: int = 5
    level: str = "info"


@dataclass(frozen=True)
class SecurityConfig:
    autopilot_signing_key: str = ""
    autopilot_allow_unsigned: bool = False
    planner_signing_key: str = ""
    planner_allow_unsigned: bool = False


@dataclass(frozen=True)
class WatchdogConfig:
    step_deadline_ms: float = 0.0


@dataclass(frozen=True)
class ServiceConfig:
    realtime_priority: int = 0
    cloud_worker_nice: int = 10


_SECTION_CLASSES: dict[str, type] = {
    "autopilot": AutopilotConfig,
    "planner": PlannerConfig,
    "router": RouterConfig,
    "pilot": PilotConfig,
    "zenoh": ZenohConfig,
    "cloud": CloudConfig,
    "log": LogConfig,
    "security": SecurityConfig,
    "watchdog": WatchdogConfig,
    "service": ServiceConfig,
}


@dataclass(frozen=True)
class DaemonConfig:
    """The whole configuration; every section validated."""

    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    router: RouterConfig = field(default_factory=RouterConfig)
    pilot: PilotConfig = field(default_factory=PilotConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    cloud: CloudConfig = field(default_factory=CloudConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    log: LogConfig = field(default_factory=LogConfig)
    security: SecurityConfig = field(default_factory=SecurityConfig)
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)
    service: ServiceConfig = field(default_factory=ServiceConfig)
    source: str = "<defaults>"

    @property
    def step_deadline_s(self) -> float:
        """Filter-step deadline: ``watchdog.step_deadline_ms``, or 75 % of a setpoint period."""
        ms = self.watchdog.step_deadline_ms
        return ms / 1000.0 if ms > 0.0 else 0.75 * self.planner.setpoint_period_s

    def signing_key(self, link: str) -> bytes | None:
        """The signing key of ``link`` ("autopilot" or "planner"), read now; None = off.

        ``file:`` paths are relative to the configuration file's folder. Raises ConfigError.
        """
        if link not in ("autopilot", "planner"):
            raise ValueError(f"link must be 'autopilot' or 'planner', got {link!r}")
        source = Path(self.source)
        base = source.resolve().parent if source.is_file() else None
        try:
            return resolve_signing_key(getattr(self.security, f"{link}_signing_key"), base)
        except ValueError as exc:
            raise ConfigError(
                f"security.{link}_signing_key = <hidden> is invalid ({exc})"
            ) from None

    @property
    def command_timeout_s(self) -> float:
        """Planner command timeout: ``filter.command_timeout_s`` (one place for it)."""
        return self.filter.command_timeout_s

    def summary(self) -> list[str]:
        """A few lines describing the configuration (for ``check-config`` and the log)."""
        from companion.codecs.zenoh_keys import subscription_key

        z = self.zenoh
        try:
            cloud_key = subscription_key(
                z.key_convention,
                z.domain_id,
                z.cloud_topic,
                "sensor_msgs/msg/PointCloud2",
                z.bridge_namespace,
            )
        except ValueError:  # pragma: no cover - validated at load
            cloud_key = "?"
        sec = self.security
        f = self.filter
        svc = self.service
        loop = f"SCHED_FIFO {svc.realtime_priority}" if svc.realtime_priority else "normal"
        return [
            f"autopilot: {self.autopilot.url} (sys {self.autopilot.source_system}, "
            f"comp {self.autopilot.source_component}), state at "
            f"{self.autopilot.state_rate_hz:g} Hz",
            f"planner endpoints: {', '.join(self.planner.endpoints) or '(none)'}; setpoints at "
            f"{self.planner.setpoint_rate_hz:g} Hz; allowed systems: "
            f"{', '.join(map(str, self.planner.allowed_system_ids)) or 'any'}",
            f"routing: routes age out after {self.router.route_max_age_s:g} s, duplicate "
            f"window {self.router.duplicate_window_s:g} s; autopilot ids pinned: "
            f"{', '.join(map(str, self.autopilot.system_ids)) or 'none'}",
            f"pilot MANUAL_CONTROL: {'on' if self.pilot.manual_control else 'off'}",
            f"zenoh: {'file ' + z.config_file if z.config_file else z.mode}; "
            f"cloud key {cloud_key}; "
            f"cmd_vel {z.cmd_vel_topic or 'off'}; status {z.status_key} at {z.status_hz:g} Hz",
            f"cloud: {self.cloud.frame_convention}, voxel {self.cloud.voxel_m:g} m, memory "
            f"{self.cloud.memory_max_age_s:g} s, crop {self.cloud.crop_radius_m:g} m",
            f"filter: hard margin {f.hard_margin_m:g} m, soft {f.soft_margin_m:g} m, max speed "
            f"{f.max_speed_mps:g} m/s, preset {f.model_preset or 'default'}",
            f"signing: autopilot {'on' if sec.autopilot_signing_key else 'off'}, planner "
            f"{'on' if sec.planner_signing_key else 'off'}",
            f"decision log: {self.log.decision_log or 'off'}; step deadline "
            f"{1000.0 * self.step_deadline_s:g} ms",
            f"scheduling: control loop {loop}, cloud worker nice +{svc.cloud_worker_nice}",
        ]


# -- validation -----------------------------------------------------------------------------


def _bad(key: str, value: object, spec: KeySpec | None = None, why: str = "") -> ConfigError:
    accepted = f"; accepted: {spec.accepted()}" if spec is not None else ""
    reason = f" ({why})" if why else ""
    return ConfigError(f"{key} = {value!r} is invalid{reason}{accepted}")


def _number(key: str, value: object, spec: KeySpec, integer: bool) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _bad(key, value, spec, "not a number")
    if integer:
        if isinstance(value, float):
            if not value.is_integer():
                raise _bad(key, value, spec, "not an integer")
            value = int(value)
    else:
        value = float(value)
    if not math.isfinite(float(value)):
        raise _bad(key, value, spec, "not finite")
    if (spec.lo is not None and value < spec.lo) or (spec.hi is not None and value > spec.hi):
        raise _bad(key, value, spec, "out of range")
    return value


def parse_mavlink_url(url: str) -> tuple[str, str, int]:
    """Split a pymavlink URL into (kind, host or device, port or baud 0).

    kind: "udpin", "udpout", "tcp", "tcpin" or "serial". Raises ValueError.
    """
    if not isinstance(url, str) or not url.strip():
        raise ValueError("empty URL")
    u = url.strip()
    if u.startswith("/dev/") or u.upper().startswith("COM"):
        device = u.split(",")[0].split(":")[0]
        return "serial", device, 0
    kind, sep, rest = u.partition(":")
    if not sep or kind not in ("udpin", "udpout", "udp", "tcp", "tcpin"):
        raise ValueError("scheme must be udpin, udpout, udp, tcp or tcpin, or a /dev/ device")
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise ValueError("expected SCHEME:HOST:PORT")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"port {port_text!r} is not a number") from None
    if not 1 <= port <= 65535:
        raise ValueError(f"port {port} is outside 1..65535")
    return ("udpin" if kind == "udp" else kind), host.strip("[]"), port


def _is_loopback(host: str) -> bool:
    if host in ("localhost",):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def resolve_signing_key(spec: str, base_dir: Path | None = None) -> bytes | None:
    """A ``security.*_signing_key`` value -> 32 key bytes, or None when "" (signing off).

    "file:PATH" reads 64 hex digits from PATH (relative to ``base_dir``). Raises ValueError
    without ever including the key in the message.
    """
    from companion.codecs.mavlink_codec import parse_signing_key

    s = str(spec).strip()
    if not s:
        return None
    if s.startswith("file:"):
        path = Path(s[5:]).expanduser()
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        try:
            text = path.read_text(encoding="ascii").strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"cannot read key file {str(path)!r}: {exc}") from None
        return parse_signing_key(text)
    return parse_signing_key(s)


def _validate_value(key: str, value: object, spec: KeySpec) -> object:
    kind = spec.kind
    if kind == "float":
        return _number(key, value, spec, integer=False)
    if kind == "int":
        return _number(key, value, spec, integer=True)
    if kind == "bool":
        if not isinstance(value, bool):
            raise _bad(key, value, spec, "not a boolean")
        return value
    if kind in ("str", "signing_key"):
        if not isinstance(value, str):
            raise _bad(key, "<hidden>" if kind == "signing_key" else value, spec, "not a string")
        if kind == "signing_key" and value.strip() and not value.strip().startswith("file:"):
            from companion.codecs.mavlink_codec import parse_signing_key

            try:
                parse_signing_key(value)
            except ValueError as exc:
                raise _bad(key, "<hidden>", spec, str(exc)) from None
        return value
    if kind == "choice":
        if value not in spec.choices:
            raise _bad(key, value, spec, "not a known choice")
        return value
    if kind in ("str_list", "mavlink_url_list"):
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise _bad(key, value, spec, "not a list of strings")
        if kind == "mavlink_url_list":
            for v in value:
                try:
                    scheme, _host, _port = parse_mavlink_url(v)
                except ValueError as exc:
                    raise _bad(key, value, spec, f"{v!r}: {exc}") from None
                if scheme == "serial":
                    raise _bad(key, value, spec, f"{v!r}: planner endpoints are network links")
        return tuple(value)
    if kind == "int_list":
        if not isinstance(value, (list, tuple)):
            raise _bad(key, value, spec, "not a list")
        return tuple(int(_number(key, v, spec, integer=True)) for v in value)
    if kind == "vec3":
        if not isinstance(value, (list, tuple)) or len(value) != 3:
            raise _bad(key, value, spec, "not a list of 3 numbers")
        return tuple(float(_number(key, v, spec, integer=False)) for v in value)
    if kind == "mavlink_url":
        if not isinstance(value, str):
            raise _bad(key, value, spec, "not a string")
        try:
            parse_mavlink_url(value)
        except ValueError as exc:
            raise _bad(key, value, spec, str(exc)) from None
        return value
    raise AssertionError(f"unknown kind {kind!r}")  # pragma: no cover


def _parse_override(text: str) -> tuple[str, str, object]:
    key, sep, raw = str(text).partition("=")
    key = key.strip()
    section, dot, name = key.partition(".")
    if not sep or not dot or not section or not name:
        raise ConfigError(f"override {text!r} must look like section.key=value")
    raw = raw.strip()
    spec = KEY_SPECS.get(section, {}).get(name)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare string such as udpin:0.0.0.0:14540
    string_kinds = ("str", "signing_key", "choice", "mavlink_url")
    if spec is not None and spec.kind in string_kinds and not isinstance(value, str):
        value = raw  # e.g. a hex key made only of decimal digits parses as a TOML integer
    return section, name, value


def _merge(tables: dict, overrides: Sequence[str]) -> dict:
    merged = {k: dict(v) if isinstance(v, dict) else v for k, v in tables.items()}
    for text in overrides:
        section, name, value = _parse_override(text)
        table = merged.setdefault(section, {})
        if not isinstance(table, dict):
            raise ConfigError(f"[{section}] must be a table")
        table[name] = value
    return merged


def _build_section(section: str, table: Mapping[str, object]) -> object:
    specs = KEY_SPECS[section]
    unknown = sorted(set(table) - set(specs))
    if unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join(section + '.' + k for k in unknown)}; "
            f"[{section}] accepts: {', '.join(specs)}"
        )
    kwargs = {
        name: _validate_value(f"{section}.{name}", table[name], specs[name]) for name in table
    }
    return _SECTION_CLASSES[section](**kwargs)


def _build(tables: Mapping[str, object], source: str) -> DaemonConfig:
    unknown = sorted(set(tables) - set(SECTIONS))
    if unknown:
        raise ConfigError(
            f"unknown section(s) {', '.join('[' + u + ']' for u in unknown)}; "
            f"accepted: {', '.join('[' + s + ']' for s in SECTIONS)}"
        )
    for name, table in tables.items():
        if not isinstance(table, dict):
            raise ConfigError(f"{name} = {table!r} must be a table [{name}]")
    sections = {s: _build_section(s, tables.get(s, {})) for s in KEY_SPECS}
    planner: PlannerConfig = sections["planner"]  # type: ignore[assignment]
    zenoh: ZenohConfig = sections["zenoh"]  # type: ignore[assignment]
    watchdog: WatchdogConfig = sections["watchdog"]  # type: ignore[assignment]

    filter_table = dict(tables.get(FILTER_SECTION, {}))  # type: ignore[arg-type]
    filter_known = {f.name for f in fields(FilterConfig)}
    filter_unknown = sorted(set(filter_table) - filter_known)
    if filter_unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join('filter.' + k for k in filter_unknown)}; "
            f"[filter] accepts: {', '.join(sorted(filter_known))}"
        )
    period = planner.setpoint_period_s
    if "command_period_s" in filter_table:
        given = filter_table["command_period_s"]
        is_number = isinstance(given, (int, float)) and not isinstance(given, bool)
        if is_number and abs(float(given) - period) > 1e-9 * max(1.0, period):
            raise ConfigError(
                f"filter.command_period_s = {given!r} disagrees with 1 / "
                f"planner.setpoint_rate_hz = {period!r}; set only one of them"
            )
    else:
        filter_table["command_period_s"] = period
    try:
        filt = FilterConfig.from_mapping(filter_table)
    except ValueError as exc:
        raise ConfigError(f"filter.{exc}") from None

    deadline_ms = watchdog.step_deadline_ms
    if deadline_ms > 1000.0 * period + 1e-9:
        raise ConfigError(
            f"watchdog.step_deadline_ms = {deadline_ms!r} is longer than one setpoint period "
            f"(1000 / planner.setpoint_rate_hz = {1000.0 * period:g} ms); accepted: "
            f"[0, {1000.0 * period:g}] (0 = 75 % of the period)"
        )
    explicit_zenoh = set(tables.get("zenoh", {}))  # type: ignore[arg-type]
    inline = sorted(explicit_zenoh & {"mode", "listen", "connect", "multicast_scouting"})
    if zenoh.config_file and inline:
        raise ConfigError(
            f"zenoh.config_file = {zenoh.config_file!r} excludes the inline session key(s) "
            f"{', '.join('zenoh.' + k for k in inline)}; put them in the file"
        )
    _check_zenoh_names(zenoh)
    if not planner.allow_non_loopback:
        for url in planner.endpoints:
            _scheme, host, _port = parse_mavlink_url(url)
            if not _is_loopback(host):
                raise ConfigError(
                    f"planner.endpoints = {list(planner.endpoints)!r} has {url!r}, not a loopback "
                    f"address; accepted: 127.0.0.0/8, ::1 or localhost, or set "
                    f"planner.allow_non_loopback = true"
                )
    autopilot: AutopilotConfig = sections["autopilot"]  # type: ignore[assignment]
    both = sorted(set(autopilot.system_ids) & set(planner.allowed_system_ids))
    if both:
        raise ConfigError(
            f"autopilot.system_ids = {list(autopilot.system_ids)!r} and "
            f"planner.allowed_system_ids = {list(planner.allowed_system_ids)!r} both pin "
            f"{', '.join(map(str, both))}; an id is pinned to one side only"
        )
    cloud: CloudConfig = sections["cloud"]  # type: ignore[assignment]
    if cloud.fov_elevation_min_deg >= cloud.fov_elevation_max_deg:
        raise ConfigError(
            f"cloud.fov_elevation_min_deg = {cloud.fov_elevation_min_deg!r} must be < "
            f"cloud.fov_elevation_max_deg = {cloud.fov_elevation_max_deg!r}"
        )
    if cloud.memory_blind_max_age_s < cloud.memory_max_age_s:
        raise ConfigError(
            f"cloud.memory_blind_max_age_s = {cloud.memory_blind_max_age_s!r} must be >= "
            f"cloud.memory_max_age_s = {cloud.memory_max_age_s!r}"
        )
    if cloud.min_range_m >= cloud.max_range_m:
        raise ConfigError(
            f"cloud.min_range_m = {cloud.min_range_m!r} must be < cloud.max_range_m = "
            f"{cloud.max_range_m!r}"
        )
    return DaemonConfig(filter=filt, source=source, **sections)  # type: ignore[arg-type]


def _check_zenoh_names(z: ZenohConfig) -> None:
    from companion.codecs.zenoh_keys import normalize_topic

    for name in ("cloud_topic", "cmd_vel_topic", "status_key"):
        value = getattr(z, name)
        if name == "cmd_vel_topic" and value == "":
            continue
        try:
            if name == "status_key":
                if (
                    not value
                    or "*" in value
                    or "$" in value
                    or "//" in value
                    or value != value.strip("/")
                ):
                    raise ValueError("not a plain Zenoh key")
            else:
                normalize_topic(value)
        except ValueError as exc:
            spec = KEY_SPECS["zenoh"][name]
            raise _bad(f"zenoh.{name}", value, spec, str(exc)) from None
    for name in ("listen", "connect"):
        for endpoint in getattr(z, name):
            proto, slash, address = endpoint.partition("/")
            if not slash or not proto.isalpha() or not address:
                raise _bad(
                    f"zenoh.{name}",
                    list(getattr(z, name)),
                    None,
                    f"{endpoint!r} is not a Zenoh endpoint like tcp/127.0.0.1:7447",
                )
    if z.bridge_namespace.strip("/"):
        try:
            normalize_topic(z.bridge_namespace)
        except ValueError as exc:
            raise _bad("zenoh.bridge_namespace", z.bridge_namespace, None, str(exc)) from None


def load_config_text(
    text: str, overrides: Sequence[str] = (), source: str = "<text>"
) -> DaemonConfig:
    """Validate TOML text (plus overrides) into a :class:`DaemonConfig`."""
    try:
        tables = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    return _build(_merge(tables, overrides), source)


def load_config(path: str | Path | None, overrides: Sequence[str] = ()) -> DaemonConfig:
    """Load and validate a TOML file (None: defaults) with ``section.key=value`` overrides."""
    if path is None:
        return _build(_merge({}, overrides), "<defaults>")
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read config file {str(p)!r}: {exc}") from None
    return load_config_text(text, overrides, source=str(p))


def describe_keys() -> str:
    """A Markdown table of every key: key, unit, default, accepted, meaning."""
    from companion.core.filter_config import FIELD_SPECS

    rows = ["| key | unit | default | accepted | meaning |", "|---|---|---|---|---|"]
    for section, specs in KEY_SPECS.items():
        for name, spec in specs.items():
            rows.append(
                f"| `{section}.{name}` | {spec.unit or '-'} | `{_toml_value(spec.default)}` | "
                f"{spec.accepted()} | {spec.meaning} |"
            )
    defaults = FilterConfig()
    for name, fspec in FIELD_SPECS.items():
        default = getattr(defaults, name)
        kind = "an integer" if fspec.integer else "a number"
        rows.append(
            f"| `filter.{name}` | (in name) | `{_toml_value(default)}` | {kind} in "
            f"[{_fmt(fspec.lo)}, {_fmt(fspec.hi)}] | {fspec.meaning} |"
        )
    return "\n".join(rows)


def _toml_value(value: object) -> str:
    if value is None:
        return "(unset)"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def check_config_main(argv: Sequence[str] | None = None) -> int:
    """``backstop check-config FILE [--set KEY=VALUE ...]``: 0 and "ok" + summary, else 2."""
    parser = argparse.ArgumentParser(
        prog="backstop check-config", description="Validate a Backstop configuration file."
    )
    parser.add_argument("file", help="TOML configuration file")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a key, e.g. --set planner.setpoint_rate_hz=100",
    )
    args = parser.parse_args(list(argv) if argv is not None else None)
    try:
        cfg = load_config(args.file, args.overrides)
        for link in ("autopilot", "planner"):
            cfg.signing_key(link)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"ok: {cfg.source}")
    for line in cfg.summary():
        print(f"  {line}")
    return 0


def example_toml() -> str:
    """The example configuration: every key at its default, with unit, range and meaning."""
    from companion.core import params as _params
    from companion.core.filter_config import FIELD_SPECS, UNSET_MEANING

    out = [
        "# Backstop configuration (TOML). Every key is shown at its default with its unit,",
        "# accepted range and meaning; delete what you do not change. Validate with",
        "#   backstop check-config FILE [--set section.key=value ...]",
        "",
    ]
    for section, specs in KEY_SPECS.items():
        out.append(f"[{section}]")
        for name, spec in specs.items():
            unit = f"unit {spec.unit}; " if spec.unit else ""
            out.append(
                f"# {spec.meaning}. {unit}default {_toml_value(spec.default)}; {spec.accepted()}"
            )
            out.append(f"{name} = {_toml_value(spec.default)}")
        out.append("")
    out.append(f"[{FILTER_SECTION}]")
    out.append("# Passed to companion.core.filter_config.FilterConfig (units in the key names).")
    out.append("# command_period_s defaults to 1 / planner.setpoint_rate_hz; set only one of them.")
    out.append("# The keys are shown commented out at their defaults (FilterConfig owns them);")
    out.append("# uncomment a line to change it.")
    defaults = FilterConfig()
    for name, fspec in FIELD_SPECS.items():
        kind = "integer" if fspec.integer else "number"
        out.append(f"# {fspec.meaning}. {kind} in [{_fmt(fspec.lo)}, {_fmt(fspec.hi)}]")
        value = getattr(defaults, name)
        if value is None:
            unset = UNSET_MEANING.get(name, "the model preset's")
            out.append(f"# {name} = <unset: {unset}>")
        else:
            out.append(f"# {name} = {_toml_value(value)}")
    presets = ", ".join(repr(p) for p in sorted(_params.PRESETS))
    out.append(f"# prediction-model preset: one of {presets}; unset = {_params.DEFAULT_PRESET!r}")
    out.append(f'# model_preset = "{_params.DEFAULT_PRESET}"')
    out.append("")
    return "\n".join(out)


if __name__ == "__main__":  # python -m companion.config --example | --keys | FILE
    if sys.argv[1:] == ["--example"]:
        print(example_toml(), end="")
    elif sys.argv[1:] == ["--keys"]:
        print(describe_keys())
    else:
        sys.exit(check_config_main(sys.argv[1:]))
