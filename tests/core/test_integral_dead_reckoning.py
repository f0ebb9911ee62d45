"""IntegralObserver's dead reckoning with the setpoint sent (integral_observer, "Dead
reckoning with the sent setpoint").

References: plain arithmetic (steady flight: dI/dt = K_i (v_sp - v) exactly); the shim's
px4-v1.16 pairing, whose integral is the truth, with the POSITION_TARGET stream cut for 3 s;
PX4 v1.16 SIH's v2 recording with the stream withheld for 0.1-2 s every 4 s, against the
integral reconstructed from the rows withheld (``integral_effect.replay_v2``).

Measured (v2, all three axes at once; ``python -m companion.core.integral_effect``):

============  =====  ==============  ===========================  ============================
withheld      rows   truth inside    meets the truth's own         half-width median (x y z)
============  =====  ==============  ===========================  ============================
0.1 s            97  95.9 %          100 %                         .12 .18 .21
0.5 s           477  98.3 %          100 %                         .13 .18 .42
1 s             952  98.1 %          99.9 %                        .13 .18 .67
2 s            1902  98.8 %          99.95 %                       .13 .19 1.17
============  =====  ==============  ===========================  ============================

The reconstructed truth is itself known only to its base (median .14 .37 .22): where it lies
outside, the interval still meets the truth's own interval at >= 99.9 % of rows. Without the
dead reckoning (the hard growth) the half-width is 2.7 / 2.9 / 3.7 m/s^2 after 1 s.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core import integral_effect
from companion.core.integral_observer import GRAVITY_MPS2, IntegralObserver, ObserverConfig

K_I = np.array([0.4, 0.4, 2.0])


def _steady(obs: IntegralObserver, v, until_s: float, start_s: float = 0.0, p=None) -> None:
    for k in range(int(round((until_s - start_s) / 0.02)) + 1):
        t = start_s + 0.02 * k
        pos = None if p is None else np.asarray(p, dtype=float) + np.asarray(v) * t
        obs.on_velocity(t, v, pos)


def _reconstructed(v=(1.0, 0.0, 0.0), integral=(0.7, 0.1, -0.2), sent=None, p=None, config=None):
    """Steady flight at v for 1 s, the setpoint sent (or none) from 0.5 s, one target at
    1.0 s reporting PX4's v_sp = v and the integral as a_sp (e = 0)."""
    obs = IntegralObserver(config=config)
    if sent is not None:
        obs.on_sent(0.5, **sent)
    _steady(obs, v, 1.0, p=p)
    assert obs.on_target(1.0, v, integral)
    return obs


# ----------------------------------------------------------------- arithmetic


def test_a_velocity_setpoint_is_integrated_exactly_in_steady_flight():
    # GIVEN steady flight at 1 m/s north, the integral reconstructed at 1.0 s, and PX4
    # flying a sent setpoint of 2 m/s north, 0.25 m/s up (e = (1, 0, -0.25); an upward
    # demand: the tracking anti-windup stays off, a downward one would wind it, see below)
    obs = _reconstructed(sent={"velocity_ned_mps": (2.0, 0.0, -0.25)})
    before = obs.estimate(1.0)
    # WHEN no target comes for 1 s, the velocity still steady
    _steady(obs, (1.0, 0.0, 0.0), 2.0, start_s=1.02)
    est = obs.estimate(2.0)
    # THEN the center moved by K_i e x 1 s, and the half-width grew by little: the vertical
    # hover-thrust drift (1 m/s^3) dominates; horizontally under 0.05 m/s^2
    # (the box's corners wind the anti-windup a little: within 5e-3)
    np.testing.assert_allclose(
        est.center_ned_mps2 - before.center_ned_mps2, K_I * (1.0, 0.0, -0.25), atol=5e-3
    )
    grow = est.half_width_mps2 - before.half_width_mps2
    assert np.all(grow[:2] < 0.05)
    assert grow[2] == pytest.approx(1.0, abs=0.05)
    # AND without the sent setpoint the same gap grows by PX4's limits (K_i x (12 + 1) ...)
    hard = _reconstructed()
    _steady(hard, (1.0, 0.0, 0.0), 2.0, start_s=1.02)
    assert np.all(hard.estimate(2.0).half_width_mps2[:2] > 4.0)
    # AND a downward demand winds the tracking anti-windup (PX4 produces (g - a_z) / g of
    # the horizontal demand): the horizontal integral moves less than K_i e
    down = _reconstructed(sent={"velocity_ned_mps": (2.0, 0.0, 0.5)})
    _steady(down, (1.0, 0.0, 0.0), 2.0, start_s=1.02)
    moved = down.estimate(2.0).center_ned_mps2[0] - 0.7
    assert 0.05 < moved < 0.3


