"""Replay: a real filter run replays with zero differences; tampering and torn tails are seen."""

from __future__ import annotations

import dataclasses
import json
from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from companion.core.spatial_index import PointIndex
from companion.decision_log import MAGIC, DecisionLogWriter, read_log
from companion.replay import replay_log, replay_main, tree_from_ordered_points

from . import _decision_log_helpers as scene_mod
from ._decision_log_helpers import run_scene, write_scene_log


@pytest.fixture(scope="module")
def scene_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "scene.bdl"
    writer, decisions = write_scene_log(path)
    assert writer.errors == 0
    return path, decisions


def test_a_real_run_replays_with_zero_differences(scene_log):
    # GIVEN a log written by a real filter run (clouds, fail-safes, a missed deadline, a reset)
    path, decisions = scene_log
    # WHEN it is replayed
    report = replay_log(path)
    # THEN every compared step matches exactly and the summary reflects the run
    assert report.ok
    assert report.differences == 0
    assert report.steps == len(decisions)
    assert report.not_compared == 1  # the deadline_missed step
    assert report.compared == report.matches == len(decisions) - 1
    assert report.reasons == dict(Counter(d.reason.value for d in decisions))
    assert report.interventions == sum(d.intervening for d in decisions)
    assert report.clouds == 6
    assert report.missing_clouds == 0
    assert report.sent_records == 1
    assert not report.truncated
    assert report.max_abs_v_safe_error_mps == 0.0
    finite_h = [d.h_now_m for d in decisions if np.isfinite(d.h_now_m)]
    assert report.min_h_m == pytest.approx(min(finite_h), abs=1e-6)
    # AND the run did exercise the filter (it slowed down for the wall: blended, or a
    # candidate held for commit_hold_s failed the commit check)
    guarded = ("blended", "backup_commit", "backup_commit_zero")
    assert sum(report.reasons.get(r, 0) for r in guarded) > 0


def test_a_run_that_counts_its_points_ages_replays_with_zero_differences(tmp_path):
    # GIVEN a log of a run whose filter counts each point's age (half the wall 3 s old)
    path = tmp_path / "aged.bdl"
    writer, decisions = write_scene_log(path, aged=True)
    assert writer.errors == 0
    # WHEN it is replayed
    report = replay_log(path)
    # THEN every compared step matches (the ages came back with their clouds)
    assert report.ok
    assert report.differences == 0
    assert report.compared == len(decisions) - 1
    clouds = [r for r in read_log(path) if r["kind"] == "cloud"]
    assert all(r["ages_s"] is not None and r["ages_s"].max() == 3.0 for r in clouds)
    # AND the ages mattered: the same run with every point fresh decides otherwise somewhere
    _, fresh = write_scene_log(tmp_path / "fresh.bdl", aged=True, old_s=0.0)
    assert any(a.h_T_m != b.h_T_m for a, b in zip(decisions, fresh, strict=True))


def _tampered_log(path, step_index: int, **changes):
    """Write the scene, replacing one logged Decision's fields (the filter itself untouched)."""
    writer = DecisionLogWriter(path)
    original = writer.write_step
    count = {"k": 0}

    def write_step(now_s, state, command, cloud_id, decision):
        if count["k"] == step_index:
            decision = dataclasses.replace(decision, **changes)
        count["k"] += 1
        original(now_s, state, command, cloud_id, decision)

    writer.write_step = write_step
    run_scene(writer)
    writer.close()


def test_a_tampered_output_is_reported(tmp_path):
    # GIVEN a log in which one step's logged λ was altered after the filter computed it
    path = tmp_path / "tampered.bdl"
    _tampered_log(path, 20, lambda_=0.123)
    # WHEN it is replayed
    report = replay_log(path)
    # THEN exactly that step differs, in λ only, with both values listed
    assert not report.ok
    assert report.differences == 1
    (diff,) = report.first_differences
    assert diff.step == 20
    assert set(diff.fields) == {"lam"}
    assert diff.fields["lam"]["logged"] == 0.123
    assert diff.fields["lam"]["replayed"] != 0.123
    # AND the command line says so with exit status 1
    assert replay_main([str(path), "--json"]) == 1


def test_a_tampered_hold_is_reported(tmp_path):
    # GIVEN a log whose step 20 claims a position hold was sent where the filter sent a
    # velocity (the held point is part of the setpoint: it is compared too)
    path = tmp_path / "tampered_hold.bdl"
    _tampered_log(path, 20, hold_position_m=np.array([1.0, 2.0, 3.0]))
    # WHEN it is replayed
    report = replay_log(path)
    # THEN that step differs in the hold
    assert not report.ok
    first = report.first_differences[0]
    assert first.step == 20
    assert first.fields["hold"] == {"logged": [1.0, 2.0, 3.0], "replayed": None}


