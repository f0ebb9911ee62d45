"""Closed loop, in process (DESIGN.md §7): the shim flies, the companion's filter guards.

Test harness: the one place where ``sitl_shim`` (the truth) and ``companion`` (the guard)
meet, on purpose. No sockets, no wall clock in the loop: the shim's ``Simulation`` runs on
its simulated clock and everything is stepped from here.

Per run:

1. ``Simulation`` (physics 1 kHz, the PX4-like autopilot 250 Hz, lidar 10 Hz, truth every
   physics step) arms, takes off to ``altitude_m`` under its own position control, settles.
2. Every lidar scan (FLU sensor points, stamped) is transformed sensor FLU -> body FRD
   (``R_SENSOR_TO_BODY``, mount offset) -> NED with the **estimated** pose at the scan's stamp
   (as the daemon does: ``cloud_ingest`` takes the pose from ``state_ingest.PoseHistory``,
   i.e. from the autopilot's ODOMETRY, interpolated at the stamp) -> core z-up, and inserted
   into a :class:`CloudMemory`; the memory's snapshot around the vehicle is re-indexed
   (``CloudSnapshot.from_points``) once per scan. Each scan goes in with its field of view
   (``scan_view``), as the daemon's, so the floor hidden in the lidar's blind cone is kept
   for ``memory_blind_age_s``; the take-off's scans go in too. ``true_scan_pose=True`` uses
   the true pose instead (the harness's behaviour before; see "Scan pose" below).
3. At 50 Hz (``command_period_s``): the shim's estimate (what the autopilot reports; equal
   to the truth unless the pairing has an estimator model, as ``px4-v1.16`` has, or
   ``estimator_noise`` is set) becomes a core ``VehicleState`` from kinematics only (motor
   speeds at hover, as the daemon knows them; no velocity integral, None: the filter's prior
   for PX4's integral, as the daemon's state ingest leaves it), the planner gives a
   core-frame command, ``SafetyFilter.step`` decides, and the decision goes back to NED as
   an offboard setpoint, as a MAVLink client would stream it and as the daemon's
   ``control_step`` sends it: a **position** setpoint at ``Decision.hold_position_m`` when the
   decision carries one (the ``px4-v1.16`` preset's position-hold backup; type mask 0x05F8,
   ``mavlink_codec.position_setpoint``: position used, velocity, acceleration and yaw ignored,
   yaw rate 0, which the shim's autopilot flies as ``v_sp = MPC_XY_P (p_sp - p)`` on its
   estimate), else the velocity ``v_safe`` and yaw rate (mask 0x05C7,
   ``Simulation.set_offboard_velocity``).
4. The result: the shim's truth (clearance from the body sphere to the world mesh, every
   physics step) and the filter's statistics. Ground truth only from the shim.

Scan pose. The shim's estimator (``sitl_shim.estimator``) perturbs position and velocity only;
its attitude is the true one. The estimated pose at a scan's stamp is therefore the true pose
at the stamp plus the estimator's position error (its Gauss-Markov state, advanced at the
autopilot's 250 Hz, so at most 4 ms old). With it the cloud lives in the estimate's frame,
the frame of the state the filter is given, and a remembered point is misplaced relative to
the vehicle only by how much the position error has changed since its scan, e(now) -
e(stamp). For ``px4-sih`` (sigma 0.13 / 0.26 / 0.24 m N/E/D, tau 14 / 5.5 / 7.5 s; rms
sigma sqrt(2 (1 - exp(-age / tau)))) that is about 0.016 / 0.049 / 0.039 m for the newest
scan (0.1 s old) and 0.08 / 0.24 / 0.20 m for a point at the memory's 3 s age.

What that leaves unmodelled: the velocity estimate's bias (0.13 / 0.36 / 0.17 m/s rms per
body axis: the filter predicts from the biased velocity, and the cloud does not reveal it);
the daemon's interpolation between ODOMETRY samples and its clock alignment (here stamps are
exact and the pose is taken at the stamp itself); attitude error (none in the shim). With
``true_scan_pose=True`` the cloud is in the true frame while the state is the estimate: every
point is then off by the whole current error e(now), 0.13 / 0.26 / 0.24 m rms N/E/D,
which the daemon never sees.

``speed_retention`` follows DESIGN §6: mean true speed / mean *planner-commanded* speed
over the guarded flight (the paper: 3.28 / 4.09 = 0.80). The shim's own recorder divides by
the setpoint it received (the filtered one); that ratio is reported as
``truth["speed_retention"]`` and says how well the autopilot follows the guard.

``filter["chatter"]`` is ``companion.metrics.chatter`` over the guarded steps: the
sent setpoints that jump by more than 1 m/s while v_des holds, more than 0.5 s into an
intervention. A hold is sent as the daemon sends it, with v_safe as its velocity feed-forward
(zero for a static hold), and that is its sent velocity.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from companion.codecs.mavlink_codec import (
    POSITION_TYPE_MASK_YAW_RATE,
    POSITION_VELOCITY_TYPE_MASK_YAW_RATE,
)
from companion.core.cloud_memory import CloudMemory, SensorView
from companion.core.decision import CloudSnapshot, Command, VehicleState
from companion.core.filter_config import FilterConfig
from companion.core.params import ModelParams, get_preset
from companion.core.safety_filter import SafetyFilter
from companion.metrics import FilterStep, chatter
from sitl_shim.autopilot import FRAME_LOCAL_NED, PositionTarget
from sitl_shim.estimator import EstimatorModel
from sitl_shim.harness.scenario_faults import CommandLink
from sitl_shim.lidar import R_SENSOR_TO_BODY, LidarConfig, depth_camera, vlp16
from sitl_shim.pairings import pairing
from sitl_shim.params import DEFAULT_AIRFRAME, AirframeParams, ControllerGains
from sitl_shim.px4_modes import FlightMode
from sitl_shim.sim import Scan, Simulation
from sitl_shim.truth import TruthRecorder
from sitl_shim.worlds import World, load_world

__all__ = [
    "ConstantVelocity",
    "Planner",
    "WaypointPlanner",
    "estimated_scan_pose",
    "ned_to_core",
    "run_closed_loop",
    "scan_to_core",
    "shim_vehicle",
]

_FLIP = np.array([1.0, -1.0, -1.0])
_TRACE_KEYS = (
    "t_s", "pos", "vel", "est_pos", "est_vel", "v_des", "v_safe", "hold", "reason", "commit",
    "h_now_m", "h_T_m", "h_commit_m", "lambda", "clearance_m", "integral_true", "v_b",
    "v_perf", "nearest", "ranked_by",
)  # fmt: skip
_TRACE_VECTORS = (
    "pos", "vel", "est_pos", "est_vel", "v_des", "v_safe", "hold", "integral_true", "v_b",
    "v_perf", "nearest",
)  # fmt: skip

Planner = Callable[[float, np.ndarray], tuple[Sequence[float], float]]
"""planner(t_s since the guarded flight began, core state (16,)) -> (v_core (3,), yaw rate).

