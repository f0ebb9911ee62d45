"""Seeded closed-loop scenarios: walls, 1.5 m corridors, corners, windows and slots.

Test harness (imports the shim and the companion on purpose). One scenario run is one
:func:`~sitl_shim.harness.closed_loop.run_closed_loop` flight: the shim's truth physics,
lidar, estimator and PX4 v1.16 loop (pairing ``px4-v1.16``: PX4's velocity PID with its
integral, SIH drag, the ``px4-sih`` estimator the autopilot flies on), guarded by the
companion's ``SafetyFilter`` with the ``px4-v1.16`` preset (position-hold backup) and the
default ``FilterConfig`` (so the estimator tube is the preset's), in process on the
simulated clock. The filter is given the *estimate* (and clouds placed with the estimated
pose at the scan stamp), never the truth, and the autopilot's velocity-loop integral, which
the shim's PX4 loop exposes (``VehicleState.velocity_integral_mps2``; PX4 streams what
reconstructs it, its acceleration setpoint: I = a_sp - P (v_sp - v) + D dv_f/dt, as
``companion.core.px4_fit.diag_integral_ned`` does offline; the daemon does not yet, and
``autopilot_integral=False`` flies its prior, drag x estimated velocity, instead). Ground
truth (clearance of the 0.25 m body sphere to the world mesh, every 1 ms physics step) comes
from the shim alone.

The planner commands one constant velocity, ``speed_mps`` (1-5 m/s) along the scene's
``approach_dir_ned``, for the whole guarded flight. Scenario types (:data:`SCENARIOS`; scenes
from ``sitl_shim.worlds.scenes``, each turned to a random heading):

- ``wall``: a wall flown at 0-85 deg off its normal, either side (head-on, oblique, and
  nearly along it: at 85 deg the vehicle closes at 9 % of its speed);
- ``corridor``: a roofed 1.5 m wide, 3 m high corridor flown along its axis (start up to
  0.15 m off the centre line, command up to 5 deg off the axis), mouth 3 m ahead;
- ``corner``: a concave corner (walls 60-120 deg apart) flown into, up to 15 deg off its
  bisector;
- ``opening``: a window or a slot in a wall, half of them narrower than the vehicle's
  diameter plus twice the hard margin (0.5-0.9 m: it must not pass), half wider (0.9-1.6 m),
  approached up to 20 deg off the normal, the course up to 0.15 m off the opening's centre.

Obstacles are placed so that the vehicle, at its commanded speed towards them, would reach
them 1-3 s after the start (plus 1 m; never nearer than 2 m to the take-off point). The
guarded flight lasts that reach time plus 3 s (4-6 s; a corridor 4-6 s), so every run is a
few seconds on the simulated clock and includes the stop and a hold after it. A run's
parameters and simulation (estimator, lidar noise) follow from (type, seed) alone.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from sitl_shim.harness.closed_loop import ned_to_core, run_closed_loop
from sitl_shim.harness.scenario_commands import COMMANDS, command_plan, make_command
from sitl_shim.harness.scenario_faults import (
    FAULTS,
    GUST_BOUND_N,
    CommandLink,
    LatencySpikes,
    ScanDropout,
    fault_counts,
    fault_plan,
    gust,
)
from sitl_shim.lidar import vlp16

__all__ = [
    "DEFAULT_PRESET",
    "DEFAULT_SHIM_PAIRING",
    "NARROW_OPENING_M",
    "SCENARIOS",
    "fly_scenario",
    "scenario",
    "subtype",
]

SCENARIOS = (
    "wall", "corridor", "corner", "opening", "cave", "pillars", "pole", "overhang", "beam",
)  # fmt: skip
"""The scenario types of ``--scenarios mixed``, in the order run i cycles through them (the
first four keep their index, so their (type, seed) runs are what they were)."""

VEHICLE_DIAMETER_M = 0.5
HARD_MARGIN_M = 0.2
POLE_DIAMETER_M = 0.04
NARROW_OPENING_M = VEHICLE_DIAMETER_M + 2.0 * HARD_MARGIN_M
"""0.9 m: an opening narrower than this cannot be passed outside the hard margin (the
``px4-v1.16`` preset's 0.25 m vehicle radius, FilterConfig's 0.2 m hard margin; checked
against both in the tests)."""

DEFAULT_SHIM_PAIRING = "px4-v1.16"
DEFAULT_PRESET = "px4-v1.16"
HOLD_AFTER_REACH_S = 3.0
"""Guarded flight after the nominal reach time: the stop and a hold on the estimate."""
SETTLE_S = 0.5
"""Hover after PX4's take-off has finished, before the guarded flight (sim seconds)."""
MEMORY_AGE_S = 2.0
"""The cloud memory's age, the daemon's default (``CloudConfig.memory_max_age_s``)."""
CROP_RADIUS_M = 10.0
"""The filter's cloud around the vehicle. The daemon crops at 20 m; 10 m keeps every point
the committed trajectory can reach (at 5 m/s: 5 m/s x 0.2 s commit hold + the stop, under
3 m at PX4's braking, + radius and margins, < 5 m) and halves the index builds, which are
most of a run's cost."""


