"""The runtime: in process with fake links (injected time), and end to end over loopback
with real processes (``sitl-shim`` + ``backstop run`` + a MAVSDK planner, marked ``e2e``).

In the end-to-end tests the shim flies with its paper gains and the daemon predicts with the
``paper`` preset: the same airframe model on both sides of the wire, so the tests check the
daemon (links, routing, time alignment, cloud transform, setpoint stream) rather than a model
mismatch.
Clearances come from the shim's ground truth (``sim/truth`` and ``--summary``), never from
the daemon.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import json
import math
import signal
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.codecs.twist import encode_twist
from companion.codecs.zenoh_keys import rmw_zenoh_key
from sitl_shim.harness.planner import Planner
from sitl_shim.pointcloud2 import encode_pointcloud2
from sitl_shim.zenoh_io import cloud_key
from tests.daemon._e2e_helpers import (
    PAPER_PAIR,
    READY_TIMEOUT_S,
    Observer,
    Ports,
    daemon_config,
    log_tails,
    start_daemon,
    start_shim,
    stop,
)
from tests.daemon._runtime_fakes import (
    Peer,
    fake_runtime,
    odometry,
    velocity,
    with_far_wall,
)

e2e = pytest.mark.e2e
needs_mavsdk = pytest.mark.skipif(
    importlib.util.find_spec("mavsdk") is None, reason="MAVSDK-Python is not installed"
)

HARD_MARGIN_M = 0.2


# ----------------------------------------------------------------- in process, fake links


def _setpoints(msgs) -> list:
    return [m for m in msgs if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]


def test_planner_setpoint_is_filtered_not_forwarded_and_other_traffic_passes():
    rt = fake_runtime()
    ap, planner = Peer(1, 1), Peer(245, 190)
    # GIVEN a fresh state and a far wall
    rt._handle("autopilot", ap(odometry(10.0)), 10.0)
    with_far_wall(rt, 10.0)
    # WHEN a planner heartbeat and a 2 m/s north setpoint arrive
    rt._handle("planner0", planner(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)), 10.0)
    rt._handle("planner0", planner(velocity(2.0)), 10.001)
    assert rt._pending_arrival_s is not None  # the loop steps at once
    decision = rt.control_step(10.002)
    sent = rt.links["autopilot"].messages()
    # THEN the heartbeat was forwarded verbatim, the setpoint was not: Backstop's own is
    # sent instead (component 191), with the filtered velocity in NED
    kinds = [(m.get_type(), m.get_srcSystem(), m.get_srcComponent()) for m in sent]
    assert ("HEARTBEAT", 245, 190) in kinds
    ours = _setpoints(sent)
    assert len(ours) == 1
    assert (ours[0].get_srcSystem(), ours[0].get_srcComponent()) == (1, 191)
    assert ours[0].vx == pytest.approx(2.0, abs=1e-6)
    assert ours[0].type_mask == 0x05C7
    assert decision.reason.value == "pass"
    # AND autopilot traffic goes to the planner, never back to the autopilot
    rt._handle("autopilot", ap(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)), 10.01)
    to_planner = [m.get_type() for m in rt.links["planner0"].messages()]
    assert "HEARTBEAT" in to_planner
    assert "ODOMETRY" in to_planner
    assert not [m for m in rt.links["autopilot"].messages() if m.get_srcComponent() == 1]


def test_housekeeping_heartbeat_stream_requests_timesync_and_status_telemetry():
    rt = fake_runtime()
    ap, planner = Peer(1, 1), Peer(245, 190)
    rt._handle("planner0", planner(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)), 0.0)
    rt._handle("autopilot", ap(odometry(1.0)), 1.0)
    with_far_wall(rt, 1.0)
    rt.clouds.snapshot_points = np.array([[30.0, 0.0, 2.0], [0.0, 5.0, 2.0]])
    rt._obstacle_msg = rt._obstacle_distance(_FixedPose(), 1.0)
    rt.control_step(1.0)
    rt.links["autopilot"].messages()
    # WHEN housekeeping runs for the first time
    rt._housekeeping(1.0)
    to_ap = rt.links["autopilot"].messages()
    to_planner = rt.links["planner0"].messages()
    # THEN the autopilot gets Backstop's HEARTBEAT (type 18, autopilot 8, component 191),
    # a SET_MESSAGE_INTERVAL per state message (none is streaming fast enough yet; PX4's own
    # POSITION_TARGET_LOCAL_NED is one: the velocity integral's stream) and TIMESYNC
    hb = [m for m in to_ap if m.get_type() == "HEARTBEAT"]
    assert [(m.type, m.autopilot, m.get_srcComponent()) for m in hb] == [(18, 8, 191)]
    intervals = {
        int(m.param1)
        for m in to_ap
        if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    }
    assert intervals == {
        mavlink.MAVLINK_MSG_ID_ODOMETRY,
        mavlink.MAVLINK_MSG_ID_ATTITUDE,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    }
    assert [m.tc1 for m in to_ap if m.get_type() == "TIMESYNC"] == [0]
    # AND the planners get λ, h, clearance and the 72-bin OBSTACLE_DISTANCE for QGC
    names = {m.name for m in to_planner if m.get_type() == "NAMED_VALUE_FLOAT"}
    assert names == {"bs_lambda", "bs_h", "bs_clear"}
    (od,) = [m for m in to_planner if m.get_type() == "OBSTACLE_DISTANCE"]
    assert len(od.distances) == 72
    assert od.distances[0] == 3000  # 30 m dead ahead, in cm
    assert od.distances[54] == 500  # 5 m to the left (core +y): 270 deg clockwise = bin 54


class _FixedPose:
    """The vehicle at core (0, 0, 2), level, facing north."""

    def pose_at(self, stamp_s):
        return np.array([0.0, 0.0, 2.0]), np.eye(3)


def test_signed_planner_link_rejects_unsigned_and_wrongly_signed_setpoints():
    from companion.codecs.mavlink_codec import MavlinkCodec

    key, wrong = bytes(range(32)), bytes(32)
    rt = fake_runtime()
    rt.codecs["planner0"] = MavlinkCodec(1, 191, key)
    rt.codecs["planner0"].set_signing_time(time.time())
    ap = Peer(1, 1)
    rt._handle("autopilot", ap(odometry(1.0)), 1.0)

    def signed_with(k: bytes) -> bytes:
        peer = MavlinkCodec(245, 190, k)
        peer.set_signing_time(time.time())
        return peer.encode(velocity(1.0))

    # GIVEN a planner link with a signing key WHEN an unsigned and a wrongly signed setpoint
    rt._handle("planner0", Peer(245, 190)(velocity(1.0)), 1.0)
    rt._handle("planner0", signed_with(wrong), 1.0)
    # THEN neither is accepted, both are counted
    stats = rt.codecs["planner0"].stats
    assert rt.commands.counters["velocity"] == 0
    assert stats["unsigned_rejected"] == 1
    assert stats["bad_signature"] == 1
    # WHEN correctly signed THEN accepted
    rt._handle("planner0", signed_with(key), 1.0)
    assert rt.commands.counters["velocity"] == 1


def test_stale_state_sends_zero_velocity_and_a_statustext_at_the_boundary():
    rt = fake_runtime()
    ap, planner = Peer(1, 1), Peer(245, 190)
    rt._handle("autopilot", ap(odometry(5.0)), 5.0)
    with_far_wall(rt, 5.0)
    rt._handle("planner0", planner(velocity(1.0)), 5.0)
    max_age = rt.cfg.filter.state_max_age_s
    # GIVEN a state exactly max_age old WHEN stepped THEN it is still used
    d = rt.control_step(5.0 + max_age)
    assert d.reason.value != "stale_state"
    rt.links["planner0"].messages()
    # WHEN it is older than that THEN zero velocity goes out and the planners are told
    d = rt.control_step(5.0 + max_age + 1e-3)
    assert d.reason.value == "stale_state"
    sp = _setpoints(rt.links["autopilot"].messages())[-1]
    assert (sp.vx, sp.vy, sp.vz) == (0.0, 0.0, 0.0)
    texts = [m.text for m in rt.links["planner0"].messages() if m.get_type() == "STATUSTEXT"]
    assert any("stale" in t for t in texts)


def test_a_missed_deadline_sends_the_backup_for_that_cycle_and_counts():
    rt = fake_runtime()
    ap, planner = Peer(1, 1), Peer(245, 190)
    rt._handle("autopilot", ap(odometry(1.0)), 1.0)
    with_far_wall(rt, 1.0)
    rt._handle("planner0", planner(velocity(3.0)), 1.0)
    # GIVEN a deadline no step can meet WHEN a step runs THEN the backup (zero) is sent
    rt.deadline_s = 0.0
    d = rt.control_step(1.01)
    assert d.reason.value == "deadline_missed"
    assert rt.counters["deadline_missed"] == 1
    sp = _setpoints(rt.links["autopilot"].messages())[-1]
    assert (sp.vx, sp.vy, sp.vz) == (0.0, 0.0, 0.0)
    # AND with a normal deadline the next cycle flies the command again
    rt.deadline_s = 10.0
    assert rt.control_step(1.02).v_safe[0] > 0.0


def test_no_command_for_the_timeout_means_zero_desired_velocity():
    rt = fake_runtime()
    ap, planner = Peer(1, 1), Peer(245, 190)
    rt._handle("planner0", planner(velocity(2.0)), 0.0)
    timeout = rt.cfg.command_timeout_s
    for k in range(60):  # keep the state fresh on the way
        rt._handle("autopilot", ap(odometry(0.01 * k)), 0.01 * k)
    with_far_wall(rt, 0.5)
    assert rt.control_step(timeout).v_des[0] == pytest.approx(2.0)
    d = rt.control_step(timeout + 1e-3)
    assert d.reason.value == "no_command"
    assert d.v_des[0] == 0.0


def test_long_statustexts_get_distinct_chunk_ids():
    from companion.codecs.mavlink_codec import statustext_chunks
    from companion.daemon.status import StatusEvent

    # GIVEN two texts too long for one STATUSTEXT
    rt = fake_runtime()
    rt._send_statustext(StatusEvent(4, "Backstop: " + "a" * 70))
    rt._send_statustext(StatusEvent(4, "Backstop: " + "b" * 70))
    sent = [m for m in rt.links["autopilot"].messages() if m.get_type() == "STATUSTEXT"]
    # THEN each text's chunks share one non-zero id, different from the other text's
    ids = [m.id for m in sent]
    assert len(sent) == 4, ids
    assert ids[0] == ids[1] != 0, ids
    assert ids[2] == ids[3] != ids[0], ids
    assert statustext_chunks(sent[:2]) == "Backstop: " + "a" * 70


def _gcs_heartbeat(system_status: int = mavlink.MAV_STATE_ACTIVE):
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, system_status, 3
    )


def _texts(msgs) -> list[str]:
    """The STATUSTEXT texts among ``msgs``, each long one reassembled from its chunks."""
    from companion.codecs.mavlink_codec import statustext_chunks

    chunks: dict[int, list] = {}
    for m in msgs:
        if m.get_type() == "STATUSTEXT":
            chunks.setdefault(m.id, []).append(m)
    return [statustext_chunks(c) for c in chunks.values()]


def test_the_planners_id_heard_on_the_autopilot_link_does_not_cut_it_off():
    # GIVEN the autopilot, and frames claiming the planner's id (245, 190) on the autopilot
    # link (PX4 forwarding a GCS's radio traffic, or a spoofer)
    rt = fake_runtime()
    ap, planner, claimant = Peer(1, 1), Peer(245, 190), Peer(245, 190)
    claimant.mav.seq = 100
    rt._handle("autopilot", ap(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)), 0.0)
    rt._handle("autopilot", claimant(_gcs_heartbeat(mavlink.MAV_STATE_STANDBY)), 0.1)
    rt.links["autopilot"].sent.clear()
    # WHEN the planner with that id sets a parameter and arms through the planner endpoint
    param_set = planner(mavlink.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 2.5, 9))
    arm = planner(mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    rt._handle("planner0", param_set, 0.2)
    rt._handle("planner0", arm, 0.3)
    # THEN both reach the autopilot, verbatim
    assert rt.links["autopilot"].sent == [param_set, arm]
    # AND the autopilot's answers reach the planner (PARAM_VALUE broadcast, COMMAND_ACK to it)
    rt.links["planner0"].sent.clear()
    rt._handle(
        "autopilot", ap(mavlink.MAVLink_param_value_message(b"MIS_TAKEOFF_ALT", 2.5, 9, 9, 3)), 0.4
    )
    rt._handle("autopilot", ap(mavlink.MAVLink_command_ack_message(400, 0, 0, 0, 245, 190)), 0.5)
    assert [m.get_type() for m in rt.links["planner0"].messages()] == ["PARAM_VALUE", "COMMAND_ACK"]
    # AND the id on two links is counted and reported once (STATUSTEXT to both sides)
    rt._housekeeping(1.0)
    rt._handle("planner0", planner(_gcs_heartbeat()), 2.0)
    rt._housekeeping(2.5)
    texts = [t for t in _texts(rt.links["planner0"].messages()) if "245/190" in t]
    assert texts == [
        "Backstop: MAVLink id 245/190 heard on autopilot and planner0: misconfigured or spoofed?"
    ]
    assert any("245/190" in t for t in _texts(rt.links["autopilot"].messages()))
    router = rt.status_document(2.5)["counters"]["router"]
    assert router["ids_on_several_endpoints"] == 1
    assert router["ids_reported"] == ["245/190"]


def test_pinned_ids_claimed_on_the_other_side_are_dropped_and_counted():
    # GIVEN system 1 pinned to the autopilot link and the planner's 245 to the planners
    rt = fake_runtime("[autopilot]\nsystem_ids = [1]\n", "allowed_system_ids = [245]")
    rt._handle("autopilot", Peer(1, 1)(odometry(1.0)), 1.0)
    with_far_wall(rt, 1.0)
    for link in rt.links.values():
        link.sent.clear()
    # WHEN frames claim 245 on the autopilot link, and the autopilot's id on a planner link
    rt._handle("autopilot", Peer(245, 190)(_gcs_heartbeat()), 1.1)
    spoof = Peer(1, 1)
    rt._handle("planner0", spoof(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)), 1.2)
    rt._handle("planner0", spoof(velocity(3.0)), 1.3)
    # THEN none is forwarded, the setpoint is not a command, each is counted
    assert rt.links["planner0"].sent == []
    assert _setpoints(rt.links["autopilot"].messages()) == []
    assert rt.commands.counters["velocity"] == 0
    assert rt.status_document(1.4)["counters"]["router"]["pinned_rejected"] == 3
    # AND each (system, link) is reported once
    rt._housekeeping(2.0)
    texts = _texts(rt.links["planner0"].messages())
    assert sum("claiming system 245 on autopilot" in t for t in texts) == 1
    assert sum("claiming system 1 on planner0" in t for t in texts) == 1
    # AND the planner's own setpoints still pass
    rt._handle("planner0", Peer(245, 190)(velocity(1.0)), 2.1)
    assert rt.commands.counters["velocity"] == 1


def test_state_messages_from_another_id_on_the_autopilot_link_are_not_the_vehicle_state():
    # GIVEN a vision system's ODOMETRY (1, 197) that PX4 forwards onto the autopilot link
    rt = fake_runtime()
    rt._handle("autopilot", Peer(1, 197)(odometry(1.0, north_m=50.0)), 1.0)
    # THEN it is forwarded to the planners, counted, and not taken for the vehicle's state
    assert [m.get_type() for m in rt.links["planner0"].messages()] == ["ODOMETRY"]
    assert rt.counters["state_other_sender"] == 1
    assert rt.state.counters["odometry"] == 0
    # WHEN the autopilot's own ODOMETRY arrives THEN that is the state
    rt._handle("autopilot", Peer(1, 1)(odometry(1.0, north_m=2.0)), 1.0)
    assert rt.state.counters["odometry"] == 1
    assert rt.state.position_ned_m[0] == pytest.approx(2.0)


def _position_target(t_s: float, a_sp_ned) -> object:
    return mavlink.MAVLink_position_target_local_ned_message(
        int(round(t_s * 1000)), 1, 0x0C07, 0, 0, 0, 0, 0, 0, *a_sp_ned, 0, 0
    )


@pytest.mark.parametrize("offboard", [True, False])
def test_px4s_position_target_gives_the_state_its_integral(offboard):
    # GIVEN PX4 (1, 1) hovering (ODOMETRY at 50 Hz for 1 s), in offboard or in Hold
    rt = fake_runtime()
    ap = Peer(1, 1)
    mode = 6 << 16 if offboard else (4 << 16) | (3 << 24)  # PX4 main mode OFFBOARD / AUTO_LOITER
    rt._handle("autopilot", ap(mavlink.MAVLink_heartbeat_message(2, 12, 0x81, mode, 4, 3)), 0.0)
    for k in range(51):
        rt._handle("autopilot", ap(odometry(0.02 * k)), 0.02 * k)
    # WHEN its POSITION_TARGET_LOCAL_NED arrives: at rest the integral is its a_sp
    rt._handle("autopilot", ap(_position_target(1.0, (0.8, -0.3, 0.5))), 1.0)
    # THEN it is forwarded, and the state carries the integral in the core frame (z up)
    assert "POSITION_TARGET_LOCAL_NED" in [m.get_type() for m in rt.links["planner0"].messages()]
    state = rt.state.state
    np.testing.assert_allclose(state.velocity_integral_mps2, [0.8, 0.3, -0.5], atol=1e-6)
    # AND in offboard PX4 flies Backstop's velocity setpoints (no feed-forward inside a_sp);
    # in Hold its flight task's feed-forward may be there (up to 5 m/s^2)
    base = rt.state.integral.last_reconstruction.half_width_mps2
    if offboard:
        assert state.integral_bound_mps2 < 0.1
    else:
        assert np.all(base >= [5.0, 5.0, 4.0])
        assert state.integral_bound_mps2 >= 4.0
    # AND the status document reports it, with the observer's counters
    doc = rt.status_document(1.0)
    assert doc["velocity_integral"]["ned_mps2"] == pytest.approx([0.8, -0.3, 0.5], abs=1e-4)
    assert doc["counters"]["integral"]["reconstructed"] == 1
    assert doc["counters"]["state"]["position_target"] == 1


def _scan_ahead_after_pitch_up(rt, late_pose: bool):
    """Poses at t = 10.00 s (level) and, if ``late_pose``, at 10.02 s (pitched 0.2 rad nose
    up), the later one arriving 50 ms after a scan stamped 10.01 s with one point 5 m ahead
    of the sensor. Returns the point as the daemon put it in the world (core frame, z up)."""
    import threading

    ap = Peer(1, 1)
    rt._handle("autopilot", ap(odometry(10.0)), rt.local_s())
    if late_pose:
        late = ap(odometry(10.02, pitch_rad=0.2))
        threading.Timer(0.05, lambda: rt._handle("autopilot", late, rt.local_s())).start()
    rt._ingest_cloud(encode_pointcloud2(np.array([[5.0, 0.0, 0.0]]), 10.01))
    assert rt.clouds.counters["accepted"] == 1, rt.clouds.counters
    (point,) = rt.clouds.snapshot_points
    return point


def test_a_scan_waits_for_the_pose_that_brackets_its_stamp():
    # GIVEN a scan that arrives before the state message after its stamp (the usual order)
    rt = fake_runtime("[cloud]\npose_wait_s = 1.0\n")
    # WHEN it is ingested
    point = _scan_ahead_after_pitch_up(rt, late_pose=True)
    # THEN it was transformed with the pose interpolated at its stamp (pitch 0.1 rad), not
    # with the older level one: the point is 5 sin(0.1) m above the sensor, not level with it
    assert point[0] == pytest.approx(5.0 * math.cos(0.1), abs=1e-6)
    assert point[2] == pytest.approx(2.0 + 5.0 * math.sin(0.1), abs=1e-6)
    assert rt.counters["cloud_pose_waits"] == 1
    assert rt.counters["cloud_pose_held"] == 0


def test_a_scan_whose_pose_never_comes_uses_the_newest_after_the_wait():
    # GIVEN no state message after the scan's stamp within cloud.pose_wait_s
    rt = fake_runtime("[cloud]\npose_wait_s = 0.05\n")
    # WHEN it is ingested THEN the newest (level) pose is held, and that is counted
    point = _scan_ahead_after_pitch_up(rt, late_pose=False)
    assert point == pytest.approx([5.0, 0.0, 2.0], abs=1e-6)
    assert (rt.counters["cloud_pose_waits"], rt.counters["cloud_pose_held"]) == (1, 1)


def _wait_ready(obs: Observer, timeout_s: float = READY_TIMEOUT_S) -> dict:
    doc = obs.wait(
        "status", lambda d: d.get("ready") and d.get("state_age_s") is not None, timeout_s
    )
    assert doc is not None, "the daemon never reported a state"
    return doc


@contextlib.contextmanager
def _system(tmp, shim_extra=(), daemon_extra=PAPER_PAIR):
    ports = Ports()
    cfg = daemon_config(ports, tmp / "backstop.toml", daemon_extra)
    shim = start_shim(ports, tmp, extra=["--gains", "paper", *shim_extra])
    procs = {"shim": shim, "daemon": start_daemon(cfg, tmp)}
    obs = None
    try:
        time.sleep(0.5)
        obs = Observer(ports)
        yield ports, cfg, procs, obs
    finally:
        if obs is not None:
            obs.close()
        for name in ("daemon", "daemon2"):
            if name in procs:
                stop(procs[name])
        stop(procs["shim"])


@e2e
@needs_mavsdk
def test_head_on_at_a_wall_at_5mps_stops_short_then_moves_away(tmp_path):
    # GIVEN the shim's wall 10 m north, the daemon between it and a MAVSDK planner
    with _system(tmp_path) as (ports, _cfg, procs, obs):
        _wait_ready(obs)

        async def fly() -> dict:
            async with Planner(f"udpout://127.0.0.1:{ports.planner}", log=lambda s: None) as p:
                await p.take_off()
                await p.start_offboard()
                start = time.monotonic()
                # WHEN the planner commands 5 m/s straight at the wall for 6 s
                await p.fly(5.0, 0.0, 6.0)
                stopped = obs.latest("truth")
                # AND then 2 m/s away from it
                await p.fly(2.0, 180.0, 2.5)
                return {"start": start, "stopped": stopped, "away": obs.latest("truth")}

        try:
            seen = asyncio.run(asyncio.wait_for(fly(), 75.0))
        except Exception:
            print(log_tails(tmp_path))
            raise
        flown = [t for t in obs.since("truth", seen["start"]) if t["clearance_m"] is not None]
        status = obs.latest("status")
        code = stop(procs.pop("daemon"))
    summary = json.loads((tmp_path / "summary.json").read_text())
    # THEN it stopped short of the wall: the shim's ground-truth clearance while Backstop was
    # in control (offboard; the autopilot's own take-off near the ground is not) stayed at or
    # above the hard margin, and nothing was hit
    assert summary["collisions"] == 0, log_tails(tmp_path)
    assert len(flown) > 100  # 20 Hz truth over ~8.5 s
    assert min(t["clearance_m"] for t in flown) >= HARD_MARGIN_M, summary
    assert seen["stopped"]["position_ned"][0] > 7.0  # it did go most of the way
    # AND the command away moved it away (south)
    assert seen["away"]["position_ned"][0] < seen["stopped"]["position_ned"][0] - 1.5
    # AND the filter intervened, used the lidar, and every counter is in the status
    assert status["counters"]["daemon"]["interventions"] >= 1
    assert status["counters"]["cloud"]["accepted"] > 10
    assert status["counters"]["command"]["velocity"] > 50
    assert status["setpoints_sent"] > 100
    assert status["latency_ms"]["p50"] is not None
    print("latency_ms", status["latency_ms"], "step_ms", status["step_ms"])
    print("min clearance flown", min(t["clearance_m"] for t in flown), "summary", summary)
    assert code == 0  # SIGTERM stops it cleanly


class _Claimant:
    """Frames claiming ``(system, component)`` sent to Backstop's autopilot port from another
    local address, as a spoofer would, or PX4 forwarding a GCS's radio traffic: a burst of
    ``burst`` frames (heartbeats, parameter reads, commands to the autopilot), then one
    heartbeat every ``period_s`` until closed. Backstop answers every peer of its autopilot
    link, so this one also receives Backstop's STATUSTEXTs (kept in ``statustexts``)."""

    def __init__(self, port: int, system: int, component: int, burst: int, period_s: float):
        import threading

        self._addr = ("127.0.0.1", port)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.settimeout(period_s)
        self._mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
        self._mav.seq = 128  # not in step with the genuine sender's sequence
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self.burst, self.period_s = burst, period_s
        self.sent = 0
        self.statustexts: list = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> _Claimant:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._sock.close()

    def _send(self, msg) -> None:
        self._sock.sendto(bytes(msg.pack(self._mav)), self._addr)
        self._mav.seq = (self._mav.seq + 1) % 256
        self.sent += 1

    def _run(self) -> None:
        kinds = [
            _gcs_heartbeat(mavlink.MAV_STATE_STANDBY),
            mavlink.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1),
            mavlink.MAVLink_command_long_message(
                1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0
            ),
        ]
        for k in range(self.burst):
            self._send(kinds[k % len(kinds)])
            if k % 50 == 49:
                time.sleep(0.005)  # a burst, not a flood: the daemon's socket keeps them all
        while not self._stop.is_set():
            self._send(kinds[0])
            with contextlib.suppress(OSError):  # the timeout: time for the next heartbeat
                data = self._sock.recv(65535)
                for m in self._parser.parse_buffer(data) or []:
                    if m.get_type() == "STATUSTEXT":
                        self.statustexts.append(m)


