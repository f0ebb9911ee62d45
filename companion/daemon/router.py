"""MAVLink routing between Backstop's endpoints, as a MAVLink router does (pure; DESIGN §4).

Endpoints are names ("autopilot", "planner0", ...). For every frame a link delivers, the
runtime first asks :meth:`Router.admit` (drop it, or learn its sender), then, for the frames
it forwards, :meth:`Router.destinations`. Nothing here reads a clock: times are the daemon's
monotonic seconds, passed in.

Admission, in this order:

- **Pinned ids.** A system id pinned to some endpoints (``autopilot.system_ids`` to the
  autopilot link, ``planner.allowed_system_ids`` to the planner endpoints) and claimed by a
  frame on any other endpoint: dropped, counted (``pinned_rejected``), reported once per
  (system, endpoint). Without signing a system id is only a claim; pinning is how to say
  which link may make it.
- **The same frame again** (loop suppression). A frame whose exact bytes were already
  admitted in the last ``duplicate_window_s``, on any endpoint, is a copy: a loop (two
  endpoints bridged by something else) or a duplicated datagram. Dropped, counted
  (``duplicates``). The whole frame is compared (system, component, message id, sequence,
  payload, checksum, signature), so two different frames are never taken for one; a genuine
  sender repeats identical bytes only after its sequence number wraps (256 frames), with the
  same content, inside the window.
- **Learning.** The sender (system, component) is heard on this endpoint now. A route lives
  ``route_max_age_s`` after the sender's last frame on that endpoint, so a system that moved
  or went quiet is not routed to its old place forever. A sender heard on a second endpoint
  while its route on the first is alive is counted (``ids_on_several_endpoints``) and
  reported once (:meth:`take_notices`): usually a misconfiguration (PX4 forwards a GCS's
  radio traffic onto the autopilot link) or a spoof.

Forwarding (``destinations``), mavlink-router's rules:

- a message addressed to Backstop itself (its system and component) is consumed;
- a message with a target system (component 0 = any component) goes to every endpoint where
  the target has a live route, except the source; to every endpoint but the source if it has
  none (never heard, or aged out: the first commands to an autopilot not yet heard arrive);
- a broadcast (no target, or target system 0) goes to every endpoint but its source.

Where the sender itself was heard plays no part: it used to ("never to an endpoint the
sender was heard on"), and a planner id heard once on the autopilot link could then never
reach the autopilot again (issue 12).

Which messages are not forwarded at all (the planner's setpoints, which Backstop replaces by
its own) is the runtime's decision, not the router's. Every table here is bounded: routes by
the id space and ageing (:meth:`Router.prune`), recent frames by ``max_recent_frames``,
reports by :data:`MAX_REPORTS`.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable

__all__ = ["MAX_REPORTS", "ROUTER_COUNTERS", "Router", "message_target"]

#: Counters of :attr:`Router.counters` (all start at 0).
ROUTER_COUNTERS = (
    "consumed",  # messages addressed to Backstop itself
    "duplicates",  # frames seen again within the duplicate window (loops), dropped
    "pinned_rejected",  # frames claiming a system id pinned to other endpoints, dropped
    "ids_on_several_endpoints",  # a sender heard on a second endpoint while alive on another
    "routes_expired",  # routes removed after route_max_age_s of silence
    "routes_full",  # a new sender not learned: the table held max_route_ids already
)

#: At most this many ids are reported (STATUSTEXT) per kind of report; a spoofer cycling
#: through ids is counted, not allowed to flood the planners with texts.
MAX_REPORTS = 16


def message_target(msg) -> tuple[int, int]:
    """(target_system, target_component) of a pymavlink message; (0, 0) for broadcasts."""
    ts = getattr(msg, "target_system", 0)
    tc = getattr(msg, "target_component", 0)
    try:
        return int(ts or 0), int(tc or 0)
    except (TypeError, ValueError):
        return 0, 0


class Router:
    """Admits frames, learns routes and answers ``destinations`` (see the module docstring).

    Args:
        own_system, own_component: Backstop's own ids (messages to them are consumed).
        endpoints: endpoint names known at start (more with :meth:`add_endpoint`).
        route_max_age_s: a route lives this long after its sender's last frame, s.
        duplicate_window_s: frames repeated within this long are dropped, s; 0 = off.
        max_recent_frames: bound on the frames remembered for the duplicate window.
        max_route_ids: bound on the (system, component) ids in the table (a real network has
            tens; a spoofer cycling through ids fills it, then new ids are counted, not
            learned, until :meth:`prune` frees room: messages to them go everywhere).
    """

    def __init__(
        self,
        own_system: int,
        own_component: int,
        endpoints: Iterable[str],
        *,
        route_max_age_s: float = 5.0,
        duplicate_window_s: float = 0.5,
        max_recent_frames: int = 16384,
        max_route_ids: int = 1024,
    ) -> None:
        self.own = (int(own_system), int(own_component))
        self.endpoints: list[str] = []
        for name in endpoints:
            self.add_endpoint(name)
        self.route_max_age_s = float(route_max_age_s)
        self.duplicate_window_s = float(duplicate_window_s)
        self.max_recent_frames = int(max_recent_frames)
        self.max_route_ids = int(max_route_ids)
        self.route_ids = 0  # (system, component) keys in the table
        # system -> component -> endpoint -> last heard (s): indexed by system first, so a
        # message to "any component" of a system looks at that system's components only.
        self._routes: dict[int, dict[int, dict[str, float]]] = {}
        self._pins: dict[int, frozenset[str]] = {}
        # Frames admitted within the window, oldest first (each at most once: a copy is
        # dropped, never remembered again), and the same frames as a set for lookup.
        self._recent: deque[tuple[float, bytes]] = deque()
        self._recent_set: set[bytes] = set()
        self.counters: dict[str, int] = dict.fromkeys(ROUTER_COUNTERS, 0)
        self._reported_several: set[tuple[int, int]] = set()
        self._reported_pinned: set[tuple[int, str]] = set()
        self._overflowed: set[str] = set()
        self._notices: list[str] = []

    @property
    def consumed(self) -> int:
        return self.counters["consumed"]

    def add_endpoint(self, name: str) -> None:
        if name not in self.endpoints:
            self.endpoints.append(name)

    def pin(self, system: int, endpoints: Iterable[str]) -> None:
        """Only ``endpoints`` may carry frames from ``system``; other endpoints' are dropped."""
        self._pins[int(system)] = frozenset(endpoints)

    # ------------------------------------------------------------------ admission
    def admit(self, source: str, system: int, component: int, frame: bytes, now_s: float) -> bool:
        """True if the frame heard on ``source`` is to be handled (its sender then learned);
        False if it is dropped (pinned id on the wrong endpoint, or a repeated frame)."""
        system, component = int(system), int(component)
        allowed = self._pins.get(system)
        if allowed is not None and source not in allowed:
            self.counters["pinned_rejected"] += 1
            self._report_pinned(system, source, allowed)
            return False
        if self._seen_recently(frame, now_s):
            self.counters["duplicates"] += 1
            return False
        self.learn(source, system, component, now_s)
        return True

    def _seen_recently(self, frame: bytes, now_s: float) -> bool:
        """Whether ``frame`` was admitted within the window; remembers it if not."""
        if self.duplicate_window_s <= 0.0:
            return False
        oldest_s = now_s - self.duplicate_window_s
        recent = self._recent
        while recent and (recent[0][0] < oldest_s or len(recent) >= self.max_recent_frames):
            self._recent_set.discard(recent.popleft()[1])
        if frame in self._recent_set:
            return True
        recent.append((now_s, frame))
        self._recent_set.add(frame)
        return False

    def learn(self, endpoint: str, system: int, component: int, now_s: float) -> None:
        """``(system, component)`` was heard on ``endpoint`` at ``now_s``."""
        components = self._routes.setdefault(int(system), {})
        heard = components.get(int(component))
        if heard is None:
            if self.route_ids >= self.max_route_ids:
                self.counters["routes_full"] += 1
                return
            heard = components[int(component)] = {}
            self.route_ids += 1
        if not self._alive(heard.get(endpoint, -math.inf), now_s):
            others = [e for e, t in heard.items() if e != endpoint and self._alive(t, now_s)]
            if others:
                self.counters["ids_on_several_endpoints"] += 1
                self._report_several(int(system), int(component), [*others, endpoint])
        heard[endpoint] = now_s

    def _alive(self, heard_s: float, now_s: float) -> bool:
        return now_s - heard_s <= self.route_max_age_s

    # ------------------------------------------------------------------ queries
    def heard_on(self, system: int, component: int, now_s: float) -> set[str]:
        """Endpoints with a live route to ``(system, component)``; component 0 = any."""
        components = self._routes.get(int(system))
        if not components:
            return set()
        if component:
            chosen = [components.get(int(component), {})]
        else:
            chosen = list(components.values())
        return {e for heard in chosen for e, t in heard.items() if self._alive(t, now_s)}

    def destinations(
        self, source: str, target_system: int, target_component: int, now_s: float
    ) -> list[str]:
        """Endpoints a message heard on ``source`` goes to (see the module docstring)."""
        ts, tc = int(target_system), int(target_component)
        if (ts, tc) == self.own:
            self.counters["consumed"] += 1
            return []
        others = [e for e in self.endpoints if e != source]
        if ts == 0:
            return others
        where = self.heard_on(ts, tc, now_s)
        if not where:
            return others
        return [e for e in others if e in where]

    # ------------------------------------------------------------------ upkeep
    def prune(self, now_s: float) -> None:
        """Forget routes older than ``route_max_age_s`` (the runtime calls this about once
        a second, so the table holds what is alive, not every id ever claimed)."""
        for system in list(self._routes):
            components = self._routes[system]
            for component in list(components):
                heard = components[component]
                for endpoint in [e for e, t in heard.items() if not self._alive(t, now_s)]:
                    del heard[endpoint]
                    self.counters["routes_expired"] += 1
                if not heard:
                    del components[component]
                    self.route_ids -= 1
            if not components:
                del self._routes[system]

    def take_notices(self) -> list[str]:
        """The reports (STATUSTEXT texts) made since the last call."""
        out, self._notices = self._notices, []
        return out

    def _report_several(self, system: int, component: int, endpoints: list[str]) -> None:
        self._report_once(
            self._reported_several,
            (system, component),
            "ids on several links",
            lambda: (
                f"Backstop: MAVLink id {system}/{component} heard on "
                f"{' and '.join(endpoints)}: misconfigured or spoofed?"
            ),
        )

    def _report_pinned(self, system: int, source: str, allowed: frozenset[str]) -> None:
        self._report_once(
            self._reported_pinned,
            (system, source),
            "pinned ids dropped",
            lambda: (
                f"Backstop: frames claiming system {system} on {source} dropped (pinned "
                f"to {', '.join(sorted(allowed)) or 'no endpoint'})"
            ),
        )

    def _report_once(self, reported: set, key, kind: str, make_text) -> None:
        """One text per key, for at most :data:`MAX_REPORTS` keys of a kind; then one text
        saying that more are only counted."""
        if key in reported:
            return
        if len(reported) >= MAX_REPORTS:
            if kind not in self._overflowed:
                self._overflowed.add(kind)
                self._notices.append(f"Backstop: more {kind}: counted, not reported")
            return
        reported.add(key)
        self._notices.append(make_text())

    @property
    def reported_several(self) -> list[str]:
        """The ids reported as heard on several endpoints, as "system/component"."""
        return [f"{s}/{c}" for s, c in sorted(self._reported_several)]
