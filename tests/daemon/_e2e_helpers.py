"""Processes for the daemon's end-to-end tests: sitl-shim + backstop run over loopback."""

from __future__ import annotations

import asyncio
import contextlib
import copy
import json
import signal
import subprocess
import threading
import time
from pathlib import Path

import zenoh

from sitl_shim.harness.bench_latency import PAPER_PAIR, SetpointRelay
from sitl_shim.harness.processes import (
    Ports,  # noqa: F401 - shared with the tests
    stop_process_group,
)
from sitl_shim.harness.processes import start_process as start

#: how long the tests wait for a started daemon to report a vehicle state
READY_TIMEOUT_S = 40.0


def log_tails(tmp: Path) -> str:
    """The last 3000 characters of the shim's and each daemon's log in ``tmp``, for a failure."""
    out = []
    for p in [tmp / "shim.log", *sorted(tmp.glob("daemon*.log"))]:
        if p.exists():
            out.append(f"--- {p.name}\n" + p.read_text()[-3000:])
    return "\n".join(out)


def daemon_config(ports: Ports, path: Path, extra: str = "", planner_extra: str = "") -> Path:
    """A TOML config for the ports; ``extra`` adds sections, ``planner_extra`` [planner] keys."""
    path.write_text(
        f"""
[autopilot]
url = "udpin:127.0.0.1:{ports.autopilot}"
[planner]
endpoints = ["udpin:127.0.0.1:{ports.planner}"]
{planner_extra}
[zenoh]
connect = ["tcp/127.0.0.1:{ports.shim_zenoh}"]
listen = ["tcp/127.0.0.1:{ports.daemon_zenoh}"]
multicast_scouting = false
{extra}
"""
    )
    return path


def start_shim(
    ports: Ports, tmp: Path, world: str = "wall", extra: list[str] = ()
) -> subprocess.Popen:
    return start(
        [
            "-m", "sitl_shim", "--world", world,
            "--api-port", str(ports.autopilot), "--api-bind-port", str(ports.shim_bind),
            "--no-gcs", "--zenoh-listen", f"tcp/127.0.0.1:{ports.shim_zenoh}",
            "--summary", str(tmp / "summary.json"), "--duration", "300", *extra,
        ],
        tmp / "shim.log",
    )  # fmt: skip


def start_daemon(config: Path, tmp: Path, name: str = "daemon") -> subprocess.Popen:
    return start(["-m", "companion.daemon.runtime", "--config", str(config)], tmp / f"{name}.log")


def wait_ready(obs: Observer, daemon: subprocess.Popen, tmp: Path) -> dict:
    """Wait (READY_TIMEOUT_S at most, while the daemon runs) for its first status with a
    vehicle state; fail the test with the logs if none comes."""
    ready = None
    end = time.monotonic() + READY_TIMEOUT_S
    while ready is None and time.monotonic() < end and daemon.poll() is None:
        ready = obs.wait(
            "status", lambda d: d.get("ready") and d.get("state_age_s") is not None, 0.5
        )
    assert ready is not None, "the daemon never reported a state\n" + log_tails(tmp)
    return ready


async def wait_for(predicate, timeout_s: float, poll_s: float = 0.02):
    """The first truthy value of predicate() within timeout_s (polled), else None."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        await asyncio.sleep(poll_s)
    return None


@contextlib.contextmanager
def relayed_system(tmp: Path, daemon_set=(), config_extra: str = PAPER_PAIR, shim_extra=()):
    """Shim (``shim_extra``) -> :class:`SetpointRelay` -> daemon (``config_extra`` in its
    config, ``--set`` each of ``daemon_set``); yields (ports, observer, relay) once the daemon
    reports a state."""
    ports = Ports()
    relay = SetpointRelay(ports.autopilot).start()
    shim_ports = copy.copy(ports)
    shim_ports.autopilot = relay.shim_port  # the shim talks to the relay
    cfg = daemon_config(ports, tmp / "backstop.toml", config_extra)
    args = ["-m", "companion.daemon.runtime", "--config", str(cfg)]
    for kv in daemon_set:
        args += ["--set", kv]
    procs = []
    obs = None
    try:
        procs.append(start_shim(shim_ports, tmp, extra=list(shim_extra)))
        procs.append(start(args, tmp / "daemon.log"))
        time.sleep(0.5)
        obs = Observer(ports)
        wait_ready(obs, procs[1], tmp)
        yield ports, obs, relay
    finally:
        if obs is not None:
            obs.close()
        for p in reversed(procs):
            stop(p)
        relay.close()


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout_s: float = 10.0):
    """Signal the process group, wait, then SIGKILL; return the exit code."""
    return stop_process_group(proc, sig, timeout_s)


class Observer:
    """A Zenoh session connected to the shim and the daemon: ``sim/truth`` and the status."""

    def __init__(self, ports: Ports) -> None:
        cfg = {
            "mode": "peer",
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "connect": {
                "endpoints": [
                    f"tcp/127.0.0.1:{ports.shim_zenoh}",
                    f"tcp/127.0.0.1:{ports.daemon_zenoh}",
                ]
            },
        }
        self._session = zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
        self._lock = threading.Lock()
        self.truth: list[dict] = []
        self.status: list[dict] = []
        self._subs = [
            self._session.declare_subscriber("sim/truth", self._on("truth")),
            self._session.declare_subscriber("backstop/status", self._on("status")),
        ]

    def _on(self, which: str):
        def cb(sample) -> None:
            doc = json.loads(sample.payload.to_bytes())
            doc["_rx"] = time.monotonic()
            with self._lock:
                getattr(self, which).append(doc)

        return cb

    def latest(self, which: str) -> dict | None:
        with self._lock:
            items = getattr(self, which)
            return items[-1] if items else None

    def since(self, which: str, t_mono: float) -> list[dict]:
        with self._lock:
            return [d for d in getattr(self, which) if d["_rx"] >= t_mono]

    def wait(self, which: str, predicate, timeout_s: float) -> dict | None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            d = self.latest(which)
            if d is not None and predicate(d):
                return d
            time.sleep(0.05)
        return None

    def publish(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        self._session.put(key, payload, attachment=attachment)

    def close(self) -> None:
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        self._session.close()