@e2e
@needs_mavsdk
def test_a_stock_mavsdk_client_flies_while_its_id_is_claimed_on_the_autopilot_port(tmp_path):
    # GIVEN frames claiming MAVSDK's default GCS id (245/190) arriving at Backstop's
    # autopilot port from another local address, before and all through the flight
    with _system(tmp_path) as (ports, _cfg, procs, obs):
        _wait_ready(obs)
        with _Claimant(ports.autopilot, 245, 190, burst=3000, period_s=0.05) as claimant:
            while claimant.sent < claimant.burst:
                time.sleep(0.1)

            async def fly() -> None:
                # WHEN a stock MAVSDK client with that id connects through the planner port,
                # sets its take-off altitude (PARAM_SET), arms, takes off, flies offboard
                # away from the wall and lands
                async with Planner(f"udpout://127.0.0.1:{ports.planner}", log=lambda s: None) as p:
                    await p.take_off()
                    await p.start_offboard()
                    await p.fly(1.5, 180.0, 2.0)
                    await p.land()

            try:
                asyncio.run(asyncio.wait_for(fly(), 90.0))
            except Exception:
                print(log_tails(tmp_path))
                raise
            status = obs.latest("status")
            texts = [t for t in _texts(claimant.statustexts) if "245/190" in t]
        flown = [t for t in obs.truth if t["mode"] == "OFFBOARD"]
        assert procs["daemon"].poll() is None
    summary = json.loads((tmp_path / "summary.json").read_text())
    # THEN the flight happened (every step above waits for its outcome), offboard through
    # Backstop, without a collision
    assert len(flown) > 20, summary
    assert summary["collisions"] == 0
    # AND the id heard on both links was counted and reported once, the claim first
    router = status["counters"]["router"]
    assert router["ids_on_several_endpoints"] >= 1, router
    assert router["ids_reported"] == ["245/190"], router
    assert texts == [
        "Backstop: MAVLink id 245/190 heard on autopilot and planner0: misconfigured or spoofed?"
    ]


