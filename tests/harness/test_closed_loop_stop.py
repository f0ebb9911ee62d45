"""``run_closed_loop``'s early stop and its estimator override (issue 11: the cave bench ends
when the exploration is done, under the px4-sih estimator and a 1 N gust)."""

from __future__ import annotations

import numpy as np
import pytest

from sitl_shim.disturbance import DisturbanceProfile
from sitl_shim.harness.closed_loop import run_closed_loop

COMMAND_PERIOD_S = 0.02  # FilterConfig's default 50 Hz: the stop is checked once a tick


class _DoneAfter:
    """Hover; ``done`` turns true at ``done_s`` (as the explorer's when nothing is left)."""

    def __init__(self, done_s: float) -> None:
        self.done_s = done_s
        self.done = False

    def __call__(self, t_s, x_core):
        self.done = self.done or t_s >= self.done_s
        return np.zeros(3), 0.0


def test_the_flight_ends_when_the_planner_is_done_not_at_the_time_limit():
    # GIVEN a planner that is done after 1 s of a flight allowed 30 s, the paper pairing with
    # the px4-sih estimator in place of its exact one, and a 1 N gust
    planner = _DoneAfter(1.0)
    gust = DisturbanceProfile(kind="gust", amplitude_n=1.0, seed=0)
    # WHEN it flies with the stop "when the planner is done"
    r = run_closed_loop(
        "wall", planner, duration_s=30.0, preset="paper", shim_gains="paper",
        estimator="px4-sih", disturbance=gust, stop_when=lambda t_s: planner.done,
        record_trace=True,
    )  # fmt: skip
    # THEN the guarded flight ended at the tick after done, long before 30 s
    assert r["stopped_early"]
    assert 1.0 <= r["duration_s"] <= 1.0 + 2 * COMMAND_PERIOD_S + 1e-9
    # AND the shim flew on the px4-sih estimate (the filter was given it: not the truth)
    assert r["estimator"] == "px4-sih"
    err = np.linalg.norm(r["trace"]["est_pos"] - r["trace"]["pos"], axis=1)
    assert err.max() > 0.01
    assert r["disturbance_bound_n"] == 1.0


def test_without_a_stop_or_never_true_the_flight_lasts_its_duration():
    # GIVEN a stop that never fires, on the pairing's own (exact) estimate
    r = run_closed_loop(
        "wall", _DoneAfter(0.1), duration_s=1.5, preset="paper", shim_gains="paper",
        stop_when=lambda t_s: False,
    )  # fmt: skip
    # THEN the flight is the whole duration and says it did not stop early
    assert not r["stopped_early"]
    assert r["duration_s"] == pytest.approx(1.5, abs=COMMAND_PERIOD_S)
    assert r["estimator"] == "ideal"
    assert r["disturbance_bound_n"] == 0.0
