"""The filter's two-rate rollout schedule: dt_s through the commands and the backup's first
FINE_BACKUP_S, coarse_dt_s after, validated against the same plans integrated at 1 ms.

The bound checked here (``safety_filter.ROLLOUT_ERROR_PER_M`` per metre of path plus
``ROLLOUT_CHORD`` x |dv| dt) is counted in every sample's tightening; a schedule whose error
exceeded it would certify plans the model does not fly.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core import _filter_kernels as fk
from companion.core import _model_kernels as mk
from companion.core.filter_config import FilterConfig
from companion.core.integral_tube import anti_windup_bounds_mps2
from companion.core.model import PredictionModel
from companion.core.params import DEFAULT_PRESET, get_preset
from companion.core.safety_filter import (
    FINE_BACKUP_S,
    ROLLOUT_CHORD,
    ROLLOUT_ERROR_PER_M,
    SafetyFilter,
)

REF_SPLIT = 10  # the reference's steps per fine step (1 ms at the default dt_s)
PRESETS = (DEFAULT_PRESET, "paper")


def _random_state(model, params, rng):
    """A state of the filter's domain: up to 5 m/s horizontally and 1.5 vertically, tilted
    up to 0.35 rad and turning up to 1 rad/s, motors within 10 % of hover, PX4's integral
    anywhere within its anti-windup bounds."""
    x = model.model_state(model.hover_state(rng.uniform(-1.0, 1.0, size=3)), np.zeros(3))
    speed = rng.uniform(0.0, 5.0)
    heading = rng.uniform(0.0, 2.0 * math.pi)
    x[mk.S_VEL : mk.S_VEL + 3] = (
        speed * math.cos(heading),
        speed * math.sin(heading),
        rng.uniform(-1.5, 1.5),
    )
    x[mk.S_EUL : mk.S_EUL + 2] = rng.uniform(-0.35, 0.35, size=2)
    x[mk.S_EUL + 2] = rng.uniform(-math.pi, math.pi)
    x[mk.S_RATE : mk.S_RATE + 3] = rng.uniform(-1.0, 1.0, size=3)
    x[mk.S_MOT : mk.S_MOT + 4] *= rng.uniform(0.9, 1.1, size=4)
    if params.loop == "px4":
        xy, z = anti_windup_bounds_mps2(params)
        x[mk.S_INT : mk.S_INT + 3] = rng.uniform(-1.0, 1.0, size=3) * (xy, xy, z)
    x[mk.S_VF : mk.S_VF + 3] = x[mk.S_VEL : mk.S_VEL + 3]
    return x


def _command(rng):
    speed = rng.uniform(0.0, 5.0)
    heading = rng.uniform(0.0, 2.0 * math.pi)
    return np.array(
        [speed * math.cos(heading), speed * math.sin(heading), rng.uniform(-1.0, 1.0),
         rng.uniform(-2.0, 2.0)]
    )  # fmt: skip


def _polyline_error(samples: np.ndarray, times: np.ndarray, ref: np.ndarray, at_samples) -> float:
    """The largest ratio, over the reference points, of their distance from the chord of the
    samples' interval they fall in to the bound the tightening counts for it,
    ROLLOUT_ERROR_PER_M x the path to the chord's midpoint (the far end of the first
    sample's box; the second's reaches farther) + ROLLOUT_CHORD x |dv| dt of the interval
    (both its samples' boxes count at least that). samples: (n + 1, 6) positions and
    velocities."""
    pos = samples[:, 0:3]
    chords = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    path_mid = np.r_[0.0, np.cumsum(chords)][:-1] + 0.5 * chords
    bend = np.linalg.norm(np.diff(samples[:, 3:6], axis=0), axis=1) * np.diff(times)
    bound = ROLLOUT_ERROR_PER_M * path_mid + ROLLOUT_CHORD * bend
    j = np.arange(len(ref))
    k = np.clip(np.searchsorted(at_samples, j, side="right") - 1, 0, len(pos) - 2)
    a, b = pos[k], pos[k + 1]
    ab = b - a
    u = np.clip(
        np.einsum("ij,ij->i", ref - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300),
        0.0,
        1.0,
    )
    dist = np.linalg.norm(ref - (a + u[:, None] * ab), axis=1)
    assert dist[0] == 0.0  # x0 itself
    counted = bound[k] > 0.0
    assert np.all(dist[~counted] <= 1e-12)  # no motion, no error: at rest the vehicle stays put
    return float(np.max(dist[counted] / bound[k[counted]], initial=0.0))


@pytest.mark.parametrize("preset", PRESETS)
def test_the_two_rate_rollout_stays_within_its_bound_of_a_1_ms_rollout(preset):
    # GIVEN the default filter's schedule and random states, commands and plans of the
    # filter's kinds: a commit plan (prev for the latency, a candidate for the commit hold,
    # the backup), the zero plan, a kept command, a hold already under way
    params = get_preset(preset)
    filt = SafetyFilter(FilterConfig(), params)
    model = PredictionModel(params)
    p = np.ascontiguousarray(params.as_array())
    tube = filt._ws.tube
    lat, per, n_b = filt.latency_steps, filt.commit_steps, filt.n_backup
    n = lat + per + n_b
    dt_ref = filt.dt_s / REF_SPLIT
    rng = np.random.default_rng(7)
    traj = np.zeros((n + 2, mk.MODEL_DIM))
    at_samples = np.rint(filt.sample_times_s[: n + 1] / dt_ref).astype(int)
    ref = np.zeros((at_samples[n] + 2, mk.MODEL_DIM))
    worst = 0.0
    for trial in range(240):
        x0 = _random_state(model, params, rng)
        prev, cand = _command(rng), _command(rng)
        anchor = np.zeros(4)
        kind = trial % 4
        steps_b = per
        if kind == 1:  # the zero plan: the backup from the latency on
            steps_b = 0
        elif kind == 2:  # a kept command, the whole horizon
            steps_b = per + n_b
        elif kind == 3 and params.backup == "position_hold":  # a hold under way
            anchor[0:3] = x0[0:3] + rng.uniform(-1.0, 1.0, size=3)
            anchor[3] = 1.0
        n_backup = n - lat - steps_b
        m = fk.plan_rollout(
            x0, prev, lat, cand, steps_b, anchor, p, filt.dt_s, n_backup, traj, tube
        )
        assert m == n
        # the same segments in time (a segment reaching past the fine steps is longer)
        r_a, r_b = at_samples[lat], at_samples[lat + steps_b]
        mk.rollout(
            x0, prev, r_a, cand, r_b - r_a, anchor, p, dt_ref, at_samples[n] - r_b, ref,
            mk.UNIFORM, dt_ref,
        )  # fmt: skip
        err = _polyline_error(
            traj[: n + 1, 0:6], filt.sample_times_s[: n + 1], ref[: at_samples[n] + 1, 0:3],
            at_samples,
        )  # fmt: skip
        worst = max(worst, err)
    # THEN every point of the 1 ms path is within the bound the tightening counts of the
    # polyline through the samples, which the samples' boxes cover
    assert worst <= 1.0, worst


def test_the_schedule_is_fine_through_the_commands_and_the_backup_transient():
    # GIVEN the default filter
    filt = SafetyFilter(FilterConfig(), get_preset(DEFAULT_PRESET))
    t = filt.sample_times_s
    dt = np.diff(t)
    k_fine = filt.latency_steps + filt.commit_steps + int(round(FINE_BACKUP_S / filt.dt_s))
    # THEN the steps are dt_s up to the backup's first FINE_BACKUP_S, coarse_dt_s after
    assert filt.fine_steps == k_fine
    np.testing.assert_allclose(dt[:k_fine], filt.dt_s)
    np.testing.assert_allclose(dt[k_fine:], filt.coarse_dt_s)
    # (the preset's validated coarse step, the one the 1 ms test above checks)
    assert filt.coarse_dt_s == pytest.approx(get_preset(DEFAULT_PRESET).recommended_coarse_dt_s)
    # AND a commit plan's backup lasts at least the horizon T
    n = filt.latency_steps + filt.commit_steps + filt.n_backup
    t_backup = t[n] - t[filt.latency_steps + filt.commit_steps]
    assert filt.horizon_s <= t_backup < filt.horizon_s + filt.coarse_dt_s
    # AND the kernel's tube carries the same schedule and the error bound
    tube = filt._ws.tube
    assert tube[fk.TUBE_K_FINE] == k_fine
    assert tube[fk.TUBE_ROLLOUT] == ROLLOUT_ERROR_PER_M
    assert tube[fk.TUBE_CHORD] == ROLLOUT_CHORD
    t_at = int(tube[fk.TUBE_T_AT])
    np.testing.assert_array_equal(tube[t_at : t_at + len(t)], t)


def test_each_preset_has_its_validated_coarse_step_and_a_set_one_wins():
    cfg = FilterConfig()
    assert cfg.coarse_dt_s is None
    for name in PRESETS:
        params = get_preset(name)
        filt = SafetyFilter(cfg, params)
        assert filt.coarse_dt_s == pytest.approx(params.recommended_coarse_dt_s)
        assert cfg.resolved_coarse_dt_s(params) == params.recommended_coarse_dt_s
        set_one = SafetyFilter(cfg.replace(coarse_dt_s=0.03), params)
        assert set_one.coarse_dt_s == pytest.approx(0.03)
    # (px4-v1.16's 80 ms; the paper preset's 50 ms: at 80 ms its worst 1 ms point sits at
    # 0.96 of the bound)
    assert get_preset("px4-v1.16").recommended_coarse_dt_s == 0.08
    assert get_preset("paper").recommended_coarse_dt_s == 0.05


def test_coarse_dt_equal_to_dt_is_the_uniform_rollout():
    cfg = FilterConfig()
    filt = SafetyFilter(cfg.replace(coarse_dt_s=cfg.dt_s), get_preset(DEFAULT_PRESET))
    np.testing.assert_allclose(np.diff(filt.sample_times_s), cfg.dt_s)
    assert filt.n_backup == int(round(filt.horizon_s / cfg.dt_s))


def test_a_coarse_step_below_dt_is_a_clear_error():
    with pytest.raises(ValueError, match="coarse_dt_s"):
        FilterConfig(coarse_dt_s=0.005).validate()
