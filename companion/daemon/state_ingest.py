"""Autopilot telemetry -> the core's VehicleState, pose history and time alignment (pure).

Nothing here reads a clock: every call takes ``local_s`` (the daemon's monotonic clock at
arrival) and the results are on the **vehicle's time base** (PX4's boot time, which stamps
ODOMETRY ``time_usec`` and ATTITUDE / LOCAL_POSITION_NED ``time_boot_ms``), as DESIGN §3.9
requires for judging ages.

- :class:`TimeAlignment`: offset = vehicle time − local time, from the stamps of recent
  messages (drift-tolerant) plus the one-way latency from TIMESYNC round trips.
- :class:`PoseHistory`: a ring buffer of (stamp, position, attitude) for transforming a cloud
  with the pose at its capture stamp; linear interpolation of position, slerp of attitude.
- :class:`StateIngest`: ODOMETRY (preferred) or LOCAL_POSITION_NED + ATTITUDE -> core state
  via ``companion.core.frames`` (NED -> core: x north, y west, z up; body FRD -> FLU), and
  POSITION_TARGET_LOCAL_NED (PX4's own velocity and acceleration setpoints) -> the velocity
  loop's integral (``companion.core.integral_observer``), which every VehicleState carries at
  its stamp (core frame, with the half-width of its interval).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from companion.core import frames
from companion.core.decision import VehicleState
from companion.core.integral_observer import (
    IntegralEstimate,
    IntegralObserver,
    ObserverConfig,
    VelocityPidGains,
)
from companion.core.model import PredictionModel

__all__ = ["PoseHistory", "StateIngest", "TimeAlignment"]

_S = np.diag([1.0, -1.0, -1.0])  # NED <-> core axes (a rotation by pi about x)

# POSITION_TARGET_TYPEMASK bits: ignore vx, vy, vz (bits 3-5), ax, ay, az (6-8); FORCE (9)
# means the acceleration fields are a force, which PX4 never streams: not used then.
_IGNORE_V_BITS = (0x008, 0x010, 0x020)
_IGNORE_A_BITS = (0x040, 0x080, 0x100)
_FORCE_BIT = 0x200
_MAV_FRAME_LOCAL_NED = 1
#: Outside offboard, PX4's flight tasks feed an acceleration forward inside a_sp (Hold's and
#: Position mode's smoothed trajectories), bounded by MPC_ACC_HOR_MAX (5 m/s^2) horizontally
#: and MPC_ACC_UP_MAX (4) / MPC_ACC_DOWN_MAX (3) vertically (PX4 v1.16 defaults). In offboard
#: the trajectory is Backstop's own velocity setpoint, which carries none.
FEEDFORWARD_BOUND_OUTSIDE_OFFBOARD_MPS2 = (5.0, 5.0, 4.0)


class TimeAlignment:
    """Maps the local monotonic clock onto the autopilot's time base, seconds.

    ``vehicle_now(local_s) = local_s + offset_s`` with

        offset_s = max over the last ``stamp_window_s`` of (stamp − arrival) + one-way latency

    The first term follows the vehicle clock even when it runs at another rate than ours (a
    simulator lagging real time, a drifting crystal): it is re-measured with every message.
    It lags the truth by the transport delay of the least-delayed recent message; the second
    term adds that delay back, estimated as half the smallest recent TIMESYNC round trip
    (only replies to our own requests count). Without stamps (no telemetry yet) the TIMESYNC
    offset itself (symmetric-path estimate) is used. Ages measured with it are therefore never
    shorter than the truth by more than the asymmetry of the path.
    """

    def __init__(self, keep_replies: int = 8, stamp_window_s: float = 0.25) -> None:
        self._replies: deque[tuple[float, float]] = deque(maxlen=int(keep_replies))  # rtt, off
        self._stamps: deque[tuple[float, float]] = deque()  # (local_s, stamp - local)
        self._stamp_window_s = float(stamp_window_s)
        self._pending_ns: deque[int] = deque(maxlen=16)
        self.timesync_replies = 0
        self.timesync_rejected = 0
        self.round_trip_s = math.nan

    # TIMESYNC -------------------------------------------------------------------------
    def note_request(self, ts1_ns: int) -> None:
        """Remember a request we sent (only replies to our own requests are used)."""
        self._pending_ns.append(int(ts1_ns))

    def on_timesync_reply(self, tc1_ns: int, ts1_ns: int, local_now_ns: int) -> bool:
        """Use a reply (tc1 = vehicle ns, ts1 = our request's ns); False if not ours/absurd."""
        if int(ts1_ns) not in self._pending_ns or int(tc1_ns) == 0:
            return False
        rtt_ns = int(local_now_ns) - int(ts1_ns)
        if rtt_ns < 0 or rtt_ns > 2_000_000_000:
            self.timesync_rejected += 1
            return False
        offset_ns = int(tc1_ns) - (int(ts1_ns) + int(local_now_ns)) // 2
        self._replies.append((rtt_ns * 1e-9, offset_ns * 1e-9))
        self.timesync_replies += 1
        self.round_trip_s = rtt_ns * 1e-9
        return True

    @property
    def one_way_latency_s(self) -> float:
        """Half the smallest recent TIMESYNC round trip (0 before any reply)."""
        return 0.5 * min(self._replies)[0] if self._replies else 0.0

    @property
    def timesync_offset_s(self) -> float | None:
        return min(self._replies)[1] if self._replies else None

    # message stamps -------------------------------------------------------------------
    def on_stamp(self, stamp_s: float, local_s: float) -> None:
        """A message stamped ``stamp_s`` (vehicle time) arrived at ``local_s``."""
        if not (math.isfinite(stamp_s) and math.isfinite(local_s)):
            return
        self._stamps.append((local_s, stamp_s - local_s))
        # keep the window, but never empty it: with no new message the offset stays put
        while len(self._stamps) > 1 and self._stamps[0][0] < local_s - self._stamp_window_s:
            self._stamps.popleft()

    @property
    def offset_s(self) -> float | None:
        if self._stamps:
            return max(o for _, o in self._stamps) + self.one_way_latency_s
        return self.timesync_offset_s

    @property
    def source(self) -> str:
        if self._stamps:
            return "stamps+timesync" if self._replies else "stamps"
        return "timesync" if self._replies else "none"

    def vehicle_now(self, local_s: float) -> float | None:
        off = self.offset_s
        return None if off is None else float(local_s) + off

    def reset(self) -> None:
        """Forget every estimate (the autopilot rebooted: its time base restarted)."""
        self._replies.clear()
        self._stamps.clear()
        self._pending_ns.clear()


def _quat_normalised(q: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(q))
    if not (math.isfinite(n) and n > 1e-6):
        raise ValueError("quaternion must be finite and non-zero")
    return q / n


def slerp_wxyz(q0: np.ndarray, q1: np.ndarray, f: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions (shortest arc), f in [0, 1]."""
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9995:
        return _quat_normalised(q0 + f * (q1 - q0))
    th = math.acos(min(1.0, d))
    s = math.sin(th)
    return (math.sin((1.0 - f) * th) * q0 + math.sin(f * th) * q1) / s


class PoseHistory:
    """Ring buffer of vehicle poses on the vehicle time base, for clouds at their stamp.

    ``pose_at(stamp_s)`` returns ``(position_core (3,), R_world_from_body (3, 3))`` (core
    frames: world NWU, body FLU), interpolated between the two surrounding poses, or held from
    the nearest end when the stamp lies at most ``max_hold_s`` outside the buffer (a scan
    stamped just after the newest pose, the usual case); otherwise None (the caller rejects
    the cloud: transforming it with a wrong pose would misplace every obstacle).
    """

    def __init__(self, capacity: int = 512, max_hold_s: float = 0.1) -> None:
        self.capacity = int(capacity)
        if self.capacity < 2:
            raise ValueError(f"capacity must be >= 2, got {capacity!r}")
        self.max_hold_s = float(max_hold_s)
        self._t = np.full(self.capacity, -math.inf)
        self._p = np.zeros((self.capacity, 3))
        self._q = np.zeros((self.capacity, 4))
        self._n = 0
        self._head = 0  # next write index

    def __len__(self) -> int:
        return self._n

    def clear(self) -> None:
        self._n = 0
        self._head = 0

    def add(self, stamp_s: float, position_core_m, q_ned_wxyz) -> None:
        """Append a pose; stamps must increase (an older or equal stamp is ignored)."""
        t = float(stamp_s)
        if not math.isfinite(t):
            return
        p = np.asarray(position_core_m, dtype=np.float64)
        q = np.asarray(q_ned_wxyz, dtype=np.float64)
        if p.shape != (3,) or q.shape != (4,) or not (np.all(np.isfinite(p))):
            return
        try:
            q = _quat_normalised(q)
        except ValueError:
            return
        if self._n and t <= self._t[(self._head - 1) % self.capacity]:
            return
        self._t[self._head] = t
        self._p[self._head] = p
        self._q[self._head] = q
        self._head = (self._head + 1) % self.capacity
        self._n = min(self._n + 1, self.capacity)

    def _ordered(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        idx = (np.arange(self._n) + self._head - self._n) % self.capacity
        return self._t[idx], self._p[idx], self._q[idx]

    @property
    def newest_stamp_s(self) -> float:
        return -math.inf if not self._n else float(self._t[(self._head - 1) % self.capacity])

    def export(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of (stamps (n,), positions (n, 3), NED quaternions (n, 4)), oldest first."""
        t, p, q = self._ordered()
        return t.copy(), p.copy(), q.copy()

    @classmethod
    def from_arrays(cls, t, p, q, max_hold_s: float = 0.1) -> PoseHistory:
        """A history holding exactly these poses (as :meth:`export` returns them)."""
        t = np.asarray(t, dtype=np.float64)
        h = cls(capacity=max(2, t.shape[0]), max_hold_s=max_hold_s)
        n = t.shape[0]
        h._t[:n], h._p[:n], h._q[:n] = t, np.asarray(p), np.asarray(q)
        h._n = n
        h._head = n % h.capacity
        return h

    def pose_at(self, stamp_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        t = float(stamp_s)
        if not self._n or not math.isfinite(t):
            return None
        ts, ps, qs = self._ordered()
        if t <= ts[0]:
            if ts[0] - t > self.max_hold_s:
                return None
            return ps[0].copy(), _rotation_core(qs[0])
        if t >= ts[-1]:
            if t - ts[-1] > self.max_hold_s:
                return None
            return ps[-1].copy(), _rotation_core(qs[-1])
        k = int(np.searchsorted(ts, t, side="right"))  # ts[k-1] <= t < ts[k]
        t0, t1 = ts[k - 1], ts[k]
        f = (t - t0) / (t1 - t0)
        p = ps[k - 1] + f * (ps[k] - ps[k - 1])
        return p, _rotation_core(slerp_wxyz(qs[k - 1], qs[k], f))


def _rotation_core(q_ned_wxyz: np.ndarray) -> np.ndarray:
    """Body FLU -> world NWU rotation from a PX4 FRD -> NED quaternion: S R S."""
    return _S @ frames.quaternion_to_rotation_matrix(q_ned_wxyz) @ _S


def observer_for(params) -> IntegralObserver:
    """The integral observer for a model preset: PX4's gains from its ``px4_loop`` (one
    source of PX4's gains), and where the preset flies PX4's loop its tilt limit (a cascade
    preset's tilt is its own fit, not MPC_TILTMAX_AIR: PX4's default then)."""
    config = ObserverConfig()
    if params.loop == "px4":
        config = ObserverConfig(tilt_max_deg=math.degrees(params.gains.max_tilt_rad))
    return IntegralObserver(VelocityPidGains.from_px4_loop(params.px4_loop), config)


class StateIngest:
    """Builds the core's VehicleState from ODOMETRY, or LOCAL_POSITION_NED + ATTITUDE.

    ODOMETRY wins while one arrived within ``odometry_preference_s``; the other pair is the
    fallback (it carries no attitude in the same message: the newest ATTITUDE is used if it
    is within ``attitude_max_skew_s`` of the position stamp). Every accepted sample also goes
    into :attr:`poses` and :attr:`time`. A stamp more than ``reboot_jump_s`` older than the
    newest pose means the autopilot rebooted: poses, time alignment and the integral observer
    start afresh (``time_resets``). The velocity of every accepted sample also feeds
    :attr:`integral` (an :class:`IntegralObserver`), and POSITION_TARGET_LOCAL_NED its
    reconstructions; :attr:`state` carries the integral at its own stamp, refreshed when a
    reconstruction arrives after it. Counters in :attr:`counters` (the observer's in
    ``integral.counters``).
    """

    def __init__(
        self,
        model: PredictionModel,
        *,
        pose_capacity: int = 512,
        odometry_preference_s: float = 0.5,
        attitude_max_skew_s: float = 0.1,
        reboot_jump_s: float = 1.0,
        integral: IntegralObserver | None = None,
    ) -> None:
        self.model = model
        self.integral = integral if integral is not None else observer_for(model.params)
        self.integral_estimate: IntegralEstimate | None = None
        self.reboot_jump_s = float(reboot_jump_s)
        self.poses = PoseHistory(pose_capacity)
        self.time = TimeAlignment()
        self.odometry_preference_s = float(odometry_preference_s)
        self.attitude_max_skew_s = float(attitude_max_skew_s)
        self.state: VehicleState | None = None
        self.yaw_ned_rad: float | None = None
        self.position_ned_m: np.ndarray | None = None
        self.velocity_ned_mps: np.ndarray | None = None
        self._last_odometry_local_s = -math.inf
        self._attitude: tuple[float, np.ndarray, np.ndarray] | None = None  # stamp, q, rates
        self.counters = {
            "odometry": 0,
            "attitude": 0,
            "local_position": 0,
            "state_rejected": 0,
            "time_resets": 0,
            "position_target": 0,
            "position_target_rejected": 0,
        }
        self.last_seen_local_s: dict[str, float] = {}

    # -- messages -----------------------------------------------------------------------
    def on_odometry(self, msg, local_s: float) -> bool:
        """ODOMETRY (frame LOCAL_NED / child BODY_FRD as PX4 sends it)."""
        self.last_seen_local_s["ODOMETRY"] = local_s
        stamp = int(msg.time_usec) * 1e-6
        try:
            q = np.array([float(v) for v in msg.q])
            pos_ned = np.array([float(msg.x), float(msg.y), float(msg.z)])
            vel = np.array([float(msg.vx), float(msg.vy), float(msg.vz)])
            rates = np.array([float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed)])
            body_vel = int(getattr(msg, "child_frame_id", 0)) != 1  # 1 = MAV_FRAME_LOCAL_NED
            q = _quat_normalised(q)
            pos, v, eul, w = frames.ned_kinematics_to_core(pos_ned, vel, q, rates, body_vel)
        except (ValueError, TypeError):
            self.counters["state_rejected"] += 1
            return False
        self.counters["odometry"] += 1
        self._last_odometry_local_s = local_s
        vel_ned = frames.core_to_ned_vector(v)
        self._accept(stamp, local_s, pos, v, eul, w, q, pos_ned, vel_ned)
        return True

    def on_attitude(self, msg, local_s: float) -> bool:
        self.last_seen_local_s["ATTITUDE"] = local_s
        stamp = int(msg.time_boot_ms) * 1e-3
        vals = (msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        if not all(math.isfinite(float(v)) for v in vals):
            self.counters["state_rejected"] += 1
            return False
        self.counters["attitude"] += 1
        q = frames.ned_euler_to_quaternion(float(msg.roll), float(msg.pitch), float(msg.yaw))
        rates = np.array([float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed)])
        self._attitude = (stamp, np.asarray(q, dtype=np.float64), rates)
        return True

    def on_local_position(self, msg, local_s: float) -> bool:
        self.last_seen_local_s["LOCAL_POSITION_NED"] = local_s
        if local_s - self._last_odometry_local_s <= self.odometry_preference_s:
            return False  # ODOMETRY is flowing: it is the better source
        stamp = int(msg.time_boot_ms) * 1e-3
        att = self._attitude
        if att is None or abs(att[0] - stamp) > self.attitude_max_skew_s:
            return False
        try:
            pos_ned = np.array([float(msg.x), float(msg.y), float(msg.z)])
            vel_ned = np.array([float(msg.vx), float(msg.vy), float(msg.vz)])
            pos, v, eul, w = frames.ned_kinematics_to_core(pos_ned, vel_ned, att[1], att[2])
        except (ValueError, TypeError):
            self.counters["state_rejected"] += 1
            return False
        self.counters["local_position"] += 1
        self._accept(stamp, local_s, pos, v, eul, w, att[1], pos_ned, vel_ned)
        return True

    def on_position_target(
        self, msg, local_s: float, *, feedforward_bound_mps2=FEEDFORWARD_BOUND_OUTSIDE_OFFBOARD_MPS2
    ) -> bool:
        """PX4's POSITION_TARGET_LOCAL_NED (its velocity setpoint and the velocity PID's output,
        LOCAL_NED): one reconstruction of the velocity integral. ``feedforward_bound_mps2``
        bounds the acceleration feed-forward inside it (0 in offboard, where the trajectory is
        Backstop's velocity setpoint; the default is PX4's limits for its other modes)."""
        self.last_seen_local_s["POSITION_TARGET_LOCAL_NED"] = local_s
        try:
            if int(msg.coordinate_frame) != _MAV_FRAME_LOCAL_NED:
                raise ValueError("not LOCAL_NED")
            mask = int(msg.type_mask)
            stamp = int(msg.time_boot_ms) * 1e-3
            vel = [float(msg.vx), float(msg.vy), float(msg.vz)]
            acc = [float(msg.afx), float(msg.afy), float(msg.afz)]
        except (ValueError, TypeError, AttributeError):
            self.counters["position_target_rejected"] += 1
            return False
        vel = [math.nan if mask & bit else x for x, bit in zip(vel, _IGNORE_V_BITS, strict=True)]
        acc = [
            math.nan if mask & (bit | _FORCE_BIT) else x
            for x, bit in zip(acc, _IGNORE_A_BITS, strict=True)
        ]
        if not self.integral.on_target(stamp, vel, acc, feedforward_bound_mps2):
            self.counters["position_target_rejected"] += 1
            return False
        self.counters["position_target"] += 1
        if self.state is not None:  # a reconstruction may have landed: refresh the state's
            self.state = self._with_integral(self.state.stamp_s, self.state.x)
        return True

    def on_sent(
        self, stamp_s: float, velocity_ned_mps=None, hold_position_ned_m=None, *, flown: bool
    ) -> bool:
        """What the daemon sent PX4 at ``stamp_s`` (vehicle time): a velocity setpoint or a
        hold (NED), ``flown`` while PX4 is in offboard; the observer dead-reckons the integral
        with it. The state is refreshed at its own stamp."""
        ok = self.integral.on_sent(stamp_s, velocity_ned_mps, hold_position_ned_m, flown)
        if ok and self.state is not None:
            self.state = self._with_integral(self.state.stamp_s, self.state.x)
        return ok

    def _with_integral(self, stamp: float, x: np.ndarray) -> VehicleState:
        est = self.integral.estimate(stamp)
        self.integral_estimate = est
        if not est.known:
            return VehicleState(stamp, x)
        return VehicleState(
            stamp, x, est.center_core_mps2, est.bound_mps2, est.half_width_core_mps2
        )

    def _accept(self, stamp, local_s, pos, v, eul, w, q, pos_ned, vel_ned) -> None:
        if self.poses.newest_stamp_s - stamp > self.reboot_jump_s:
            # The autopilot's clock went back: it rebooted. Old poses and offsets are void,
            # and so is PX4's integral (it restarts at zero).
            self.poses.clear()
            self.time.reset()
            self.integral.reset()
            self.counters["time_resets"] += 1
        try:
            x = self.model.state_from_kinematics(pos, v, eul, w)
        except ValueError:
            self.counters["state_rejected"] += 1
            return
        self.integral.on_velocity(stamp, vel_ned, pos_ned)
        self.state = self._with_integral(stamp, x)
        self.yaw_ned_rad = -float(eul[2])
        self.position_ned_m = np.asarray(pos_ned, dtype=np.float64)
        self.velocity_ned_mps = np.asarray(vel_ned, dtype=np.float64)
        self.poses.add(stamp, pos, q)
        self.time.on_stamp(stamp, local_s)

    def state_age_s(self, vehicle_now_s: float | None) -> float:
        if self.state is None or vehicle_now_s is None:
            return math.inf
        return float(vehicle_now_s) - self.state.stamp_s
