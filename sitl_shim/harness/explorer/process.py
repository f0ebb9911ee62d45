"""The frontier explorer as a planner process: lidar clouds over Zenoh in, MAVSDK offboard
velocity setpoints out, exactly as a user's planner would fly through Backstop.

    python -m sitl_shim.harness.explorer --url udpout://127.0.0.1:14541 \\
        --zenoh tcp/127.0.0.1:7447 --box 0,0,40,60 [--altitude 1.5] [--seconds 40]

It connects to ``--url`` (Backstop's planner endpoint, or PX4's: nothing else changes), takes
off to ``--altitude`` with PX4's own take-off, starts offboard and explores the box
``--box N0,E0,N1,E1`` (local NED metres) with
:class:`~sitl_shim.harness.explorer.FrontierExplorer` until it is done (no reachable frontier
left) or ``--seconds`` have passed, then hovers and lands (``--no-land``: hovers on). It prints
one JSON line at the end: whether it finished, its plans, the map's known area, the distance
it flew by its own telemetry.

Clouds: the shim's ``sensor_msgs/msg/PointCloud2`` on the rmw_zenoh key the daemon subscribes
to (``companion.codecs.zenoh_keys.subscription_key``, any type hash), decoded with the same
codec (``companion.codecs.pointcloud2``). A scan is in the sensor's FLU frame; it is placed
with the latest pose the planner heard over MAVLink (LOCAL_POSITION_NED and ATTITUDE through
MAVSDK's telemetry, PX4's estimate), not interpolated at the scan's stamp: the map is the
planner's, and a 10 Hz scan's few tens of milliseconds of latency at <= 5 m/s misplace it by
centimetres, while the safety of the flight is Backstop's job. Only the points within
``CROP_RADIUS_M`` go in, as the in-process benchmark's cloud is cropped.

Harness code: it imports the explorer, the MAVSDK planner helpers, the shim's Zenoh session
helper and the companion's codecs (pure, no filter).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import threading
import time

import numpy as np

from companion.codecs.pointcloud2 import CloudDecodeError, decode_pointcloud2
from companion.codecs.zenoh_keys import subscription_key
from sitl_shim.harness.explorer import ExplorerConfig, FrontierExplorer
from sitl_shim.harness.planner import Planner, run_and_report

CROP_RADIUS_M = 15.0
"""Cloud points farther than this from the vehicle are left out (the bench's crop)."""
COMMAND_PERIOD_S = 0.05
"""20 Hz setpoints: PX4 needs > 2 Hz; Backstop's planner timeout is 0.5 s."""
_FLU_TO_FRD = np.array([1.0, -1.0, -1.0])
_NED_TO_CORE = np.array([1.0, -1.0, -1.0])


class CloudFeed:
    """The newest lidar scan from Zenoh (older ones are dropped: the map wants the latest)."""

    def __init__(self, endpoints: list[str], topic: str = "lidar/points", domain_id: int = 0):
        from sitl_shim.zenoh_io import loopback_config, open_session

        self._session = open_session(loopback_config(connect=endpoints))
        self._lock = threading.Lock()
        self._latest: tuple[np.ndarray, float] | None = None
        self.received = 0
        self.rejected = 0
        key = subscription_key("rmw_zenoh", domain_id, topic, "sensor_msgs/msg/PointCloud2")
        self._sub = self._session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            cloud = decode_pointcloud2(sample.payload.to_bytes())
        except CloudDecodeError:
            self.rejected += 1
            return
        with self._lock:
            self._latest = (cloud.points, cloud.stamp_s)
            self.received += 1

    def take(self) -> tuple[np.ndarray, float] | None:
        """The newest scan (FLU points (N, 3), stamp s) not taken yet, or None."""
        with self._lock:
            latest, self._latest = self._latest, None
        return latest

    def close(self) -> None:
        self._sub.undeclare()
        self._session.close()


def rotation_ned_from_frd(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Body FRD -> NED for ZYX Euler angles (PX4's convention)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def scan_to_core(
    points_flu: np.ndarray, position_ned: np.ndarray, rotation_ned_frd: np.ndarray
) -> np.ndarray:
    """Sensor FLU points -> the explorer's core frame (x north, y west, z up), for a lidar at
    the body's origin with its axes along the body's (the shim's VLP-16 mount)."""
    body_frd = np.asarray(points_flu, dtype=np.float64) * _FLU_TO_FRD
    ned = body_frd @ rotation_ned_frd.T + position_ned
    return ned * _NED_TO_CORE


class Pose:
    """The vehicle's latest estimate as MAVSDK's telemetry reports it (PX4's LOCAL_NED)."""

    def __init__(self) -> None:
        self.position_ned: np.ndarray | None = None
        self.velocity_ned = np.zeros(3)
        self.euler_rad: tuple[float, float, float] | None = None

    async def follow_position(self, telemetry) -> None:
        async for pv in telemetry.subscribe_position_velocity_ned():
            p, v = pv.position, pv.velocity
            self.position_ned = np.array([p.north_m, p.east_m, p.down_m])
            self.velocity_ned = np.array([v.north_m_s, v.east_m_s, v.down_m_s])

    async def follow_attitude(self, telemetry) -> None:
        async for a in telemetry.subscribe_attitude_euler():
            self.euler_rad = (
                math.radians(a.roll_deg),
                math.radians(a.pitch_deg),
                math.radians(a.yaw_deg),
            )

    @property
    def ready(self) -> bool:
        return self.position_ned is not None and self.euler_rad is not None

    def core_state(self) -> np.ndarray:
        """The explorer's state vector: core position and velocity (the rest unused, zero)."""
        x = np.zeros(16)
        x[0:3] = self.position_ned * _NED_TO_CORE
        x[3:6] = self.velocity_ned * _NED_TO_CORE
        return x


def box_core(box_ned: tuple[float, float, float, float]):
    """(N0, E0, N1, E1) local NED -> the explorer's core box (lo, hi) = ((N0, -E1), (N1, -E0))."""
    n0, e0, n1, e1 = box_ned
    if not (n1 > n0 and e1 > e0 and all(math.isfinite(v) for v in box_ned)):
        raise ValueError(f"--box {box_ned}: need finite N0 < N1 and E0 < E1 (m)")
    return (n0, -e1), (n1, -e0)


async def explore(args, log=print) -> dict:
    """Take off, explore until done or ``args.seconds``, hover (and land); a summary dict."""
    from mavsdk.asyncio.plugins.offboard import VelocityNedYaw

    lo, hi = box_core(args.box)
    explorer = FrontierExplorer(lo, hi, ExplorerConfig(altitude_m=args.altitude))
    feed = CloudFeed(args.zenoh)
    pose = Pose()
    tasks: list[asyncio.Task] = []
    out: dict = {"done": False}
    try:
        async with Planner(args.url, log) as p:
            tasks = [
                asyncio.ensure_future(pose.follow_position(p.telemetry)),
                asyncio.ensure_future(pose.follow_attitude(p.telemetry)),
            ]
            await p.take_off(args.altitude)
            while not pose.ready:
                await asyncio.sleep(COMMAND_PERIOD_S)
            yaw_deg = math.degrees(pose.euler_rad[2])  # kept: the lidar sees all round
            await p.start_offboard()
            t0 = time.monotonic()
            start = pose.position_ned.copy()
            last = start.copy()
            travelled_m = 0.0
            known_first = None
            next_log = 0.0
            while (t_s := time.monotonic() - t0) < args.seconds and not explorer.done:
                x = pose.core_state()
                v_core, _ = explorer(t_s, x)  # first: the map needs the position
                scan = feed.take()
                if scan is not None and len(scan[0]):
                    pts = scan[0][np.linalg.norm(scan[0], axis=1) <= CROP_RADIUS_M]
                    rot = rotation_ned_from_frd(*pose.euler_rad)
                    explorer.observe(scan_to_core(pts, pose.position_ned, rot), scan[1])
                    if known_first is None:
                        known_first = _known_area_m2(explorer)
                v_ned = np.asarray(v_core) * _NED_TO_CORE
                await p.offboard.set_velocity_ned(VelocityNedYaw(*v_ned.tolist(), yaw_deg))
                travelled_m += float(np.linalg.norm(pose.position_ned - last))
                last = pose.position_ned.copy()
                if t_s >= next_log:
                    next_log = t_s + 2.0
                    log(
                        f"explorer: t {t_s:5.1f} s plans {len(explorer.plans)} known"
                        f" {_known_area_m2(explorer):6.1f} m^2 travelled {travelled_m:5.1f} m"
                    )
                await asyncio.sleep(COMMAND_PERIOD_S)
            out = {
                "done": bool(explorer.done),
                "explore_s": round(time.monotonic() - t0, 2),
                "plans": len(explorer.plans),
                "clouds_received": feed.received,
                "clouds_inserted": explorer.map.clouds_inserted,
                "known_area_first_m2": known_first,
                "known_area_m2": _known_area_m2(explorer),
                "travelled_m": round(travelled_m, 2),
                "start_ned": start.tolist(),
                "end_ned": pose.position_ned.tolist(),
            }
            log(f"explorer: {'done' if explorer.done else 'time up'}; hovering")
            await p.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, yaw_deg))
            if not args.no_land:
                await p.land()
    finally:
        for task in tasks:
            task.cancel()
        feed.close()
    return out


