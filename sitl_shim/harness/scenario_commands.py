"""What the campaign's pilot commands: at the obstacle, along it, or a scripted pilot with
stick noise.

Test harness. Each is a :data:`~sitl_shim.harness.closed_loop.Planner` in the core frame
(z up), built from the scene's unit approach direction, the run's speed and reach time, and
seeded parameters (:func:`command_plan`, a stream of its own):

- ``at``: one constant velocity along the approach direction for the whole flight (the
  campaign's original command);
- ``along``: the same until the nominal reach time, then along the obstacle while pressing
  into it: speed x (cos lean t + sin lean a), a the approach direction, t horizontal and
  perpendicular to it (either side), lean 10-40 deg (a pilot who follows a wall, a beam or
  a passage pressed against it);
- ``pilot``: the constant command plus band-limited stick noise: a random signal in a ball
  of 0.5-2 m/s (vertical a third of it), 0.5-2 Hz (``DisturbanceProfile``'s bounded noise,
  used as a velocity: the same convex mix of random knots, so the bound holds exactly),
  the sum capped at :data:`MAX_COMMAND_MPS`.
"""

from __future__ import annotations

import math

import numpy as np

from sitl_shim.disturbance import DisturbanceProfile

__all__ = [
    "COMMANDS",
    "MAX_COMMAND_MPS",
    "AlongObstacle",
    "StickNoisePilot",
    "command_plan",
    "make_command",
    "parse_commands",
]

COMMANDS = ("at", "along", "pilot")
MAX_COMMAND_MPS = 5.0
"""The paper's planner speed cap (and ``FilterConfig.max_speed_mps``'s default)."""


def parse_commands(text: str) -> tuple[str, ...]:
    """``"all"`` or a comma-separated subset of :data:`COMMANDS` -> the tuple."""
    if text.strip() == "all":
        return COMMANDS
    names = tuple(p.strip() for p in text.split(",") if p.strip())
    bad = [n for n in names if n not in COMMANDS]
    if bad or not names:
        raise ValueError(f"commands {text!r}: all, or a comma list of {', '.join(COMMANDS)}")
    return tuple(n for n in COMMANDS if n in names)


def command_plan(seed: int, commands: tuple[str, ...]) -> dict:
    """The command of the run with ``seed``: its kind (one of ``commands``) and parameters."""
    if not commands or any(c not in COMMANDS for c in commands):
        raise ValueError(f"commands {commands!r}: a non-empty subset of {COMMANDS}")
    rng = np.random.default_rng([int(seed), 0xC0AD])
    draws = {
        "kind": commands[int(rng.integers(len(commands)))],
        "lean_deg": round(float(rng.uniform(10.0, 40.0)), 3),
        "side": int(rng.choice([-1, 1])),
        "noise_mps": round(float(rng.uniform(0.5, 2.0)), 3),
        "bandwidth_hz": round(float(rng.uniform(0.5, 2.0)), 3),
        "noise_seed": int(rng.integers(0, 2**31)),
    }
    keep = {"at": (), "along": ("lean_deg", "side"), "pilot": ("noise_mps", "bandwidth_hz")}
    kind = draws["kind"]
    plan = {"kind": kind, **{k: draws[k] for k in keep[kind]}}
    if kind == "pilot":
        plan["noise_seed"] = draws["noise_seed"]
    return plan


def _capped(v: np.ndarray) -> np.ndarray:
    speed = float(np.linalg.norm(v))
    return v if speed <= MAX_COMMAND_MPS else v * (MAX_COMMAND_MPS / speed)


class AlongObstacle:
    """``at`` until ``reach_s``, then along the obstacle pressed into it (see module)."""

    def __init__(self, approach_core, speed_mps: float, reach_s: float, lean_deg: float, side):
        a = np.asarray(approach_core, dtype=np.float64)
        horizontal = np.array([a[0], a[1], 0.0])
        norm = float(np.linalg.norm(horizontal))
        # perpendicular to the approach in the horizontal plane (an overhang's climbing
        # approach keeps its climb in the lean)
        tangent = np.array([-a[1], a[0], 0.0]) / max(norm, 1e-9) * float(side)
        lean = math.radians(float(lean_deg))
        self.first = a * float(speed_mps)
        self.second = _capped(float(speed_mps) * (math.cos(lean) * tangent + math.sin(lean) * a))
        self.reach_s = float(reach_s)

    def __call__(self, t_s: float, x_core: np.ndarray):
        return (self.first if t_s < self.reach_s else self.second), 0.0


class StickNoisePilot:
    """The constant command plus seeded band-limited stick noise (see module)."""

    def __init__(self, command_core, noise_mps: float, bandwidth_hz: float, seed: int):
        self.command = np.asarray(command_core, dtype=np.float64)
        self.noise = DisturbanceProfile(
            kind="bounded_noise", amplitude_n=noise_mps, seed=int(seed), bandwidth_hz=bandwidth_hz
        )
        self._vertical = np.array([1.0, 1.0, 1.0 / 3.0])  # a pilot's vertical stick is gentler

    def __call__(self, t_s: float, x_core: np.ndarray):
        return _capped(self.command + self._vertical * self.noise.force_ned(t_s)), 0.0


def make_command(plan: dict, approach_core, speed_mps: float, reach_s: float):
    """The planner for ``plan`` (from :func:`command_plan`)."""
    from sitl_shim.harness.closed_loop import ConstantVelocity

    a = np.asarray(approach_core, dtype=np.float64)
    kind = plan["kind"]
    if kind == "at":
        return ConstantVelocity((a * speed_mps).tolist())
    if kind == "along":
        return AlongObstacle(a, speed_mps, reach_s, plan["lean_deg"], plan["side"])
    if kind == "pilot":
        return StickNoisePilot(
            a * speed_mps, plan["noise_mps"], plan["bandwidth_hz"], plan["noise_seed"]
        )
    raise ValueError(f"command kind {kind!r}: one of {COMMANDS}")
