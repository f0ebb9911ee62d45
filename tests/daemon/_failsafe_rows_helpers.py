"""Processes and peers for ``test_e2e_failsafe_rows``: a lidar-less shim behind a
:class:`SetpointRelay`, ``backstop run`` with ``--set`` overrides, a test-published far
cloud and a raw pymavlink planner (exact control over when setpoints stop)."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sitl_shim.pointcloud2 import encode_pointcloud2
from sitl_shim.zenoh_io import cloud_key
from tests.daemon._e2e_helpers import Observer, relayed_system

#: MAV_FRAME_LOCAL_NED, and a type mask that uses only vx, vy, vz (+ yaw rate ignored)
_FRAME_LOCAL_NED = 1
_VELOCITY_ONLY_MASK = 0x05C7


def system(tmp: Path, daemon_set: list[str] = ()):
    """Shim (``--lidar none``) -> relay -> daemon (paper pair, ``--set`` each of
    ``daemon_set``); yields (ports, observer, relay) once the daemon reports a state."""
    return relayed_system(tmp, daemon_set, shim_extra=("--gains", "paper", "--lidar", "none"))


class Repeater:
    """Calls ``fn()`` every ``period_s`` on a thread until stopped; ``last_s`` is the
    monotonic time just after the newest call returned."""

    def __init__(self, fn, period_s: float) -> None:
        self._fn = fn
        self._period_s = period_s
        self._stop = threading.Event()
        self.last_s: float | None = None
        self.calls = 0
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            with contextlib.suppress(Exception):
                self._fn()
                self.last_s = time.monotonic()
                self.calls += 1
            self._stop.wait(self._period_s)

    def start(self) -> Repeater:
        self._thread.start()
        return self

    def stop(self) -> float | None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        return self.last_s


class RawPlanner:
    """A planner that sends SET_POSITION_TARGET_LOCAL_NED velocities with pymavlink."""

    def __init__(self, planner_port: int) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._addr = ("127.0.0.1", planner_port)
        self._mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
        self._t0 = time.monotonic()

    def send_velocity(self, vn_mps: float, ve_mps: float = 0.0, vd_mps: float = 0.0) -> None:
        msg = mavlink.MAVLink_set_position_target_local_ned_message(
            int(1e3 * (time.monotonic() - self._t0)), 1, 1, _FRAME_LOCAL_NED,
            _VELOCITY_ONLY_MASK, 0, 0, 0, vn_mps, ve_mps, vd_mps, 0, 0, 0, 0, 0,
        )  # fmt: skip
        self._sock.sendto(bytes(msg.pack(self._mav)), self._addr)
        self._mav.seq = (self._mav.seq + 1) % 256

    def close(self) -> None:
        self._sock.close()


def far_wall_publisher(obs: Observer, distance_m: float = 10.0):
    """A function publishing a wall ``distance_m`` ahead (sensor frame), stamped with the
    daemon's newest vehicle time, so the filter has a fresh cloud and nothing near (inside
    the daemon's default 20 m crop: points beyond it are dropped)."""
    ys, zs = np.meshgrid(np.linspace(-3, 3, 13), np.linspace(-2, 2, 9))
    wall = np.stack([np.full(ys.size, distance_m), ys.ravel(), zs.ravel()], axis=1)
    wall = wall.astype(np.float32)
    key = cloud_key()

    def publish() -> None:
        doc = obs.latest("status")
        if doc is None or doc.get("t_vehicle_s") is None:
            return
        obs.publish(key, encode_pointcloud2(wall, doc["t_vehicle_s"], "lidar"))

    return publish


def speed_mps(sp) -> float:
    return float(np.sqrt(sp[1] ** 2 + sp[2] ** 2 + sp[3] ** 2))
