"""The backup-flow safety filter (paper §II.B, §IV.C; DESIGN §3.2–3.5, §3.9, §5).

One entry point: ``SafetyFilter.step(state, cloud, command, now_s) -> Decision``.

Per step (one fused numba kernel, ``_filter_kernels.filter_core``):

1. Performance filter (DESIGN §3.6) at the current position: ``v_perf`` for the command and
   ``v_b`` for a zero command (pushes out of the soft margin, else zero).
2. Backup flow: roll the prediction model out from the current state under the backup
   policy (the preset's: zero velocity and yaw rate for ``paper``, a hold of the position
   where it begins for ``px4-v1.16``) for the horizon T and evaluate, eq. (9),
   ``h_T^Ω = min(min_k h(x_k), h_b(x_T))`` with h = nearest cloud distance − (vehicle radius
   + hard margin), each sample standing for the path halfway to its neighbours (a box),
   grown by the estimator tube and the rollout's error bound (see ``_filter_kernels``), and
   ``h_b = (stop_speed − |v_T|) · stop_barrier_time`` (metres; ≥ 0 iff stopped at T).
3. Blend, eqs. (22)–(23): ``λ = 1 − exp(−3 h_T^Ω / Δm)`` (0 where h_T^Ω ≤ 0), Δm = soft −
   hard margin; yaw rate ``λ · yaw_rate_des``. ``directional_blend`` (default): ``v_safe =
   v_b + P(v_perf − v_b)``, P the projection onto {w : w·u_j ≤ λ max((v_perf − v_b)·u_j, 0)}
   over the obstacle directions u_j (the performance filter's, the nearest point's, and the
   one the failing plan is bound in; each snapped to horizontal or vertical): (1 − λ) of the
   approach towards each is removed, the motion along them kept (one projection onto all at
   once: no ping-pong in corners). Else eq. (22): ``v_safe = λ v_perf + (1 − λ) v_b``.
4. Discrete-time commit (DESIGN §3.5, beyond the paper): the plan "the previously sent
   command for the link latency (it is still in flight), then the candidate for the commit
   hold, then the backup for T" must have h_T^Ω ≥ 0. ``graded_commit`` (default): the blend
   must keep h_T^Ω ≥ (1 − γ) h_T^Ω(zero plan), 1 − γ = exp(−barrier_decay_rate_per_s ·
   commit_hold_s), a discrete-time barrier condition on the plan under way (the zero plan is
   its tail, and keeps it whenever h_T^Ω ≥ 0: recursively feasible); if eq. (23)'s blend does
   not, the largest smaller λ that does (secant steps on h_T^Ω(λ), each one check), then
   λ = 0 (the motion along the obstacles), then that motion scaled towards ``v_b``; if none
   keeps it, the largest-λ of those whose plan is safe (h_T^Ω ≥ 0). ``Decision.lambda_`` is
   the λ sent (0 if no blend is). No bang-bang between the wish and the backup: the approach
   slows as h_T^Ω does. Then, or without it, as follows. At λ = 0 outside the soft margin the
   blend is ``v_b`` = 0, a zero velocity: a ``v_perf`` that does not approach the nearest
   point is judged before it, so a wish that leaves is not sent as zero (measured through
   processes). Otherwise try ``v_b`` as candidate.
   If that fails too, zero (the pure backup) if its plan passes. If that fails too (then
   h_T^Ω < 0, so λ = 0 and the blend is ``v_b``), try ``v_perf`` itself, yaw rate 0: the
   escape, the planner's command through the performance filter (commit "candidate"). If
   that fails too and the backup's own plan enters the hard margin (not only h_b failing at
   T), try the escape proper (commit "escape"): ``push_max_mps`` straight away from the
   nearest point, through the performance filter (so that it respects the other surfaces it
   sees). With ``escape_within_observed`` (off by default) the escape, ``v_b`` and what the
   performance filter adds to ``v_perf`` move up only within the column some
   remembered scan could see (``CloudSnapshot.views``, ``companion.core.observed_space``),
   slowing as for a surface at its end: a +-15 deg lidar never sees the ceiling right over
   its head. Without it a vehicle that no plan can stop, outside the soft margin (where
   ``v_b`` is zero) and wished along or in, is offered only holds and the wish: a biased
   vertical estimate then sinks it to a floor hold by hold (found in the 500-run campaign). If
   no plan passes, send the least unsafe of ``v_perf``, ``v_b``, zero and the escape, each
   judged by what it
   does when kept (after the setpoint in flight, the command for the commit hold and the
   horizon; zero: the backup from x0), ranked by, in turn: (a) the first sample whose
   tightened h is more than ``LEAST_UNSAFE_TOL_M`` (1 mm) below 0, when the plan enters the
   hard margin: later is better, never best; (b) on the same sample, the minimum of h over
   the samples (not combined with h_b), higher by more than 1 mm; (c) the command's speed
   towards the nearest point, lower by more than ``LEAST_UNSAFE_TOL_MPS`` (1 mm/s): zero
   does not beat a command away on a tie. A complete tie keeps zero, then ``v_b``, then
   ``v_perf``. Not
   h_T^Ω: it saturates (every plan through an obstacle ends near −(radius + hard margin)
   whatever it does, and h_b of a plan still moving at T can dominate it), so ties sent
   zero, and zero does not stop a vehicle that creeps on; the entry time does not saturate
   (a command away delays it, one on advances it). Kept, because the filter decides again
   every period and a command away that ranks first keeps ranking first: judged on its
   commit plan (a hold anchored where the commit hold ends, deeper in), the hold would rank
   above a command away wherever the hold brakes slower than the command (px4-v1.16 from
   0.5 m/s). One estimator tube for all (velocity-controlled through the latency and the
   commit hold; throughout under a zero-velocity backup): it bounds the estimate's error
   whatever is sent, and with each plan's own a hold would out-rank every command merely
   for not being velocity-controlled. ``Decision.commit`` says which was sent (h_commit_m:
   its commit plan's h_T^Ω), ``Decision.least_unsafe`` that none passed,
   ``Decision.least_unsafe_by`` which criterion decided and ``Decision.t_entry_s`` when the
   sent command, kept, enters the hard margin.
5. Recovery (beyond the paper): when h(x0) < 0 (inside the hard margin: the guarantee is
   already lost, the goal is to get out), every plan has h_T^Ω <= h(x0) < 0 and step 4 would
   reject them all and send zero forever (a trap: commanding away does nothing). Instead a
   plan passes if it makes things no worse and stops: no sample's tightened h is below that
   of sample 0 (h(x0) less its own inter-sample tightening: the interval around now, which
   no command changes) by more than ``RECOVER_TOL_M`` (0.1 mm, for a push-out starting from
   rest), and h_b >= 0. Candidates in order: ``v_perf`` (inside the soft margin it pushes
   out of the nearest obstacle; a command pointing away passes unchanged), ``v_b``, zero, the
   escape; if none passes, the least-unsafe ranking of step 4 (all plans enter at sample 0 there, so
   (b)-(c) decide). ``Decision.recovering`` says so; λ = 0. At h(x0) >= 0 (including
   exactly 0) step 4 applies; a vehicle outside the margin that cannot stop in time (every
   plan fails) gets its escape and ranking: a command whose plan passes is sent, else the
   one ranked first, so zero or a hold is sent in place of a command away only if its own
   plan enters the margin later or dips less.

Rollout schedule. A plan's rollout takes ``dt_s`` steps (10 ms) through the setpoint in
flight, the commit hold and the backup's first FINE_BACKUP_S (0.2 s: the attitude and thrust
transient of the new setpoint), then ``coarse_dt_s`` steps to T after the commit hold, where
only the position, velocity and integral modes are left to follow: the model preset's
validated step (``ModelParams.recommended_coarse_dt_s``: 80 ms for px4-v1.16, 50 ms for
paper; RK4 on the fastest mode, the derivative filter at 31 rad/s, diverges above 88 ms).
114 steps instead of 621 for px4-v1.16's T = 6 s. Sample k stands for its box, the hull of
it and the midpoints of its chords to its neighbours, so the boxes cover the polyline
through the samples (a slide along a wall keeps its exact clearance, where a ball of dt/2 |v|
around each sample would lose 20 cm at 5 m/s over 80 ms); the rollout's distance from the
true flow of the model, RK4's error and the path's from the chords, is bounded by
ROLLOUT_ERROR_PER_M x the path flown + ROLLOUT_CHORD x |dv| dt, validated against 1 ms
rollouts (``tests/core/test_rollout_schedule.py``) and counted in every sample.

Guarantee. If the plan committed at step i is safe (tightened h ≥ 0 along it), the zero
candidate at step i + 1 is exactly the tail of that plan (under a position-hold backup: the
hold under way, continued), so some command always passes the commit check and the vehicle
keeps ``clearance ≥ hard_margin_m`` for all time. A state where even the zero plan fails (at
start-up, or after an assumption below was violated) gets the escape and the least-unsafe
ranking (step 4) and a decision that says so; recovery (step 5) acts only where h(x0) < 0.
Both act only where the guarantee is already void. Under the assumptions the next step
starts from the committed plan's sample one period in, so each recovering step loses at most
half a chord (dt/2 · |v|) + RECOVER_TOL_M of h (about 7 mm/s at the defaults). h_T^Ω over
the samples is exact (pruning never changes it) with the default ``tail_box_m = 0``; a
positive value makes it a lower bound within that much.

What the guarantee assumes, and what covers each assumption (README, "What the guarantee
assumes"):

(A1) Model: the prediction is the vehicle's closed loop. Covered for PX4 by the px4-v1.16
     preset (PX4 v1.16's position P, velocity PID with its integral, tilt and thrust limits,
     its parameter defaults, drag and attitude loop fitted to PX4's estimate; the rollout
     starts from PX4's integral, observed with an interval, below). Not covered: unsensed
     forces (wind, payload), PX4 parameters other than the defaults, motor speeds (assumed
     at hover), model error beyond the fit; the interval tubes of DESIGN §3.7 are the next
     issue.
(A2) Estimate: state and cloud are PX4's estimate. Covered by the estimator tube
     (``params.EstimateErrorBounds``, ``_filter_kernels._tightening``): the cloud is
     transformed with the estimated pose at its stamp, so what separates true from planned
     clearance is the change of the position error since the scan, min(ρ0 + ρ' w, ρmax) over
     the window w (the cloud's age, plus the held time up to ``window_s`` under a hold), plus
     the velocity bias b (|b_h| ≤ β_h, |b_v| ≤ β_v): velocity-controlled the vehicle drifts ~b
     t from the plan; under a hold PX4 regulates its *estimate*, which the bias leaves b /
     MPC_XY_P short of the point (1.05 m at 1 m/s; vertically b / MPC_Z_P), so each sample
     becomes a z-aligned cylinder, the bias tube's (``bias_tube``: the linearised loop's
     blocks; radius ~1.25 m, half-height ~0.72 m under a hold), and h is the cylinder's signed
     distance to the cloud (``_index_kernels.nearest_to_cylinder``) less the rest. The bias is
     taken constant over the horizon, though PX4's decorrelates in 3-5 s; a bias varying within
     its bound is covered too, since the hold's response to a bias step never turns back
     (``bias_tube``, "A varying bias"). A point the memory kept out of view (the floor under a
     hover, placed with the pose of its scan up to 30 s earlier) is older than the cloud by its
     own age a, and its window is longer by a: the index grows the cylinder for that point by
     min(ρ' a, ρmax − ρ0) horizontally and vertically by its own figures
     (``estimate_cover_point_age``, on by default; ``_index_kernels.with_growth``), and the
     vertical change's excess over ρ(w) lengthens every cylinder. The px4-v1.16 defaults are
     the p99.9 figures of PX4 SIH's truth − estimate (0.05 m + 0.25 m/s·w, ≤ 1.1 m; vertically
     0.05 m + 0.27 m/s·w, ≤ 1.6 m, over windows of 0.1-30 s; β_h = 1.0 m/s, β_v = 0.6 m/s). Not
     covered: the 0.1 % tail; the horizontal and vertical changes together (each is bounded
     apart, ρ is round: a change at both bounds at once is up to √2 ρ); PX4's attitude error
     (about 4° p99: a point at range r moves by up to 0.07 r); an estimate stream that stops
     (stale-state fail-safe).
(A3) Cloud: static, and every surface near the vehicle is in it. Not covered: the voxel
     memory's shift (a point moves up to the 0.1 m voxel diagonal, 0.17 m; a snapshot given
     ``CloudSnapshot.point_error_m`` grows every sample by it, but the daemon does not pass it
     on: covered, it leaves a 1.5 m corridor no room), surfaces between the lidar's rays (a
     thin pole), moving obstacles, what was never seen.
(A4) Command hold: a committed command stays in force at most ``commit_hold_s`` (0.2 s,
     above the measured 25-164 ms gaps between sent setpoints) after the link latency; the
     commit check holds each candidate that long. Not covered: a longer gap, up to PX4's
     COM_OF_LOSS_T (1 s), after which PX4's own failsafe acts.
(A5) Terminal set: the backup's end state is safe for ever. Covered only by h_b (speed ≤
     ``stop_speed_mps`` at T) and, under a hold, PX4's position loop converging to the point;
     no invariant set is certified (the next issue).
(A6) Discretisation: the sampled rollout is the model's flow. Covered by the samples' boxes
     and the validated error bound (Rollout schedule); a state outside the validated domain
     (faster than 5 m/s, tilted more than 0.35 rad) is not.

Under a hold under way, a command that does not approach the nearest point is sent as the
held point moving at it (position + feed-forward): PX4's velocity-estimate bias would
otherwise carry the vehicle on between holds (measured through processes). The model flies
it as a velocity; the tracking lag keeps the vehicle behind the plan, away from the point.

PX4's velocity integral (the px4-v1.16 loop). Every rollout starts from PX4's velocity-PID
integral: ``VehicleState.velocity_integral_mps2`` when it comes with a finite
``integral_bound_mps2`` (the daemon's ``integral_observer`` reconstructs it from PX4's
POSITION_TARGET_LOCAL_NED and dead-reckons it with the setpoints sent), else the steady prior
drag/mass x v (horizontal; 0 vertical). Its half-widths, horizontal b_xy and vertical b_z (the
state's per-axis ``integral_half_width_mps2``, else its bound on both; without an observed
interval ``integral_fallback_bound_mps2`` on both, by default PX4's anti-windup bounds g
tan(tilt max) + drag/mass |v| horizontally and g vertically, so the tube stays finite),
widen sample k's clearance by b_xy g_xy(t_k) + b_z g_z(t_k), g the peak position deviation
per m/s^2 of initial-integral error of the linearised loop per column (``integral_tube``; 0
for the cascade loops), added to the estimator tube in ``_filter_kernels._tightening``.

Cost: two rollouts (λ's backup and the commit plan; at most two more when the candidate
fails: ``v_b`` unless it is the blend, ``v_perf`` when zero fails too, the escape; and the
ranking's three when none passes, each kept command: zero's is λ's backup, judged again) of
~55 µs each for px4-v1.16 (114 steps), and ~66 box queries for a passing step: the commit
checks ask only "feasible or not" (``trajectory_barrier``'s floor_m), while λ's backup and the
ranking's plans are evaluated exactly; see ``companion.core._bench``. Give
the cloud a voxel index for the performance filter (``CloudSnapshot.from_points``) so its
direction search does not grow with density.

Fail-safes (DESIGN §3.9, §5; ages are ``now_s − stamp_s`` on the vehicle time base, and an
age exactly equal to its maximum still passes, ``max + ε`` fails; a stamp that far in the
future fails the same way): invalid state → zero velocity (INVALID_STATE); state older than
``state_max_age_s`` → zero velocity (STALE_STATE); no cloud → backup (NO_CLOUD); cloud
older than ``cloud_max_age_s`` → backup (STALE_CLOUD); a cloud older than
``cloud_stale_soft_s`` inflates both margins by ``(age − cloud_stale_soft_s) ·
stale_margin_rate_mps``; no command, or one older than ``command_timeout_s`` → v_des = 0
(NO_COMMAND); a non-finite command or one faster than ``absurd_speed_mps`` → v_des = 0
(INVALID_COMMAND); finite commands are clamped to ``max_speed_mps`` and
``max_yaw_rate_radps``. An empty cloud is a valid observation of free space. ``v_safe`` is
always finite.
"""