A planner may also have ``observe(points_core (K, 3), stamp_s)``: it is then given the
filter's cloud (the memory's snapshot, what the companion sees) whenever it is rebuilt."""


def ned_to_core(v_ned: object) -> np.ndarray:
    """NED -> core z-up (n, -e, -d); (3,) or (N, 3)."""
    return np.asarray(v_ned, dtype=np.float64) * _FLIP


def scan_to_core(
    scan: Scan,
    mount_offset_frd_m: object = (0.0, 0.0, 0.0),
    pose_ned: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """A scan's FLU sensor points -> core world frame, with ``pose_ned`` = (position NED,
    R body FRD -> NED) or, when None, the true pose at the scan stamp (``scan``'s own).

    p_frd = R_SENSOR_TO_BODY p_flu + offset;  p_ned = position + R_body_to_ned p_frd;
    p_core = diag(1, -1, -1) p_ned.
    """
    position, rotation = (
        (scan.position_ned, scan.rotation_body_to_ned) if pose_ned is None else pose_ned
    )
    pts = np.asarray(scan.points_flu, dtype=np.float64)
    body = pts @ R_SENSOR_TO_BODY.T + np.asarray(mount_offset_frd_m, dtype=np.float64)
    ned = body @ np.asarray(rotation, dtype=np.float64).T + np.asarray(position, dtype=np.float64)
    return np.ascontiguousarray(ned * _FLIP)


def scan_view(lidar: LidarConfig, pose_ned: tuple[np.ndarray, np.ndarray]) -> SensorView:
    """What a scan taken from ``pose_ned`` (position NED, R body FRD -> NED) could have seen,
    in the core frame: as the daemon's ``cloud_ingest`` gives every scan to its memory, so that
    the floor that the lidar's blind cone hides under the vehicle is remembered (up to the
    memory's blind age) instead of forgotten after ``memory_age_s``."""
    position, rotation = pose_ned
    rotation = np.asarray(rotation, dtype=np.float64)
    origin_ned = np.asarray(position, dtype=np.float64) + rotation @ np.asarray(
        lidar.mount_offset_frd_m, dtype=np.float64
    )
    low_deg, high_deg = lidar.vertical_fov_deg
    return SensorView(
        origin_m=ned_to_core(origin_ned),
        rotation_world_from_sensor=np.diag(_FLIP) @ rotation @ R_SENSOR_TO_BODY,
        elevation_min_rad=math.radians(low_deg),
        elevation_max_rad=math.radians(high_deg),
        azimuth_half_width_rad=math.radians(lidar.horizontal_fov_deg) / 2.0,
        max_range_m=lidar.max_range_m,
    )


def estimated_scan_pose(sim: Simulation, scan: Scan) -> tuple[np.ndarray, np.ndarray]:
    """The pose the autopilot's estimate gives at ``scan``'s stamp (NED position, R body FRD
    -> NED): the true pose plus the estimator's position error; the shim's estimator leaves
    the attitude exact (see the module docstring, "Scan pose"). Call it when the scan is
    taken (``Simulation.on_scan``)."""
    error = np.asarray(sim.estimator.position_error_ned, dtype=np.float64).reshape(3)
    return scan.position_ned + error, scan.rotation_body_to_ned


@dataclass
class ConstantVelocity:
    """A scripted planner: one core-frame velocity (and yaw rate), always."""

    v_core_mps: Sequence[float]
    yaw_rate_radps: float = 0.0

    def __call__(self, t_s: float, x_core: np.ndarray) -> tuple[Sequence[float], float]:
        return self.v_core_mps, self.yaw_rate_radps


@dataclass
class WaypointPlanner:
    """Fly at ``speed_mps`` straight towards each core-frame waypoint in turn.

    A waypoint counts as reached within ``accept_radius_m`` or once the vehicle has passed
    its plane (so a guard that pushes the vehicle aside does not make it circle back). After
    the last one: hover (``loop=False``) or start again.
    """

    waypoints_core_m: np.ndarray
    speed_mps: float = 5.0
    accept_radius_m: float = 1.0
    loop: bool = False
    index: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        w = np.asarray(self.waypoints_core_m, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != 3 or len(w) == 0 or not np.all(np.isfinite(w)):
            raise ValueError(f"waypoints_core_m must be a finite (N, 3) array, got {w.shape}")
        self.waypoints_core_m = w

    def __call__(self, t_s: float, x_core: np.ndarray) -> tuple[Sequence[float], float]:
        pos = x_core[0:3]
        w = self.waypoints_core_m
        while self.index < len(w):
            d = w[self.index] - pos
            dist = float(np.linalg.norm(d))
            nxt = w[self.index + 1] if self.index + 1 < len(w) else None
            passed = nxt is not None and float(np.dot(nxt - w[self.index], -d)) > 0.0
            if dist > self.accept_radius_m and not passed:
                return d * (self.speed_mps / dist), 0.0
            self.index += 1
            if self.index == len(w) and self.loop:
                self.index = 0
        return np.zeros(3), 0.0


def shim_vehicle(
    shim_gains: str | ControllerGains,
    shim_airframe: AirframeParams | None = None,
    estimator_noise: tuple[float, float] = (0.0, 0.0),
    estimator: str | EstimatorModel | None = None,
    exact_estimate: bool = False,
) -> dict:
    """``Simulation`` keyword arguments for the simulated vehicle.

    ``shim_gains``: a pairing name (``sitl_shim.pairings``: "px4-v1.16", "paper"; its
    airframe, position control and estimator) or the paper cascade's ``ControllerGains`` (on
    the default airframe, exact estimate). ``shim_airframe`` replaces the airframe;
    ``estimator`` (a name or spec as the CLI's ``--estimator``: "ideal", "px4-sih",
    "POS,VEL,TAU"; or a model) replaces the pairing's estimator; ``estimator_noise``
    (position m, velocity m/s), when non-zero, replaces it with an isotropic one correlated
    over 1 s (the CLI's ``--estimator-noise``); ``exact_estimate`` removes the estimator
    whatever the others say (the autopilot flies the truth).
    """
    if isinstance(shim_gains, ControllerGains):
        kwargs = {"airframe": DEFAULT_AIRFRAME, "gains": shim_gains}
    elif isinstance(shim_gains, str):
        try:
            kwargs = pairing(shim_gains).simulation_kwargs()
        except ValueError as exc:
            raise ValueError(f"shim_gains: {exc}, or ControllerGains") from None
    else:
        raise ValueError(f"shim_gains = {shim_gains!r}: a pairing name or ControllerGains")
    if shim_airframe is not None:
        kwargs["airframe"] = shim_airframe
    if estimator is not None:
        if isinstance(estimator, str):
            estimator = EstimatorModel.from_spec(estimator)
        kwargs["estimator"] = estimator
    if any(estimator_noise):
        kwargs["estimator"] = EstimatorModel.isotropic(*estimator_noise, 1.0)
    if exact_estimate:
        kwargs["estimator"] = None
    return kwargs


def _lidar(lidar: str | LidarConfig) -> LidarConfig:
    if isinstance(lidar, LidarConfig):
        return lidar
    table = {"vlp16": vlp16, "depth": depth_camera}
    if lidar not in table:
        raise ValueError(f"lidar must be one of {sorted(table)} or a LidarConfig")
    return table[lidar]()


def _core_state(
    sim: Simulation,
    mp: ModelParams,
    now_s: float,
    true_motors: bool = False,
    autopilot_integral: bool = False,
) -> VehicleState:
    """The shim's estimate as the daemon would see it: kinematics in, motors at hover, the
    autopilot's velocity integral unknown (None: the filter's prior), unless the diagnostics
    ``true_motors`` / ``autopilot_integral`` hand over the shim's own (exact, bound 0)."""
    est = sim.vehicle_state()
    motors = sim.physics.motor_speeds if true_motors else None
    integral = None
    if autopilot_integral and sim.px4_control is not None:
        integral = ned_to_core(sim.px4_control.velocity_integral_mps2)
    pos = ned_to_core(est.position_ned)
    vel = ned_to_core(est.velocity_ned)
    roll, pitch, yaw = (float(a) for a in est.euler_rad)
    p, q, r = (float(a) for a in est.body_rates_frd)
    state = VehicleState.from_kinematics(
        now_s,
        pos,
        vel,
        (roll, -pitch, -yaw),
        (p, -q, -r),
        model_params=mp,
        motor_speeds_radps=motors,
    )
    if integral is None:
        return state
    return VehicleState(state.stamp_s, state.x, integral, 0.0)


def _settle(sim: Simulation, altitude_m: float, settle_s: float | None) -> None:
    """Wait for the take-off to finish (see :func:`run_closed_loop`'s ``settle_s``)."""
    deadline = sim.t_s + 20.0
    if settle_s is not None:
        while sim.t_s < deadline and sim.mode is FlightMode.TAKEOFF:
            sim.run_for(0.1)
        sim.run_for(float(settle_s))
        return
    target_d = float(sim.airframe.ground_z_ned_m) - altitude_m
    while sim.t_s < deadline:
        sim.run_for(0.1)
        near = abs(float(sim.position_ned[2]) - target_d) < 0.1
        if near and float(np.linalg.norm(sim.velocity_ned)) < 0.1:
            break
    sim.run_for(0.5)


def run_closed_loop(
    world_spec: str | World,
    route_or_planner: Planner | Sequence[Sequence[float]],
    *,
    duration_s: float,
    preset: str | ModelParams = "px4-v1.16",
    shim_gains: str | ControllerGains = "px4-v1.16",
    filter_config: FilterConfig | None = None,
    lidar: str | LidarConfig = "vlp16",
    seed: int = 0,
    disturbance=None,
    start_ned: Sequence[float] | None = None,
    altitude_m: float = 1.5,
    speed_mps: float = 5.0,
    memory_age_s: float = 3.0,
    memory_blind_age_s: float = 30.0,
    crop_radius_m: float = 15.0,
    estimator_noise: tuple[float, float] = (0.0, 0.0),
    estimator: str | EstimatorModel | None = None,
    shim_airframe: AirframeParams | None = None,
    true_motor_speeds: bool = False,
    true_scan_pose: bool = False,
    autopilot_integral: bool = True,
    settle_s: float | None = None,
    record_trace: bool = False,
    exact_estimate: bool = False,
    scan_dropout=None,
    command_link: CommandLink | None = None,
    stop_when: Callable[[float], bool] | None = None,
) -> dict:
    """Fly ``route_or_planner`` for ``duration_s`` through the filter; return truth + stats.

    ``route_or_planner``: a :data:`Planner` callable, or core-frame waypoints (N, 3) flown at
    ``speed_mps`` by :class:`WaypointPlanner`. ``preset``: the companion's model (name or
    ``ModelParams``); the filter's horizon is the preset's recommended one unless
    ``filter_config`` sets it. ``shim_gains``: how the simulated vehicle answers, a shim
    pairing ("px4-v1.16", the default, or "paper") or cascade gains (see
    :func:`shim_vehicle`). ``altitude_m``: take-off height above the start.
    ``disturbance``: a shim ``DisturbanceProfile`` (or any object with ``force_ned(t_s)``).
    ``shim_airframe``: the simulated airframe instead of the pairing's. ``estimator``: the
    shim's estimator instead of the pairing's (see :func:`shim_vehicle`). ``estimator_noise``:
    an isotropic estimator instead of the pairing's. ``true_motor_speeds``: give the filter the
    shim's true motor speeds instead of hover speeds (a diagnostic: the daemon cannot).
    ``memory_age_s`` / ``memory_blind_age_s``: the cloud memory's age and its age for what
    later scans could not see (``CloudMemory``; the daemon's defaults are 2 s and 30 s).
    ``true_scan_pose``: transform scans with the true pose at their stamp instead of the
    estimated one (a diagnostic: the daemon has only the estimate; module docstring).
    ``autopilot_integral``: give the filter the shim autopilot's true velocity integral with
    a zero interval (default: the daemon reconstructs it from PX4's POSITION_TARGET_LOCAL_NED
    stream with an interval, ``integral_observer``, that the harness does not simulate);
    False: the state carries none, and the filter flies its prior with its fallback tube
    (PX4's anti-windup bounds: metres). ``settle_s``: after take-off, hover this
    long once PX4's take-off has finished (mode no longer ``AUTO.TAKEOFF``) and go; None
    (default) waits until the *true* height is within 0.1 m and the speed below 0.1 m/s, which
    a noisy estimator (the vehicle holds its estimate, not the truth) can take up to 20 s.
    ``exact_estimate``: no estimator error, even where the pairing has an estimator model.
    Faults (``scenario_faults``): ``scan_dropout``, an object whose ``drops(stamp_s)`` says
    that a scan never reaches the companion; ``command_link``, a ``CommandLink`` that carries
    every setpoint from the filter to the autopilot (its latency spikes delay them).
    ``stop_when``: called after every guarded command tick with the time since the guarded
    flight began; True ends the flight there, before ``duration_s`` (e.g. ``lambda t_s:
    explorer.done``: an exploration that is finished need not hover to the time limit).
    ``stopped_early`` in the result says whether it did.

    Returns a JSON-ready dict (arrays only under ``trace`` when ``record_trace``): truth
    (``min_clearance_m``, ``collisions``, ``violations``, ``distance_m``, ``duration_s`` of
    the guarded flight, ``speed_retention`` per DESIGN §6, final position/velocity in the
    core frame) and ``filter`` (steps, interventions, reasons, step p50/p99 µs, cloud size,
    setpoint ``chatter``: :meth:`metrics.Chatter.as_dict`).
    """
    if not (math.isfinite(duration_s) and 0.0 < duration_s <= 3600.0):
        raise ValueError(f"duration_s = {duration_s!r}: accepted (0, 3600] s")
    world = load_world(world_spec, seed=seed) if isinstance(world_spec, str) else world_spec
    planner: Planner
    if callable(route_or_planner):
        planner = route_or_planner
    else:
        planner = WaypointPlanner(np.asarray(route_or_planner, dtype=np.float64), speed_mps)
    mp = get_preset(preset) if isinstance(preset, str) else preset
    cfg = (filter_config or FilterConfig()).validate()
    lidar_cfg = _lidar(lidar)
    sim = Simulation(
        world,
        **shim_vehicle(shim_gains, shim_airframe, estimator_noise, estimator, exact_estimate),
        lidar=lidar_cfg,
        disturbance=disturbance,
        seed=seed,
        hard_margin_m=cfg.hard_margin_m,
        start_ned=start_ned,
        mavlink=False,
    )
    filt = SafetyFilter(cfg, mp)
    filt.warm_up()
    memory = CloudMemory(voxel_m=0.1, max_age_s=memory_age_s, blind_max_age_s=memory_blind_age_s)
    pending: list[tuple[Scan, tuple[np.ndarray, np.ndarray]]] = []

    def on_scan(scan: Scan) -> None:
        if scan_dropout is not None and scan_dropout.drops(scan.stamp_s):
            return  # lost between the lidar and the companion
        if true_scan_pose:
            pending.append((scan, (scan.position_ned, scan.rotation_body_to_ned)))
        else:
            pending.append((scan, estimated_scan_pose(sim, scan)))

    sim.on_scan.append(on_scan)
    mount = lidar_cfg.mount_offset_frd_m
    observe = getattr(planner, "observe", None)

    # Take off under the autopilot's own position control and settle.
    if not sim.arm().accepted:
        raise RuntimeError("the simulated vehicle refused to arm")
    if not sim.takeoff(altitude_m).accepted:
        raise RuntimeError("the simulated vehicle refused to take off")
    _settle(sim, altitude_m, settle_s)

    cloud: CloudSnapshot | None = None
    cloud_sizes: list[int] = []

    def ingest(now_s: float, center: np.ndarray) -> None:
        nonlocal cloud
        if not pending:
            return
        # In stamp order, the take-off's scans too: as the daemon, which runs from before
        # take-off, the memory keeps what they saw of the floor while later scans cannot see it.
        for scan, pose in pending:
            view = scan_view(lidar_cfg, pose)
            memory.insert(scan_to_core(scan, mount, pose), scan.stamp_s, view.origin_m, view=view)
        pending.clear()
        pts, ages, newest, _ = memory.snapshot_with_ages(now_s, center, crop_radius_m)
        stamp = newest if math.isfinite(newest) else now_s
        # each point's age at the stamp, as the daemon's ingest passes it (the filter's
        # estimate_cover_point_age grows the tube by it)
        cloud = CloudSnapshot.from_points(
            stamp, pts, ages_s=ages, views=memory.observed_views(now_s)
        )
        cloud_sizes.append(int(pts.shape[0]))
        if observe is not None:
            observe(pts, stamp)

    link = CommandLink() if command_link is None else command_link
    period = cfg.command_period_s
    step_us: list[float] = []
    reasons: dict[str, int] = {}
    interventions = 0
    holds_sent = 0
    commanded_speed_sum = 0.0
    true_speed_sum = 0.0
    n_ticks = 0
    sent_steps: list[FilterStep] = []
    trace: dict[str, list] = {k: [] for k in _TRACE_KEYS}

    def tick(now_s: float, guarded: bool, t_rel: float) -> None:
        nonlocal interventions, holds_sent, commanded_speed_sum, true_speed_sum, n_ticks
        state = _core_state(sim, mp, now_s, true_motor_speeds, autopilot_integral)
        ingest(now_s, state.x[0:3])
        if guarded:
            v_des, yaw_des = planner(t_rel, state.x)
        else:
            v_des, yaw_des = (0.0, 0.0, 0.0), 0.0
        command = Command(now_s, v_des, yaw_des)
        t0 = time.perf_counter()
        decision = filt.step(state, cloud, command, now_s)
        dt_us = 1e6 * (time.perf_counter() - t0)
        hold = decision.hold_position_m
        if hold is not None:
            # As the daemon's control_step: a position setpoint at the hold (core -> NED),
            # with v_safe as its velocity feed-forward where non-zero (a moving hold).
            hold_ned = (float(hold[0]), -float(hold[1]), -float(hold[2]))
            v = decision.v_safe
            moving = bool(np.any(v != 0.0))
            target = PositionTarget(
                FRAME_LOCAL_NED,
                POSITION_VELOCITY_TYPE_MASK_YAW_RATE if moving else POSITION_TYPE_MASK_YAW_RATE,
                position_ned=hold_ned,
                velocity_ned=(float(v[0]), -float(v[1]), -float(v[2])),
                yaw_rate_radps=0.0,
            )
            link.send(now_s, lambda: sim.set_offboard_target(target))
        else:
            vn, ve, vd, r = decision.command * np.array([1.0, -1.0, -1.0, -1.0])
            velocity = [vn, ve, vd]
            link.send(now_s, lambda: sim.set_offboard_velocity(velocity, float(r)))
        if not guarded:
            return
        holds_sent += int(hold is not None)
        step_us.append(dt_us)
        reasons[decision.reason.value] = reasons.get(decision.reason.value, 0) + 1
        interventions += int(decision.intervening)
        # what went out: the velocity setpoint, or a hold's feed-forward (v_safe, zero for a
        # static hold)
        sent = tuple(decision.v_safe)
        sent_steps.append(
            FilterStep(now_s, tuple(decision.v_des), sent, decision.intervening, hold is not None)
        )
        commanded_speed_sum += float(np.linalg.norm(decision.v_des))
        true_speed_sum += float(np.linalg.norm(sim.velocity_ned))
        n_ticks += 1
        if record_trace:
            trace["t_s"].append(now_s)
            trace["pos"].append(ned_to_core(sim.position_ned))
            trace["vel"].append(ned_to_core(sim.velocity_ned))
            trace["est_pos"].append(state.x[0:3].copy())
            trace["est_vel"].append(state.x[3:6].copy())
            trace["v_des"].append(np.array(decision.v_des))
            trace["v_safe"].append(np.array(decision.v_safe))
            trace["hold"].append(np.full(3, np.nan) if hold is None else np.array(hold))
            trace["reason"].append(decision.reason.value)
            trace["commit"].append(decision.commit)
            trace["h_now_m"].append(decision.h_now_m)
            trace["h_T_m"].append(decision.h_T_m)
            trace["h_commit_m"].append(decision.h_commit_m)
            trace["lambda"].append(decision.lambda_)
            trace["v_b"].append(np.array(decision.v_b))
            trace["v_perf"].append(np.array(decision.v_perf))
            trace["nearest"].append(np.array(decision.nearest_point))
            trace["ranked_by"].append(decision.least_unsafe_by if decision.least_unsafe else "")
            truth_now = sim.truth.clearance.clearance_m(sim.position_ned) if sim.truth else math.nan
            trace["clearance_m"].append(truth_now)
            # The autopilot's true velocity integral (px4-v1.16 only; core frame): what the
            # filter, like the daemon, does not observe (it assumes drag x velocity).
            ctl = sim.px4_control
            integral = np.full(3, np.nan) if ctl is None else ctl.velocity_integral_mps2
            trace["integral_true"].append(ned_to_core(integral))

    # Stream the guard's answer to "hold" before the switch (PX4 needs > 2 Hz first).
    t_pre_end = sim.t_s + 0.5
    while sim.t_s < t_pre_end:
        tick(sim.t_s, False, 0.0)
        link.run_until(sim, sim.t_s + period)
    if not sim.start_offboard().accepted:
        raise RuntimeError("the simulated autopilot refused offboard")
    # The guarded flight's truth starts here (take-off and hover are the autopilot's own).
    takeoff_truth = sim.truth.summary() if sim.truth is not None else {}
    if sim.truth is not None:
        sim.truth = TruthRecorder(sim.truth.clearance, cfg.hard_margin_m)
    distance0 = sim.distance_m
    t_start = sim.t_s
    start_core = ned_to_core(sim.position_ned)
    stopped_early = False
    while sim.t_s < t_start + duration_s - 1e-9:
        tick(sim.t_s, True, sim.t_s - t_start)
        link.run_until(sim, sim.t_s + period)
        if stop_when is not None and stop_when(sim.t_s - t_start):
            stopped_early = sim.t_s < t_start + duration_s - 1e-9
            break
    sim.set_offboard_velocity(None)

    truth = sim.summary()
    step = np.array(step_us) if step_us else np.zeros(1)
    result = {
        "world": world.name,
        "preset": mp.name,
        "shim_gains": shim_gains if isinstance(shim_gains, str) else "custom",
        "estimator": sim.estimator.model.name,
        "disturbance_bound_n": float(getattr(disturbance, "bound_n", 0.0)),
        "horizon_s": filt.horizon_s,
        "seed": int(seed),
        "duration_s": sim.t_s - t_start,
        "stopped_early": stopped_early,
        "t_start_s": t_start,
        "min_clearance_m": truth.get("min_clearance_m"),
        "collisions": int(truth.get("collisions", 0)),
        "violations": int(truth.get("violations", 0)),
        "hard_margin_m": cfg.hard_margin_m,
        "distance_m": sim.distance_m - distance0,
        "mean_speed_mps": true_speed_sum / max(n_ticks, 1),
        "mean_commanded_speed_mps": commanded_speed_sum / max(n_ticks, 1),
        "speed_retention": (true_speed_sum / commanded_speed_sum) if commanded_speed_sum else None,
        "start_position_core_m": start_core.tolist(),
        "final_position_core_m": ned_to_core(sim.position_ned).tolist(),
        "final_velocity_core_mps": ned_to_core(sim.velocity_ned).tolist(),
        "takeoff_min_clearance_m": takeoff_truth.get("min_clearance_m"),
        "final_mode": sim.mode.px4_name,
        "offboard_at_end": sim.mode is FlightMode.OFFBOARD,
        "scan_pose": "truth" if true_scan_pose else "estimate",
        "integral": "autopilot" if autopilot_integral else "prior",
        "setpoints_rejected": int(truth["autopilot"]["setpoints_rejected"]),
        "truth": {
            k: truth.get(k)
            for k in (
                "min_clearance_m",
                "min_clearance_t_s",
                "min_clearance_position_ned",
                "collisions",
                "violations",
                "time_in_violation_s",
                "distance_m",
                "duration_s",
                "mean_speed_mps",
                "max_speed_mps",
                "speed_retention",
            )
        },
        "filter": {
            "steps": n_ticks,
            "interventions": interventions,
            "intervention_fraction": interventions / max(n_ticks, 1),
            "holds_sent": holds_sent,
            "chatter": chatter(sent_steps).as_dict(),
            "reasons": dict(sorted(reasons.items())),
            "step_us_p50": float(np.percentile(step, 50)),
            "step_us_p99": float(np.percentile(step, 99)),
            "step_us_max": float(step.max()),
            "cloud_points_mean": float(np.mean(cloud_sizes)) if cloud_sizes else 0.0,
            "cloud_points_max": int(max(cloud_sizes)) if cloud_sizes else 0,
            "dt_s": filt.dt_s,
        },
    }
    if record_trace:
        result["trace"] = {
            k: (
                np.array(v).reshape(-1, 3)
                if k in _TRACE_VECTORS
                else (v if k in ("reason", "commit") else np.array(v))
            )
            for k, v in trace.items()
        }
    return result
