"""Status of the daemon: STATUSTEXT events, MAVLink telemetry and the JSON document (pure).

MAVLink (DESIGN §4 "Status"):
- STATUSTEXT when an intervention starts (severity WARNING) and ends (INFO), when a fault
  starts (no cloud, stale cloud, stale or invalid state, deadline missed: severity ERROR /
  CRITICAL) and when it clears, and for every dropped kind of input (once per kind, from the
  ingest modules). A fault that keeps recurring is repeated at most every
  ``repeat_s`` seconds, with its count; its "cleared" text follows only an announced start
  (a fault flapping under a flood of bad input makes two texts per ``repeat_s``, not two
  per flap).
- NAMED_VALUE_FLOAT ``bs_lambda`` (λ of eq. 22), ``bs_h`` (h at the current position, m),
  ``bs_clear`` (clearance: nearest cloud point − vehicle radius, m), at ``telemetry_hz``.
- OBSTACLE_DISTANCE, 72 bins of 5°, for QGroundControl (built by the runtime from the
  snapshot around the vehicle, ``mavlink_codec.obstacle_distance``).

JSON document on Zenoh ``backstop/status`` (≥ 10 Hz), ``StatusReporter.document``; keys:

====================  =========================================================================
``schema``            document version, 1
``t_vehicle_s``       vehicle time of the newest decision (autopilot boot time), s
``wall_time_s``       Unix time the document was made, s
``uptime_s``          seconds since the daemon started
``ready``             kernels warm and the control loop running
``reason``            the newest decision's reason (``companion.core.decision.Reason`` values)
``intervening``       the filter changes the command (or a fail-safe is active)
``failsafe``          a fail-safe reason is active (filter not run, zero velocity sent)
``faults``            list of the fault names active now
``lambda``            blend factor λ in [0, 1]
``h_m``               h at the current position (nearest distance − radius − hard margin), m
``h_T_m``             h_T^Ω of the backup flow (eq. 9), m
``clearance_m``       nearest cloud point − vehicle radius, m (null: no point)
``nearest_m``         distance from the body centre to the nearest cloud point, m
``v_des_ned``         desired velocity (north, east, down), m/s
``v_safe_ned``        velocity sent to PX4, m/s
``speed_des_mps``     |v_des|
``speed_safe_mps``    |v_safe|
``speed_actual_mps``  |estimated velocity| from the autopilot
``position_ned_m``    estimated position
``command_source``    "mavlink", "mavlink_position", "zenoh", "manual" or "none" (no command
                      in force: none yet, or the newest has timed out)
``command_age_s``     age of the newest command (null: none)
``state_age_s``       age of the newest state estimate, s (null: none)
``cloud_age_s``       age of the newest accepted scan, s (null: none)
``cloud_points``      points in the indexed snapshot
``velocity_integral`` PX4's velocity-loop integral at the newest state's stamp, from its
                      POSITION_TARGET_LOCAL_NED (``companion.core.integral_observer``):
                      ``ned_mps2`` (null: unknown), ``half_width_mps2`` per NED axis (the
                      true integral lies within; null: unknown), ``age_s`` (since the newest
                      reconstruction; null: none); null before any state
``autopilot``         {``connected`` (HEARTBEAT within ``autopilot.link_timeout_s``),
                      ``heartbeat_age_s``, ``custom_mode`` (PX4's, from its HEARTBEAT),
                      ``time_source`` ("stamps+timesync", "stamps", "timesync", "none"),
                      ``timesync_offset_s`` (vehicle − local clock), ``round_trip_ms``}
``setpoints_sent``    setpoints sent to PX4 since start
``cloud_ms``          wall time per scan of the cloud path {``p50``, ``p99``, ``max``}
``step_ms``           filter step wall time {``last``, ``p50``, ``p99``, ``max``} over the
                      last 1000 steps
``latency_ms``        planner setpoint arrival -> filtered setpoint sent {``p50``, ``p99``}
                      over the last 1000 setpoints
``counters``          every rejection and drop:
                      ``cloud``: ``received``, ``accepted``, ``malformed``, ``oversized``,
                      ``non_finite``, ``bad_stamp``, ``no_pose``, ``too_old``,
                      ``points_rejected``, ``points_out_of_range``, ``worker_restarts``;
                      ``command``: accepted ``velocity``, ``position``, ``twist``,
                      ``manual``; dropped ``dropped_other``, ``dropped_rejected``,
                      ``dropped_message``, ``not_allowed``, ``manual_ignored``,
                      ``twist_rejected``, and ``dropped_kinds`` {kind: count};
                      ``mavlink``: per link (``autopilot``, ``planner0``...) the codec's
                      ``frames``, ``bytes``, ``garbage``, ``bad_crc``, ``unknown_id``,
                      ``truncated``, ``bad_length``, ``bad_flags``, ``unsigned_rejected``,
                      ``bad_signature``, ``malformed``, ``parser_error``;
                      ``state``: ``odometry``, ``attitude``, ``local_position``,
                      ``state_rejected``, ``time_resets``, ``position_target``,
                      ``position_target_rejected``;
                      ``integral`` (the observer): ``velocities``, ``targets``,
                      ``reconstructed``, ``rejected_non_finite``, ``rejected_absurd``,
                      ``rejected_out_of_order``, ``unmatched`` (a target whose velocity
                      sample never came), ``warming_up`` (before 0.3 s of velocity
                      history), ``velocity_gaps`` (the velocity stream paused: derivative
                      filter restarted), ``inconsistent`` (a reconstruction outside the
                      previous interval: an assumption failed), ``resets``;
                      ``daemon``: ``steps``, ``setpoints_sent``, ``holds_sent`` (of
                      them, position holds: the backup of a position-hold preset),
                      ``immediate_steps``,
                      ``deadline_missed``, ``send_errors``, ``handler_errors``,
                      ``clouds_superseded``, ``twists_dropped``, ``cloud_errors``,
                      ``cloud_pose_waits`` (scans held for the pose after their stamp),
                      ``cloud_pose_held`` (the wait ran out: newest pose used),
                      ``late_periods`` (a setpoint sent more than 1.5 periods after the
                      one before), ``realtime_refused`` (``service.realtime_priority``
                      was not granted: normal scheduling), ``state_other_sender`` (state
                      messages on the autopilot link from another id than the autopilot's:
                      forwarded, not used as the vehicle's state), ``interventions``,
                      ``faults`` {name: count};
                      ``router`` (``companion.daemon.router``): ``consumed`` (addressed to
                      Backstop), ``duplicates`` (a frame seen again within
                      ``router.duplicate_window_s``: loops, dropped), ``pinned_rejected``
                      (a pinned system id on another endpoint, dropped),
                      ``ids_on_several_endpoints`` (a sender heard on a second endpoint
                      while alive on another), ``routes_expired``, ``routes_full``,
                      ``route_ids`` (ids in the table now), ``ids_reported`` (the ids
                      reported on several endpoints, "system/component")
====================  =========================================================================

Floats are rounded; non-finite values are null (strict JSON).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from companion.core.decision import Decision, Reason

__all__ = ["FAULT_TEXT", "StatusEvent", "StatusReporter", "percentiles_ms"]

# MAV_SEVERITY
SEV_CRITICAL, SEV_ERROR, SEV_WARNING, SEV_NOTICE, SEV_INFO = 2, 3, 4, 5, 6

#: fault reason -> (name, severity, text)
FAULT_TEXT: dict[Reason, tuple[str, int, str]] = {
    Reason.NO_CLOUD: ("no_cloud", SEV_ERROR, "no point cloud yet: holding"),
    Reason.STALE_CLOUD: ("stale_cloud", SEV_ERROR, "point cloud stale: holding"),
    Reason.STALE_STATE: ("stale_state", SEV_CRITICAL, "vehicle state stale: zero velocity"),
    Reason.INVALID_STATE: ("invalid_state", SEV_CRITICAL, "no valid vehicle state: zero velocity"),
    Reason.DEADLINE_MISSED: ("deadline_missed", SEV_ERROR, "filter step missed deadline: backup"),
}


@dataclass(frozen=True)
class StatusEvent:
    severity: int
    text: str


def percentiles_ms(samples_s) -> dict:
    a = np.asarray(list(samples_s), dtype=np.float64)
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {
        "p50": round(float(np.percentile(a, 50)) * 1e3, 3),
        "p99": round(float(np.percentile(a, 99)) * 1e3, 3),
        "max": round(float(a.max()) * 1e3, 3),
    }


def _r(v, nd: int = 4):
    if v is None:
        return None
    v = float(v)
    return round(v, nd) if math.isfinite(v) else None


def _rv(a, nd: int = 3):
    return None if a is None else [_r(c, nd) for c in a]


@dataclass
class _FaultState:
    active: bool = False
    count: int = 0
    last_text_s: float = -math.inf
    announced: bool = False  # this occurrence's start was announced: its end will be


@dataclass
class StatusReporter:
    """Turns the decision stream into STATUSTEXT events and the status document.

    ``end_hold_s``: an intervention ends only after this long without one (no flapping).
    ``repeat_s``: a fault that keeps recurring is re-announced at most this often.
    Times are the daemon's monotonic seconds (only differences matter).
    """

    vehicle_radius_m: float
    end_hold_s: float = 0.5
    repeat_s: float = 5.0
    intervening: bool = False
    interventions: int = 0
    _last_intervening_s: float = -math.inf
    _faults: dict = field(default_factory=dict)
    decision: Decision | None = None
    step_s: deque = field(default_factory=lambda: deque(maxlen=1000))
    latency_s: deque = field(default_factory=lambda: deque(maxlen=1000))

    def on_decision(self, decision: Decision, now_s: float) -> list[StatusEvent]:
        """Events (STATUSTEXT to send) caused by this decision at monotonic ``now_s``."""
        self.decision = decision
        out: list[StatusEvent] = []
        reason = decision.reason
        # Faults: start (and repeats), clear.
        for r, (name, sev, text) in FAULT_TEXT.items():
            st = self._faults.setdefault(name, _FaultState())
            if reason is r:
                if not st.active:
                    st.active = True
                    st.count += 1
                    st.announced = now_s - st.last_text_s >= self.repeat_s or st.count == 1
                    if st.announced:
                        st.last_text_s = now_s
                        suffix = f" (x{st.count})" if st.count > 1 else ""
                        out.append(StatusEvent(sev, f"Backstop: {text}{suffix}"))
            elif st.active and not _same_family(reason, r):
                st.active = False
                if st.announced and r is not Reason.DEADLINE_MISSED:
                    out.append(StatusEvent(SEV_NOTICE, f"Backstop: {name} cleared"))
        # Interventions (fail-safes are faults, announced above; no command is not one).
        active = decision.intervening and not decision.is_failsafe
        if reason is Reason.NO_COMMAND and not _moving(decision):
            active = False
        if active:
            self._last_intervening_s = now_s
            if not self.intervening:
                self.intervening = True
                self.interventions += 1
                out.append(
                    StatusEvent(
                        SEV_WARNING,
                        f"Backstop: intervening ({reason.value}, lambda {decision.lambda_:.2f})",
                    )
                )
        elif self.intervening and now_s - self._last_intervening_s > self.end_hold_s:
            self.intervening = False
            out.append(StatusEvent(SEV_INFO, "Backstop: intervention ended"))
        return out

    def active_faults(self) -> list[str]:
        return [name for name, st in self._faults.items() if st.active]

    def fault_counts(self) -> dict:
        return {name: st.count for name, st in self._faults.items()}

    def named_values(self, decision: Decision) -> list[tuple[str, float]]:
        """(name, value) pairs for NAMED_VALUE_FLOAT: λ, h, clearance."""
        return [
            ("bs_lambda", float(decision.lambda_)),
            ("bs_h", float(decision.h_now_m)),
            ("bs_clear", float(decision.nearest_distance_m) - self.vehicle_radius_m),
        ]

    def document(self, **extra) -> dict:
        """The status JSON document (see the module docstring); ``extra`` adds/overrides keys."""
        d = self.decision
        doc: dict = {"schema": 1}
        if d is None:
            doc.update(reason=None, intervening=False, failsafe=False, faults=[])
        else:
            v_des = _ned(d.v_des)
            v_safe = _ned(d.v_safe)
            clearance = d.nearest_distance_m - self.vehicle_radius_m
            doc.update(
                t_vehicle_s=_r(d.now_s, 4),
                reason=d.reason.value,
                intervening=bool(self.intervening),
                failsafe=bool(d.is_failsafe),
                faults=self.active_faults(),
                **{"lambda": _r(d.lambda_)},
                h_m=_r(d.h_now_m),
                h_T_m=_r(d.h_T_m),
                clearance_m=_r(clearance),
                nearest_m=_r(d.nearest_distance_m),
                v_des_ned=_rv(v_des),
                v_safe_ned=_rv(v_safe),
                speed_des_mps=_r(float(np.linalg.norm(d.v_des)), 3),
                speed_safe_mps=_r(float(np.linalg.norm(d.v_safe)), 3),
            )
        doc["step_ms"] = {
            "last": _r(self.step_s[-1] * 1e3, 3) if self.step_s else None,
            **percentiles_ms(self.step_s),
        }
        lat = percentiles_ms(self.latency_s)
        doc["latency_ms"] = {"p50": lat["p50"], "p99": lat["p99"]}
        doc.update(extra)
        return doc


def _ned(v_core) -> np.ndarray:
    v = np.asarray(v_core, dtype=np.float64)
    return np.array([v[0], -v[1], -v[2]])


def _moving(d: Decision) -> bool:
    return bool(np.any(np.abs(np.asarray(d.v_safe)) > 1e-6))


def _same_family(a: Reason, b: Reason) -> bool:
    return a is b
