"""The in-process simulation: physics, autopilot, lidar, truth and MAVLink on a simulated clock.

``Simulation`` composes the shim's parts without sockets or clock reads, so tests and benchmarks
can fly it as fast as the CPU allows:

- physics (``QuadrotorPhysics``, RK4) and the inner velocity controller
  (``VelocityController``, eqs. (17)-(21)) at ``physics_rate_hz`` (default 1 kHz);
- the PX4-like autopilot (``Autopilot``: modes, offboard rules, position hold) at
  ``autopilot_rate_hz`` (default 250 Hz, PX4's multicopter position controller rate class);
- the position controller: ``position_control="cascade"`` (the autopilot's velocity demand
  flown by the paper's cascade, ``VelocityController``) or ``"px4-v1.16"`` (PX4 v1.16's
  position and velocity PID, ``sitl_shim.px4_position_control``, at the autopilot rate,
  commanding attitude and thrust to the inner attitude loop at the physics rate);
- the estimator (``sitl_shim.estimator``): truth plus Gauss-Markov errors, the velocity error
  per body axis and the position error per NED axis; the autopilot flies on the estimate, and
  ODOMETRY reports those variances as its covariance;
- lidar scans at the lidar's rate (``on_scan`` callbacks, ``last_scan``);
- truth (``TruthRecorder``) at every physics step while the vehicle is airborne: in take-off
  and landing, below ``(body_radius_m + hard_margin_m) / cos(30 deg)`` above the ground plane
  (lift-off and touch-down, on a floor sloping up to 30 deg) it is not recorded, so standing
  on the ground is not a collision; in any other mode every step is;
- the ground plane starts at the start position; while the autopilot lands (LAND, RTL) it is
  moved to the world's surface under the vehicle (a ray cast straight down; the start's plane
  where nothing is below), so a landing on a cave floor higher or lower than the start, or on
  an obstacle's top, touches down on that surface instead of passing into it or stopping in
  the air;
- MAVLink links (``MavlinkVehicle``): bytes in through :meth:`handle_mavlink`, bytes out from
  :meth:`outgoing_mavlink`.

The summary's ``duration_s``, ``distance_m`` and ``mean_speed_mps`` are integrated here over the
airborne time (the recorder's own integrals would count the time on the ground as one step).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from sitl_shim.autopilot import (
    FRAME_LOCAL_NED,
    LANDED_ON_GROUND,
    Autopilot,
    CommandOutcome,
    Estimate,
    ParamStore,
    PositionTarget,
    TrajectorySetpoint,
)
from sitl_shim.control import PositionHold, VelocityController, thrust_voltage_v
from sitl_shim.estimator import Estimator, EstimatorModel
from sitl_shim.mavlink_vehicle import MavlinkVehicle, VehicleState
from sitl_shim.params import DEFAULT_AIRFRAME, DEFAULT_GAINS, AirframeParams, ControllerGains
from sitl_shim.physics import QuadrotorPhysics, rotation_ned_from_frd
from sitl_shim.px4_modes import FlightMode
from sitl_shim.udp_link import LinkFaults

VELOCITY_TYPE_MASK = 0x05C7  # ignore position, acceleration and yaw: velocity + yaw rate
_ESTIMATOR_TAU_S = 1.0  # of the legacy ``estimator_noise`` pair
POSITION_CONTROLS = ("cascade", "px4-v1.16")
_MAX_OUTBOX = 20000
_CLIENT_SETPOINT_RATE_HZ = 50.0


@dataclass(frozen=True)
class Scan:
    """One lidar scan: FLU sensor-frame points and the true pose they were taken from."""

    stamp_s: float
    points_flu: np.ndarray
    position_ned: np.ndarray
    rotation_body_to_ned: np.ndarray


@dataclass
class _Link:
    vehicle: MavlinkVehicle
    outbox: deque
    outgoing_faults: LinkFaults | None = None
    incoming_faults: LinkFaults | None = None
    dropped: int = 0


def open_world(size_m: float = 2000.0):
    """A world with nothing but a square ground plane at z = 0 (NED), for ``world=None``."""
    from sitl_shim.worlds import World

    h = size_m / 2.0
    vertices = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    triangles = np.array([[0, 1, 2], [0, 2, 3]])
    return World(
        name="open",
        vertices_ned=vertices,
        triangles=triangles,
        start_ned=np.zeros(3),
        start_yaw_rad=0.0,
        description=f"open space over a {size_m:.0f} m square ground plane",
    )


class Simulation:
    """See the module docstring. Time starts at 0 with the vehicle disarmed on the ground."""

    def __init__(
        self,
        world=None,
        *,
        airframe: AirframeParams = DEFAULT_AIRFRAME,
        gains: ControllerGains = DEFAULT_GAINS,
        physics_rate_hz: float = 1000.0,
        autopilot_rate_hz: float = 250.0,
        lidar=None,
        disturbance=None,
        estimator_noise: tuple[float, float] = (0.0, 0.0),
        estimator: EstimatorModel | Estimator | None = None,
        position_control: str = "cascade",
        seed: int = 0,
        hard_margin_m: float = 0.2,
        params: dict[str, float] | None = None,
        start_ned=None,
        start_yaw_rad: float | None = None,
        mavlink: bool = True,
        truth: bool = True,
        mavlink_faults: tuple[LinkFaults | None, LinkFaults | None] = (None, None),
    ) -> None:
        if not (math.isfinite(physics_rate_hz) and 500.0 <= physics_rate_hz <= 20000.0):
            raise ValueError(f"physics_rate_hz = {physics_rate_hz!r}: accepted range [500, 20000]")
        if not (math.isfinite(autopilot_rate_hz) and 10.0 <= autopilot_rate_hz <= physics_rate_hz):
            raise ValueError(
                f"autopilot_rate_hz = {autopilot_rate_hz!r}: accepted range [10, physics_rate_hz]"
            )
        noise = tuple(float(v) for v in estimator_noise)
        if len(noise) != 2 or not all(math.isfinite(v) and 0.0 <= v <= 10.0 for v in noise):
            raise ValueError(
                f"estimator_noise = {estimator_noise!r}: two std devs (position m, velocity m/s) "
                "in [0, 10]"
            )
        if position_control not in POSITION_CONTROLS:
            raise ValueError(
                f"position_control = {position_control!r}: one of {', '.join(POSITION_CONTROLS)}"
            )
        if estimator is None:
            estimator = EstimatorModel.isotropic(noise[0], noise[1], _ESTIMATOR_TAU_S)
        elif any(noise):
            raise ValueError("give estimator or estimator_noise, not both")
        self.world = world if world is not None else open_world()
        start = np.array(
            self.world.start_ned if start_ned is None else start_ned, dtype=np.float64
        ).reshape(3)
        if not np.all(np.isfinite(start)):
            raise ValueError(f"start_ned = {start_ned!r} must be finite")
        yaw0 = float(self.world.start_yaw_rad if start_yaw_rad is None else start_yaw_rad)
        self.position_control = position_control
        extra_specs = ()
        if position_control == "px4-v1.16":
            from sitl_shim.px4_position_control import POSITION_CONTROL_SPECS, airframe_specs

            extra_specs = POSITION_CONTROL_SPECS + airframe_specs(airframe)
        param_store = ParamStore(params, extra_specs)
        if position_control == "px4-v1.16":
            # SIH reads its airframe parameters at start; so does the shim.
            airframe = replace(
                airframe,
                drag_linear_xy_n_per_mps=param_store["SIH_KDV"],
                drag_linear_z_n_per_mps=param_store["SIH_KDV"],
                drag_quadratic_n_per_mps2=param_store["SIM_KDV_QUAD"],
            )
        # The physics' ground plane is where the vehicle starts.
        self.airframe = replace(airframe, ground_z_ned_m=float(start[2])).validate()
        self.gains = gains.validate()
        self.dt_s = 1.0 / float(physics_rate_hz)
        self._ap_every = max(1, int(round(physics_rate_hz / autopilot_rate_hz)))
        self.physics = QuadrotorPhysics(self.airframe)
        self.physics.reset(start, yaw_rad=yaw0, on_ground=True)
        self.controller = VelocityController(self.airframe, self.gains)
        self.autopilot = Autopilot(
            param_store,
            PositionHold(self.gains),
            px4_setpoints=position_control == "px4-v1.16",
        )
        self.px4_control = None
        if position_control == "px4-v1.16":
            from sitl_shim.px4_position_control import Px4PositionControl

            self.px4_control = Px4PositionControl(param_store)
        self.last_control = None  # the px4 controller's last ControlOutput (telemetry)
        self._attitude_target = (0.0, 0.0)
        self._thrust_voltage_v = 0.0
        self.disturbance = disturbance
        self.hard_margin_m = float(hard_margin_m)
        self.seed = int(seed)
        self.t_s = 0.0
        self._step_index = 0
        self.estimator = (
            estimator if isinstance(estimator, Estimator) else Estimator(estimator, self.seed)
        )
        self._vel_err_ned = np.zeros(3)
        self._estimate_state = self.physics.state
        self._output_v = np.zeros(3)
        self._output_yaw_rate = 0.0
        self._output_armed = False
        self._last_volts = np.zeros(4)
        self._zero4 = np.zeros(4)
        self._zero3 = np.zeros(3)
        self._client_target: PositionTarget | None = None
        self._client_next_t = 0.0
        # Truth.
        self.truth = None
        if truth:
            from sitl_shim.truth import TruthClearance, TruthRecorder

            clearance = TruthClearance(self.world, self.airframe.body_radius_m)
            self.truth = TruthRecorder(clearance, self.hard_margin_m)
        # A floor sloping at up to _GROUND_SLOPE_RAD comes within body radius + hard margin of
        # the body's centre while its height over the ground straight below is still the
        # larger (distance = height * cos(slope)): the take-off and landing band covers that.
        self._truth_floor_m = (self.airframe.body_radius_m + self.hard_margin_m) / math.cos(
            _GROUND_SLOPE_RAD
        )
        self._terrain_scene = None  # built on the first landing (a ray cast needs the mesh)
        self.airborne_time_s = 0.0
        self.distance_m = 0.0
        self._speed_integral = 0.0
        self._last_truth_pos: tuple[float, float, float] | None = None
        # Lidar.
        self.lidar = None
        self.last_scan: Scan | None = None
        self.scans: deque[Scan] = deque(maxlen=8)
        self.on_scan: list[Callable[[Scan], None]] = []
        self._next_scan_t = math.inf
        if lidar is not None:
            from sitl_shim.lidar import Lidar

            self.lidar = Lidar(self.world, lidar, seed=self.seed)
            self._scan_period_s = 1.0 / float(lidar.rate_hz)
            self._next_scan_t = self._scan_period_s
        # MAVLink.
        self.links: list[_Link] = []
        if mavlink:
            self.add_link(
                "onboard", outgoing_faults=mavlink_faults[0], incoming_faults=mavlink_faults[1]
            )
        self._tick_autopilot()

    # ----------------------------------------------------------------- links
    def add_link(
        self,
        link_mode: str = "onboard",
        *,
        outgoing_faults: LinkFaults | None = None,
        incoming_faults: LinkFaults | None = None,
    ) -> MavlinkVehicle:
        """Add a MAVLink link (PX4 runs one per peer); returns its vehicle endpoint.

        ``outgoing_faults`` / ``incoming_faults`` delay, lose or drop frames on the simulated
        clock, as the UDP adapter does on the wall clock.
        """
        vehicle = MavlinkVehicle(self.autopilot, link_mode=link_mode)
        out_f = outgoing_faults if outgoing_faults is not None and outgoing_faults.active else None
        in_f = incoming_faults if incoming_faults is not None and incoming_faults.active else None
        self.links.append(_Link(vehicle, deque(), out_f, in_f))
        return vehicle

    @property
    def mavlink(self) -> MavlinkVehicle:
        """The first link (added on demand)."""
        if not self.links:
            self.add_link("onboard")
        return self.links[0].vehicle

    def handle_mavlink(self, data: bytes, link: int = 0) -> None:
        """Bytes from a peer on ``link`` at the current simulated time; bad bytes never raise."""
        if not self.links:
            self.add_link("onboard")
        slot = self.links[link]
        if slot.incoming_faults is not None:
            slot.incoming_faults.submit(self.t_s, bytes(data))
        else:
            slot.vehicle.receive(data, self.t_s)

    def outgoing_mavlink(self, link: int = 0) -> list[bytes]:
        """MAVLink frames the vehicle sent on ``link`` since the last call (one per message)."""
        if not self.links:
            return []
        box = self.links[link].outbox
        out = list(box)
        box.clear()
        return out

    # ----------------------------------------------------------------- direct control (tests)
    def arm(self) -> CommandOutcome:
        return self.autopilot.arm(self.t_s)

    def disarm(self, force: bool = False) -> CommandOutcome:
        return self.autopilot.disarm(self.t_s, force)

    def takeoff(self, height_m: float | None = None) -> CommandOutcome:
        return self.autopilot.takeoff(self.t_s, height_m)

    def land(self) -> CommandOutcome:
        return self.autopilot.land(self.t_s)

    def hold(self) -> CommandOutcome:
        return self.autopilot.hold(self.t_s)

    def set_mode(self, mode: FlightMode) -> CommandOutcome:
        return self.autopilot.set_mode(self.t_s, mode)

    def set_offboard_velocity(self, velocity_ned, yaw_rate_radps: float = 0.0) -> None:
        """Stream a velocity setpoint (LOCAL_NED, mask 0x05C7) at 50 Hz, as a client would;
        ``None`` stops the stream (and so, after COM_OF_LOSS_T, trips the failsafe)."""
        if velocity_ned is None:
            self.set_offboard_target(None)
            return
        v = np.asarray(velocity_ned, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(v)) or not math.isfinite(yaw_rate_radps):
            raise ValueError(f"velocity_ned = {velocity_ned!r} must be 3 finite numbers")
        self.set_offboard_target(
            PositionTarget(
                FRAME_LOCAL_NED,
                VELOCITY_TYPE_MASK,
                velocity_ned=(float(v[0]), float(v[1]), float(v[2])),
                yaw_rate_radps=float(yaw_rate_radps),
            )
        )

    def set_offboard_target(self, target: PositionTarget | None) -> None:
        """Stream any SET_POSITION_TARGET_LOCAL_NED at 50 Hz, as a client would (``None``
        stops the stream); the autopilot applies PX4's type-mask rules to it."""
        self._client_target = target
        if target is not None:
            self._client_next_t = self.t_s
            self._send_client_setpoint()

    def start_offboard(self) -> CommandOutcome:
        return self.autopilot.set_mode(self.t_s, FlightMode.OFFBOARD)

    def _send_client_setpoint(self) -> None:
        target = self._client_target
        assert target is not None
        self.autopilot.offboard_setpoint(self.t_s, target)
        self._client_next_t = self.t_s + 1.0 / _CLIENT_SETPOINT_RATE_HZ

    # ----------------------------------------------------------------- state
    @property
    def mode(self) -> FlightMode:
        return self.autopilot.mode

    @property
    def armed(self) -> bool:
        return self.autopilot.armed

    @property
    def position_ned(self) -> np.ndarray:
        return self.physics.position_ned

    @property
    def velocity_ned(self) -> np.ndarray:
        return self.physics.velocity_ned

    def vehicle_state(self) -> VehicleState:
        """The estimate as the telemetry reports it."""
        x = self._estimate_state
        volts = self._last_volts
        throttle = float(np.mean(volts)) / self.airframe.voltage_max_v
        return VehicleState(
            position_ned=x[0:3].copy(),
            velocity_ned=x[3:6].copy(),
            euler_rad=x[6:9].copy(),
            body_rates_frd=x[9:12].copy(),
            position_std_m=self.estimator.model.position_std_m,
            velocity_std_mps=self.estimator.model.velocity_std_mps,
            throttle=throttle,
            position_target=self._position_target(),
        )

    def _position_target(self):
        """The position controller's setpoint as PX4 reports it (POSITION_TARGET_LOCAL_NED)."""
        if not self._output_armed:
            return None
        ctl = self.last_control
        if ctl is not None:
            return (ctl.position_sp_ned, ctl.velocity_sp_ned, ctl.acceleration_sp_ned)
        nan3 = np.full(3, np.nan)
        return (nan3, np.array(self._output_v, dtype=np.float64), nan3)

    def truth_record(self) -> dict:
        """The ``sim/truth`` record (true pose, velocity, clearance, counts) at the current time."""
        x = self.physics.state
        if self.truth is not None:
            record = self.truth.truth_record(self.t_s)
        else:
            record = {"t_s": self.t_s}
        record["position_ned"] = x[0:3].tolist()
        record["velocity_ned"] = x[3:6].tolist()
        record["q_body_to_ned_wxyz"] = self.physics.quaternion_wxyz.tolist()
        record["euler_rad"] = x[6:9].tolist()
        record["armed"] = self.autopilot.armed
        record["mode"] = self.autopilot.mode.px4_name
        record["on_ground"] = self.physics.on_ground
        return record

    def summary(self) -> dict:
        """The run's summary (``--summary FILE``): truth counts plus airborne kinematics."""
        out: dict = self.truth.summary() if self.truth is not None else {}
        duration = self.airborne_time_s
        out["duration_s"] = duration
        out["sim_time_s"] = self.t_s
        out["distance_m"] = self.distance_m
        out["mean_speed_mps"] = self._speed_integral / duration if duration > 0 else 0.0
        if self.truth is None:
            out.update(min_clearance_m=None, collisions=0, violations=0, speed_retention=None)
        c = self.autopilot.counters
        out["autopilot"] = {
            "setpoints_accepted": c.setpoints_accepted,
            "setpoints_rejected": c.setpoints_rejected,
            "offboard_losses": c.offboard_losses,
            "arm_denied": c.arm_denied,
            "mode_denied": c.mode_denied,
            "final_mode": self.autopilot.mode.px4_name,
            "armed": self.autopilot.armed,
        }
        out["mavlink"] = [
            {
                "messages_in": link.vehicle.counters.messages_in,
                "messages_out": link.vehicle.counters.messages_out,
                "bad_data": link.vehicle.counters.bad_data,
                "errors": link.vehicle.counters.errors,
                "setpoints_rejected": link.vehicle.counters.setpoints_rejected,
                "outbox_dropped": link.dropped,
            }
            for link in self.links
        ]
        return out

    # ----------------------------------------------------------------- time
    def step(self, dt_s: float | None = None) -> None:
        """Advance by ``dt_s`` (rounded to whole physics steps, at least one)."""
        n = 1 if dt_s is None else max(1, int(round(float(dt_s) / self.dt_s)))
        for _ in range(n):
            self._physics_step()

    def run_until(self, t_s: float) -> None:
        """Advance until the simulated time reaches ``t_s``."""
        if not math.isfinite(t_s):
            raise ValueError(f"t_s = {t_s!r} must be finite")
        end = float(t_s) - 0.5 * self.dt_s
        while self.t_s < end:
            self._physics_step()

    def run_for(self, duration_s: float) -> None:
        self.run_until(self.t_s + float(duration_s))

    # ----------------------------------------------------------------- internals
    def _update_estimate(self, dt_s: float) -> None:
        est = self.estimator
        if est.is_ideal:
            self._estimate_state = self.physics.state
            return
        est.advance(dt_s)
        x = np.empty(16)
        self._vel_err_ned = est.estimate_into(self.physics._x, x)
        self._estimate_state = x

    def _tick_autopilot(self) -> None:
        dt_ap = self.dt_s * self._ap_every
        self._update_estimate(dt_ap)
        x = self._estimate_state
        est = Estimate(
            position_ned=x[0:3],
            velocity_ned=x[3:6],
            yaw_rad=float(x[8]),
            landed=self.physics.on_ground,
        )
        was_armed = self._output_armed
        out = self.autopilot.update(self.t_s, est)
        self._output_armed = out.armed
        self._output_v = out.velocity_ned
        self._output_yaw_rate = out.yaw_rate_radps
        if self.px4_control is not None:
            self._tick_px4_control(out, est, dt_ap, out.armed and not was_armed)
        if self.autopilot.mode in _LANDING_MODES and not self.physics.on_ground:
            self._follow_terrain()
        texts = self.autopilot.drain_statustexts()
        for link in self.links:
            if link.incoming_faults is not None:
                for data in link.incoming_faults.release(self.t_s):
                    link.vehicle.receive(data, self.t_s)
            for severity, text in texts:
                link.vehicle.queue_statustext(severity, text)
            frames = link.vehicle.poll(self.t_s, self.vehicle_state)
            if link.outgoing_faults is not None:
                for frame in frames:
                    link.outgoing_faults.submit(self.t_s, frame)
                frames = link.outgoing_faults.release(self.t_s)
            if frames:
                link.outbox.extend(frames)
                while len(link.outbox) > _MAX_OUTBOX:
                    link.outbox.popleft()
                    link.dropped += 1

    def _tick_px4_control(self, out, est: Estimate, dt_s: float, just_armed: bool) -> None:
        """PX4's position controller on the estimate; its attitude and thrust are held until
        the next tick (PX4's mc_pos_control -> vehicle_attitude_setpoint)."""
        ctl = self.px4_control
        assert ctl is not None
        if just_armed or est.landed:
            ctl.reset()  # PX4 resets the integrals on arming and while landed
        if not out.armed:
            self.last_control = None
            return
        setpoint = out.trajectory
        if setpoint is None:
            setpoint = TrajectorySetpoint.velocity(out.velocity_ned)
        result = ctl.update(dt_s, est.position_ned, est.velocity_ned, est.yaw_rad, setpoint)
        self.last_control = result
        self._attitude_target = (result.roll_rad, result.pitch_rad)
        thrust_n = result.collective_thrust * 4.0 * self.autopilot.params["SIH_T_MAX"]
        self._thrust_voltage_v = thrust_voltage_v(self.airframe, thrust_n)

    def _physics_step(self) -> None:
        dt = self.dt_s
        if self._client_target is not None and self.t_s >= self._client_next_t:
            self._send_client_setpoint()
        if self._step_index % self._ap_every == 0 and self._step_index > 0:
            self._tick_autopilot()
        phys = self.physics
        if self._output_armed and self.px4_control is not None:
            roll, pitch = self._attitude_target
            volts = self.controller.attitude_voltages_unchecked(
                phys._x, roll, pitch, self._output_yaw_rate, self._thrust_voltage_v
            )
        elif self._output_armed:
            state = phys._x
            if not self.estimator.is_ideal:
                state = phys.state
                state[3:6] += self._vel_err_ned
            volts = self.controller.voltages(state, self._output_v, self._output_yaw_rate)
        else:
            volts = self._zero4
        self._last_volts = volts
        force = self._zero3 if self.disturbance is None else self.disturbance.force_ned(self.t_s)
        phys.step(dt, volts, force)
        self._step_index += 1
        self.t_s = self._step_index * dt
        self._record_truth()
        if self.t_s >= self._next_scan_t:
            self._scan()

    def _follow_terrain(self) -> None:
        """Put the ground plane on the world's surface straight below the vehicle (if any)."""
        if self._terrain_scene is None:
            from sitl_shim._o3d import import_open3d
            from sitl_shim.lidar import build_scene

            self._terrain_scene = build_scene(self.world)
            self._o3d = import_open3d()
        p = self.physics._x
        ray = np.array([[p[0], p[1], p[2], 0.0, 0.0, 1.0]], dtype=np.float32)
        hit = float(self._terrain_scene.cast_rays(self._o3d.core.Tensor(ray))["t_hit"].numpy()[0])
        ground = float(p[2]) + hit if math.isfinite(hit) else self.airframe.ground_z_ned_m
        self.physics.set_ground_z_ned_m(ground)

    def _record_truth(self) -> None:
        phys = self.physics
        px, py, pz, vx, vy, vz = phys._x[0:6].tolist()
        # Resting on the ground, and the climb out of / descent into it (take-off, landing),
        # are not clearance events. Any other flight that low is: a vehicle that sinks to
        # the floor in offboard (a biased vertical estimate) is inside the margin.
        low = phys.ground_z_ned_m - pz < self._truth_floor_m
        if phys.on_ground or (low and self.autopilot.mode in _GROUND_PHASES):
            self._last_truth_pos = None
            return
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        last = self._last_truth_pos
        if last is not None:
            dx, dy, dz = px - last[0], py - last[1], pz - last[2]
            self.distance_m += math.sqrt(dx * dx + dy * dy + dz * dz)
            self.airborne_time_s += self.dt_s
            self._speed_integral += speed * self.dt_s
        self._last_truth_pos = (px, py, pz)
        if self.truth is not None:
            commanded = None
            if self._output_armed and self.autopilot.mode is FlightMode.OFFBOARD:
                commanded = self._output_v
            self.truth.update(self.t_s, (px, py, pz), (vx, vy, vz), commanded)

    def _scan(self) -> None:
        assert self.lidar is not None
        phys = self.physics
        roll, pitch, yaw = (float(a) for a in phys._x[6:9])
        rotation = rotation_ned_from_frd(roll, pitch, yaw)
        position = phys.position_ned
        points = self.lidar.scan(position, rotation, self.t_s)
        scan = Scan(self.t_s, points, position, rotation)
        self.last_scan = scan
        self.scans.append(scan)
        for callback in self.on_scan:
            callback(scan)
        self._next_scan_t += self._scan_period_s
        if self._next_scan_t <= self.t_s:
            self._next_scan_t = self.t_s + self._scan_period_s

    @property
    def landed(self) -> bool:
        return self.autopilot.landed_state() == LANDED_ON_GROUND


# Modes in which the vehicle leaves or reaches the ground: below the truth floor (body radius +
# hard margin) in them it is taking off or landing, not flying into the floor.
_GROUND_PHASES = frozenset({FlightMode.TAKEOFF, FlightMode.LAND, FlightMode.RTL})
_LANDING_MODES = frozenset({FlightMode.LAND, FlightMode.RTL})
_GROUND_SLOPE_RAD = math.radians(30.0)
"""The steepest floor a take-off or landing is exempted on (a cave's floor cells are far
flatter: cave-small's centre-line floor changes by <= 0.7 m over its length)."""

__all__ = ["Scan", "Simulation", "VELOCITY_TYPE_MASK", "open_world"]
