"""Decision log: record round trips, compactness, torn tails, rotation, write errors."""

from __future__ import annotations

import errno
import math
import tempfile
import threading
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from companion.core.decision import Command, Decision, Reason, VehicleState
from companion.core.filter_config import FilterConfig
from companion.decision_log import (
    MAGIC,
    DecisionLogError,
    DecisionLogWriter,
    LogReader,
    _frame,
    encode_step,
    read_log,
)

from ._decision_log_helpers import write_scene_log

_CFG = FilterConfig(model_preset="paper")


def _state(k: float = 0.0) -> VehicleState:
    x = np.arange(16, dtype=np.float64) * 0.1 + k
    x[12:16] = 700.123456789
    return VehicleState(k + 0.001, x)


def _decision(now: float, v=(1.0, 2.0, 3.0), reason=Reason.BLENDED, **kw) -> Decision:
    d = {
        "now_s": now,
        "v_des": np.array([4.0, 0.25, 0.0]),
        "yaw_rate_des": 0.1,
        "v_perf": np.array([3.5, 0.25, 0.0]),
        "v_b": np.array([-0.1, 0.0, 0.0]),
        "v_safe": np.array(v, dtype=np.float64),
        "yaw_rate_safe": 0.05,
        "lambda_": 0.7310585786300049,
        "h_now_m": 1.2345,
        "h_T_m": 0.123456789012,
        "h_b": 2.0,
        "h_commit_m": 0.1,
        "nearest_point": np.array([4.0, 0.1, 0.2]),
        "nearest_distance_m": 3.95,
        "reason": reason,
        "commit": "candidate",
    }
    d.update(kw)
    return Decision(**d)


def _cmd(now: float) -> Command:
    return Command(now, (4.0, 0.25, 0.0), 0.1)


def test_step_round_trip_is_exact_for_inputs_and_compared_outputs(tmp_path):
    # GIVEN a log with a header, a cloud and two steps (one with every optional part)
    path = tmp_path / "d.bdl"
    w = DecisionLogWriter(path)
    w.write_header(_CFG, "paper", {"who": "test"})
    pts = np.array([[1.0, 2.0, 3.0], [4.5, -1.25, 0.0]])
    w.write_cloud(7, 0.5, pts)
    s, c = _state(1.0), _cmd(1.0)
    hold = np.array([1.0 / 3.0, -2.5, 1e-17])  # not float32-exact: stored as f64
    d1 = _decision(1.0, margin_inflation_m=0.05, command_clamped=True, hold_position_m=hold)
    d2 = Decision.backup(1.02, Reason.NO_CLOUD)
    w.write_step(1.0, s, c, 7, d1)
    w.write_step(1.02, None, None, None, d2)
    w.close()
    # WHEN it is read back
    recs = list(read_log(path))
    # THEN every record is there, inputs and compared outputs bit-exact
    assert [r["kind"] for r in recs] == ["header", "cloud", "step", "step"]
    head, cloud, st1, st2 = recs
    assert head["filter_config"]["model_preset"] == "paper"
    assert head["model_preset"] == "paper"
    assert head["extra"] == {"who": "test"}
    assert cloud["cloud_id"] == 7
    assert cloud["stamp_s"] == 0.5
    np.testing.assert_array_equal(cloud["points"], pts)
    assert st1["state"]["stamp_s"] == s.stamp_s
    np.testing.assert_array_equal(st1["state"]["x"], s.x)
    assert st1["command"]["stamp_s"] == 1.0
    assert st1["command"]["yaw_rate"] == 0.1
    np.testing.assert_array_equal(st1["command"]["v_des"], c.v_des)
    assert st1["cloud_id"] == 7
    dec = st1["decision"]
    assert set(d1.to_record()) <= set(dec)
    assert dec["v_safe"] == [1.0, 2.0, 3.0]
    assert dec["lam"] == d1.lambda_
    assert dec["hT"] == d1.h_T_m
    assert dec["yr_safe"] == 0.05
    assert dec["reason"] == "blended"
    assert dec["commit"] == "candidate"
    assert dec["clamped"] is True
    assert dec["infl"] == pytest.approx(0.05)
    assert dec["hold"] == hold.tolist()  # the held point sent, exact
    # the decision's v_des differs from the command's (clamped): stored explicitly
    assert dec["v_des"] == [4.0, 0.25, 0.0]
    assert dec["yr_des"] == 0.1
    # float32 fields agree with the rounded record
    rec = d1.to_record()
    for key in ("h", "hb", "hc", "d"):
        assert dec[key] == pytest.approx(rec[key], abs=1e-4)
    assert dec["near"] == pytest.approx(rec["near"], abs=1e-4)
    d2rec = st2["decision"]
    assert st2["state"] is None
    assert st2["command"] is None
    assert st2["cloud_id"] is None
    assert d2rec["reason"] == "no_cloud"
    assert d2rec["commit"] == "none"
    assert d2rec["hT"] == -math.inf
    assert d2rec["near"] is None
    assert d2rec["d"] == math.inf
    assert "hold" not in d2rec


