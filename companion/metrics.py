"""Figures of a guarded flight computed from its filter steps (pure: no I/O, no clock).

Standard library only, so that every summary computes the same figure with the same
function: the in-process ``backstop demo`` (``companion/demo_inprocess.py``), the shim's
in-process closed loop (``sitl_shim/harness/closed_loop.py``) and ``make demo``
(``sitl_shim/harness/demo.py``, which reads the daemon's decision log after the flight).

Setpoint chatter (:func:`chatter`): how often the setpoint sent jumps while the planner's wish
holds still, once an intervention has had time to settle. Each step is a :class:`FilterStep`;
:func:`steps_from_decision_log` builds them from the daemon's decision log as ``backstop
replay --dump`` prints it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

__all__ = [
    "CHATTER_JUMP_MPS",
    "CHATTER_SETTLE_S",
    "CHATTER_V_DES_TOLERANCE_MPS",
    "Chatter",
    "FilterStep",
    "chatter",
    "steps_from_decision_log",
]

CHATTER_JUMP_MPS = 1.0
"""A sent setpoint that differs from the one before by more than this (Euclidean) jumps."""
CHATTER_V_DES_TOLERANCE_MPS = 0.05
"""v_des counts as unchanged while it moves by at most this from one step to the next: the
planner's floats jitter (a MAVLink client's float32 setpoints, a heading recomputed from a
pose each step), far below a jump."""
CHATTER_SETTLE_S = 0.5
"""Only steps more than this long after the first step of their intervention count."""


class FilterStep(NamedTuple):
    """One filter step as sent.

    ``t_s``: the step's time, s (non-decreasing). ``v_des``: the planner's wish (3,) m/s as
    the filter took it (``Decision.v_des``, after its speed clamp). ``sent``: the velocity of
    the setpoint sent (3,) m/s: ``v_safe`` for a velocity setpoint; for a position hold, the
    velocity feed-forward it was sent with, zero when it carried none. ``intervening``: the
    filter changed the command on this step (``Decision.intervening``). ``hold``: the
    setpoint was a position hold.
    """

    t_s: float
    v_des: Sequence[float]
    sent: Sequence[float]
    intervening: bool
    hold: bool = False


@dataclass(frozen=True)
class Chatter:
    """What :func:`chatter` counted. ``rate`` is ``count / eligible_steps`` (None without an
    eligible step); ``with_hold`` of the ``count`` jumps had a position hold on one side or
    both; ``runs`` is the number of interventions (maximal runs of intervening steps) in the
    sequence, judged per step: it can exceed the daemon's ``interventions`` counter, which
    ends an intervention only after 0.5 s without one and leaves fail-safes out."""

    count: int
    eligible_steps: int
    runs: int
    with_hold: int

    @property
    def rate(self) -> float | None:
        return self.count / self.eligible_steps if self.eligible_steps else None

    def as_dict(self) -> dict:
        rate = self.rate
        return {
            "count": self.count,
            "eligible_steps": self.eligible_steps,
            "rate": None if rate is None else round(rate, 4),
            "intervention_runs": self.runs,
            "with_hold": self.with_hold,
            "jump_mps": CHATTER_JUMP_MPS,
            "v_des_tolerance_mps": CHATTER_V_DES_TOLERANCE_MPS,
            "settle_s": CHATTER_SETTLE_S,
        }


def _vector(value: Sequence[float], name: str, index: int) -> tuple[float, float, float]:
    v = tuple(float(c) for c in value)
    if len(v) != 3:
        raise ValueError(f"step {index}: {name} must have 3 components, got {len(v)}")
    return v  # type: ignore[return-value]


def chatter(
    steps: Iterable[FilterStep | Sequence],
    *,
    jump_mps: float = CHATTER_JUMP_MPS,
    v_des_tolerance_mps: float = CHATTER_V_DES_TOLERANCE_MPS,
    settle_s: float = CHATTER_SETTLE_S,
) -> Chatter:
    """Count the sent setpoints that jump while v_des is unchanged, inside interventions.

    ``steps``: consecutive filter steps in time order, each a :class:`FilterStep` or a tuple
    ``(t_s, v_des, sent, intervening[, hold])``. Step k is compared with step k-1, the step
    before it in the sequence:

    - an *intervention* is a maximal run of consecutive steps with ``intervening`` true; it
      starts at the time t_0 of its first step;
    - step k is *eligible* when it belongs to an intervention, t_k - t_0 > ``settle_s``
      (strictly later than 0.5 s after the run's first step; so step k-1 is in the same run)
      and v_des is unchanged: |v_des_k - v_des_(k-1)| <= ``v_des_tolerance_mps`` (Euclidean
      norm, 0.05 m/s);
    - an eligible step *chatters* when |sent_k - sent_(k-1)| > ``jump_mps`` (Euclidean norm,
      1.0 m/s).

    A position hold's ``sent`` is its feed-forward velocity (zero without one), so a switch
    between a hold and a velocity setpoint counts as the jump between the two velocities.
    A step with a non-finite v_des difference is not eligible; one with a non-finite sent
    difference does not chatter. Steps outside interventions never count, nor do those of an
    intervention's first ``settle_s``.

    Returns :class:`Chatter`: the ``count`` of chattering steps, the ``eligible_steps`` (so
    ``count / eligible_steps`` is a rate), the number of interventions (``runs``) and of
    jumps with a hold on either side.
    """
    count = eligible = runs = with_hold = 0
    prev: tuple | None = None  # (v_des, sent, intervening, hold) of step k-1
    run_start_s = math.nan
    for k, step in enumerate(steps):
        t_s, v_des, sent, intervening, *rest = step
        t_s = float(t_s)
        v_des = _vector(v_des, "v_des", k)
        sent = _vector(sent, "sent", k)
        intervening = bool(intervening)
        hold = bool(rest[0]) if rest else False
        if intervening and not (prev is not None and prev[2]):
            runs += 1
            run_start_s = t_s
        if (
            intervening
            and prev is not None  # (then step k-1 is in the same run)
            and t_s - run_start_s > settle_s
            and math.dist(v_des, prev[0]) <= v_des_tolerance_mps
        ):
            eligible += 1
            if math.dist(sent, prev[1]) > jump_mps:
                count += 1
                with_hold += int(hold or prev[3])
        prev = (v_des, sent, intervening, hold)
    return Chatter(count, eligible, runs, with_hold)


def _decision_intervening(decision: dict) -> bool:
    """``Decision.intervening`` from a logged decision dict (as ``companion.replay`` reads
    it): every reason but "pass", and "no_command" only where v_safe differs from v_des."""
    reason = decision.get("reason")
    if reason == "pass":
        return False
    if reason == "no_command":
        pairs = zip(_floats(decision["v_safe"]), _floats(decision["v_des"]), strict=True)
        return any(abs(a - b) > 1e-9 for a, b in pairs)
    return True


def _floats(values) -> list[float]:
    return [math.nan if v is None else float(v) for v in values]


def steps_from_decision_log(records: Iterable[dict]) -> list[FilterStep]:
    """:class:`FilterStep` s from the daemon's decision log records, as ``backstop replay
    --dump`` prints them (one JSON object per line, non-finite numbers as null).

    Each "step" record gives one step: ``t_s`` its ``now_s`` (vehicle time), ``v_des`` and
    ``intervening`` from its decision, ``sent`` the decision's ``v_safe``, which is what the
    daemon sends: the velocity setpoint, or a hold's feed-forward (``v_safe`` where non-zero,
    else none, i.e. zero); ``hold`` when the decision has a "hold". A "sent" record (a command
    sent instead of the last step's decision) replaces that step's ``sent`` (not a hold).
    Other records are skipped.
    """
    out: list[FilterStep] = []
    for rec in records:
        kind = rec.get("kind")
        if kind == "step":
            d = rec["decision"]
            out.append(
                FilterStep(
                    float(rec["now_s"]),
                    _floats(d["v_des"]),
                    _floats(d["v_safe"]),
                    _decision_intervening(d),
                    d.get("hold") is not None,
                )
            )
        elif kind == "sent" and out:
            out[-1] = out[-1]._replace(sent=_floats(rec["command"][:3]), hold=False)
    return out
