"""Configuration of the safety and performance filters (DESIGN §3.2–3.6, §3.9, §5).

Every field carries its unit in its name, a default, an accepted range and a one-line meaning
in :data:`FIELD_SPECS`. :meth:`FilterConfig.validate` checks ranges and the relations between
fields and raises ``ValueError`` naming the key, the value and the accepted range, so a TOML
loader can fail at start with a useful message (DESIGN §4).

The horizon defaults to ``None``: "the model preset's recommended horizon", which is long
enough for the backup (zero-velocity command) to stop the preset from ``max_speed_mps``
(checked by a test). Use :meth:`FilterConfig.resolved_horizon_s` to get the number.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields


@dataclass(frozen=True)
class FieldSpec:
    """Accepted range and meaning of one configuration field (bounds inclusive)."""

    lo: float
    hi: float
    meaning: str
    integer: bool = False


# name -> (lo, hi, meaning). Units are in the names. Sources: the paper (hard margin 0.2 m,
# 5 m/s, disturbance 1 N) and DESIGN §3/§5 (50 Hz setpoints); the rest are engineering choices
# explained in the meanings.
FIELD_SPECS: dict[str, FieldSpec] = {
    "hard_margin_m": FieldSpec(
        0.0, 5.0, "clearance (body surface to nearest point) that must never be violated; paper 0.2"
    ),
    "soft_margin_m": FieldSpec(
        0.0, 10.0, "clearance the performance filter keeps; > hard_margin_m; Δm = soft - hard"
    ),
    "band_m": FieldSpec(
        0.0, 10.0, "width of the band outside the soft margin where approach speed is removed"
    ),
    "band_stop_factor": FieldSpec(
        0.0, 5.0, "approach capped to stop within clearance / this (model braking curve); 0: off"
    ),
    "horizon_s": FieldSpec(
        0.05, 30.0, "backup-flow horizon T; None = the model preset's recommended horizon"
    ),
    "dt_s": FieldSpec(0.001, 0.1, "integration and sampling step of the backup rollouts"),
    "coarse_dt_s": FieldSpec(
        0.001,
        0.08,
        "the rollouts' step once the backup's attitude transient is over (>= dt_s, rounded "
        "to a multiple of it); None = the model preset's validated step (RK4 on the "
        "derivative filter's 31 rad/s mode diverges above 0.088)",
    ),
    "command_period_s": FieldSpec(
        0.001, 0.5, "period at which setpoints leave (50 Hz default); held before the backup"
    ),
    "link_latency_s": FieldSpec(
        0.0, 0.5, "worst-case delay until a setpoint acts; added to the hold of the commit check"
    ),
    "stop_speed_mps": FieldSpec(
        0.001, 2.0, "speed below which the backup end state counts as stopped (h_b >= 0)"
    ),
    "stop_barrier_time_s": FieldSpec(
        0.01, 100.0, "h_b = (stop_speed - |v_T|) * this: metres, comparable to h"
    ),
    "commit_hold_s": FieldSpec(
        0.0,
        2.0,
        "a committed candidate is checked held this long (at least one command period): the "
        "longest a setpoint can stay in force at the autopilot (measured gaps 25-164 ms)",
    ),
    "directional_blend": FieldSpec(
        0,
        1,
        "1: the blend removes (1 - λ) of the command's approach towards the obstacle "
        "directions only and keeps its motion along them; 0: eq. (22), the whole command "
        "scaled",
        integer=True,
    ),
    "graded_commit": FieldSpec(
        0,
        1,
        "1: the candidate sent is the largest blend, up to eq. (23)'s λ, whose plan keeps "
        "h_T^Ω >= exp(-barrier_decay_rate_per_s commit_hold_s) h_T^Ω of the plan under way "
        "(a discrete-time barrier condition); 0: eq. (23)'s blend or none",
        integer=True,
    ),
    "barrier_decay_rate_per_s": FieldSpec(
        0.01,
        1000.0,
        "the graded commit's rate α: a plan may lower h_T^Ω by at most the share "
        "1 - exp(-α commit_hold_s) of it, so h_T^Ω decays no faster than exp(-α t)",
    ),
    "estimate_position_error_m": FieldSpec(
        0.0,
        5.0,
        "estimator tube: the change of the position estimate's error over a zero window "
        "(rho0); None = the model preset's",
    ),
    "estimate_position_drift_mps": FieldSpec(
        0.0,
        5.0,
        "estimator tube: growth of that change with the window (cloud age + held time); "
        "None = the preset's",
    ),
    "estimate_position_error_max_m": FieldSpec(
        0.0, 10.0, "estimator tube: bound of the position-error change; None = the preset's"
    ),
    "estimate_velocity_bias_mps": FieldSpec(
        0.0,
        5.0,
        "estimator tube: horizontal velocity-bias bound beta_h (its effect: integrated "
        "while velocity-controlled, b / MPC_XY_P under a hold; bias_tube); None = the preset's",
    ),
    "estimate_velocity_bias_z_mps": FieldSpec(
        0.0,
        5.0,
        "estimator tube: vertical velocity-bias bound beta_v (b / MPC_Z_P under a hold; the "
        "tube is a cylinder, bias_tube); None = the preset's",
    ),
    "estimate_window_s": FieldSpec(
        0.0,
        60.0,
        "estimator tube: longest stretch of a hold counted into the window (later samples are "
        "checked again against newer clouds); None = the preset's",
    ),
    "estimate_position_drift_z_mps": FieldSpec(
        0.0,
        5.0,
        "estimator tube: vertical growth of the position-error change with the window, where "
        "faster than the horizontal; None = the preset's",
    ),
    "estimate_position_error_z_max_m": FieldSpec(
        0.0, 10.0, "estimator tube: the vertical change's bound; None = the preset's"
    ),
    "estimate_cover_point_age": FieldSpec(
        0,
        1,
        "estimator tube: 1 counts each point's own age into its window (the memory's "
        "out-of-view points, placed with the pose of an older scan) and the vertical "
        "figures; 0 counts the cloud's age only (those points are not covered)",
        integer=True,
    ),
    "escape_within_observed": FieldSpec(
        0,
        1,
        "1: the escape, v_b and the push-outs climb only within the space some "
        "remembered scan could see (companion.core.observed_space; a +-15 deg lidar never "
        "sees the ceiling over its head); 0 (default until it no longer stalls px4-v1.16 "
        "low over a floor out of view): every direction counts as observed",
        integer=True,
    ),
    "integral_fallback_bound_mps2": FieldSpec(
        0.0,
        20.0,
        "integral tube: half-width, on every axis, of PX4's velocity integral around the "
        "steady prior (drag/mass x v horizontally, 0 vertically) while the state carries no "
        "observed interval (no POSITION_TARGET_LOCAL_NED reconstruction yet); None = PX4's "
        "anti-windup bounds for the preset, g tan(tilt max) + drag/mass |v| horizontally and g "
        "vertically (about 10 m/s^2: sound, and a tube of metres)",
    ),
    "tail_box_m": FieldSpec(
        0.0, 0.05, "backup samples at the end that fit a box this big are bounded together"
    ),
    "max_speed_mps": FieldSpec(0.1, 30.0, "commands faster than this are scaled down to it"),
    "max_yaw_rate_radps": FieldSpec(0.0, 10.0, "commanded yaw rates are clamped to ± this"),
    "absurd_speed_mps": FieldSpec(
        1.0, 1.0e4, "a command faster than this is rejected (INVALID_COMMAND), not clamped"
    ),
    "cloud_max_age_s": FieldSpec(
        0.01, 60.0, "cloud older than this (now - stamp) -> backup, reason STALE_CLOUD"
    ),
    "cloud_stale_soft_s": FieldSpec(
        0.0, 60.0, "cloud older than this inflates both margins (<= cloud_max_age_s)"
    ),
    "stale_margin_rate_mps": FieldSpec(
        0.0, 30.0, "margin inflation per second of cloud age beyond cloud_stale_soft_s"
    ),
    "state_max_age_s": FieldSpec(
        0.001, 10.0, "state older than this (or this far in the future) -> zero velocity"
    ),
    "command_timeout_s": FieldSpec(
        0.001, 60.0, "command older than this (or this far in the future) -> v_des = 0"
    ),
    "max_abs_position_m": FieldSpec(
        1.0, 1.0e7, "a state with a larger |position| component is INVALID_STATE"
    ),
    "max_abs_velocity_mps": FieldSpec(
        1.0, 1.0e3, "a state with a larger |velocity| component is INVALID_STATE"
    ),
    "approach_tolerance_mps": FieldSpec(
        0.0, 1.0, "approach speeds up to this pass the band unreduced (direction noise)"
    ),
    "approach_rate_per_s": FieldSpec(
        0.0,
        100.0,
        "an approach up to this x (clearance - soft margin) also passes the band unreduced: a "
        "glide to the soft margin, so a surface being passed (a corridor's mouth) does not "
        "stop the vehicle; 0: the band's squared law alone",
    ),
    "push_gain_per_s": FieldSpec(
        0.0, 100.0, "push-out speed per metre of soft-margin penetration (performance filter)"
    ),
    "push_max_mps": FieldSpec(0.0, 10.0, "largest push-out speed of the performance filter"),
    "max_directions": FieldSpec(
        1, 16, "obstacle directions the performance filter constrains at once", integer=True
    ),
    "cover_slack_m": FieldSpec(
        0.0, 1.0, "a point this close behind an obstacle plane belongs to that direction"
    ),
    "cover_tilt_deg": FieldSpec(
        0.0, 45.0, "a surface leaning up to this from a direction's plane still belongs to it"
    ),
    "max_neighbours": FieldSpec(
        16, 1_000_000, "most points averaged into one direction's normal", integer=True
    ),
}


@dataclass(frozen=True)
class FilterConfig:
    """Safety- and performance-filter parameters. See :data:`FIELD_SPECS` for ranges.

    Defaults: hard margin 0.2 m as in the paper; soft margin 0.4 m so a 1.5 m corridor with a
    0.5 m airframe (0.5 m clearance on each side when centred) is outside the soft margin;
    commands at 50 Hz (DESIGN §4) with 10 ms of link latency; 5 m/s as the paper's planner.
    """

    hard_margin_m: float = 0.2
    soft_margin_m: float = 0.4
    band_m: float = 1.0
    # Off: the braking curve also slows for surfaces the vehicle would pass (a corridor's
    # mouth); see performance_filter. 1.0 keeps the px4 preset sliding along an open wall.
    band_stop_factor: float = 0.0
    horizon_s: float | None = None
    dt_s: float = 0.01
    # Two-rate rollouts: dt_s through the commands and the backup's first 0.2 s, then this
    # (safety_filter, "Rollout schedule"); None: the preset's validated step; dt_s: uniform.
    coarse_dt_s: float | None = None
    command_period_s: float = 0.02
    link_latency_s: float = 0.01
    stop_speed_mps: float = 0.3
    stop_barrier_time_s: float = 10.0
    commit_hold_s: float = 0.2
    # The blend and the commit (safety_filter, step 3).
    directional_blend: int = 1
    graded_commit: int = 1
    barrier_decay_rate_per_s: float = 5.0
    # The estimator tube (safety_filter, "Estimator error"); None: the model preset's.
    estimate_position_error_m: float | None = None
    estimate_position_drift_mps: float | None = None
    estimate_position_error_max_m: float | None = None
    estimate_velocity_bias_mps: float | None = None
    estimate_velocity_bias_z_mps: float | None = None
    estimate_window_s: float | None = None
    estimate_position_drift_z_mps: float | None = None
    estimate_position_error_z_max_m: float | None = None
    estimate_cover_point_age: int = 1
    escape_within_observed: int = 0
    # The integral tube's fallback half-width (safety_filter, "PX4's velocity integral").
    integral_fallback_bound_mps2: float | None = None
    tail_box_m: float = 0.0
    max_speed_mps: float = 5.0
    max_yaw_rate_radps: float = 2.0
    absurd_speed_mps: float = 100.0
    cloud_max_age_s: float = 1.0
    cloud_stale_soft_s: float = 0.3
    stale_margin_rate_mps: float = 0.5
    state_max_age_s: float = 0.1
    command_timeout_s: float = 0.5
    max_abs_position_m: float = 1.0e5
    max_abs_velocity_mps: float = 50.0
    approach_tolerance_mps: float = 0.0
    approach_rate_per_s: float = 2.0
    push_gain_per_s: float = 2.0
    push_max_mps: float = 1.0
    max_directions: int = 6
    cover_slack_m: float = 0.05
    cover_tilt_deg: float = 6.0
    max_neighbours: int = 256
    model_preset: str | None = None

    def validate(self) -> FilterConfig:
        """Check every range and relation; return self. Raises ``ValueError`` naming the key."""
        for f in fields(self):
            if f.name == "model_preset":
                continue
            value = getattr(self, f.name)
            if f.name in _OPTIONAL and value is None:
                continue
            spec = FIELD_SPECS[f.name]
            _check_range(f.name, value, spec)
        if self.model_preset is not None:
            from companion.core import params as _params

            if self.model_preset not in _params.PRESETS:
                names = ", ".join(sorted(_params.PRESETS))
                raise ValueError(
                    f"model_preset = {self.model_preset!r} is not a known preset ({names})"
                )
        if not self.soft_margin_m > self.hard_margin_m:
            raise ValueError(
                f"soft_margin_m = {self.soft_margin_m!r} must be > hard_margin_m "
                f"= {self.hard_margin_m!r} (Δm = soft - hard > 0, eq. 23)"
            )
        if self.cloud_stale_soft_s > self.cloud_max_age_s:
            raise ValueError(
                f"cloud_stale_soft_s = {self.cloud_stale_soft_s!r} must be in "
                f"[0, cloud_max_age_s = {self.cloud_max_age_s!r}]"
            )
        if self.absurd_speed_mps < self.max_speed_mps:
            raise ValueError(
                f"absurd_speed_mps = {self.absurd_speed_mps!r} must be >= max_speed_mps "
                f"= {self.max_speed_mps!r}"
            )
        if self.horizon_s is not None and self.horizon_s < 2 * self.dt_s:
            raise ValueError(
                f"horizon_s = {self.horizon_s!r} must be >= 2 * dt_s = {2 * self.dt_s!r}"
            )
        if self.coarse_dt_s is not None and self.coarse_dt_s < self.dt_s:
            raise ValueError(
                f"coarse_dt_s = {self.coarse_dt_s!r} must be >= dt_s = {self.dt_s!r} "
                "(set it to dt_s for uniform rollout steps)"
            )
        if self.command_period_s + self.link_latency_s < self.dt_s:
            raise ValueError(
                f"command_period_s + link_latency_s = "
                f"{self.command_period_s + self.link_latency_s!r} must be >= dt_s = {self.dt_s!r}"
            )
        return self

    @classmethod
    def from_mapping(cls, values: Mapping[str, object]) -> FilterConfig:
        """Build from a mapping (e.g. a TOML table); unknown keys and bad values raise."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown filter key(s): {', '.join(unknown)}")
        kwargs: dict[str, object] = {}
        for key, value in values.items():
            if key == "model_preset":
                if value is not None and not isinstance(value, str):
                    raise ValueError(f"model_preset = {value!r} must be a preset name")
                kwargs[key] = value
                continue
            if key in _OPTIONAL and value is None:
                kwargs[key] = None
                continue
            spec = FIELD_SPECS[key]
            kwargs[key] = _coerce(key, value, spec)
        return cls(**kwargs).validate()  # type: ignore[arg-type]

    def replace(self, **changes: object) -> FilterConfig:
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes).validate()  # type: ignore[arg-type]

    @property
    def margin_gap_m(self) -> float:
        """Δm = soft − hard margin, the length scale of the λ blend (eq. 23)."""
        return self.soft_margin_m - self.hard_margin_m

    @property
    def cover_tilt(self) -> float:
        """tan(cover_tilt_deg), the form the direction clustering uses."""
        return math.tan(math.radians(self.cover_tilt_deg))

    def resolved_horizon_s(self, model_params: object | None = None) -> float:
        """The horizon T in seconds: ``horizon_s`` or the model preset's recommended horizon.

        ``model_params`` (a ``ModelParams``) wins over ``model_preset`` when given.
        """
        if self.horizon_s is not None:
            return float(self.horizon_s)
        return float(self._preset(model_params).recommended_horizon_s)

    def resolved_coarse_dt_s(self, model_params: object | None = None) -> float:
        """The rollouts' coarse step in seconds: ``coarse_dt_s`` or the model preset's
        validated one (``ModelParams.recommended_coarse_dt_s``), never below ``dt_s``.

        ``model_params`` (a ``ModelParams``) wins over ``model_preset`` when given.
        """
        if self.coarse_dt_s is not None:
            return float(self.coarse_dt_s)
        return max(float(self._preset(model_params).recommended_coarse_dt_s), self.dt_s)

    def _preset(self, model_params: object | None):
        """model_params if given, else ``model_preset``'s (the default preset if unset)."""
        if model_params is not None:
            return model_params
        from companion.core import params as _params

        name = self.model_preset if self.model_preset is not None else _params.DEFAULT_PRESET
        return _params.get_preset(name)

    def resolved_estimate_error(self, model_params: object):
        """The estimator tube's bounds: these keys where set, else the model preset's
        (``ModelParams.estimate_error``), as a ``params.EstimateErrorBounds``."""
        import dataclasses as _dc

        base = model_params.estimate_error  # type: ignore[attr-defined]
        keys = {
            "estimate_position_error_m": "position_error_m",
            "estimate_position_drift_mps": "position_drift_mps",
            "estimate_position_error_max_m": "position_error_max_m",
            "estimate_velocity_bias_mps": "velocity_bias_mps",
            "estimate_velocity_bias_z_mps": "velocity_bias_z_mps",
            "estimate_window_s": "window_s",
            "estimate_position_drift_z_mps": "position_drift_z_mps",
            "estimate_position_error_z_max_m": "position_error_z_max_m",
        }
        changes = {f: getattr(self, k) for k, f in keys.items() if getattr(self, k) is not None}
        return _dc.replace(base, **changes)


