"""End to end: MAVSDK-Python 4.x flies the ``sitl-shim`` process over UDP, as it flies PX4 SITL.

Every flight runs against the default ``px4-v1.16`` pairing (PX4 v1.16's position control on a
biased estimate) and the ``paper`` one (the paper's cascade, exact estimate): MAVSDK must fly
both. What MAVSDK reads is the
autopilot's estimate, as on PX4; the shim's ``--summary`` is the truth.

Across the commanded course the checks read the velocity the autopilot regulates (its
estimate), and, where the estimate is exact, the position too. With px4-v1.16's px4-sih
estimate the vehicle drifts across the course by the integral of the estimator's velocity
error (0.33 m/s rms to the side, correlated over 4 s: ~0.3-0.7 m in a 2 s leg), as PX4 on SIH
does, while its estimated velocity follows the setpoint.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math

import pytest

from sitl_shim.harness.planner import first
from sitl_shim.mavlink_vehicle import global_to_ned
from sitl_shim.pairings import pairing as get_pairing
from tests.shim._shim_helpers import free_udp_ports, start_shim, stop_shim, wait_for_start

pytestmark = pytest.mark.e2e

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")

STEP_TIMEOUT_S = 15.0
TOTAL_TIMEOUT_S = 90.0
PAIRINGS = ["px4-v1.16", "paper"]


async def _first(agen, predicate, timeout_s: float = STEP_TIMEOUT_S):
    """The planner's bounded wait, with this test's shorter default."""
    return await first(agen, predicate, timeout_s)


@contextlib.contextmanager
def _shim(tmp_path, pairing: str):
    """A shim process on free ports flying ``pairing``; yields its API port, then stops it."""
    api_port, api_bind, gcs_port, gcs_bind = free_udp_ports(4)
    proc = start_shim(
        [
            "--world", "wall", "--lidar", "none", "--no-zenoh", "--pairing", pairing,
            "--api-port", str(api_port), "--api-bind-port", str(api_bind),
            "--gcs-port", str(gcs_port), "--gcs-bind-port", str(gcs_bind),
            "--summary", str(tmp_path / "summary.json"), "--duration", "180",
        ],
        tmp_path / "shim.log",
    )  # fmt: skip
    try:
        wait_for_start(proc, tmp_path / "shim.log")
        yield api_port
    finally:
        code = stop_shim(proc)
    # the shim ended cleanly on SIGTERM, writing its summary
    assert code == 0, (tmp_path / "shim.log").read_text()


class _Vehicle:
    """The MAVSDK plugins of one connected autopilot."""

    def __init__(self, system) -> None:
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.info import InfoAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        self.telemetry = TelemetryAsync(system)
        self.action = ActionAsync(system)
        self.offboard = OffboardAsync(system)
        self.params = ParamAsync(system)
        self.info = InfoAsync(system)

    async def mode(self, mode) -> None:
        await _first(self.telemetry.subscribe_flight_mode(), lambda m: m == mode)

    async def take_off(self) -> None:
        from mavsdk.asyncio.plugins.telemetry import FlightMode

        await self.action.arm()
        assert await _first(self.telemetry.subscribe_armed(), bool)
        await self.action.takeoff()
        await _first(self.telemetry.subscribe_in_air(), bool)
        await _first(self.telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 2.3)
        await self.mode(FlightMode.HOLD)

    async def start_offboard(self) -> None:
        from mavsdk.asyncio.plugins.offboard import VelocityNedYaw
        from mavsdk.asyncio.plugins.telemetry import FlightMode

        await self.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await self.offboard.start()
        await self.mode(FlightMode.OFFBOARD)

    async def landed_and_disarmed(self) -> bool:
        """True once MAVSDK sees the vehicle on the ground, then disarmed (bounded waits)."""
        await _first(self.telemetry.subscribe_in_air(), lambda air: not air, timeout_s=30.0)
        armed = await _first(self.telemetry.subscribe_armed(), lambda armed: not armed, 20.0)
        return armed is False

    async def current_mode(self):
        return await _first(self.telemetry.subscribe_flight_mode(), lambda m: True)


@contextlib.asynccontextmanager
async def _connect(api_port: int):
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://0.0.0.0:{api_port}")
        system = await mavsdk.first_autopilot(timeout_s=STEP_TIMEOUT_S)
        assert system is not None, "no autopilot heartbeat"
        yield _Vehicle(system)


async def _leg(v: _Vehicle, seconds: float, send=None) -> dict:
    """``send()`` one offboard setpoint if given (MAVSDK streams it on), wait ``seconds``; the
    estimated velocity at the end and how far the estimated position moved, north and east."""
    before = await v.telemetry.position_velocity_ned()
    if send is not None:
        await send()
    await asyncio.sleep(seconds)
    after = await v.telemetry.position_velocity_ned()
    return {
        "vn": after.velocity.north_m_s,
        "ve": after.velocity.east_m_s,
        "north": after.position.north_m - before.position.north_m,
        "east": after.position.east_m - before.position.east_m,
    }


async def _fly_both_frames_hold_and_land(api_port: int) -> dict:
    from mavsdk.asyncio.plugins.offboard import VelocityBodyYawspeed, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import FlightMode

    seen: dict = {}
    async with _connect(api_port) as v:
        # GIVEN a connected vehicle WHEN MAVSDK checks its health THEN all is ok and armable
        seen["health"] = await _first(v.telemetry.subscribe_health(), lambda h: h.is_armable)
        assert await _first(v.telemetry.subscribe_health_all_ok(), bool)

        # WHEN it reads and writes PX4 parameters THEN floats and int32s round-trip
        seen["takeoff_alt_m"] = await v.action.get_takeoff_altitude()
        await v.params.set_param_int("COM_OBL_RC_ACT", 5)
        seen["com_obl_rc_act"] = await v.params.get_param_int("COM_OBL_RC_ACT")
        seen["version"] = await v.info.get_version()

        # WHEN it arms and takes off THEN it climbs to MIS_TAKEOFF_ALT and hovers in Hold
        await v.take_off()

        # WHEN it starts offboard and flies north at 2 m/s for 2 s (LOCAL_NED)
        await v.start_offboard()
        north = VelocityNedYaw(2.0, 0.0, 0.0, 0.0)
        seen["local"] = await _leg(v, 2.0, lambda: v.offboard.set_velocity_ned(north))
        seen["odometry"] = await v.telemetry.odometry()

        # WHEN it turns to face east, then flies 1.5 m/s forward in the body frame (BODY_NED)
        await v.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 90.0))
        await _first(v.telemetry.subscribe_heading(), lambda h: abs(h.heading_deg - 90.0) < 3.0)
        await asyncio.sleep(1.0)  # the north motion brakes out before the body-frame leg
        forward = VelocityBodyYawspeed(1.5, 0.0, 0.0, 0.0)
        seen["body"] = await _leg(v, 2.0, lambda: v.offboard.set_velocity_body(forward))

        # WHEN it is put in Hold (the offboard stream still running) THEN it stops and stays
        await v.action.hold()
        await v.mode(FlightMode.HOLD)
        await asyncio.sleep(3.0)  # PX4's Hold brakes first
        seen["hold"] = await _leg(v, 2.0)
        seen["mode_after_hold"] = await v.current_mode()

        # WHEN it stops offboard and lands THEN it touches down and disarms by itself
        await v.offboard.stop()
        await v.action.land()
        seen["disarmed"] = await v.landed_and_disarmed()
    return seen


@pytest.mark.parametrize("pairing", PAIRINGS)
def test_mavsdk_takes_off_flies_offboard_in_both_frames_holds_and_lands(tmp_path, pairing):
    with _shim(tmp_path, pairing) as api_port:
        seen = asyncio.run(
            asyncio.wait_for(_fly_both_frames_hold_and_land(api_port), TOTAL_TIMEOUT_S)
        )
    # THEN parameters and version read as PX4's
    assert seen["takeoff_alt_m"] == 2.5
    assert seen["com_obl_rc_act"] == 5
    assert (seen["version"].flight_sw_major, seen["version"].flight_sw_minor) == (1, 16)
    assert seen["health"].is_global_position_ok
    assert seen["health"].is_home_position_ok
    exact_estimate = get_pairing(pairing).estimator.is_ideal
    # AND the LOCAL_NED leg flew north
    local = seen["local"]
    assert local["vn"] > 1.2
    assert abs(local["ve"]) < 0.3
    assert local["north"] > 1.5
    if exact_estimate:
        assert abs(local["east"]) < 0.3
    assert math.isfinite(seen["odometry"].position_body.x_m)
    # AND the BODY_NED leg flew forward, which is east after the turn
    body = seen["body"]
    assert body["ve"] > 1.0
    assert abs(body["vn"]) < 0.3
    assert body["east"] > 1.2
    if exact_estimate:
        assert abs(body["north"]) < 0.3
    # AND Hold stopped the vehicle where it was, and the offboard stream did not take over again
    assert seen["mode_after_hold"].name == "HOLD"
    hold = seen["hold"]
    assert math.hypot(hold["vn"], hold["ve"]) < 0.3
    assert math.hypot(hold["north"], hold["east"]) < 0.3
    # AND it landed and disarmed; the truth shows no collision and no offboard loss
    assert seen["disarmed"]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["pairing"] == pairing
    assert summary["collisions"] == 0
    assert summary["distance_m"] > 8.0  # up 2.5 m, north, east, down
    assert summary["autopilot"]["offboard_losses"] == 0
    assert summary["links"][0]["received"] > 0


async def _fly_away_and_return(api_port: int) -> dict:
    from mavsdk.asyncio.plugins.offboard import VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import FlightMode

    seen: dict = {}
    async with _connect(api_port) as v:
        await _first(v.telemetry.subscribe_health(), lambda h: h.is_armable)
        await v.take_off()
        seen["home"] = await _first(v.telemetry.subscribe_home(), lambda h: True)
        # GIVEN the vehicle flown 3-4 m north of home in offboard
        await v.start_offboard()
        await v.offboard.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(2.5)
        seen["away"] = await v.telemetry.position()
        # WHEN RTL is commanded THEN the vehicle is in Return, flies home, lands and disarms
        await v.action.return_to_launch()
        await v.mode(FlightMode.RETURN_TO_LAUNCH)
        seen["disarmed"] = await v.landed_and_disarmed()
        seen["landed"] = await v.telemetry.position()
    return seen


def _from_home_m(home, position) -> float:
    """Horizontal distance between two MAVSDK global positions (PX4 SITL's flat earth)."""
    a = global_to_ned(home.latitude_deg, home.longitude_deg, home.absolute_altitude_m)
    b = global_to_ned(position.latitude_deg, position.longitude_deg, position.absolute_altitude_m)
    return math.hypot(b[0] - a[0], b[1] - a[1])


@pytest.mark.parametrize("pairing", PAIRINGS)
def test_mavsdk_return_to_launch_flies_home_lands_and_disarms(tmp_path, pairing):
    with _shim(tmp_path, pairing) as api_port:
        seen = asyncio.run(asyncio.wait_for(_fly_away_and_return(api_port), TOTAL_TIMEOUT_S))
    # THEN it had gone away, and it landed at home (as MAVSDK sees both: the estimate)
    assert _from_home_m(seen["home"], seen["away"]) > 2.5
    assert _from_home_m(seen["home"], seen["landed"]) < 0.5
    assert seen["disarmed"]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["collisions"] == 0
    assert summary["autopilot"]["offboard_losses"] == 0