def test_typical_step_is_about_300_bytes():
    # GIVEN a step with state, command, cloud and a nearest point (the common case)
    d = _decision(1.0, v_des=np.array([4.0, 0.25, 0.0]))
    # WHEN it is encoded
    payload = encode_step(1.0, _state(1.0), _cmd(1.0), 3, d)
    # THEN with its 9 framing bytes it is 301 bytes (the format's documented size)
    assert len(payload) + 9 == 301


@settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    points=hnp.arrays(
        np.float64,
        st.tuples(st.integers(0, 40), st.just(3)),
        elements=st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False),
    ),
    as32=st.booleans(),
)
def test_cloud_points_round_trip_exactly(tmp_path_factory, points, as32):
    # GIVEN any finite cloud, float32-exact or not
    if as32:
        points = points.astype(np.float32).astype(np.float64)
    path = tmp_path_factory.mktemp("c") / "c.bdl"
    # WHEN it is logged and read back
    with DecisionLogWriter(path) as w:
        w.write_cloud(1, 2.0, points)
    (rec,) = list(read_log(path))
    # THEN the points are exactly those logged
    np.testing.assert_array_equal(rec["points"], points)
    assert rec["points"].shape == (points.shape[0], 3)


@pytest.mark.parametrize("aged", [False, True])
def test_a_clouds_views_round_trip_exactly_with_or_without_ages(tmp_path, aged):
    # GIVEN a cloud with its memory's views (and ages, or none)
    from companion.core.observed_space import ObservedViews
    from companion.core.spatial_index import PointIndex

    rng = np.random.default_rng(1)
    pts = rng.uniform(-5, 5, (50, 3))
    index = PointIndex.build(pts, ages_s=rng.uniform(0.5, 3.0, 50) if aged else None)
    views = ObservedViews(rng.uniform(-5, 5, (7, 3)), rng.uniform(0, 1, 7), [0.2] * 7, [100.0] * 7)
    # WHEN logged and read back
    with DecisionLogWriter(tmp_path / "v.bdl") as w:
        w.write_cloud(3, 1.0, index, views)
        w.write_cloud(4, 1.1, index)
    with_views, without = list(read_log(tmp_path / "v.bdl"))
    # THEN the views are those logged, the ages too (None when there were none)
    np.testing.assert_array_equal(with_views["views"].as_rows(), views.as_rows())
    assert without["views"] is None
    for rec in (with_views, without):
        if aged:
            np.testing.assert_array_equal(rec["ages_s"], index.ages_s)
        else:
            assert rec["ages_s"] is None


def test_float32_exact_clouds_are_stored_at_half_size(tmp_path):
    # GIVEN the same cloud, once float32-exact and once not
    rng = np.random.default_rng(0)
    pts64 = rng.uniform(-10, 10, (2000, 3))
    pts32 = pts64.astype(np.float32).astype(np.float64)
    sizes = []
    for name, pts in (("a", pts32), ("b", pts64)):
        # WHEN each is logged
        with DecisionLogWriter(tmp_path / name) as w:
            w.write_cloud(1, 0.0, pts)
        sizes.append((tmp_path / name).stat().st_size)
    # THEN the float32 one takes about half the bytes
    assert sizes[0] < 0.6 * sizes[1]


