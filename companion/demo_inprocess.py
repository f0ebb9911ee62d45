"""``backstop demo`` (in-process): the filter flying the prediction model as the plant.

Until the daemon and the SITL shim carry the demo, this is the closed loop in one process on a
simulated clock: an aggressive scripted pilot (5 m/s straight at waypoints placed behind
obstacles), the safety filter at 50 Hz on a rolling cloud memory fed by a 10 Hz synthetic scan,
and the prediction model as the vehicle, stepped at 500 Hz. Clearance is the *true* distance
from the vehicle body to the analytic world (``demo_world``), not the filter's view.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.core.cloud_memory import CloudMemory
from companion.core.filter_config import FilterConfig
from companion.core.model import PredictionModel
from companion.core.params import get_preset
from companion.core.safety_filter import (
    CloudSnapshot,
    Command,
    SafetyFilter,
    VehicleState,
)
from companion.demo_world import DemoWorld
from companion.metrics import FilterStep, chatter

FILTER_PERIOD_S = 0.02
PLANT_DT_S = 0.002
SCAN_PERIOD_S = 0.1
SCAN_RANGE_M = 15.0
CRUISE_SPEED_MPS = 5.0
ALTITUDE_M = 1.5
# The in-process vehicle *is* the prediction model, so the demo flies the paper's aggressive
# airframe as the paper's Fig. 1 does; ``--preset px4`` flies the PX4-fitted one (slower to stop,
# so the filter brakes earlier and keeps less speed).
DEMO_PRESET = "paper"


@dataclass(frozen=True)
class Waypoint:
    """A pilot target (core frame, m) and how long the pilot insists on it before moving on."""

    position_m: tuple[float, float, float]
    timeout_s: float
    note: str


# Each target lies behind an obstacle, so an unfiltered pilot would fly into it.
PILOT_ROUTE = (
    Waypoint((18.0, 2.0, ALTITUDE_M), 7.0, "head-on at the wall"),
    Waypoint((18.0, 14.0, ALTITUDE_M), 6.0, "along the wall and round its end"),
    Waypoint((30.0, 9.3, ALTITUDE_M), 6.0, "through the window"),
    Waypoint((18.0, 9.3, ALTITUDE_M), 5.0, "back through the window"),
    Waypoint((5.25, -14.0, ALTITUDE_M), 8.0, "through the pillar field"),
    Waypoint((-5.0, 0.0, ALTITUDE_M), 6.0, "home, away from everything"),
)


class AggressivePilot:
    """Points the velocity straight at the current waypoint at full speed; no obstacle sense."""

    def __init__(self, route: tuple[Waypoint, ...], speed_mps: float) -> None:
        self.route = route
        self.speed_mps = speed_mps
        self.leg = 0
        self.leg_start_s = 0.0

    @property
    def done(self) -> bool:
        return self.leg >= len(self.route)

    def command(self, now_s: float, position_m: np.ndarray) -> np.ndarray:
        while not self.done:
            wp = self.route[self.leg]
            to_go = np.asarray(wp.position_m) - position_m
            dist = float(np.linalg.norm(to_go))
            if dist > 0.5 and now_s - self.leg_start_s < wp.timeout_s:
                # Full speed, easing only in the last metre so it does not orbit the target.
                return to_go / dist * min(self.speed_mps, 2.0 * dist)
            self.leg += 1
            self.leg_start_s = now_s
        return np.zeros(3)


def run_demo(
    *,
    duration_s: float = 40.0,
    preset: str | None = None,
    out_dir: str = "demo_out",
    quiet: bool = False,
) -> int:
    """Run the closed loop; print live status and a summary; write a plot. 0 if no violation."""
    preset_name = preset or DEMO_PRESET
    params = get_preset(preset_name)
    model = PredictionModel(params)
    config = FilterConfig(model_preset=preset_name)
    safety = SafetyFilter(config, params)
    print(f"backstop demo: preset {preset_name!r}, horizon {safety.horizon_s:.1f} s, warming up...")
    safety.warm_up()

    world = DemoWorld()
    memory = CloudMemory(voxel_m=0.1, max_age_s=2.0, radius_m=SCAN_RANGE_M)
    pilot = AggressivePilot(PILOT_ROUTE, CRUISE_SPEED_MPS)
    radius_m = params.airframe.vehicle_radius_m

    x = model.hover_state(np.array([0.0, 0.0, ALTITUDE_M]))
    t_s = 0.0
    next_scan_s = 0.0
    snapshot: CloudSnapshot | None = None
    command_sent = np.zeros(4)
    log: dict[str, list[float]] = {k: [] for k in ("t", "v_des", "v_safe", "speed", "clr", "lam")}
    step_us: list[float] = []
    sent_steps: list[FilterStep] = []  # for the setpoint chatter
    interventions = 0
    was_intervening = False
    reasons: dict[str, int] = {}
    min_clearance_m = np.inf
    plant_steps = int(round(FILTER_PERIOD_S / PLANT_DT_S))
    tty = sys.stdout.isatty()
    next_status_s = 0.0

    while t_s < duration_s and not pilot.done:
        position = x[0:3].copy()
        if t_s >= next_scan_s:
            memory.insert(world.scan(position, SCAN_RANGE_M), t_s)
            index = memory.build_index(t_s, position, SCAN_RANGE_M)
            snapshot = CloudSnapshot(t_s, index)
            next_scan_s += SCAN_PERIOD_S
        v_des = pilot.command(t_s, position)
        wall0 = time.perf_counter()
        decision = safety.step(VehicleState(t_s, x), snapshot, Command(t_s, v_des), t_s)
        step_us.append((time.perf_counter() - wall0) * 1e6)
        command_sent = decision.command
        hold = decision.hold_position_m is not None
        sent_steps.append(
            FilterStep(
                t_s, tuple(decision.v_des), tuple(decision.v_safe), decision.intervening, hold
            )
        )
        reasons[decision.reason.name] = reasons.get(decision.reason.name, 0) + 1
        if decision.intervening and not was_intervening:
            interventions += 1
        was_intervening = decision.intervening

        for _ in range(plant_steps):
            x = model.step(x, command_sent, PLANT_DT_S)
            t_s += PLANT_DT_S
            min_clearance_m = min(min_clearance_m, world.clearance_m(x[0:3], radius_m))
        clearance = world.clearance_m(x[0:3], radius_m)
        speed = float(np.linalg.norm(x[3:6]))
        log["t"].append(t_s)
        log["v_des"].append(float(np.linalg.norm(decision.v_des)))
        log["v_safe"].append(float(np.linalg.norm(decision.v_safe)))
        log["speed"].append(speed)
        log["clr"].append(clearance)
        log["lam"].append(decision.lambda_)

        if not quiet and t_s >= next_status_s:
            line = (
                f"t {t_s:5.1f} s | leg {min(pilot.leg + 1, len(PILOT_ROUTE))}/{len(PILOT_ROUTE)}"
                f" | v_des {log['v_des'][-1]:4.2f} v_safe {log['v_safe'][-1]:4.2f}"
                f" actual {speed:4.2f} m/s | lambda {decision.lambda_:4.2f}"
                f" | clearance {clearance:5.2f} m | {decision.reason.name:<14}"
            )
            print("\r" + line if tty else line, end="" if tty else "\n", flush=True)
            next_status_s = t_s + (0.1 if tty else 2.0)
    if tty and not quiet:
        print()

    summary = _summary(log, step_us, interventions, reasons, min_clearance_m, config, preset_name)
    summary["chatter"] = chatter(sent_steps).as_dict()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot_path = _plot(log, config, out / "demo.png")
    _print_summary(summary, out / "summary.json", plot_path)
    return 0 if summary["violations"] == 0 else 1


def _summary(log, step_us, interventions, reasons, min_clearance_m, config, preset_name) -> dict:
    t = np.asarray(log["t"])
    clr = np.asarray(log["clr"])
    below = clr < config.hard_margin_m
    violations = int(np.count_nonzero(below[1:] & ~below[:-1]) + int(below[0])) if t.size else 0
    mean_cmd = float(np.mean(log["v_des"])) if t.size else 0.0
    mean_speed = float(np.mean(log["speed"])) if t.size else 0.0
    return {
        "preset": preset_name,
        "duration_s": round(float(t[-1]) if t.size else 0.0, 3),
        "min_clearance_m": round(float(min_clearance_m), 4),
        "hard_margin_m": config.hard_margin_m,
        "violations": violations,
        "collisions": int(min_clearance_m < 0.0),
        "mean_commanded_speed_mps": round(mean_cmd, 3),
        "mean_speed_mps": round(mean_speed, 3),
        "speed_retention": round(mean_speed / mean_cmd, 3) if mean_cmd > 0 else None,
        "interventions": interventions,
        "decisions": reasons,
        "filter_step_p50_us": round(float(np.percentile(step_us, 50)), 1),
        "filter_step_p99_us": round(float(np.percentile(step_us, 99)), 1),
    }


def _print_summary(summary: dict, json_path: Path, plot_path: Path | None) -> None:
    rows = [
        ("simulated time", f"{summary['duration_s']:.1f} s"),
        (
            "min true clearance",
            f"{summary['min_clearance_m']:.3f} m (hard margin {summary['hard_margin_m']} m)",
        ),
        ("violations / collisions", f"{summary['violations']} / {summary['collisions']}"),
        ("mean commanded speed", f"{summary['mean_commanded_speed_mps']:.2f} m/s"),
        ("mean actual speed", f"{summary['mean_speed_mps']:.2f} m/s"),
        ("speed retention", f"{summary['speed_retention']}"),
        ("interventions", f"{summary['interventions']}"),
        (
            "setpoint chatter",
            f"{summary['chatter']['count']} of {summary['chatter']['eligible_steps']} eligible"
            " steps (jumps > 1 m/s)",
        ),
        (
            "filter step p50 / p99",
            f"{summary['filter_step_p50_us']:.0f} / {summary['filter_step_p99_us']:.0f} us",
        ),
    ]
    width = max(len(k) for k, _ in rows)
    print("\nsummary")
    for key, value in rows:
        print(f"  {key:<{width}}  {value}")
    print(f"  {'summary file':<{width}}  {json_path}")
    if plot_path is not None:
        print(f"  {'plot':<{width}}  {plot_path}")


def _plot(log: dict, config: FilterConfig, path: Path) -> Path | None:
    """Desired vs filtered speed and true clearance over time, like the paper's Fig. 1."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, (ax_v, ax_c) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    ax_v.plot(log["t"], log["v_des"], label="desired |v_des|", color="tab:gray")
    ax_v.plot(log["t"], log["v_safe"], label="filtered |v_safe|", color="tab:blue")
    ax_v.plot(log["t"], log["speed"], label="actual speed", color="tab:green", alpha=0.7)
    ax_v.set_ylabel("speed [m/s]")
    ax_v.legend(loc="upper right")
    ax_c.plot(log["t"], log["clr"], label="true clearance", color="tab:orange")
    ax_c.axhline(config.hard_margin_m, color="tab:red", ls="--", label="hard margin")
    ax_c.axhline(config.soft_margin_m, color="tab:purple", ls=":", label="soft margin")
    ax_c.set_ylim(0.0, max(3.0, config.soft_margin_m * 2))
    ax_c.set_ylabel("clearance [m]")
    ax_c.set_xlabel("time [s]")
    ax_c.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
