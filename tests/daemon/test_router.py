"""Router: mavlink-router's forwarding rules, loop suppression by frame, ageing, pinning."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from companion.daemon.router import MAX_REPORTS, Router, message_target

ENDPOINTS = ["autopilot", "planner0", "planner1"]
AGE_S = 5.0
WINDOW_S = 0.5


def _router(**kw) -> Router:
    return Router(1, 191, ENDPOINTS, route_max_age_s=AGE_S, duplicate_window_s=WINDOW_S, **kw)


class _Sender:
    """Packs pymavlink messages as one MAVLink system/component does (its own sequence)."""

    def __init__(self, system: int, component: int) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)

    def __call__(self, msg) -> tuple[object, bytes]:
        data = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        parsed = mavlink.MAVLink(None).parse_buffer(data)[0]
        return parsed, data


def _route(r: Router, source: str, frame: tuple[object, bytes], now_s: float) -> list[str] | None:
    """What the runtime does with a frame heard on ``source``: None if it is dropped."""
    msg, raw = frame
    if not r.admit(source, msg.get_srcSystem(), msg.get_srcComponent(), raw, now_s):
        return None
    ts, tc = message_target(msg)
    return sorted(r.destinations(source, ts, tc, now_s))


def _heartbeat(mav_type: int = mavlink.MAV_TYPE_GCS):
    return mavlink.MAVLink_heartbeat_message(mav_type, 8, 0, 0, 4, 3)


def _param_set():
    return mavlink.MAVLink_param_set_message(
        1, 1, b"MIS_TAKEOFF_ALT", 2.5, mavlink.MAV_PARAM_TYPE_REAL32
    )


def _arm():
    return mavlink.MAVLink_command_long_message(
        1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
    )


def test_broadcast_goes_everywhere_but_the_source():
    # GIVEN a router with three endpoints WHEN a GCS heartbeat (no target) arrives on planner0
    r = _router()
    gcs = _Sender(255, 190)
    # THEN it goes to the autopilot and the other planner, not back
    assert _route(r, "planner0", gcs(_heartbeat()), 0.0) == ["autopilot", "planner1"]


def test_targeted_message_goes_only_where_the_target_was_heard():
    # GIVEN the autopilot (1, 1) heard on "autopilot" and a GCS (255, 190) on planner1
    r = _router()
    r.learn("autopilot", 1, 1, 0.0)
    r.learn("planner1", 255, 190, 0.0)
    # WHEN planner0 sends a COMMAND_LONG to (1, 1) THEN only the autopilot gets it
    assert r.destinations("planner0", 1, 1, 0.1) == ["autopilot"]
    # WHEN a target was never heard THEN everything but the source (it may be anywhere)
    assert sorted(r.destinations("planner0", 42, 1, 0.1)) == ["autopilot", "planner1"]
    # WHEN the target lives on the source's own side THEN it is already there: nowhere
    assert r.destinations("planner1", 255, 190, 0.1) == []


def test_message_to_backstop_itself_is_consumed():
    # GIVEN a COMMAND_ACK from the autopilot to Backstop (1, 191) WHEN routed THEN consumed
    r = _router()
    assert r.destinations("autopilot", 1, 191, 0.0) == []
    assert r.consumed == 1


def test_target_system_only_matches_any_component():
    # GIVEN the camera (1, 100) heard on planner1 WHEN a message targets system 1, comp 0
    r = _router()
    r.learn("autopilot", 1, 1, 0.0)
    r.learn("planner1", 1, 100, 0.0)
    # THEN it reaches both places where system 1 lives, never the source
    assert sorted(r.destinations("planner0", 1, 0, 0.0)) == ["autopilot", "planner1"]


def test_a_planner_id_once_heard_on_the_autopilot_link_still_reaches_the_autopilot():
    # GIVEN the autopilot (1, 1), and frames claiming the planner's id (245, 190) heard once
    # on the autopilot endpoint (PX4 forwarding a GCS's radio traffic, or a spoofer)
    r = _router()
    autopilot, planner, claimant = _Sender(1, 1), _Sender(245, 190), _Sender(245, 190)
    claimant.mav.seq = 100  # another sender: its own sequence (the same bytes would be a copy)
    assert _route(r, "autopilot", autopilot(_heartbeat(mavlink.MAV_TYPE_QUADROTOR)), 0.0)
    assert _route(r, "autopilot", claimant(_heartbeat()), 0.1) == ["planner0", "planner1"]
    # WHEN the planner with that id then talks on the planner endpoint
    assert _route(r, "planner0", planner(_heartbeat()), 0.2) == ["autopilot", "planner1"]
    # THEN its PARAM_SET and COMMAND_LONG (to 1/1) reach the autopilot (issue 12: they did not)
    assert _route(r, "planner0", planner(_param_set()), 0.3) == ["autopilot"]
    assert _route(r, "planner0", planner(_arm()), 0.4) == ["autopilot"]
    # AND the answers come back to the planner: PARAM_VALUE is a broadcast, COMMAND_ACK is
    # addressed to 245/190, which lives on planner0 (and on the autopilot link, its source)
    value = mavlink.MAVLink_param_value_message(
        b"MIS_TAKEOFF_ALT", 2.5, mavlink.MAV_PARAM_TYPE_REAL32, 10, 3
    )
    assert _route(r, "autopilot", autopilot(value), 0.5) == ["planner0", "planner1"]
    ack = mavlink.MAVLink_command_ack_message(
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 245, 190
    )
    assert _route(r, "autopilot", autopilot(ack), 0.6) == ["planner0"]
    # AND the id on two links is counted and reported once
    assert r.counters["ids_on_several_endpoints"] == 1
    (text,) = r.take_notices()
    assert "245/190" in text
    assert "autopilot" in text
    assert "planner0" in text
    assert _route(r, "planner0", planner(_heartbeat()), 0.7) == ["autopilot", "planner1"]
    assert r.take_notices() == []
    assert r.reported_several == ["245/190"]


def test_a_frame_that_loops_back_is_forwarded_once():
    # GIVEN a GCS heartbeat on planner0, forwarded to the autopilot and planner1
    r = _router()
    gcs = _Sender(255, 190)
    frame = gcs(_heartbeat())
    assert _route(r, "planner0", frame, 0.0) == ["autopilot", "planner1"]
    # WHEN the same frame comes back on planner1 (a bridge between the two planner links)
    # and then on the autopilot link THEN it is dropped both times, and counted
    assert _route(r, "planner1", frame, 0.01) is None
    assert _route(r, "autopilot", frame, 0.02) is None
    assert r.counters["duplicates"] == 2
    # AND the loop taught nothing: the GCS is still only on planner0, not on two links
    assert r.heard_on(255, 190, 0.03) == {"planner0"}
    assert r.counters["ids_on_several_endpoints"] == 0
    # AND the sender's next frame (next sequence number) is a new frame: forwarded
    assert _route(r, "planner0", gcs(_heartbeat()), 0.04) == ["autopilot", "planner1"]


def test_identical_bytes_after_the_window_are_a_new_frame():
    # GIVEN a frame seen at t = 0 WHEN the same bytes come again just inside the window
    # and once more after it (a sender's sequence wraps every 256 frames)
    r = _router()
    frame = _Sender(255, 190)(_heartbeat())
    assert _route(r, "planner0", frame, 0.0) is not None
    assert _route(r, "planner0", frame, WINDOW_S) is None
    # THEN only the copy inside the window is dropped
    assert _route(r, "planner0", frame, WINDOW_S + 0.01) == ["autopilot", "planner1"]
    # AND with the window off nothing is ever taken for a copy
    off = Router(1, 191, ENDPOINTS, duplicate_window_s=0.0)
    assert _route(off, "planner0", frame, 0.0) == _route(off, "planner0", frame, 0.0)


def test_routes_age_out_after_the_configured_silence():
    # GIVEN a camera (7, 100) heard on planner1 at t = 0
    r = _router()
    r.learn("planner1", 7, 100, 0.0)
    # THEN messages to it go to planner1 only while the route lives (AGE_S inclusive)
    assert r.destinations("autopilot", 7, 100, AGE_S) == ["planner1"]
    # WHEN it has been silent for longer THEN it may be anywhere: every endpoint but the source
    assert sorted(r.destinations("autopilot", 7, 100, AGE_S + 0.01)) == ["planner0", "planner1"]
    # AND pruning forgets it, counted
    r.prune(AGE_S + 0.01)
    assert r.route_ids == 0
    assert r.counters["routes_expired"] == 1
    # AND a frame from it renews the route
    r.learn("planner1", 7, 100, 10.0)
    assert r.destinations("autopilot", 7, 100, 10.0) == ["planner1"]


def test_a_sender_that_moved_after_its_old_route_expired_is_not_on_two_links():
    # GIVEN a planner on planner0 that falls silent WHEN it later talks on planner1
    r = _router()
    r.learn("planner0", 245, 190, 0.0)
    r.learn("planner1", 245, 190, AGE_S + 1.0)
    # THEN it moved: not counted as an id on several links, and routed to planner1 only
    assert r.counters["ids_on_several_endpoints"] == 0
    assert r.take_notices() == []
    assert r.destinations("autopilot", 245, 190, AGE_S + 1.0) == ["planner1"]


def test_pinned_ids_are_dropped_on_other_endpoints_and_counted():
    # GIVEN the autopilot's system 1 pinned to the autopilot link and the planner's 245 to
    # the planner endpoints
    r = _router()
    r.pin(1, ["autopilot"])
    r.pin(245, ["planner0", "planner1"])
    # WHEN frames claim 245 on the autopilot link and 1 on a planner endpoint
    spoof_planner, spoof_autopilot = _Sender(245, 190), _Sender(1, 1)
    for k in range(3):
        assert _route(r, "autopilot", spoof_planner(_heartbeat()), 0.1 * k) is None
    assert _route(r, "planner1", spoof_autopilot(_heartbeat()), 0.3) is None
    # THEN they are dropped and counted, nothing is learned from them
    assert r.counters["pinned_rejected"] == 4
    assert r.heard_on(245, 190, 0.4) == set()
    assert r.heard_on(1, 1, 0.4) == set()
    # AND each (system, endpoint) is reported once
    texts = r.take_notices()
    assert len(texts) == 2
    assert any("245" in t and "autopilot" in t for t in texts)
    assert any("system 1 " in t and "planner1" in t for t in texts)
    # AND on their own endpoints the same ids pass; unpinned ids pass anywhere
    assert _route(r, "autopilot", _Sender(1, 1)(_heartbeat()), 0.5) == ["planner0", "planner1"]
    assert _route(r, "planner0", _Sender(245, 190)(_param_set()), 0.6) == ["autopilot"]
    assert _route(r, "autopilot", _Sender(246, 190)(_heartbeat()), 0.7) is not None


def test_reports_and_tables_stay_bounded_under_a_flood_of_ids():
    # GIVEN a spoofer claiming 600 different ids on two links
    r = _router(max_route_ids=500)
    for k in range(600):
        system, component = 2 + k // 200, k % 200 + 1
        r.learn("autopilot", system, component, 0.0)
        r.learn("planner0", system, component, 0.0)
    # THEN every id on two links is counted, at most MAX_REPORTS are reported (plus one
    # text saying more were only counted), and the table holds at most max_route_ids ids
    assert r.counters["ids_on_several_endpoints"] == 500
    assert r.counters["routes_full"] == 2 * 100
    assert r.route_ids == 500
    texts = r.take_notices()
    assert len(texts) == MAX_REPORTS + 1
    assert "counted" in texts[-1]
    # AND pruning after the silence empties the table
    r.prune(AGE_S + 1.0)
    assert r.route_ids == 0


class _Msg:
    def __init__(self, **kw):
        self.__dict__.update(kw)


def test_message_target_reads_fields_or_broadcast():
    assert message_target(_Msg(target_system=1, target_component=1)) == (1, 1)
    assert message_target(_Msg()) == (0, 0)
    assert message_target(_Msg(target_system=None)) == (0, 0)


def _reference_destinations(heard: list, source: str, ts: int, tc: int, now_s: float) -> set:
    """The forwarding rule read plainly off a list of every (endpoint, system, component,
    time) the router learned: who was heard within the route age."""
    others = {e for e in ENDPOINTS if e != source}
    if ts == 0:
        return others
    live = {
        e for e, s, c, t in heard if s == ts and (tc == 0 or c == tc) and 0.0 <= now_s - t <= AGE_S
    }
    return others & live if live else others


@given(
    st.lists(
        st.tuples(
            st.sampled_from(ENDPOINTS),
            st.integers(2, 6),
            st.integers(1, 3),
            st.integers(0, 6),
            st.integers(0, 3),
            st.floats(0.0, 3.0),
        ),
        min_size=1,
        max_size=40,
    )
)
def test_destinations_follow_the_rule_for_any_traffic(traffic):
    # GIVEN any sequence of messages (source, sender, target, time step) WHEN each is
    # admitted and routed THEN the destinations are the rule's: never the source, every
    # endpoint where the target was heard within the route age, or all others
    r = _router()
    heard: list = []
    now_s = 0.0
    for source, s, c, ts, tc, step_s in traffic:
        now_s += step_s
        r.learn(source, s, c, now_s)
        heard.append((source, s, c, now_s))
        dest = r.destinations(source, ts, tc, now_s)
        assert len(dest) == len(set(dest))
        assert set(dest) == _reference_destinations(heard, source, ts, tc, now_s)
