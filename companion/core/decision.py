"""Inputs and output of one safety-filter step: VehicleState, Command, CloudSnapshot, Decision.

All vectors are in the core world frame (z-up: x north, y west, z up), SI units. Stamps and
``now_s`` are seconds on the vehicle's time base (DESIGN §3.9); the core never reads a clock.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

STATE_DIM = 16  # mirrors companion.core._model_kernels.STATE_DIM (kept import-free here)


class Reason(enum.Enum):
    """Why the filter sent what it sent. One per decision; the most severe one wins."""

    PASS = "pass"  # v_safe == v_des
    PERF_LIMITED = "perf_limited"  # performance filter removed approach speed / pushed out
    BLENDED = "blended"  # λ < 1: blended towards v_b (eq. 22)
    # h_T^Ω <= 0: λ = 0, v_safe = v_b (v_perf when recovering, or when only its plan passed:
    # the escape; see safety_filter)
    BACKUP_BARRIER = "backup_barrier"
    # Holding v_safe for the commit hold failed: sent v_b (or, with Decision.least_unsafe,
    # the non-zero plan that ranked first).
    BACKUP_COMMIT = "backup_commit"
    # v_b failed the commit check too: sent zero (with least_unsafe: zero ranked first)
    BACKUP_COMMIT_ZERO = "backup_commit_zero"
    NO_COMMAND = "no_command"  # no (fresh) command: v_des = 0
    INVALID_COMMAND = "invalid_command"  # NaN/inf/absurd command: v_des = 0
    NO_CLOUD = "no_cloud"  # no cloud yet: backup (zero velocity)
    STALE_CLOUD = "stale_cloud"  # cloud older than its max age: backup
    STALE_STATE = "stale_state"  # state too old: zero velocity
    INVALID_STATE = "invalid_state"  # NaN/inf/absurd state: zero velocity
    DEADLINE_MISSED = "deadline_missed"  # the step did not finish in time (daemon): backup


#: Reasons where the filter did not run at all and zero velocity (the backup) was sent.
FAILSAFE_REASONS = frozenset(
    {
        Reason.NO_CLOUD,
        Reason.STALE_CLOUD,
        Reason.STALE_STATE,
        Reason.INVALID_STATE,
        Reason.DEADLINE_MISSED,
    }
)


def _vec3(value: object, name: str) -> np.ndarray:
    a = np.array(value, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {np.shape(value)}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class VehicleState:
    """The estimated vehicle state: ``x`` is the 16-element core state at ``stamp_s``.

    ``velocity_integral_mps2`` (3,), core frame (z-up), is the autopilot's velocity-loop
    integral as reconstructed from its POSITION_TARGET_LOCAL_NED stream (PX4 streams its
    acceleration setpoint), and ``integral_bound_mps2`` the half-width of the interval that
    contains the true integral per axis (inf: unknown, the model's prior applies; 0: exact).
    None means "not observed" (the bound is then inf). ``integral_half_width_mps2`` (3,),
    optional, gives the half-width per core axis (each at most ``integral_bound_mps2``): the
    filter's integral tube then uses the horizontal and vertical ones separately.

    Non-finite values are accepted here on purpose: the filter answers them with
    ``INVALID_STATE`` instead of raising, so a bad estimate can never crash the loop.
    """

    stamp_s: float
    x: np.ndarray
    velocity_integral_mps2: np.ndarray | None = None
    integral_bound_mps2: float = math.inf
    integral_half_width_mps2: np.ndarray | None = None

    def __post_init__(self) -> None:
        a = np.array(self.x, dtype=np.float64).reshape(-1)
        if a.shape != (STATE_DIM,):
            raise ValueError(f"x must have shape ({STATE_DIM},), got {np.shape(self.x)}")
        a.setflags(write=False)
        object.__setattr__(self, "x", a)
        object.__setattr__(self, "stamp_s", float(self.stamp_s))
        for name in ("velocity_integral_mps2", "integral_half_width_mps2"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _vec3(getattr(self, name), name))
        if self.velocity_integral_mps2 is None:
            object.__setattr__(self, "integral_bound_mps2", math.inf)
        object.__setattr__(self, "integral_bound_mps2", float(self.integral_bound_mps2))

    @classmethod
    def from_kinematics(
        cls,
        stamp_s: float,
        position_m: object,
        velocity_mps: object,
        euler_rad: object = (0.0, 0.0, 0.0),
        body_rates_radps: object = (0.0, 0.0, 0.0),
        *,
        model_params: object | None = None,
        motor_speeds_radps: object | None = None,
    ) -> VehicleState:
        """Build the 16-state from what an estimator reports (motor speeds at hover if unknown).

        ``model_params`` (a ``ModelParams``; default preset if None) sets the hover speed.
        """
        from companion.core import params as _params
        from companion.core.model import PredictionModel

        mp = (
            model_params if model_params is not None else _params.get_preset(_params.DEFAULT_PRESET)
        )
        x = PredictionModel(mp).state_from_kinematics(
            position_m, velocity_mps, euler_rad, body_rates_radps, motor_speeds_radps
        )
        return cls(stamp_s, x)

    @property
    def position_m(self) -> np.ndarray:
        return self.x[0:3]

    @property
    def velocity_mps(self) -> np.ndarray:
        return self.x[3:6]


@dataclass(frozen=True)
class Command:
    """A desired velocity (world frame, m/s) and yaw rate (rad/s) received at ``stamp_s``.

    Non-finite values are accepted (the filter answers ``INVALID_COMMAND``).
    """

    stamp_s: float
    v_des: np.ndarray
    yaw_rate: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "v_des", _vec3(self.v_des, "v_des"))
        object.__setattr__(self, "stamp_s", float(self.stamp_s))
        object.__setattr__(self, "yaw_rate", float(self.yaw_rate))


@dataclass(frozen=True)
class CloudSnapshot:
    """An indexed point cloud (``companion.core.spatial_index.PointIndex``) and its stamp.

    ``perf_index``, optional: a voxel-downsampled index of the same cloud for the
    performance filter's obstacle directions, so their cost is bounded by the surface area
    near the vehicle instead of the cloud's density (build it with :meth:`from_points` when
    the cloud arrives, not in the filter step). The safety barrier always uses ``index``.
    An empty index is a valid cloud in which nothing was seen; "no cloud yet" is ``None``.

    ``point_error_m``: how far an indexed point may lie from the surface point it stands for
    (m), e.g. a voxel memory's diagonal (``CloudMemory.point_error_m``); the barrier grows
    every predicted sample by it. 0: the points are the surface samples themselves.

    ``index.ages_s`` (optional, ``PointIndex.build(..., ages_s=)``): how much older than
    ``stamp_s`` each point is (a memory's out-of-view points, ``CloudMemory
    .snapshot_with_ages``); with ``FilterConfig.estimate_cover_point_age`` the estimator tube
    grows by it, point by point.

    ``views`` (optional, ``CloudMemory.observed_views``): the remembered scans' fields of
    view; with them the escape moves vertically only within observed space
    (``companion.core.observed_space``). None: every direction counts as observed.
    """

    stamp_s: float
    index: object
    perf_index: object | None = None
    point_error_m: float = 0.0
    views: object | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_s", float(self.stamp_s))
        e = float(self.point_error_m)
        if not (math.isfinite(e) and 0.0 <= e <= 10.0):
            raise ValueError(f"point_error_m = {self.point_error_m!r}: accepted 0 .. 10 m")
        object.__setattr__(self, "point_error_m", e)

    @classmethod
    def from_points(
        cls,
        stamp_s: float,
        points: object,
        *,
        perf_voxel_m: float | None = 0.1,
        point_error_m: float = 0.0,
        views: object | None = None,
        **build: object,
    ) -> CloudSnapshot:
        """Index ``points`` (``PointIndex.build(points, **build)``) and, if ``perf_voxel_m``,
        a coarse copy for the performance filter."""
        from companion.core.spatial_index import PointIndex

        index = PointIndex.build(points, **build)  # type: ignore[arg-type]
        perf = None
        if perf_voxel_m is not None:
            perf = PointIndex.build(index.points, voxel_m=perf_voxel_m)
        return cls(stamp_s, index, perf, point_error_m, views)


_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)


@dataclass(frozen=True, eq=False)
class Decision:
    """What one filter step decided, and why (DESIGN §1 "decision record").

    Attributes:
        now_s: the step's time (vehicle time base).
        v_des, yaw_rate_des: the command the filter worked on (after time-out / clamping).
        v_perf: the performance filter's output for v_des (DESIGN §3.6).
        v_b: the blend target, the performance filter's answer to a zero command.
        v_safe, yaw_rate_safe: what is sent to the autopilot. Always finite.
        lambda_: blend factor of the blend sent, in [0, 1]: eq. (23)'s, or the graded
            commit's smaller one (safety_filter, step 4); 0 when no blend is sent (v_b,
            zero, the escape, v_perf at λ = 0, the fail-safes).
        h_now_m: h at the current position, nearest distance − (radius + hard margin).
            With ``estimate_cover_point_age``, each point's distance less its own growth
            (a point the memory kept out of view: its age's share of the estimator tube).
        h_T_m: h_T^Ω of the backup from the current state (eq. 9); -inf if not evaluated.
        h_b: the end-set term h_b at T, metres (see safety_filter).
        h_commit_m: h_T^Ω of the committed command's rollout (hold, then backup), as its
            commit check found it: the check asks only "feasible or not", i.e. whether every
            sample is at or above its threshold (0; h(x0)'s sample-0 bound less 0.1 mm when
            recovering). A pass reports the threshold, a failure (the least unsafe) the
            first value found below it, not below the minimum. Zero's is h_T_m, exact.
            ``SafetyFilter(exact_h=True)`` evaluates every check exactly.
        nearest_point: the nearest cloud point to the vehicle (3,), or None.
        nearest_distance_m: distance from the body centre to it (inf if none; less its
            own growth, as h_now_m).
        reason: the most severe :class:`Reason`.
        commit: which command passed the discrete-time commit check: "candidate", "v_b",
            "zero", "escape", or "none" (fail-safe, filter not run). "candidate" is the
            blend, or v_perf itself (yaw rate 0) when recovering or in the escape (blend, v_b
            and zero failed, v_perf's plan passed). "escape": push_max straight away from
            the nearest point through the performance filter (everything else failed, its
            plan passed, or it ranked first). With least_unsafe, the one sent.
        least_unsafe: no plan passed the commit check (nor, when recovering, the recovery
            rule); commit names the one sent, ranked first of v_perf ("candidate"), v_b,
            zero and the escape by what each does when kept (see safety_filter, step 4): the
            one that enters the hard margin (tightened h < -1 mm) at the latest sample, never
            being latest; on the same sample the highest minimum of h (by > 1 mm); then the
            command approaching the nearest point slowest (by > 1 mm/s, so a command away
            beats zero); a complete tie keeps "zero", then "v_b", then "candidate". h_commit_m
            is its commit plan's
            h_T^Ω. This holds at h(x0) >= 0 too (outside the margin but unable to stop in
            time: no plan passes).
        least_unsafe_by: with least_unsafe, the deepest criterion needed to separate the sent
            command from every other ranked one: "entry", "h_min", "approach", "order" (a
            complete tie) or "only" (v_b and v_perf were zero); "" otherwise.
        t_entry_s: with least_unsafe, the time from now at which the sent command, kept,
            first enters the hard margin (inf: not within the horizon; inf without
            least_unsafe).
        recovering: h(x0) < 0 (already inside the hard margin): plans were judged by the
            recovery rule (no sample below h(x0), stops at the end; see safety_filter), in
            the order v_perf ("candidate"), v_b, zero; least_unsafe if none passed it.
        margin_inflation_m: extra margin applied for a stale-ish cloud.
        command_clamped: the command's speed or yaw rate was clamped.
        hold_position_m: (3,) core frame, or None. When set, the setpoint to send is a hold
            of this point (a position setpoint, v_safe its velocity feed-forward, zero): the
            backup of a model whose backup is "position_hold" (PX4 does not stop on a
            zero-velocity setpoint; see params.PX4_V116).
    """

    now_s: float
    v_des: np.ndarray
    yaw_rate_des: float
    v_perf: np.ndarray
    v_b: np.ndarray
    v_safe: np.ndarray
    yaw_rate_safe: float
    lambda_: float
    h_now_m: float
    h_T_m: float
    h_b: float
    h_commit_m: float
    nearest_point: np.ndarray | None
    nearest_distance_m: float
    reason: Reason
    commit: str = "none"
    margin_inflation_m: float = 0.0
    command_clamped: bool = False
    least_unsafe: bool = False
    least_unsafe_by: str = ""
    t_entry_s: float = math.inf
    recovering: bool = False
    hold_position_m: np.ndarray | None = None

    @property
    def intervening(self) -> bool:
        """True when what is sent differs from what was asked (or the filter did not run)."""
        if self.reason is Reason.PASS:
            return False
        if self.reason is Reason.NO_COMMAND:
            return bool(np.any(np.abs(self.v_safe - self.v_des) > 1e-9))
        return True

    @property
    def is_failsafe(self) -> bool:
        return self.reason in FAILSAFE_REASONS

    @property
    def command(self) -> np.ndarray:
        """The (4,) velocity command [vx, vy, vz, yaw_rate] to send."""
        return np.array([*self.v_safe, self.yaw_rate_safe])

    @classmethod
    def backup(
        cls,
        now_s: float,
        reason: Reason,
        v_des: object = _ZERO3,
        yaw_rate_des: float = 0.0,
        *,
        nearest_point: np.ndarray | None = None,
        nearest_distance_m: float = math.inf,
        h_now_m: float = -math.inf,
        hold_position_m: object | None = None,
    ) -> Decision:
        """The backup policy's command for a fail-safe ``reason``: zero velocity, or a hold
        of ``hold_position_m`` (core frame) when given (finite, else zero velocity).

        Use ``Reason.DEADLINE_MISSED`` when the daemon's step did not finish in time
        (``SafetyFilter.backup_decision`` picks the hold). Non-finite ``v_des`` is recorded
        as zeros (a record must stay finite).
        """
        hold = None
        if hold_position_m is not None:
            hp = np.array(hold_position_m, dtype=np.float64).reshape(-1)
            if hp.shape == (3,) and np.all(np.isfinite(hp)):
                hold = _ro(hp)
        vd = np.array(v_des, dtype=np.float64).reshape(-1)
        if vd.shape != (3,) or not np.all(np.isfinite(vd)):
            vd = np.zeros(3)
        yd = float(yaw_rate_des) if math.isfinite(float(yaw_rate_des)) else 0.0
        zero = np.zeros(3)
        return cls(
            now_s=float(now_s),
            v_des=_ro(vd),
            yaw_rate_des=yd,
            v_perf=_ro(zero),
            v_b=_ro(zero),
            v_safe=_ro(zero),
            yaw_rate_safe=0.0,
            lambda_=0.0,
            h_now_m=float(h_now_m),
            h_T_m=-math.inf,
            h_b=-math.inf,
            h_commit_m=-math.inf,
            nearest_point=nearest_point,
            nearest_distance_m=float(nearest_distance_m),
            reason=reason,
            commit="none",
            hold_position_m=hold,
        )

    def to_record(self) -> dict:
        """A compact, JSON-ready dict for the decision log (floats rounded, no arrays)."""

        def r(v: float, nd: int = 4) -> float | None:
            v = float(v)
            return round(v, nd) if math.isfinite(v) else None

        def rv(a: np.ndarray | None) -> list | None:
            return None if a is None else [r(c) for c in a]

        rec = {
            "t": r(self.now_s, 6),
            "reason": self.reason.value,
            "v_des": rv(self.v_des),
            "yr_des": r(self.yaw_rate_des),
            "v_perf": rv(self.v_perf),
            "v_safe": rv(self.v_safe),
            "yr_safe": r(self.yaw_rate_safe),
            "lam": r(self.lambda_),
            "h": r(self.h_now_m),
            "hT": r(self.h_T_m),
            "hb": r(self.h_b),
            "hc": r(self.h_commit_m),
            "near": rv(self.nearest_point),
            "d": r(self.nearest_distance_m),
            "commit": self.commit,
        }
        if self.margin_inflation_m:
            rec["infl"] = r(self.margin_inflation_m)
        if self.command_clamped:
            rec["clamped"] = True
        if self.hold_position_m is not None:
            rec["hold"] = rv(self.hold_position_m)
        if self.least_unsafe:
            rec["least_unsafe"] = True
            rec["ranked_by"] = self.least_unsafe_by
            rec["t_entry_s"] = r(self.t_entry_s)
        if self.recovering:
            rec["recovering"] = True
        return rec


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    a.setflags(write=False)
    return a
