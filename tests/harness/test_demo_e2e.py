"""``make demo`` end to end: the demo harness with real processes (shim, daemon, MAVSDK planner).

The demo runs as a process of its own, as ``make demo`` runs it, so that the tests see its exit
code, its files and whether any of its children outlive it. Clearances are the shim's ground
truth (its ``--summary`` file and ``sim/truth``), never the daemon's view.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from companion.metrics import FilterStep
from sitl_shim.harness import demo

REPO_ROOT = Path(__file__).resolve().parents[2]
HARD_MARGIN_M = 0.2

e2e = pytest.mark.e2e
needs_mavsdk = pytest.mark.skipif(
    importlib.util.find_spec("mavsdk") is None, reason="MAVSDK-Python is not installed"
)
needs_proc = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")


# ------------------------------------------------------------------ pure parts, no processes


def _truth(rx: float, clearance_m, mode: str = "OFFBOARD", speed_mps: float = 1.0) -> dict:
    return {"_rx": rx, "clearance_m": clearance_m, "mode": mode,
            "velocity_ned": [speed_mps, 0.0, 0.0], "on_ground": False}  # fmt: skip


def _status(rx: float, des: float, actual: float, t_vehicle_s: float | None = None) -> dict:
    return {"_rx": rx, "speed_des_mps": des, "speed_safe_mps": des, "speed_actual_mps": actual,
            "lambda": 1.0, "clearance_m": 2.0, "reason": "pass",
            "t_vehicle_s": t_vehicle_s}  # fmt: skip


_SHIM_OK = {"collisions": 0, "violations": 0, "min_clearance_m": 0.5, "hard_margin_m": 0.2,
            "autopilot": {"offboard_losses": 0}}  # fmt: skip


def _args():
    return demo.parse_args([])


def test_summary_judges_only_the_offboard_truth_and_needs_the_shims_record():
    # GIVEN truth in which PX4's own take-off (not offboard) came close to the ground
    truth = [_truth(0.0, 0.05, mode="AUTO.TAKEOFF"), _truth(1.0, 0.8), _truth(2.0, 0.3)]
    status = [_status(1.0, 5.0, 2.0), _status(1.5, 5.0, 3.0), _status(3.0, 5.0, 0.0)]
    # WHEN summarised with the shim's clean record
    s = demo.build_summary("done", _SHIM_OK, truth, status, {}, _args())
    # THEN the minimum while Backstop flew is the offboard one, and the run counts as safe
    assert s["offboard_min_clearance_m"] == pytest.approx(0.3)
    assert s["offboard_truth_samples"] == 2
    assert s["safe"]
    # AND the retention of the planner's wish uses the status inside the offboard window only
    assert s["desired_speed_retention"] == pytest.approx(0.5)
    # WHEN Backstop's flight came inside the hard margin THEN it is not safe
    worse = [*truth, _truth(2.5, 0.19)]
    assert not demo.build_summary("done", _SHIM_OK, worse, status, {}, _args())["safe"]
    # AND without the shim's ground-truth record nothing is claimed safe
    assert not demo.build_summary("interrupted", None, truth, status, {}, _args())["safe"]
    # AND a collision or a violation in the shim's record is never safe
    for key in ("collisions", "violations"):
        assert not demo.build_summary("done", {**_SHIM_OK, key: 1}, truth, status, {}, _args())[
            "safe"
        ]


def test_summary_counts_the_chatter_of_the_logged_steps_while_backstop_flew(capsys):
    # GIVEN Backstop flying offboard from rx 1.0 to 2.0, the status mapping rx to the daemon's
    # vehicle time (rx + 100 s), and a logged 0/5 m/s bang-bang under a constant v_des, one
    # intervention at 50 Hz from vehicle time 100 to 103 s
    truth = [_truth(0.5, 1.0, mode="AUTO.TAKEOFF"), _truth(1.0, 1.0), _truth(2.0, 1.0),
             _truth(2.5, 1.0, mode="AUTO.LAND")]  # fmt: skip
    status = [_status(rx, 5.0, 1.0, 100.0 + rx) for rx in (0.5, 1.0, 1.5, 2.0, 3.0)]
    steps = [
        FilterStep(100.0 + k / 50.0, (5.0, 0.0, 0.0), (5.0 * (k % 2), 0.0, 0.0), True)
        for k in range(151)
    ]
    # WHEN summarised
    s = demo.build_summary("done", _SHIM_OK, truth, status, {}, _args(), decision_steps=steps)
    # THEN only the steps in the offboard window [101, 102] s count (51 of them), the
    # intervention starting at the window: every jump after its first 0.5 s (101.52 ... 102.0)
    c = s["chatter"]
    assert c["window_vehicle_s"] == [101.0, 102.0]
    assert c["steps"] == 51
    assert (c["count"], c["eligible_steps"], c["rate"]) == (25, 25, 1.0)
    # AND the table prints it
    demo.print_summary({**s, "wall_time_s": 1.0}, Path("summary.json"), None, None)
    assert "setpoint chatter" in capsys.readouterr().out
    # AND without a decision log (or without an offboard flight) there is no figure
    assert demo.build_summary("done", _SHIM_OK, truth, status, {}, _args())["chatter"] is None
    flown_none = [_truth(1.0, 1.0, mode="AUTO.TAKEOFF")]
    s = demo.build_summary("done", _SHIM_OK, flown_none, status, {}, _args(), decision_steps=steps)
    assert s["chatter"] is None


def test_decision_log_files_are_read_oldest_first(tmp_path):
    # GIVEN a rotated decision log and a file that is not one of its rotations
    for name in ("d.bdl", "d.bdl.1", "d.bdl.2", "d.bdl.10", "d.bdl.txt", "e.bdl.1"):
        (tmp_path / name).write_bytes(b"")
    # THEN the rotations come first, the highest number (oldest) first, the live file last
    names = [p.name for p in demo.decision_log_files(tmp_path / "d.bdl")]
    assert names == ["d.bdl.10", "d.bdl.2", "d.bdl.1", "d.bdl"]
    assert demo.decision_log_files(tmp_path / "none.bdl") == []


def test_status_line_shows_speeds_lambda_and_both_clearances_or_dashes():
    # GIVEN nothing received yet THEN the line still renders, with dashes
    assert "v_des   -  " in demo.status_line(0.0, None, None)
    # GIVEN a status and a truth record THEN every quantity is on the line
    line = demo.status_line(12.3, _status(0.0, 5.0, 1.0), _truth(0.0, 1.234, speed_mps=1.5))
    for text in ("t  12.3 s", "OFFBOARD", "v_des 5.00", "v_safe 5.00", "actual 1.50",
                 "lambda 1.00", "clearance  2.00 m", "(true  1.23)", "pass"):  # fmt: skip
        assert text in line


def test_bad_duration_is_refused_before_anything_starts(tmp_path, capsys):
    assert demo.main(["--duration", "nan", "--out", str(tmp_path)]) == 2
    assert demo.main(["--duration", "1", "--out", str(tmp_path)]) == 2
    assert "--duration" in capsys.readouterr().err
    assert not (tmp_path / "logs").exists()


# ------------------------------------------------------------- end to end, real processes


def _start_demo(out: Path, duration_s: float, extra: tuple[str, ...] = ()) -> subprocess.Popen:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    return subprocess.Popen(
        [sys.executable, "-m", "sitl_shim.harness.demo", "--duration", str(duration_s),
         "--out", str(out), *extra],
        cwd=REPO_ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )  # fmt: skip


class _Lines:
    """The demo's output, read on a thread so that the pipe never fills."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc) -> None:
        with proc.stdout:
            for line in proc.stdout:
                self.lines.append(line)

    def wait_for(self, text: str, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if any(text in line for line in self.lines):
                return True
            time.sleep(0.1)
        return False

    def text(self) -> str:
        self._thread.join(timeout=5.0)
        return "".join(self.lines)


def _live_groups(pgids) -> list[int]:
    """Process ids of every process still alive in one of the process groups ``pgids``."""
    alive = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        state, pgrp = fields[0], int(fields[2])
        if pgrp in pgids and state != "Z":
            alive.append(int(entry.name))
    return alive


def _finish(proc: subprocess.Popen, timeout_s: float) -> int:
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        # Ctrl-C first: the demo stops its children, each in its own process group, in order
        # (a SIGKILL of the demo's group alone once left a shim and a daemon running for the
        # rest of the session); then whatever is left of the demo's group.
        os.kill(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=30.0)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5.0)
        raise


