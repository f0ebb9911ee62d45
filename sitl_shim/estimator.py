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

_SIGMA_MAX = 10.0
_TAU_RANGE_S = (0.01, 1000.0)


@dataclass(frozen=True)
class EstimatorModel:
    """Error statistics of the estimate: sigma per axis and correlation times (SI)."""

    name: str = "ideal"
    position_std_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # per NED axis
    position_tau_s: float = 1.0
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
        for label, tau in (
            ("position_tau_s", self.position_tau_s),
            ("velocity_tau_s", self.velocity_tau_s),
        ):
            if not (math.isfinite(tau) and low <= tau <= high):
                raise ValueError(
                    f"estimator {label} = {tau!r}: a correlation time must be in [{low}, {high}] s"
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

# PX4 v1.16 EKF2 on SIH (tests/data/px4_sih_v1.16_velocity_v2.csv and the position-brake runs):
# velocity error rms per body axis and its correlation time, position error rms per NED axis.
# Fitted by sitl_shim.px4_replay (the fit table is in the README).
PX4_SIH = EstimatorModel(
    name="px4-sih",
    position_std_m=(0.15, 0.15, 0.15),
    position_tau_s=3.0,
    velocity_std_mps=(0.13, 0.33, 0.18),
    velocity_tau_s=4.0,
).validate()

PRESETS = {"ideal": IDEAL, "px4-sih": PX4_SIH}


class Estimator:
    """Produces the estimate from the truth; call :meth:`update` once per estimator tick."""

    def __init__(self, model: EstimatorModel = IDEAL, seed: int = 0) -> None:
        self.model = model.validate()
        self._rng = np.random.default_rng([int(seed), 0xE57])
        self._pos_std = np.array(model.position_std_m, dtype=np.float64)
        self._vel_std = np.array(model.velocity_std_mps, dtype=np.float64)
        # Stationary start: the error already has its long-run spread at t = 0.
        self.position_error_ned = self._pos_std * self._rng.standard_normal(3)
        self.velocity_error_frd = self._vel_std * self._rng.standard_normal(3)
        self._dt_cached = -1.0
        self._a_pos = self._b_pos = self._a_vel = self._b_vel = 0.0

    @property
    def is_ideal(self) -> bool:
        return self.model.is_ideal

    def _coefficients(self, dt_s: float) -> None:
        if dt_s != self._dt_cached:
            self._a_pos = math.exp(-dt_s / self.model.position_tau_s)
            self._b_pos = math.sqrt(1.0 - self._a_pos * self._a_pos)
            self._a_vel = math.exp(-dt_s / self.model.velocity_tau_s)
            self._b_vel = math.sqrt(1.0 - self._a_vel * self._a_vel)
            self._dt_cached = dt_s

    def advance(self, dt_s: float) -> None:
        """Advance both error processes by ``dt_s`` seconds."""
        if self.is_ideal:
            return
        self._coefficients(float(dt_s))
        w = self._rng.standard_normal(6)
        self.position_error_ned = self._a_pos * self.position_error_ned + (
            self._b_pos * self._pos_std * w[0:3]
        )
        self.velocity_error_frd = self._a_vel * self.velocity_error_frd + (
            self._b_vel * self._vel_std * w[3:6]
        )

    def velocity_error_ned(self, rotation_ned_from_frd: np.ndarray) -> np.ndarray:
        return rotation_ned_from_frd @ self.velocity_error_frd

    def apply(self, true_state: np.ndarray, rotation_ned_from_frd: np.ndarray) -> np.ndarray:
        """The estimated state: a copy of ``true_state`` (16,) with the current errors added."""
        x = np.array(true_state, dtype=np.float64)
        if not self.is_ideal:
            x[0:3] += self.position_error_ned
            x[3:6] += self.velocity_error_ned(rotation_ned_from_frd)
        return x


__all__ = ["IDEAL", "PRESETS", "PX4_SIH", "Estimator", "EstimatorModel"]