def _records_and_bytes(tmp_path):
    path = tmp_path / "scene.bdl"
    write_scene_log(path)
    return path, list(read_log(path)), path.read_bytes()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return _records_and_bytes(tmp_path_factory.mktemp("scene"))


def test_a_torn_tail_yields_every_complete_record(scene, tmp_path):
    # GIVEN a real log, cut at many offsets (a kill mid-write)
    _, full, data = scene
    ends = _record_ends(data)
    rng = np.random.default_rng(1)
    cuts = sorted({*rng.integers(len(MAGIC), len(data), 40).tolist(), *ends[-3:]})
    for cut in cuts:
        cut_path = tmp_path / f"cut{cut}"
        cut_path.write_bytes(data[:cut])
        reader = LogReader(cut_path)
        # WHEN it is read
        recs = list(reader)
        # THEN exactly the records that end before the cut come back, no exception
        n_complete = sum(1 for e in ends if e <= cut)
        assert len(recs) == n_complete
        assert [r["kind"] for r in recs] == [r["kind"] for r in full[:n_complete]]
        assert (reader.tail_error is None) == (cut in ends)


def _record_ends(data: bytes) -> list[int]:
    ends, off = [], len(MAGIC)
    while off < len(data):
        length = int.from_bytes(data[off + 1 : off + 5], "little")
        off += 5 + length + 4
        ends.append(off)
    return ends


def test_a_corrupt_record_stops_reading_there(scene, tmp_path):
    # GIVEN a log with one flipped byte inside the 10th record
    _, full, data = scene
    ends = _record_ends(data)
    bad = bytearray(data)
    bad[ends[9] - 20] ^= 0xFF
    path = tmp_path / "bad.bdl"
    path.write_bytes(bytes(bad))
    reader = LogReader(path)
    # WHEN it is read
    recs = list(reader)
    # THEN the nine records before it are returned and the checksum is blamed
    assert len(recs) == 9
    assert reader.tail_error == "checksum mismatch"
    assert reader.tail_offset == ends[8]


def test_not_a_log_raises(tmp_path):
    # GIVEN a file that is not a decision log
    path = tmp_path / "x.bdl"
    path.write_bytes(b"hello world, not a log")
    # WHEN / THEN reading it raises DecisionLogError
    with pytest.raises(DecisionLogError, match="bad magic"):
        list(read_log(path))


def test_rotation_keeps_self_contained_files(tmp_path):
    # GIVEN a writer rotating every 4 KiB, keeping 2 old files, and an older log at the path
    path = tmp_path / "rot.bdl"
    path.write_bytes(MAGIC)
    w = DecisionLogWriter(path, rotate_bytes=4096, keep=2, flush_bytes=0)
    w.write_header(_CFG, "paper", {})
    w.write_cloud(1, 0.0, np.zeros((5, 3)))
    # WHEN enough steps are written for several rotations
    for k in range(60):
        now = 0.02 * k
        w.write_step(now, _state(now), _cmd(now), 1, _decision(now, v=(0.01 * k, 0.0, 0.0)))
    w.close()
    # THEN only the current file and 2 rotated ones exist
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["rot.bdl", "rot.bdl.1", "rot.bdl.2"]
    assert w.rotations >= 3
    assert w.errors == 0
    # AND each file starts with header, cloud and (after the first) the last sent command
    steps_seen = []
    for name in ("rot.bdl.2", "rot.bdl.1", "rot.bdl"):
        recs = list(read_log(tmp_path / name))
        kinds = [r["kind"] for r in recs]
        assert kinds[:3] == ["header", "cloud", "sent"]
        sent = recs[2]["command"]
        first_step = next(r for r in recs if r["kind"] == "step")
        # the command sent before this file's first step is the previous step's v_safe
        assert sent[0] == pytest.approx(first_step["decision"]["v_safe"][0] - 0.01)
        assert recs[0]["file_index"] > 0
        steps_seen += [r["now_s"] for r in recs if r["kind"] == "step"]
    # AND the steps are contiguous up to the last one written
    assert steps_seen == sorted(steps_seen)
    assert steps_seen[-1] == pytest.approx(0.02 * 59)
    assert np.allclose(np.diff(steps_seen), 0.02)