def test_a_setpoint_not_flown_grows_as_without_one():
    # GIVEN the same flight, the setpoint sent while PX4 is not in offboard
    a = _reconstructed(sent={"velocity_ned_mps": (2.0, 0.0, 0.5), "flown": False})
    b = _reconstructed()
    for obs in (a, b):
        _steady(obs, (1.0, 0.0, 0.0), 2.0, start_s=1.02)
    # THEN the estimate is the hard growth's, to rounding
    ea, eb = a.estimate(2.0), b.estimate(2.0)
    np.testing.assert_allclose(ea.half_width_mps2, eb.half_width_mps2, rtol=1e-9)
    np.testing.assert_allclose(ea.center_ned_mps2, eb.center_ned_mps2, atol=1e-9)


def test_a_hold_is_pxs_position_p():
    # GIVEN hover at the origin (positions given), a hold 1 m north at the same height
    hold = {"hold_position_ned_m": (1.0, 0.0, 0.0)}
    obs = _reconstructed((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), hold, p=(0.0, 0.0, 0.0))
    before = obs.estimate(1.0)
    _steady(obs, (0.0, 0.0, 0.0), 2.0, start_s=1.02, p=(0.0, 0.0, 0.0))
    est = obs.estimate(2.0)
    # THEN the center moves by K_i x MPC_XY_P x 1 m x 1 s, the half-width by little
    assert est.center_ned_mps2[0] - before.center_ned_mps2[0] == pytest.approx(0.38, abs=5e-3)
    assert est.half_width_mps2[0] - before.half_width_mps2[0] < 0.05
    # AND without positions a hold cannot be dead-reckoned: the hard growth
    blind = _reconstructed((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), hold)
    _steady(blind, (0.0, 0.0, 0.0), 2.0, start_s=1.02)
    assert blind.estimate(2.0).half_width_mps2[0] > 4.0


def test_pxs_vertical_clamp_shrinks_the_interval():
    # GIVEN the vertical integral near -g (a climb demand; thrust limits out of the way) and
    # a hold 1 m above: v_sp = -MPC_Z_P x 1 m, I_z would move by -2 m/s^2 in 1 s
    cfg = ObserverConfig(thrust_clear_max_mps2=100.0)
    hold = {"hold_position_ned_m": (0.0, 0.0, -1.0)}
    start = (0.0, 0.0, -GRAVITY_MPS2 + 0.5)
    obs = _reconstructed((0.0, 0.0, 0.0), start, hold, p=(0.0, 0.0, 0.0), config=cfg)
    before = obs.estimate(1.0)
    _steady(obs, (0.0, 0.0, 0.0), 2.0, start_s=1.02, p=(0.0, 0.0, 0.0))
    est = obs.estimate(2.0)
    # THEN PX4 clamps I_z at -g: both ends are pushed into the clamp and the interval ends
    # there, within the drift's 1 m/s^2 of it (it came in 0.5 above, +- its base)
    lo = est.center_ned_mps2[2] - est.half_width_mps2[2]
    hi = est.center_ned_mps2[2] + est.half_width_mps2[2]
    assert lo == pytest.approx(-GRAVITY_MPS2, abs=1e-6)
    assert hi < -GRAVITY_MPS2 + 1.1
    assert hi < before.center_ned_mps2[2] + before.half_width_mps2[2] + 0.6


def test_a_setpoint_change_costs_k_i_dv_times_the_delay_spread():
    # GIVEN steady hover, the integral reconstructed, then a step of the sent setpoint
    spread = ObserverConfig().setpoint_delay_spread_s
    obs = _reconstructed((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), {"velocity_ned_mps": (0, 0, 0)})
    _steady(obs, (0.0, 0.0, 0.0), 1.5, start_s=1.02)
    before = obs.estimate(1.5).half_width_mps2
    obs.on_sent(1.6, (1.0, 0.0, 0.0))
    _steady(obs, (0.0, 0.0, 0.0), 2.0, start_s=1.52)
    after = obs.estimate(2.0).half_width_mps2
    # THEN the x half-width grew by K_i x 1 m/s x spread (and a little)
    assert after[0] - before[0] == pytest.approx(0.4 * 1.0 * spread, abs=0.005)


