"""IntegralObserver: PX4's velocity-loop integral from its POSITION_TARGET_LOCAL_NED.

Three references:
- a slow, obvious PX4 velocity loop in plain Python (tick by tick, PX4's discrete derivative
  low-pass), where the reconstruction must be exact;
- the shim's px4-v1.16 pairing in process (PX4 v1.16's loop on its estimate, EKF2-like
  estimate errors), whose ``velocity_integral_mps2`` is the truth: a flight of speed steps,
  brakes, a reversal, a climb and a descent, at the shim's default stream rate (10 Hz) and at
  50 Hz (ODOMETRY at its 50 Hz), and with the stream cut for 3 s;
- the real PX4 v1.16 SIH recording's diag stream (no truth of the integral: its dynamics and
  its physics are checked).

Measured (seed 0, the offboard part of the flight; per NED axis x, y, z, m/s^2; seed 1 within
0.01 of it):

======================  =========================  =========================
                        shim default 10 Hz         50 Hz
======================  =========================  =========================
reconstruction error    rms .024 .060 .015         rms .012 .030 .000
                        max .11  .31  .09          max .045 .11  .000
its half-width (base)   mean .15 .35 .09           mean .10 .22 .03
error at the states     rms .036 .063 .023         rms .014 .031 .005
half-width at states    mean .46 .65 .51           mean .20 .32 .17
                        max  .90 1.76 1.09         max  .25 .46 .22
======================  =========================  =========================

The largest error / half-width is 0.61 at the reconstructions, 0.40 at the states. With both
streams at the daemon's default ``autopilot.state_rate_hz`` of 100 Hz (measured once, not a
test): error rms .006 .015 .000, max .021 .057 .000; half-width at the states mean .11 .18
.10, max .16 .23 .15.

At 10 Hz most targets fall between two ODOMETRY samples (the shim's two streams drift apart by
a tick), where the derivative filter's state is less known; at 50 Hz they share the loop's
sample, and vertically (no D term) the reconstruction is exact. Between samples the
half-width grows at K_i e_max (~5-7 m/s^2 per second horizontally, ~7-9 vertically), which
dominates at the states' stamps. The y axis carries the estimator's body-right error
(0.36 m/s, the roughest).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from companion.core import frames
from companion.core.integral_observer import (
    GRAVITY_MPS2,
    IntegralObserver,
    ObserverConfig,
    VelocityPidGains,
)
from tests import _data

GAINS = VelocityPidGains()
CONFIG = ObserverConfig()
P, K_I, D = GAINS.p, GAINS.i, GAINS.d
PRIOR = CONFIG.prior_mps2
#: PX4's flight tasks outside offboard feed an acceleration forward (the daemon's bound)
FF_OUTSIDE_OFFBOARD = (5.0, 5.0, 4.0)


# ----------------------------------------------------------------- configuration


def test_defaults_are_px4_v1_16s():
    assert (GAINS.xy_p, GAINS.xy_i, GAINS.xy_d) == (1.8, 0.4, 0.2)
    assert (GAINS.z_p, GAINS.z_i, GAINS.z_d) == (4.0, 2.0, 0.0)
    assert GAINS.veld_lp_hz == 5.0
    np.testing.assert_allclose(PRIOR, [GRAVITY_MPS2] * 3)  # g tan(45 deg) horizontally, g


@pytest.mark.parametrize(
    ("cls", "kwargs", "words"),
    [
        (VelocityPidGains, {"xy_p": 0.5}, "VelocityPidGains.xy_p = 0.5: accepted range [1.2, 5.0]"),
        (VelocityPidGains, {"z_i": math.nan}, "VelocityPidGains.z_i = nan"),
        (VelocityPidGains, {"veld_lp_hz": "fast"}, "veld_lp_hz = 'fast'"),
        (ObserverConfig, {"tilt_max_deg": 95.0}, "tilt_max_deg = 95.0: accepted range"),
        (ObserverConfig, {"stamp_skew_s": 0.0039}, "less than a loop tick"),
    ],
)
def test_bad_settings_name_the_field_the_value_and_the_range(cls, kwargs, words):
    with pytest.raises(ValueError, match=r"\.") as err:
        cls(**kwargs)
    assert words in str(err.value)


# ----------------------------------------------------------------- a slow, obvious PX4 loop


def px4_loop(knots_t, knots_v, v_sp, i0, gains=GAINS, rate_hz=250.0):
    """PX4's velocity loop tick by tick on the piecewise-linear velocity through the knots:
    returns per tick (t, v, a_sp, integral in force, v_sp) - BlockDerivative + BlockLowPass,
    then a_sp = P e + I - D y, then I += K_i e dt, the vertical clamped to +-g (no output
    saturation)."""
    dt = 1.0 / rate_hz
    rc = 1.0 / (2.0 * math.pi * gains.veld_lp_hz)
    alpha = dt / (rc + dt)
    n = int(round((knots_t[-1] - knots_t[0]) / dt))
    integral = np.array(i0, dtype=float)
    y = np.zeros(3)
    last = None
    out = []
    for k in range(n + 1):
        t = knots_t[0] + k * dt
        v = np.array([np.interp(t, knots_t, knots_v[:, a]) for a in range(3)])
        if last is not None:
            y = y + alpha * ((v - last) / dt - y)
        last = v
        e = v_sp(t) - v
        a_sp = gains.p * e + integral - gains.d * y
        out.append((t, v, a_sp, integral.copy(), v_sp(t)))
        integral = integral + gains.i * e * dt
        integral[2] = min(max(integral[2], -GRAVITY_MPS2), GRAVITY_MPS2)  # PX4 clamps it to g
    return out


def _random_knots(rng, seconds=3.0, every_s=0.02):
    t = np.arange(0.0, seconds + 1e-9, every_s)
    v = np.cumsum(rng.normal(0.0, 0.05, (t.size, 3)), axis=0) + np.array([2.0, -1.0, 0.3])
    return t, v


def test_reconstruction_is_exact_where_the_loop_ran_on_a_streamed_sample():
    # GIVEN PX4's loop at 250 Hz on a velocity streamed at 50 Hz (the same ticks), an
    # integral that starts at (1.2, -0.7, 0.4) and a velocity setpoint stepping at 1.5 s
    rng = np.random.default_rng(1)
    kt, kv = _random_knots(rng)
    ticks = px4_loop(kt, kv, lambda t: np.array([3.0, 0.0, 0.0]) * (t > 1.5), [1.2, -0.7, 0.4])
    obs = IntegralObserver()
    errors, inside = [], []
    for k, (t, v, a_sp, integral, vsp) in enumerate(ticks):
        if k % 5:
            continue
        obs.on_velocity(t, v)
        # WHEN the target arrives stamped in whole milliseconds, as time_boot_ms is
        if obs.on_target(math.floor(t * 1000.0 + 1e-6) * 1e-3, vsp, a_sp):
            raw = obs.last_reconstruction
            if raw is not None and raw.stamp_s == t:
                errors.append(np.abs(raw.integral_ned_mps2 - integral))
                est = obs.estimate(t)
                inside.append(np.abs(est.center_ned_mps2 - integral) <= est.half_width_mps2)
    # THEN, after the 0.3 s warm-up, the reconstruction is PX4's integral to rounding
    assert len(errors) > 100
    assert np.max(errors) < 1e-9
    # AND its interval (intersected with the last one, grown) holds it
    assert np.all(inside)


@settings(max_examples=30)
@given(
    seed=st.integers(0, 2**31 - 1),
    phase=st.integers(1, 4),
    i0=st.lists(st.floats(-5.0, 5.0), min_size=3, max_size=3),
)
def test_between_samples_the_truth_stays_inside_and_the_error_is_small(seed, phase, i0):
    # GIVEN targets from ticks ``phase`` ticks after each streamed velocity sample
    rng = np.random.default_rng(seed)
    kt, kv = _random_knots(rng)
    vsp_of = lambda t: np.array([1.0, -2.0, 0.5]) * (t > 1.0)  # noqa: E731
    ticks = px4_loop(kt, kv, vsp_of, i0)
    obs = IntegralObserver()
    pending = []
    worst = 0.0
    for k, (t, v, a_sp, integral, vsp) in enumerate(ticks):
        if k % 5 == phase:
            pending.append((math.floor(t * 1000.0 + 1e-6) * 1e-3, vsp, a_sp, integral))
        if k % 5 == 0:
            obs.on_velocity(t, v)
            for stamp, vs, a, truth in pending:
                before = obs.reconstruction_s
                obs.on_target(stamp, vs, a)
                after = obs.reconstruction_s
                if after != before and math.isfinite(after):
                    est, raw = obs.estimate(after), obs.last_reconstruction
                    # THEN PX4's integral lies in the interval, and in the raw one
                    assert np.all(np.abs(est.center_ned_mps2 - truth) <= est.half_width_mps2)
                    error = np.abs(raw.integral_ned_mps2 - truth)
                    assert np.all(error <= raw.half_width_mps2)
                    worst = max(worst, float(np.max(error)))
            pending.clear()
    # AND the error is only the half-millisecond of stamp timing (P x slope x 1.5 ms at most)
    assert worst < 0.05


# ----------------------------------------------------------------- the shim, in process

PROFILE = (  # (velocity setpoint NED m/s, seconds), flown in offboard
    ((1.0, 0.0, 0.0), 4.0),
    ((0.0, 0.0, 0.0), 4.0),
    ((3.0, 0.0, 0.0), 5.0),
    ((0.0, 0.0, 0.0), 5.0),
    ((0.0, 5.0, 0.0), 6.0),
    ((0.0, 0.0, 0.0), 6.0),
    ((5.0, 0.0, 0.0), 4.0),
    ((-5.0, 0.0, 0.0), 4.0),  # a reversal: the horizontal output saturates (anti-windup)
    ((0.0, 0.0, 0.0), 5.0),
    ((4.0, -3.0, 0.0), 5.0),
    ((0.0, 0.0, 0.0), 4.0),
    ((0.0, 0.0, -1.0), 3.0),
    ((0.0, 0.0, 0.0), 3.0),
    ((0.0, 0.0, 1.0), 3.0),
    ((0.0, 0.0, 0.0), 4.0),
)


@dataclass
class Flight:
    messages: list  # ODOMETRY and POSITION_TARGET_LOCAL_NED, in the order they were sent
    truth_t: np.ndarray  # PX4's ticks
    truth_i: np.ndarray  # the integral in force at each tick (before the tick's update)
    offboard_s: float  # when offboard started
    cut: tuple[float, float] | None = None  # the target stream's cut (start, end), sim time


def fly_shim(target_hz: float, *, seed: int = 0, cut_at_s: float | None = None) -> Flight:
    """The px4-v1.16 pairing flying PROFILE; ``cut_at_s``: the POSITION_TARGET_LOCAL_NED
    stream is off for 3 s from then (sim time)."""
    from sitl_shim.pairings import pairing
    from sitl_shim.sim import Simulation

    sim = Simulation(**pairing("px4-v1.16").simulation_kwargs(), truth=False, seed=seed)
    sim.mavlink.set_stream_rate("POSITION_TARGET_LOCAL_NED", target_hz)
    ctl = sim.px4_control
    truth_t: list[float] = []
    truth_i: list[np.ndarray] = []
    update = ctl.update

    def recording_update(dt, pos, vel, yaw, sp):
        truth_t.append(sim.t_s)
        truth_i.append(ctl.velocity_integral_mps2)
        return update(dt, pos, vel, yaw, sp)

    ctl.update = recording_update
    parser = mavlink.MAVLink(None)
    messages: list = []
    cut = None if cut_at_s is None else (cut_at_s, cut_at_s + 3.0)

    def run(seconds: float) -> None:
        end = sim.t_s + seconds
        while sim.t_s < end - 1e-9:
            step = min(0.5, end - sim.t_s)
            if cut is not None:
                for edge in cut:
                    if sim.t_s < edge - 1e-9:
                        step = min(step, edge - sim.t_s)
            sim.run_for(step)
            if cut is not None:
                off = cut[0] - 1e-9 <= sim.t_s < cut[1] - 1e-9
                sim.mavlink.set_stream_rate("POSITION_TARGET_LOCAL_NED", 0.0 if off else target_hz)
            for frame in sim.outgoing_mavlink():
                for m in parser.parse_buffer(frame) or []:
                    if m.get_type() in ("ODOMETRY", "POSITION_TARGET_LOCAL_NED"):
                        messages.append(m)

    assert sim.arm().accepted
    sim.takeoff(10.0)
    run(8.0)
    sim.set_offboard_velocity([0.0, 0.0, 0.0])
    run(0.2)
    assert sim.start_offboard().accepted
    offboard_s = sim.t_s
    for v, seconds in PROFILE:
        sim.set_offboard_velocity(v)
        run(seconds)
    return Flight(messages, np.array(truth_t), np.array(truth_i), offboard_s, cut)


def _velocity_ned(m) -> np.ndarray:
    return frames.frd_body_velocity_to_ned([m.vx, m.vy, m.vz], [float(x) for x in m.q])


@dataclass
class Observed:
    observer: IntegralObserver
    state_t: np.ndarray  # ODOMETRY stamps
    state_c: np.ndarray  # center there (NED)
    state_b: np.ndarray  # half-width there
    state_v: np.ndarray  # the velocity estimate there
    rec_t: np.ndarray  # reconstruction stamps
    rec_c: np.ndarray  # the interval there (intersected with the last one): center
    rec_b: np.ndarray  # and half-width
    raw_i: np.ndarray  # the raw reconstruction (1)
    raw_b: np.ndarray  # and its base half-width


def observe(flight: Flight) -> Observed:
    """Feeds the observer as the daemon does: velocities, and targets with the feed-forward
    bound of the mode (0 in offboard); the estimate at every ODOMETRY stamp."""
    obs = IntegralObserver()
    st_t, st_c, st_b, st_v, rc_t, rc_c, rc_b, raw_i, raw_b = ([] for _ in range(9))
    for m in flight.messages:
        before = obs.reconstruction_s
        if m.get_type() == "ODOMETRY":
            t = m.time_usec * 1e-6
            v = _velocity_ned(m)
            assert obs.on_velocity(t, v)
            est = obs.estimate(t)
            st_t.append(t)
            st_c.append(est.center_ned_mps2)
            st_b.append(est.half_width_mps2)
            st_v.append(v)
        else:
            t = m.time_boot_ms * 1e-3
            ff = 0.0 if t >= flight.offboard_s else FF_OUTSIDE_OFFBOARD
            assert obs.on_target(t, (m.vx, m.vy, m.vz), (m.afx, m.afy, m.afz), ff)
        after = obs.reconstruction_s
        if after != before and math.isfinite(after):
            est = obs.estimate(after)
            rc_t.append(after)
            rc_c.append(est.center_ned_mps2)
            rc_b.append(est.half_width_mps2)
            raw_i.append(obs.last_reconstruction.integral_ned_mps2)
            raw_b.append(obs.last_reconstruction.half_width_mps2)
    a = np.array
    return Observed(
        obs, a(st_t), a(st_c), a(st_b), a(st_v), a(rc_t), a(rc_c), a(rc_b), a(raw_i), a(raw_b)
    )


def truth_at(
    flight: Flight, t: np.ndarray, after_tick: bool = False, within_s: float = 1e-4
) -> np.ndarray:
    """The integral in force at PX4's tick nearest each stamp (``after_tick``: after its
    update); a reconstruction between samples is stamped at its window's middle, up to
    1.5 ms from the tick it reconstructs."""
    k = np.clip(np.searchsorted(flight.truth_t, t), 1, flight.truth_t.size - 1)
    k = np.where(np.abs(flight.truth_t[k - 1] - t) < np.abs(flight.truth_t[k] - t), k - 1, k)
    assert np.all(np.abs(flight.truth_t[k] - t) < within_s), "a stamp off PX4's tick grid"
    if after_tick:
        k = np.minimum(k + 1, flight.truth_t.size - 1)
    return flight.truth_i[k]


@pytest.fixture(scope="module")
def flights():
    return {hz: fly_shim(hz) for hz in (10.0, 50.0)}


@pytest.fixture(scope="module")
def observed(flights):
    return {hz: observe(f) for hz, f in flights.items()}


def _rms(a) -> np.ndarray:
    return np.sqrt(np.mean(np.square(a), axis=0))


@pytest.mark.slow
@pytest.mark.parametrize("hz", [10.0, 50.0])
def test_shim_true_integral_is_inside_the_interval_at_every_sample_and_every_state(
    flights, observed, hz
):
    flight, o = flights[hz], observed[hz]
    # GIVEN the shim's PX4 v1.16 flying steps, brakes, a reversal, a climb and a descent
    c = o.observer.counters
    assert c["reconstructed"] > 0.95 * c["targets"], c
    assert (c["inconsistent"], c["unmatched"], c["velocity_gaps"]) == (0, 0, 0), c
    # THEN at every reconstruction the true integral is inside its base interval, and inside
    # the interval intersected with the last one
    truth = truth_at(flight, o.rec_t, within_s=0.0016)
    assert np.all(np.abs(o.raw_i - truth) <= o.raw_b)
    assert np.all(np.abs(o.rec_c - truth) <= o.rec_b)
    # AND at every state (50 Hz ODOMETRY) too, before and after PX4's tick at that stamp
    known = np.all(np.isfinite(o.state_b), axis=1)
    assert known.mean() > 0.97
    t, cen, half = o.state_t[known], o.state_c[known], o.state_b[known]
    for after in (False, True):
        assert np.all(np.abs(cen - truth_at(flight, t, after)) <= half)


@pytest.mark.slow
def test_shim_error_at_10hz_rms_025_063_016_and_at_50hz_012_030_000(flights, observed):
    for hz, (rms_max, max_max) in {
        10.0: ((0.04, 0.09, 0.03), (0.2, 0.45, 0.2)),
        50.0: ((0.02, 0.045, 0.005), (0.08, 0.2, 0.01)),
    }.items():
        flight, o = flights[hz], observed[hz]
        on = o.rec_t >= flight.offboard_s
        err = o.raw_i[on] - truth_at(flight, o.rec_t[on], within_s=0.0016)
        # THEN the reconstruction's error (rms, max per NED axis) is what the table says
        assert np.all(_rms(err) <= rms_max), (hz, _rms(err))
        assert np.all(np.max(np.abs(err), axis=0) <= max_max), (hz, np.max(np.abs(err), 0))


@pytest.mark.slow
def test_the_interval_at_50hz_is_about_half_as_wide_as_at_10hz(flights, observed):
    mean = {}
    for hz, o in observed.items():
        on = (o.state_t >= flights[hz].offboard_s) & np.all(np.isfinite(o.state_b), axis=1)
        mean[hz] = o.state_b[on].mean(axis=0)
    # measured: 10 Hz (0.45, 0.67, 0.51), 50 Hz (0.20, 0.32, 0.17) m/s^2
    assert np.all(mean[50.0] < 0.6 * mean[10.0]), mean
    assert np.all(mean[50.0] < [0.3, 0.45, 0.25]), mean


@pytest.fixture(scope="module")
def cut_flight():
    # the stream is cut 1 s into the 5 m/s northward leg (sim time: take-off 8.2 s, then the
    # profile), for 3 s: through the rest of it and the reversal's saturated start
    start = 8.2 + sum(s for _, s in PROFILE[:6]) + 1.0
    return fly_shim(50.0, cut_at_s=start)


def _expected_growth(o: Observed, t0: float, t1: float) -> np.ndarray:
    """The module docstring's rule, integrated independently over the streamed velocities:
    K_i max(v_lim + |v|, 2 a_max / P) (vertically max(up + v_z, dn - v_z), plus the drift),
    the larger of each interval's two ends."""
    c = CONFIG
    sel = (o.state_t >= t0 - 1e-9) & (o.state_t <= t1 + 1e-9)
    t, v = o.state_t[sel], o.state_v[sel]

    def rate(v):
        e_xy = np.maximum(c.xy_vel_max_mps + np.abs(v[:, :2]), 2.0 * PRIOR[0] / P[0])
        e_z = np.maximum(c.z_vel_max_up_mps + v[:, 2], c.z_vel_max_dn_mps - v[:, 2])
        return K_I * np.column_stack([e_xy, e_z]) + [0.0, 0.0, c.z_integral_drift_mps3]

    r = rate(v)
    return np.sum(np.maximum(r[1:], r[:-1]) * np.diff(t)[:, None], axis=0)