# What an unset key means, where it is not "the model preset's value".
UNSET_MEANING = {"integral_fallback_bound_mps2": "PX4's anti-windup bounds for the preset"}

# Keys whose None means "the model preset's value" (or UNSET_MEANING's).
_OPTIONAL = (
    "horizon_s",
    "coarse_dt_s",
    "estimate_position_error_m",
    "estimate_position_drift_mps",
    "estimate_position_error_max_m",
    "estimate_velocity_bias_mps",
    "estimate_velocity_bias_z_mps",
    "estimate_window_s",
    "estimate_position_drift_z_mps",
    "estimate_position_error_z_max_m",
    "integral_fallback_bound_mps2",
)


def _check_range(key: str, value: object, spec: FieldSpec) -> None:
    if spec.integer:
        ok = isinstance(value, int) and not isinstance(value, bool)
    else:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not ok:
        kind = "an integer" if spec.integer else "a number"
        raise ValueError(f"{key} = {value!r} must be {kind} in [{spec.lo}, {spec.hi}]")
    v = float(value)  # type: ignore[arg-type]
    if not (math.isfinite(v) and spec.lo <= v <= spec.hi):
        raise ValueError(f"{key} = {value!r} is outside the accepted range [{spec.lo}, {spec.hi}]")


def _coerce(key: str, value: object, spec: FieldSpec) -> object:
    if spec.integer:
        if isinstance(value, float) and value.is_integer():
            return int(value)
        return value
    if isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value