def _known_area_m2(explorer: FrontierExplorer) -> float:
    """The plan raster's known (free or occupied) area, m^2."""
    labels = explorer.map.plan_labels()
    return float(np.count_nonzero(labels >= 0)) * explorer.map.geometry.resolution_m**2


def _box(text: str) -> tuple[float, float, float, float]:
    parts = [float(v) for v in text.split(",")]
    if len(parts) != 4:
        raise argparse.ArgumentTypeError("--box needs N0,E0,N1,E1 (four numbers, m)")
    return tuple(parts)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m sitl_shim.harness.explorer", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--url", default="udpout://127.0.0.1:14541", help="MAVSDK connection URL")
    ap.add_argument(
        "--zenoh",
        action="append",
        required=True,
        metavar="ENDPOINT",
        help="a Zenoh endpoint publishing the lidar, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    ap.add_argument("--box", type=_box, required=True, help="N0,E0,N1,E1: the area, local NED m")
    ap.add_argument("--altitude", type=float, default=1.5, help="flight height above take-off, m")
    ap.add_argument("--seconds", type=float, default=60.0, help="exploration time limit, s")
    ap.add_argument("--no-land", action="store_true", help="hover at the end instead of landing")
    args = ap.parse_args(argv)
    try:
        box_core(args.box)
    except ValueError as exc:
        ap.error(str(exc))
    return run_and_report(explore(args), "explorer")