@pytest.mark.slow
def test_with_the_stream_cut_the_bound_grows_as_specified_and_holds_the_truth(cut_flight):
    flight = cut_flight
    o = observe(flight)
    cut_start, cut_end = flight.cut
    # GIVEN the last reconstruction before the cut
    before = o.rec_t[o.rec_t < cut_start]
    t_k = before[-1]
    k = np.flatnonzero(o.rec_t == t_k)[0]
    c_k, b_k = o.rec_c[k], o.rec_b[k]
    # WHEN the stream stays off for 3 s THEN at every state the half-width is b_k grown by
    # the rule's integral since t_k, intersected with the prior box
    during = (o.state_t > t_k + 0.05) & (o.state_t < cut_end - 0.05)
    assert during.sum() > 100
    for t, half in zip(o.state_t[during], o.state_b[during], strict=True):
        grown = b_k + _expected_growth(o, t_k, t)
        lo, hi = np.maximum(c_k - grown, -PRIOR), np.minimum(c_k + grown, PRIOR)
        np.testing.assert_allclose(half, 0.5 * (hi - lo), rtol=1e-9, atol=1e-9)
    # AND it reaches the prior (g on every axis) within ~2 s: 0.4 x (12 + 5) m/s^2 per s
    assert np.allclose(o.state_b[during][-1], PRIOR, rtol=0.01)
    # AND the true integral stays inside throughout, the reversal's saturation included
    known = np.all(np.isfinite(o.state_b), axis=1)
    err = o.state_c[known] - truth_at(flight, o.state_t[known])
    assert np.all(np.abs(err) <= o.state_b[known])
    # AND when the stream returns the interval is narrow again at once
    back = o.state_t > cut_end + 0.1
    assert np.all(o.state_b[back][:5] < 0.6)