from __future__ import annotations

import math

import numpy as np

from companion.core import _filter_kernels as fk
from companion.core import _model_kernels as mk
from companion.core.bias_tube import bias_radii, velocity_bias_blocks
from companion.core.decision import (
    CloudSnapshot,
    Command,
    Decision,
    Reason,
    VehicleState,
)
from companion.core.filter_config import FilterConfig
from companion.core.integral_tube import anti_windup_bounds_mps2, integral_sensitivity_per_axis
from companion.core.observed_space import observed_column_m
from companion.core.params import ModelParams
from companion.core.performance_filter import BAND_TABLE_DV_MPS, band_table

__all__ = ["CloudSnapshot", "Command", "Decision", "Reason", "SafetyFilter", "VehicleState"]

# Distances beyond this are irrelevant to any margin: the queries stop looking there.
_UPPER_M = 1.0e3
# The escape's vertical room is looked for this far (m): more is never needed at push_max.
_OBSERVED_COLUMN_MAX_M = 20.0
# The rollout schedule (module doc, "Rollout schedule"): the backup's first FINE_BACKUP_S at
# dt_s (the attitude and thrust transient of a new setpoint), then coarse_dt_s.
FINE_BACKUP_S = 0.2
# The rollouts' error, counted in every sample's tightening (_filter_kernels._tightening):
# ROLLOUT_ERROR_PER_M x the path flown to the sample's box + ROLLOUT_CHORD x |dv| dt of its
# intervals, the 1 ms path's distance from the polyline through the samples, which the
# samples' boxes cover. Validated against the same plans integrated at 1 ms, 1200 random
# states, commands and plans of either preset (tests/core/test_rollout_schedule.py): RK4's
# own error is at most 7.4e-4 of the path (across the model's kinks, the tilt limit and
# anti-windup; the same with uniform 10 ms steps), a chord's at most ~|dv| dt / 8 (that of a
# constant acceleration), and the two terms below bound the sum with a factor 1.7 to spare
# (px4-v1.16 at its 80 ms coarse step: 0.57 of the bound, 0.57 at 50 ms too; paper at 50 ms:
# 0.49, at 80 ms 0.96, hence its 50 ms; a 0.1 s fine backup part reaches 1.12: too short).
# Both vanish at rest: a vehicle that stands still keeps its exact h.
ROLLOUT_ERROR_PER_M = 1e-3
ROLLOUT_CHORD = 0.25
# |v_safe - v_perf| above this reports BLENDED rather than PASS / PERF_LIMITED.
_BLEND_REPORT_MPS = 1e-3
_PITCH_LIMIT_RAD = 0.5 * math.pi - 1e-3
# Beyond these a state is not a flying multicopter (and the model's arithmetic would overflow).
_MAX_ABS_RATE_RADPS = 100.0
_MAX_ABS_MOTOR_RADPS = 1.0e5
_MAX_ABS_YAW_RAD = 1.0e6
_COMMIT_NAMES = ("candidate", "v_b", "zero", "escape")
# Decision.least_unsafe_by for the kernel's RANK_* codes (index = code).
_RANK_NAMES = ("", "entry", "h_min", "approach", "order", "only")


