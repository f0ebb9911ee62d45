"""``backstop run``: the daemon's one composition root (DESIGN §1, §2, §4, §5).

It owns the clock (``time.monotonic``), the sockets, the threads, the signals and the
watchdog, and wires the sans-I/O parts together:

- **main thread**: a ``select`` loop over the autopilot link and the planner endpoints,
  reading at most ``_RECEIVE_BATCH`` datagrams from a link per pass. Every frame is first
  admitted by :mod:`router` (frames claiming a pinned id on the wrong link and looped copies
  are dropped, counted; the sender's route is learned). Autopilot traffic feeds
  :mod:`state_ingest` (ODOMETRY / ATTITUDE / LOCAL_POSITION_NED, and
  POSITION_TARGET_LOCAL_NED for PX4's velocity-loop integral, from the autopilot's own id;
  TIMESYNC) and is forwarded to the planners by :mod:`router`; planner traffic is forwarded
  to the autopilot, except setpoints, which become v_des (:mod:`command_ingest`). The
  control step runs at the setpoint rate (default 50 Hz) **and** at once when a planner
  setpoint arrives (lowest latency; the next periodic step comes one period later, so no
  period is ever longer than ``1 / setpoint_rate_hz``). Each step: ``SafetyFilter.step`` ->
  SET_POSITION_TARGET_LOCAL_NED velocity (core -> NED) to PX4; a step slower than
  ``watchdog.step_deadline_ms`` is replaced by the backup (zero velocity) and counted.
- **cloud thread**: PointCloud2 bytes from Zenoh -> :mod:`cloud_ingest` (in the cloud worker
  process, ``_CloudProcess``, at ``service.cloud_worker_nice``) -> a new ``CloudSnapshot``
  swapped in atomically (the newest scan only: older queued scans are superseded, counted).
- **Zenoh threads** only queue payloads.

Scheduling (measured with the setpoint benchmark, ``sitl_shim.harness.bench_latency``): the
main thread can run SCHED_FIFO (``service.realtime_priority``; the other threads and the
worker never do); the objects made during start-up are frozen out of garbage collection;
a gap of more than 1.5 periods between two setpoints is counted (``late_periods``).

Housekeeping in the main loop, right after a step: HEARTBEAT (1 Hz, type 18, autopilot 8,
component 191) to the autopilot and the planners, with the router's upkeep (expired routes
pruned, its reports sent as STATUSTEXT); MAV_CMD_SET_MESSAGE_INTERVAL for the state
messages until each is seen at >= 80 % of ``autopilot.state_rate_hz`` (re-asked every 2 s
otherwise: a planner may lower a rate; PX4 sends POSITION_TARGET_LOCAL_NED only while its
position controller runs, so that one is re-asked while disarmed); TIMESYNC requests; status
(STATUSTEXT events, NAMED_VALUE_FLOAT, OBSTACLE_DISTANCE to the planners, JSON on Zenoh);
systemd READY (after ``SafetyFilter.warm_up``), WATCHDOG and STATUS (no-ops outside
systemd); the decision log when ``log.decision_log`` is set.

SIGINT / SIGTERM stop the loop; the links and the Zenoh session are closed; exit code 0.
If the daemon dies, PX4 sees the setpoint stream stop and runs its offboard-loss failsafe
(COM_OF_LOSS_T); a restart (systemd ``Restart=on-failure``) resumes the stream.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import logging
import math
import os
import queue
import select
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion import decision_log
from companion.codecs import mavlink_codec as mc
from companion.codecs.pointcloud2 import peek_stamp_s
from companion.codecs.twist import TwistDecodeError, decode_twist
from companion.config import ConfigError, DaemonConfig, load_config
from companion.core import params as core_params
from companion.core.decision import Decision, Reason
from companion.core.model import PredictionModel
from companion.core.observed_space import ObservedViews
from companion.core.safety_filter import SafetyFilter
from companion.daemon.cloud_ingest import CloudIngest, stamp_to_vehicle
from companion.daemon.command_ingest import CommandIngest
from companion.daemon.links import Link, open_link
from companion.daemon.router import Router, message_target
from companion.daemon.state_ingest import StateIngest
from companion.daemon.status import SEV_WARNING, StatusEvent, StatusReporter, percentiles_ms
from companion.service import systemd

__all__ = ["Runtime", "run_main"]

log = logging.getLogger("backstop")

AUTOPILOT = "autopilot"
STATE_MESSAGES = {
    "ODOMETRY": mavlink.MAVLINK_MSG_ID_ODOMETRY,
    "ATTITUDE": mavlink.MAVLINK_MSG_ID_ATTITUDE,
    "LOCAL_POSITION_NED": mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    # PX4's own velocity setpoint and velocity-PID output: its integral, at the state rate
    # (the shim streams it at 10 Hz on an onboard link unless asked; the interval at 10 Hz is
    # several times wider between samples than at 50 Hz)
    "POSITION_TARGET_LOCAL_NED": mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
}
_PX4_MAIN_MODE_OFFBOARD = 6  # PX4 custom_mode: main mode in bits 16-23
_UNFILTERED_SETPOINTS = {
    "SET_POSITION_TARGET_GLOBAL_INT",
    "SET_ATTITUDE_TARGET",
    "SET_ACTUATOR_CONTROL_TARGET",
}
_RATE_CHECK_S = 2.0
#: datagrams (stream chunks) read from one link per pass of the loop: a few milliseconds of
#: handling at most, against a 4-20 ms setpoint period
_RECEIVE_BATCH = 16


class _RateMeter:
    """Messages per second over the last ``window_s`` (monotonic arrival times).

    A deque trimmed from the front: constant work per message however fast they come (a
    list rebuilt on each one cost O(rate) per message, quadratic under a flood)."""

    def __init__(self, window_s: float = 1.0) -> None:
        self.window_s = window_s
        self._t: deque[float] = deque()

    def note(self, t: float) -> None:
        self._t.append(t)
        cut = t - self.window_s
        while self._t[0] < cut:
            self._t.popleft()

    def rate(self, now: float) -> float:
        return sum(1 for x in self._t if x >= now - self.window_s) / self.window_s


class Runtime:
    """The daemon. ``start()`` opens everything and warms up, ``run()`` loops until ``stop()``."""

    def __init__(self, config: DaemonConfig, *, cloud_process: bool = False) -> None:
        self.cfg = config
        self._cloud_process = bool(cloud_process)
        preset = config.filter.model_preset or core_params.DEFAULT_PRESET
        self.preset = preset
        self.model_params = core_params.get_preset(preset)
        self.filter = SafetyFilter(config.filter, self.model_params)
        self.model = PredictionModel(self.model_params)
        self.state = StateIngest(self.model)
        self.state_lock = threading.Lock()
        self.commands = CommandIngest(
            config.planner,
            config.pilot,
            config.command_timeout_s,
            twist_convention=config.zenoh.cmd_vel_convention,
        )
        self.clouds = CloudIngest(config.cloud)
        self.status = StatusReporter(self.filter.vehicle_radius_m)
        self.period_s = config.planner.setpoint_period_s
        self.deadline_s = config.step_deadline_s
        ap = config.autopilot
        self.router = Router(
            ap.source_system,
            ap.source_component,
            [AUTOPILOT],
            route_max_age_s=config.router.route_max_age_s,
            duplicate_window_s=config.router.duplicate_window_s,
        )
        self.links: dict[str, Link] = {}
        self.codecs: dict[str, mc.MavlinkCodec] = {}
        self.zenoh = None
        self._stop = threading.Event()
        self._cloud_queue: queue.Queue = queue.Queue(maxsize=1)
        self._cloud_thread: threading.Thread | None = None
        self._snapshot = None  # CloudSnapshot, swapped by the cloud thread
        self._snapshot_id = 0
        self._obstacle_msg = None
        self._twists: queue.Queue = queue.Queue(maxsize=16)
        self.counters = {
            "deadline_missed": 0,
            "send_errors": 0,
            "clouds_superseded": 0,
            "twists_dropped": 0,
            "cloud_errors": 0,
            "steps": 0,
            "setpoints_sent": 0,
            "holds_sent": 0,
            "immediate_steps": 0,
            "handler_errors": 0,
            "cloud_pose_waits": 0,
            "cloud_pose_held": 0,
            "late_periods": 0,
            "realtime_refused": 0,
            "state_other_sender": 0,
        }
        self._t0 = time.monotonic()
        self._ready = False
        self._autopilot_heartbeat_s = -math.inf
        self._autopilot_mode = 0
        self.cloud_s: deque = deque(maxlen=200)
        self._rates = {name: _RateMeter() for name in STATE_MESSAGES}
        self._next = {"heartbeat": 0.0, "interval": 0.0, "timesync": 0.0, "status": 0.0}
        self._next["named"] = 0.0
        self._next["watchdog"] = 0.0
        self._next["signing"] = 0.0
        self._pending_arrival_s: float | None = None
        self._statustext_id = 0
        self._last_send_s: float | None = None
        self._systemd = systemd
        self._watchdog_s = None
        self._decision_log = None
        self._event_lock = threading.Lock()
        self._pending_events: list[StatusEvent] = []
        self._event_keys: set[str] = set()

    # ------------------------------------------------------------------ set-up
    def start(self) -> None:
        cfg = self.cfg
        ap = cfg.autopilot
        sec = cfg.security
        ap_key = cfg.signing_key("autopilot")
        pl_key = cfg.signing_key("planner")
        self.links[AUTOPILOT] = open_link(ap.url, name=AUTOPILOT, baud=ap.baud)
        self.codecs[AUTOPILOT] = mc.MavlinkCodec(
            ap.source_system,
            ap.source_component,
            ap_key,
            sec.autopilot_allow_unsigned,
            datagram=self.links[AUTOPILOT].datagram,
        )
        for i, url in enumerate(cfg.planner.endpoints):
            name = f"planner{i}"
            self.links[name] = open_link(url, name=name)
            self.codecs[name] = mc.MavlinkCodec(
                ap.source_system,
                ap.source_component,
                pl_key,
                sec.planner_allow_unsigned,
                datagram=self.links[name].datagram,
            )
            self.router.add_endpoint(name)
        self._pin_system_ids()
        for codec in self.codecs.values():
            if codec.signing:
                codec.set_signing_time(time.time())
        self._open_zenoh()
        self._open_decision_log()
        # Kernels compiled (or loaded from the cache) before anything is reported ready.
        self.filter.warm_up()
        if self._cloud_process:
            # (warms its kernels before answering)
            self.clouds = _CloudProcess(self.cfg.cloud, nice=self.cfg.service.cloud_worker_nice)
        else:
            self._warm_up_cloud_path()
        self._cloud_thread = threading.Thread(target=self._cloud_loop, name="cloud", daemon=True)
        self._cloud_thread.start()
        # What exists now (modules, numba dispatchers, Zenoh, the warm-up's leftovers: ~120k
        # objects) lives as long as the daemon. A full collection scanned it all in 25-40 ms,
        # a missed setpoint period whenever one came; frozen, collections see only newer objects.
        gc.collect()
        gc.freeze()
        self._ready = True
        self._notify("notify_ready")
        if self._systemd is not None:
            with contextlib.suppress(Exception):
                self._watchdog_s = self._systemd.watchdog_interval_s()
        log.info("ready: %s", "; ".join(cfg.summary()))

    def _pin_system_ids(self) -> None:
        """``autopilot.system_ids`` may only be claimed on the autopilot link,
        ``planner.allowed_system_ids`` only on the planner endpoints (DESIGN §4)."""
        planners = [name for name in self.router.endpoints if name != AUTOPILOT]
        for system in self.cfg.autopilot.system_ids:
            self.router.pin(system, [AUTOPILOT])
        for system in self.cfg.planner.allowed_system_ids:
            self.router.pin(system, planners)

    def _warm_up_cloud_path(self) -> None:
        """Compile (or load) the cloud memory and index kernels before the first scan, so a
        first-scan compile never stalls the control loop."""
        from companion.core import spatial_index
        from companion.core.cloud_memory import CloudMemory

        spatial_index.warm_up()
        c = self.cfg.cloud
        mem = CloudMemory(c.voxel_m, c.memory_max_age_s, c.memory_max_points, c.crop_radius_m)
        rng = np.random.default_rng(0)
        pts = rng.uniform(-10.0, 10.0, (2000, 3))
        for k in range(2):
            mem.insert(pts + 0.01 * k, float(k), np.zeros(3))
            points, _, _ = mem.snapshot(float(k), np.zeros(3), c.crop_radius_m)
            spatial_index.PointIndex.build(points)
        mc.obstacle_distance(pts, 0, convention="flu")

    def _open_zenoh(self) -> None:
        try:
            from companion.daemon.zenoh_adapter import ZenohAdapter

            self.zenoh = ZenohAdapter(self.cfg.zenoh, self._on_cloud_bytes, self._on_twist_bytes)
            log.info("zenoh: cloud %s, cmd_vel %s", self.zenoh.cloud_key, self.zenoh.cmd_vel_key)
        except Exception as exc:  # no Zenoh = no cloud = the backup (fails closed)
            log.error("zenoh session failed (%s): no point clouds, holding", exc)
            self.zenoh = None

    def _open_decision_log(self) -> None:
        path = self.cfg.log.decision_log
        if not path:
            return
        try:
            self._decision_log = decision_log.DecisionLogWriter(
                path, rotate_bytes=self.cfg.log.rotate_bytes, keep=self.cfg.log.rotate_keep
            )
            self._decision_log.write_header(
                self.cfg.filter, self.preset, {"config": self.cfg.source}
            )
        except Exception as exc:
            log.error("decision log %s failed: %s", path, exc)
            self._decision_log = None

    def _notify(self, fn: str, *args) -> None:
        if self._systemd is None:
            return
        with contextlib.suppress(Exception):
            getattr(self._systemd, fn)(*args)

    # ------------------------------------------------------------------ clock
    def local_s(self) -> float:
        return time.monotonic()

    def vehicle_now(self, local_s: float) -> float | None:
        return self.state.time.vehicle_now(local_s)

    def _boot_ms(self, local_s: float) -> int:
        return int((local_s - self._t0) * 1000.0)

    # ------------------------------------------------------------------ Zenoh callbacks
    def _on_cloud_bytes(self, data: bytes) -> None:
        try:
            self._cloud_queue.put_nowait(data)
        except queue.Full:
            with contextlib.suppress(queue.Empty):
                self._cloud_queue.get_nowait()
                self.counters["clouds_superseded"] += 1
            with contextlib.suppress(queue.Full):
                self._cloud_queue.put_nowait(data)

    def _on_twist_bytes(self, data: bytes) -> None:
        try:
            self._twists.put_nowait((time.monotonic(), data))
        except queue.Full:
            self.counters["twists_dropped"] += 1

    # ------------------------------------------------------------------ cloud thread
    def _cloud_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._cloud_queue.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self._ingest_cloud(data)
            except Exception as exc:  # never let one scan kill the thread
                self.counters["cloud_errors"] += 1
                log.exception("cloud ingest failed: %s", exc)

    def _wall_minus_vehicle(self, local_s: float) -> float | None:
        v = self.vehicle_now(local_s)
        return None if v is None else time.time() - v

    def _wait_for_pose(self, data: bytes, poses: _LockedPoses) -> None:
        """Hold a scan until a pose stamped at or after its stamp has arrived, for at most
        ``cloud.pose_wait_s``. A scan usually arrives before the state message that brackets
        it; transformed with the newest (older) attitude instead, a pitching vehicle's floor
        and ceiling land tilted by pitch rate x age (found in the corridor e2e run: +-0.3 m
        at 6 m, read by the performance filter as ramps ahead)."""
        budget_s = self.cfg.cloud.pose_wait_s
        raw = peek_stamp_s(data)
        if budget_s <= 0.0 or raw is None:
            return  # an unreadable stamp: the ingest rejects and counts it
        stamp = stamp_to_vehicle(raw, self._wall_minus_vehicle(self.local_s()))
        if stamp is None or poses.newest_stamp_s() >= stamp:
            return
        self.counters["cloud_pose_waits"] += 1
        end = time.monotonic() + budget_s
        while poses.newest_stamp_s() < stamp:
            if time.monotonic() >= end or self._stop.is_set():
                self.counters["cloud_pose_held"] += 1  # the ingest holds the newest pose
                return
            time.sleep(0.002)

    def _ingest_cloud(self, data: bytes) -> None:
        poses = _LockedPoses(self.state, self.state_lock)
        self._wait_for_pose(data, poses)
        local = self.local_s()
        t0 = time.perf_counter()
        vnow = self.vehicle_now(local)
        res = self.clouds.ingest(data, poses, vnow, self._wall_minus_vehicle(local))
        if not res.accepted:
            self._queue_event(
                StatusEvent(4, f"Backstop: cloud rejected ({res.reason})"), res.reason
            )
            return
        snap = self.clouds.snapshot
        self.filter.prepare_cloud(snap)  # (its O(M) part here, not in the control loop)
        self._snapshot_id += 1
        if self._decision_log is not None and self.cfg.log.decision_log_clouds:
            self._decision_log.write_cloud(self._snapshot_id, snap.stamp_s, snap.index, snap.views)
        self._snapshot = (self._snapshot_id, snap)
        if isinstance(self.clouds, _CloudProcess):
            self._obstacle_msg = self.clouds.obstacle_msg  # the worker built it
        else:
            self._obstacle_msg = self._obstacle_distance(poses, res.stamp_s)
        self.cloud_s.append(time.perf_counter() - t0)

    def _obstacle_distance(self, poses, stamp_s: float):
        return obstacle_message(self.clouds.snapshot_points, poses.pose_at(stamp_s), stamp_s)

    def _queue_event(self, event: StatusEvent, key: str | None = None) -> None:
        """STATUSTEXT from another thread (once per key), sent by the main loop."""
        with self._event_lock:
            if key is not None:
                if key in self._event_keys:
                    return
                self._event_keys.add(key)
            self._pending_events.append(event)

    # ------------------------------------------------------------------ MAVLink in
    def _handle(self, name: str, data: bytes, local: float) -> None:
        codec = self.codecs[name]
        for msg, raw in codec.feed_raw(data):
            try:
                if not self.router.admit(
                    name, msg.get_srcSystem(), msg.get_srcComponent(), raw, local
                ):
                    continue  # a pinned id on the wrong link, or a looped copy: counted
                if name == AUTOPILOT:
                    self._from_autopilot(msg, raw, local)
                else:
                    self._from_planner(name, msg, raw, local)
            except Exception as exc:  # one odd message never stops the loop
                self.counters["handler_errors"] += 1
                log.debug("message %s from %s failed: %s", msg.get_type(), name, exc)

    def _forward(self, source: str, msg, raw: bytes, local: float) -> None:
        ts, tc = message_target(msg)
        for dest in self.router.destinations(source, ts, tc, local):
            if self.links[dest].connected and not self.links[dest].send(raw):
                self.counters["send_errors"] += 1

    def _from_autopilot(self, msg, raw: bytes, local: float) -> None:
        kind = msg.get_type()
        ap = self.cfg.autopilot
        # The vehicle's state comes from the autopilot's own id only: PX4 forwards other
        # systems' traffic onto this link too (a vision system's ODOMETRY, a GCS's frames).
        own = (msg.get_srcSystem(), msg.get_srcComponent()) == (
            ap.target_system,
            ap.target_component,
        )
        if kind in STATE_MESSAGES and not own:
            self.counters["state_other_sender"] += 1
        elif kind == "HEARTBEAT" and own:
            self._autopilot_heartbeat_s = local
            self._autopilot_mode = int(msg.custom_mode)
        elif kind in STATE_MESSAGES:
            self._rates[kind].note(local)
            with self.state_lock:
                if kind == "ODOMETRY":
                    self.state.on_odometry(msg, local)
                elif kind == "ATTITUDE":
                    self.state.on_attitude(msg, local)
                elif kind == "POSITION_TARGET_LOCAL_NED":
                    self._on_position_target(msg, local)
                else:
                    self.state.on_local_position(msg, local)
        elif (
            kind == "TIMESYNC"
            and int(msg.tc1) != 0
            and self.state.time.on_timesync_reply(int(msg.tc1), int(msg.ts1), time.monotonic_ns())
        ):
            return  # the answer to our own request: not for the planners
        self._forward(AUTOPILOT, msg, raw, local)

    def _autopilot_offboard(self, local: float) -> bool:
        """PX4 reports offboard in a HEARTBEAT within ``autopilot.link_timeout_s``."""
        fresh = local - self._autopilot_heartbeat_s < self.cfg.autopilot.link_timeout_s
        return fresh and (self._autopilot_mode >> 16) & 0xFF == _PX4_MAIN_MODE_OFFBOARD

    def _on_position_target(self, msg, local: float) -> None:
        """In offboard PX4 flies Backstop's velocity setpoints: no acceleration feed-forward
        inside its acceleration setpoint; otherwise its flight task's may be there."""
        if self._autopilot_offboard(local):
            self.state.on_position_target(msg, local, feedforward_bound_mps2=0.0)
        else:
            self.state.on_position_target(msg, local)

    def _from_planner(self, name: str, msg, raw: bytes, local: float) -> None:
        kind = msg.get_type()
        src = msg.get_srcSystem()
        vnow = self.vehicle_now(local)
        t = vnow if vnow is not None else local
        yaw = self.state.yaw_ned_rad
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            out = self.commands.on_setpoint(msg, src, t, yaw)
            self._event_text(out.statustext, 4)
            if out.accepted:
                self._pending_arrival_s = local
            return
        if kind in _UNFILTERED_SETPOINTS:
            out = self.commands.on_other_setpoint_message(kind, src)
            self._event_text(out.statustext, 4)
            return
        if kind == "MANUAL_CONTROL" and self.cfg.pilot.manual_control:
            out = self.commands.on_manual_control(msg, src, t, yaw)
            self._event_text(out.statustext, 4)
            if out.accepted:
                self._pending_arrival_s = local
            return
        self._forward(name, msg, raw, local)

    def _event_text(self, text: str | None, severity: int) -> None:
        if text:
            self._send_statustext(StatusEvent(severity, text))

    # ------------------------------------------------------------------ MAVLink out
    def _send(self, dest: str, msg) -> None:
        if not self.links[dest].connected:
            return  # a udpin endpoint nobody has talked to yet: nowhere to send
        try:
            data = self.codecs[dest].encode(msg)
        except Exception:
            self.counters["send_errors"] += 1
            return
        if not self.links[dest].send(data):
            self.counters["send_errors"] += 1

    def _to_planners(self, msg) -> None:
        for name in self.links:
            if name != AUTOPILOT:
                self._send(name, msg)

    def _send_statustext(self, event: StatusEvent) -> None:
        log.info("%s", event.text)
        # A fresh chunk id per text, so a receiver never merges the chunks of two long texts.
        self._statustext_id = self._statustext_id % 65535 + 1
        for m in mc.statustext(event.text, event.severity, chunk_id=self._statustext_id):
            self._to_planners(m)
            self._send(AUTOPILOT, m)

    # ------------------------------------------------------------------ the step
    def control_step(self, local: float) -> Decision:
        vnow = self.vehicle_now(local)
        now = vnow if vnow is not None else local
        with self.state_lock:
            vstate = self.state.state
            pos_ned = self.state.position_ned_m
        command = self.commands.command(now, pos_ned)
        snap = self._snapshot
        cloud_id, cloud = (None, None) if snap is None else snap
        if not self._autopilot_offboard(local):
            # PX4 flies its own mode (take-off, hold, land): nothing Backstop sent is in
            # force, so no in-flight command and no hold under way carry over (a hold of
            # where the vehicle was during its take-off would pull it back down once offboard
            # starts; measured through processes).
            self.filter.reset()
        t0 = time.perf_counter()
        decision = self.filter.step(vstate if vnow is not None else None, cloud, command, now)
        step_s = time.perf_counter() - t0
        self.status.step_s.append(step_s)
        self.counters["steps"] += 1
        if step_s > self.deadline_s:
            self.counters["deadline_missed"] += 1
            decision = self.filter.backup_decision(now, Reason.DEADLINE_MISSED, decision.v_des)
        if self._decision_log is not None:
            self._decision_log.write_step(now, vstate, command, cloud_id, decision)
        ap = self.cfg.autopilot
        if decision.hold_position_m is not None:
            hp = decision.hold_position_m  # core frame (z-up, y west) -> NED
            hold_ned = (float(hp[0]), -float(hp[1]), -float(hp[2]))
            v = decision.v_safe  # the hold's feed-forward (a moving hold) where non-zero
            ff = (float(v[0]), -float(v[1]), -float(v[2])) if np.any(v != 0.0) else None
            sp = mc.position_setpoint(
                self._boot_ms(local), ap.target_system, ap.target_component, hold_ned, 0.0, ff
            )
            self.counters["holds_sent"] += 1
            # the observer dead-reckons a hold without feed-forward; a moving hold is told as
            # unknown, which widens its interval as for a setpoint it cannot see
            sent = (None, hold_ned) if ff is None else (None, None)
        else:
            v = decision.v_safe
            vel_ned = (float(v[0]), -float(v[1]), -float(v[2]))
            sp = mc.velocity_setpoint(
                self._boot_ms(local),
                ap.target_system,
                ap.target_component,
                vel_ned,
                -float(decision.yaw_rate_safe),
            )
            sent = (vel_ned, None)
        self._send(AUTOPILOT, sp)
        self._note_sent(time.monotonic())
        if vnow is not None and self.links[AUTOPILOT].connected:
            # what PX4 flies while in offboard: the integral observer dead-reckons with it
            with self.state_lock:
                self.state.on_sent(vnow, *sent, flown=self._autopilot_offboard(local))
        if self._pending_arrival_s is not None:
            self.status.latency_s.append(time.monotonic() - self._pending_arrival_s)
            self._pending_arrival_s = None
        for event in self.status.on_decision(decision, local):
            self._send_statustext(event)
        return decision

    def _note_sent(self, sent_s: float) -> None:
        """Count the setpoint and a period missed before it (a gap > 1.5 periods)."""
        self.counters["setpoints_sent"] += 1
        if self._last_send_s is not None and sent_s - self._last_send_s > 1.5 * self.period_s:
            self.counters["late_periods"] += 1
        self._last_send_s = sent_s

    # ------------------------------------------------------------------ housekeeping
    def _housekeeping(self, local: float) -> None:
        ap = self.cfg.autopilot
        nx = self._next
        if local >= nx["heartbeat"]:
            nx["heartbeat"] = local + 1.0 / ap.heartbeat_hz
            hb = mc.heartbeat()
            self._send(AUTOPILOT, hb)
            self._to_planners(hb)
            self.router.prune(local)
            for text in self.router.take_notices():
                self._send_statustext(StatusEvent(SEV_WARNING, text))
        if local >= nx["interval"]:
            nx["interval"] = local + _RATE_CHECK_S
            for name, msg_id in STATE_MESSAGES.items():
                if self._rates[name].rate(local) < 0.8 * ap.state_rate_hz:
                    self._send(
                        AUTOPILOT,
                        mc.set_message_interval(
                            ap.target_system, ap.target_component, msg_id, ap.state_rate_hz
                        ),
                    )
        if ap.timesync_hz > 0.0 and local >= nx["timesync"]:
            nx["timesync"] = local + 1.0 / ap.timesync_hz
            ts1 = time.monotonic_ns()
            self.state.time.note_request(ts1)
            self._send(AUTOPILOT, mc.timesync(0, ts1))
        if local >= nx["signing"]:
            nx["signing"] = local + 1.0
            for codec in self.codecs.values():
                if codec.signing:
                    with contextlib.suppress(ValueError):
                        codec.set_signing_time(time.time())
        with self._event_lock:
            events, self._pending_events = self._pending_events, []
        for ev in events:
            self._send_statustext(ev)
        if local >= nx["named"]:
            nx["named"] = local + 0.1
            d = self.status.decision
            if d is not None:
                ms = self._boot_ms(local)
                for key, value in self.status.named_values(d):
                    self._to_planners(mc.named_value_float(ms, key, value))
            obstacle = self._obstacle_msg
            if obstacle is not None:
                self._to_planners(obstacle)
                self._obstacle_msg = None
        if local >= nx["status"]:
            nx["status"] = max(nx["status"] + 1.0 / self.cfg.zenoh.status_hz, local)
            doc = self.status_document(local)
            if self.zenoh is not None:
                try:
                    self.zenoh.publish_status(doc)
                except Exception:
                    self.counters["send_errors"] += 1
        if local >= nx["watchdog"]:
            nx["watchdog"] = local + (0.5 * self._watchdog_s if self._watchdog_s else 1.0)
            healthy = self._cloud_thread is not None and self._cloud_thread.is_alive()
            if healthy:
                self._notify("notify_watchdog")
            d = self.status.decision
            self._notify(
                "notify_status",
                f"{d.reason.value if d else 'starting'}; sent {self.counters['setpoints_sent']}",
            )
            if self._decision_log is not None:
                self._decision_log.flush()

    def status_document(self, local: float) -> dict:
        vnow = self.vehicle_now(local)
        with self.state_lock:
            st = self.state.state
            vel = self.state.velocity_ned_mps
            pos = self.state.position_ned_m
            integral = self.state.integral_estimate
            integral_counters = dict(self.state.integral.counters)
        cmd_age = self.commands.age_s(vnow) if vnow is not None else math.inf
        snap = self._snapshot
        cloud_age = (
            vnow - self.clouds.last_observation_s
            if vnow is not None and math.isfinite(self.clouds.last_observation_s)
            else None
        )
        mav_stats = {name: dict(c.stats) for name, c in self.codecs.items()}
        tm = self.state.time
        ap_timeout_s = self.cfg.autopilot.link_timeout_s
        cmd_counters = {
            **self.commands.counters,
            "dropped_kinds": dict(self.commands.dropped_kinds),
        }
        return self.status.document(
            wall_time_s=round(time.time(), 3),
            uptime_s=round(local - self._t0, 3),
            ready=self._ready,
            speed_actual_mps=None if vel is None else round(float(np.linalg.norm(vel)), 3),
            position_ned_m=None if pos is None else [round(float(x), 3) for x in pos],
            command_source=self.commands.source_at(vnow),
            command_age_s=round(cmd_age, 3) if math.isfinite(cmd_age) else None,
            state_age_s=None if st is None or vnow is None else round(vnow - st.stamp_s, 4),
            cloud_age_s=None if cloud_age is None else round(cloud_age, 4),
            cloud_points=0 if snap is None else len(snap[1].index),
            velocity_integral=_integral_status(integral),
            autopilot={
                "connected": local - self._autopilot_heartbeat_s < ap_timeout_s,
                "heartbeat_age_s": None
                if not math.isfinite(self._autopilot_heartbeat_s)
                else round(local - self._autopilot_heartbeat_s, 3),
                "custom_mode": self._autopilot_mode,
                "time_source": tm.source,
                "timesync_offset_s": None if tm.offset_s is None else round(tm.offset_s, 6),
                "round_trip_ms": None
                if not math.isfinite(tm.round_trip_s)
                else round(tm.round_trip_s * 1e3, 3),
            },
            setpoints_sent=self.counters["setpoints_sent"],
            cloud_ms=percentiles_ms(self.cloud_s),
            counters={
                "cloud": dict(self.clouds.counters),
                "command": cmd_counters,
                "mavlink": mav_stats,
                "state": dict(self.state.counters),
                "integral": integral_counters,
                "daemon": {
                    **self.counters,
                    "interventions": self.status.interventions,
                    "faults": self.status.fault_counts(),
                },
                "router": {
                    **self.router.counters,
                    "route_ids": self.router.route_ids,
                    "ids_reported": self.router.reported_several,
                },
            },
        )

    # ------------------------------------------------------------------ loop
    def _drain_twists(self, local: float) -> None:
        while True:
            try:
                arrival, data = self._twists.get_nowait()
            except queue.Empty:
                return
            try:
                lin, ang = decode_twist(data)
            except (TwistDecodeError, ValueError):
                self.commands.counters["twist_rejected"] += 1
                continue
            vnow = self.vehicle_now(arrival)
            t = vnow if vnow is not None else arrival
            out = self.commands.on_twist(lin, ang, t, self.state.yaw_ned_rad)
            self._event_text(out.statustext, 4)
            if out.accepted:
                self._pending_arrival_s = arrival

    def _enter_realtime(self) -> None:
        """SCHED_FIFO for the calling (control-loop) thread when ``service.realtime_priority``
        is set. Only this thread: the cloud and Zenoh threads and the cloud worker, started
        before, keep normal scheduling, and SCHED_RESET_ON_FORK keeps later ones there too."""
        priority = self.cfg.service.realtime_priority
        if priority <= 0:
            return
        try:
            policy = os.SCHED_FIFO | os.SCHED_RESET_ON_FORK
            os.sched_setscheduler(0, policy, os.sched_param(priority))
        except (AttributeError, OSError) as exc:  # no such call here, or not permitted
            self.counters["realtime_refused"] += 1
            log.warning(
                "service.realtime_priority = %d refused (%s): the control loop runs at "
                "normal priority",
                priority,
                exc,
            )
            return
        log.info("control loop: SCHED_FIFO priority %d", priority)

    def run(self) -> None:
        self._enter_realtime()
        next_tick = time.monotonic()
        fds = {link.fileno(): name for name, link in self.links.items()}
        while not self._stop.is_set():
            now = time.monotonic()
            timeout = max(0.0, min(next_tick - now, 0.02))
            try:
                ready, _, _ = select.select(list(fds), [], [], timeout)
            except InterruptedError:
                ready = []
            except (OSError, ValueError):
                fds = {link.fileno(): name for name, link in self.links.items()}
                ready = []
            for fd in ready:
                name = fds.get(fd)
                if name is None:
                    continue
                link = self.links[name]
                # A bounded batch per link and pass: a flood (or a burst) is read over several
                # passes, and a step that falls due runs between them, not after all of it.
                for data in link.receive(_RECEIVE_BATCH):
                    self._handle(name, data, time.monotonic())
            now = time.monotonic()
            self._drain_twists(now)
            stepped = self._pending_arrival_s is not None or now >= next_tick
            if stepped:
                if now < next_tick:
                    self.counters["immediate_steps"] += 1
                immediate = now < next_tick
                self.control_step(now)
                # The next periodic step comes one period after the last one sent, so no
                # gap between setpoints exceeds the period; a late loop does not burst.
                next_tick = next_tick + self.period_s
                if immediate or next_tick < now:
                    next_tick = now + self.period_s
            if stepped:
                # Right after a step the next one is a period away: housekeeping (the status
                # document and telemetry take up to a few ms) run at any other moment could
                # delay a step due just after it.
                self._housekeeping(time.monotonic())
            # TCP links may have reconnected: refresh the descriptor map cheaply
            if any(not link.datagram for link in self.links.values()):
                fds = {link.fileno(): name for name, link in self.links.items()}

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        self._stop.set()
        self._notify("notify_stopping")
        if self._cloud_thread is not None:
            self._cloud_thread.join(timeout=2.0)
        if isinstance(self.clouds, _CloudProcess):
            self.clouds.close()
        if self.zenoh is not None:
            with contextlib.suppress(Exception):
                self.zenoh.close()
        for link in self.links.values():
            with contextlib.suppress(Exception):
                link.close()
        if self._decision_log is not None:
            with contextlib.suppress(Exception):
                self._decision_log.close()