# ----------------------------------------------------------------- the real PX4 recording


def _load_diag(path):
    """lpos (stamp, v NED) and pos_sp (stamp, v_sp, a_sp) on PX4's boot time, with the
    arrival time of each, and the phase."""
    lpos, psp = [], []
    with open(path) as f:
        for row in csv.reader(f):
            if not row or row[0] not in ("lpos", "pos_sp"):
                continue
            rec = (int(row[2]) * 1e-3, [float(x) for x in row[3:9]], float(row[1]), row[9])
            (lpos if row[0] == "lpos" else psp).append(rec)
    return lpos, psp


def _load_truth(path):
    out = []
    with open(path) as f:
        for row in csv.reader(f):
            if row and row[0] == "truth":
                out.append((float(row[1]), [float(x) for x in row[5:8]], row[11]))
    return out


@dataclass
class Recording:
    lpos_t: np.ndarray
    lpos_v: np.ndarray
    psp_t: np.ndarray
    psp_vsp: np.ndarray
    psp_asp: np.ndarray
    psp_phase: list
    arrival_minus_boot_s: float
    truth_t: np.ndarray  # on the boot time base (by the median lpos arrival offset)
    truth_v: np.ndarray
    truth_phase: list


@pytest.fixture(scope="module")
def recording():
    lpos, psp = _load_diag(_data.PX4_VELOCITY_V2_DIAG_CSV)
    truth = _load_truth(_data.PX4_VELOCITY_V2_CSV)
    offset = float(np.median([r[2] - r[0] for r in lpos]))
    return Recording(
        np.array([r[0] for r in lpos]),
        np.array([r[1][3:6] for r in lpos]),
        np.array([r[0] for r in psp]),
        np.array([r[1][0:3] for r in psp]),
        np.array([r[1][3:6] for r in psp]),
        [r[3] for r in psp],
        offset,
        np.array([r[0] for r in truth]) - offset,
        np.array([r[1] for r in truth]),
        [r[2] for r in truth],
    )


