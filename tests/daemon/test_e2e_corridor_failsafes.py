"""End to end over loopback (``sitl-shim`` + ``backstop run`` + a MAVSDK planner, ``e2e``):
a corridor flown at most of the commanded speed, and the stale-state fail-safe.

Pairing as in ``test_runtime_e2e``: the shim flies with its paper gains and the daemon
predicts with the ``paper`` preset (same airframe model on both sides of the wire).
Clearances and speeds come from the shim's ground truth (``sim/truth``, ``--summary``). The
stale-state test puts :class:`SetpointRelay` between the shim and the daemon: it stops
forwarding the state streams mid-flight and records what Backstop sends to PX4.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import importlib.util
import json
import math
import time

import pytest

from sitl_shim.harness.bench_latency import SetpointRelay
from sitl_shim.harness.planner import Planner
from tests.daemon._e2e_helpers import (
    PAPER_PAIR,
    Observer,
    Ports,
    daemon_config,
    log_tails,
    start_daemon,
    start_shim,
    stop,
    wait_for,
    wait_ready,
)

pytestmark = [
    pytest.mark.e2e,
    pytest.mark.skipif(
        importlib.util.find_spec("mavsdk") is None, reason="MAVSDK-Python is not installed"
    ),
]

HARD_MARGIN_M = 0.2
CORRIDOR_SPEED_MPS = 4.0
CORRIDOR_FLIGHT_S = 9.0
#: mean actual north speed / commanded speed, from 1 s after the command to its end; measured
#: 0.82-0.84 with this pairing on a 2-core machine, idle or with both cores kept busy by
#: other processes. It was 0.60-0.77 (0.64 failed CI) while scans were transformed with the
#: newest pose before their stamp: the pitching vehicle's floor and ceiling landed tilted,
#: read as ramps ahead (fixed by cloud.pose_wait_s; test_a_scan_waits_for_the_pose_...)
MIN_SPEED_RETENTION = 0.7


@contextlib.contextmanager
def _system(tmp, world: str, relay: bool = False):
    """Shim + daemon (+ the relay between them); yields (ports, observer, relay)."""
    ports = Ports()
    shim_ports = ports
    rel = None
    if relay:
        rel = SetpointRelay(ports.autopilot).start()
        shim_ports = copy.copy(ports)
        shim_ports.autopilot = rel.shim_port  # the shim talks to the relay
    cfg = daemon_config(ports, tmp / "backstop.toml", PAPER_PAIR)
    procs = []
    obs = None
    try:
        procs.append(start_shim(shim_ports, tmp, world=world, extra=["--gains", "paper"]))
        procs.append(start_daemon(cfg, tmp))
        time.sleep(0.5)
        obs = Observer(ports)
        wait_ready(obs, procs[1], tmp)
        yield ports, obs, rel
    finally:
        if obs is not None:
            obs.close()
        for p in reversed(procs):
            stop(p)
        if rel is not None:
            rel.close()


async def _stream(p: Planner, velocity_ned, done: asyncio.Event, period_s: float = 0.05):
    from mavsdk.asyncio.plugins.offboard import VelocityNedYaw

    while not done.is_set():
        with contextlib.suppress(Exception):
            await p.offboard.set_velocity_ned(VelocityNedYaw(*velocity_ned(), 0.0))
        await asyncio.sleep(period_s)


def test_corridor_is_flown_at_most_of_the_commanded_speed(tmp_path):
    # GIVEN the 1.5 m wide, 3 m high corridor ahead (north), the vehicle at mid-height
    with _system(tmp_path, "corridor") as (ports, obs, _):

        async def fly() -> tuple[float, float]:
            async with Planner(f"udpout://127.0.0.1:{ports.planner}", log=lambda s: None) as p:
                await p.take_off(altitude_m=1.5)
                await p.start_offboard()
                # WHEN the planner commands 4 m/s along the corridor axis for 9 s
                t0 = time.monotonic()
                await p.fly(CORRIDOR_SPEED_MPS, 0.0, CORRIDOR_FLIGHT_S)
                t1 = time.monotonic()
                await p.offboard.set_velocity_ned(_zero())
                return t0, t1

        try:
            t0, t1 = asyncio.run(asyncio.wait_for(fly(), 60.0))
        except Exception:
            print(log_tails(tmp_path))
            raise
        flown = [t for t in obs.since("truth", t0) if t["_rx"] <= t1]
        status = obs.latest("status")
    summary = json.loads((tmp_path / "summary.json").read_text())
    # THEN nothing was hit, and while Backstop was in control the ground-truth clearance
    # stayed at or above the hard margin
    assert summary["collisions"] == 0, summary
    offboard = [t for t in flown if t["mode"] == "OFFBOARD" and t["clearance_m"] is not None]
    assert len(offboard) > 100, len(offboard)  # 20 Hz truth over 9 s
    min_clearance = min(t["clearance_m"] for t in offboard)
    assert min_clearance >= HARD_MARGIN_M, (min_clearance, summary)
    # AND it went well into the corridor (its entrance is 3 m north of the start)
    north = [t["position_ned"][0] for t in offboard]
    assert max(north) > 15.0, max(north)
    # AND kept most of the commanded speed: mean actual speed along the axis over the mean
    # commanded one (the first second, accelerating from hover, is left out)
    cruise = [t for t in offboard if t["_rx"] >= t0 + 1.0]
    retention = sum(t["velocity_ned"][0] for t in cruise) / len(cruise) / CORRIDOR_SPEED_MPS
    print(
        f"corridor: retention {retention:.3f}, min clearance {min_clearance:.3f} m, "
        f"north {max(north):.1f} m, latency {status['latency_ms']}"
    )
    assert retention >= MIN_SPEED_RETENTION, retention


def _zero():
    from mavsdk.asyncio.plugins.offboard import VelocityNedYaw

    return VelocityNedYaw(0.0, 0.0, 0.0, 0.0)


def _speed(sp) -> float:
    return math.sqrt(sp[1] ** 2 + sp[2] ** 2 + sp[3] ** 2)


def test_stale_state_sends_zero_velocity_and_a_statustext_then_resumes(tmp_path):
    # GIVEN the relay between shim and daemon, offboard flight south at 1 m/s (open space)
    with _system(tmp_path, "wall", relay=True) as (ports, obs, relay):
        seen: dict = {}

        async def fly() -> None:
            async with Planner(f"udpout://127.0.0.1:{ports.planner}", log=lambda s: None) as p:
                await p.take_off()
                await p.start_offboard()
                done = asyncio.Event()
                task = asyncio.create_task(_stream(p, lambda: (-1.0, 0.0, 0.0), done))
                try:
                    seen["moving"] = await wait_for(
                        lambda: (sp := relay.latest_setpoint()) and sp[1] < -0.9 and sp, 15.0
                    )
                    # WHEN the state streams stop reaching the daemon mid-flight
                    seen["t_drop"] = time.monotonic()
                    relay.drop_state = True
                    seen["status_stale"] = await asyncio.to_thread(
                        obs.wait, "status", lambda d: "stale_state" in d["faults"], 5.0
                    )
                    await asyncio.sleep(1.0)  # a second of the fail-safe
                    seen["t_restore"] = time.monotonic()
                    # WHEN the state returns
                    relay.drop_state = False
                    seen["resumed"] = await wait_for(
                        lambda: (
                            (sp := relay.latest_setpoint())
                            and sp[0] > seen["t_restore"]
                            and sp[1] < -0.5
                            and sp
                        ),
                        10.0,
                    )
                    seen["status_after"] = await asyncio.to_thread(
                        obs.wait,
                        "status",
                        lambda d: d["_rx"] > seen["t_restore"] and not d["faults"],
                        5.0,
                    )
                finally:
                    done.set()
                    await task

        try:
            asyncio.run(asyncio.wait_for(fly(), 60.0))
        except Exception:
            print(log_tails(tmp_path))
            raise
        texts = relay.texts_since(seen["t_drop"])
        for t, text in relay.statustexts:
            print(f"statustext {t - seen['t_drop']:+.3f} s after the drop: {text}")
        print("restored at", f"{seen['t_restore'] - seen['t_drop']:+.3f} s")
        dropped = relay.dropped_state
        during = relay.setpoints_between(seen["t_drop"] + 0.5, seen["t_restore"])
    assert seen["moving"] is not None, log_tails(tmp_path)
    assert dropped > 10
    # THEN within half a second every setpoint Backstop sends PX4 is zero velocity
    assert len(during) > 20, len(during)
    assert all(_speed(sp) == 0.0 for sp in during), during[:5]
    # AND a STATUSTEXT names the fault (sent to PX4, hence to the GCS), and the status says so
    assert any("stale" in t for t in texts), texts
    assert seen["status_stale"] is not None
    assert seen["status_stale"]["failsafe"] is True
    # AND when the state returns the commanded flight resumes and the fault clears
    assert seen["resumed"] is not None, log_tails(tmp_path)
    restored = relay.texts_since(seen["t_restore"])
    assert any("stale_state cleared" in t for t in restored), (restored, texts[-5:])
    assert seen["status_after"] is not None