def _steps(duration_s: float, dt_s: float) -> int:
    return int(math.ceil(duration_s / dt_s - 1e-9))


def _per_sample(table: np.ndarray, fine_index: np.ndarray) -> np.ndarray:
    """A fine-grid table at the samples f_k: the peak over the fine steps closer to f_k than
    to its neighbours (the sampling term covers the path between samples; its tube must
    too). Plans end at the last sample but one (the workspace's spare row repeats it)."""
    used = fine_index[:-1]
    out = np.empty(len(fine_index))
    for k, f in enumerate(used):
        lo = f - (f - used[k - 1]) // 2 if k > 0 else f
        hi = f + -(-(used[k + 1] - f) // 2) if k + 1 < len(used) else f
        out[k] = np.max(table[lo : hi + 1])
    out[-1] = out[-2]
    return out


class SafetyFilter:
    """Backup-flow safety filter for one airframe model and one configuration.

    Stateful only in what it last sent (the command still in flight during the link latency);
    everything else is a pure function of the step's arguments. Not thread-safe.
    ``exact_h``: evaluate the commit checks' h_T^Ω exactly (``Decision.h_commit_m``) instead
    of "feasible or not"; slower, the same decisions (for diagnostics and tests).
    """

    def __init__(
        self, config: FilterConfig, model_params: ModelParams, *, exact_h: bool = False
    ) -> None:
        if not isinstance(config, FilterConfig):
            raise ValueError(f"config must be a FilterConfig, got {type(config).__name__}")
        if not isinstance(model_params, ModelParams):
            raise ValueError(
                f"model_params must be a ModelParams, got {type(model_params).__name__}"
            )
        self.config = config.validate()
        self.model_params = model_params.validate()
        self._p = np.ascontiguousarray(model_params.as_array())
        self._p.setflags(write=False)
        self.vehicle_radius_m = float(model_params.airframe.vehicle_radius_m)
        self.horizon_s = config.resolved_horizon_s(model_params)
        self.dt_s = config.dt_s
        self.latency_steps = _steps(config.link_latency_s, self.dt_s)
        # A committed candidate must stay safe as long as it can stay in force at PX4.
        self.period_steps = max(1, _steps(config.command_period_s, self.dt_s))
        hold_s = max(config.command_period_s, config.commit_hold_s)
        self.commit_steps = max(1, _steps(hold_s, self.dt_s))
        # The rollout schedule (module doc): dt_s through the commands and the backup's
        # first FINE_BACKUP_S, then coarse_dt_s (a multiple of dt_s) to T after the commit.
        n_uniform = max(1, int(round(self.horizon_s / self.dt_s)))
        coarse_dt_s = config.resolved_coarse_dt_s(model_params)
        self.coarse_steps = max(1, int(round(coarse_dt_s / self.dt_s)))
        self.coarse_dt_s = self.coarse_steps * self.dt_s
        fine_backup = min(n_uniform, _steps(FINE_BACKUP_S, self.dt_s))
        n_coarse = -(-(n_uniform - fine_backup) // self.coarse_steps)  # ceil
        self.n_backup = fine_backup + n_coarse
        self.fine_steps = self.latency_steps + self.commit_steps + fine_backup
        self.holds_position = model_params.backup == "position_hold"
        self._px4_loop = model_params.loop == "px4"
        # Steady-state prior of the velocity integral when it is not observed: at constant
        # speed it carries the linear drag, c/m v (horizontal; PX4's integral has no drag
        # feed-forward to share it with).
        self._drag_per_mass = model_params.airframe.drag_coeff_kgps / model_params.airframe.mass_kg
        rows = self.latency_steps + self.commit_steps + self.n_backup + 2
        self._ws = fk.make_workspace(rows, config.max_neighbours, config.max_directions)
        # Sample k sits at fine grid index f_k (t_k = f_k dt_s).
        k = np.arange(rows)
        fine_index = np.where(
            k <= self.fine_steps, k, self.fine_steps + (k - self.fine_steps) * self.coarse_steps
        )
        self.sample_times_s = fine_index * self.dt_s
        self.sample_times_s.setflags(write=False)
        cfg = self.config
        # filter_core's packed configuration (the margins are replaced per step when the
        # cloud is stale: step)
        self._step_config = fk.StepConfig(
            p=self._p,
            dt_s=float(self.dt_s),
            lat_steps=int(self.latency_steps),
            per_steps=int(self.commit_steps),
            n_backup=int(self.n_backup),
            radius_m=self.vehicle_radius_m,
            hard_m=float(cfg.hard_margin_m),
            soft_m=float(cfg.soft_margin_m),
            band_m=float(cfg.band_m),
            band_table=band_table(cfg, self.model_params),
            band_dv=float(BAND_TABLE_DV_MPS),
            approach_tol=float(cfg.approach_tolerance_mps),
            approach_rate=float(cfg.approach_rate_per_s),
            push_gain=float(cfg.push_gain_per_s),
            push_max=float(cfg.push_max_mps),
            max_dirs=int(cfg.max_directions),
            cover_slack_m=float(cfg.cover_slack_m),
            cover_tilt=float(cfg.cover_tilt),
            stop_speed_mps=float(cfg.stop_speed_mps),
            hb_time_s=float(cfg.stop_barrier_time_s),
            tail_box_m=float(cfg.tail_box_m),
            upper_m=_UPPER_M,
            directional=bool(cfg.directional_blend),
            graded=bool(cfg.graded_commit),
            decay=math.exp(-cfg.barrier_decay_rate_per_s * cfg.commit_hold_s),
        )
        self._prev_cmd = np.zeros(4)
        self._v_des = np.zeros(3)
        self._x = np.zeros(mk.MODEL_DIM)
        # The hold under way (position-hold backups): [x, y, z, 1] while the last sent
        # setpoint was a hold of that point, [.., 0] otherwise.
        self._anchor = self._ws.anchor
        self.estimate_error = config.resolved_estimate_error(model_params)
        tube = self._ws.tube
        tube[fk.TUBE_RHO0] = self.estimate_error.position_error_m
        tube[fk.TUBE_RHO_RATE] = self.estimate_error.position_drift_mps
        tube[fk.TUBE_RHO_MAX] = self.estimate_error.position_error_max_m
        tube[fk.TUBE_BETA] = self.estimate_error.velocity_bias_mps
        tube[fk.TUBE_WINDOW] = self.estimate_error.window_s
        # Each point's own age (FilterConfig.estimate_cover_point_age; module doc, A2).
        self._cover_point_age = bool(config.estimate_cover_point_age)
        self._escape_within_observed = bool(config.escape_within_observed)
        self._age_growth = self.estimate_error.age_growth()
        if self._cover_point_age:
            e = self.estimate_error
            tube[fk.TUBE_RHO_RATE_Z] = e.position_drift_z_mps
            tube[fk.TUBE_RHO_MAX_Z] = e.position_error_z_max_m
        # The integral tube: g_xy(t_k), g_z(t_k) per sample, over every plan's
        # velocity-controlled steps (per column: integral_tube.integral_sensitivity_per_axis).
        # On the fine grid, then per sample the peak over the times it stands for.
        switch = self.latency_steps + self.commit_steps
        n_fine = int(fine_index[-1])
        g_xy, g_z = integral_sensitivity_per_axis(model_params, self.dt_s, n_fine, switch)
        tube[fk.TUBE_INT_G : fk.TUBE_INT_G + rows] = _per_sample(g_xy, fine_index)
        gz_at = int(tube[fk.TUBE_INT_GZ_AT])
        tube[gz_at : gz_at + rows] = _per_sample(g_z, fine_index)
        # The bias tube's cylinder, velocity-controlled and held (bias_tube.bias_radii).
        blocks_vel, blocks_hold = velocity_bias_blocks(model_params, self.dt_s, n_fine, switch)
        e = self.estimate_error
        r_h_vel, r_v_vel = bias_radii(blocks_vel, e.velocity_bias_mps, e.velocity_bias_z_mps)
        r_h_hold, r_v_hold = bias_radii(blocks_hold, e.velocity_bias_mps, e.velocity_bias_z_mps)
        bias_at = int(tube[fk.TUBE_BIAS_AT])
        for i, table in enumerate((r_h_vel, r_h_hold, r_v_vel, r_v_hold)):
            tube[bias_at + i * rows : bias_at + (i + 1) * rows] = _per_sample(table, fine_index)
        tube[fk.TUBE_K_FINE] = self.fine_steps
        tube[fk.TUBE_DT_COARSE] = self.coarse_dt_s
        t_at = int(tube[fk.TUBE_T_AT])
        tube[t_at : t_at + rows] = self.sample_times_s
        tube[fk.TUBE_ROLLOUT] = ROLLOUT_ERROR_PER_M
        tube[fk.TUBE_CHORD] = ROLLOUT_CHORD
        # The commit checks ask "feasible or not" (a passing plan's h_commit is reported as
        # the check's threshold); exact_h evaluates them exactly, at the cost of the queries
        # that find a passing plan's minimum. The decisions are the same.
        self.exact_h = bool(exact_h)
        tube[fk.TUBE_COMMIT_FLOOR] = math.inf if self.exact_h else 0.0
        # Without an observed interval: the configured half-width around the steady prior
        # on every axis, else PX4's anti-windup bounds (|I| <= g tan(tilt) horizontally, g
        # vertically), horizontally plus the prior itself (drag/mass |v|, added in step).
        fallback = config.integral_fallback_bound_mps2
        self._integral_fallback_mps2 = (
            anti_windup_bounds_mps2(model_params)
            if fallback is None
            else (float(fallback), float(fallback))
        )
        self._fallback_adds_prior = fallback is None
        self._last_position = None  # the last valid state's position (fail-safe holds)
        self.last_queries = 0

    # ------------------------------------------------------------------ lifecycle

    def reset(self) -> None:
        """Forget the in-flight command (assume the backup is what the vehicle flies)."""
        self._prev_cmd[:] = 0.0
        self._anchor[:] = 0.0
        self._last_position = None

    def note_sent(self, command: object, hold_position_m: object | None = None) -> None:
        """Tell the filter what was actually sent when it was not the decision's setpoint
        (e.g. the daemon sent the backup after a missed deadline): the velocity command (4,)
        [vx, vy, vz, yaw], or a hold of ``hold_position_m`` (3,)."""
        c = np.asarray(command, dtype=np.float64).reshape(-1)
        if c.shape != (4,) or not np.all(np.isfinite(c)):
            raise ValueError(f"command must be a finite (4,) array, got {command!r}")
        self._prev_cmd[:] = c
        self._anchor[:] = 0.0
        if hold_position_m is not None:
            hp = np.asarray(hold_position_m, dtype=np.float64).reshape(-1)
            if hp.shape != (3,) or not np.all(np.isfinite(hp)):
                raise ValueError(f"hold_position_m must be finite (3,), got {hold_position_m!r}")
            self._anchor[0:3] = hp
            self._anchor[3] = 1.0

    def backup_decision(
        self, now_s: float, reason: Reason, v_des: object = (0.0, 0.0, 0.0), yaw_des: float = 0.0
    ) -> Decision:
        """The fail-safe stop for ``reason``, recorded as sent: for a position-hold backup a
        hold of the hold under way, else of the last valid state's position; zero velocity if
        neither exists (or for a zero-velocity backup)."""
        return self._failsafe(float(now_s), reason, np.asarray(v_des, dtype=float), yaw_des)

    def warm_up(self) -> None:
        """Compile (or load from cache) every kernel on a tiny cloud, then reset."""
        from companion.core.model import PredictionModel
        from companion.core.spatial_index import PointIndex

        ys, zs = np.meshgrid(np.linspace(-1.0, 1.0, 9), np.linspace(-1.0, 1.0, 9))
        wall = np.stack([np.full(ys.size, 1.2), ys.ravel(), zs.ravel()], axis=1)
        cloud = CloudSnapshot(0.0, PointIndex.build(wall))
        x = PredictionModel(self.model_params).hover_state(np.zeros(3))
        for speed in (0.0, 1.0, 5.0):
            x[3] = speed
            self.step(VehicleState(0.0, x), cloud, Command(0.0, (speed, 0.0, 0.0)), 0.0)
        self.reset()

    # ------------------------------------------------------------------ the step

    def step(
        self,
        state: VehicleState | None,
        cloud: CloudSnapshot | None,
        command: Command | None,
        now_s: float,
    ) -> Decision:
        """Filter ``command`` for ``state`` against ``cloud`` at time ``now_s``; see module doc.

        Raises ValueError only for a non-finite ``now_s`` (a caller bug); every bad input
        otherwise yields a safe Decision that names the reason.
        """
        now = float(now_s)
        if not math.isfinite(now):
            raise ValueError(f"now_s must be finite, got {now_s!r}")
        cfg = self.config

        # The command first, so that fail-safe decisions still record what was asked.
        v_des, yaw_des, cmd_reason, clamped = self._command(command, now)

        # State.
        if state is None or not self._state_ok(state):
            return self._failsafe(now, Reason.INVALID_STATE, v_des, yaw_des)
        age = now - state.stamp_s
        if not (-cfg.state_max_age_s <= age <= cfg.state_max_age_s):
            return self._failsafe(now, Reason.STALE_STATE, v_des, yaw_des)

        self._last_position = state.x[0:3].copy()

        # Cloud.
        if cloud is None:
            return self._failsafe(now, Reason.NO_CLOUD, v_des, yaw_des)
        tree = getattr(cloud.index, "tree", None)
        c_age = now - cloud.stamp_s
        if not isinstance(tree, tuple) or not math.isfinite(c_age):
            return self._failsafe(now, Reason.NO_CLOUD, v_des, yaw_des)
        if not (-cfg.cloud_max_age_s <= c_age <= cfg.cloud_max_age_s):
            return self._failsafe(now, Reason.STALE_CLOUD, v_des, yaw_des)
        if self._cover_point_age:
            tree = self._tree_with_ages(cloud.index, tree)
        ptree = getattr(cloud.perf_index, "tree", None)
        if not isinstance(ptree, tuple):
            ptree = tree
        inflation = 0.0
        if abs(c_age) > cfg.cloud_stale_soft_s:
            inflation = (abs(c_age) - cfg.cloud_stale_soft_s) * cfg.stale_margin_rate_mps

        # The fused kernel.
        ws = self._ws
        ws.tube[fk.TUBE_AGE] = abs(c_age)
        ws.tube[fk.TUBE_POINT] = cloud.point_error_m
        up = math.inf
        if self._escape_within_observed and cloud.views is not None:
            up = observed_column_m(
                state.x[0:3], cloud.views, self.vehicle_radius_m, _OBSERVED_COLUMN_MAX_M
            )[0]
        ws.tube[fk.TUBE_OBSERVED_UP] = up
        out = ws.out
        x = self._x
        x[0:16] = state.x
        # PX4's velocity integral: observed (with a finite interval), or its steady-state
        # prior (see __init__); its half-width goes into the tube (module doc).
        bound = state.integral_bound_mps2
        observed = state.velocity_integral_mps2 is not None and 0.0 <= bound < math.inf
        tube = ws.tube
        if observed and self._px4_loop:
            x[16:19] = state.velocity_integral_mps2
            b_xy = b_z = bound
            hw = state.integral_half_width_mps2
            if hw is not None:  # per axis, each within the bound (NaN or worse: the bound)
                ok = np.isfinite(hw) & (hw >= 0.0)
                hw = np.where(ok, np.minimum(hw, bound), bound)
                b_xy, b_z = max(float(hw[0]), float(hw[1])), float(hw[2])
            tube[fk.TUBE_INT_BOUND] = b_xy
            tube[fk.TUBE_INT_BOUND_Z] = b_z
        elif self._px4_loop:
            x[16] = self._drag_per_mass * state.x[3]
            x[17] = self._drag_per_mass * state.x[4]
            x[18] = 0.0
            b_xy, b_z = self._integral_fallback_mps2
            if self._fallback_adds_prior:
                b_xy += max(abs(x[16]), abs(x[17]))
            tube[fk.TUBE_INT_BOUND] = b_xy
            tube[fk.TUBE_INT_BOUND_Z] = b_z
        else:
            x[16:19] = 0.0
            tube[fk.TUBE_INT_BOUND] = 0.0
            tube[fk.TUBE_INT_BOUND_Z] = 0.0
        x[19:22] = state.x[3:6]  # the derivative filter at rest
        self._v_des[:] = v_des
        step_config = self._step_config
        if inflation != 0.0:
            step_config = step_config._replace(
                hard_m=cfg.hard_margin_m + inflation, soft_m=cfg.soft_margin_m + inflation
            )
        fk.filter_core(x, self._v_des, yaw_des, self._prev_cmd, tree, ptree, step_config, ws)
        self.last_queries = int(out[fk.O_QUERIES])
        v_safe = out[fk.O_V_SAFE : fk.O_V_SAFE + 3].copy()
        yaw_safe = float(out[fk.O_YAW_SAFE])
        commit = int(out[fk.O_COMMIT])
        ranked_by = _RANK_NAMES[int(out[fk.O_LEAST_UNSAFE])]
        least_unsafe = ranked_by != ""
        recovering = bool(out[fk.O_RECOVERING] > 0.0)
        if not all(math.isfinite(c) for c in (*v_safe.tolist(), yaw_safe)):
            # Cannot happen for a validated state; never let it out.
            v_safe[:] = 0.0
            yaw_safe = 0.0
            commit = 2
        v_perf = out[fk.O_V_PERF : fk.O_V_PERF + 3].copy()
        lam = float(out[fk.O_LAMBDA])
        lam_max = float(out[fk.O_LAMBDA_MAX])
        reason = self._reason(commit, least_unsafe, lam_max, v_safe, v_perf, v_des, cmd_reason)
        self._prev_cmd[0:3] = v_safe
        self._prev_cmd[3] = yaw_safe
        i_now = int(out[fk.O_I_NOW])
        hold = None
        if self.holds_position and commit == fk.C_ZERO:
            hold = out[fk.O_ANCHOR : fk.O_ANCHOR + 3].copy()
        elif self.holds_position and self._anchor[3] > 0.5 and reason is not Reason.PASS:
            # While a hold is under way, an intervening command that does not approach the
            # nearest point (v_b's push-out, a slide, a retreat) moves the held point at its
            # velocity (sent as position + that feed-forward) instead of ending the hold: a
            # bare velocity setpoint lets PX4's velocity-estimate bias (up to 1 m/s) carry the
            # vehicle on, and the next hold would begin where that left it, while the
            # position loop on PX4's GPS-anchored estimate removes the bias (measured through
            # processes: 0.16-0.2 m/s of creep into a wall's hard margin while holds and
            # push-outs alternated). The model flies the command as a velocity: the moving
            # hold's tracking lag then keeps the vehicle behind the plan, i.e. farther from
            # the point. An approaching command ends the hold (its plan is checked with the
            # bias in the tube).
            towards = 0.0 if i_now < 0 else float(v_safe @ (tree[0][i_now] - x[0:3]))
            if towards <= 0.0:
                hold = self._anchor[0:3] + v_safe * cfg.command_period_s
        if hold is not None:
            self._anchor[0:3] = hold
            self._anchor[3] = 1.0
        else:
            self._anchor[3] = 0.0
        nearest = None if i_now < 0 else tree[0][i_now].copy()
        d_now = float(out[fk.O_D_NOW]) if i_now >= 0 else math.inf
        return Decision(
            now_s=now,
            v_des=_ro(v_des),
            yaw_rate_des=yaw_des,
            v_perf=_ro(v_perf),
            v_b=_ro(out[fk.O_V_B : fk.O_V_B + 3].copy()),
            v_safe=_ro(v_safe),
            yaw_rate_safe=yaw_safe,
            lambda_=lam,
            h_now_m=float(out[fk.O_H_NOW]) if i_now >= 0 else math.inf,
            h_T_m=float(out[fk.O_H_T]),
            h_b=float(out[fk.O_H_B]),
            h_commit_m=float(out[fk.O_H_COMMIT]),
            nearest_point=None if nearest is None else _ro(nearest),
            nearest_distance_m=d_now,
            reason=reason,
            commit=_COMMIT_NAMES[commit],
            least_unsafe=least_unsafe,
            least_unsafe_by=ranked_by,
            t_entry_s=float(out[fk.O_T_ENTRY]),
            recovering=recovering,
            margin_inflation_m=inflation,
            command_clamped=clamped,
            hold_position_m=None if hold is None else _ro(hold),
        )

    # ------------------------------------------------------------------ helpers

    def _command(self, command: Command | None, now: float):
        """(v_des, yaw_des, reason or None, clamped) after time-out, validation and clamping."""
        cfg = self.config
        zero = np.zeros(3)
        if command is None:
            return zero, 0.0, Reason.NO_COMMAND, False
        age = now - command.stamp_s
        if not (-cfg.command_timeout_s <= age <= cfg.command_timeout_s):
            return zero, 0.0, Reason.NO_COMMAND, False
        # (scalar checks: numpy's reductions cost more than the rest of the step's Python)
        vx, vy, vz = (float(c) for c in command.v_des)
        yaw = float(command.yaw_rate)
        if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(vz)):
            return zero, 0.0, Reason.INVALID_COMMAND, False
        if not math.isfinite(yaw):
            return zero, 0.0, Reason.INVALID_COMMAND, False
        v = np.array((vx, vy, vz))
        speed = math.hypot(vx, vy, vz)  # no overflow
        if speed > cfg.absurd_speed_mps:
            return zero, 0.0, Reason.INVALID_COMMAND, False
        clamped = False
        if speed > cfg.max_speed_mps:
            v *= cfg.max_speed_mps / speed
            clamped = True
        if abs(yaw) > cfg.max_yaw_rate_radps:
            yaw = math.copysign(cfg.max_yaw_rate_radps, yaw)
            clamped = True
        return v, yaw, None, clamped

    def _tree_with_ages(self, index: object, tree: tuple) -> tuple:
        """``tree`` grown by its points' ages (``PointIndex.grown_tree``); an index without
        ages is as old as its stamp."""
        grown = getattr(index, "grown_tree", None)
        return tree if grown is None else grown(self._age_growth)

    def prepare_cloud(self, cloud: CloudSnapshot | None) -> None:
        """Do a new cloud's O(M) preparation now, outside the control loop: the tree grown by
        its points' ages (``estimate_cover_point_age``). Optional: :meth:`step` does it
        itself for a cloud it has not seen. Pure (time-free); safe from another thread."""
        if cloud is not None and self._cover_point_age:
            self._tree_with_ages(cloud.index, getattr(cloud.index, "tree", ()))

    def _state_ok(self, state: VehicleState) -> bool:
        cfg = self.config
        if not math.isfinite(state.stamp_s):
            return False
        return bool(
            fk.state_is_sane(
                state.x, cfg.max_abs_position_m, cfg.max_abs_velocity_mps, _MAX_ABS_RATE_RADPS,
                _MAX_ABS_MOTOR_RADPS, _MAX_ABS_YAW_RAD, math.pi, _PITCH_LIMIT_RAD,
            )
        )  # fmt: skip

    def _failsafe(self, now: float, reason: Reason, v_des: np.ndarray, yaw: float) -> Decision:
        self._prev_cmd[:] = 0.0
        hold = None
        if self.holds_position:
            if self._anchor[3] > 0.5:
                hold = self._anchor[0:3].copy()
            elif self._last_position is not None:
                hold = self._last_position.copy()
        if hold is not None:
            self._anchor[0:3] = hold
            self._anchor[3] = 1.0
        return Decision.backup(now, reason, v_des, yaw, hold_position_m=hold)

    @staticmethod
    def _reason(commit, least_unsafe, lam, v_safe, v_perf, v_des, cmd_reason) -> Reason:
        if cmd_reason is Reason.INVALID_COMMAND:
            return cmd_reason
        if commit == 2:
            return Reason.BACKUP_COMMIT_ZERO
        if commit in (1, 3) or least_unsafe:
            return Reason.BACKUP_COMMIT
        if lam <= 0.0:
            return Reason.BACKUP_BARRIER
        if cmd_reason is not None:
            return cmd_reason
        if _max_abs_diff(v_safe, v_perf) > _BLEND_REPORT_MPS:
            return Reason.BLENDED
        if _max_abs_diff(v_perf, v_des) > 1e-9:
            return Reason.PERF_LIMITED
        return Reason.PASS


def _max_abs_diff(a: np.ndarray, b: np.ndarray) -> float:
    return max(abs(float(a[0] - b[0])), abs(float(a[1] - b[1])), abs(float(a[2] - b[2])))


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    a.setflags(write=False)
    return a