def reconstruct(rec: Recording, gains=GAINS):
    """The recording's streams in stamp order (velocity first at equal stamps): (observer,
    reconstruction stamps, centers, half-widths)."""
    obs = IntegralObserver(gains)
    events = [(t, 0, i) for i, t in enumerate(rec.lpos_t)]
    events += [(t, 1, i) for i, t in enumerate(rec.psp_t)]
    out_t, out_c, out_b = [], [], []
    for t, kind, i in sorted(events):
        before = obs.reconstruction_s
        if kind == 0:
            obs.on_velocity(t, rec.lpos_v[i])
        else:
            obs.on_target(t, rec.psp_vsp[i], rec.psp_asp[i])  # offboard throughout
        after = obs.reconstruction_s
        if after != before and math.isfinite(after):
            est = obs.estimate(after)
            out_t.append(after)
            out_c.append(est.center_ned_mps2)
            out_b.append(est.half_width_mps2)
    return obs, np.array(out_t), np.array(out_c), np.array(out_b)


@pytest.fixture(scope="module")
def real(recording):
    return reconstruct(recording)


def _v_est(rec: Recording, t) -> np.ndarray:
    return np.column_stack([np.interp(t, rec.lpos_t, rec.lpos_v[:, a]) for a in range(3)])


def _v_sp(rec: Recording, t) -> np.ndarray:
    return rec.psp_vsp[np.clip(np.searchsorted(rec.psp_t, t, side="right") - 1, 0, None)]