@e2e
@needs_mavsdk
@needs_proc
def test_demo_flies_at_the_obstacles_safely_and_leaves_its_outputs_and_no_process(tmp_path):
    # GIVEN the demo shortened to 22 s of offboard flight (5 m/s north at the pillar gate and
    # the window wall, then away)
    proc = _start_demo(tmp_path, 22.0)
    out = _Lines(proc)
    # WHEN it runs to the end
    code = _finish(proc, 85.0)
    text = out.text()
    summary = json.loads((tmp_path / "summary.json").read_text())
    truth = json.loads((tmp_path / "truth_summary.json").read_text())
    # THEN it succeeded: the planner completed its mission and nothing was hit
    assert code == 0, text
    assert summary["outcome"] == "done"
    assert truth["collisions"] == 0, text
    # AND Backstop kept the hard margin (the shim's exact airborne minimum and its 20 Hz
    # truth while offboard), while the vehicle did fly at the obstacles
    assert truth["violations"] == 0
    assert truth["min_clearance_m"] >= HARD_MARGIN_M
    assert summary["offboard_min_clearance_m"] >= HARD_MARGIN_M
    assert summary["offboard_truth_samples"] > 200
    assert truth["distance_m"] > 10.0
    assert summary["interventions"] >= 1
    assert truth["autopilot"]["offboard_losses"] == 0
    # AND the setpoint chatter of the daemon's decision log, over the steps while it flew
    chatter = summary["chatter"]
    assert (tmp_path / "decisions.bdl").stat().st_size > 0
    assert 0 <= chatter["count"] <= chatter["eligible_steps"] <= chatter["steps"]
    assert chatter["steps"] > 500  # 50 Hz over the 22 s flight
    assert "setpoint chatter" in text
    # AND the live status line, the summary table, the plot and both summaries are there
    for word in ("v_des", "v_safe", "actual", "lambda", "clearance"):
        assert word in text
    assert "summary (ground truth from the shim)" in text
    assert (tmp_path / "demo.png").stat().st_size > 10_000
    # AND every child exited cleanly and none (nor any of their children) is left running
    assert summary["exit_codes"] == {"planner": 0, "daemon": 0, "shim": 0}
    assert set(summary["child_pids"]) == {"shim", "daemon", "planner"}
    assert _live_groups(set(summary["child_pids"].values())) == []