@e2e
@needs_mavsdk
def test_killing_the_daemon_mid_flight_holds_and_a_restart_resumes(tmp_path):
    with _system(tmp_path) as (ports, cfg, procs, obs):
        _wait_ready(obs)
        events: dict = {}

        async def stream(p: Planner, stop_event: asyncio.Event) -> None:
            from mavsdk.asyncio.plugins.offboard import VelocityNedYaw

            while not stop_event.is_set():
                with contextlib.suppress(Exception):  # the link is down while the daemon is
                    await p.offboard.set_velocity_ned(VelocityNedYaw(-1.5, 0.0, 0.0, 0.0))
                await asyncio.sleep(0.05)

        async def wait_truth(predicate, timeout_s: float) -> dict | None:
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                t = obs.latest("truth")
                if t is not None and predicate(t):
                    return t
                await asyncio.sleep(0.05)
            return None

        async def fly() -> None:
            async with Planner(f"udpout://127.0.0.1:{ports.planner}", log=lambda s: None) as p:
                await p.take_off()
                await p.start_offboard()
                done = asyncio.Event()
                task = asyncio.create_task(stream(p, done))
                # GIVEN offboard flight south at 1.5 m/s (away from the wall)
                events["moving"] = await wait_truth(lambda t: t["velocity_ned"][0] < -1.0, 15)
                # WHEN the daemon is killed (no clean shutdown)
                stop(procs.pop("daemon"), sig=signal.SIGKILL)
                # THEN PX4's offboard-loss failsafe puts the vehicle in hold, and it stops
                events["hold"] = await wait_truth(lambda t: t["mode"] != "OFFBOARD", 8)
                events["stopped"] = await wait_truth(
                    lambda t: abs(t["velocity_ned"][0]) < 0.3 and t["mode"] != "OFFBOARD", 10
                )
                # WHEN it is restarted THEN setpoints flow again and the flight resumes
                procs["daemon2"] = start_daemon(cfg, tmp_path, "daemon2")
                events["resumed"] = await wait_truth(
                    lambda t: t["mode"] == "OFFBOARD" and t["velocity_ned"][0] < -1.0, 45
                )
                done.set()
                await task

        try:
            asyncio.run(asyncio.wait_for(fly(), 100.0))
        finally:
            print(log_tails(tmp_path))
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert events["moving"] is not None
    assert events["hold"] is not None
    assert events["hold"]["mode"] in ("AUTO.LOITER", "POSCTL")
    assert events["stopped"] is not None
    assert events["resumed"] is not None
    assert summary["autopilot"]["offboard_losses"] >= 1
    assert summary["collisions"] == 0