def _windows(rec: Recording, t, c, seconds=1.0, every=5):
    """(integral of v_sp - v_est, change of the integral) over windows of ``seconds``."""
    rows = []
    for k0 in range(0, len(t) - 1, every):
        k1 = int(np.searchsorted(t, t[k0] + seconds))
        if k1 >= len(t):
            break
        g = np.linspace(t[k0], t[k1], 201)
        e = _v_sp(rec, g) - _v_est(rec, g)
        rows.append((t[k0], np.trapezoid(e, g, axis=0), c[k1] - c[k0]))
    return rows


def test_recording_streams_are_all_used(real):
    obs, t, c, b = real
    counts = obs.counters
    # GIVEN PX4's LOCAL_POSITION_NED (~30 Hz) and POSITION_TARGET_LOCAL_NED (~50 Hz)
    # THEN nothing is rejected, every target after the warm-up is reconstructed
    assert (counts["velocities"], counts["targets"]) == (2313, 3856), counts
    rejected = [k for k in counts if k.startswith("rejected")]
    assert all(counts[k] == 0 for k in rejected), counts
    assert counts["reconstructed"] >= 3856 - counts["warming_up"] - 2, counts
    assert counts["inconsistent"] == 0
    # AND the integral stays well inside the prior, the interval narrow
    assert np.all(np.abs(c) < 4.0)
    assert np.all(np.median(b, axis=0) < [0.2, 0.35, 0.25])