@pytest.mark.parametrize(
    ("kwargs", "ok"),
    [
        ({"velocity_ned_mps": (math.nan, 0.0, 0.0)}, False),
        ({"velocity_ned_mps": (1e6, 0.0, 0.0)}, False),
        ({"velocity_ned_mps": "fast"}, False),
        ({"hold_position_ned_m": (0.0, math.inf, 0.0)}, False),
        ({"velocity_ned_mps": (1.0, 0.0, 0.0)}, True),
        ({}, True),  # nothing sent: unknown
    ],
)
def test_bad_setpoints_are_rejected_and_counted(kwargs, ok):
    obs = IntegralObserver()
    assert obs.on_sent(1.0, **kwargs) is ok
    assert obs.counters["rejected_setpoints"] == (0 if ok else 1)


def test_repeats_are_not_stored_and_stamps_must_increase():
    obs = IntegralObserver()
    for k in range(5):
        assert obs.on_sent(0.02 * k, (1.0, 0.0, 0.0))
    assert len(obs._sent) == 1
    assert not obs.on_sent(0.0, (2.0, 0.0, 0.0))
    assert obs.counters["setpoints"] == 5


# ----------------------------------------------------------------- the shim


@pytest.mark.slow
def test_shim_true_integral_stays_inside_with_the_stream_cut_and_the_setpoint_known():
    from tests.core.test_integral_observer import PROFILE, _velocity_ned, fly_shim, truth_at

    # GIVEN the px4-v1.16 pairing flying the profile, its stream cut for 3 s mid-flight,
    # and the observer told every setpoint sent (as the daemon tells it)
    flight = fly_shim(50.0, cut_at_s=30.0)
    changes, t = [], flight.offboard_s
    for v, seconds in PROFILE:
        changes.append((t, v))
        t += seconds
    obs = IntegralObserver()
    rows, k = [], 0
    for m in flight.messages:
        if m.get_type() == "ODOMETRY":
            t = m.time_usec * 1e-6
            while k < len(changes) and changes[k][0] <= t:
                obs.on_sent(*changes[k])
                k += 1
            obs.on_velocity(t, _velocity_ned(m), (m.x, m.y, m.z))
            est = obs.estimate(t)
            if est.known and t > flight.offboard_s:
                rows.append((t, est.center_ned_mps2, est.half_width_mps2))
        else:
            t = m.time_boot_ms * 1e-3
            ff = 0.0 if t >= flight.offboard_s else 5.0
            obs.on_target(t, (m.vx, m.vy, m.vz), (m.afx, m.afy, m.afz), ff)
    ts = np.array([r[0] for r in rows])
    c, b = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
    err = np.abs(c - truth_at(flight, ts))
    # THEN the truth is inside at every state (0.66 of the half-width at most, measured)
    assert np.all(err <= b)
    assert np.max(err / b) < 0.8
    # AND through the cut the horizontal half-width stays below 0.9 m/s^2 (a y step and its
    # brake inside the cut; the hard growth reaches the prior, g, in 2 s)
    cut = (ts > 30.5) & (ts < 33.0)
    assert cut.sum() > 100
    assert np.all(b[cut][:, :2] < 0.9)


# ----------------------------------------------------------------- PX4 SIH


@pytest.fixture(scope="module")
def replays():
    return {w: integral_effect.replay_v2(w) for w in integral_effect.WITHHELD_S}


@pytest.mark.slow
@pytest.mark.parametrize("withheld_s", integral_effect.WITHHELD_S)
def test_recording_truth_is_inside_the_dead_reckoned_interval(replays, withheld_s):
    # GIVEN PX4 SIH's v2 flight, its POSITION_TARGET stream withheld for withheld_s every
    # 4 s, the observer dead-reckoning with the velocity setpoints the recorder sent
    r = replays[withheld_s]
    assert r.t_s.size > 90 * withheld_s
    # THEN the reconstructed truth of the withheld rows is inside at >= 95 % (95.9-98.8 %
    # measured), and the interval meets the truth's own (its base) at >= 99.5 % (99.9-100)
    assert np.mean(np.all(r.inside, axis=1)) >= 0.95
    assert np.mean(np.all(r.consistent, axis=1)) >= 0.995
    # AND horizontally it stays narrow: median under 0.25 m/s^2 (0.13, 0.19 measured)
    assert np.all(np.median(r.half_width_ned_mps2[:, :2], axis=0) < 0.25)


@pytest.mark.slow
def test_recording_without_the_setpoint_the_interval_is_ten_times_wider(replays):
    hard = integral_effect.replay_v2(1.0, dead_reckoning=False)
    dr = replays[1.0]
    # THEN the hard growth holds the truth too, but is over ten times wider horizontally
    assert np.all(hard.inside)
    ratio = np.median(hard.half_width_ned_mps2, axis=0) / np.median(dr.half_width_ned_mps2, axis=0)
    assert np.all(ratio[:2] > 10.0)
