"""The campaign's faults and commands (``scenario_faults``, ``scenario_commands``): each does
what it says, within its bound, the same for the same seed."""

from __future__ import annotations

import numpy as np
import pytest

from sitl_shim.harness.closed_loop import ConstantVelocity, run_closed_loop
from sitl_shim.harness.scenario_commands import (
    MAX_COMMAND_MPS,
    AlongObstacle,
    StickNoisePilot,
    command_plan,
    parse_commands,
)
from sitl_shim.harness.scenario_faults import (
    FAULTS,
    GUST_BOUND_N,
    MAX_SETPOINT_DELAY_S,
    CommandLink,
    LatencySpikes,
    ScanDropout,
    fault_plan,
    gust,
    parse_faults,
)

PHYSICS_DT_S = 0.001  # the shim's 1 kHz physics step


class _Clock:
    """The part of ``Simulation`` a ``CommandLink`` drives: whole 1 ms steps."""

    dt_s = PHYSICS_DT_S

    def __init__(self) -> None:
        self.steps = 0

    @property
    def t_s(self) -> float:
        return self.steps * self.dt_s

    def run_until(self, t_s: float) -> None:
        while self.t_s < t_s - 0.5 * self.dt_s:
            self.steps += 1


class _FixedDelay:
    """Latency spikes stand-in: ``delays[t]`` s for a setpoint sent at t, else none."""

    def __init__(self, delays: dict[float, float]) -> None:
        self.delays = delays

    def delay_s(self, t_s: float) -> float:
        return self.delays.get(round(t_s, 6), 0.0)


def test_a_delayed_setpoint_arrives_late_and_holds_back_the_ones_behind_it():
    # GIVEN a link on which the setpoint sent at 0.02 s is delayed by 70 ms
    clock = _Clock()
    link = CommandLink(_FixedDelay({0.02: 0.07}))
    arrived: list[tuple[str, float]] = []
    for k in range(6):  # the filter's 50 Hz: 0, 20, ..., 100 ms
        t = round(0.02 * k, 6)
        link.send(t, lambda name=f"sp{k}", c=clock: arrived.append((name, c.t_s)))
        link.run_until(clock, t + 0.02)
    # THEN each arrives on the physics step of its time: sp0 at once, sp1 70 ms late, sp2
    # to sp4 (sent at 40-80 ms) behind it at 90 ms (in order, as a serial link), sp5 on time
    times = dict(arrived)
    assert [name for name, _ in arrived] == [f"sp{k}" for k in range(6)]
    assert times["sp0"] == pytest.approx(0.0, abs=1e-9)
    assert times["sp1"] == pytest.approx(0.09, abs=PHYSICS_DT_S)
    for k in (2, 3, 4):
        assert times[f"sp{k}"] == pytest.approx(0.09, abs=PHYSICS_DT_S)
    assert times["sp5"] == pytest.approx(0.10, abs=PHYSICS_DT_S)
    assert link.sent == 6
    assert link.delayed == 4
    assert link.max_delay_s == pytest.approx(0.07)


def test_latency_spikes_delay_by_at_most_the_bound_and_only_inside_a_spike():
    spikes = LatencySpikes(2.0, 0.3, MAX_SETPOINT_DELAY_S, seed=5)
    t = np.arange(0.0, 120.0, 0.02)
    delays = np.array([spikes.delay_s(float(x)) for x in t])
    inside = np.array([spikes.in_spike(float(x)) for x in t])
    assert np.all(delays[~inside] == 0.0)
    assert np.all((delays >= 0.0) & (delays <= MAX_SETPOINT_DELAY_S))
    # spikes every 2 s on average, 0.3 s long: ~15 % of the time (60 spikes in 120 s; the
    # count is Poisson, so a 5-sigma band: 9 % to 21 %)
    assert 0.09 < inside.mean() < 0.21
    # the same seed, the same delays, whatever order they are asked in
    again = LatencySpikes(2.0, 0.3, MAX_SETPOINT_DELAY_S, seed=5)
    assert [again.delay_s(float(x)) for x in t[::-1]][::-1] == delays.tolist()