def test_recording_integral_grows_as_k_i_times_the_velocity_error(recording, real):
    _, t, c, _ = real
    # GIVEN 1 s windows of the flight after take-off (no saturation in it)
    rows = [r for r in _windows(recording, t, c) if r[0] > t[0] + 10.0]
    x = np.array([r[1] for r in rows])
    y = np.array([r[2] for r in rows])
    # THEN the reconstruction's change is K_i x the integrated error, horizontally: the fitted
    # gain is PX4's MPC_XY_VEL_I_ACC 0.4 within 10 % (measured 0.37, 0.39; correlation 0.99)
    for axis in (0, 1):
        gain = x[:, axis] @ y[:, axis] / (x[:, axis] @ x[:, axis])
        assert gain == pytest.approx(0.4, rel=0.1), axis
        assert np.corrcoef(x[:, axis], y[:, axis])[0, 1] > 0.98
    # AND vertically it follows too (0.944) but faster than MPC_Z_VEL_I_ACC 2 (2.5): PX4
    # folds each hover-thrust update into it (updateHoverThrust), z_integral_drift_mps3
    z_gain = x[:, 2] @ y[:, 2] / (x[:, 2] @ x[:, 2])
    assert 2.0 <= z_gain <= 3.0
    assert np.corrcoef(x[:, 2], y[:, 2])[0, 1] > 0.9


def _step_roughness(rec: Recording, gains) -> np.ndarray:
    """rms of (change between consecutive reconstructions - K_i x integrated error)."""
    _, t, c, _ = reconstruct(rec, gains)
    mid = 0.5 * (t[1:] + t[:-1])
    predicted = K_I * (_v_sp(rec, mid) - _v_est(rec, mid)) * np.diff(t)[:, None]
    late = t[1:] > t[0] + 10.0
    return _rms((np.diff(c, axis=0) - predicted)[late])


@pytest.mark.slow
def test_recording_pxs_own_d_gain_and_low_pass_make_the_smoothest_integral(recording):
    # GIVEN the reconstruction with PX4's D = 0.2 and MPC_VELD_LP = 5 Hz, and with others
    own = _step_roughness(recording, GAINS)
    # THEN PX4's own settings leave the least sample-to-sample noise in the integral: the
    # filter is reproduced (measured rms 0.019, 0.038 vs 0.032, 0.072 without D)
    for other in (
        VelocityPidGains(xy_d=0.0),
        VelocityPidGains(xy_d=0.4),
        VelocityPidGains(veld_lp_hz=2.5),
        VelocityPidGains(veld_lp_hz=10.0),
    ):
        assert np.all(own[:2] < _step_roughness(recording, other)[:2]), other


SIH_DRAG_PER_S = 1.0  # SIH_KDV / mass (sitl_shim.pairings.SIH_DRAG_PER_MASS_PER_S)
TILT_ERROR_DEG = 4.0


