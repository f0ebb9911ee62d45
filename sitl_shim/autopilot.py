"""A PX4-like autopilot: arming, takeoff, hold, land, RTL, position mode and offboard.

Pure: no clock reads and no I/O. Time comes in as ``t_s`` (seconds on the simulated clock) and
the vehicle's estimate comes in through :meth:`Autopilot.update`, which returns the velocity
and yaw-rate demand that the inner controller (``sitl_shim.control.VelocityController``) flies.

What it reproduces of PX4 (v1.14-v1.16 behaviour; the parameter names are PX4's):

- Boots disarmed on the ground in Hold (AUTO.LOITER), as PX4 SITL does without RC. Arming is
  refused (MAV_RESULT_TEMPORARILY_REJECTED, like commander) until a position estimate exists,
  when airborne, in offboard without a setpoint stream, or in position mode without sticks.
  Auto-disarm after landing (COM_DISARM_LAND) and when armed without taking off
  (COM_DISARM_PRFLT).
- Takeoff climbs at MPC_TKO_SPEED to MIS_TAKEOFF_ALT above home, then switches to Hold.
- Hold brakes and holds the point where a stop at MPC_ACC_HOR ends (PX4's navigator
  pre-projects the stop point), through the position P law of ``PositionHold``.
- Land descends at MPC_LAND_SPEED; the land detector input is the estimate's ``landed`` flag.
- RTL flies to home at the current altitude (speed limited to MPC_XY_CRUISE) and lands there;
  it does not climb to RTL_RETURN_ALT (a cave has a ceiling).
- Offboard: switching in is refused unless setpoints are streaming at more than 2 Hz (the
  newest younger than 0.5 s, and no gap over 0.5 s between setpoints of the last second;
  see ``offboard_available``). In offboard, when
  no setpoint arrives for COM_OF_LOSS_T the vehicle falls back to the COM_OBL_RC_ACT action.
  PX4's default (0, "position mode") degrades to Hold when there is no RC, which is what a
  companion-only vehicle gets, so 0 and 5 both mean Hold here; 3 = RTL, 4 = Land. As in PX4
  (commander's ``checkModeFallback``), this is a mode fallback: the user's intention stays
  offboard, so when the stream returns (a setpoint younger than COM_OF_LOSS_T) the vehicle
  goes back to offboard; any other mode request ends the intention.
- SET_POSITION_TARGET_LOCAL_NED semantics (PX4 mavlink_receiver): each ignore bit of the type
  mask turns that field into NaN; position, velocity and acceleration are used where present
  (position through the position loop, velocity as feed-forward), the FORCE bit is refused,
  yaw has priority over yaw rate, and with neither the heading is held. Frames as PX4:
  LOCAL_NED (1) and BODY_NED (8: no position; velocity rotated by the current yaw only; each
  of velocity and acceleration used only when none of its three ignore bits is set); any
  other frame is refused.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from sitl_shim.px4_modes import FlightMode

# MAV_RESULT values.
RESULT_ACCEPTED = 0
RESULT_TEMPORARILY_REJECTED = 1
RESULT_DENIED = 2
RESULT_UNSUPPORTED = 3
RESULT_FAILED = 4

# MAV_LANDED_STATE values.
LANDED_UNDEFINED = 0
LANDED_ON_GROUND = 1
LANDED_IN_AIR = 2
LANDED_TAKEOFF = 3
LANDED_LANDING = 4

# MAV_FRAME values accepted for SET_POSITION_TARGET_LOCAL_NED.
FRAME_LOCAL_NED = 1
FRAME_BODY_NED = 8
SUPPORTED_FRAMES = (FRAME_LOCAL_NED, FRAME_BODY_NED)  # as PX4: others are "unsupported"

# POSITION_TARGET_TYPEMASK bits.
IGNORE_PX, IGNORE_PY, IGNORE_PZ = 1, 2, 4
IGNORE_VX, IGNORE_VY, IGNORE_VZ = 8, 16, 32
IGNORE_AX, IGNORE_AY, IGNORE_AZ = 64, 128, 256
FORCE_SET = 512
IGNORE_YAW = 1024
IGNORE_YAW_RATE = 2048

# Offboard stream rule: "> 2 Hz" is judged over this window.
_STREAM_WINDOW_S = 1.0
_STREAM_MAX_GAP_S = 0.5
# Acceleration-only setpoints become a velocity demand this far ahead (no accel input below).
_ACCEL_LOOKAHEAD_S = 0.5
# Manual-control deadband (of 1000) and the loss time of the stick stream (PX4 COM_RC_LOSS_T).
_STICK_DEADBAND = 50.0
_TAKEOFF_DONE_M = 0.15


@dataclass(frozen=True)
class ParamSpec:
    """One PX4 parameter: name, default, MAVLink kind, range, unit, meaning."""

    name: str
    default: float
    kind: str  # "float" (MAV_PARAM_TYPE_REAL32) or "int32" (MAV_PARAM_TYPE_INT32)
    low: float
    high: float
    unit: str
    description: str


# Defaults are PX4 v1.16's (parameters reference, docs.px4.io), except where noted.
PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("MIS_TAKEOFF_ALT", 2.5, "float", 0.0, 80.0, "m", "takeoff altitude above home"),
    ParamSpec("COM_OF_LOSS_T", 1.0, "float", 0.0, 60.0, "s", "offboard setpoint loss timeout"),
    ParamSpec(
        "COM_OBL_RC_ACT", 0, "int32", 0, 7, "", "offboard loss action (0/5 Hold, 3 RTL, 4 Land)"
    ),
    ParamSpec(
        "COM_DISARM_LAND", 2.0, "float", -1.0, 20.0, "s", "auto-disarm after landing, <0 off"
    ),
    ParamSpec(
        "COM_DISARM_PRFLT", 10.0, "float", -1.0, 20.0, "s", "auto-disarm if no takeoff (<0: off)"
    ),
    ParamSpec("COM_RC_LOSS_T", 0.5, "float", 0.0, 35.0, "s", "manual control loss timeout"),
    ParamSpec("MPC_XY_VEL_MAX", 12.0, "float", 0.0, 20.0, "m/s", "max horizontal speed"),
    ParamSpec("MPC_XY_CRUISE", 5.0, "float", 3.0, 20.0, "m/s", "horizontal speed in auto modes"),
    ParamSpec("MPC_VEL_MANUAL", 10.0, "float", 3.0, 20.0, "m/s", "max horizontal speed, POSCTL"),
    ParamSpec("MPC_Z_VEL_MAX_UP", 3.0, "float", 0.5, 8.0, "m/s", "max climb rate"),
    ParamSpec("MPC_Z_VEL_MAX_DN", 1.5, "float", 0.5, 4.0, "m/s", "max descent rate"),
    ParamSpec("MPC_ACC_HOR", 3.0, "float", 2.0, 15.0, "m/s^2", "horizontal acceleration (braking)"),
    ParamSpec("MPC_TKO_SPEED", 1.5, "float", 1.0, 5.0, "m/s", "takeoff climb rate"),
    ParamSpec("MPC_LAND_SPEED", 0.7, "float", 0.6, 4.0, "m/s", "landing descent rate"),
    ParamSpec("MPC_YAWRAUTO_MAX", 45.0, "float", 5.0, 360.0, "deg/s", "max yaw rate, auto"),
    ParamSpec("MPC_MAN_Y_MAX", 150.0, "float", 0.0, 400.0, "deg/s", "max yaw rate, POSCTL"),
    ParamSpec("NAV_ACC_RAD", 10.0, "float", 0.05, 200.0, "m", "acceptance radius (missions)"),
    ParamSpec("MAV_SYS_ID", 1, "int32", 1, 250, "", "MAVLink system id (read at start)"),
    ParamSpec("MAV_COMP_ID", 1, "int32", 1, 250, "", "MAVLink component id (read at start)"),
    ParamSpec("SYS_AUTOSTART", 10040, "int32", 0, 9999999, "", "airframe (10040: sihsim_quadx)"),
    ParamSpec("NAV_DLL_ACT", 0, "int32", 0, 6, "", "GCS link loss action (0: none)"),
    ParamSpec("COM_RCL_EXCEPT", 4, "int32", 0, 31, "", "RC loss exceptions (4: offboard)"),
)


class ParamStore:
    """The autopilot's parameter values, validated against :data:`PARAM_SPECS` plus
    ``extra_specs`` (the parameters of the pairing's position controller and airframe)."""

    def __init__(
        self,
        overrides: dict[str, float] | None = None,
        extra_specs: tuple[ParamSpec, ...] = (),
    ) -> None:
        specs = list(PARAM_SPECS)
        known = {spec.name for spec in specs}
        for spec in extra_specs:
            if spec.name in known:
                raise ValueError(f"parameter {spec.name} is defined twice")
            specs.append(spec)
            known.add(spec.name)
        self._specs = tuple(specs)
        self._by_name = {spec.name: spec for spec in self._specs}
        self._names = [spec.name for spec in self._specs]
        self._values = {spec.name: float(spec.default) for spec in self._specs}
        self.version = 0  # counts changes, so readers can cache values
        for name, value in (overrides or {}).items():
            self.set(name, value)

    @property
    def specs(self) -> tuple[ParamSpec, ...]:
        return self._specs

    def names(self) -> list[str]:
        return list(self._names)

    def spec(self, name: str) -> ParamSpec:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(
                f"unknown parameter {name!r}; known: {', '.join(sorted(self._names))}"
            ) from None

    def index(self, name: str) -> int:
        self.spec(name)
        return self._names.index(name)

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def __getitem__(self, name: str) -> float:
        try:
            return self._values[name]
        except KeyError:
            raise KeyError(f"unknown parameter {name!r}") from None

    def get(self, name: str, default: float) -> float:
        return self._values.get(name, default)

    def set(self, name: str, value: float) -> float:
        """Set a value (int32 parameters are rounded); ValueError names the accepted range."""
        spec = self.spec(name)
        value = float(value)
        if not math.isfinite(value) or not (spec.low <= value <= spec.high):
            raise ValueError(
                f"parameter {name} = {value!r} is outside the accepted range "
                f"[{spec.low}, {spec.high}] {spec.unit}".rstrip()
            )
        if spec.kind == "int32":
            value = float(int(round(value)))
        self._values[name] = value
        self.version += 1
        return value


@dataclass(slots=True)
class Estimate:
    """What the autopilot knows of its vehicle (NED, SI). ``landed``: land detector output."""

    position_ned: np.ndarray
    velocity_ned: np.ndarray
    yaw_rad: float
    landed: bool


@dataclass(frozen=True)
class PositionTarget:
    """SET_POSITION_TARGET_LOCAL_NED's fields (NED, SI)."""

    frame: int
    type_mask: int
    position_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    acceleration_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    yaw_rate_radps: float = 0.0


@dataclass(frozen=True)
class TrajectorySetpoint:
    """PX4's trajectory_setpoint: NED position, velocity and acceleration, NaN = not given."""

    position_ned: np.ndarray
    velocity_ned: np.ndarray
    acceleration_ned: np.ndarray

    @classmethod
    def velocity(cls, velocity_ned) -> TrajectorySetpoint:
        nan3 = np.full(3, np.nan)
        return cls(nan3, np.asarray(velocity_ned, dtype=np.float64).reshape(3), nan3.copy())


@dataclass(frozen=True)
class AutopilotOutput:
    """The demand for the inner controller; when not armed the motors are off.

    ``velocity_ned`` is the velocity demand (what the cascade pairings fly). ``trajectory``,
    set only by an autopilot built with ``px4_setpoints=True``, is the setpoint as PX4 v1.16's
    position controller receives it (offboard fields by type mask, Hold's braking trajectory);
    ``None`` means "the velocity demand, velocity only".
    """

    armed: bool
    velocity_ned: np.ndarray
    yaw_rate_radps: float
    trajectory: TrajectorySetpoint | None = None


@dataclass(frozen=True)
class CommandOutcome:
    result: int
    reason: str = ""

    @property
    def accepted(self) -> bool:
        return self.result == RESULT_ACCEPTED


class PositionLaw(Protocol):
    def velocity_command(
        self, position_ned: np.ndarray, target_ned: np.ndarray, velocity_ned: np.ndarray
    ) -> np.ndarray: ...


@dataclass
class _ResolvedTarget:
    """An offboard setpoint in LOCAL_NED, NaN where ignored."""

    position_ned: np.ndarray
    velocity_ned: np.ndarray
    acceleration_ned: np.ndarray
    yaw_rad: float
    yaw_rate_radps: float
    velocity_only: bool = False


@dataclass
class AutopilotCounters:
    setpoints_accepted: int = 0
    setpoints_rejected: int = 0
    offboard_losses: int = 0
    arm_denied: int = 0
    mode_denied: int = 0


def _wrap_pi(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def _rotate_xy(vector: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Rotate a body-heading vector to NED by yaw only; NaN in x or y makes both NaN (as PX4)."""
    out = np.array(vector, dtype=np.float64)
    x, y = out[0], out[1]
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    out[0] = c * x - s * y
    out[1] = s * x + c * y
    return out


def _yaw_rotation(yaw_rad: float) -> np.ndarray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# PX4's navigator pre-projects Hold's stop point with an acceleration delay of 0.6 MPC_JERK_AUTO,
# i.e. 0.6 s of travel at the current speed on top of v^2 / (2 MPC_ACC_HOR).
HOLD_POINT_DELAY_S = 0.6


def hold_point_distance_m(speed_mps: float, accel_mps2: float) -> float:
    """How far ahead PX4 v1.16 puts Hold's point: v (v / (2 a) + 0.6 s) (navigator; in the SIH
    recordings 0.65-0.78 m at 1 m/s, 2.76-2.92 m at 2.2-2.7 m/s, 5.76-6.28 m at 4.2-4.6 m/s)."""
    v = max(0.0, float(speed_mps))
    return v * (v / (2.0 * float(accel_mps2)) + HOLD_POINT_DELAY_S)


class BrakeProfile:
    """A jerk-limited stop along one direction, as PX4's auto modes brake (Hold).

    From speed ``v0`` the deceleration ramps up at ``jerk`` to ``accel`` (or to
    sqrt(v0 jerk) if the speed is too low to reach it), holds, and ramps down to reach zero
    speed with zero deceleration: v0^2 / (2 a) + v0 a / (2 j) long. Given a longer
    ``length_m`` (PX4's pre-projected hold point is farther, see :func:`hold_point_distance_m`)
    it first cruises at ``v0`` for the difference, so that it ends there.
    """

    def __init__(
        self, v0_mps: float, accel_mps2: float, jerk_mps3: float, length_m: float | None = None
    ) -> None:
        v0 = max(0.0, float(v0_mps))
        j = float(jerk_mps3)
        a = min(float(accel_mps2), math.sqrt(v0 * j)) if v0 > 0 else 0.0
        self.v0_mps = v0
        self._j = j
        self._a = a
        self._t1 = a / j if a > 0 else 0.0
        self._t2 = (v0 - a * a / j) / a if a > 0 else 0.0
        t1 = self._t1
        self._v1 = v0 - j * t1 * t1 / 2.0
        self._s1 = v0 * t1 - j * t1**3 / 6.0
        self._v2 = self._v1 - a * self._t2
        self._s2 = self._s1 + self._v1 * self._t2 - a * self._t2**2 / 2.0
        self._cruise_s = 0.0
        natural_m = self.at(2.0 * t1 + self._t2)[0]
        if length_m is not None and v0 > 0.0 and length_m > natural_m:
            self._cruise_s = (float(length_m) - natural_m) / v0
        self.duration_s = self._cruise_s + 2.0 * t1 + self._t2
        self.length_m = self.at(self.duration_s)[0]

    def at(self, t_s: float) -> tuple[float, float, float]:
        """(distance m, speed m/s, acceleration m/s^2 along the direction) ``t_s`` after start."""
        if self._a <= 0.0:
            return 0.0, 0.0, 0.0
        t = max(0.0, float(t_s))
        if t < self._cruise_s:
            return self.v0_mps * t, self.v0_mps, 0.0
        s, v, a = self._brake_at(t - self._cruise_s)
        return s + self.v0_mps * self._cruise_s, v, a

    def _brake_at(self, t: float) -> tuple[float, float, float]:
        j, a, t1, t2 = self._j, self._a, self._t1, self._t2
        if t < t1:
            return self.v0_mps * t - j * t**3 / 6.0, self.v0_mps - j * t * t / 2.0, -j * t
        t -= t1
        if t < t2:
            return self._s1 + self._v1 * t - a * t * t / 2.0, self._v1 - a * t, -a
        t -= t2
        t = min(t, t1)
        s = self._s2 + self._v2 * t - a * t * t / 2.0 + j * t**3 / 6.0
        return s, max(0.0, self._v2 - a * t + j * t * t / 2.0), -a + j * t


class Autopilot:
    """PX4-like mode logic over a position P law; see the module docstring for the rules.

    ``px4_setpoints=True`` (the px4-v1.16 pairing) also emits, in :class:`AutopilotOutput`,
    the trajectory setpoint that PX4 v1.16's position controller would receive: offboard
    setpoints field by field (position, velocity, acceleration feed-forward; NaN where the
    type mask ignores them), and in Hold a jerk-limited braking trajectory (MPC_ACC_HOR,
    MPC_JERK_AUTO) to PX4's pre-projected stop point (:func:`hold_point_distance_m`), then
    that point.
    """

    def __init__(
        self,
        params: ParamStore | None = None,
        position_law: PositionLaw | None = None,
        *,
        yaw_gain_per_s: float = 2.0,
        px4_setpoints: bool = False,
    ) -> None:
        if position_law is None:
            from sitl_shim.control import PositionHold
            from sitl_shim.params import DEFAULT_GAINS

            position_law = PositionHold(DEFAULT_GAINS)
        self.params = params if params is not None else ParamStore()
        self._law = position_law
        self._yaw_gain_per_s = float(yaw_gain_per_s)
        self.mode = FlightMode.HOLD
        self.armed = False
        self.home_ned: np.ndarray | None = None
        self.counters = AutopilotCounters()
        self.in_failsafe = False
        self._offboard_intended = False
        self._estimate: Estimate | None = None
        self._t_s = 0.0
        self._hold_target: np.ndarray | None = None
        self._hold_yaw_rad: float | None = None
        self._takeoff_target_ned: np.ndarray | None = None
        self._pending_takeoff_alt: float | None = None
        self._land_xy: np.ndarray | None = None
        self._setpoint: _ResolvedTarget | None = None
        self._setpoint_times: deque[float] = deque()
        self._manual: tuple[float, float, float, float] | None = None
        self._manual_t_s = -math.inf
        self._armed_t_s = 0.0
        self._has_flown = False
        self._landed_since_t_s: float | None = None
        self._statustexts: list[tuple[int, str]] = []
        self.px4_setpoints = bool(px4_setpoints)
        self._trajectory: TrajectorySetpoint | None = None
        # Hold's braking trajectory: (start time s, start position, unit direction, profile).
        self._hold_brake: tuple[float, np.ndarray, np.ndarray, BrakeProfile] | None = None

    # ----------------------------------------------------------------- status
    @property
    def estimate(self) -> Estimate | None:
        return self._estimate

    def drain_statustexts(self) -> list[tuple[int, str]]:
        """(MAV_SEVERITY, text) messages PX4 would print, oldest first."""
        out, self._statustexts = self._statustexts, []
        return out

    def _say(self, severity: int, text: str) -> None:
        self._statustexts.append((severity, text))

    def landed_state(self) -> int:
        est = self._estimate
        if est is None:
            return LANDED_UNDEFINED
        if est.landed and not (self.armed and self.mode is FlightMode.TAKEOFF):
            return LANDED_ON_GROUND
        if self.armed and self.mode is FlightMode.TAKEOFF:
            return LANDED_TAKEOFF
        if self.mode is FlightMode.LAND:
            return LANDED_LANDING
        return LANDED_IN_AIR

    def offboard_available(self, t_s: float) -> bool:
        """True when setpoints are streaming at > 2 Hz (PX4's condition to enter offboard).

        The newest setpoint is at most 0.5 s old and, within the last second, no two
        consecutive setpoints were more than 0.5 s apart. A client that sends its first
        setpoint and switches at once (MAVSDK's examples) passes, as it does with PX4.
        """
        self._prune_setpoint_times(t_s)
        times = self._setpoint_times
        if self._setpoint is None or not times or t_s - times[-1] > _STREAM_MAX_GAP_S:
            return False
        later = list(times)[1:]
        return all(b - a <= _STREAM_MAX_GAP_S for a, b in zip(times, later, strict=False))

    def prearm_ok(self, t_s: float) -> bool:
        """PX4's pre-flight checks pass (the SYS_STATUS PREARM_CHECK health bit)."""
        return self._arm_check(t_s, ignore_armed=True) is None

    # ----------------------------------------------------------------- commands
    def arm(self, t_s: float) -> CommandOutcome:
        if self.armed:
            return CommandOutcome(RESULT_ACCEPTED, "already armed")
        reason = self._arm_check(t_s)
        if reason is not None:
            self.counters.arm_denied += 1
            self._say(4, f"Arming denied: {reason}")
            return CommandOutcome(RESULT_TEMPORARILY_REJECTED, reason)
        self.armed = True
        self._armed_t_s = t_s
        self._has_flown = False
        self._landed_since_t_s = None
        self.in_failsafe = False
        assert self._estimate is not None
        self.home_ned = np.array(self._estimate.position_ned, dtype=np.float64)  # PX4 re-homes
        self._say(6, "Armed by external command")
        if self.mode is FlightMode.TAKEOFF:
            self._start_takeoff(None)
        elif self.mode is FlightMode.HOLD:
            self._enter_hold()
        return CommandOutcome(RESULT_ACCEPTED)

    def disarm(self, t_s: float, force: bool = False) -> CommandOutcome:
        if not self.armed:
            return CommandOutcome(RESULT_ACCEPTED, "already disarmed")
        est = self._estimate
        if not force and est is not None and not est.landed:
            self._say(4, "Disarming denied: not landed")
            return CommandOutcome(RESULT_TEMPORARILY_REJECTED, "not landed")
        self._disarm("Disarmed by external command")
        return CommandOutcome(RESULT_ACCEPTED)

    def takeoff(self, t_s: float, altitude_amsl_offset_m: float | None = None) -> CommandOutcome:
        """MAV_CMD_NAV_TAKEOFF; ``altitude_amsl_offset_m``: target height above home, or None."""
        if self._estimate is None:
            return CommandOutcome(RESULT_TEMPORARILY_REJECTED, "no position estimate")
        if altitude_amsl_offset_m is not None and not math.isfinite(altitude_amsl_offset_m):
            altitude_amsl_offset_m = None
        self._set_mode_internal(FlightMode.TAKEOFF)
        if self.armed:
            self._start_takeoff(altitude_amsl_offset_m)
        else:
            self._pending_takeoff_alt = altitude_amsl_offset_m
        return CommandOutcome(RESULT_ACCEPTED)

    def land(self, t_s: float) -> CommandOutcome:
        return self.set_mode(t_s, FlightMode.LAND)

    def hold(self, t_s: float) -> CommandOutcome:
        return self.set_mode(t_s, FlightMode.HOLD)

    def return_to_launch(self, t_s: float) -> CommandOutcome:
        return self.set_mode(t_s, FlightMode.RTL)

    def set_mode(self, t_s: float, mode: FlightMode) -> CommandOutcome:
        """A mode change requested by a command (DO_SET_MODE and friends)."""
        if mode is FlightMode.MANUAL:
            self.counters.mode_denied += 1
            self._say(4, "Switching to MANUAL is not supported by the shim: use POSCTL")
            return CommandOutcome(RESULT_DENIED, "MANUAL not supported")
        if self._estimate is None:
            self.counters.mode_denied += 1
            return CommandOutcome(RESULT_TEMPORARILY_REJECTED, "no position estimate")
        if mode is FlightMode.OFFBOARD and not self.offboard_available(t_s):
            self.counters.mode_denied += 1
            self._say(4, "Switching to Offboard is currently not available")
            return CommandOutcome(RESULT_TEMPORARILY_REJECTED, "no offboard setpoint stream")
        if mode is FlightMode.POSCTL and not self._manual_fresh(t_s):
            self.counters.mode_denied += 1
            self._say(4, "Switching to Position is currently not available")
            return CommandOutcome(RESULT_TEMPORARILY_REJECTED, "no manual control")
        if mode is FlightMode.TAKEOFF:
            return self.takeoff(t_s, None)
        self.in_failsafe = False
        self._set_mode_internal(mode)
        return CommandOutcome(RESULT_ACCEPTED)

    def offboard_setpoint(self, t_s: float, target: PositionTarget) -> CommandOutcome:
        """Accept or reject one SET_POSITION_TARGET_LOCAL_NED (PX4's type-mask rules)."""
        resolved, reason = self._resolve(target)
        if resolved is None:
            self.counters.setpoints_rejected += 1
            return CommandOutcome(RESULT_DENIED, reason)
        self.counters.setpoints_accepted += 1
        self._setpoint = resolved
        self._setpoint_times.append(float(t_s))
        self._prune_setpoint_times(t_s)
        return CommandOutcome(RESULT_ACCEPTED)

    def manual_control(self, t_s: float, x: float, y: float, z: float, r: float) -> CommandOutcome:
        """MANUAL_CONTROL sticks (x forward, y right, z throttle 0..1000 with 500 centre, r yaw)."""
        values = (float(x), float(y), float(z), float(r))
        if not all(math.isfinite(v) for v in values):
            return CommandOutcome(RESULT_DENIED, "non-finite stick value")
        self._manual = values
        self._manual_t_s = float(t_s)
        return CommandOutcome(RESULT_ACCEPTED)

    # ----------------------------------------------------------------- the loop
    def update(self, t_s: float, estimate: Estimate) -> AutopilotOutput:
        """Advance the mode logic to ``t_s`` with a new estimate; return the demand."""
        self._t_s = float(t_s)
        first = self._estimate is None
        self._estimate = estimate
        if first:
            self.home_ned = np.array(estimate.position_ned, dtype=np.float64)
            self._enter_hold()
        self._check_failsafes(t_s)
        self._auto_disarm(t_s)
        if not self.armed:
            return AutopilotOutput(False, np.zeros(3), 0.0)
        if not estimate.landed:
            self._has_flown = True
        self._trajectory = None
        v, yaw_rate = self._demand(t_s)
        return AutopilotOutput(True, v, yaw_rate, self._trajectory)

    # ----------------------------------------------------------------- internals
    def _arm_check(self, t_s: float, ignore_armed: bool = False) -> str | None:
        est = self._estimate
        if est is None or self.home_ned is None:
            return "no valid position estimate"
        if not est.landed and not (ignore_armed and self.armed):
            return "vehicle is not landed"
        if self.mode is FlightMode.OFFBOARD and not self.offboard_available(t_s):
            return "no offboard setpoints"
        if self.mode is FlightMode.POSCTL and not self._manual_fresh(t_s):
            return "manual control lost"
        if self.mode in (FlightMode.LAND, FlightMode.RTL):
            return f"not allowed in {self.mode.px4_name}"
        return None

    def _manual_fresh(self, t_s: float) -> bool:
        return t_s - self._manual_t_s <= self.params["COM_RC_LOSS_T"]

    def _prune_setpoint_times(self, t_s: float) -> None:
        times = self._setpoint_times
        while times and times[0] < t_s - _STREAM_WINDOW_S:
            times.popleft()

    def _disarm(self, text: str) -> None:
        self.armed = False
        self.in_failsafe = False
        self._landed_since_t_s = None
        self._say(6, text)
        if self.mode in (FlightMode.LAND, FlightMode.RTL, FlightMode.TAKEOFF):
            self._set_mode_internal(FlightMode.HOLD)

    def _set_mode_internal(self, mode: FlightMode, *, failsafe: bool = False) -> None:
        """Change the flown mode; unless it is a failsafe fallback, it is the user's intention."""
        previous = self.mode
        self.mode = mode
        if not failsafe:
            self._offboard_intended = mode is FlightMode.OFFBOARD
        if mode is FlightMode.HOLD:
            self._enter_hold()
        elif mode is FlightMode.LAND:
            est = self._estimate
            self._land_xy = None if est is None else np.array(est.position_ned[:2], dtype=float)
        elif mode is FlightMode.POSCTL:
            self._hold_target = None
        if mode is not previous and mode is not FlightMode.HOLD:
            self._hold_yaw_rad = None
        if mode is FlightMode.OFFBOARD:
            self._hold_yaw_rad = None

    def _enter_hold(self, target_ned: np.ndarray | None = None) -> None:
        est = self._estimate
        if est is None:
            return
        self._hold_brake = None
        if target_ned is None and self.px4_setpoints and not est.landed:
            target_ned = self._start_hold_brake(est)
        elif target_ned is None:
            target_ned = self._stop_point(est)
        self._hold_target = np.array(target_ned, dtype=np.float64)
        self._hold_yaw_rad = est.yaw_rad

    def _start_hold_brake(self, est: Estimate) -> np.ndarray:
        """PX4 Hold: the hold point is PX4's pre-projected stop point along the horizontal
        velocity, at the current altitude, reached by a jerk-limited profile."""
        p0 = np.array(est.position_ned, dtype=np.float64)
        v_xy = np.asarray(est.velocity_ned[:2], dtype=np.float64)
        speed = math.hypot(v_xy[0], v_xy[1])
        if speed < 1e-3:
            return p0
        direction = np.array([v_xy[0] / speed, v_xy[1] / speed, 0.0])
        accel = self.params["MPC_ACC_HOR"]
        profile = BrakeProfile(
            speed, accel, self._jerk_auto(), length_m=hold_point_distance_m(speed, accel)
        )
        self._hold_brake = (self._t_s, p0, direction, profile)
        return p0 + direction * profile.length_m

    def _jerk_auto(self) -> float:
        return self.params.get("MPC_JERK_AUTO", 4.0)

    def _hold_trajectory(self) -> TrajectorySetpoint:
        assert self._hold_target is not None
        brake = self._hold_brake
        target = self._hold_target
        if brake is None or self._t_s - brake[0] >= brake[3].duration_s:
            return TrajectorySetpoint(target.copy(), np.zeros(3), np.zeros(3))
        t0, p0, u, profile = brake
        s, v, a = profile.at(self._t_s - t0)
        pos = p0 + u * s
        pos[2] = target[2]
        return TrajectorySetpoint(pos, u * v, u * a)

    def _stop_point(self, est: Estimate) -> np.ndarray:
        """Where braking at MPC_ACC_HOR ends (PX4 navigator's pre-projected stop point)."""
        p = np.array(est.position_ned, dtype=np.float64)
        if est.landed:
            return p
        v_xy = np.asarray(est.velocity_ned[:2], dtype=np.float64)
        p[:2] += v_xy * math.hypot(v_xy[0], v_xy[1]) / (2.0 * self.params["MPC_ACC_HOR"])
        return p

    def _start_takeoff(self, height_m: float | None) -> None:
        est = self._estimate
        assert est is not None
        assert self.home_ned is not None
        if height_m is None:
            height_m = self._pending_takeoff_alt
        self._pending_takeoff_alt = None
        if height_m is None:
            height_m = self.params["MIS_TAKEOFF_ALT"]
        target = np.array(est.position_ned, dtype=np.float64)
        target[2] = self.home_ned[2] - float(height_m)
        self._takeoff_target_ned = target
        self._hold_yaw_rad = est.yaw_rad
        self._say(6, f"Takeoff to {height_m:.1f} m above home")

    def _check_failsafes(self, t_s: float) -> None:
        if self._offboard_intended:
            last = self._setpoint_times[-1] if self._setpoint_times else -math.inf
            lost = t_s - last > self.params["COM_OF_LOSS_T"]
            if lost and self.mode is FlightMode.OFFBOARD:
                self.counters.offboard_losses += 1
                self.in_failsafe = True
                action = int(self.params["COM_OBL_RC_ACT"])
                fallback = {3: FlightMode.RTL, 4: FlightMode.LAND}.get(action, FlightMode.HOLD)
                self._say(4, f"Offboard signal lost: failsafe {fallback.px4_name}")
                self._set_mode_internal(fallback, failsafe=True)
            elif not lost and self.in_failsafe and self.armed:
                # PX4's offboard loss is a mode fallback: the user's intention stays offboard,
                # so a returning setpoint stream takes the vehicle back to offboard.
                self.in_failsafe = False
                self._say(6, "Offboard signal regained: OFFBOARD")
                self._set_mode_internal(FlightMode.OFFBOARD, failsafe=True)
        elif self.mode is FlightMode.POSCTL and not self._manual_fresh(t_s):
            self.in_failsafe = True
            self._say(4, "Manual control lost: failsafe AUTO.LOITER")
            self._set_mode_internal(FlightMode.HOLD)

    def _auto_disarm(self, t_s: float) -> None:
        est = self._estimate
        if not self.armed or est is None:
            return
        if est.landed and self.mode is not FlightMode.TAKEOFF:
            if self._landed_since_t_s is None:
                self._landed_since_t_s = t_s
        else:
            self._landed_since_t_s = None
        if self._has_flown:
            delay = self.params["COM_DISARM_LAND"]
            landed_s = self._landed_since_t_s
            if delay >= 0 and landed_s is not None and t_s - landed_s >= delay:
                self._disarm("Disarmed by landing")
        else:
            delay = self.params["COM_DISARM_PRFLT"]
            waited = t_s - self._armed_t_s >= delay
            if delay >= 0 and est.landed and waited and self.mode is not FlightMode.TAKEOFF:
                self._disarm("Disarmed: no takeoff after arming")

    def _position_demand(self, target_ned: np.ndarray) -> np.ndarray:
        est = self._estimate
        assert est is not None
        return np.asarray(
            self._law.velocity_command(
                np.asarray(est.position_ned, dtype=np.float64),
                np.asarray(target_ned, dtype=np.float64),
                np.asarray(est.velocity_ned, dtype=np.float64),
            ),
            dtype=np.float64,
        )

    def _hold_heading(self) -> float:
        est = self._estimate
        assert est is not None
        if self._hold_yaw_rad is None:
            self._hold_yaw_rad = est.yaw_rad
        return self._yaw_toward(self._hold_yaw_rad)

    def _yaw_toward(self, yaw_target_rad: float) -> float:
        est = self._estimate
        assert est is not None
        limit = math.radians(self.params["MPC_YAWRAUTO_MAX"])
        rate = self._yaw_gain_per_s * _wrap_pi(yaw_target_rad - est.yaw_rad)
        return max(-limit, min(limit, rate))

    def _limit(self, v: np.ndarray, xy_max_mps: float) -> np.ndarray:
        """Speed limits: horizontal norm, climb MPC_Z_VEL_MAX_UP, descent MPC_Z_VEL_MAX_DN."""
        vx, vy, vz = float(v[0]), float(v[1]), float(v[2])
        speed_xy = math.sqrt(vx * vx + vy * vy)
        if speed_xy > xy_max_mps > 0.0:
            scale = xy_max_mps / speed_xy
            vx, vy = vx * scale, vy * scale
        up, down = self.params["MPC_Z_VEL_MAX_UP"], self.params["MPC_Z_VEL_MAX_DN"]
        return np.array([vx, vy, max(-up, min(down, vz))])

    def _demand(self, t_s: float) -> tuple[np.ndarray, float]:
        est = self._estimate
        assert est is not None
        mode = self.mode
        if mode is FlightMode.TAKEOFF:
            return self._takeoff_demand()
        if mode is FlightMode.LAND:
            return self._land_demand()
        if mode is FlightMode.RTL:
            return self._rtl_demand()
        if mode is FlightMode.OFFBOARD:
            return self._offboard_demand()
        if mode is FlightMode.POSCTL:
            return self._posctl_demand(t_s)
        if self._hold_target is None:
            self._enter_hold()
        assert self._hold_target is not None
        if est.landed and not self._has_flown:
            # Armed on the ground in Hold: idle, as PX4 keeps the motors at idle until takeoff.
            return np.array([0.0, 0.0, 0.5]), 0.0
        if self.px4_setpoints:
            self._trajectory = self._hold_trajectory()
        return self._limit(
            self._position_demand(self._hold_target), self.params["MPC_XY_CRUISE"]
        ), (self._hold_heading())

    def _takeoff_demand(self) -> tuple[np.ndarray, float]:
        est = self._estimate
        assert est is not None
        if self._takeoff_target_ned is None:
            self._start_takeoff(None)
        target = self._takeoff_target_ned
        assert target is not None
        v = self._position_demand(target)
        climb = self.params["MPC_TKO_SPEED"]
        v[2] = max(-climb, min(climb, float(v[2])))
        if abs(est.position_ned[2] - target[2]) < _TAKEOFF_DONE_M:
            self._say(6, "Takeoff done: holding")
            self._takeoff_target_ned = None
            self._set_mode_internal(FlightMode.HOLD)
            self._enter_hold(target)
        return self._limit(v, self.params["MPC_XY_CRUISE"]), self._hold_heading()

    def _land_demand(self) -> tuple[np.ndarray, float]:
        est = self._estimate
        assert est is not None
        if self._land_xy is None:
            self._land_xy = np.array(est.position_ned[:2], dtype=np.float64)
        target = np.array([self._land_xy[0], self._land_xy[1], est.position_ned[2]])
        v = self._position_demand(target)
        v[2] = self.params["MPC_LAND_SPEED"]
        return self._limit(v, self.params["MPC_XY_CRUISE"]), self._hold_heading()

    def _rtl_demand(self) -> tuple[np.ndarray, float]:
        est = self._estimate
        assert est is not None
        assert self.home_ned is not None
        target = np.array([self.home_ned[0], self.home_ned[1], est.position_ned[2]])
        if math.hypot(*(target[:2] - est.position_ned[:2])) < 0.3 and (
            math.hypot(est.velocity_ned[0], est.velocity_ned[1]) < 0.3
        ):
            self._set_mode_internal(FlightMode.LAND)
            return self._land_demand()
        v = self._position_demand(target)
        v[2] = 0.0 if est.landed else v[2]
        return self._limit(v, self.params["MPC_XY_CRUISE"]), self._hold_heading()

    def _offboard_demand(self) -> tuple[np.ndarray, float]:
        est = self._estimate
        sp = self._setpoint
        assert est is not None
        assert sp is not None
        if self.px4_setpoints:
            self._trajectory = TrajectorySetpoint(
                sp.position_ned.copy(), sp.velocity_ned.copy(), sp.acceleration_ned.copy()
            )
        if sp.velocity_only:
            v = self._limit(sp.velocity_ned, self.params["MPC_XY_VEL_MAX"])
            return v, self._offboard_yaw_rate(sp)
        pos_valid = np.isfinite(sp.position_ned)
        vel_valid = np.isfinite(sp.velocity_ned)
        acc_valid = np.isfinite(sp.acceleration_ned)
        v = np.zeros(3)
        if pos_valid.any():
            target = np.where(pos_valid, sp.position_ned, est.position_ned)
            v = np.where(pos_valid, self._position_demand(target), 0.0)
        v = v + np.where(vel_valid, sp.velocity_ned, 0.0)
        acc_only = acc_valid & ~pos_valid & ~vel_valid
        v = np.where(
            acc_only, np.asarray(est.velocity_ned) + sp.acceleration_ned * _ACCEL_LOOKAHEAD_S, v
        )
        v = self._limit(v, self.params["MPC_XY_VEL_MAX"])
        return v, self._offboard_yaw_rate(sp)

    def _offboard_yaw_rate(self, sp: _ResolvedTarget) -> float:
        """Yaw has priority over yaw rate (PX4); with neither, hold the heading."""
        if math.isfinite(sp.yaw_rad):
            return self._yaw_toward(sp.yaw_rad)
        if math.isfinite(sp.yaw_rate_radps):
            limit = math.radians(self.params["MPC_YAWRAUTO_MAX"])
            self._hold_yaw_rad = None
            return max(-limit, min(limit, sp.yaw_rate_radps))
        return self._hold_heading()

    def _posctl_demand(self, t_s: float) -> tuple[np.ndarray, float]:
        est = self._estimate
        assert est is not None
        assert self._manual is not None
        x, y, z, r = self._manual

        def stick(value: float, centre: float = 0.0, span: float = 1000.0) -> float:
            d = value - centre
            if abs(d) < _STICK_DEADBAND:
                return 0.0
            return max(-1.0, min(1.0, d / span))

        sx, sy, sz, sr = stick(x), stick(y), stick(z, 500.0, 500.0), stick(r)
        yaw_rate = sr * math.radians(self.params["MPC_MAN_Y_MAX"])
        if sx == sy == sz == 0.0:
            if self._hold_target is None:
                self._enter_hold()
            assert self._hold_target is not None
            v = self._position_demand(self._hold_target)
            return self._limit(v, self.params["MPC_VEL_MANUAL"]), yaw_rate
        self._hold_target = None
        v_body = np.array([sx, sy, 0.0]) * self.params["MPC_VEL_MANUAL"]
        v = _yaw_rotation(est.yaw_rad) @ v_body
        v[2] = -sz * (
            self.params["MPC_Z_VEL_MAX_UP"] if sz > 0 else self.params["MPC_Z_VEL_MAX_DN"]
        )
        return self._limit(v, self.params["MPC_VEL_MANUAL"]), yaw_rate

    def _resolve(self, target: PositionTarget) -> tuple[_ResolvedTarget | None, str]:
        """PX4's mavlink_receiver rules (handle_message_set_position_target_local_ned).

        LOCAL_NED: each ignore bit makes its field NaN. BODY_NED: the position is not used;
        velocity and acceleration are used only when none of their three bits is set, and are
        rotated by the current yaw (PX4 rotates the acceleration by the full attitude; this
        shim's estimate carries only yaw, a small difference at the tilts of level flight).
        NaN or inf in a used field rejects the setpoint (PX4 would pass it through).
        """
        frame = int(target.frame)
        mask = int(target.type_mask)
        if frame not in SUPPORTED_FRAMES:
            return None, f"coordinate frame {frame} unsupported"
        nan = math.nan
        body = frame == FRAME_BODY_NED
        groups = []
        for kind, values, bits in (
            ("position", target.position_ned, (IGNORE_PX, IGNORE_PY, IGNORE_PZ)),
            ("velocity", target.velocity_ned, (IGNORE_VX, IGNORE_VY, IGNORE_VZ)),
            ("acceleration", target.acceleration_ned, (IGNORE_AX, IGNORE_AY, IGNORE_AZ)),
        ):
            if body and (kind == "position" or mask & (bits[0] | bits[1] | bits[2])):
                groups.append([nan, nan, nan])  # BODY_NED: no position; all three or nothing
                continue
            picked = []
            for value, bit in zip(values, bits, strict=True):
                if mask & bit:
                    picked.append(nan)
                    continue
                v = float(value)
                if not math.isfinite(v):
                    return None, f"non-finite {kind} field"
                picked.append(v)
            groups.append(picked)
        pos_l, vel_l, acc_l = groups
        yaw = nan if mask & IGNORE_YAW else float(target.yaw_rad)
        yaw_rate = nan if mask & IGNORE_YAW_RATE else float(target.yaw_rate_radps)
        if not (mask & IGNORE_YAW) and not math.isfinite(yaw):
            return None, "non-finite yaw"
        if not (mask & IGNORE_YAW_RATE) and not math.isfinite(yaw_rate):
            return None, "non-finite yaw rate"
        used = [not math.isnan(v) for v in pos_l + vel_l + acc_l]
        if not any(used):
            return None, "invalid: missing position, velocity or acceleration"
        if any(used[6:9]) and mask & FORCE_SET:
            return None, "FORCE is not supported"
        velocity_only = not any(used[0:3]) and all(used[3:6]) and not any(used[6:9])
        pos, vel, acc = np.array(pos_l), np.array(vel_l), np.array(acc_l)
        if frame == FRAME_BODY_NED:
            est = self._estimate
            if est is None:
                return None, "BODY_NED needs an attitude estimate"
            vel = _rotate_xy(vel, est.yaw_rad)
            acc = _rotate_xy(acc, est.yaw_rad)
        return _ResolvedTarget(pos, vel, acc, yaw, yaw_rate, velocity_only), ""


__all__ = [
    "PARAM_SPECS",
    "Autopilot",
    "AutopilotOutput",
    "CommandOutcome",
    "Estimate",
    "ParamSpec",
    "ParamStore",
    "PositionTarget",
    "TrajectorySetpoint",
]
