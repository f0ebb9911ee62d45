"""Setpoint chatter (``companion.metrics``) on hand-built step sequences."""

from __future__ import annotations

import math

import pytest

from companion.metrics import FilterStep, chatter, steps_from_decision_log

V_DES = (5.0, 0.0, 0.0)


def _t(k: int) -> float:
    """Step k of the daemon's 50 Hz (k / 50: 25 steps after step j is exactly 0.5 s later for
    the j used here, which the tests check where it matters)."""
    return k / 50.0


def _bang_bang(n: int, first: int = 0, intervening: bool = True) -> list[FilterStep]:
    """Steps first..first+n-1 at 50 Hz, constant v_des, the setpoint sent alternating 0 and
    5 m/s north."""
    return [
        FilterStep(_t(first + k), V_DES, (5.0 * (k % 2), 0.0, 0.0), intervening) for k in range(n)
    ]


def test_a_steady_intervention_with_no_jumps_counts_zero():
    # GIVEN 4 s of one intervention whose setpoint creeps by 0.02 m/s per step (v_des held)
    steps = [FilterStep(_t(k), V_DES, (1.0 + 0.02 * k, 0.0, 0.0), True) for k in range(200)]
    # WHEN counted
    c = chatter(steps)
    # THEN nothing chatters, though every step after the first 0.5 s was eligible
    assert c.count == 0
    assert c.eligible_steps == 200 - 26  # k = 26 (0.52 s) ... 199
    assert c.runs == 1
    assert c.rate == 0.0


def test_bang_bang_counts_each_jump_after_the_first_half_second_of_the_run_only():
    # GIVEN a 0/5 m/s bang-bang for 2 s (k = 0..99) under a constant v_des, one intervention
    c = chatter(_bang_bang(100))
    # THEN every jump strictly later than 0.5 s after the run's first step counts: k = 26..99
    # (k = 25 is at exactly 0.5 s), none within the first 0.5 s
    assert (c.count, c.eligible_steps) == (74, 74)
    assert c.rate == 1.0
    # AND a sequence no longer than 0.5 s counts nothing
    assert chatter(_bang_bang(26)).count == 0
    assert chatter(_bang_bang(27)).count == 1


def test_each_intervention_has_its_own_first_half_second():
    # GIVEN two bang-bang interventions of 1 s each (k = 0..49), one pass step between them
    first = _bang_bang(50)
    gap = [FilterStep(_t(50), V_DES, V_DES, False)]
    second = _bang_bang(50, first=51)
    assert _t(51 + 25) - _t(51) == 0.5  # the boundary step is exactly at 0.5 s
    c = chatter(first + gap + second)
    # THEN each counts its own steps after its own first 0.5 s: k = 26..49, twice
    assert c.runs == 2
    assert (c.count, c.eligible_steps) == (2 * 24, 2 * 24)


def test_a_v_des_change_suppresses_the_count_at_that_step():
    # GIVEN the bang-bang, with the planner's wish stepping from 5 to 4 m/s at step 40 and
    # back to 5 at step 60
    steps = _bang_bang(100)
    for k in range(40, 60):
        steps[k] = steps[k]._replace(v_des=(4.0, 0.0, 0.0))
    c = chatter(steps)
    # THEN the two steps where v_des changed are not eligible and not counted; the rest are
    assert (c.count, c.eligible_steps) == (72, 72)


def test_steps_outside_interventions_never_count():
    # GIVEN the bang-bang with the filter not intervening
    c = chatter(_bang_bang(100, intervening=False))
    # THEN nothing is eligible, nothing counts, and there is no rate
    assert (c.count, c.eligible_steps, c.runs, c.rate) == (0, 0, 0, None)
    # GIVEN it intervening on every other step (each run one step long, never 0.5 s old)
    steps = [s._replace(intervening=k % 2 == 0) for k, s in enumerate(_bang_bang(100))]
    c = chatter(steps)
    assert (c.count, c.eligible_steps, c.runs) == (0, 0, 50)
    # GIVEN a pass step in the middle of the bang-bang THEN the run restarts after it: the
    # jumps within 0.5 s after the restart (k = 61..86) and the pass step itself do not count
    steps = _bang_bang(100)
    steps[60] = steps[60]._replace(intervening=False)
    assert _t(86) - _t(61) == 0.5
    c = chatter(steps)
    assert c.count == (60 - 26) + (100 - 87)


def _run_then(last: FilterStep) -> list[FilterStep]:
    """A settled intervention (0.6 s, nothing moving), then ``last`` at 0.62 s."""
    steps = [FilterStep(_t(k), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), True) for k in range(31)]
    return [*steps, last._replace(t_s=_t(31))]


def test_the_jump_threshold_is_strictly_more_than_1_mps_in_euclidean_norm():
    def counted(sent) -> int:
        return chatter(_run_then(FilterStep(0.0, (0.0, 0.0, 0.0), sent, True))).count

    assert counted((1.0, 0.0, 0.0)) == 0  # exactly 1 m/s: not more than 1
    assert counted((1.0 + 1e-9, 0.0, 0.0)) == 1
    assert counted((0.0, 0.0, -1.0 - 1e-9)) == 1  # any axis, either sign
    assert counted((0.6, 0.6, 0.6)) == 1  # each axis < 1, the norm 1.04 > 1
    assert counted((0.5, 0.5, 0.5)) == 0  # the norm 0.87


