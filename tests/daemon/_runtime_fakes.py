"""In-process fakes for the runtime's tests: links that keep what is sent, peers that
encode MAVLink as the autopilot or a planner would, a runtime wired to them (no sockets,
injected time), and the state and cloud a step needs."""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink


class FakeLink:
    """A datagram link that keeps every datagram sent (``sent``; ``messages()`` parses them)."""

    datagram = True
    connected = True

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def send(self, data: bytes) -> bool:
        self.sent.append(bytes(data))
        return True

    def messages(self) -> list:
        parser = mavlink.MAVLink(None)
        out = []
        for data in self.sent:
            out.extend(parser.parse_buffer(data) or [])
        self.sent.clear()
        return out


class Peer:
    """Encodes MAVLink as the autopilot (1, 1) or a planner (245, 190) would."""

    def __init__(self, system: int, component: int) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)

    def __call__(self, msg) -> bytes:
        data = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return data


def fake_runtime(extra: str = "", planner_extra: str = ""):
    """A Runtime on fake links "autopilot" and "planner0"; ``extra`` adds TOML sections,
    ``planner_extra`` [planner] keys."""
    from companion.codecs.mavlink_codec import MavlinkCodec
    from companion.config import load_config_text
    from companion.daemon.runtime import Runtime

    planner = '[planner]\nendpoints = ["udpin:127.0.0.1:14541"]\n' + planner_extra + "\n"
    rt = Runtime(load_config_text(planner + extra))
    rt.links = {"autopilot": FakeLink(), "planner0": FakeLink()}
    rt.codecs = {name: MavlinkCodec(1, 191) for name in rt.links}
    rt.router.add_endpoint("planner0")
    rt._pin_system_ids()  # as start() does once the endpoints exist
    rt.filter.warm_up()  # as start() does: the first step must not pay for compilation
    rt.deadline_s = 10.0  # a loaded CI machine must not turn these into deadline tests
    return rt


def odometry(t_s: float, north_m: float = 0.0, pitch_rad: float = 0.0):
    q = [math.cos(pitch_rad / 2.0), 0.0, math.sin(pitch_rad / 2.0), 0.0]
    return mavlink.MAVLink_odometry_message(
        int(t_s * 1e6), 1, 12, north_m, 0.0, -2.0, q, 0.0, 0.0, 0.0,
        0.0, 0.0, 0.0, [0.0] * 21, [0.0] * 21, 0, 0, 100,
    )  # fmt: skip


def velocity(vn: float):
    return mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 0x05C7, 0, 0, 0, vn, 0, 0, 0, 0, 0, 0, 0
    )


def with_far_wall(rt, stamp_s: float) -> None:
    """A wall 30 m north of the origin as the runtime's cloud, stamped ``stamp_s``."""
    from companion.core.decision import CloudSnapshot
    from companion.core.spatial_index import PointIndex

    ys, zs = np.meshgrid(np.linspace(-3, 3, 13), np.linspace(-3, 3, 13))
    wall = np.stack([np.full(ys.size, 30.0), ys.ravel(), zs.ravel()], axis=1)
    rt._snapshot = (1, CloudSnapshot(stamp_s, PointIndex.build(wall)))
