"""The shim's vehicle pairings: airframe, position controller and estimator, chosen by name.

A pairing is everything that decides how the simulated vehicle answers a setpoint:

- ``px4-v1.16`` (the default): PX4 v1.16's position and velocity PID
  (``sitl_shim.px4_position_control``) with its parameter defaults, on the 450-class airframe
  with SIH's linear drag (SIH_KDV / mass = 1 s^-1, no quadratic drag) and SIH's
  thrust-to-weight ratio, flying on an estimate with PX4 EKF2's measured errors
  (``sitl_shim.estimator.PX4_SIH``); the cascade's attitude loop
  (``sitl_shim.params.PX4_ATTITUDE_GAINS``) flies PX4's attitude and thrust setpoints. This is
  how a real PX4 fails.
- ``paper``: the paper's aggressive cascade (eqs. 17-21), the 450-class airframe with its mild
  drag, exact estimate.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from sitl_shim.estimator import IDEAL, PX4_SIH, EstimatorModel
from sitl_shim.params import (
    DEFAULT_AIRFRAME,
    PAPER_GAINS,
    PX4_ATTITUDE_GAINS,
    AirframeParams,
    ControllerGains,
)

# SIH's linear drag SIH_KDV = 1 N/(m/s) on its 1 kg airframe, i.e. 1 s^-1, scaled to 1.4 kg.
SIH_DRAG_PER_MASS_PER_S = 1.0
SIH_AIRFRAME = replace(
    DEFAULT_AIRFRAME,
    drag_linear_xy_n_per_mps=SIH_DRAG_PER_MASS_PER_S * DEFAULT_AIRFRAME.mass_kg,
    drag_linear_z_n_per_mps=SIH_DRAG_PER_MASS_PER_S * DEFAULT_AIRFRAME.mass_kg,
    drag_quadratic_n_per_mps2=0.0,
).validate()


@dataclass(frozen=True)
class Pairing:
    """What ``Simulation`` needs to build one kind of vehicle (see the module docstring)."""

    name: str
    airframe: AirframeParams
    gains: ControllerGains  # the cascade's gains; with px4-v1.16 only its attitude loop flies
    position_control: str  # "cascade" | "px4-v1.16"
    estimator: EstimatorModel
    description: str

    def simulation_kwargs(self, estimator: EstimatorModel | None = None) -> dict:
        """Keyword arguments for ``Simulation`` (``estimator`` overrides the pairing's)."""
        return {
            "airframe": self.airframe,
            "gains": self.gains,
            "position_control": self.position_control,
            "estimator": self.estimator if estimator is None else estimator,
        }


PAIRINGS: dict[str, Pairing] = {
    "px4-v1.16": Pairing(
        "px4-v1.16",
        SIH_AIRFRAME,
        PX4_ATTITUDE_GAINS,
        "px4-v1.16",
        PX4_SIH,
        "PX4 v1.16 position/velocity PID, SIH drag, px4-sih estimator",
    ),
    "paper": Pairing(
        "paper",
        DEFAULT_AIRFRAME,
        PAPER_GAINS,
        "cascade",
        IDEAL,
        "the paper's cascade (17)-(21), exact estimate",
    ),
}
DEFAULT_PAIRING = "px4-v1.16"


def pairing(name: str) -> Pairing:
    """The pairing called ``name``; ValueError lists the known ones."""
    try:
        return PAIRINGS[name]
    except KeyError:
        raise ValueError(f"unknown pairing {name!r}; one of {', '.join(PAIRINGS)}") from None


__all__ = ["DEFAULT_PAIRING", "PAIRINGS", "SIH_AIRFRAME", "Pairing", "pairing"]