def test_the_v_des_tolerance_is_0_05_mps_inclusive_in_euclidean_norm():
    def eligible(v_des) -> int:
        return chatter(_run_then(FilterStep(0.0, v_des, (2.0, 0.0, 0.0), True))).eligible_steps

    base = 31 - 26  # the settled run's own eligible steps, k = 26..30
    assert eligible((0.05, 0.0, 0.0)) == base + 1  # exactly 0.05 m/s: unchanged
    assert eligible((0.0, -0.05, 0.0)) == base + 1
    assert eligible((0.05 + 1e-9, 0.0, 0.0)) == base  # more: changed
    assert eligible((0.03, 0.03, 0.03)) == base  # each axis < 0.05, the norm 0.052
    assert eligible((math.nan, 0.0, 0.0)) == base  # not finite: not eligible


def test_the_settle_time_is_strictly_more_than_half_a_second_from_the_runs_first_step():
    jump = (0.0, 0.0, 0.0), (5.0, 0.0, 0.0)
    steps = [
        FilterStep(10.0, (1.0, 0.0, 0.0), jump[0], False),  # before the run: no start
        # (times with exact binary fractions: 10.75 - 10.25 is exactly 0.5)
        FilterStep(10.25, (1.0, 0.0, 0.0), jump[1], True),  # the run starts here
        FilterStep(10.5, (1.0, 0.0, 0.0), jump[0], True),
        FilterStep(10.75, (1.0, 0.0, 0.0), jump[1], True),  # exactly 0.5 s after 10.25
        FilterStep(10.7500001, (1.0, 0.0, 0.0), jump[0], True),  # more than 0.5 s
    ]
    c = chatter(steps)
    assert (c.count, c.eligible_steps, c.runs) == (1, 1, 1)
    # AND the settle time and thresholds are parameters
    assert chatter(steps, settle_s=0.2).count == 3
    assert chatter(steps, jump_mps=5.0).count == 0
    assert chatter(steps, settle_s=0.2, v_des_tolerance_mps=0.0).eligible_steps == 3


def test_a_hold_counts_as_its_sent_velocity_and_is_reported():
    # GIVEN a settled intervention that switches from 3 m/s to a hold without feed-forward
    # (sent velocity zero), then to a hold moving at 0.5 m/s, then back to 3 m/s
    steps = _run_then(FilterStep(0.0, (0.0, 0.0, 0.0), (3.0, 0.0, 0.0), True))
    steps.append(FilterStep(_t(32), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), True, True))
    steps.append(FilterStep(_t(33), (0.0, 0.0, 0.0), (0.5, 0.0, 0.0), True, True))
    steps.append(FilterStep(_t(34), (0.0, 0.0, 0.0), (3.0, 0.0, 0.0), True))
    c = chatter(steps)
    # THEN 0 -> 3 m/s, 3 -> 0 (into the hold) and 0.5 -> 3 (out of it) jump; 0 -> 0.5 (hold
    # to hold) does not; two of the jumps had a hold on one side
    assert c.count == 3
    assert c.with_hold == 2
    d = c.as_dict()
    assert (d["count"], d["eligible_steps"], d["with_hold"]) == (3, 9, 2)
    assert d["rate"] == 0.3333
    assert (d["jump_mps"], d["v_des_tolerance_mps"], d["settle_s"]) == (1.0, 0.05, 0.5)


def test_plain_tuples_are_steps_and_a_bad_vector_is_refused():
    assert chatter([(_t(k), V_DES, (5.0 * (k % 2), 0, 0), True) for k in range(30)]).count == 4
    assert chatter([]).as_dict()["rate"] is None
    with pytest.raises(ValueError, match="step 1: sent must have 3 components"):
        chatter([(0.0, V_DES, (0, 0, 0), True), (0.02, V_DES, (0, 0), True)])


def _logged(now_s, reason, v_des, v_safe, **extra) -> dict:
    decision = {"t": now_s, "reason": reason, "v_des": v_des, "v_safe": v_safe, **extra}
    return {"kind": "step", "now_s": now_s, "decision": decision}


def test_steps_from_the_decision_log_dump_follow_decision_intervening_and_what_was_sent():
    # GIVEN records as `backstop replay --dump` prints them
    records = [
        {"kind": "header", "version": 1},
        {"kind": "cloud", "cloud_id": 1, "n_points": 10},
        _logged(1.00, "pass", [1, 0, 0], [1, 0, 0]),
        _logged(1.02, "no_command", [0, 0, 0], [0, 0, 0]),
        _logged(1.04, "no_command", [0, 0, 0], [0.5, 0, 0]),
        _logged(1.06, "blended", [5, 0, 0], [4, 0, 0]),
        _logged(1.08, "backup_commit", [5, 0, 0], [0, 0, 0], hold=[1.0, 2.0, 3.0]),
        _logged(1.10, "backup_commit", [5, 0, None], [0.2, 0, 0], hold=[1.0, 2.0, 3.0]),
        {"kind": "sent", "now_s": 1.11, "command": [0.0, 0.0, 0.0, 0.0]},
    ]
    steps = steps_from_decision_log(records)
    # THEN one step per step record, intervening as Decision.intervening says (no command
    # with zero sent is not an intervention), holds marked, a later sent record in force
    assert [s.t_s for s in steps] == [1.00, 1.02, 1.04, 1.06, 1.08, 1.10]
    assert [s.intervening for s in steps] == [False, False, True, True, True, True]
    assert [s.hold for s in steps] == [False, False, False, False, True, False]
    assert list(steps[3].sent) == [4.0, 0.0, 0.0]
    assert list(steps[5].sent) == [0.0, 0.0, 0.0]
    assert math.isnan(steps[5].v_des[2])  # null (non-finite) read as NaN