def test_recording_integral_carries_the_drag_at_the_end_of_each_step(recording, real):
    """At (nearly) steady speed SIH's horizontal dynamics are ``dv/dt = a_produced - k_d v``
    (linear drag, k_d = SIH_KDV / m = 1 s^-1), and PX4 produces what it demands,
    ``a_sp = P e + I - D y``, up to the tilt error of its attitude estimate (it tilts its
    *estimated* body): ``|a_produced - a_sp| <= g sin(dtheta)``. So

        I = k_d v_true + dv_true/dt - P (v_sp - v_est) + D y + delta,  |delta| <= g sin(dtheta)

    and averaged over the last second of each step (D y averages to D times the estimate's
    mean slope), the reconstruction may differ from the right side by at most
    ``g sin(dtheta)`` plus its own mean half-width. dtheta = 4 deg; at hover, where drag is
    zero, the same mismatch is the horizontal a_sp itself, and the recording's hover windows
    show at most 0.51 m/s^2 (~3 deg), checked below."""
    _, t, c, b = real
    rec = recording
    bound_tilt = GRAVITY_MPS2 * math.sin(math.radians(TILT_ERROR_DEG))
    steps = [p for p in dict.fromkeys(rec.truth_phase) if p.startswith("step_") and "_" in p]
    horizontal = [p for p in steps if p.split("_")[1] in ("x", "y")]
    assert len(horizontal) == 6
    for phase in horizontal:
        # the last second of the step, on each stream's own labels (the truth rows arrive
        # on another path, a few hundred ms apart from PX4's own streams)
        in_phase = np.array([p == phase for p in rec.truth_phase])
        t_end = rec.truth_t[in_phase][-1]
        w_true = in_phase & (rec.truth_t > t_end - 1.0)
        tt, vt = rec.truth_t[w_true], rec.truth_v[w_true]
        t_end = rec.psp_t[np.array([p == phase for p in rec.psp_phase])][-1]
        w = (t > t_end - 1.0) & (t <= t_end)
        v_est = _v_est(rec, t[w])
        accel_true = (vt[-1] - vt[0]) / (tt[-1] - tt[0])
        slope_est = (v_est[-1] - v_est[0]) / (t[w][-1] - t[w][0])
        expected = (
            SIH_DRAG_PER_S * vt.mean(axis=0)
            + accel_true
            - (P * (_v_sp(rec, t[w]) - v_est)).mean(axis=0)
            + D * slope_est
        )
        mean_i = c[w].mean(axis=0)
        # THEN horizontally the integral is the drag the loop's error does not carry
        tolerance = bound_tilt + b[w].mean(axis=0)
        assert np.all(np.abs(mean_i[:2] - expected[:2]) <= tolerance[:2]), (phase, mean_i)
        # AND along the motion it carries most of the drag of the speed flown (> 55 %)
        along = 0 if phase.split("_")[1] == "x" else 1
        speed = abs(vt[:, along].mean())
        assert mean_i[along] * np.sign(vt[:, along].mean()) > 0.55 * SIH_DRAG_PER_S * speed
    # AND the tilt-error bound covers the hover windows (drag-free: a_sp_h is the mismatch)
    worst_hover = 0.0
    for t0 in np.arange(rec.psp_t[0] + 20.0, rec.psp_t[-1] - 2.0, 1.0):
        s = (rec.psp_t >= t0) & (rec.psp_t < t0 + 1.0)
        s2 = (rec.truth_t >= t0) & (rec.truth_t < t0 + 1.0)
        if s.sum() < 10 or s2.sum() < 5 or np.abs(rec.psp_vsp[s]).max() > 0.0:
            continue
        v = rec.truth_v[s2]
        if np.linalg.norm(v.mean(axis=0)) < 0.3:
            accel = (v[-1] - v[0]) / (rec.truth_t[s2][-1] - rec.truth_t[s2][0])
            m = rec.psp_asp[s].mean(axis=0) - SIH_DRAG_PER_S * v.mean(axis=0) - accel
            worst_hover = max(worst_hover, float(np.hypot(m[0], m[1])))
    assert 0.0 < worst_hover <= bound_tilt


# ----------------------------------------------------------------- unknown, and bad input


