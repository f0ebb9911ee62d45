"""Public wrapper of the 16-state prediction model (eqs. (13)-(21)).

The numba kernels live in :mod:`companion.core._model_kernels`; this module validates shapes,
dtypes and finiteness and raises ``ValueError`` on bad input. State and command layouts are
the DESIGN's shared conventions (core world frame z-up, body FLU):

- state (16,): [0:3] position m, [3:6] velocity m/s, [6:9] phi, theta, psi rad,
  [9:12] body rates rad/s, [12:16] motor speeds rad/s; the kernels' state (22,) adds PX4's
  velocity integral [16:19] m/s^2 and its low-passed velocity [19:22] m/s (used by the px4
  loop only); methods accept either and answer in the same length;
- command (4,): [0:3] desired world-frame velocity m/s, [3] desired yaw rate rad/s.
"""

from __future__ import annotations

import math

import numpy as np

from companion.core import _model_kernels as mk
from companion.core.params import ModelParams

STATE_DIM = mk.STATE_DIM
MODEL_DIM = mk.MODEL_DIM
CMD_DIM = mk.CMD_DIM

# Speed below which the vehicle counts as stopped (stopping_time_s / stopping_distance_m).
STOPPED_SPEED_MPS = 0.1


def _vector(name: str, value, size: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {size} numbers, got {value!r}") from None
    if arr.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _scalar(name: str, value, lo: float, hi: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or not (lo <= v <= hi):
        raise ValueError(f"{name} = {value!r} out of range: accepted {lo} .. {hi}")
    return v


class PredictionModel:
    """The closed-loop model "velocity controller + airframe" for one parameter set."""

    # Step sizes accepted by the wrappers: RK4 on the motor time constant (~0.05 s) is
    # stable to ~0.13 s; 0.05 s keeps it accurate.
    MAX_DT_S = 0.05
    MAX_STEPS = 1_000_000

    def __init__(self, params: ModelParams):
        if not isinstance(params, ModelParams):
            raise ValueError(f"params must be a ModelParams, got {type(params).__name__}")
        self.params = params.validate()
        self._p = params.as_array()
        self._p.setflags(write=False)

    @property
    def param_vector(self) -> np.ndarray:
        """The read-only float64 parameter vector (PARAM_DIM,) for the kernels."""
        return self._p

    @property
    def recommended_horizon_s(self) -> float:
        return self.params.recommended_horizon_s

    def hover_motor_speed_radps(self, phi_rad: float = 0.0, theta_rad: float = 0.0) -> float:
        """Motor speed that carries the weight at this tilt (steady state of eq. (16))."""
        return float(mk.hover_motor_speed(self._p, math.cos(phi_rad) * math.cos(theta_rad)))

    def hover_state(self, position_m, yaw_rad: float = 0.0) -> np.ndarray:
        """Level hover at position_m with yaw_rad, motors at hover speed."""
        pos = _vector("position_m", position_m, 3)
        yaw = _scalar("yaw_rad", yaw_rad, -1e6, 1e6)
        x = np.zeros(STATE_DIM)
        x[0:3] = pos
        x[8] = yaw
        x[12:16] = self.hover_motor_speed_radps()
        return x

    def state_from_kinematics(
        self, position_m, velocity_mps, euler_rad, body_rates_radps, motor_speeds_radps=None
    ) -> np.ndarray:
        """A core state from kinematics (core frame); motors default to hover for the tilt."""
        x = np.zeros(STATE_DIM)
        x[0:3] = _vector("position_m", position_m, 3)
        x[3:6] = _vector("velocity_mps", velocity_mps, 3)
        eul = _vector("euler_rad", euler_rad, 3)
        if abs(eul[1]) >= 0.5 * math.pi - 1e-3:
            raise ValueError(f"euler_rad pitch {eul[1]} too close to +-pi/2 (T(xi) singular)")
        x[6:9] = eul
        x[9:12] = _vector("body_rates_radps", body_rates_radps, 3)
        if motor_speeds_radps is None:
            x[12:16] = self.hover_motor_speed_radps(eul[0], eul[1])
        else:
            mot = _vector("motor_speeds_radps", motor_speeds_radps, 4)
            if np.any(mot < 0.0):
                raise ValueError(f"motor_speeds_radps must be >= 0, got {mot.tolist()}")
            x[12:16] = mot
        return x

    def _check_state(self, x) -> np.ndarray:
        """x as a MODEL_DIM state: a 16-state gets a zero integral and the filtered velocity
        at the velocity (no derivative yet)."""
        try:
            n = np.asarray(x, dtype=np.float64).reshape(-1).shape[0]
        except (TypeError, ValueError):
            n = STATE_DIM
        arr = _vector("x", x, MODEL_DIM if n == MODEL_DIM else STATE_DIM)
        if abs(arr[7]) >= 0.5 * math.pi - 1e-3:
            raise ValueError(f"x pitch {arr[7]} too close to +-pi/2 (T(xi) singular)")
        if arr.shape[0] == MODEL_DIM:
            return arr
        full = np.zeros(MODEL_DIM)
        full[:STATE_DIM] = arr
        full[mk.S_VF : mk.S_VF + 3] = arr[3:6]
        return full

    def model_state(self, x, integral_mps2=None) -> np.ndarray:
        """The kernels' MODEL_DIM state for a 16-state x and the loop's integral (m/s^2)."""
        full = self._check_state(x).copy()
        if integral_mps2 is not None:
            full[mk.S_INT : mk.S_INT + 3] = _vector("integral_mps2", integral_mps2, 3)
        return full

    @staticmethod
    def _setpoint(cmd, hold_position_m=None) -> np.ndarray:
        c = _vector("cmd", cmd, CMD_DIM)
        sp = np.zeros(mk.SETPOINT_DIM)
        sp[0:4] = c
        if hold_position_m is not None:
            sp[4:7] = _vector("hold_position_m", hold_position_m, 3)
            sp[7] = 1.0
        return sp

    def derivative(self, x, cmd, force_w=None) -> np.ndarray:
        """dx/dt of the closed loop (eqs. (13)-(21)); the same length as x (16 or 22)."""
        n = np.asarray(x).reshape(-1).shape[0]
        xs = self._check_state(x)
        f = np.zeros(3) if force_w is None else _vector("force_w", force_w, 3)
        out = np.empty(MODEL_DIM)
        mk.derivative(xs, self._setpoint(cmd), self._p, f, out)
        return out[:n].copy() if n == STATE_DIM else out

    def voltages(self, x, cmd) -> np.ndarray:
        """The clipped motor voltages (4,) the controller applies in state x."""
        xs = self._check_state(x)
        c = _vector("cmd", cmd, CMD_DIM)
        out = np.empty(4)
        mk.controller_voltages(xs, c, self._p, out)
        return out

    def step(self, x, cmd, dt_s: float, force_w=None, hold_position_m=None) -> np.ndarray:
        """One RK4 step of dt_s seconds; returns the new state (input untouched), the same
        length as x. ``hold_position_m``: a position setpoint (core frame) with cmd's velocity
        as its feed-forward, as the filter's hold (``Decision.hold_position_m``) is sent."""
        n = np.asarray(x).reshape(-1).shape[0]
        xs = self._check_state(x).copy()
        dt = _scalar("dt_s", dt_s, 1e-6, self.MAX_DT_S)
        f = np.zeros(3) if force_w is None else _vector("force_w", force_w, 3)
        mk.rk4_step(xs, self._setpoint(cmd, hold_position_m), self._p, f, dt)
        return xs[:n].copy() if n == STATE_DIM else xs

    def _n_steps(self, name: str, duration_s: float, dt_s: float) -> int:
        n = int(round(duration_s / dt_s))
        if n < 0 or n > self.MAX_STEPS:
            raise ValueError(
                f"{name} / dt_s = {n} steps out of range: accepted 0 .. {self.MAX_STEPS}"
            )
        return n

    def rollout(
        self, x0, cmd_hold, hold_s: float, horizon_s: float, dt_s: float, anchor_m=None
    ) -> np.ndarray:
        """Hold cmd_hold for hold_s, then the preset's backup until horizon_s.

        The backup is zero velocity and yaw rate, or (``backup = "position_hold"``) a hold of
        ``anchor_m`` (default: the position where the backup begins). Returns traj
        (n + 1, len(x0)) with n = round(horizon_s / dt_s); traj[k] is at k * dt_s.
        """
        n_cols = np.asarray(x0).reshape(-1).shape[0]
        xs = self._check_state(x0)
        c = _vector("cmd_hold", cmd_hold, CMD_DIM)
        dt = _scalar("dt_s", dt_s, 1e-6, self.MAX_DT_S)
        horizon = _scalar("horizon_s", horizon_s, 0.0, 1e5)
        hold = _scalar("hold_s", hold_s, 0.0, 1e5)
        n = self._n_steps("horizon_s", horizon, dt)
        hold_steps = min(n, int(round(hold / dt)))
        anchor = np.zeros(4)
        if anchor_m is not None:
            anchor[0:3] = _vector("anchor_m", anchor_m, 3)
            anchor[3] = 1.0
        traj = np.empty((n + 1, MODEL_DIM))
        mk.rollout(
            xs, c, hold_steps, c, 0, anchor, self._p, dt, n - hold_steps, traj, mk.UNIFORM, dt
        )
        return traj[:, :n_cols].copy() if n_cols == STATE_DIM else traj

    def simulate(self, x0, cmd, duration_s: float, dt_s: float) -> np.ndarray:
        """Constant command cmd for duration_s; traj (n + 1, len(x0))."""
        return self.rollout(x0, cmd, duration_s, duration_s, dt_s)

    def _brake(self, speed_mps: float, dt_s: float, horizon_s: float):
        """Backup from level flight at speed_mps along x; index of the first sample after
        which the speed stays below STOPPED_SPEED_MPS (None if it never settles)."""
        speed = _scalar("speed_mps", speed_mps, 0.0, 100.0)
        x0 = self.hover_state(np.zeros(3))
        x0[3] = speed
        traj = self.rollout(x0, np.zeros(CMD_DIM), 0.0, horizon_s, dt_s)
        moving = np.nonzero(np.linalg.norm(traj[:, 3:6], axis=1) >= STOPPED_SPEED_MPS)[0]
        if not moving.size:
            return traj, 0
        if moving[-1] == len(traj) - 1:
            return traj, None
        return traj, int(moving[-1]) + 1

    def stopping_time_s(
        self, speed_mps: float, dt_s: float = 0.01, horizon_s: float = 20.0
    ) -> float:
        """Time (s) from level flight at speed_mps along x until the speed stays below
        0.1 m/s under the backup; math.inf if it does not settle within horizon_s."""
        _, k = self._brake(speed_mps, dt_s, horizon_s)
        return math.inf if k is None else k * dt_s

    def stopping_distance_m(
        self, speed_mps: float, dt_s: float = 0.01, horizon_s: float = 20.0
    ) -> float:
        """The backup's farthest distance (m) from the start, up to where the speed stays below
        0.1 m/s; math.inf if the model does not settle within horizon_s."""
        traj, k = self._brake(speed_mps, dt_s, horizon_s)
        if k is None:
            return math.inf
        # The farthest point from the start: a position-hold backup overshoots its anchor and
        # comes back, so the settled point is not the stopping distance.
        return float(np.max(np.linalg.norm(traj[: k + 1, 0:3] - traj[0, 0:3], axis=1)))