def _integral_status(est) -> dict | None:
    """The status document's ``velocity_integral`` (None before any state)."""
    if est is None:
        return None

    def r(a):
        return [round(float(x), 4) if math.isfinite(x) else None for x in a]

    return {
        "ned_mps2": r(est.center_ned_mps2) if est.known else None,
        "half_width_mps2": r(est.half_width_mps2),
        "age_s": round(est.age_s, 4) if math.isfinite(est.age_s) else None,
    }


def obstacle_message(points: np.ndarray, pose, stamp_s: float):
    """OBSTACLE_DISTANCE for QGC from the indexed points (core world frame, m) around
    ``pose`` = (position, rotation) at vehicle time ``stamp_s``; None without a pose."""
    if pose is None:
        return None
    position, rot = pose
    near = points[np.abs(points - position).max(axis=1) <= 40.0] if len(points) else points
    body_flu = (near - position) @ rot  # R^T (p - pos), row-wise
    try:
        return mc.obstacle_distance(
            body_flu, int(stamp_s * 1e6), convention="flu", max_distance_m=40.0
        )
    except ValueError:
        return None


class _LockedPoses:
    """The pose history seen from the cloud thread (the main thread appends to it)."""

    def __init__(self, state: StateIngest, lock: threading.Lock) -> None:
        self._state = state
        self._lock = lock

    def pose_at(self, stamp_s: float):
        with self._lock:
            return self._state.poses.pose_at(stamp_s)

    def newest_stamp_s(self) -> float:
        with self._lock:
            return self._state.poses.newest_stamp_s

    def export(self):
        with self._lock:
            return self._state.poses.export(), self._state.poses.max_hold_s


