"""Seeded faults for the scenario campaign: gusts, the estimator, lidar noise and dropout,
latency spikes on the command link.

Test harness. Each run's faults follow from its seed alone (:func:`fault_plan`, a stream of
its own, so turning one fault off leaves the others' draws as they were) and go into the
run's record with what each did (:func:`fault_counts`):

- ``gust``: a shim ``DisturbanceProfile`` of kind ``gust`` on the centre of mass, |F| <= the
  bound (default :data:`GUST_BOUND_N`, the paper's 1 N; a force within the 1 N ball is
  within 1 N on each axis), gusts every 1-4 s on average lasting 0.5-2 s;
- ``estimator``: the pairing's own estimator (``px4-sih`` for ``px4-v1.16``: biased,
  correlated position and velocity errors); off, the autopilot and the filter get the truth;
- ``lidar``: range noise (Gaussian, 0-3 cm std, the VLP-16's datasheet accuracy), points
  dropped (each ray lost with 0-20 %), whole scans dropped (0-20 % of them, never reaching
  the companion: a driver or network hiccup);
- ``latency``: spikes on the link from the filter to the autopilot, every 1-3 s on average,
  0.1-0.5 s long, in which each setpoint is delayed by up to :data:`MAX_SETPOINT_DELAY_S`
  (a serial link's buffer: delivered in order, so one delayed setpoint delays those behind
  it).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from sitl_shim.disturbance import DisturbanceProfile

__all__ = [
    "FAULTS",
    "GUST_BOUND_N",
    "MAX_SETPOINT_DELAY_S",
    "CommandLink",
    "LatencySpikes",
    "RecordedDisturbance",
    "ScanDropout",
    "fault_counts",
    "fault_plan",
    "gust",
    "parse_faults",
]

FAULTS = ("gust", "estimator", "lidar", "latency")
GUST_BOUND_N = 1.0
"""The paper's disturbance bound (§IV.A), newtons."""
MAX_SETPOINT_DELAY_S = 0.1
"""The longest delay of one setpoint in a latency spike: 5 of the filter's 50 Hz periods,
well inside PX4's offboard loss timeout (COM_OF_LOSS_T, 1 s default)."""


def parse_faults(text: str) -> tuple[str, ...]:
    """``"all"``, ``"none"`` or a comma-separated subset of :data:`FAULTS` -> the tuple."""
    text = text.strip()
    if text == "all":
        return FAULTS
    if text == "none":
        return ()
    names = tuple(p.strip() for p in text.split(",") if p.strip())
    bad = [n for n in names if n not in FAULTS]
    if bad or not names:
        raise ValueError(f"faults {text!r}: all, none, or a comma list of {', '.join(FAULTS)}")
    return tuple(n for n in FAULTS if n in names)


def fault_plan(seed: int, faults: tuple[str, ...], gust_bound_n: float = GUST_BOUND_N) -> dict:
    """The faults of the run with ``seed``, as JSON-ready parameters (absent: off)."""
    if not (math.isfinite(gust_bound_n) and 0.0 <= gust_bound_n <= 20.0):
        raise ValueError(f"gust bound {gust_bound_n!r} N: accepted [0, 20]")
    rng = np.random.default_rng([int(seed), 0xFA17])
    # Every draw is made whichever faults are on, so each fault's own is the same either way.
    draws = {
        "gust": {
            "bound_n": float(gust_bound_n),
            "mean_interval_s": round(float(rng.uniform(1.0, 4.0)), 3),
            "duration_s": round(float(rng.uniform(0.5, 2.0)), 3),
            "seed": int(rng.integers(0, 2**31)),
        },
        "estimator": {"model": "pairing"},
        "lidar": {
            "range_noise_std_m": round(float(rng.uniform(0.0, 0.03)), 4),
            "point_dropout": round(float(rng.uniform(0.0, 0.2)), 4),
            "scan_dropout": round(float(rng.uniform(0.0, 0.2)), 4),
            "seed": int(rng.integers(0, 2**31)),
        },
        "latency": {
            "spike_interval_s": round(float(rng.uniform(1.0, 3.0)), 3),
            "spike_duration_s": round(float(rng.uniform(0.1, 0.5)), 3),
            "max_delay_s": MAX_SETPOINT_DELAY_S,
            "seed": int(rng.integers(0, 2**31)),
        },
    }
    return {name: draws[name] for name in FAULTS if name in faults}


class RecordedDisturbance:
    """A disturbance profile that remembers the largest force it gave on each axis."""

    def __init__(self, profile: DisturbanceProfile) -> None:
        self.profile = profile
        self.max_abs_force_n = np.zeros(3)

    def force_ned(self, t_s: float) -> np.ndarray:
        force = self.profile.force_ned(t_s)
        np.maximum(self.max_abs_force_n, np.abs(force), out=self.max_abs_force_n)
        return force


