"""The autopilot's state estimate: truth plus the errors a PX4 EKF2 shows, on the simulated clock.

PX4 flies on its estimate, not on the truth, and its estimate is wrong in a structured way
(measured in PX4 v1.16 SITL with SIH, ``tests/data/README.md``):

- the **velocity** error is a slowly varying bias per *body* axis (it comes from SIH's IMU
  noise through the filter): 0.13 m/s rms forward, 0.30-0.38 right, 0.15-0.21 down, correlated
  over 3-5 s, mean about zero;
- the **position** error is GPS-anchored: about 0.2 m rms, and it is *not* the integral of the
  velocity error (regulating the estimated velocity to zero lets the true vehicle drift, while
  the position estimate stays near the truth).

The model: each error is a first-order Gauss-Markov process (exact discretisation
``e <- a e + sqrt(1 - a^2) sigma w``, ``a = exp(-dt / tau)``, ``w ~ N(0, 1)``), so its stationary
standard deviation is ``sigma`` and its autocorrelation ``exp(-|lag| / tau)``. The velocity
error lives in the body FRD frame and is rotated to NED by the true attitude; the position error
is an independent process per NED axis. Both start in their stationary distribution, drawn
from the seed, so a run is reproducible and has the same statistics from its first second.

Presets (``EstimatorModel.from_spec``): ``ideal`` (no error), ``px4-sih`` (the recording's
statistics, see ``PX4_SIH``), or ``POS,VEL,TAU`` (isotropic: position sigma m, velocity sigma
m/s, one correlation time s for both).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

_SIGMA_MAX = 10.0
_TAU_RANGE_S = (0.01, 1000.0)
_NORMAL_BLOCK = 1024


@dataclass(frozen=True)
class EstimatorModel:
    """Error statistics of the estimate: sigma per axis and correlation times (SI)."""

    name: str = "ideal"
    position_std_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # per NED axis
    position_tau_s: float | tuple[float, float, float] = 1.0  # one, or per NED axis
    velocity_std_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)  # per body FRD axis
    velocity_tau_s: float = 1.0

    def validate(self) -> EstimatorModel:
        """Raise ValueError naming the setting, its value and the accepted range; return self."""
        for label, values in (
            ("position_std_m", self.position_std_m),
            ("velocity_std_mps", self.velocity_std_mps),
        ):
            if len(values) != 3:
                raise ValueError(f"estimator {label} = {values!r}: three values (one per axis)")
            for v in values:
                if not (math.isfinite(v) and 0.0 <= v <= _SIGMA_MAX):
                    raise ValueError(
                        f"estimator {label} = {values!r}: each sigma must be in [0, {_SIGMA_MAX}]"
                    )
        low, high = _TAU_RANGE_S
        for label, taus in (
            ("position_tau_s", self.position_tau_s),
            ("velocity_tau_s", self.velocity_tau_s),
        ):
            for tau in np.broadcast_to(np.asarray(taus, dtype=np.float64), 3).tolist():
                if not (math.isfinite(tau) and low <= tau <= high):
                    raise ValueError(
                        f"estimator {label} = {taus!r}: a correlation time must be in "
                        f"[{low}, {high}] s"
                    )
        return self

    @property
    def is_ideal(self) -> bool:
        return not any(self.position_std_m) and not any(self.velocity_std_mps)

    @classmethod
    def isotropic(cls, position_std_m: float, velocity_std_mps: float, tau_s: float = 1.0):
        p, v = float(position_std_m), float(velocity_std_mps)
        return cls(
            name=f"{p:g},{v:g},{float(tau_s):g}",
            position_std_m=(p, p, p),
            position_tau_s=float(tau_s),
            velocity_std_mps=(v, v, v),
            velocity_tau_s=float(tau_s),
        ).validate()

    @classmethod
    def from_spec(cls, spec: str) -> EstimatorModel:
        """``ideal`` | ``px4-sih`` | ``POS,VEL,TAU``; ValueError says what is accepted."""
        text = str(spec).strip()
        if text in PRESETS:
            return PRESETS[text]
        parts = text.split(",")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            values = []
        if len(values) != 3:
            raise ValueError(
                f"estimator {spec!r}: expected {' | '.join(PRESETS)} | POS,VEL,TAU "
                "(position sigma m, velocity sigma m/s, correlation time s)"
            )
        pos, vel, tau = values
        if not (math.isfinite(pos) and pos >= 0 and math.isfinite(vel) and vel >= 0):
            raise ValueError(f"estimator {spec!r}: the sigmas must be >= 0")
        if not (math.isfinite(tau) and tau > 0):
            raise ValueError(f"estimator {spec!r}: the correlation time must be > 0 s")
        return cls.isotropic(pos, vel, tau)


IDEAL = EstimatorModel().validate()

# PX4 v1.16 EKF2 on SIH, estimate - truth over tests/data/px4_sih_v1.16_velocity_v2.csv
# (sitl_shim.px4_recordings.estimator_error_stats): velocity rms per body axis 0.134 / 0.375 /
# 0.164 m/s, correlation times 4.5 / 3.0 / 3.6 s; position rms per NED axis 0.13 / 0.26 /
# 0.24 m, correlation times 6.8 / 3.8 / 5.4 s. One velocity correlation time for all axes, one
# position correlation time per NED axis. The
# correlation time measured on a record as long as the recording (~200 s) comes out ~0.7 of the
# process's own (the sample mean eats the slow part), so the model's are set so that the shim,
# measured the same way, lands inside +-30 % of every axis's. The fit table is in the README
# (python -m sitl_shim.px4_replay).
PX4_SIH = EstimatorModel(
    name="px4-sih",
    position_std_m=(0.13, 0.26, 0.24),
    position_tau_s=(14.0, 5.5, 7.5),
    velocity_std_mps=(0.13, 0.36, 0.17),
    velocity_tau_s=4.3,
).validate()

PRESETS = {"ideal": IDEAL, "px4-sih": PX4_SIH}


@njit(cache=True)
def _advance_errors(pos_err, vel_err_frd, a_pos, bs_pos, a_vel, bs_vel, w):
    """One exact Gauss-Markov step of both errors (bs_* = sqrt(1 - a^2) sigma), in place."""
    for i in range(3):
        pos_err[i] = a_pos[i] * pos_err[i] + bs_pos[i] * w[i]
        vel_err_frd[i] = a_vel * vel_err_frd[i] + bs_vel[i] * w[3 + i]


@njit(cache=True)
def _estimate_from_truth(x_true, pos_err, vel_err_frd, x_est, vel_err_ned):
    """x_est = x_true with the position error and the body-frame velocity error rotated to NED
    by the true attitude (R = Rz(yaw) Ry(pitch) Rx(roll)) added; vel_err_ned receives the
    rotated error."""
    cr, sr = math.cos(x_true[6]), math.sin(x_true[6])
    cp, sp = math.cos(x_true[7]), math.sin(x_true[7])
    cy, sy = math.cos(x_true[8]), math.sin(x_true[8])
    ex, ey, ez = vel_err_frd[0], vel_err_frd[1], vel_err_frd[2]
    vel_err_ned[0] = cy * cp * ex + (cy * sp * sr - sy * cr) * ey + (cy * sp * cr + sy * sr) * ez
    vel_err_ned[1] = sy * cp * ex + (sy * sp * sr + cy * cr) * ey + (sy * sp * cr - cy * sr) * ez
    vel_err_ned[2] = -sp * ex + cp * sr * ey + cp * cr * ez
    for i in range(x_true.shape[0]):
        x_est[i] = x_true[i]
    for i in range(3):
        x_est[i] += pos_err[i]
        x_est[3 + i] += vel_err_ned[i]


class Estimator:
    """Produces the estimate from the truth; call :meth:`update` once per estimator tick."""

    def __init__(self, model: EstimatorModel = IDEAL, seed: int = 0) -> None:
        self.model = model.validate()
        self._rng = np.random.default_rng([int(seed), 0xE57])
        self._pos_std = np.array(model.position_std_m, dtype=np.float64)
        self._vel_std = np.array(model.velocity_std_mps, dtype=np.float64)
        self._pos_tau = np.broadcast_to(np.asarray(model.position_tau_s, dtype=np.float64), 3)
        # Stationary start: the error already has its long-run spread at t = 0.
        self.position_error_ned = self._pos_std * self._rng.standard_normal(3)
        self.velocity_error_frd = self._vel_std * self._rng.standard_normal(3)
        self._block = np.empty((0, 6))
        self._block_index = 0
        self._dt_cached = -1.0
        # Compile (or load) the kernels now, not at the first tick of a real-time run.
        scratch = np.zeros(3)
        _advance_errors(scratch, np.zeros(3), scratch, scratch, 0.0, scratch, np.zeros(6))
        _estimate_from_truth(np.zeros(16), scratch, scratch, np.zeros(16), np.zeros(3))
        self._a_pos = self._bs_pos = self._bs_vel = np.zeros(3)
        self._a_vel = 0.0

    @property
    def is_ideal(self) -> bool:
        return self.model.is_ideal

    def _coefficients(self, dt_s: float) -> None:
        if dt_s != self._dt_cached:
            self._a_pos = np.exp(-dt_s / self._pos_tau)
            self._bs_pos = np.sqrt(1.0 - self._a_pos * self._a_pos) * self._pos_std
            self._a_vel = math.exp(-dt_s / self.model.velocity_tau_s)
            self._bs_vel = math.sqrt(1.0 - self._a_vel * self._a_vel) * self._vel_std
            self._dt_cached = dt_s

    def advance(self, dt_s: float) -> None:
        """Advance both error processes by ``dt_s`` seconds."""
        if self.is_ideal:
            return
        self._coefficients(float(dt_s))
        _advance_errors(
            self.position_error_ned,
            self.velocity_error_frd,
            self._a_pos,
            self._bs_pos,
            self._a_vel,
            self._bs_vel,
            self._next_normals(),
        )

    def estimate_into(self, true_state: np.ndarray, out_state: np.ndarray) -> np.ndarray:
        """Write the estimated state (16,) of ``true_state`` into ``out_state``; returns the
        velocity error in NED (the simulation's hot path: no allocation but that)."""
        vel_err_ned = np.empty(3)
        _estimate_from_truth(
            true_state, self.position_error_ned, self.velocity_error_frd, out_state, vel_err_ned
        )
        return vel_err_ned

    def _next_normals(self) -> np.ndarray:
        """Six standard normals; drawn in blocks (one generator call per tick costs more than
        the arithmetic it feeds)."""
        if self._block_index >= len(self._block):
            self._block = self._rng.standard_normal((_NORMAL_BLOCK, 6))
            self._block_index = 0
        w = self._block[self._block_index]
        self._block_index += 1
        return w

    def velocity_error_ned(self, rotation_ned_from_frd: np.ndarray) -> np.ndarray:
        return rotation_ned_from_frd @ self.velocity_error_frd


def simulate_errors(
    model: EstimatorModel, duration_s: float, *, dt_s: float = 0.02, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The model's error processes alone, ``duration_s`` long from the stationary start of
    :class:`Estimator` (``seed``): (t_s (n,), velocity error (n, 3), position error NED (n, 3)),
    in the shape of ``px4_recordings.estimator_errors_ned``.

    The vehicle is taken level and facing north, so the body FRD velocity error is also the
    NED one; the horizontal magnitude of either does not depend on the yaw.
    """
    est = Estimator(model, seed=seed)
    n = int(math.floor(float(duration_s) / float(dt_s))) + 1
    pos = np.empty((n, 3))
    vel = np.empty((n, 3))
    for k in range(n):
        if k:
            est.advance(dt_s)
        pos[k] = est.position_error_ned
        vel[k] = est.velocity_error_frd
    return dt_s * np.arange(n), vel, pos


class PlaybackEstimator(Estimator):
    """Plays back a recorded estimate error (estimate - truth, NED) instead of drawing one.

    For replaying a recording (``sitl_shim.px4_replay``): the shim's vehicle then flies on the
    truth plus the *recorded* error at the same moment of the recording, so its true motion can
    be compared with the recorded truth brake by brake (a drawn error has the right statistics
    but not the recorded sample path). ``t0_s`` is the recording time at simulated time 0; the
    error is interpolated linearly and held at the ends.
    """

    def __init__(self, t_s, position_error_ned, velocity_error_ned, t0_s: float = 0.0) -> None:
        self._t_rec = np.asarray(t_s, dtype=np.float64).reshape(-1)
        self._pos = np.asarray(position_error_ned, dtype=np.float64).reshape(-1, 3)
        self._vel = np.asarray(velocity_error_ned, dtype=np.float64).reshape(-1, 3)
        n = self._t_rec.size
        if n < 2 or self._pos.shape[0] != n or self._vel.shape[0] != n:
            raise ValueError("playback needs >= 2 samples of time, position and velocity error")
        if not (np.all(np.isfinite(self._pos)) and np.all(np.isfinite(self._vel))):
            raise ValueError("playback errors must be finite")
        if np.any(np.diff(self._t_rec) < 0):
            raise ValueError("playback times must not decrease")
        self.model = EstimatorModel(name="playback")
        self._t_s = float(t0_s)
        self._now()

    @property
    def is_ideal(self) -> bool:
        return False

    def _now(self) -> None:
        t = self._t_s
        self.position_error_ned = np.array(
            [np.interp(t, self._t_rec, self._pos[:, i]) for i in range(3)]
        )
        self._vel_ned = np.array([np.interp(t, self._t_rec, self._vel[:, i]) for i in range(3)])

    def advance(self, dt_s: float) -> None:
        self._t_s += float(dt_s)
        self._now()

    def velocity_error_ned(self, rotation_ned_from_frd: np.ndarray) -> np.ndarray:
        return self._vel_ned.copy()

    def estimate_into(self, true_state: np.ndarray, out_state: np.ndarray) -> np.ndarray:
        out_state[:] = true_state
        out_state[0:3] += self.position_error_ned
        out_state[3:6] += self._vel_ned
        return self._vel_ned.copy()


__all__ = [
    "IDEAL",
    "PRESETS",
    "PX4_SIH",
    "Estimator",
    "EstimatorModel",
    "PlaybackEstimator",
    "simulate_errors",
]