@e2e
@needs_mavsdk
@needs_proc
def test_ctrl_c_mid_flight_stops_everything_and_still_prints_the_summary(tmp_path):
    # GIVEN the demo flying offboard
    proc = _start_demo(tmp_path, 60.0)
    out = _Lines(proc)
    offboard = out.wait_for("OFFBOARD", 60.0)
    # WHEN it gets SIGINT (Ctrl-C) mid-flight
    os.kill(proc.pid, signal.SIGINT)
    code = _finish(proc, 40.0)
    text = out.text()
    assert offboard, text
    # THEN it exits 130 after stopping its children in order, each of them cleanly
    assert code == 130, text
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["outcome"] == "interrupted"
    assert summary["exit_codes"]["daemon"] == 0
    assert summary["exit_codes"]["shim"] == 0
    # AND the shim still wrote its ground truth, and the table was printed from it
    truth = json.loads((tmp_path / "truth_summary.json").read_text())
    assert truth["collisions"] == 0
    assert "summary (ground truth from the shim)" in text
    assert "min true clearance" in text
    # AND no process of the demo is left running
    assert _live_groups(set(summary["child_pids"].values())) == []


@e2e
@needs_mavsdk
@needs_proc
def test_the_cave_demo_explores_through_backstop_safely_and_leaves_no_process(tmp_path):
    # GIVEN the shim in the small seeded cave, the daemon, and the frontier explorer as the
    # planner process (lidar over Zenoh, MAVSDK offboard velocity through Backstop), 30 s
    pytest.importorskip("pyoctomap")
    proc = _start_demo(tmp_path, 30.0, ("--world", "cave-small"))
    out = _Lines(proc)
    # WHEN it runs to the end (take-off, exploration, landing)
    code = _finish(proc, 150.0)
    text = out.text()
    summary = json.loads((tmp_path / "summary.json").read_text())
    truth = json.loads((tmp_path / "truth_summary.json").read_text())
    # THEN the explorer completed its flight and nothing was hit or came inside the margin
    assert code == 0, text
    assert summary["outcome"] == "done"
    assert (summary["world"], summary["pairing"]) == ("cave-small", "paper")
    assert truth["collisions"] == 0, text
    assert truth["violations"] == 0
    assert truth["min_clearance_m"] >= HARD_MARGIN_M
    assert summary["offboard_min_clearance_m"] >= HARD_MARGIN_M
    # AND it explored: flew along the passages (truth) and its map grew past what the first
    # scan showed (a planner that hovered, or never saw a cloud, fails here)
    explorer = summary["explorer"]
    assert explorer is not None, text
    assert explorer["clouds_inserted"] > 10
    assert explorer["plans"] >= 1
    assert explorer["known_area_m2"] > explorer["known_area_first_m2"]
    assert truth["distance_m"] > 10.0  # take-off and landing are 3 m of it
    assert "explorer" in text
    # AND every child exited cleanly and none is left running
    assert summary["exit_codes"] == {"planner": 0, "daemon": 0, "shim": 0}
    assert _live_groups(set(summary["child_pids"].values())) == []