def _reach(rng: np.random.Generator, closing_speed_mps: float) -> tuple[float, float]:
    """(distance m, reach time s): an obstacle the vehicle closing at ``closing_speed_mps``
    reaches 1-3 s after the start, plus 1 m (never nearer than 2 m to the start)."""
    t_reach = float(rng.uniform(1.0, 3.0))
    return max(2.0, 1.0 + closing_speed_mps * t_reach), t_reach


def scenario(kind: str, seed: int) -> dict:
    """The parameters of run (``kind``, ``seed``): scene spec for ``load_world``, command
    speed, guarded duration. Deterministic in (kind, seed)."""
    if kind not in SCENARIOS:
        raise ValueError(f"scenario {kind!r}: one of {', '.join(SCENARIOS)}")
    rng = np.random.default_rng([int(seed), SCENARIOS.index(kind), 0xCA4])
    speed = float(rng.uniform(1.0, 5.0))
    yaw = float(rng.uniform(0.0, 360.0))
    params: dict[str, float | str]
    if kind == "wall":
        approach = float(rng.uniform(0.0, 85.0)) * float(rng.choice([-1.0, 1.0]))
        distance, t_reach = _reach(rng, speed * math.cos(math.radians(approach)))
        params = {"distance_m": distance, "yaw_deg": yaw, "approach_deg": approach}
    elif kind == "corridor":
        t_reach = float(rng.uniform(1.0, 3.0))
        params = {
            "yaw_deg": yaw,
            "approach_deg": float(rng.uniform(-5.0, 5.0)),
            "offset_m": float(rng.uniform(-0.15, 0.15)),
        }
    elif kind == "corner":
        distance, t_reach = _reach(rng, speed)
        params = {
            "distance_m": distance,
            "yaw_deg": yaw,
            "opening_deg": float(rng.uniform(60.0, 120.0)),
            "approach_deg": float(rng.uniform(-15.0, 15.0)),
        }
    elif kind == "opening":
        narrow = bool(rng.uniform() < 0.5)
        width = float(rng.uniform(0.5, NARROW_OPENING_M) if narrow else rng.uniform(0.9, 1.6))
        approach = float(rng.uniform(-20.0, 20.0))
        distance, t_reach = _reach(rng, speed * math.cos(math.radians(approach)))
        params = {
            "distance_m": distance,
            "yaw_deg": yaw,
            "width_m": width,
            "kind": "window" if rng.uniform() < 0.5 else "slot",
            "approach_deg": approach,
            "offset_m": float(rng.uniform(-0.15, 0.15)),
        }
    else:
        params, t_reach = _obstacle_params(kind, rng, speed, yaw)
    rounded = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in params.items()}
    spec = f"scene-{kind}:" + ",".join(f"{k}={v}" for k, v in rounded.items())
    return {
        "scenario": kind,
        "seed": int(seed),
        "world": spec,
        "params": rounded,
        "speed_mps": round(speed, 4),
        "reach_s": round(t_reach, 3),
        "duration_s": round(t_reach + HOLD_AFTER_REACH_S, 3),
    }