def gust(plan: dict) -> RecordedDisturbance:
    """The run's gusts (``plan["gust"]``), recorded."""
    g = plan["gust"]
    profile = DisturbanceProfile(
        kind="gust",
        amplitude_n=g["bound_n"],
        seed=g["seed"],
        mean_interval_s=g["mean_interval_s"],
        duration_s=g["duration_s"],
    )
    return RecordedDisturbance(profile)


class ScanDropout:
    """Drops whole scans with probability ``probability``, seeded by (seed, stamp): the same
    scan is dropped whatever the call order."""

    def __init__(self, probability: float, seed: int) -> None:
        if not (0.0 <= probability < 1.0):
            raise ValueError(f"scan dropout {probability!r}: accepted [0, 1)")
        self.probability = float(probability)
        self.seed = int(seed)
        self.scans = 0
        self.dropped = 0

    def drops(self, stamp_s: float) -> bool:
        self.scans += 1
        rng = np.random.default_rng([self.seed, 0x5CA4, int(round(stamp_s * 1e6))])
        dropped = bool(rng.random() < self.probability)
        self.dropped += int(dropped)
        return dropped


class LatencySpikes:
    """When the command link is slow: spikes start at Poisson times (mean gap
    ``interval_s``) and last ``duration_s``; inside one, a setpoint sent at t is delayed by
    a uniform draw in [0, ``max_delay_s``] seeded by (seed, t). Outside: no delay."""

    def __init__(self, interval_s: float, duration_s: float, max_delay_s: float, seed: int):
        if not (interval_s > 0.0 and duration_s > 0.0 and 0.0 <= max_delay_s <= 1.0):
            raise ValueError(
                f"latency spikes: interval {interval_s!r} s > 0, duration {duration_s!r} s > 0, "
                f"max delay {max_delay_s!r} s in [0, 1]"
            )
        self.interval_s = float(interval_s)
        self.duration_s = float(duration_s)
        self.max_delay_s = float(max_delay_s)
        self.seed = int(seed)
        self._rng = np.random.default_rng([self.seed, 0x1A7E])
        self._starts: list[float] = []

    def _spike_starts_until(self, t_s: float) -> list[float]:
        # Drawn in order from one stream, so the spikes do not depend on the times asked.
        while not self._starts or self._starts[-1] <= t_s:
            last = self._starts[-1] if self._starts else 0.0
            self._starts.append(last + float(self._rng.exponential(self.interval_s)))
        return self._starts

    def in_spike(self, t_s: float) -> bool:
        starts = self._spike_starts_until(t_s)
        return any(s <= t_s < s + self.duration_s for s in starts)

    def delay_s(self, t_s: float) -> float:
        if not self.in_spike(t_s):
            return 0.0
        rng = np.random.default_rng([self.seed, 0xDE1A, int(round(t_s * 1e6))])
        return float(rng.uniform(0.0, self.max_delay_s))


class CommandLink:
    """The link from the filter's output to the autopilot: a setpoint sent at t reaches the
    autopilot at max(t + delay, when the one before it arrived) (in order, as a serial
    link's buffer delivers). Without ``spikes`` every setpoint arrives when it is sent."""

    def __init__(self, spikes: LatencySpikes | None = None) -> None:
        self.spikes = spikes
        self._queue: list[tuple[float, Callable[[], None]]] = []
        self._last_due_s = -math.inf
        self.sent = 0
        self.delayed = 0
        self.max_delay_s = 0.0

    def send(self, t_s: float, deliver: Callable[[], None]) -> None:
        delay = 0.0 if self.spikes is None else self.spikes.delay_s(t_s)
        due = max(t_s + delay, self._last_due_s)
        self._last_due_s = due
        self.sent += 1
        late = due - t_s
        if late > 1e-9:
            self.delayed += 1
            self.max_delay_s = max(self.max_delay_s, late)
        self._queue.append((due, deliver))

    def run_until(self, sim, end_s: float) -> None:
        """Advance ``sim`` to ``end_s``, delivering each setpoint at its time on the way (to
        the physics step: the simulation advances in whole steps)."""
        while self._queue and self._queue[0][0] < end_s - 0.5 * sim.dt_s:
            due, deliver = self._queue.pop(0)
            sim.run_until(due)
            deliver()
        sim.run_until(end_s)


def fault_counts(
    disturbance: RecordedDisturbance | None,
    scan_dropout: ScanDropout | None,
    link: CommandLink,
) -> dict:
    """What the run's faults did, for its record."""
    return {
        "gust_max_abs_force_n": None
        if disturbance is None
        else [round(float(f), 4) for f in disturbance.max_abs_force_n],
        "scans": None if scan_dropout is None else scan_dropout.scans,
        "scans_dropped": 0 if scan_dropout is None else scan_dropout.dropped,
        "setpoints": link.sent,
        "setpoints_delayed": link.delayed,
        "max_setpoint_delay_s": round(link.max_delay_s, 4),
    }
