"""Helpers for the shim's MAVLink, simulation and process tests (H4's part)."""

from __future__ import annotations

import signal
import socket
import subprocess
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from sitl_shim.harness.processes import free_port, free_ports, start_process, stop_process_group

GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190


class MavClient:
    """A GCS-side pymavlink codec wired to a ``Simulation`` link, on the simulated clock."""

    def __init__(self, sim, link: int = 0) -> None:
        self.sim = sim
        self.link = link
        self.mav = mavlink.MAVLink(None, srcSystem=GCS_SYSTEM_ID, srcComponent=GCS_COMPONENT_ID)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.received: list = []

    def encode(self, msg) -> bytes:
        data = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def send(self, msg) -> None:
        self.sim.handle_mavlink(self.encode(msg), self.link)

    def send_bytes(self, data: bytes) -> None:
        self.sim.handle_mavlink(data, self.link)

    def command_long(self, command: int, *params: float, target_system=1, target_component=1):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(
            mavlink.MAVLink_command_long_message(target_system, target_component, command, 0, *p)
        )

    def command_int(self, command: int, p1=0.0, p2=0.0, p3=0.0, p4=0.0, x=0, y=0, z=0.0):
        self.send(
            mavlink.MAVLink_command_int_message(1, 1, 0, command, 0, 0, p1, p2, p3, p4, x, y, z)
        )

    def velocity_setpoint(self, vn: float, ve: float, vd: float, mask=0x05C7, frame=1, **kw):
        self.send(
            mavlink.MAVLink_set_position_target_local_ned_message(
                int(self.sim.t_s * 1000),
                1,
                1,
                frame,
                mask,
                kw.get("x", 0.0),
                kw.get("y", 0.0),
                kw.get("z", 0.0),
                vn,
                ve,
                vd,
                0.0,
                0.0,
                0.0,
                kw.get("yaw", 0.0),
                kw.get("yaw_rate", 0.0),
            )
        )

    def collect(self) -> list:
        """Decode what the vehicle sent since the last call."""
        out = []
        for frame in self.sim.outgoing_mavlink(self.link):
            for msg in self.parser.parse_buffer(frame) or []:
                out.append(msg)
        self.received.extend(out)
        return out

    def run(self, duration_s: float, setpoint=None, rate_hz: float = 20.0) -> list:
        """Advance the simulation, optionally streaming a velocity setpoint; return messages."""
        end = self.sim.t_s + duration_s
        out = []
        while self.sim.t_s < end - 1e-9:
            if setpoint is not None:
                self.velocity_setpoint(*setpoint)
            self.sim.run_until(min(end, self.sim.t_s + 1.0 / rate_hz))
            out.extend(self.collect())
        return out

    def of_type(self, kind: str, messages=None) -> list:
        pool = self.received if messages is None else messages
        return [msg for msg in pool if msg.get_type() == kind]

    def acks(self, command: int, messages=None) -> list:
        return [m for m in self.of_type("COMMAND_ACK", messages) if m.command == command]


def free_tcp_port() -> int:
    return free_port(socket.SOCK_STREAM)


def free_udp_ports(count: int) -> list[int]:
    return free_ports(count, socket.SOCK_DGRAM)


def start_shim(args: list[str], log_path: Path) -> subprocess.Popen:
    """Start ``python -m sitl_shim ARGS`` in its own process group, output to ``log_path``."""
    return start_process(["-m", "sitl_shim", *args], log_path)


def wait_for_start(proc: subprocess.Popen, log_path: Path, timeout_s: float = 40.0) -> None:
    """Wait for the shim's start line (printed once its sockets are bound)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if "sitl-shim: world" in log_path.read_text():
            return
        if proc.poll() is not None:
            raise AssertionError(f"sitl-shim exited early:\n{log_path.read_text()}")
        time.sleep(0.1)
    raise AssertionError(f"sitl-shim did not start in {timeout_s} s:\n{log_path.read_text()}")


def stop_shim(proc: subprocess.Popen, timeout_s: float = 10.0) -> int | None:
    """SIGTERM, wait, then SIGKILL the shim's process group; return its exit code."""
    return stop_process_group(proc, signal.SIGTERM, timeout_s)