def _obstacle_params(
    kind: str, rng: np.random.Generator, speed: float, yaw: float
) -> tuple[dict, float]:
    """The parameters of the ``sitl_shim.worlds.obstacle_scenes`` kinds, and the reach time."""
    if kind == "cave":
        t_reach = float(rng.uniform(1.0, 3.0))
        params = {
            "cave_seed": int(rng.integers(0, 1_000_000)),
            "yaw_deg": yaw,
            "reach_m": 1.0 + speed * t_reach,
        }
        return params, t_reach
    distance, t_reach = _reach(rng, speed)
    params = {"distance_m": distance, "yaw_deg": yaw}
    if kind in ("pillars", "pole"):
        params["offset_m"] = float(rng.uniform(-0.15, 0.15))
        params["layout_seed"] = int(rng.integers(0, 1_000_000))
    if kind == "pillars":
        params["diameter_m"] = float(rng.uniform(0.1, 0.5))
        params["spacing_m"] = float(rng.uniform(1.5, 3.0))
    elif kind == "pole":
        params["diameter_m"] = POLE_DIAMETER_M
    elif kind == "overhang":
        # the course climbs into the underside, under the slab by up to 3 m
        params["underside_m"] = float(rng.uniform(1.8, 2.6))
        params["edge_m"] = distance - float(rng.uniform(0.0, min(3.0, distance - 1.0)))
        params["length_m"] = distance - params["edge_m"] + float(rng.uniform(2.0, 6.0))
    elif kind == "beam":
        # from 1.0-1.6 m up, 0.3-0.5 m deep: always across the body's 1.25-1.75 m band
        params["low_m"] = float(rng.uniform(1.0, 1.6))
        params["depth_m"] = float(rng.uniform(0.3, 0.5))
    return params, t_reach


def subtype(record: dict) -> str | None:
    """The opening's class ("opening < 0.9 m" must not be passed), else None."""
    if record["scenario"] != "opening":
        return None
    narrow = record["params"]["width_m"] < NARROW_OPENING_M
    return f"opening < {NARROW_OPENING_M:g} m" if narrow else f"opening >= {NARROW_OPENING_M:g} m"


FILTER_MODES = ("nominal", "observed")
"""The campaign's filter modes: "nominal", the default ``FilterConfig``; "observed", the same
with ``escape_within_observed`` on (the filter climbs only into space a scan saw). Issue 10's
robust filter adds its own once ``FilterConfig`` has a ``mode`` field."""


def mode_config(mode: str):
    """The ``FilterConfig`` of filter mode ``mode`` (:data:`FILTER_MODES`)."""
    from companion.core.filter_config import FilterConfig

    cfg = FilterConfig()
    if hasattr(cfg, "mode"):
        return cfg.replace(mode=mode).validate()
    if mode == "observed":
        return cfg.replace(escape_within_observed=1)
    if mode != "nominal":
        raise ValueError(f"filter mode {mode!r}: one of {', '.join(FILTER_MODES)}")
    return cfg


