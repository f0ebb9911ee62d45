"""PX4's velocity-loop integral, reconstructed from its own telemetry (pure: time comes in).

PX4 v1.16's multicopter velocity loop (``PositionControl::_velocityControl``) computes, in
acceleration units, per NED axis,

    a_sp = P (v_sp - v) + I - D y  (+ a_ff)

with the gains MPC_{XY,Z}_VEL_{P,I,D}_ACC, ``v`` its velocity estimate, ``y`` the estimate's
per-tick finite difference through its first-order low-pass at MPC_VELD_LP
(``y <- y + alpha (dv/dt - y)``, ``alpha = dt / (dt + 1 / (2 pi MPC_VELD_LP))``, once per loop
tick ``dt``), and ``a_ff`` the trajectory's acceleration feed-forward (zero for the velocity
and position setpoints Backstop sends in offboard). POSITION_TARGET_LOCAL_NED streams ``v_sp``
(vx..vz) and ``a_sp`` (afx..afz, the feed-forward included). ``I`` is the only unknown:

    I = a_sp - P (v_sp - v(t*)) + D y(t*)                                            (1)

at the instant ``t*`` the loop ran. :class:`IntegralObserver` evaluates (1) from the velocity
estimates the state ingest receives (stamped on the vehicle time base, NED):

- ``v(t*)``: PX4 runs the loop once per estimate sample and stamps the setpoint with that
  sample's time, truncated to the millisecond, so a velocity sample inside the window
  ``[stamp - stamp_skew_s, stamp + stamp_resolution_s]`` (narrower than a loop tick: at most
  one sample fits) *is* the loop's; otherwise the linear interpolation at the window's middle.
- ``y(t*)``: PX4's filter run on the piecewise-linear velocity through the samples, at PX4's
  loop rate: on an interval of slope ``s`` the discrete filter gives exactly
  ``y(t) = s + (y0 - s) beta^((t - t0) / dt)``, ``beta = 1 - alpha``.

**The interval of a reconstruction** (its half-width per axis, the *base*): what (1) cannot
know, as ``coverage`` standard deviations of the random parts plus the deterministic ones:

- the estimate between samples. PX4's loop sees every estimate tick, the stream one in five
  or so. The estimate's deviation from a straight line between samples is modelled as a
  random walk of intensity ``q`` (m^2/s^3): EKF2's velocity integrates white IMU noise (and
  the shim's Gauss-Markov error has white increments), so the unseen path is a Brownian
  bridge between the samples. The interpolated velocity then has variance ``q L f (1 - f)``
  (interval ``L``, fraction ``f``; 0 on a sample), and the filter state, a weighted sum of
  the per-tick increments with weights ``k beta^age`` (``k = alpha / dt``), variance ``G q``
  with ``G = k^2 dt sum over intervals (S2 - S1^2 / m)``, ``S1`` and ``S2`` the sums of the
  weights and of their squares in the interval, ``m`` its ticks. ``q`` is measured from the
  stream itself: a second difference of three samples, ``(v2 - v1) - (h2 / h1)(v1 - v0)``,
  has variance ``q h2 (1 + h2 / h1)``. The larger of a 2 s average and the recent
  (0.5 s) peak of a short average is used: the bound widens at once when a manoeuvre starts
  (the smooth part's curvature also raises ``q``, which is conservative);
- timing, when no sample lies in the window: the slope times half the window, in ``v`` and,
  through the filter's time constant, in ``y``;
- the filter's initial state: PX4's has run since arming, ours since our first sample:
  ``D y_max beta^(history / dt)``, and no reconstruction before ``warmup_s`` of history;
- one loop tick of integration (``a_sp`` uses the integral before the tick's update), plus
  the half-window when the instant is not known to the sample;
- a feed-forward bound given by the caller (0 in offboard; PX4's acceleration limits in
  Hold or Position mode, whose smoothed trajectories feed forward an acceleration).

**With age, without the sent setpoint.** The integral moves at ``dI/dt = K_i e``, ``e`` the
integrator's input: ``v_sp - v``, zeroed by the vertical anti-windup, and modified by the
horizontal tracking anti-windup to ``e - (2 / P)(a_sp - a_produced)``, which stays below
``max(|v_sp - v|, 2 a_max / P)`` (``a_produced`` along ``a_sp``: PX4's tilt limit keeps the
direction); vertically PX4 also folds each hover-thrust update into
the integral (``updateHoverThrust``), an extra ``z_integral_drift_mps3``. PX4 limits
``|v_sp|`` (MPC_XY_VEL_MAX; MPC_Z_VEL_MAX_UP / _DN) and ``v`` is known from the stream, so per
axis ``|e| <= e_max(t) = max(v_lim + |v(t)|, 2 a_max / P)`` (vertically with the signed
limits). The center is held from the newest reconstruction (what is known) and the half-width
grows by ``K_i * integral of e_max dt`` over the age: between samples (at 50 Hz ~0.1 m/s^2
horizontally, at 10 Hz ~0.5) and without end when the stream stops, until the prior: PX4
clamps the vertical integral to +-g; horizontally it carries drag and wind, which the tilt
limit can hold, ``|I_xy| <= a_max = g tan(MPC_TILTMAX_AIR)`` (an assumption: PX4 does not
clamp it; the tracking anti-windup keeps it there unless a velocity error beyond ~2 a_max / P
is sustained in saturation). A new reconstruction is intersected with the previous interval
grown to its stamp (both contain the truth; disjoint means an assumption failed: counted
``inconsistent``, the new one kept), and the result with the prior; the reported center is
the middle of that intersection (the tightest symmetric box; the raw evaluation of (1) is
:attr:`IntegralObserver.last_reconstruction`).

**Dead reckoning with the sent setpoint.** The growth above assumes PX4 may fly any allowed
setpoint. Backstop knows the one it sent (:meth:`IntegralObserver.on_sent`, with ``flown``
False outside offboard, where PX4 flies its own), so between reconstructions - and when the
stream is late, cut or gone - the interval is carried forward by PX4's own integrator,

    dI/dt = K_i u,   u = v_sp - v  (modified by the anti-windup, below)

per axis, K_i = MPC_XY_VEL_I_ACC / MPC_Z_VEL_I_ACC (the preset's ``Px4LoopGains``, as the
model's), ``v`` the velocity estimate (the state stream: PX4's own estimate), ``v_sp`` the
sent velocity, or for a hold MPC_XY_P / MPC_Z_P (p_hold - p) with ``p`` the position estimate
(no feed-forward), limited as PX4 limits it (horizontal norm MPC_XY_VEL_MAX, vertical
[-MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN]). Piece by piece between velocity samples and setpoint
starts, trapezoidal, both ends of the interval move: ``lo += K_i min u``, ``hi += K_i max u``
with ``u`` evaluated at the interval's center and eight corners (u depends on I through the
anti-windup), mirroring the shim (``sitl_shim.px4_position_control``) and the model
(deviation 12 of ``_model_kernels``): the tracking anti-windup ``u_xy = e_xy - (2 / P)(a_sp -
a_produced)``, ``a_produced`` along ``a_sp`` with magnitude ``(g - a_z) tan(tilt)`` (the hover
thrust cancels; tilt limited to MPC_TILTMAX_AIR), so a downward demand or the tilt limit
winds it; where a thrust limit may act (specific thrust outside ``thrust_clear_*``) the
vertical input may be 0 (PX4 freezes it) and the horizontal anything up to the hard bound;
above ``xy_unsaturated_mps2`` of horizontal demand the horizontal input may be 0 (measured on
PX4 SIH, not in the shim's model); ``|I_z| <= g`` is PX4's clamp, applied to each end (a
monotone map: the interval shrinks when pushed into it). The dead reckoning's own error is
added to the half-width:

- the estimate between samples: PX4's loop sees every estimate tick, the stream one in five.
  The unseen path is the Brownian bridge of intensity ``q`` above; its integral over a piece
  of length L has variance ``q L^3 / 12``, independent across pieces, so ``coverage x K_i x
  sqrt(sum q L^3 / 12)`` (~1e-3 m/s^2 after 2 s at SIH's q);
- PX4 integrates per tick (rectangles): ``K_i |e_b - e_a| dt / 2`` per piece;
- a hold: the position between samples, ``|p - p_lin| <= L |dv| / 8 + coverage sqrt(q L^3 /
  12)``, through MPC_*_P: ``K_i P_pos`` times that, per second;
- the setpoint's timing: PX4 uses a setpoint from ``stamp + setpoint_delay_s``, give or take
  ``setpoint_delay_spread_s`` (the link, its next tick, the time alignment, one lost period):
  ``K_i |dv_sp| x spread`` per change (the hard rate over twice the spread if either side is
  unknown), counted for changes within the spread of the interval's ends too;
- vertically the hover-thrust updates, ``z_integral_drift_mps3`` per second (the dominant
  term: PX4 folds each update into I_z, which no setpoint predicts);
- past the newest velocity sample (a stale state), the hard growth.

Where nothing was sent, it is not flown (``flown`` False), a hold lacks a position, or the
velocity history has a gap, that piece grows by the hard bound, as before. The dead reckoning
always starts from a reconstruction: with no stream ever the integral stays unknown and the
filter uses its prior (drag/mass x v) with the fallback half-width (PX4's anti-windup bound).
Dead reckoning cannot make an unknown integral known - the error of I obeys d(dI)/dt = 0 -
except through a clamp (the vertical +-g), and the shim resets the integral only on arming
(PX4 resets it on arming and while landed), which the daemon does not observe, so nothing
else is relied on. Measured (``python -m companion.core.integral_effect``): on the shim the
true integral stays inside at every state with the stream cut for 3 s (error / half-width
<= 0.66); on PX4 SIH's v2 recording with the stream withheld for 0.1-2 s the reconstructed
truth is inside at 98-99 % of rows and the interval meets the truth's own (its base) at
>= 99.5 % (tests/core/test_integral_dead_reckoning.py).

Before any reconstruction, and on an axis never velocity-controlled, the integral is unknown:
center 0, half-width inf.

**Why this way.** (1) is memoryless: every sample gives the integral afresh, so its errors do
not accumulate, and what PX4 does to the integral that no loop model knows (the reset on
arming, the hover-thrust updates, the anti-windup) is picked up at the next sample. What (1)
cannot see is the estimate between samples; a hard bound on it would need a bound on the
estimate's per-tick increments, and one built on a 25 m/s^2 rate is about +-0.7 m/s^2
horizontally (wider than the drag at 1 m/s), so that part is a coverage bound on a measured
intensity - the shim's errors stay below 0.61 of it (tests/core/test_integral_observer.py).
Without the sent setpoint, nothing about it is known between samples, so the growth is a hard
bound from PX4's own limits, with the center held rather than predicted; with it, the
integral is dead-reckoned (above).

Bad input never raises: non-finite or absurd values and stamps that do not increase are
rejected; a target whose velocity never comes is dropped; each is counted in
:attr:`IntegralObserver.counters`.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, fields

import numpy as np

from companion.core.frames import ned_to_core_vector

__all__ = [
    "GRAVITY_MPS2",
    "integral_from_setpoints",
    "IntegralEstimate",
    "IntegralObserver",
    "ObserverConfig",
    "Reconstruction",
    "VelocityPidGains",
]

GRAVITY_MPS2 = 9.80665
_ABSURD_VELOCITY_MPS = 100.0
_ABSURD_ACCELERATION_MPS2 = 100.0
_Y_MAX_MPS2 = 50.0  # bound on PX4's filtered derivative when we start (filter transient)
_Q_FLOOR = 1e-7  # m^2/s^3: even a smooth stream is rounded to float32
_BASE_FLOOR_MPS2 = 1e-3
_ROUND_OUT_MPS2 = 1e-9
_STAMP_EPS_S = 1e-6  # ODOMETRY's time_usec truncates the same instant to the microsecond
_WEIGHT_HORIZON = 6.0  # filter time constants summed over in the variance factor (e^-12)
_PEAK_BUCKETS = 5  # the recent peak of the roughness, kept in this many buckets
_ABSURD_POSITION_M = 1.0e5
_CORNER_MAX_MPS2 = 1.0  # widest integral box the input's corner evaluation is used on
# the box's center and its eight corners, in half-widths
_CORNERS = np.array(
    [[0.0, 0.0, 0.0]] + [[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
)
_UNKNOWN, _VELOCITY, _HOLD = 0, 1, 2  # kinds of sent setpoint


def integral_from_setpoints(acc_sp, vel_sp, vel, vel_deriv, p_gain, d_gain):
    """Equation (1), the one place it is written: PX4's velocity integral
    I = a_sp - P (v_sp - v) + D dv_f/dt from its streamed acceleration and velocity setpoints,
    the velocity estimate the loop used and its low-passed derivative (per axis, any frame
    and shape that broadcast; NaN where an axis is not velocity-controlled). The observer
    uses it on the live stream, ``px4_fit.diag_integral_ned`` on the recordings."""
    return acc_sp - p_gain * (vel_sp - vel) + d_gain * vel_deriv


def _check(obj: object, name: str, lo: float, hi: float) -> None:
    value = getattr(obj, name)
    try:
        f = float(value)
    except (TypeError, ValueError):
        f = math.nan
    if not (math.isfinite(f) and lo <= f <= hi):
        raise ValueError(f"{type(obj).__name__}.{name} = {value!r}: accepted range [{lo}, {hi}]")
    object.__setattr__(obj, name, f)


_GAIN_RANGES = {
    "xy_p": (1.2, 5.0),
    "xy_i": (0.0, 60.0),
    "xy_d": (0.0, 2.0),
    "z_p": (2.0, 15.0),
    "z_i": (0.2, 3.0),
    "z_d": (0.0, 2.0),
    "veld_lp_hz": (0.0, 10.0),
    "xy_pos_p": (0.0, 2.0),
    "z_pos_p": (0.1, 1.5),
}


@dataclass(frozen=True)
class VelocityPidGains:
    """PX4 v1.16's velocity PID (acceleration units) and its derivative low-pass.

    Defaults and accepted ranges are PX4's parameter reference (the D gains also accept 0).
    """

    xy_p: float = 1.8  # MPC_XY_VEL_P_ACC, 1/s
    xy_i: float = 0.4  # MPC_XY_VEL_I_ACC, 1/s^2
    xy_d: float = 0.2  # MPC_XY_VEL_D_ACC
    z_p: float = 4.0  # MPC_Z_VEL_P_ACC, 1/s
    z_i: float = 2.0  # MPC_Z_VEL_I_ACC, 1/s^2
    z_d: float = 0.0  # MPC_Z_VEL_D_ACC
    veld_lp_hz: float = 5.0  # MPC_VELD_LP, Hz (0: no filtering)
    xy_pos_p: float = 0.95  # MPC_XY_P, 1/s: a hold's v_sp = P_pos (p_hold - p)
    z_pos_p: float = 1.0  # MPC_Z_P, 1/s

    def __post_init__(self) -> None:
        for f in fields(self):
            _check(self, f.name, *_GAIN_RANGES[f.name])

    @classmethod
    def from_px4_loop(cls, loop) -> VelocityPidGains:
        """The gains of a ``params.Px4LoopGains`` (the model preset's: one source of PX4's
        gains for the model, the observer and the fit)."""
        return cls(
            xy_p=loop.MPC_XY_VEL_P_ACC,
            xy_i=loop.MPC_XY_VEL_I_ACC,
            xy_d=loop.MPC_XY_VEL_D_ACC,
            z_p=loop.MPC_Z_VEL_P_ACC,
            z_i=loop.MPC_Z_VEL_I_ACC,
            z_d=loop.MPC_Z_VEL_D_ACC,
            veld_lp_hz=loop.MPC_VELD_LP,
            xy_pos_p=loop.MPC_XY_P,
            z_pos_p=loop.MPC_Z_P,
        )

    @property
    def p(self) -> np.ndarray:
        return np.array([self.xy_p, self.xy_p, self.z_p])

    @property
    def i(self) -> np.ndarray:
        return np.array([self.xy_i, self.xy_i, self.z_i])

    @property
    def d(self) -> np.ndarray:
        return np.array([self.xy_d, self.xy_d, self.z_d])

    @property
    def pos_p(self) -> np.ndarray:
        return np.array([self.xy_pos_p, self.xy_pos_p, self.z_pos_p])


_CONFIG_RANGES = {
    "loop_rate_hz": (20.0, 2000.0),
    "xy_vel_max_mps": (0.0, 50.0),
    "z_vel_max_up_mps": (0.0, 20.0),
    "z_vel_max_dn_mps": (0.0, 20.0),
    "tilt_max_deg": (1.0, 89.0),
    "z_integral_drift_mps3": (0.0, 100.0),
    "stamp_resolution_s": (0.0, 0.1),
    "stamp_skew_s": (0.0, 0.1),
    "coverage": (0.0, 20.0),
    "roughness_tau_s": (0.01, 100.0),
    "roughness_peak_s": (0.0, 100.0),
    "warmup_s": (0.0, 10.0),
    "max_velocity_gap_s": (0.001, 10.0),
    "history_s": (0.1, 600.0),
    "max_pending": (1, 1024),
    "max_lead_s": (0.0, 60.0),
    "restart_jump_s": (0.01, 3600.0),
    "setpoint_delay_s": (0.0, 1.0),
    "setpoint_delay_spread_s": (0.0, 1.0),
    "xy_unsaturated_mps2": (0.0, 100.0),
    "thrust_clear_min_mps2": (0.0, 100.0),
    "thrust_clear_max_mps2": (0.0, 100.0),
    "max_setpoints": (2, 100000),
}


@dataclass(frozen=True)
class ObserverConfig:
    """PX4's loop rate and limits the interval rests on, and the observer's own settings."""

    loop_rate_hz: float = 250.0  # mc_pos_control's rate, one tick per estimate (SIH: 250)
    xy_vel_max_mps: float = 12.0  # MPC_XY_VEL_MAX: bound on |v_sp| horizontally
    z_vel_max_up_mps: float = 3.0  # MPC_Z_VEL_MAX_UP
    z_vel_max_dn_mps: float = 1.5  # MPC_Z_VEL_MAX_DN
    tilt_max_deg: float = 45.0  # MPC_TILTMAX_AIR: horizontal prior g tan(tilt)
    # hover-thrust updates folded into the vertical integral (measured on SIH <= 0.42 / s)
    z_integral_drift_mps3: float = 1.0
    stamp_resolution_s: float = 0.001  # time_boot_ms truncates to the millisecond
    stamp_skew_s: float = 0.002  # a setpoint's stamp may trail its estimate sample this much
    coverage: float = 4.5  # standard deviations of the random parts in the half-width
    roughness_tau_s: float = 2.0  # long average of the velocity roughness q
    roughness_peak_s: float = 0.5  # window of the short average's peak
    warmup_s: float = 0.3  # velocity history needed before the first reconstruction
    max_velocity_gap_s: float = 0.15  # a longer gap restarts the derivative filter
    history_s: float = 5.0  # velocity history kept, at the loop rate (growth with age)
    max_pending: int = 16  # targets waiting for their velocity sample
    max_lead_s: float = 0.5  # a target stamped further ahead of the newest velocity: absurd
    restart_jump_s: float = 1.0  # a velocity this much older than the newest: a new time base
    # Dead reckoning with the sent setpoint (module docstring, "Dead reckoning"):
    setpoint_delay_s: float = 0.01  # from the sent stamp (vehicle time) to PX4's first use
    # +- around it: the link, PX4's next tick, the time alignment, one lost setpoint period
    setpoint_delay_spread_s: float = 0.05
    # PX4's thrust limits cannot clip a specific thrust demand between these (m/s^2): its
    # minimum MPC_THR_MIN 0.12 is 0.12 g / hover, 2.4 at SIH's hover 0.49 (3.9 at 0.3); its
    # maximum, with MPC_THR_XY_MARG, 0.95 g / hover, 19 at 0.49 (13.3 at 0.7)
    thrust_clear_min_mps2: float = 4.0
    # above this horizontal demand the integral may also stop: PX4 v1.16 SIH's is seen to
    # in the first ~0.3 s of 3-5 m/s steps (|a_xy| 5-9.4 m/s^2), where the model of its
    # anti-windup (the shim's) still integrates at K_i x 3.5 m/s
    xy_unsaturated_mps2: float = 3.0
    thrust_clear_max_mps2: float = 13.0
    max_setpoints: int = 4096  # sent setpoints kept (changes only)

    def __post_init__(self) -> None:
        for f in fields(self):
            _check(self, f.name, *_CONFIG_RANGES[f.name])
        object.__setattr__(self, "max_pending", int(self.max_pending))
        object.__setattr__(self, "max_setpoints", int(self.max_setpoints))
        window = self.stamp_skew_s + self.stamp_resolution_s
        if window >= 1.0 / self.loop_rate_hz:
            raise ValueError(
                f"ObserverConfig.stamp_skew_s + stamp_resolution_s = {window!r} s: accepted "
                f"range [0, {1.0 / self.loop_rate_hz!r}) (less than a loop tick, "
                "1 / loop_rate_hz, so that one estimate sample at most lies in the window)"
            )

    @property
    def prior_mps2(self) -> np.ndarray:
        """Per-axis bound on |I| (NED): g tan(tilt_max) horizontally, g vertically."""
        xy = GRAVITY_MPS2 * math.tan(math.radians(self.tilt_max_deg))
        return np.array([xy, xy, GRAVITY_MPS2])


@dataclass(frozen=True)
class IntegralEstimate:
    """The integral at ``stamp_s``: per NED axis the true value lies in center +- half_width.

    ``age_s``: time from the newest reconstruction (inf: none yet). An unknown axis has
    center 0 and half-width inf.
    """

    stamp_s: float
    center_ned_mps2: np.ndarray
    half_width_mps2: np.ndarray
    age_s: float

    @property
    def known(self) -> bool:
        return bool(np.all(np.isfinite(self.half_width_mps2)))

    @property
    def center_core_mps2(self) -> np.ndarray:
        """The center in the core frame (z-up: x north, y west)."""
        return ned_to_core_vector(self.center_ned_mps2)

    @property
    def bound_mps2(self) -> float:
        """One half-width for all axes (the largest), as ``VehicleState`` carries it."""
        return float(np.max(self.half_width_mps2))

    @property
    def half_width_core_mps2(self) -> np.ndarray:
        """The per-axis half-widths in the core frame's axis order (x, y, z: the same
        magnitudes, the axes only change sign)."""
        return self.half_width_mps2.copy()


@dataclass(frozen=True)
class Reconstruction:
    """One evaluation of (1) on its own: the integral at ``stamp_s`` (NED; NaN on an axis not
    velocity-controlled) and its base half-width, before any intersection."""

    stamp_s: float
    integral_ned_mps2: np.ndarray
    half_width_mps2: np.ndarray


class _VelocityHistory:
    """Velocity samples (stamp, v NED), PX4's filtered derivative at each, the roughness in
    force and the cumulative growth of the half-width, in arrays compacted when full."""

    def __init__(self, capacity: int) -> None:
        self.capacity = max(int(capacity), 16)
        self.t = np.zeros(self.capacity)
        self.v = np.zeros((self.capacity, 3))
        self.y = np.zeros((self.capacity, 3))
        self.q = np.zeros((self.capacity, 3))
        self.c = np.zeros((self.capacity, 3))  # integral of K_i e_max (+ drift), m/s^2
        self.p = np.full((self.capacity, 3), math.nan)  # position estimate (NaN: not given)
        self.n = 0
        self.segment_start = 0  # first index of the current gap-free segment

    def clear(self) -> None:
        self.n = 0
        self.segment_start = 0

    @property
    def newest_s(self) -> float:
        return float(self.t[self.n - 1]) if self.n else -math.inf

    def append(self, t, v, y, q, c, p) -> None:
        if self.n == self.capacity:
            keep = self.capacity // 2
            drop = self.n - keep
            for a in (self.t, self.v, self.y, self.q, self.c, self.p):
                a[:keep] = a[drop : self.n]
            self.n = keep
            self.segment_start = max(0, self.segment_start - drop)
        k = self.n
        self.t[k], self.v[k], self.y[k], self.q[k], self.c[k] = t, v, y, q, c
        self.p[k] = p
        self.n += 1


@dataclass(frozen=True)
class _Sent:
    """A setpoint Backstop sent: in force at PX4 from ``start_s`` (nominally), of ``kind``
    (_VELOCITY: v_sp NED; _HOLD: the point NED; _UNKNOWN: PX4 flies its own)."""

    start_s: float
    kind: int
    vec: np.ndarray


@dataclass
class _DeadReckoning:
    """The dead-reckoned interval from the reconstruction at ``anchor_s`` to ``t_s``: the
    nominal ends ``lo``/``hi`` (through PX4's clamps), the variance sum of the estimate
    between samples (``var``, (m/s)^2 s^2 per axis, times K_i^2 later) and the deterministic
    widening ``det`` (m/s^2)."""

    anchor_s: float
    t_s: float
    lo: np.ndarray
    hi: np.ndarray
    var: np.ndarray
    det: np.ndarray


class IntegralObserver:
    """Reconstructs PX4's velocity integral with an interval (see the module docstring).

    Feed :meth:`on_velocity` every velocity estimate and :meth:`on_target` every
    POSITION_TARGET_LOCAL_NED (vehicle time base, NED); :meth:`estimate` gives the integral
    at a state's stamp. Counters in :attr:`counters`.
    """

    COUNTERS = (
        "velocities",
        "targets",
        "reconstructed",
        "rejected_non_finite",
        "rejected_absurd",
        "rejected_out_of_order",
        "unmatched",
        "warming_up",
        "velocity_gaps",
        "inconsistent",
        "resets",
        "setpoints",
        "rejected_setpoints",
    )

    def __init__(
        self, gains: VelocityPidGains | None = None, config: ObserverConfig | None = None
    ) -> None:
        self.gains = gains if gains is not None else VelocityPidGains()
        self.config = config if config is not None else ObserverConfig()
        g, c = self.gains, self.config
        self._p, self._i, self._d = g.p, g.i, g.d
        self._dt = 1.0 / c.loop_rate_hz
        rc = 1.0 / (2.0 * math.pi * g.veld_lp_hz) if g.veld_lp_hz > 0.0 else 0.0
        self._alpha = self._dt / (rc + self._dt)
        self._beta = 1.0 - self._alpha
        # the discrete filter's time constant (0: memoryless, MPC_VELD_LP = 0)
        self._tau = -self._dt / math.log(self._beta) if self._beta > 0.0 else 0.0
        self._prior = c.prior_mps2
        self._lim = np.array(
            [c.xy_vel_max_mps, c.xy_vel_max_mps, max(c.z_vel_max_up_mps, c.z_vel_max_dn_mps)]
        )
        # the horizontal tracking anti-windup's input stays below 2 a_max / P
        self._e_floor = np.array([2.0 * self._prior[0] / self._p[0]] * 2 + [0.0])
        self._drift = np.array([0.0, 0.0, c.z_integral_drift_mps3])
        self._pos_p = g.pos_p
        self._tan_tilt = math.tan(math.radians(c.tilt_max_deg))
        self._g = GRAVITY_MPS2
        self._hist = _VelocityHistory(int(math.ceil(c.history_s * c.loop_rate_hz)))
        # the sent setpoints (changes only): (in force from, kind, vector, flown)
        self._sent: deque[_Sent] = deque(maxlen=c.max_setpoints)
        self._pending: deque[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = deque()
        self.counters: dict[str, int] = dict.fromkeys(self.COUNTERS, 0)
        self._clear()

    def _clear(self) -> None:
        self.last_reconstruction: Reconstruction | None = None
        self._hist.clear()
        self._pending.clear()
        self._q_long = np.full(3, _Q_FLOOR)
        self._q_short = np.full(3, _Q_FLOOR)
        self._q_peaks: deque[tuple[float, np.ndarray]] = deque()
        self._last_target_s = -math.inf
        self._rec_t = math.nan
        self._rec_c = np.zeros(3)
        self._rec_b = np.full(3, math.inf)
        self._sent.clear()
        self._dr_cache: _DeadReckoning | None = None

    # ------------------------------------------------------------------ input
    def reset(self) -> None:
        """Forget everything (the autopilot rebooted: its time base and integral restarted)."""
        self._clear()
        self.counters["resets"] += 1

    def on_velocity(self, stamp_s: float, velocity_ned_mps, position_ned_m=None) -> bool:
        """A velocity estimate (NED, m/s) at ``stamp_s``, with the position estimate (NED, m;
        needed to dead-reckon through a position hold); False (counted) if rejected."""
        try:
            t = float(stamp_s)
            v = np.array(velocity_ned_mps, dtype=np.float64).reshape(3)
            p = np.full(3, math.nan)
            if position_ned_m is not None:
                p = np.array(position_ned_m, dtype=np.float64).reshape(3)
        except (TypeError, ValueError):
            self.counters["rejected_non_finite"] += 1
            return False
        if not np.all(np.isfinite(p)) or np.any(np.abs(p) > _ABSURD_POSITION_M):
            p = np.full(3, math.nan)  # the velocity is still good: only the hold is not
        if not (math.isfinite(t) and np.all(np.isfinite(v))):
            self.counters["rejected_non_finite"] += 1
            return False
        if np.any(np.abs(v) > _ABSURD_VELOCITY_MPS):
            self.counters["rejected_absurd"] += 1
            return False
        newest = self._hist.newest_s
        if t <= newest:
            if newest - t <= self.config.restart_jump_s:
                self.counters["rejected_out_of_order"] += 1
                return False
            self.reset()  # the time base went back by more than a jitter: a new one
        self.counters["velocities"] += 1
        self._add_velocity(t, v, p)
        self._process_pending()
        return True

    def on_sent(
        self,
        stamp_s: float,
        velocity_ned_mps=None,
        hold_position_ned_m=None,
        flown: bool = True,
    ) -> bool:
        """What Backstop sent PX4 at ``stamp_s`` (vehicle time): a velocity setpoint (NED,
        m/s) or a hold of ``hold_position_ned_m`` (NED, m; position only, no feed-forward).
        ``flown``: PX4 flies it (offboard); False: PX4 flies its own setpoints, unknown here.
        The integral is dead-reckoned with it between reconstructions (module docstring).
        False (counted) if rejected; a repeat of the setpoint in force is not stored."""
        try:
            t = float(stamp_s)
            if hold_position_ned_m is not None:
                kind, vec = _HOLD, np.array(hold_position_ned_m, dtype=np.float64).reshape(3)
            elif velocity_ned_mps is not None:
                kind, vec = _VELOCITY, np.array(velocity_ned_mps, dtype=np.float64).reshape(3)
            else:
                kind, vec = _UNKNOWN, np.zeros(3)
        except (TypeError, ValueError):
            self.counters["rejected_setpoints"] += 1
            return False
        limit = _ABSURD_POSITION_M if kind == _HOLD else _ABSURD_VELOCITY_MPS
        if not (math.isfinite(t) and np.all(np.isfinite(vec))) or np.any(np.abs(vec) > limit):
            self.counters["rejected_setpoints"] += 1
            return False
        if not flown:
            kind, vec = _UNKNOWN, np.zeros(3)
        start = t + self.config.setpoint_delay_s
        last = self._sent[-1] if self._sent else None
        if last is not None and start <= last.start_s:
            self.counters["rejected_setpoints"] += 1
            return False
        self.counters["setpoints"] += 1
        if last is not None and last.kind == kind and np.array_equal(last.vec, vec):
            return True
        self._sent.append(_Sent(start, kind, vec))
        cache = self._dr_cache
        if cache is not None and start - self.config.setpoint_delay_spread_s <= cache.t_s:
            self._dr_cache = None  # it changes what the cache has integrated
        return True

    def on_target(
        self,
        stamp_s: float,
        velocity_sp_ned_mps,
        acceleration_sp_ned_mps2,
        feedforward_bound_mps2=0.0,
    ) -> bool:
        """PX4's POSITION_TARGET_LOCAL_NED at ``stamp_s``: velocity and acceleration setpoints
        (NED; NaN on an axis it does not control). ``feedforward_bound_mps2`` (scalar or per
        axis) bounds the acceleration feed-forward inside ``a_sp``. False (counted) if
        rejected; reconstructed as soon as its velocity sample is known."""
        try:
            t = float(stamp_s)
            vsp = np.array(velocity_sp_ned_mps, dtype=np.float64).reshape(3)
            asp = np.array(acceleration_sp_ned_mps2, dtype=np.float64).reshape(3)
            ffb = np.broadcast_to(np.asarray(feedforward_bound_mps2, dtype=np.float64), 3).copy()
        except (TypeError, ValueError):
            self.counters["rejected_non_finite"] += 1
            return False
        if not math.isfinite(t) or np.isinf(vsp).any() or np.isinf(asp).any():
            self.counters["rejected_non_finite"] += 1
            return False
        if not np.all(np.isfinite(ffb)):
            self.counters["rejected_non_finite"] += 1
            return False
        newest = self._hist.newest_s
        if (
            t < 0.0
            or np.any(ffb < 0.0)
            or np.any(np.abs(vsp[np.isfinite(vsp)]) > _ABSURD_VELOCITY_MPS)
            or np.any(np.abs(asp[np.isfinite(asp)]) > _ABSURD_ACCELERATION_MPS2)
            or (math.isfinite(newest) and t > newest + self.config.max_lead_s)
        ):
            self.counters["rejected_absurd"] += 1
            return False
        if t <= self._last_target_s:
            self.counters["rejected_out_of_order"] += 1
            return False
        self._last_target_s = t
        self.counters["targets"] += 1
        self._pending.append((t, vsp, asp, ffb))
        while len(self._pending) > self.config.max_pending:
            self._pending.popleft()
            self.counters["unmatched"] += 1
        self._process_pending()
        return True

    # ------------------------------------------------------------------ output
    def estimate(self, stamp_s: float) -> IntegralEstimate:
        """The integral and its per-axis half-width at ``stamp_s`` (vehicle time)."""
        t = float(stamp_s)
        if not (math.isfinite(t) and math.isfinite(self._rec_t)):
            return IntegralEstimate(t, np.zeros(3), np.full(3, math.inf), math.inf)
        lo, hi = self._clip(*self._interval_at(t))
        known = np.isfinite(self._rec_b)
        center = np.where(known, 0.5 * (lo + hi), 0.0)
        # rounded outward: an integral on the prior's edge (PX4's vertical clamp) stays inside
        half = np.where(known, 0.5 * (hi - lo) + _ROUND_OUT_MPS2, math.inf)
        return IntegralEstimate(t, center, half, abs(t - self._rec_t))

    @property
    def newest_velocity_s(self) -> float:
        return self._hist.newest_s

    @property
    def reconstruction_s(self) -> float:
        """Stamp of the newest reconstruction (NaN: none yet)."""
        return self._rec_t

    # ------------------------------------------------------------------ the velocity side
    def _rate(self, v: np.ndarray) -> np.ndarray:
        """Bound on |dI/dt| per NED axis at velocity ``v``: K_i e_max (+ vertical drift)."""
        c = self.config
        e = np.array(
            [
                c.xy_vel_max_mps + abs(v[0]),
                c.xy_vel_max_mps + abs(v[1]),
                max(c.z_vel_max_up_mps + v[2], c.z_vel_max_dn_mps - v[2], 0.0),
            ]
        )
        return self._i * np.maximum(e, self._e_floor) + self._drift

    def _rate_any(self, v: np.ndarray, extra_s: float) -> np.ndarray:
        """The rate bound for any velocity within ``extra_s`` of ``v`` (the speed changes by
        at most the prior's acceleration): outside the history."""
        speed = np.abs(v) + self._prior * extra_s
        return self._i * np.maximum(self._lim + speed, self._e_floor) + self._drift

    def _add_velocity(self, t: float, v: np.ndarray, p: np.ndarray) -> None:
        h = self._hist
        if not h.n:
            h.append(t, v, np.zeros(3), self._q_now(), np.zeros(3), p)
            h.segment_start = 0
            return
        k = h.n - 1
        step = t - h.t[k]
        cum = h.c[k] + np.maximum(self._rate(h.v[k]), self._rate(v)) * step
        if step > self.config.max_velocity_gap_s:
            # Too long to interpolate across: the derivative filter starts again; the growth
            # integral goes on, with the larger of the two rates over the gap.
            self.counters["velocity_gaps"] += 1
            h.append(t, v, np.zeros(3), self._q_now(), cum, p)
            h.segment_start = h.n - 1
            return
        s = (v - h.v[k]) / step
        y = s + (h.y[k] - s) * self._decay(step)
        if k - 1 >= h.segment_start:
            h1 = h.t[k] - h.t[k - 1]
            z = (v - h.v[k]) - (step / h1) * (h.v[k] - h.v[k - 1])
            self._update_roughness(t, step, z * z / (step * (1.0 + step / h1)))
        h.append(t, v, y, self._q_now(), cum, p)

    def _update_roughness(self, t: float, dt: float, q_sample: np.ndarray) -> None:
        c = self.config
        self._q_long += (1.0 - math.exp(-dt / c.roughness_tau_s)) * (q_sample - self._q_long)
        a_short = 1.0 - math.exp(-dt / max(4.0 * dt, 0.05))  # a few samples
        self._q_short += a_short * (q_sample - self._q_short)
        # the short average's peak over the last roughness_peak_s, in a few buckets
        width = c.roughness_peak_s / _PEAK_BUCKETS
        if self._q_peaks and t < self._q_peaks[-1][0] + width:
            np.maximum(self._q_peaks[-1][1], self._q_short, out=self._q_peaks[-1][1])
        else:
            self._q_peaks.append((t, self._q_short.copy()))
        while self._q_peaks and self._q_peaks[0][0] < t - c.roughness_peak_s - width:
            self._q_peaks.popleft()

    def _q_now(self) -> np.ndarray:
        q = np.maximum(self._q_long, _Q_FLOOR)
        for _, peak in self._q_peaks:
            np.maximum(q, peak, out=q)
        return q

    def _decay(self, duration_s: float) -> float:
        """beta^(duration / dt): PX4's discrete filter's memory after ``duration_s``."""
        if self._beta <= 0.0:
            return 0.0
        return math.exp(-duration_s / self._tau)

    # ------------------------------------------------------------------ reconstruction
    def _process_pending(self) -> None:
        h = self._hist
        c = self.config
        while self._pending:
            t, vsp, asp, ffb = self._pending[0]
            lo_w = t - c.stamp_skew_s - _STAMP_EPS_S
            hi_w = t + c.stamp_resolution_s + _STAMP_EPS_S
            sample = self._sample_in_window(lo_w, hi_w)
            if sample is None and h.newest_s < hi_w:
                return  # its velocity has not arrived yet
            self._pending.popleft()
            self._reconstruct(vsp, asp, ffb, sample, 0.5 * (lo_w + hi_w))

    def _sample_in_window(self, lo_w: float, hi_w: float) -> int | None:
        h = self._hist
        if not h.n:
            return None
        k = h.segment_start + int(np.searchsorted(h.t[h.segment_start : h.n], lo_w))
        return k if k < h.n and h.t[k] <= hi_w else None

    def _state_at(self, t: float) -> tuple[np.ndarray, np.ndarray, int, float] | None:
        """(v, y, j, f) at ``t`` in the current segment, in interval j at fraction f."""
        h = self._hist
        lo = h.segment_start
        if h.n - lo < 2 or t < h.t[lo] or t > h.t[h.n - 1]:
            return None
        j = min(lo + int(np.searchsorted(h.t[lo : h.n], t, side="right")) - 1, h.n - 2)
        L = h.t[j + 1] - h.t[j]
        u = t - h.t[j]
        s = (h.v[j + 1] - h.v[j]) / L
        return h.v[j] + s * u, s + (h.y[j] - s) * self._decay(u), j, u / L

    def _reconstruct(self, vsp, asp, ffb, sample: int | None, t_mid: float) -> None:
        h = self._hist
        c = self.config
        if sample is not None:  # the loop's own estimate sample
            j, f, t_at = sample, 0.0, float(h.t[sample])
            v, y = h.v[j], h.y[j]
            timing, var_v = 0.0, 0.0
        else:
            st = self._state_at(t_mid)
            if st is None:
                self.counters["unmatched"] += 1
                return
            v, y, j, f = st
            t_at = t_mid
            timing = 0.5 * (c.stamp_resolution_s + c.stamp_skew_s)
            var_v = (h.t[j + 1] - h.t[j]) * f * (1.0 - f) + timing
        span = t_at - h.t[h.segment_start]
        if span < c.warmup_s or h.n - h.segment_start < 3:
            self.counters["warming_up"] += 1
            return
        rec = integral_from_setpoints(asp, vsp, v, y, self._p, self._d)  # (1)
        observed = np.isfinite(rec)
        if not observed.any():
            return  # nothing velocity-controlled: nothing learnt
        q = h.q[min(j + 1, h.n - 1)]
        slope = np.zeros(3)  # steepest neighbouring slope, for the timing terms
        for a in (j - 1, j):
            if a >= h.segment_start and a + 1 < h.n:
                slope = np.maximum(slope, np.abs(h.v[a + 1] - h.v[a]) / (h.t[a + 1] - h.t[a]))
        y_rate = (slope + np.abs(y)) / self._tau if self._tau > 0.0 else slope / self._dt
        k = c.coverage
        base = (
            self._p * (slope * timing + k * np.sqrt(q * var_v))
            + self._d * (y_rate * timing + k * np.sqrt(q * self._deriv_variance_factor(t_at, j, f)))
            + self._d * _Y_MAX_MPS2 * self._decay(span)
            + self._rate(v) * (self._dt + timing)
            + ffb
            + _BASE_FLOOR_MPS2
        )
        self.last_reconstruction = Reconstruction(t_at, rec, np.where(observed, base, math.inf))
        # this reconstruction, intersected with the previous interval grown to its stamp
        lo_p, hi_p = np.full(3, -math.inf), np.full(3, math.inf)
        if math.isfinite(self._rec_t):
            lo_p, hi_p = self._interval_at(t_at)
        lo_n, hi_n = rec - base, rec + base
        lo = np.where(observed, np.maximum(lo_n, lo_p), lo_p)
        hi = np.where(observed, np.minimum(hi_n, hi_p), hi_p)
        disjoint = observed & (lo > hi)
        if disjoint.any():
            self.counters["inconsistent"] += 1
            lo, hi = np.where(disjoint, lo_n, lo), np.where(disjoint, hi_n, hi)
        known = np.isfinite(lo) & np.isfinite(hi)
        lo, hi = self._clip(np.where(known, lo, 0.0), np.where(known, hi, 0.0))
        self._rec_c = np.where(known, 0.5 * (lo + hi), 0.0)
        self._rec_b = np.where(known, 0.5 * (hi - lo), math.inf)
        self._rec_t = t_at
        self._dr_cache = None
        self.counters["reconstructed"] += 1

    def _deriv_variance_factor(self, t: float, j: int, f: float) -> float:
        """G, with var(y error) = G q at ``t`` (in interval j at fraction f; f = 0: on
        sample j): the Brownian-bridge variance of the filter's tick weights, summed over the
        intervals the filter still remembers (``_WEIGHT_HORIZON`` time constants)."""
        h = self._hist
        total = 0.0
        if f > 0.0:  # the part [t_j, t] of the bridge [t_j, t_j+1]
            span = t - h.t[j]
            part = self._bridge_sums(np.zeros(1), np.array([span]), h.t[j + 1] - h.t[j])
            total += float(part[0])
        if self._beta <= 0.0:  # memoryless: only the newest tick, in the newest interval
            first = max(j - 1, h.segment_start)
        else:
            oldest = t - _WEIGHT_HORIZON * self._tau
            first = h.segment_start + int(np.searchsorted(h.t[h.segment_start : j + 1], oldest))
            first = max(first - 1, h.segment_start)
        if j > first:
            ends = h.t[first + 1 : j + 1]
            spans = ends - h.t[first:j]
            total += float(np.sum(self._bridge_sums(t - ends, spans, spans)))
        return (self._alpha / self._dt) ** 2 * self._dt * total

    def _bridge_sums(self, d_end: np.ndarray, span: np.ndarray, bridge) -> np.ndarray:
        """S2 - S1^2 / m of the tick weights beta^(age / dt) over ``span`` seconds ending
        ``d_end`` before the query, inside a bridge of ``bridge`` seconds (m = bridge / dt)."""
        dt, beta = self._dt, self._beta
        n = np.maximum(span / dt, 1e-9)
        m = np.maximum(np.asarray(bridge) / dt, 1.0)
        if beta <= 0.0:  # memoryless: only the newest tick counts
            s1 = s2 = np.where(d_end <= 0.0, 1.0, 0.0)
        else:
            w0 = beta ** (d_end / dt)
            s1 = w0 * (1.0 - beta**n) / (1.0 - beta)
            s2 = w0 * w0 * (1.0 - beta ** (2.0 * n)) / (1.0 - beta * beta)
        return np.maximum(s2 - s1 * s1 / m, 0.0)

    # ------------------------------------------------------------------ dead reckoning
    def _interval_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The interval (lo, hi), before the prior box, at ``t``: from the newest
        reconstruction dead-reckoned with the sent setpoints (module docstring); before it,
        the hard growth backwards."""
        lo0, hi0 = self._rec_c - self._rec_b, self._rec_c + self._rec_b
        if t < self._rec_t:
            grow = self._growth(self._rec_t, t)
            return lo0 - grow, hi0 + grow
        st = self._dr_cache
        if st is None or st.anchor_s != self._rec_t or st.t_s > t:
            st = self._dr_start(lo0, hi0)
        upto = min(t, self._hist.newest_s)
        if upto > st.t_s:
            st = self._dr_advance(st, upto)
            self._dr_cache = st
        lo, hi, det = st.lo.copy(), st.hi.copy(), st.det.copy()
        if t > st.t_s:  # past the newest velocity sample: the hard bound
            h = self._hist
            extra = t - st.t_s
            g = self._rate_any(h.v[h.n - 1], extra) * extra
            lo -= g
            hi += g
        # changes whose nominal start is later but may already be in force
        spread = self.config.setpoint_delay_spread_s
        for k in self._sent_between(t, t + spread):
            det += self._change_term(k, t)
        known = np.isfinite(self._rec_b)
        lo, hi = np.where(known, lo, 0.0), np.where(known, hi, 0.0)
        mid = 0.5 * (lo + hi)
        half = 0.5 * (hi - lo) + self.config.coverage * self._i * np.sqrt(st.var) + det
        return np.where(known, mid - half, -math.inf), np.where(known, mid + half, math.inf)

    def _dr_start(self, lo0: np.ndarray, hi0: np.ndarray) -> _DeadReckoning:
        t0 = self._rec_t
        det = np.zeros(3)
        for k in self._sent_between(t0 - self.config.setpoint_delay_spread_s, t0):
            det += self._change_term(k, t0)  # a change just before may not be in force yet
        return _DeadReckoning(t0, t0, lo0.copy(), hi0.copy(), np.zeros(3), det)

    def _sent_between(self, a: float, b: float) -> range:
        """Indices of the sent setpoints starting in (a, b]."""
        starts = [s.start_s for s in self._sent]
        return range(bisect.bisect_right(starts, a), bisect.bisect_right(starts, b))

    def _sent_at(self, t: float) -> _Sent | None:
        starts = [s.start_s for s in self._sent]
        k = bisect.bisect_right(starts, t) - 1
        return self._sent[k] if k >= 0 else None

    def _change_term(self, k: int, t: float) -> np.ndarray:
        """The widening for the sent setpoint k's start being uncertain by the delay spread:
        K_i |v_sp(new) - v_sp(old)| x spread (the hard rate over twice the spread if either
        is unknown to us)."""
        spread = self.config.setpoint_delay_spread_s
        v, p, _, _ = self._at(t)
        new = self._sent[k]
        old = self._sent[k - 1] if k > 0 else None
        a = self._setpoint_velocity(new, p)
        b = None if old is None else self._setpoint_velocity(old, p)
        if a is None or b is None:
            return self._rate(v) * 2.0 * spread
        return self._i * np.abs(a - b) * spread

    def _setpoint_velocity(self, sent: _Sent | None, p: np.ndarray) -> np.ndarray | None:
        """PX4's velocity setpoint for ``sent`` at position ``p``, limited as PX4 limits it
        (horizontal norm MPC_XY_VEL_MAX, vertical [-MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN]);
        None if unknown."""
        if sent is None or sent.kind == _UNKNOWN:
            return None
        if sent.kind == _HOLD:
            if not np.all(np.isfinite(p)):
                return None
            v = self._pos_p * (sent.vec - p)
        else:
            v = sent.vec.copy()
        c = self.config
        n = math.hypot(v[0], v[1])
        if n > c.xy_vel_max_mps:
            v[0:2] *= c.xy_vel_max_mps / n
        v[2] = min(max(v[2], -c.z_vel_max_up_mps), c.z_vel_max_dn_mps)
        return v

    def _at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """(v, p, y, j) at ``t`` by linear interpolation in history interval j (j = -1:
        outside the history or across a gap: v, p the nearest sample's, y 0)."""
        h = self._hist
        if h.n < 2 or t < h.t[0] or t > h.t[h.n - 1]:
            k = 0 if h.n and t < h.t[0] else h.n - 1
            return h.v[k].copy(), h.p[k].copy(), np.zeros(3), -1
        j = min(int(np.searchsorted(h.t[: h.n], t, side="right")) - 1, h.n - 2)
        span = h.t[j + 1] - h.t[j]
        if span > self.config.max_velocity_gap_s:
            return h.v[j].copy(), h.p[j].copy(), np.zeros(3), -1
        u = t - h.t[j]
        f = u / span
        s = (h.v[j + 1] - h.v[j]) / span
        v = h.v[j] + s * u
        p = h.p[j] + f * (h.p[j + 1] - h.p[j])
        return v, p, s + (h.y[j] - s) * self._decay(u), j

    def _input(self, e: np.ndarray, integral: np.ndarray, y: np.ndarray):
        """PX4's integrator input for velocity error ``e`` at each of the integrals
        ``integral`` (m, 3; derivative state ``y``), as the shim and the model (deviation
        12) compute it: the tracking anti-windup e - (2 / P)(a_sp - a_produced)
        horizontally, a_produced along a_sp with magnitude (g - a_z) tan(tilt), tilt =
        atan(|a_xy| / g) limited to MPC_TILTMAX_AIR (the hover thrust cancels). Returns the
        inputs (m, 3), which of them may also be 0 horizontally (above
        ``xy_unsaturated_mps2``: measured on PX4 SIH), and whether a thrust limit may act at
        any (specific thrust outside the clear range: the vertical integral may freeze, the
        horizontal output be clipped)."""
        c = self.config
        g = self._g
        acc = self._p * e + integral - self._d * y
        h = np.hypot(acc[:, 0], acc[:, 1])
        tan_eff = np.minimum(h / g, self._tan_tilt)
        produced = np.maximum(g - acc[:, 2], 0.0) * tan_eff
        out = np.broadcast_to(e, acc.shape).copy()
        arw = 2.0 / self._p[0]
        wind = (h > produced) & (h > 0.0)
        scale = np.where(wind, arw * (1.0 - produced / np.where(h > 0.0, h, 1.0)), 0.0)
        out[:, 0:2] -= scale[:, None] * acc[:, 0:2]
        may_stop = h > c.xy_unsaturated_mps2
        specific = (g - acc[:, 2]) * np.sqrt(1.0 + tan_eff * tan_eff)
        limited = bool(
            np.any((specific < c.thrust_clear_min_mps2) | (specific > c.thrust_clear_max_mps2))
        )
        return out, may_stop, limited

    def _increment(self, ea, eb, ya, yb, lo, hi, span):
        """Bounds of the integral's change over a piece of ``span`` s with velocity errors
        ea, eb at its ends, for any integral in [lo, hi]: the input evaluated at the box's
        center and corners (it is smooth in the integral away from the tilt limit's corner;
        a box wider than _CORNER_MAX_MPS2 is not trusted to it), trapezoidal in time."""
        finite = np.isfinite(lo) & np.isfinite(hi)
        half = np.where(finite, 0.5 * (hi - lo), math.inf)
        mid = np.where(finite, 0.5 * (lo + hi), 0.0)
        wide = not np.all(half <= _CORNER_MAX_MPS2)
        pts = mid[None, :] if wide else mid + np.where(finite, half, 0.0) * _CORNERS
        ends = []
        limited = wide
        for e, y in ((ea, ya), (eb, yb)):
            u, may_stop, lim = self._input(e, pts, y)
            limited |= lim
            u_lo, u_hi = u.min(axis=0), u.max(axis=0)
            if may_stop.any():  # PX4's horizontal integral may stop there
                u_lo[0:2] = np.minimum(u_lo[0:2], 0.0)
                u_hi[0:2] = np.maximum(u_hi[0:2], 0.0)
            ends.append((u_lo, u_hi))
        k = self._i * span * 0.5
        d_lo = k * (ends[0][0] + ends[1][0])
        d_hi = k * (ends[0][1] + ends[1][1])
        if limited:
            # a thrust limit may act: horizontally |input| <= max(|e|, 2 a_max / P) (the
            # tracking anti-windup), vertically the integral may freeze
            e_max = np.maximum(np.maximum(np.abs(ea), np.abs(eb)), self._e_floor)
            d_lo[0:2] = np.minimum(d_lo[0:2], -(self._i * e_max * span)[0:2])
            d_hi[0:2] = np.maximum(d_hi[0:2], (self._i * e_max * span)[0:2])
            d_lo[2], d_hi[2] = min(d_lo[2], 0.0), max(d_hi[2], 0.0)
        return d_lo, d_hi

    def _dr_advance(self, st: _DeadReckoning, t1: float) -> _DeadReckoning:
        """Integrate dI/dt = K_i (v_sp - v) from ``st.t_s`` to ``t1`` (<= the newest
        velocity sample), piece by piece between velocity samples and setpoint starts."""
        h = self._hist
        c = self.config
        lo, hi, var, det = st.lo.copy(), st.hi.copy(), st.var.copy(), st.det.copy()
        starts = [s.start_s for s in self._sent]
        a = st.t_s
        g = self._g
        while a < t1:
            k = int(np.searchsorted(h.t[: h.n], a, side="right"))
            r = bisect.bisect_right(starts, a)
            b = min(t1, h.t[k] if k < h.n else math.inf, starts[r] if r < len(starts) else math.inf)
            span = b - a
            va, pa, ya, ja = self._at(a)
            vb, pb, yb, jb = self._at(b)
            j = ja if ja >= 0 else jb
            sent = self._sent[r - 1] if r > 0 else None
            vsp_a = self._setpoint_velocity(sent, pa)
            vsp_b = self._setpoint_velocity(sent, pb)
            if j < 0 or ja != jb and min(ja, jb) < 0 or vsp_a is None or vsp_b is None:
                grow = np.maximum(self._rate(va), self._rate(vb)) * span
                lo -= grow
                hi += grow
            else:
                ea, eb = vsp_a - va, vsp_b - vb
                d_lo, d_hi = self._increment(ea, eb, ya, yb, lo, hi, span)
                lo += d_lo
                hi += d_hi
                # the estimate between samples: a Brownian bridge of intensity q, whose
                # integral over the piece has variance q span^3 / 12
                q = h.q[min(j + 1, h.n - 1)]
                var += q * span**3 / 12.0
                # PX4 integrates per tick (rectangles): |de| dt / 2 over the piece
                det += self._i * np.abs(eb - ea) * (0.5 * self._dt)
                if sent.kind == _HOLD:  # the position between samples, through MPC_*_P
                    eps_p = span * np.abs(vb - va) / 8.0 + c.coverage * np.sqrt(q * span**3 / 12.0)
                    det += self._i * self._pos_p * eps_p * span
                det[2] += c.z_integral_drift_mps3 * span
            # PX4's vertical clamp |I_z| <= g (monotone: each end through it)
            lo[2] = min(max(lo[2], -g), g)
            hi[2] = min(max(hi[2], -g), g)
            if r < len(starts) and b == starts[r]:
                det += self._change_term(r, b)
            a = b
        return _DeadReckoning(st.anchor_s, t1, lo, hi, var, det)

    # ------------------------------------------------------------------ the interval
    def _clip(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Intersect with the prior box; an interval wholly outside it becomes the prior."""
        lo = np.maximum(lo, -self._prior)
        hi = np.minimum(hi, self._prior)
        outside = lo > hi
        return np.where(outside, -self._prior, lo), np.where(outside, self._prior, hi)

    def _growth(self, t0: float, t1: float) -> np.ndarray:
        """The integral of the rate bound between t0 and t1 (either order)."""
        if t1 == t0:
            return np.zeros(3)
        return np.abs(self._cum(t1) - self._cum(t0))

    def _cum(self, t: float) -> np.ndarray:
        h = self._hist
        if not h.n:
            return np.zeros(3)
        last = h.n - 1
        if t >= h.t[last]:
            extra = t - h.t[last]
            return h.c[last] + self._rate_any(h.v[last], extra) * extra
        if t <= h.t[0]:
            extra = h.t[0] - t
            return h.c[0] - self._rate_any(h.v[0], extra) * extra
        k = int(np.searchsorted(h.t[: h.n], t, side="right")) - 1
        f = (t - h.t[k]) / (h.t[k + 1] - h.t[k])
        return h.c[k] + f * (h.c[k + 1] - h.c[k])
