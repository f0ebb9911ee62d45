"""Status: STATUSTEXT events at intervention/fault edges, named values, the JSON document."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np

from companion.core.decision import Decision, Reason
from companion.daemon.status import StatusReporter

RADIUS_M = 0.25


def _decision(reason: Reason, v_safe=(1.0, 0.0, 0.0), v_des=(1.0, 0.0, 0.0), lam=1.0):
    base = Decision.backup(0.0, reason, v_des)
    return dataclasses.replace(
        base,
        v_safe=np.array(v_safe, dtype=float),
        v_des=np.array(v_des, dtype=float),
        lambda_=lam,
        h_now_m=1.0,
        h_T_m=0.5,
        nearest_distance_m=1.5,
        reason=reason,
    )


def test_intervention_start_and_end_with_hold():
    # GIVEN a reporter with a 0.5 s end hold
    rep = StatusReporter(RADIUS_M, end_hold_s=0.5)
    assert rep.on_decision(_decision(Reason.PASS), 0.0) == []
    # WHEN the filter starts blending THEN one WARNING "intervening"
    ev = rep.on_decision(_decision(Reason.BLENDED, v_safe=(0.5, 0, 0), lam=0.5), 0.1)
    assert len(ev) == 1
    assert "intervening" in ev[0].text
    assert ev[0].severity == 4
    assert rep.on_decision(_decision(Reason.BLENDED, v_safe=(0.4, 0, 0), lam=0.4), 0.12) == []
    # WHEN it passes again THEN the end waits for the hold (no flapping) ...
    assert rep.on_decision(_decision(Reason.PASS), 0.62) == []
    # ... and is announced once the hold has passed
    ev = rep.on_decision(_decision(Reason.PASS), 0.62 + 1e-6)
    assert [e.text for e in ev] == ["Backstop: intervention ended"]
    assert rep.interventions == 1


def test_fault_start_clear_and_repeat_count():
    rep = StatusReporter(RADIUS_M, repeat_s=5.0)
    stale = Decision.backup(0.0, Reason.STALE_CLOUD)
    ev = rep.on_decision(stale, 0.0)
    assert len(ev) == 1
    assert "stale" in ev[0].text
    assert ev[0].severity == 3
    assert rep.on_decision(stale, 0.02) == []  # still the same fault: no repeat
    assert rep.active_faults() == ["stale_cloud"]
    ev = rep.on_decision(_decision(Reason.PASS), 0.04)
    assert [e.text for e in ev] == ["Backstop: stale_cloud cleared"]
    # a recurrence within repeat_s is counted but not re-announced, nor is its end; after
    # repeat_s it is announced with its count, and so is its end
    assert rep.on_decision(stale, 1.0) == []
    assert rep.on_decision(_decision(Reason.PASS), 1.1) == []
    ev = rep.on_decision(stale, 6.0)
    assert len(ev) == 1
    assert "(x3)" in ev[0].text
    assert rep.fault_counts()["stale_cloud"] == 3
    ev = rep.on_decision(_decision(Reason.PASS), 6.1)
    assert [e.text for e in ev] == ["Backstop: stale_cloud cleared"]


def test_a_flapping_fault_makes_two_texts_per_repeat_period_not_two_per_flap():
    # GIVEN a fault that starts and clears every 20 ms for 10 s (a flood of bad state)
    rep = StatusReporter(RADIUS_M, repeat_s=5.0)
    stale = Decision.backup(0.0, Reason.STALE_STATE)
    texts = []
    for k in range(250):
        texts += rep.on_decision(stale, 0.04 * k)
        texts += rep.on_decision(_decision(Reason.PASS), 0.04 * k + 0.02)
    # THEN it is counted every time but announced (start and end) once per repeat_s
    assert rep.fault_counts()["stale_state"] == 250
    assert len(texts) == 4


def test_no_command_hover_is_not_an_intervention():
    rep = StatusReporter(RADIUS_M)
    d = _decision(Reason.NO_COMMAND, v_safe=(0, 0, 0), v_des=(0, 0, 0))
    assert rep.on_decision(d, 0.0) == []
    assert not rep.intervening


def test_named_values_and_document_fields():
    rep = StatusReporter(RADIUS_M)
    d = _decision(Reason.BLENDED, v_safe=(1.0, 2.0, 3.0), v_des=(2.0, 2.0, 3.0), lam=0.7)
    rep.on_decision(d, 0.0)
    rep.step_s.extend([0.001, 0.002])
    rep.latency_s.append(0.0005)
    names = dict(rep.named_values(d))
    assert names == {"bs_lambda": 0.7, "bs_h": 1.0, "bs_clear": 1.5 - RADIUS_M}
    doc = rep.document(extra_key=1)
    # THEN the documented keys are there, velocities in NED, strict JSON
    for key in (
        "schema",
        "reason",
        "intervening",
        "failsafe",
        "faults",
        "lambda",
        "h_m",
        "h_T_m",
        "clearance_m",
        "v_des_ned",
        "v_safe_ned",
        "step_ms",
        "latency_ms",
    ):
        assert key in doc, key  # fmt: skip
    assert doc["v_safe_ned"] == [1.0, -2.0, -3.0]
    assert doc["clearance_m"] == 1.25
    assert doc["extra_key"] == 1
    assert doc["step_ms"]["max"] == 2.0
    assert doc["latency_ms"]["p50"] == 0.5
    json.dumps(doc, allow_nan=False)


def test_document_of_a_failsafe_has_nulls_not_nans():
    rep = StatusReporter(RADIUS_M)
    rep.on_decision(Decision.backup(3.0, Reason.NO_CLOUD), 0.0)
    doc = rep.document()
    assert doc["failsafe"]
    assert doc["faults"] == ["no_cloud"]
    assert doc["h_T_m"] is None
    assert doc["clearance_m"] is None
    assert not any(isinstance(v, float) and not math.isfinite(v) for v in doc.values())
    json.dumps(doc, allow_nan=False)
    assert StatusReporter(RADIUS_M).document()["reason"] is None