def test_a_tampered_reason_and_velocity_are_reported(tmp_path, capsys):
    # GIVEN a log whose step 15 claims another reason and velocity than the filter's
    path = tmp_path / "tampered2.bdl"
    _tampered_log(path, 15, v_safe=np.array([9.0, 0.0, 0.0]))
    # WHEN it is replayed on the command line
    status = replay_main([str(path), "--json"])
    out = json.loads(capsys.readouterr().out)
    # THEN the first difference is that step's v_safe (later steps may follow, since the
    # daemon "sent" the tampered command and the filter's in-flight command changed)
    assert status == 1
    assert out["ok"] is False
    first = out["first_differences"][0]
    assert first["step"] == 15
    assert first["fields"]["v_safe"]["logged"] == [9.0, 0.0, 0.0]


def test_a_truncated_log_replays_what_is_complete(scene_log, tmp_path):
    # GIVEN the scene log cut in the middle of a record two thirds in
    path, decisions = scene_log
    data = path.read_bytes()
    cut_path = tmp_path / "cut.bdl"
    cut_path.write_bytes(data[: int(len(data) * 0.66)])
    n_steps = sum(1 for r in read_log(cut_path) if r["kind"] == "step")
    # WHEN it is replayed
    report = replay_log(cut_path)
    # THEN the complete steps replay without difference and the tail is reported
    assert 0 < n_steps < len(decisions)
    assert report.steps == n_steps
    assert report.differences == 0
    assert report.truncated
    assert report.tail_error is not None
    assert replay_main([str(cut_path)]) == 0


def test_every_rotated_file_replays_on_its_own(tmp_path):
    # GIVEN the scene logged with rotation every 8 KiB (many files)
    path = tmp_path / "rot.bdl"
    writer, decisions = write_scene_log(path, rotate_bytes=8192, keep=50, flush_bytes=0)
    files = sorted(tmp_path.glob("rot.bdl*"))
    assert writer.rotations >= 3
    assert len(files) == writer.rotations + 1
    # WHEN each file is replayed alone
    reports = [replay_log(f) for f in files]
    # THEN none differs and together they hold every step once
    assert all(r.differences == 0 for r in reports)
    assert sum(r.steps for r in reports) == len(decisions)
    # AND the command line replays the whole set at once
    assert replay_main([str(f) for f in files]) == 0


def test_the_worst_status_over_several_files_wins(scene_log, tmp_path, capsys):
    # GIVEN a good log, a tampered one and a missing one
    good, _ = scene_log
    bad = tmp_path / "bad.bdl"
    _tampered_log(bad, 5, lambda_=0.5)
    # WHEN they are replayed together as JSON
    status_12 = replay_main([str(good), str(bad), "--json"])
    lines = capsys.readouterr().out.splitlines()
    status_2 = replay_main([str(good), str(tmp_path / "missing.bdl")])
    # THEN one JSON line per file, and the worst status is returned
    assert [json.loads(line)["ok"] for line in lines] == [True, False]
    assert status_12 == 1
    assert status_2 == 2


def test_unreadable_logs_exit_2(tmp_path, capsys):
    # GIVEN a missing file, a file that is not a log and a log without a header
    junk = tmp_path / "junk.bdl"
    junk.write_bytes(b"\x00" * 64)
    headless = tmp_path / "headless.bdl"
    headless.write_bytes(MAGIC)
    # WHEN / THEN each is refused with status 2 and a message
    for p in (tmp_path / "missing.bdl", junk, headless):
        assert replay_main([str(p)]) == 2
        assert "cannot read" in capsys.readouterr().err


def test_text_report_and_dump(scene_log, capsys):
    # GIVEN the scene log
    path, _ = scene_log
    # WHEN the text report and the record dump are printed
    assert replay_main([str(path)]) == 0
    text = capsys.readouterr().out
    assert replay_main([str(path), "--dump"]) == 0
    lines = capsys.readouterr().out.splitlines()
    # THEN the report names the result and the dump has one JSON object per record
    assert "OK, no differences" in text
    kinds = Counter(json.loads(line)["kind"] for line in lines)
    assert kinds == {"header": 1, "cloud": 6, "step": 60, "sent": 1}


def test_tree_rebuild_is_exact_on_a_tie_heavy_grid():
    # GIVEN the scene's wall grid (many tied coordinates), indexed as the daemon does
    index = PointIndex.build(scene_mod.wall_points(4.0))
    # WHEN the tree is rebuilt from the indexed points alone
    tree = tree_from_ordered_points(index.points)
    # THEN it is the daemon's tree, array for array
    for a, b in zip(tree, index.tree, strict=True):
        np.testing.assert_array_equal(a, b)
        assert a.dtype == b.dtype


@settings(max_examples=25, deadline=None)
@given(
    points=hnp.arrays(
        np.float64,
        st.tuples(st.integers(0, 300), st.just(3)),
        elements=st.sampled_from([-1.0, 0.0, 0.5, 2.0]) | st.floats(-50, 50),
    )
)
def test_tree_rebuild_matches_the_index_for_any_cloud(points):
    # GIVEN any finite cloud (with or without ties), indexed
    index = PointIndex.build(points)
    # WHEN its tree is rebuilt from its tree-order points
    tree = tree_from_ordered_points(index.points)
    # THEN every array equals the index's
    for a, b in zip(tree, index.tree, strict=True):
        np.testing.assert_array_equal(a, b)