def test_before_any_sample_the_integral_is_unknown():
    obs = IntegralObserver()
    est = obs.estimate(1.0)
    assert not est.known
    assert np.all(np.isinf(est.half_width_mps2))
    assert est.bound_mps2 == math.inf
    assert est.age_s == math.inf
    # AND a target with no velocity history waits, then cannot be matched before warm-up
    assert obs.on_target(1.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert not obs.estimate(1.0).known


def _warm(obs: IntegralObserver, until_s: float = 1.0, v=(1.0, 0.0, 0.0)) -> None:
    for k in range(int(until_s / 0.02) + 1):
        obs.on_velocity(k * 0.02, v)


def test_an_axis_px4_does_not_control_stays_unknown():
    # GIVEN a steady flight and a target whose vertical fields are NaN (not controlled)
    obs = IntegralObserver()
    _warm(obs)
    assert obs.on_target(1.0, (1.0, 0.0, math.nan), (0.7, 0.1, math.nan))
    est = obs.estimate(1.0)
    # THEN x and y are reconstructed (steady: I = a_sp), z is unknown
    assert est.center_ned_mps2[:2] == pytest.approx([0.7, 0.1], abs=1e-6)
    assert np.all(np.isfinite(est.half_width_mps2[:2]))
    assert math.isinf(est.half_width_mps2[2])
    assert est.bound_mps2 == math.inf


def test_a_feedforward_bound_widens_the_interval_and_intersects_with_the_last():
    obs = IntegralObserver()
    _warm(obs)
    assert obs.on_target(1.0, (1.0, 0.0, 0.0), (0.7, 0.1, 0.2))
    narrow = obs.estimate(1.0).half_width_mps2
    # WHEN the next target may carry a feed-forward of up to 5 m/s^2 (PX4 outside offboard)
    obs.on_velocity(1.02, (1.0, 0.0, 0.0))
    assert obs.on_target(1.02, (1.0, 0.0, 0.0), (3.0, 0.1, 0.2), 5.0)
    est = obs.estimate(1.02)
    # THEN it adds nothing the last interval (grown by 20 ms at the rule's rate) did not know
    assert np.all(est.half_width_mps2 <= narrow + 0.2)
    assert est.center_ned_mps2[0] == pytest.approx(0.7, abs=0.2)


@pytest.mark.parametrize(
    "velocity",
    [(math.nan, 0.0, 0.0), (math.inf, 0.0, 0.0), (1e6, 0.0, 0.0), (1.0, 2.0), "fast", None],
)
def test_bad_velocities_are_rejected_and_counted(velocity):
    obs = IntegralObserver()
    assert not obs.on_velocity(0.0, velocity)
    assert not obs.on_velocity(math.nan, (0.0, 0.0, 0.0))
    bad = sum(obs.counters[k] for k in ("rejected_non_finite", "rejected_absurd"))
    assert bad == 2
    assert obs.counters["velocities"] == 0


def test_stamps_that_do_not_increase_are_rejected_and_a_reboot_restarts():
    obs = IntegralObserver()
    _warm(obs, 2.0)
    assert not obs.on_velocity(2.0, (1.0, 0.0, 0.0))  # the same stamp again
    assert not obs.on_velocity(1.5, (1.0, 0.0, 0.0))  # back in time, within a jitter
    assert obs.counters["rejected_out_of_order"] == 2
    assert obs.on_target(2.0, (1.0, 0.0, 0.0), (0.7, 0.0, 0.0))
    assert not obs.on_target(2.0, (1.0, 0.0, 0.0), (0.7, 0.0, 0.0))
    assert obs.counters["rejected_out_of_order"] == 3
    assert obs.estimate(2.0).known
    # WHEN the time base goes back by more than restart_jump_s (the autopilot rebooted)
    assert obs.on_velocity(0.01, (0.0, 0.0, 0.0))
    # THEN everything starts afresh: the integral is unknown again
    assert obs.counters["resets"] == 1
    assert not obs.estimate(0.01).known


@pytest.mark.parametrize(
    ("stamp", "vsp", "asp", "ff", "counter"),
    [
        (math.nan, (0, 0, 0), (0, 0, 0), 0.0, "rejected_non_finite"),
        (1.0, (math.inf, 0, 0), (0, 0, 0), 0.0, "rejected_non_finite"),
        (1.0, (0, 0, 0), (0, 0, -math.inf), 0.0, "rejected_non_finite"),
        (1.0, (0, 0, 0), (0, 0, 0), math.nan, "rejected_non_finite"),
        (1.0, (0, 0), (0, 0, 0), 0.0, "rejected_non_finite"),
        (1.0, "x", (0, 0, 0), 0.0, "rejected_non_finite"),
        (1.0, (500.0, 0, 0), (0, 0, 0), 0.0, "rejected_absurd"),
        (1.0, (0, 0, 0), (0, 1e4, 0), 0.0, "rejected_absurd"),
        (1.0, (0, 0, 0), (0, 0, 0), -1.0, "rejected_absurd"),
        (-1.0, (0, 0, 0), (0, 0, 0), 0.0, "rejected_absurd"),
        (100.0, (0, 0, 0), (0, 0, 0), 0.0, "rejected_absurd"),  # far ahead of the velocity
    ],
)
def test_bad_targets_are_rejected_and_counted(stamp, vsp, asp, ff, counter):
    obs = IntegralObserver()
    _warm(obs)
    assert not obs.on_target(stamp, vsp, asp, ff)
    assert obs.counters[counter] == 1
    assert obs.counters["targets"] == 0
    # AND a good one afterwards still works
    assert obs.on_target(1.0, (1.0, 0.0, 0.0), (0.7, 0.0, 0.0))
    assert obs.estimate(1.0).known


def test_a_target_whose_velocity_never_comes_is_dropped_and_counted():
    obs = IntegralObserver(config=ObserverConfig(max_pending=4))
    _warm(obs)
    for k in range(6):  # stamped after the newest velocity: they wait for it
        assert obs.on_target(1.1 + 0.02 * k, (1.0, 0.0, 0.0), (0.7, 0.0, 0.0))
    assert obs.counters["unmatched"] == 2
    for k in range(51, 66):  # now the four left are matched, on their own samples
        obs.on_velocity(k * 0.02, (1.0, 0.0, 0.0))
    assert obs.counters["reconstructed"] == 4


finite_or_not = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, 1e-9, -1e-9, 1e300, -1e300]),
)


@settings(max_examples=200)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(["v", "t", "e", "r"]),
            finite_or_not,
            st.lists(finite_or_not, min_size=3, max_size=3),
            st.lists(finite_or_not, min_size=3, max_size=3),
            finite_or_not,
        ),
        max_size=60,
    )
)
def test_any_input_never_raises_and_the_estimate_stays_well_formed(calls):
    obs = IntegralObserver()
    t = 0.0
    for kind, stamp, a, b, ff in calls:
        t += 0.02
        if kind == "v":
            obs.on_velocity(t if math.isfinite(stamp) else stamp, a)
        elif kind == "t":
            obs.on_target(stamp, a, b, ff)
        elif kind == "r":
            obs.reset()
        est = obs.estimate(t)
        assert np.all(np.isfinite(est.center_ned_mps2))
        assert np.all((est.half_width_mps2 >= 0.0) | np.isinf(est.half_width_mps2))
        assert np.all(np.abs(est.center_ned_mps2) <= PRIOR + 1e-9)