@e2e
def test_cloud_published_by_a_test_is_used_and_bad_input_is_counted(tmp_path):
    # GIVEN a shim without lidar: the only clouds are the ones this test publishes
    extra = PAPER_PAIR + "[cloud]\nmax_points = 1000\n"
    with _system(tmp_path, shim_extra=["--lidar", "none"], daemon_extra=extra) as (
        ports,
        _cfg,
        procs,
        obs,
    ):
        first = _wait_ready(obs)
        assert first["reason"] in ("no_cloud", "invalid_state", "stale_state")
        key = cloud_key()  # rmw_zenoh convention with the Jazzy type hash

        def publish(points: np.ndarray) -> None:
            stamp = obs.latest("status")["t_vehicle_s"]
            obs.publish(key, encode_pointcloud2(points.astype(np.float32), stamp, "lidar"))

        # WHEN a wall 3 m ahead (sensor FLU) is published THEN it is accepted and indexed
        ys, zs = np.meshgrid(np.linspace(-2, 2, 21), np.linspace(-1, 1, 11))
        wall = np.stack([np.full(ys.size, 3.0), ys.ravel(), zs.ravel()], axis=1)
        # (re-published until seen: the daemon's subscription reaches this session a moment
        # after the session sees the daemon's status)
        doc = None
        for _ in range(20):
            publish(wall)
            doc = obs.wait(
                "status",
                lambda d: d["counters"]["cloud"]["accepted"] >= 1 and d["nearest_m"] is not None,
                0.5,
            )
            if doc is not None:
                break
        assert doc is not None, log_tails(tmp_path)
        assert doc["cloud_points"] > 100
        assert doc["nearest_m"] is not None
        assert doc["nearest_m"] == pytest.approx(3.0, abs=0.15)
        # WHEN a cmd_vel Twist arrives over Zenoh (rmw_zenoh key, Humble-style hash)
        twist_key = rmw_zenoh_key(0, "cmd_vel", "geometry_msgs/msg/Twist", "TypeHashNotSupported")
        obs.publish(twist_key, encode_twist(np.array([0.5, 0.0, 0.0]), np.zeros(3)))
        # THEN it becomes the command
        doc = obs.wait("status", lambda d: d["counters"]["command"]["twist"] >= 1, 10)
        assert doc is not None, log_tails(tmp_path)
        assert doc["command_source"] == "zenoh"
        # WHEN garbage, an oversized cloud and an all-NaN cloud arrive
        # (spaced out: the daemon keeps only the newest queued scan, superseding older ones)
        obs.publish(key, b"\x00\x01\x02not a cloud")
        time.sleep(0.3)
        publish(np.ones((1500, 3)))
        time.sleep(0.3)
        publish(np.full((10, 3), np.nan))
        # AND garbage MAVLink and an unfiltered setpoint kind reach the planner port
        planner = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            planner.sendto(b"\xfd\x09garbage-bytes-not-mavlink", ("127.0.0.1", ports.planner))
            mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
            accel = mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 1, 0x0C38, 0, 0, 0, 0, 0, 0, 1.0, 0.0, 0.0, 0, 0
            )
            planner.sendto(bytes(accel.pack(mav)), ("127.0.0.1", ports.planner))
        finally:
            planner.close()

        def counted(d: dict) -> bool:
            c = d["counters"]
            mav_bad = sum(
                v for k, v in c["mavlink"]["planner0"].items() if k not in ("frames", "bytes")
            )
            return (
                c["cloud"]["malformed"] >= 1
                and c["cloud"]["oversized"] >= 1
                and c["cloud"]["non_finite"] >= 1
                and mav_bad >= 1
                and c["command"]["dropped_other"] >= 1
            )

        # THEN each is rejected and counted, the last good cloud is kept, the daemon lives on
        doc = obs.wait("status", counted, 10)
        assert doc is not None, json.dumps(obs.latest("status")["counters"])
        assert doc["cloud_points"] > 100
        assert procs["daemon"].poll() is None
        later = obs.wait("status", lambda d: d["_rx"] > doc["_rx"] + 0.5, 5)
        assert later is not None
        assert later["ready"]
        assert math.isfinite(later["uptime_s"])