# ---------------------------------------------------------------------- cloud worker process
#
# The cloud path (decode, transform, memory, index) costs tens of milliseconds per scan and
# its numba kernels hold the GIL; in a thread that would delay the control loop by as much.
# So it runs in its own process: the cloud thread sends the scan bytes and a copy of the pose
# history, the worker answers with the ingest result, the index's tree arrays and the
# OBSTACLE_DISTANCE message.
#
# Arrays cross the pipe in pieces of _PIPE_CHUNK_BYTES, each its own write: one write of a
# whole scan or tree (1-3 MB) kept its CPU inside the kernel for up to 20 ms while the reader
# drained the pipe on the other CPU, and a kernel without preemption (PREEMPT_NONE) then
# let nothing else, the control loop included, run on that CPU (seen with ftrace).

_PIPE_CHUNK_BYTES = 64 * 1024


def _send_arrays(conn, header: tuple, arrays: Sequence[np.ndarray]) -> None:
    """``header`` (small, pickled) and the arrays' shapes, then their bytes in pieces."""
    arrays = [np.ascontiguousarray(a) for a in arrays]
    conn.send((header, [(a.dtype.str, a.shape) for a in arrays]))
    for a in arrays:
        raw = memoryview(a.reshape(-1)).cast("B")
        for i in range(0, len(raw), _PIPE_CHUNK_BYTES):
            conn.send_bytes(raw[i : i + _PIPE_CHUNK_BYTES])


