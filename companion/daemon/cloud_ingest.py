"""Lidar scans -> the filter's CloudSnapshot (pure; DESIGN §3.8, §5).

Per scan (``CloudIngest.ingest``):

1. decode the PointCloud2 CDR (``companion.codecs.pointcloud2``; size bounds, range crop,
   non-finite points dropped and counted);
2. put the scan's stamp on the vehicle time base (see :func:`stamp_to_vehicle`);
3. sensor -> body (FLU) with the configured convention and extrinsics;
4. body -> world with the pose **at the scan's stamp** (``PoseHistory.pose_at``);
5. into the rolling :class:`~companion.core.cloud_memory.CloudMemory`;
6. a fresh :class:`~companion.core.spatial_index.PointIndex` of the memory around the vehicle,
   published as a :class:`CloudSnapshot` whose stamp is the newest accepted scan's; a scan
   with no point in range is rejected as ``empty`` unless ``cloud.empty_scan_is_observation``
   (a dead or blocked sensor must end in the stale-cloud backup, not in "free space").

Rejections (counted in :attr:`CloudIngest.counters`, the last good snapshot kept, never a
raise): ``malformed`` (undecodable CDR or layout), ``oversized`` (more than
``cloud.max_points`` points or ``cloud.max_bytes`` bytes), ``non_finite`` (a scan whose
points are all NaN/inf), ``bad_stamp`` (non-finite, or more than ``max_future_s`` in the
future), ``no_pose`` (no pose near the stamp), ``too_old`` (older than the memory keeps).
``points_rejected`` counts single points dropped (non-finite), ``points_out_of_range``
points outside [min_range_m, max_range_m].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.codecs.pointcloud2 import CloudDecodeError, decode_pointcloud2, sensor_to_core
from companion.core.cloud_memory import CloudMemory, SensorView
from companion.core.decision import CloudSnapshot
from companion.core.spatial_index import PointIndex

__all__ = ["CLOUD_COUNTERS", "CloudIngest", "IngestResult", "stamp_to_vehicle"]

#: stamps after this (2001-09-09 UTC, 1e9 s) are taken as wall-clock (ROS) time
WALL_CLOCK_STAMP_MIN_S = 1.0e9

CLOUD_COUNTERS = (
    "received",
    "accepted",
    "malformed",
    "oversized",
    "non_finite",
    "empty",
    "bad_stamp",
    "no_pose",
    "too_old",
    "points_rejected",
    "points_out_of_range",
)


def stamp_to_vehicle(stamp_s: float, wall_minus_vehicle_s: float | None) -> float | None:
    """A scan stamp on the vehicle time base.

    A lidar driver stamps scans with ROS time, usually the companion's wall clock (seconds
    since 1970); the shim (and a driver synchronised to PX4 time) uses the vehicle's boot
    time. Stamps of at least :data:`WALL_CLOCK_STAMP_MIN_S` are wall-clock and are shifted by
    ``wall_minus_vehicle_s`` (wall time − vehicle time, from the daemon's clocks and the
    TIMESYNC offset; None → unknown → None). Smaller stamps are already vehicle time.
    """
    s = float(stamp_s)
    if not math.isfinite(s):
        return None
    if s >= WALL_CLOCK_STAMP_MIN_S:
        if wall_minus_vehicle_s is None or not math.isfinite(wall_minus_vehicle_s):
            return None
        return s - float(wall_minus_vehicle_s)
    return s


#: Below this |coordinate| (m) a float32 is within 0.5 mm of the float64 it rounds (half an
#: ulp at 4096-8192 m), far below the memory's voxel quantisation (``cloud.voxel_m``).
FLOAT32_EXACT_BELOW_M = 8192.0


def round_to_float32(points: np.ndarray) -> np.ndarray:
    """The indexed points rounded to float32 values (kept as float64) when every coordinate is
    below :data:`FLOAT32_EXACT_BELOW_M`: the decision log then stores each cloud as float32,
    half the bytes, and still exactly the points the filter used. Farther coordinates (a world
    frame far from its origin) are left as they are."""
    if points.size == 0 or not (np.abs(points).max() < FLOAT32_EXACT_BELOW_M):
        return points
    return points.astype(np.float32).astype(np.float64)


@dataclass(frozen=True)
class IngestResult:
    accepted: bool
    reason: str = ""  # the counter that was incremented when rejected
    points: int = 0
    stamp_s: float = math.nan


class CloudIngest:
    """One cloud pipeline (see the module docstring). Not thread-safe: one caller thread.

    ``cloud_config`` is a :class:`companion.config.CloudConfig`.
    """

    def __init__(self, cloud_config, *, max_future_s: float = 0.5) -> None:
        self.cfg = cloud_config
        self.extrinsics = cloud_config.extrinsics()
        self.extrinsics.rotation()  # validates
        self.max_future_s = float(max_future_s)
        self.memory = CloudMemory(
            voxel_m=cloud_config.voxel_m,
            max_age_s=cloud_config.memory_max_age_s,
            max_points=cloud_config.memory_max_points,
            radius_m=cloud_config.crop_radius_m,
            blind_max_age_s=cloud_config.memory_blind_max_age_s,
        )
        # The sensor's FLU axes in the body frame, for the field of view of each scan: what a
        # scan could not see is no evidence that it is gone (CloudMemory, SensorView).
        rot = self.extrinsics.rotation()
        if cloud_config.frame_convention == "frd":
            flip = np.diag([1.0, -1.0, -1.0])
            rot = flip @ rot @ flip
        self._body_from_sensor_flu = rot
        self.counters: dict[str, int] = dict.fromkeys(CLOUD_COUNTERS, 0)
        self.snapshot: CloudSnapshot | None = None
        self.snapshot_points: np.ndarray = np.empty((0, 3))
        self.last_observation_s = -math.inf
        self.last_error = ""

    def _reject(self, reason: str, detail: str = "") -> IngestResult:
        self.counters[reason] += 1
        self.last_error = f"{reason}: {detail}" if detail else reason
        return IngestResult(False, reason)

    def ingest(
        self,
        cdr: bytes,
        poses,
        vehicle_now_s: float | None,
        wall_minus_vehicle_s: float | None = None,
    ) -> IngestResult:
        """Decode, transform, remember and index one scan; never raises on its contents.

        ``poses`` has ``pose_at(stamp_s) -> (position (3,), R (3, 3)) | None`` (a
        :class:`~companion.daemon.state_ingest.PoseHistory`); ``vehicle_now_s`` is the vehicle
        time now (None if unknown: every scan is then rejected as ``bad_stamp``).
        """
        self.counters["received"] += 1
        cfg = self.cfg
        try:
            cloud = decode_pointcloud2(
                cdr,
                max_points=cfg.max_points,
                max_bytes=cfg.max_bytes,
                min_range_m=cfg.min_range_m,
                max_range_m=cfg.max_range_m,
            )
        except CloudDecodeError as exc:
            text = str(exc)
            reason = "oversized" if "exceeds" in text else "malformed"
            return self._reject(reason, text)
        self.counters["points_rejected"] += int(cloud.rejected_points)
        self.counters["points_out_of_range"] += int(cloud.out_of_range_points)
        n = int(cloud.points.shape[0])
        if n == 0 and cloud.rejected_points > 0:
            return self._reject("non_finite", f"all {cloud.rejected_points} points non-finite")
        if n == 0 and not cfg.empty_scan_is_observation:
            # Unknown is not free (DESIGN §3.8): a scan that returned nothing in range may be a
            # blocked or dead sensor, so it must not keep the cloud fresh.
            return self._reject("empty", "no point in range")
        stamp = stamp_to_vehicle(cloud.stamp_s, wall_minus_vehicle_s)
        if stamp is None or vehicle_now_s is None:
            return self._reject("bad_stamp", f"stamp {cloud.stamp_s!r} not on a known time base")
        if stamp - float(vehicle_now_s) > self.max_future_s:
            return self._reject("bad_stamp", f"stamp {stamp - vehicle_now_s:.3f} s in the future")
        if float(vehicle_now_s) - stamp > max(self.memory.max_age_s, 0.0) + 1.0:
            return self._reject("too_old", f"{vehicle_now_s - stamp:.3f} s old")
        pose = poses.pose_at(stamp)
        if pose is None:
            return self._reject("no_pose", f"no pose within hold of stamp {stamp:.3f}")
        position, rotation = pose
        if n:
            body = sensor_to_core(cloud.points, cfg.frame_convention, self.extrinsics)
            world = body @ rotation.T + position
            sensor_origin = rotation @ np.asarray(self.extrinsics.translation_m) + position
            try:
                view = SensorView(
                    origin_m=sensor_origin,
                    rotation_world_from_sensor=rotation @ self._body_from_sensor_flu,
                    elevation_min_rad=math.radians(cfg.fov_elevation_min_deg),
                    elevation_max_rad=math.radians(cfg.fov_elevation_max_deg),
                    azimuth_half_width_rad=math.radians(cfg.fov_azimuth_deg) / 2.0,
                    max_range_m=cfg.max_range_m,
                )
            except ValueError:
                # A pose whose rotation is not orthonormal: plain time ageing for this scan
                # (forgets sooner, never keeps a surface longer than it was seen).
                view = None
            self.memory.insert(world, stamp, sensor_origin, view=view)
        self.last_observation_s = max(self.last_observation_s, stamp)
        self.counters["accepted"] += 1
        self.rebuild(vehicle_now_s, position)
        return IngestResult(True, "", n, stamp)

    def rebuild(self, vehicle_now_s: float, center_core_m) -> CloudSnapshot | None:
        """Index the memory around ``center_core_m`` at ``vehicle_now_s`` (the vehicle now)."""
        if not math.isfinite(self.last_observation_s):
            return self.snapshot
        now = max(float(vehicle_now_s), self.last_observation_s)
        points, ages, newest, _ = self.memory.snapshot_with_ages(
            now, center_core_m, self.cfg.crop_radius_m
        )
        points = round_to_float32(points)
        self.snapshot_points = points
        # Each point's age at the snapshot's stamp (the newest accepted scan), for the
        # filter's estimator tube (the memory's out-of-view points are the old ones).
        ages = ages + max(0.0, self.last_observation_s - newest)
        # The memory's voxel shift (``CloudMemory.point_error_m``, 0.17 m at 0.1 m) is not
        # passed on: covered, it leaves a 1.5 m corridor no room (measured through processes);
        # the guarantee's list in the README says so.
        index = PointIndex.build(points, ages_s=ages)
        views = self.memory.observed_views(now)
        self.snapshot = CloudSnapshot(self.last_observation_s, index, views=views)
        return self.snapshot