@pytest.mark.parametrize("offboard", [True, False])
def test_the_sent_setpoint_reaches_the_integral_observer(offboard):
    # GIVEN PX4 hovering, its integral reconstructed once (as above), in offboard or in Hold
    rt = fake_runtime()
    ap = Peer(1, 1)
    mode = 6 << 16 if offboard else (4 << 16) | (3 << 24)
    rt._handle("autopilot", ap(mavlink.MAVLink_heartbeat_message(2, 12, 0x81, mode, 4, 3)), 0.0)
    for k in range(51):
        t = 0.02 * k
        rt._handle("autopilot", ap(odometry(t)), t)
        if k >= 25:  # the daemon streams setpoints at 50 Hz
            with_far_wall(rt, t)
            rt.control_step(t)
    rt._handle("autopilot", ap(_position_target(1.0, (0.8, -0.3, 0.5))), 1.0)
    rt.links["autopilot"].messages()
    # WHEN the control steps send PX4 its setpoints for 1 s more while ODOMETRY keeps coming
    # and POSITION_TARGET_LOCAL_NED does not (the stream cut)
    for k in range(51, 101):
        t = 0.02 * k
        rt._handle("autopilot", ap(odometry(t)), t)
        with_far_wall(rt, t)
        rt.control_step(t)
    # THEN each setpoint sent reached the observer, as PX4 gets it (NED), flown only in
    # offboard (a repeat is not stored: the observer keeps the changes)
    sent = [
        m
        for m in rt.links["autopilot"].messages()
        if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    ]
    assert len(sent) == 50
    assert rt.state.integral.counters["setpoints"] == 26 + 50
    last = rt.state.integral._sent[-1]
    if offboard:
        m = sent[-1]
        held = not (m.type_mask & 0x7)  # position given: a hold
        expect = (m.x, m.y, m.z) if held else (m.vx, m.vy, m.vz)
        np.testing.assert_allclose(last.vec, expect, atol=1e-5)
        assert last.kind == (2 if held else 1)
    else:
        assert last.kind == 0  # PX4 flies its own: unknown here
    # AND the state's interval is dead-reckoned with them in offboard: after 1 s without the
    # stream it is still tight (PX4 holds what was sent), otherwise it has grown to about
    # the prior (g tan 45 deg horizontally: anything PX4 may fly)
    half = rt.state.state.integral_half_width_mps2
    if offboard:
        assert np.all(half[:2] < 0.3)
    else:
        assert np.all(half[:2] > 3.0)


@pytest.mark.parametrize("keep_clouds", [True, False])
def test_the_decision_log_keeps_clouds_unless_told_not_to(tmp_path, keep_clouds):
    from companion.decision_log import DecisionLogWriter, read_log

    # GIVEN a runtime whose decision log keeps its clouds, or (log.decision_log_clouds =
    # false) only its steps
    rt = fake_runtime(f"[log]\ndecision_log_clouds = {str(keep_clouds).lower()}\n")
    assert rt.cfg.log.decision_log_clouds is keep_clouds
    path = tmp_path / "decisions.bdl"
    rt._decision_log = DecisionLogWriter(path)
    # WHEN a pose and a scan arrive
    rt._handle("autopilot", Peer(1, 1)(odometry(10.0)), rt.local_s())
    rt._ingest_cloud(encode_pointcloud2(np.array([[5.0, 0.0, 0.0]]), 10.0))
    assert rt.clouds.counters["accepted"] == 1, rt.clouds.counters
    rt._decision_log.close()
    # THEN the log holds the cloud the filter will use, or no cloud at all
    clouds = [r for r in read_log(path) if r["kind"] == "cloud"]
    assert len(clouds) == (1 if keep_clouds else 0)