def _recv_arrays(conn) -> tuple[tuple, list[np.ndarray]]:
    """What :func:`_send_arrays` sent: (header, arrays), each array received in place."""
    header, specs = conn.recv()
    arrays = []
    for dtype, shape in specs:
        a = np.empty(shape, dtype=np.dtype(dtype))
        raw = memoryview(a.reshape(-1)).cast("B")
        done = 0
        while done < len(raw):
            done += conn.recv_bytes_into(raw, done)
        arrays.append(a)
    return header, arrays


def _cloud_worker_main(conn, cloud_config, nice: int = 0) -> None:  # pragma: no cover - child
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    if nice > 0:
        # Below the control loop: on a busy CPU a scan waits, not a setpoint.
        with contextlib.suppress(OSError):
            os.nice(nice)
    from companion.core import spatial_index
    from companion.daemon.state_ingest import PoseHistory

    ingest = CloudIngest(cloud_config)
    spatial_index.warm_up()
    pts = np.random.default_rng(0).uniform(-10.0, 10.0, (2000, 3))
    for k in range(2):
        ingest.memory.insert(pts + 0.01 * k, float(k), np.zeros(3))
        points, _, _ = ingest.memory.snapshot(float(k), np.zeros(3), cloud_config.crop_radius_m)
        spatial_index.PointIndex.build(points)
    ingest.memory.clear()
    conn.send(("ready",))
    while True:
        try:
            header, arrays = _recv_arrays(conn)
        except (EOFError, OSError):
            return
        if header[0] != "scan":
            return
        _, hold_s, vnow, wmv = header
        data, t, p, q = arrays
        poses = PoseHistory.from_arrays(t, p, q, hold_s)
        res = ingest.ingest(data.tobytes(), poses, vnow, wmv)
        tree, obstacle = (), None
        if res.accepted:
            index = ingest.snapshot.index
            views = ingest.snapshot.views
            tree = (
                *index.tree,
                index.ages_s if index.ages_s is not None else np.zeros(0),
                np.zeros((0, 6)) if views is None else views.as_rows(),
            )
            obstacle = obstacle_message(
                ingest.snapshot_points, poses.pose_at(res.stamp_s), res.stamp_s
            )
        state = (res, dict(ingest.counters), ingest.last_observation_s, ingest.last_error)
        _send_arrays(conn, ("result", *state, obstacle), tree)


