"""Planner, Zenoh and pilot commands -> the filter's desired velocity v_des (pure; DESIGN §4).

Sources:
- MAVLink SET_POSITION_TARGET_LOCAL_NED from a planner (``on_setpoint``), classified by
  ``companion.codecs.setpoints.classify``: velocity in frames 1 (LOCAL_NED) and 8 (BODY_NED,
  rotated by the vehicle yaw as PX4 does) -> v_des; a position target is held and turned into
  a velocity **at every control cycle** by the speed-limited P law from the current position
  (``position_to_velocity``); other kinds (accelerations, forces, mixed axes, bad frames,
  NaN) and the other setpoint messages (SET_POSITION_TARGET_GLOBAL_INT, SET_ATTITUDE_TARGET)
  are dropped, counted per kind, with one STATUSTEXT per kind.
- Zenoh ``cmd_vel`` Twist (``on_twist``), converted by ``companion.codecs.twist``.
- MANUAL_CONTROL sticks (``on_manual_control``) when ``pilot.manual_control`` is on, read as
  PX4's position mode (body-frame velocity rotated by the yaw).

Allow-list: with ``planner.allowed_system_ids`` set, setpoints and sticks from any other
system are dropped (``not_allowed``), one STATUSTEXT per system id.

Bounded: a dropped kind names its frame and type mask, so a sender sweeping masks (a fuzzer,
a broken planner) makes thousands of kinds. At most :data:`MAX_KINDS` are kept by name in
``dropped_kinds`` (the rest under ``"(more kinds)"``) and at most :data:`MAX_KINDS` texts are
announced, then one that says the rest are only counted: the planners' STATUSTEXT stream,
the log and the status document stay small.

The newest accepted command wins, whatever its source. Timeout: ``command(now)`` returns None
once the newest is older than ``command_timeout_s`` (strictly: an age equal to the timeout
still passes), which the filter turns into v_des = 0. Times are vehicle time, seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.codecs import setpoints as sp
from companion.codecs.twist import twist_to_core_command
from companion.core.decision import Command

__all__ = ["COMMAND_COUNTERS", "MAX_KINDS", "CommandIngest", "IngestOutcome"]

#: distinct dropped kinds kept by name, and STATUSTEXT announcements made (each at most)
MAX_KINDS = 32
MORE_KINDS = "(more kinds)"

COMMAND_COUNTERS = (
    "velocity",
    "position",
    "twist",
    "manual",
    "dropped_other",
    "dropped_rejected",
    "dropped_message",
    "not_allowed",
    "manual_ignored",
    "twist_rejected",
)


@dataclass(frozen=True)
class IngestOutcome:
    """What happened to one command message; ``statustext`` is set the first time per kind."""

    accepted: bool
    kind: str
    statustext: str | None = None


@dataclass
class _Held:
    stamp_s: float
    source: str
    v_core: np.ndarray | None = None  # velocity command (core)
    yaw_rate_core: float = 0.0
    target_ned: np.ndarray | None = None  # position target (NED)
    feedforward_ned: np.ndarray | None = None


class CommandIngest:
    """Holds the newest accepted command; see the module docstring."""

    def __init__(
        self,
        planner_config,
        pilot_config,
        command_timeout_s: float,
        *,
        twist_convention: str = "flu_body",
    ) -> None:
        self.planner = planner_config
        self.pilot = pilot_config
        self.command_timeout_s = float(command_timeout_s)
        self.twist_convention = twist_convention
        self.allowed = frozenset(int(i) for i in planner_config.allowed_system_ids)
        self.counters: dict[str, int] = dict.fromkeys(COMMAND_COUNTERS, 0)
        self.dropped_kinds: dict[str, int] = {}
        self._announced: set[str] = set()
        self._held: _Held | None = None

    # -- helpers ------------------------------------------------------------------------
    def _once(self, key: str, text: str) -> str | None:
        """``text`` the first time for ``key``, for at most MAX_KINDS keys; then one text
        saying that further ones are counted only; None otherwise."""
        if key in self._announced or len(self._announced) > MAX_KINDS:
            return None
        self._announced.add(key)
        if len(self._announced) > MAX_KINDS:
            return "Backstop: more kinds of dropped commands: counted in the status only"
        return text

    def _allowed(self, src_system: int) -> bool:
        return not self.allowed or int(src_system) in self.allowed

    def _not_allowed(self, src_system: int, what: str) -> IngestOutcome:
        self.counters["not_allowed"] += 1
        text = self._once(
            f"sys{src_system}", f"Backstop: {what} from system {src_system} not allowed, dropped"
        )
        return IngestOutcome(False, "not_allowed", text)

    def _drop(self, counter: str, kind: str, reason: str) -> IngestOutcome:
        self.counters[counter] += 1
        if kind not in self.dropped_kinds and len(self.dropped_kinds) >= MAX_KINDS:
            kind_key = MORE_KINDS
        else:
            kind_key = kind
        self.dropped_kinds[kind_key] = self.dropped_kinds.get(kind_key, 0) + 1
        text = self._once(kind, f"Backstop: dropped {kind} setpoints ({reason})")
        return IngestOutcome(False, kind, text)

    # -- sources --------------------------------------------------------------------------
    def on_setpoint(
        self, msg, src_system: int, now_s: float, vehicle_yaw_ned_rad: float | None
    ) -> IngestOutcome:
        """A SET_POSITION_TARGET_LOCAL_NED from a planner at vehicle time ``now_s``."""
        if not self._allowed(src_system):
            return self._not_allowed(src_system, "setpoints")
        s = sp.classify(msg, vehicle_yaw_ned_rad)
        if s.kind == "velocity":
            yaw_rate_ned = s.yaw_rate_radps if s.yaw_rate_radps is not None else 0.0
            cmd = sp.velocity_ned_to_core_command(s.velocity_ned_mps, yaw_rate_ned)
            self._held = _Held(now_s, "mavlink", v_core=cmd[:3], yaw_rate_core=float(cmd[3]))
            self.counters["velocity"] += 1
            return IngestOutcome(True, "velocity")
        if s.kind == "position":
            yaw_rate_ned = s.yaw_rate_radps if s.yaw_rate_radps is not None else 0.0
            self._held = _Held(
                now_s,
                "mavlink_position",
                yaw_rate_core=-float(yaw_rate_ned),
                target_ned=np.array(s.position_ned_m, dtype=np.float64),
                feedforward_ned=None
                if s.velocity_ned_mps is None
                else np.array(s.velocity_ned_mps, dtype=np.float64),
            )
            self.counters["position"] += 1
            return IngestOutcome(True, "position")
        kind = f"local_ned_{s.kind}:{s.frame}:0x{s.type_mask:04X}"
        counter = "dropped_other" if s.kind == "other" else "dropped_rejected"
        return self._drop(counter, kind, s.reason)

    def on_other_setpoint_message(self, msg_type: str, src_system: int) -> IngestOutcome:
        """SET_POSITION_TARGET_GLOBAL_INT, SET_ATTITUDE_TARGET...: never filtered, dropped."""
        if not self._allowed(src_system):
            return self._not_allowed(src_system, msg_type)
        return self._drop("dropped_message", msg_type, "kind not filtered by Backstop")

    def on_twist(
        self, linear, angular, now_s: float, vehicle_yaw_ned_rad: float | None
    ) -> IngestOutcome:
        """A decoded Zenoh ``cmd_vel`` Twist (linear m/s, angular rad/s)."""
        yaw_core = None if vehicle_yaw_ned_rad is None else -float(vehicle_yaw_ned_rad)
        try:
            v, yr = twist_to_core_command(linear, angular, self.twist_convention, yaw_core)
        except ValueError as exc:
            self.counters["twist_rejected"] += 1
            return IngestOutcome(False, "twist_rejected", self._once("twist", f"Backstop: {exc}"))
        self._held = _Held(now_s, "zenoh", v_core=np.asarray(v), yaw_rate_core=float(yr))
        self.counters["twist"] += 1
        return IngestOutcome(True, "twist")

    def on_manual_control(
        self, msg, src_system: int, now_s: float, vehicle_yaw_ned_rad: float | None
    ) -> IngestOutcome:
        """MANUAL_CONTROL -> velocity like PX4 position mode (if ``pilot.manual_control``)."""
        if not self.pilot.manual_control:
            self.counters["manual_ignored"] += 1
            return IngestOutcome(False, "manual_ignored")
        if not self._allowed(src_system):
            return self._not_allowed(src_system, "MANUAL_CONTROL")
        if vehicle_yaw_ned_rad is None:
            self.counters["manual_ignored"] += 1
            return IngestOutcome(False, "manual_ignored")
        v_frd, yaw_rate_ned = sp.manual_control_to_velocity(
            msg,
            self.pilot.max_xy_mps,
            self.pilot.max_z_mps,
            self.pilot.max_yaw_rate_radps,
            self.pilot.deadband,
        )
        v_ned = sp.body_to_ned_yaw(v_frd, float(vehicle_yaw_ned_rad))
        cmd = sp.velocity_ned_to_core_command(v_ned, yaw_rate_ned)
        self._held = _Held(now_s, "manual", v_core=cmd[:3], yaw_rate_core=float(cmd[3]))
        self.counters["manual"] += 1
        return IngestOutcome(True, "manual")

    # -- output -------------------------------------------------------------------------
    @property
    def source(self) -> str:
        return "none" if self._held is None else self._held.source

    def source_at(self, now_s: float | None) -> str:
        """The source of the command in force at ``now_s``: "none" when there is none or it
        has timed out (as :meth:`command` would return None), or when the time is unknown."""
        if self._held is None or now_s is None:
            return "none"
        age = float(now_s) - self._held.stamp_s
        if not (-self.command_timeout_s <= age <= self.command_timeout_s):
            return "none"
        return self._held.source

    def age_s(self, now_s: float) -> float:
        return math.inf if self._held is None else float(now_s) - self._held.stamp_s

    def command(self, now_s: float, position_ned_m: np.ndarray | None) -> Command | None:
        """The command for the filter at ``now_s`` (None: none, timed out, or no position yet
        for a position target). Position targets are re-evaluated from ``position_ned_m``.
        """
        h = self._held
        if h is None:
            return None
        age = float(now_s) - h.stamp_s
        if not (-self.command_timeout_s <= age <= self.command_timeout_s):
            return None
        if h.target_ned is not None:
            if position_ned_m is None:
                return None
            v_ned = sp.position_to_velocity(
                position_ned_m,
                h.target_ned,
                self.planner.position_gain_per_s,
                self.planner.position_max_speed_mps,
                h.feedforward_ned,
            )
            cmd = sp.velocity_ned_to_core_command(v_ned, 0.0)
            return Command(h.stamp_s, cmd[:3], h.yaw_rate_core)
        return Command(h.stamp_s, h.v_core, h.yaw_rate_core)
