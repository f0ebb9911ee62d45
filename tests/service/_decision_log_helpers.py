"""A small closed-loop run of the real safety filter that writes a decision log (test helper).

The plant is the companion's own prediction model (the point is the log, not the physics);
the scene is a wall 4 m ahead, seen as a point grid, refreshed as a new cloud every few
steps. The script exercises every record kind: header, clouds, steps with and without a
command, a stale state, a missed deadline (logged backup + note-sent) and a reset.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.core import params
from companion.core.decision import CloudSnapshot, Command, Decision, Reason, VehicleState
from companion.core.filter_config import FilterConfig
from companion.core.model import PredictionModel
from companion.core.safety_filter import SafetyFilter
from companion.core.spatial_index import PointIndex
from companion.decision_log import DecisionLogWriter

PRESET = "paper"
CONFIG = FilterConfig(dt_s=0.02, command_period_s=0.02, link_latency_s=0.01, model_preset=PRESET)
PERIOD_S = 0.02
# The estimator tube with each point's own age counted (``aged`` scenes): px4-sih's figures.
_SIH = params.PX4_SIH_ESTIMATE
AGED_CONFIG = CONFIG.replace(
    **{
        f"estimate_{key}": getattr(_SIH, key)
        for key in ("position_error_m", "position_drift_mps", "position_error_max_m")
        + ("position_drift_z_mps", "position_error_z_max_m")
    },
    estimate_cover_point_age=1,
)


def wall_points(x_m: float, jitter_seed: int | None = None) -> np.ndarray:
    """A 4 m x 3 m wall at x = ``x_m`` (0.1 m grid), optionally jittered by 1 cm."""
    ys, zs = np.meshgrid(np.arange(-2.0, 2.0, 0.1), np.arange(-1.0, 2.0, 0.1))
    pts = np.stack([np.full(ys.size, x_m), ys.ravel(), zs.ravel()], axis=1)
    if jitter_seed is not None:
        pts = pts + np.random.default_rng(jitter_seed).normal(0.0, 0.01, pts.shape)
    return pts


def run_scene(
    writer: DecisionLogWriter,
    n_steps: int = 60,
    speed_mps: float = 4.0,
    *,
    aged: bool = False,
    old_s: float = 3.0,
) -> list:
    """Fly at the wall through the filter, logging every step. Returns the Decisions.
    ``aged``: the filter counts each point's age (AGED_CONFIG), and the wall's upper half is
    ``old_s`` older than each scan (a memory's out-of-view points)."""
    mp = params.get_preset(PRESET)
    model = PredictionModel(mp)
    config = AGED_CONFIG if aged else CONFIG
    filt = SafetyFilter(config, mp)
    writer.write_header(config, PRESET, {"test": "scene"})
    x = model.hover_state(np.zeros(3))
    cloud = None
    cloud_id = None
    decisions = []
    for k in range(n_steps):
        now = k * PERIOD_S
        if k % 10 == 2:  # a new scan every 10 steps; none before step 2
            cloud_id = k
            # Odd scans are float64-jittered (logged as float64), even ones float32-exact.
            seed = k if (k // 10) % 2 else None
            pts = wall_points(4.0, seed)
            if seed is None:
                pts = pts.astype(np.float32).astype(np.float64)
            ages = np.where(pts[:, 2] > 0.5, old_s, 0.0) if aged else None
            index = PointIndex.build(pts, ages_s=ages)
            cloud = CloudSnapshot(now, index)
            writer.write_cloud(cloud_id, now, index if aged else index.points)
        state = VehicleState(now - (0.5 if k == 30 else 0.0), x)  # one stale state
        command = None if 40 <= k < 44 else Command(now, (speed_mps, 0.3, 0.0), 0.1)
        decision = filt.step(state, cloud, command, now)
        if k == 25:  # the daemon missed the deadline: it sent the backup instead
            decision = Decision.backup(now, Reason.DEADLINE_MISSED, decision.v_des)
            filt.note_sent(decision.command)
        writer.write_step(now, state, command, cloud_id if cloud is not None else None, decision)
        if k == 50:  # the daemon reset the filter (e.g. after re-arming)
            filt.reset()
            writer.write_sent(now, np.zeros(4))
        decisions.append(decision)
        cmd = np.array([*decision.v_safe, decision.yaw_rate_safe])
        x = model.step(x, cmd, PERIOD_S)
    return decisions


def write_scene_log(
    path: Path, *, aged: bool = False, old_s: float = 3.0, **writer_kwargs
) -> tuple[DecisionLogWriter, list]:
    writer = DecisionLogWriter(path, **writer_kwargs)
    decisions = run_scene(writer, aged=aged, old_s=old_s)
    writer.close()
    return writer, decisions
