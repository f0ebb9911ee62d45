"""A MAVSDK planner that flies aggressively through Backstop (test harness and demo).

It is a stock MAVSDK-Python 4.x client: nothing Backstop-specific but the connection URL
(Backstop's planner endpoint instead of PX4's). It connects, waits for health, arms, takes
off, starts offboard with velocity setpoints and flies at ``--speed`` m/s along
``--heading-deg`` (0 = north: the ``wall`` world's wall) for ``--toward-s`` seconds, then
away at ``--away-speed`` for ``--away-s`` seconds, printing progress, then lands.

    python -m sitl_shim.harness.planner --url udpout://127.0.0.1:14541 --speed 5

Harness code: it may import both ``sitl_shim`` and ``companion`` (it imports neither).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from collections.abc import Callable

STEP_TIMEOUT_S = 30.0


async def first(agen, predicate, timeout_s: float = STEP_TIMEOUT_S):
    """The first item of an async generator that satisfies ``predicate`` (bounded wait)."""

    async def scan():
        async for item in agen:
            if predicate(item):
                return item
        return None

    try:
        return await asyncio.wait_for(scan(), timeout_s)
    finally:
        await agen.aclose()


class Planner:
    """One MAVSDK connection to a vehicle (through Backstop or not)."""

    def __init__(self, url: str, log: Callable[[str], None] = print) -> None:
        self.url = url
        self.log = log
        self._mavsdk = None
        self.system = None

    async def __aenter__(self) -> Planner:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        self._mavsdk = Mavsdk(config)
        await self._mavsdk.__aenter__()
        await self._mavsdk.add_any_connection(self.url)
        self.system = await self._mavsdk.first_autopilot(timeout_s=STEP_TIMEOUT_S)
        if self.system is None:
            raise RuntimeError(f"no autopilot heartbeat on {self.url}")
        self.telemetry = TelemetryAsync(self.system)
        self.action = ActionAsync(self.system)
        self.offboard = OffboardAsync(self.system)
        return self

    async def __aexit__(self, *exc) -> None:
        if self._mavsdk is not None:
            await self._mavsdk.__aexit__(*exc)

    async def take_off(self, altitude_m: float = 2.5) -> None:
        from mavsdk.asyncio.plugins.telemetry import FlightMode

        await first(self.telemetry.subscribe_health(), lambda h: h.is_armable)
        await self.action.set_takeoff_altitude(altitude_m)
        await self.action.arm()
        await first(self.telemetry.subscribe_armed(), bool)
        await self.action.takeoff()
        await first(
            self.telemetry.subscribe_position(),
            lambda p: p.relative_altitude_m > altitude_m - 0.2,
        )
        await first(self.telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
        self.log(f"planner: airborne at {altitude_m:.1f} m")

    async def start_offboard(self) -> None:
        from mavsdk.asyncio.plugins.offboard import VelocityNedYaw
        from mavsdk.asyncio.plugins.telemetry import FlightMode

        await self.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await self.offboard.start()
        await first(self.telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD)
        self.log("planner: offboard")

    async def fly(
        self, speed_mps: float, heading_deg: float, duration_s: float, period_s: float = 0.05
    ) -> dict:
        """Stream a horizontal velocity for ``duration_s``; return the last NED sample."""
        from mavsdk.asyncio.plugins.offboard import VelocityNedYaw

        h = math.radians(heading_deg)
        vn, ve = speed_mps * math.cos(h), speed_mps * math.sin(h)
        end = time.monotonic() + duration_s
        next_print = 0.0
        sample = {}
        while time.monotonic() < end:
            await self.offboard.set_velocity_ned(VelocityNedYaw(vn, ve, 0.0, heading_deg))
            if time.monotonic() >= next_print:
                next_print = time.monotonic() + 0.5
                pv = await self.telemetry.position_velocity_ned()
                sample = {
                    "north_m": pv.position.north_m,
                    "east_m": pv.position.east_m,
                    "down_m": pv.position.down_m,
                    "vn_mps": pv.velocity.north_m_s,
                    "ve_mps": pv.velocity.east_m_s,
                }
                self.log(
                    f"planner: want {speed_mps:.1f} m/s @ {heading_deg:.0f} deg | at "
                    f"N {sample['north_m']:6.2f} E {sample['east_m']:6.2f} | v "
                    f"{math.hypot(sample['vn_mps'], sample['ve_mps']):4.2f} m/s"
                )
            await asyncio.sleep(period_s)
        return sample

    async def land(self) -> None:
        from mavsdk.asyncio.plugins.offboard import VelocityNedYaw

        await self.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await self.offboard.stop()
        await self.action.land()
        await first(self.telemetry.subscribe_in_air(), lambda air: not air, 30.0)
        self.log("planner: landed")


async def mission(args) -> dict:
    out = {}
    async with Planner(args.url) as p:
        await p.take_off(args.altitude)
        await p.start_offboard()
        out["toward"] = await p.fly(args.speed, args.heading_deg, args.toward_s)
        out["away"] = await p.fly(args.away_speed, args.heading_deg + 180.0, args.away_s)
        if not args.no_land:
            await p.land()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="planner", description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="udpout://127.0.0.1:14541", help="MAVSDK connection URL")
    ap.add_argument("--speed", type=float, default=5.0, help="speed towards obstacles, m/s")
    ap.add_argument("--heading-deg", type=float, default=0.0, help="0 = north")
    ap.add_argument("--toward-s", type=float, default=6.0)
    ap.add_argument("--away-speed", type=float, default=2.0)
    ap.add_argument("--away-s", type=float, default=3.0)
    ap.add_argument("--altitude", type=float, default=2.5)
    ap.add_argument("--no-land", action="store_true")
    args = ap.parse_args(argv)
    return run_and_report(mission(args), "planner")


def run_and_report(coroutine, name: str) -> int:
    """Run a planner's mission; print its record as one JSON line (0) or why it failed (1)."""
    try:
        out = asyncio.run(coroutine)
    except (RuntimeError, asyncio.TimeoutError) as exc:
        print(f"{name}: failed: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(out))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