def test_gusts_stay_within_the_bound_on_every_axis_and_reach_half_of_it():
    plan = fault_plan(3, FAULTS)
    assert plan["gust"]["bound_n"] == GUST_BOUND_N == 1.0
    wind = gust(plan)
    for t in np.arange(0.0, 120.0, 0.005):
        wind.force_ned(float(t))
    # |F| <= 1 N, so each axis too; each gust peaks at 0.5-1 x the bound, and in 120 s of
    # gusts every 1-4 s on average some are near an axis' direction
    assert np.all(wind.max_abs_force_n <= GUST_BOUND_N)
    assert wind.max_abs_force_n.max() >= 0.5 * GUST_BOUND_N


def test_a_dropped_scan_is_dropped_and_the_rate_is_the_asked_one():
    drop = ScanDropout(0.2, seed=9)
    stamps = np.arange(0.1, 1000.0, 0.1)
    dropped = np.array([drop.drops(float(s)) for s in stamps])
    # binomial over ~10 000 scans: sigma 0.004, a 5-sigma band
    assert abs(dropped.mean() - 0.2) < 0.02
    assert drop.scans == len(stamps)
    assert drop.dropped == int(dropped.sum())
    # the same stamp, the same answer
    again = ScanDropout(0.2, seed=9)
    assert [again.drops(float(s)) for s in stamps[:50]] == dropped[:50].tolist()


class _DropAll:
    def __init__(self) -> None:
        self.dropped = 0

    def drops(self, stamp_s: float) -> bool:
        self.dropped += 1
        return True


def test_the_companion_never_sees_a_dropped_scan():
    # GIVEN a closed loop in which every scan is dropped before the companion
    drop = _DropAll()
    r = run_closed_loop(
        "scene-wall:distance_m=6",
        ConstantVelocity([0.0, 0.0, 0.0]),
        duration_s=0.4,
        seed=1,
        settle_s=0.2,
        scan_dropout=drop,
    )
    # THEN scans were taken (10 Hz, take-off included) and the filter's cloud stayed empty
    assert drop.dropped > 10
    assert r["filter"]["cloud_points_max"] == 0


def test_fault_and_command_plans_are_seeded_and_independent():
    # each fault's draws are the same whichever others are on
    full = fault_plan(11, FAULTS)
    assert fault_plan(11, ("lidar",)) == {"lidar": full["lidar"]}
    assert fault_plan(11, FAULTS) == full
    assert fault_plan(12, FAULTS) != full
    assert set(fault_plan(11, ())) == set()
    assert command_plan(11, ("at", "along", "pilot")) == command_plan(11, ("at", "along", "pilot"))
    kinds = {command_plan(s, ("at", "along", "pilot"))["kind"] for s in range(60)}
    assert kinds == {"at", "along", "pilot"}
    assert parse_faults("all") == FAULTS
    assert parse_faults("latency,gust") == ("gust", "latency")
    assert parse_commands("pilot") == ("pilot",)
    for bad in ("wind", "gust,wind", ""):
        with pytest.raises(ValueError, match="faults"):
            parse_faults(bad if bad else " ")
    with pytest.raises(ValueError, match="commands"):
        parse_commands("fast")


def test_the_stick_noise_pilot_stays_within_5_mps_and_varies():
    # GIVEN a 4.5 m/s command with the largest stick noise drawn (2 m/s)
    pilot = StickNoisePilot([4.5, 0.0, 0.0], noise_mps=2.0, bandwidth_hz=2.0, seed=4)
    v = np.array([pilot(float(t), np.zeros(16))[0] for t in np.arange(0.0, 20.0, 0.02)])
    speed = np.linalg.norm(v, axis=1)
    assert speed.max() <= MAX_COMMAND_MPS + 1e-12
    # the noise moves the command sideways and (a third as much) vertically
    assert np.ptp(v[:, 1]) > 0.5
    assert np.abs(v[:, 2]).max() <= 2.0 / 3.0 + 1e-12


def test_the_along_command_turns_along_the_obstacle_at_the_reach_time():
    cmd = AlongObstacle([1.0, 0.0, 0.0], speed_mps=3.0, reach_s=2.0, lean_deg=30.0, side=1)
    first, _ = cmd(1.99, np.zeros(16))
    second, _ = cmd(2.0, np.zeros(16))
    assert np.allclose(first, [3.0, 0.0, 0.0])
    # along (+y, perpendicular to the approach) pressed 30 deg into the obstacle (+x)
    assert np.allclose(second, [3.0 * np.sin(np.radians(30)), 3.0 * np.cos(np.radians(30)), 0])