class _CloudProcess:
    """CloudIngest's interface, served by :func:`_cloud_worker_main` in a child process."""

    def __init__(self, cloud_config, start_timeout_s: float = 60.0, nice: int = 0) -> None:
        import multiprocessing

        from companion.daemon.cloud_ingest import CLOUD_COUNTERS

        self.cfg = cloud_config
        self.nice = int(nice)
        self.start_timeout_s = start_timeout_s
        self._ctx = multiprocessing.get_context("spawn")  # no fork of a threaded process
        self.counters: dict[str, int] = dict.fromkeys(CLOUD_COUNTERS, 0)
        self.counters["worker_restarts"] = 0
        self.snapshot = None
        self.snapshot_points = np.empty((0, 3))
        self.last_observation_s = -math.inf
        self.last_error = ""
        self.obstacle_msg = None  # OBSTACLE_DISTANCE of the last accepted scan
        self._proc = None
        self._conn = None
        self._start()

    def _start(self) -> None:
        # One BLAS thread in the worker (read when the child imports numpy): OpenBLAS's own
        # pool ran the transforms' small matrix products on the other CPU at normal priority,
        # around the niceness, and spun there after each one.
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(
            target=_cloud_worker_main,
            args=(child, self.cfg, self.nice),
            name="backstop-cloud",
            daemon=True,
        )
        proc.start()
        child.close()
        if not parent.poll(self.start_timeout_s):
            proc.kill()
            raise RuntimeError("cloud worker did not start")
        parent.recv()
        self._proc, self._conn = proc, parent

    def _restart(self) -> None:
        self.close()
        self.counters["worker_restarts"] += 1
        self._start()

    def ingest(self, data: bytes, poses, vehicle_now_s, wall_minus_vehicle_s):
        from companion.core.decision import CloudSnapshot
        from companion.core.spatial_index import PointIndex
        from companion.daemon.cloud_ingest import IngestResult

        arrays, hold_s = poses.export()
        try:
            header = ("scan", hold_s, vehicle_now_s, wall_minus_vehicle_s)
            _send_arrays(self._conn, header, [np.frombuffer(data, dtype=np.uint8), *arrays])
            if not self._conn.poll(5.0):
                raise TimeoutError("cloud worker did not answer in 5 s")
            (_, res, counters, last_obs, last_error, obstacle), tree = _recv_arrays(self._conn)
        except (OSError, EOFError, TimeoutError) as exc:
            self.last_error = f"worker: {exc}"
            self._restart()  # the memory is lost: the cloud is stale until the next scans
            return IngestResult(False, "worker_failed")
        restarts = self.counters["worker_restarts"]
        self.counters = {**counters, "worker_restarts": restarts}
        self.last_observation_s = last_obs
        self.last_error = last_error
        if tree:
            # the tree's arrays, then the points' ages and the views (empty: none)
            *arrays, ages, view_rows = tree
            index = PointIndex(tuple(arrays), ages_s=ages if ages.shape[0] else None)
            views = ObservedViews.from_rows(view_rows) if view_rows.shape[0] else None
            self.snapshot = CloudSnapshot(last_obs, index, views=views)
            self.snapshot_points = index.points
            self.obstacle_msg = obstacle
        return res

    def close(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(Exception):
                _send_arrays(self._conn, ("stop",), [])
            self._conn.close()
        if self._proc is not None:
            self._proc.join(timeout=2.0)
            if self._proc.is_alive():
                self._proc.kill()
        self._proc = self._conn = None


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="backstop run", description="run the Backstop daemon")
    p.add_argument("--config", required=True, help="TOML configuration file")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one configuration key (repeatable)",
    )
    return p


def run_main(argv: Sequence[str] | None = None) -> int:
    """``backstop run --config FILE [--set section.key=value ...]``; returns the exit code."""
    args = _parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        cfg = load_config(args.config, args.overrides)
    except (ConfigError, OSError) as exc:
        print(f"backstop run: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(
        level=getattr(logging, cfg.log.level.upper(), logging.INFO),
        format="%(asctime)s backstop %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    # The cloud thread's Python parts yield the GIL to the control loop within 1 ms (the
    # default 5 ms switch interval would show up as setpoint latency).
    sys.setswitchinterval(0.001)
    runtime = Runtime(cfg, cloud_process=True)

    def on_signal(signum, frame) -> None:
        runtime.stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        runtime.start()
        runtime.run()
    except (OSError, RuntimeError, ValueError) as exc:  # ports taken, worker failed, bad key
        log.error("cannot run: %s", exc)
        return 1
    finally:
        runtime.close()
        for s, h in old.items():
            signal.signal(s, h)
    log.info("stopped")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(run_main())