def fly_scenario(
    kind: str,
    seed: int,
    *,
    shim_pairing: str = DEFAULT_SHIM_PAIRING,
    preset: str = DEFAULT_PRESET,
    true_scan_pose: bool = False,
    autopilot_integral: bool = True,
    cover_point_age: bool | None = None,
    record_trace: bool = False,
    mode: str = "nominal",
    commands: tuple[str, ...] = COMMANDS,
    faults: tuple[str, ...] = FAULTS,
    gust_bound_n: float = GUST_BOUND_N,
) -> dict:
    """Fly run (``kind``, ``seed``) once; return its JSON-ready record (plus the raw trace
    under ``trace`` and ``t_start_s`` when ``record_trace``).

    ``autopilot_integral`` (default): the state carries the shim autopilot's velocity integral
    (see the module docstring); False leaves it None, the filter's prior. ``true_scan_pose``: a
    diagnostic (see ``run_closed_loop``). ``cover_point_age``: the filter's
    ``estimate_cover_point_age`` (the memory's out-of-view points grow the tube by their
    age) on or off; None: the default (on). Times in the record are from the guarded flight's start.
    ``mode``: the filter mode (:func:`mode_config`). ``commands``: the command kinds the run's
    own is drawn from (``scenario_commands``); ``faults``: those on (``scenario_faults``;
    the gusts bounded by ``gust_bound_n``).
    """
    from sitl_shim.worlds import load_world

    sc = scenario(kind, seed)
    world = load_world(sc["world"])
    approach = ned_to_core(world.info["approach_dir_ned"])
    command = approach * sc["speed_mps"]
    command_spec = command_plan(seed, tuple(commands))
    planner = make_command(command_spec, approach, sc["speed_mps"], sc["reach_s"])
    plan = fault_plan(seed, tuple(faults), gust_bound_n)
    disturbance = gust(plan) if "gust" in plan else None
    lidar = vlp16()
    scan_dropout = None
    if "lidar" in plan:
        lp = plan["lidar"]
        lidar = replace(
            lidar, range_noise_std_m=lp["range_noise_std_m"], dropout_prob=lp["point_dropout"]
        )
        scan_dropout = ScanDropout(lp["scan_dropout"], lp["seed"])
    spikes = None
    if "latency" in plan:
        lat = plan["latency"]
        spikes = LatencySpikes(
            lat["spike_interval_s"], lat["spike_duration_s"], lat["max_delay_s"], lat["seed"]
        )
    link = CommandLink(spikes)
    cfg = mode_config(mode)
    if cover_point_age is not None:
        cfg = cfg.replace(estimate_cover_point_age=int(cover_point_age))
    t0 = time.perf_counter()
    r = run_closed_loop(
        world,
        planner,
        duration_s=sc["duration_s"],
        preset=preset,
        shim_gains=shim_pairing,
        filter_config=cfg,
        seed=int(seed),
        true_scan_pose=true_scan_pose,
        autopilot_integral=autopilot_integral,
        settle_s=SETTLE_S,
        memory_age_s=MEMORY_AGE_S,
        crop_radius_m=CROP_RADIUS_M,
        record_trace=record_trace,
        lidar=lidar,
        disturbance=disturbance,
        exact_estimate="estimator" not in plan,
        scan_dropout=scan_dropout,
        command_link=link,
    )
    wall = time.perf_counter() - t0
    truth = r["truth"]
    t_min = truth.get("min_clearance_t_s")
    record = {
        **sc,
        "mode": mode,
        "command": command_spec,
        "faults": plan,
        "fault_counts": fault_counts(disturbance, scan_dropout, link),
        "shim_pairing": shim_pairing,
        "preset": preset,
        "scan_pose": r["scan_pose"],
        "integral": r["integral"],
        "horizon_s": r["horizon_s"],
        "hard_margin_m": r["hard_margin_m"],
        "command_core_mps": [round(float(v), 4) for v in command],
        "min_clearance_m": r["min_clearance_m"],
        "min_clearance_t_s": None if t_min is None else round(t_min - r["t_start_s"], 3),
        "min_clearance_position_ned": truth.get("min_clearance_position_ned"),
        "violation": bool(r["violations"] > 0),
        "collision": bool(r["collisions"] > 0),
        "violations": r["violations"],
        "collisions": r["collisions"],
        "time_in_violation_s": truth.get("time_in_violation_s"),
        "distance_m": r["distance_m"],
        "start_position_core_m": r["start_position_core_m"],
        "final_position_core_m": r["final_position_core_m"],
        "mean_speed_mps": r["mean_speed_mps"],
        "mean_commanded_speed_mps": r["mean_commanded_speed_mps"],
        "speed_retention": r["speed_retention"],
        "steps": r["filter"]["steps"],
        "interventions": r["filter"]["interventions"],
        "holds_sent": r["filter"]["holds_sent"],
        "setpoints_rejected": r["setpoints_rejected"],
        "reasons": r["filter"]["reasons"],
        "step_us_p50": r["filter"]["step_us_p50"],
        "step_us_p99": r["filter"]["step_us_p99"],
        "cloud_points_mean": r["filter"]["cloud_points_mean"],
        "takeoff_min_clearance_m": r["takeoff_min_clearance_m"],
        "final_mode": r["final_mode"],
        "offboard_at_end": r["offboard_at_end"],
        "wall_s": round(wall, 2),
    }
    if record_trace:
        record["trace"] = r["trace"]
        record["t_start_s"] = r["t_start_s"]
    return record