class _FullDisk:
    """A file whose writes fail like a full disk, after accepting ``ok_bytes``."""

    def __init__(self, real, ok_bytes: int) -> None:
        self.real = real
        self.left = ok_bytes

    def write(self, data) -> int:
        if self.left <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        n = min(len(data), self.left)
        self.left -= n
        return self.real.write(bytes(data[:n]))

    def truncate(self, size: int) -> int:
        return self.real.truncate(size)

    def close(self) -> None:
        self.real.close()


def test_write_errors_are_counted_and_never_raise(tmp_path):
    # GIVEN a writer whose disk fills up in the middle of a record
    path = tmp_path / "full.bdl"
    w = DecisionLogWriter(path, flush_bytes=0, retry_every=5)
    w.write_header(_CFG, "paper", {})
    w.write_step(0.0, _state(), _cmd(0.0), None, _decision(0.0))
    w._file = _FullDisk(w._file, ok_bytes=100)
    # WHEN more steps are written
    for k in range(1, 4):
        w.write_step(0.02 * k, _state(), _cmd(0.0), None, _decision(0.02 * k))
    # THEN nothing raised, the error is counted and the file holds its whole records only
    assert w.errors == 1
    assert "No space" in w.last_error
    assert w.dropped == 3
    reader = LogReader(path)
    assert [r["kind"] for r in reader] == ["header", "step"]
    assert reader.tail_error is None
    # AND once space is back, a retry opens a fresh self-contained file
    for k in range(4, 12):
        w.write_step(0.02 * k, _state(), _cmd(0.0), None, _decision(0.02 * k))
    w.close()
    recs = list(read_log(path))
    assert recs[0]["kind"] == "header"
    assert recs[1]["kind"] == "sent"
    assert len([r for r in recs if r["kind"] == "step"]) >= 1
    assert [r["kind"] for r in read_log(tmp_path / "full.bdl.1")] == ["header", "step"]


def test_unusable_path_and_bad_input_are_counted(tmp_path):
    # GIVEN a log path whose parent is a regular file
    blocker = tmp_path / "file"
    blocker.write_text("x")
    w = DecisionLogWriter(blocker / "d.bdl", retry_every=1)
    # WHEN everything is written to it, including garbage
    w.write_header(_CFG, "paper", {})
    w.write_cloud(1, 0.0, np.zeros((4, 2)))
    w.write_step(0.0, _state(), _cmd(0.0), None, _decision(0.0))
    w.flush()
    w.close()
    # THEN nothing raised and the failures are counted
    assert w.errors >= 2
    assert w.steps == 0
    assert w.stats()["errors"] == w.errors


def test_bad_cloud_shape_is_counted_not_raised(tmp_path):
    # GIVEN a working writer
    with DecisionLogWriter(tmp_path / "d.bdl") as w:
        # WHEN a cloud of the wrong shape is logged
        w.write_cloud(1, 0.0, np.zeros((4, 2)))
    # THEN it is an error, not an exception, and the file stays valid
    assert w.errors == 1
    assert "shape" in w.last_error
    assert list(read_log(tmp_path / "d.bdl")) == []


def test_crc_covers_kind_and_length(tmp_path):
    # GIVEN a valid one-record log whose kind byte is changed to another valid kind
    path = tmp_path / "d.bdl"
    with DecisionLogWriter(path) as w:
        w.write_sent(1.0, np.zeros(4))
    data = bytearray(path.read_bytes())
    assert data[len(MAGIC)] == ord("N")
    payload = bytes(data[len(MAGIC) + 5 : -4])
    assert int.from_bytes(data[-4:], "little") == zlib.crc32(payload, zlib.crc32(data[8:13]))
    data[len(MAGIC)] = ord("S")
    path.write_bytes(bytes(data))
    reader = LogReader(path)
    # WHEN it is read / THEN the checksum rejects it
    assert list(reader) == []
    assert reader.tail_error == "checksum mismatch"


_any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
_vec3 = st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3)


@settings(max_examples=60, deadline=None)
@given(
    x=st.lists(_any_float, min_size=16, max_size=16),
    stamps=st.lists(st.floats(-1e9, 1e9), min_size=3, max_size=3),
    v_cmd=_vec3,
    v_safe=_vec3,
    lam=st.floats(0.0, 1.0),
    h_t=_any_float,
    h_now=_any_float,
    reason=st.sampled_from(list(Reason)),
    commit=st.sampled_from(["candidate", "v_b", "zero", "none"]),
    with_command=st.booleans(),
    v_des_mode=st.sampled_from(["command", "zero", "other"]),
    cloud_id=st.one_of(st.none(), st.integers(0, 2**32 - 1)),
)
def test_any_step_round_trips(
    x, stamps, v_cmd, v_safe, lam, h_t, h_now, reason, commit, with_command, v_des_mode, cloud_id
):
    # GIVEN any state (NaN and inf included: the filter accepts them), command and decision
    state = VehicleState(stamps[0], x)
    command = Command(stamps[1], v_cmd, 0.25) if with_command else None
    if v_des_mode == "command" and command is not None:
        v_des, yr = command.v_des, command.yaw_rate
    elif v_des_mode == "zero":
        v_des, yr = np.zeros(3), 0.0
    else:
        v_des, yr = np.array([0.5, -0.5, 0.125]), -0.3
    d = _decision(
        stamps[2], v=v_safe, reason=reason, commit=commit, lambda_=lam, h_T_m=h_t,
        h_now_m=h_now, v_des=np.asarray(v_des), yaw_rate_des=yr,
    )  # fmt: skip
    payload = encode_step(stamps[2], state, command, cloud_id, d)
    # WHEN it is framed and decoded
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "one.bdl"
        path.write_bytes(MAGIC + _frame(ord("S"), payload))
        (rec,) = list(LogReader(path))
    # THEN the inputs and the compared outputs are bit-exact
    np.testing.assert_array_equal(rec["state"]["x"], state.x)
    assert rec["cloud_id"] == cloud_id
    assert (rec["command"] is None) == (command is None)
    dec = rec["decision"]
    assert dec["v_safe"] == list(d.v_safe)
    assert dec["lam"] == lam
    np.testing.assert_array_equal(dec["hT"], h_t)  # NaN-aware
    assert dec["reason"] == reason.value
    assert dec["commit"] == commit
    assert dec["v_des"] == list(d.v_des)
    assert dec["yr_des"] == d.yaw_rate_des


def test_concurrent_clouds_and_steps_keep_the_file_valid(tmp_path):
    # GIVEN a writer shared by a cloud thread and the control loop, as in the daemon
    path = tmp_path / "mt.bdl"
    w = DecisionLogWriter(path, rotate_bytes=64 * 1024, keep=20)
    w.write_header(_CFG, "paper", {})
    rng = np.random.default_rng(3)
    clouds = [rng.uniform(-5, 5, (300, 3)) for _ in range(20)]

    def cloud_thread():
        for i, pts in enumerate(clouds):
            w.write_cloud(i, 0.1 * i, pts)

    t = threading.Thread(target=cloud_thread)
    # WHEN both write at once
    t.start()
    for k in range(400):
        w.write_step(0.005 * k, _state(), _cmd(0.0), k % 20, _decision(0.005 * k))
    t.join()
    w.close()
    # THEN every file reads to its end, and every record written is in one of them
    steps = clouds_seen = 0
    for f in tmp_path.glob("mt.bdl*"):
        reader = LogReader(f)
        recs = list(reader)
        assert reader.tail_error is None
        steps += sum(r["kind"] == "step" for r in recs)
        clouds_seen += len({r["cloud_id"] for r in recs if r["kind"] == "cloud"})
    assert w.errors == 0
    assert steps == 400
    assert clouds_seen >= 20
