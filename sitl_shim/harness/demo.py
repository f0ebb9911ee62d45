"""``make demo``: the shim, the daemon and a MAVSDK planner as real processes over loopback.

    python -m sitl_shim.harness.demo [--duration S] [--out DIR] [--world NAME] [--quiet]
    python -m sitl_shim.harness.demo --world cave-small [--seed S]   # a cave exploration

It starts ``sitl-shim`` on the ``demo`` world (side walls, a pillar gate, a window wall, an
end wall), ``backstop run`` with the example configuration ``deploy/backstop.toml`` (only the
ports changed with ``--set``), and the stock MAVSDK planner ``sitl_shim.harness.planner``,
which takes off and flies 5 m/s north, through the pillar gate straight at the window wall,
then away. While it flies a status line shows the daemon's desired, filtered and actual speed,
λ (eq. 22) and clearance, next to the shim's true clearance. At the end it prints a summary
from the shim's ground truth (``--summary FILE``) and draws a plot like the paper's Fig. 1.

The daemon keeps its decision log in ``OUT/decisions.bdl`` (``log.decision_log``; every filter
step, without the clouds: ``log.decision_log_clouds = false``, so it stays under a megabyte and
the cloud thread does not compress scans beside the flight). After the flight the
demo reads it back with ``backstop replay --dump`` for the setpoint chatter of its summary
(``companion.metrics.chatter``), over the steps while Backstop flew (offboard).

``--world cave-small`` (or ``cave``) shows a short cave exploration instead: the shim flies
the seeded cave (``--seed``, 1 by default as ``backstop bench cave``) and the planner is the
frontier explorer process (``python -m sitl_shim.harness.explorer``: the lidar over Zenoh,
MAVSDK offboard velocity through Backstop), which takes off to 1.5 m and explores for
``--duration`` seconds (or until no frontier is left), then lands. The summary adds the
explorer's own record (plans, the map's known area, distance by its telemetry). In a cave the
pairing is ``paper`` unless ``--pairing`` says otherwise: on ``px4-v1.16`` the estimator's
tube leaves no plan that passes in a 3 m high passage (README, the cave benchmark).

Everything is talked to over its public interface: processes, MAVLink (the planner), Zenoh
(``backstop/status`` from the daemon, ``sim/truth`` from the shim). Ctrl-C (SIGINT) or SIGTERM
stops the children in order (planner, daemon, shim: SIGINT, a wait, SIGKILL on timeout); the
shim still writes its summary, and the table is printed if it is there.

Model pairing: by default (``--pairing px4-v1.16``) the shim flies its PX4 v1.16 position
control with its biased estimator and the daemon predicts with its ``px4-v1.16`` preset (PX4's
loop with its integral). ``--pairing paper`` flies the shim with the paper's cascade and the
daemon with the ``paper`` preset instead (the pairing the daemon's end-to-end tests use).

Harness code: it imports neither ``companion`` nor the shim's internals.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import math
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from companion.metrics import FilterStep, chatter, steps_from_decision_log
from sitl_shim.harness.processes import (
    EXAMPLE_CONFIG,
    Ports,
    daemon_args,
    explorer_args,
    planner_args,
    replay_dump_args,
    shim_args,
    start_process,
    stop_process_group,
)

CRUISE_SPEED_MPS = 5.0
AWAY_SPEED_MPS = 3.0
TOWARD_FRACTION = 0.6
"""Share of ``--duration`` flown at the obstacles; the rest is flown away from them."""
HARD_MARGIN_M = 0.2
"""The paper's hard margin (the shim's truth and the example configuration use it); the
shim's summary, when there, says which margin its violations were counted against."""
SOFT_MARGIN_M = 0.4
READY_TIMEOUT_S = 180.0
"""Daemon start (kernels compile on the first start, then come from numba's cache)."""
STOP_TIMEOUT_S = 10.0
DECISION_LOG = "decisions.bdl"
"""The daemon's decision log (steps only, ~15 kB/s: one file at the 64 MiB rotation; rotated
files are read too)."""
DUMP_TIMEOUT_S = 120.0
PAIRINGS = {
    "px4-v1.16": ("px4-v1.16", "px4-v1.16"),
    "paper": ("paper", "paper"),
}
"""name -> (shim --pairing, daemon filter.model_preset). ``px4-v1.16`` flies the shim's PX4
v1.16 position control and biased estimator against the daemon's ``px4-v1.16`` preset (PX4's
loop with its integral, a position-hold backup)."""
DEFAULT_PAIRING = "px4-v1.16"
"""The shim's default pairing (``sitl_shim.pairings.DEFAULT_PAIRING``) and the daemon's
default preset."""
CAVE_BOXES_NED = {"cave-small": (0.0, 0.0, 40.0, 60.0), "cave": (0.0, 0.0, 240.0, 460.0)}
"""The caves' extents (N0, E0, N1, E1 local NED, m): ``sitl_shim.worlds``' sizes, 40 m x 60 m
and the paper's 240 m x 460 m, both from the origin. The explorer explores this box."""
CAVE_PAIRING = "paper"
CAVE_SEED = 1
CAVE_ALTITUDE_M = 1.5
"""The explorer's flight height (the cave is ~3 m high; the bench flies the same)."""


def is_cave(world: str) -> bool:
    return world in CAVE_BOXES_NED


class Children:
    """The child processes, each in its own session so that only the demo decides when they
    stop (a terminal's Ctrl-C reaches the demo alone, which forwards it in order)."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        proc = start_process(args, self.log_dir / f"{name}.log")
        self.procs[name] = proc
        return proc

    def dead(self) -> list[str]:
        return [name for name, p in self.procs.items() if p.poll() is not None]

    def stop(self, name: str, sig: int = signal.SIGINT, timeout_s: float = STOP_TIMEOUT_S):
        """Signal the child's process group, wait, SIGKILL on timeout; the exit code."""
        proc = self.procs.get(name)
        if proc is None:
            return None
        return stop_process_group(proc, sig, timeout_s)  # closes the child's log too

    def stop_all(self) -> dict:
        return {name: self.stop(name) for name in ("planner", "daemon", "shim")}

    def tail(self, name: str, chars: int = 2000) -> str:
        path = self.log_dir / f"{name}.log"
        return path.read_text(errors="replace")[-chars:] if path.exists() else ""


class Monitor:
    """A Zenoh session on the shim (``sim/truth``) and the daemon (``backstop/status``)."""

    def __init__(self, ports: Ports) -> None:
        import zenoh

        cfg = {
            "mode": "peer",
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "connect": {
                "endpoints": [
                    f"tcp/127.0.0.1:{ports.shim_zenoh}",
                    f"tcp/127.0.0.1:{ports.daemon_zenoh}",
                ]
            },
        }
        self._session = zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
        self._lock = threading.Lock()
        self.truth: list[dict] = []
        self.status: list[dict] = []
        self._subs = [
            self._session.declare_subscriber("sim/truth", self._on(self.truth)),
            self._session.declare_subscriber("backstop/status", self._on(self.status)),
        ]

    def _on(self, into: list):
        def callback(sample) -> None:
            try:
                doc = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            doc["_rx"] = time.monotonic()
            with self._lock:
                into.append(doc)

        return callback

    def latest(self, which: str) -> dict | None:
        with self._lock:
            items = getattr(self, which)
            return items[-1] if items else None

    def records(self, which: str) -> list[dict]:
        with self._lock:
            return list(getattr(self, which))

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        with contextlib.suppress(Exception):
            self._session.close()


class StopFlag:
    """SIGINT, SIGTERM and SIGHUP (the terminal went away) set a flag that every wait of the
    demo checks, so the children are always stopped in order."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signum: int | None = None
        self._old: dict = {}

    def install(self) -> None:
        def handler(signum, frame) -> None:
            self.signum = signum
            self.event.set()

        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            self._old[sig] = signal.signal(sig, handler)

    def restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()


def _speed(v) -> float | None:
    if not v or any(x is None for x in v):
        return None
    return math.sqrt(sum(float(x) * float(x) for x in v))


def _fmt(value, spec: str, none: str = "  -  ") -> str:
    return none if value is None else format(value, spec)


def status_line(t_s: float, status: dict | None, truth: dict | None) -> str:
    """One line of live progress: desired vs filtered vs actual speed, λ, clearance (the
    daemon's view, from its cloud) and the true clearance (the shim's)."""
    s = status or {}
    true_clear = None if truth is None else truth.get("clearance_m")
    mode = "-" if truth is None else truth.get("mode", "-")
    actual = _speed(truth.get("velocity_ned")) if truth else s.get("speed_actual_mps")
    return (
        f"t {t_s:5.1f} s {mode:<12} v_des {_fmt(s.get('speed_des_mps'), '4.2f')}"
        f" v_safe {_fmt(s.get('speed_safe_mps'), '4.2f')} actual {_fmt(actual, '4.2f')} m/s"
        f" lambda {_fmt(s.get('lambda'), '4.2f')}"
        f" clearance {_fmt(s.get('clearance_m'), '5.2f')} m"
        f" (true {_fmt(true_clear, '5.2f')}) {s.get('reason', '-')}"
    )


def _planner_args(args, ports: Ports) -> list[str]:
    if is_cave(args.world):
        return explorer_args(
            ports,
            box_ned=CAVE_BOXES_NED[args.world],
            seconds=args.duration,
            altitude_m=CAVE_ALTITUDE_M,
        )
    toward_s = TOWARD_FRACTION * args.duration
    return planner_args(
        ports,
        speed_mps=CRUISE_SPEED_MPS,
        heading_deg=args.heading_deg,
        toward_s=toward_s,
        away_speed_mps=AWAY_SPEED_MPS,
        away_s=args.duration - toward_s,
    )


class Demo:
    def __init__(self, args) -> None:
        self.args = args
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.log_dir = self.out / "logs"
        self.log_dir.mkdir(exist_ok=True)
        self.summary_path = self.out / "truth_summary.json"
        with contextlib.suppress(FileNotFoundError):
            self.summary_path.unlink()
        # absolute: the daemon runs in the repository, not in the demo's folder
        self.decision_log = (self.out / DECISION_LOG).resolve()
        for old in decision_log_files(self.decision_log):  # a log of an earlier run
            old.unlink()
        self.decision_steps: list[FilterStep] | None = None
        self.ports = Ports()
        self.children = Children(self.log_dir)
        self.monitor: Monitor | None = None
        self.stop = StopFlag()
        self.tty = sys.stdout.isatty()
        self.pids: dict[str, int] = {}
        self.t0 = time.monotonic()

    def say(self, text: str) -> None:
        if self.tty and not self.args.quiet:
            print("\r\033[K", end="")
        print(f"demo: {text}", flush=True)

    def _wait(self, predicate, timeout_s: float, watch: tuple[str, ...]) -> str:
        """'ok', 'timeout', 'interrupted' or 'died:<name>'."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.stop.event.is_set():
                return "interrupted"
            if predicate():
                return "ok"
            for name in watch:
                if self.children.procs[name].poll() is not None:
                    return f"died:{name}"
            time.sleep(0.05)
        return "timeout"

    def run(self) -> int:
        self.stop.install()
        try:
            outcome = self._fly()
        finally:
            if self.tty and not self.args.quiet:
                print()
            if self.stop.event.is_set():
                self.say("interrupted: stopping the planner, the daemon and the shim...")
            # Still under the flag handler: a second Ctrl-C cannot cut the shutdown short.
            self.pids = {name: p.pid for name, p in self.children.procs.items()}
            codes = self.children.stop_all()
            if self.monitor is not None:
                self.monitor.close()
            self.decision_steps = read_decision_steps(
                self.decision_log, self.log_dir / "decision_log_dump.log"
            )
            self.stop.restore()
        return self._report(outcome, codes)

    def _fly(self) -> str:
        shim_pairing, preset = PAIRINGS[self.args.pairing]
        self.say(
            f"world {self.args.world!r}, shim pairing {shim_pairing!r}, daemon preset"
            f" {preset!r}, logs in {self.log_dir}"
        )
        seed = ["--seed", str(self.args.seed)] if self.args.seed is not None else []
        self.children.start(
            "shim", shim_args(self.ports, self.args.world, shim_pairing, self.summary_path, seed)
        )
        sets = [
            f'filter.model_preset="{preset}"',
            f"log.decision_log={json.dumps(str(self.decision_log))}",
            "log.decision_log_clouds=false",
            *self.args.set,
        ]
        self.children.start("daemon", daemon_args(self.ports, Path(self.args.config), sets))
        time.sleep(0.3)
        self.monitor = Monitor(self.ports)
        self.say("waiting for the daemon (kernels warm, vehicle state)...")

        def ready() -> bool:
            s = self.monitor.latest("status")
            return bool(s and s.get("ready") and s.get("state_age_s") is not None)

        result = self._wait(ready, READY_TIMEOUT_S, ("shim", "daemon"))
        if result != "ok":
            return f"start: {result}"
        if is_cave(self.args.world):
            plan = (
                f"explorer: take off to {CAVE_ALTITUDE_M:g} m, explore for up to"
                f" {self.args.duration:.0f} s, land"
            )
        else:
            plan = (
                f"planner: take off, then {CRUISE_SPEED_MPS:.0f} m/s at heading"
                f" {self.args.heading_deg:.0f} deg, then away"
            )
        self.say(f"daemon ready after {time.monotonic() - self.t0:.1f} s; {plan}")
        planner = self.children.start("planner", _planner_args(self.args, self.ports))
        next_line = 0.0
        flight_timeout_s = self.args.duration + 120.0
        end = time.monotonic() + flight_timeout_s
        while True:
            if self.stop.event.is_set():
                return "interrupted"
            if planner.poll() is not None:
                return "done" if planner.returncode == 0 else f"planner exit {planner.returncode}"
            dead = [n for n in self.children.dead() if n != "planner"]
            if dead:
                return f"died:{','.join(dead)}"
            if time.monotonic() > end:
                return "timeout"
            now = time.monotonic()
            if not self.args.quiet and now >= next_line:
                line = status_line(
                    now - self.t0, self.monitor.latest("status"), self.monitor.latest("truth")
                )
                if self.tty:  # one line, rewritten in place: it must not wrap
                    width = shutil.get_terminal_size((120, 24)).columns - 1
                    print("\r\033[K" + line[:width], end="", flush=True)
                else:
                    print(line, flush=True)
                next_line = now + (0.1 if self.tty else 2.0)
            time.sleep(0.05)

    def _report(self, outcome: str, codes: dict) -> int:
        truth = self.monitor.records("truth") if self.monitor else []
        status = self.monitor.records("status") if self.monitor else []
        shim = None
        if self.summary_path.exists():
            with contextlib.suppress(ValueError):
                shim = json.loads(self.summary_path.read_text())
        if outcome not in ("done", "interrupted"):
            self.say(f"failed ({outcome})")
            for name in ("shim", "daemon", "planner"):
                print(f"--- {name}.log (tail)\n{self.children.tail(name)}", file=sys.stderr)
        summary = build_summary(
            outcome, shim, truth, status, codes, self.args, decision_steps=self.decision_steps
        )
        if self.decision_steps is not None:
            summary["decision_log"] = str(self.out / DECISION_LOG)
        if is_cave(self.args.world):
            summary["explorer"] = last_json_line(self.log_dir / "planner.log")
        summary["wall_time_s"] = round(time.monotonic() - self.t0, 2)
        summary["child_pids"] = self.pids  # each the leader of its own process group
        path = self.out / "summary.json"
        path.write_text(json.dumps(summary, indent=2) + "\n")
        plot = None
        if truth or status:
            plot = plot_flight(truth, status, self.out / "demo.png")
        print_summary(summary, path, plot, self.summary_path if shim else None)
        if outcome == "interrupted":
            return 130
        return 0 if outcome == "done" and summary["safe"] else 1


def last_json_line(path: Path) -> dict | None:
    """The last line of ``path`` that is a JSON object (a planner's record), or None."""
    if not path.exists():
        return None
    for line in reversed(path.read_text(errors="replace").splitlines()):
        with contextlib.suppress(ValueError):
            doc = json.loads(line)
            if isinstance(doc, dict):
                return doc
    return None


def decision_log_files(path: Path) -> list[Path]:
    """The decision log at ``path`` and its rotated files, oldest first (``path.N`` ...
    ``path.1``, ``path``), those that exist."""
    rotated = [
        p for p in path.parent.glob(f"{path.name}.*") if p.suffix[1:].isdigit() and p.is_file()
    ]
    rotated.sort(key=lambda p: int(p.suffix[1:]), reverse=True)
    return [*rotated, path] if path.is_file() else rotated


def read_decision_steps(path: Path, log_path: Path) -> list[FilterStep] | None:
    """The filter steps of the daemon's decision log at ``path`` (rotated files too), read with
    ``backstop replay --dump`` (its stderr to ``log_path``); None when there is no log or it
    could not be read."""
    files = decision_log_files(path)
    if not files:
        return None
    try:
        proc = start_process(replay_dump_args(files), log_path, stdout=subprocess.PIPE)
    except OSError:
        return None
    try:
        out, _ = proc.communicate(timeout=DUMP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return None
    finally:
        stop_process_group(proc, signal.SIGKILL, 1.0)  # closes its log; a no-op once exited
    if proc.returncode != 0:
        return None
    records = []
    for line in out.splitlines():
        with contextlib.suppress(ValueError):
            records.append(json.loads(line))
    return steps_from_decision_log(records)


def _offboard(truth: list[dict]) -> list[dict]:
    """Truth while Backstop flew the vehicle (offboard), not PX4's own take-off and landing."""
    return [t for t in truth if t.get("mode") == "OFFBOARD" and t.get("clearance_m") is not None]


def _desired_retention(status: list[dict], truth: list[dict]) -> float | None:
    """Mean actual speed / mean planner-desired speed while Backstop flew with a command.

    The shim's ``speed_retention`` divides by the setpoint it received, which is Backstop's
    filtered one; this divides by the planner's wish (the daemon's ``speed_des_mps``), as the
    paper's 3.28 / 4.09 does.
    """
    flown = _offboard(truth)
    if not flown:
        return None
    t_start, t_end = flown[0]["_rx"], flown[-1]["_rx"]
    docs = [
        d
        for d in status
        if t_start <= d["_rx"] <= t_end
        and (d.get("speed_des_mps") or 0.0) > 0.0
        and d.get("speed_actual_mps") is not None
    ]
    desired = sum(d["speed_des_mps"] for d in docs)
    return round(sum(d["speed_actual_mps"] for d in docs) / desired, 3) if desired > 0 else None


def _offboard_vehicle_window(status: list[dict], truth: list[dict]) -> tuple | None:
    """(first, last) vehicle time of the daemon's decisions while Backstop flew: the
    ``t_vehicle_s`` of the status documents received within the offboard truth (10 Hz: the
    edges are within 0.1 s)."""
    flown = _offboard(truth)
    if not flown:
        return None
    t_start, t_end = flown[0]["_rx"], flown[-1]["_rx"]
    times = [
        d["t_vehicle_s"]
        for d in status
        if t_start <= d["_rx"] <= t_end and d.get("t_vehicle_s") is not None
    ]
    return (min(times), max(times)) if times else None


def _offboard_chatter(
    decision_steps: list[FilterStep] | None, status: list[dict], truth: list[dict]
) -> dict | None:
    """Setpoint chatter (``metrics.chatter``) of the logged steps while Backstop flew; an
    intervention already under way at the switch to offboard starts at the window's start."""
    if decision_steps is None:
        return None
    window = _offboard_vehicle_window(status, truth)
    if window is None:
        return None
    first, last = window
    steps = [s for s in decision_steps if first <= s.t_s <= last]
    return {
        **chatter(steps).as_dict(),
        "steps": len(steps),
        "window_vehicle_s": [round(first, 3), round(last, 3)],
    }


def build_summary(
    outcome, shim, truth, status, codes, args, decision_steps: list[FilterStep] | None = None
) -> dict:
    """The demo's record: the shim's ground truth, plus the daemon's last status counters and
    the chatter of its logged setpoints (``decision_steps``; None: no log, no chatter)."""
    flown = _offboard(truth)
    last = status[-1] if status else {}
    counters = last.get("counters", {}).get("daemon", {})
    out = {
        "outcome": outcome,
        "world": args.world,
        "pairing": args.pairing,
        "hard_margin_m": (shim or {}).get("hard_margin_m") or HARD_MARGIN_M,
        "exit_codes": codes,
        "truth": None,
        "offboard_min_clearance_m": (
            round(min(t["clearance_m"] for t in flown), 4) if flown else None
        ),
        "offboard_truth_samples": len(flown),
        "desired_speed_retention": _desired_retention(status, truth),
        "interventions": counters.get("interventions"),
        "chatter": _offboard_chatter(decision_steps, status, truth),
        "setpoints_sent": last.get("setpoints_sent"),
        "latency_ms": last.get("latency_ms"),
    }
    if shim is not None:
        keys = (
            "min_clearance_m", "collisions", "violations", "time_in_violation_s",
            "speed_retention", "mean_commanded_speed_mps", "mean_speed_while_commanded_mps",
            "max_speed_mps", "distance_m", "duration_s", "sim_time_s", "real_time_factor",
        )  # fmt: skip
        out["truth"] = {k: shim.get(k) for k in keys}
        out["truth"]["offboard_losses"] = shim.get("autopilot", {}).get("offboard_losses")
    t = out["truth"] or {}
    min_clear = t.get("min_clearance_m")
    offboard_min = out["offboard_min_clearance_m"]
    out["safe"] = bool(
        t
        and t.get("collisions") == 0
        and t.get("violations") == 0
        and (min_clear is None or min_clear >= out["hard_margin_m"])
        and (offboard_min is None or offboard_min >= out["hard_margin_m"])
    )
    return out


def print_summary(summary: dict, path: Path, plot: Path | None, truth_path: Path | None) -> None:
    t = summary.get("truth") or {}

    def num(key, spec, unit=""):
        v = t.get(key)
        return "-" if v is None else f"{v:{spec}}{unit}"

    lat = summary.get("latency_ms") or {}
    rows = [
        ("outcome", summary["outcome"]),
        ("world / pairing", f"{summary['world']} / {summary['pairing']}"),
        ("airborne time", num("duration_s", ".1f", " s")),
        ("distance flown", num("distance_m", ".1f", " m")),
        (
            "min true clearance",
            f"{num('min_clearance_m', '.3f', ' m')} (hard margin {summary['hard_margin_m']} m)",
        ),
        (
            "  while Backstop flew",
            "-"
            if summary["offboard_min_clearance_m"] is None
            else f"{summary['offboard_min_clearance_m']:.3f} m"
            f" ({summary['offboard_truth_samples']} samples at 20 Hz)",
        ),
        ("violations / collisions", f"{t.get('violations', '-')} / {t.get('collisions', '-')}"),
        ("mean commanded speed", num("mean_commanded_speed_mps", ".2f", " m/s")),
        ("mean speed (commanded)", num("mean_speed_while_commanded_mps", ".2f", " m/s")),
        ("speed retention", f"{num('speed_retention', '.3f')} (of Backstop's setpoints)"),
        (
            "  of the planner's wish",
            f"{_fmt(summary.get('desired_speed_retention'), '.3f', '-')} (daemon status)",
        ),
        ("interventions", f"{summary.get('interventions', '-')}"),
        ("setpoint chatter", _chatter_text(summary.get("chatter"))),
        ("setpoint latency p50/p99", f"{lat.get('p50', '-')} / {lat.get('p99', '-')} ms"),
        ("offboard losses", f"{t.get('offboard_losses', '-')}"),
        ("safe", "yes" if summary["safe"] else "NO"),
        ("wall time", f"{summary['wall_time_s']:.1f} s"),
    ]
    width = max(len(k) for k, _ in rows)
    print("\nsummary (ground truth from the shim)")
    for key, value in rows:
        print(f"  {key:<{width}}  {value}")
    print(f"  {'summary file':<{width}}  {path}")
    if truth_path is not None:
        print(f"  {'shim summary':<{width}}  {truth_path}")
    if summary.get("decision_log"):
        print(f"  {'decision log':<{width}}  {summary['decision_log']}")
    ex = summary.get("explorer")
    if ex:
        print(
            f"  {'explorer':<{width}}  {'done' if ex.get('done') else 'time up'} after"
            f" {ex.get('explore_s')} s, {ex.get('plans')} plans, known area"
            f" {ex.get('known_area_first_m2') or 0:.0f} -> {ex.get('known_area_m2', 0):.0f} m^2,"
            f" {ex.get('travelled_m')} m travelled"
        )
    if plot is not None:
        print(f"  {'plot':<{width}}  {plot}")


def _chatter_text(c: dict | None) -> str:
    if not c:
        return "-"
    rate = "-" if c["rate"] is None else f"{c['rate']:.3f}"
    return f"{c['count']} of {c['eligible_steps']} eligible steps ({rate}; jumps > 1 m/s)"


def plot_flight(truth: list[dict], status: list[dict], path: Path) -> Path | None:
    """Desired vs filtered vs actual speed, λ, and true clearance over time (paper Fig. 1)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    starts = [d["_rx"] for d in truth + status]
    t0 = min(starts) if starts else 0.0
    flown = _offboard(truth)
    if flown:  # time 0 = Backstop takes over
        t0 = flown[0]["_rx"]
    st = [d for d in status if d.get("speed_des_mps") is not None]
    fig, (ax_v, ax_l, ax_c) = plt.subplots(
        3, 1, figsize=(10, 7), sharex=True, gridspec_kw={"height_ratios": [3, 1, 2]}
    )
    ts = [d["_rx"] - t0 for d in st]
    ax_v.plot(ts, [d["speed_des_mps"] for d in st], label="desired |v_des|", color="tab:gray")
    ax_v.plot(
        ts, [d.get("speed_safe_mps") for d in st], label="filtered |v_safe|", color="tab:blue"
    )
    tr = [d for d in truth if _speed(d.get("velocity_ned")) is not None]
    ax_v.plot(
        [d["_rx"] - t0 for d in tr],
        [_speed(d["velocity_ned"]) for d in tr],
        label="actual speed (truth)",
        color="tab:green",
        alpha=0.7,
    )
    ax_v.set_ylabel("speed [m/s]")
    ax_v.legend(loc="upper right")
    ax_l.plot(ts, [d.get("lambda") for d in st], color="tab:brown")
    ax_l.set_ylabel("λ")
    ax_l.set_ylim(-0.05, 1.05)
    tc = [d for d in truth if d.get("clearance_m") is not None and not d.get("on_ground")]
    ax_c.plot(
        [d["_rx"] - t0 for d in tc],
        [d["clearance_m"] for d in tc],
        label="true clearance",
        color="tab:orange",
    )
    ax_c.axhline(HARD_MARGIN_M, color="tab:red", ls="--", label="hard margin")
    ax_c.axhline(SOFT_MARGIN_M, color="tab:purple", ls=":", label="soft margin")
    ax_c.set_ylim(0.0, 3.0)
    if flown:
        for ax in (ax_v, ax_l, ax_c):
            ax.axvspan(0.0, flown[-1]["_rx"] - t0, color="tab:blue", alpha=0.06, lw=0)
        ax_v.set_title("shaded: Backstop in control (offboard); outside: PX4 take-off and landing")
    ax_c.set_ylabel("clearance [m]")
    ax_c.set_xlabel("time since Backstop took over [s]")
    ax_c.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sitl_shim.harness.demo", description=__doc__.splitlines()[0]
    )
    p.add_argument("--duration", type=float, default=30.0, help="offboard flight time, s")
    p.add_argument("--out", default="demo_out", help="folder for the plot, summaries and logs")
    p.add_argument("--world", default="demo", help="shim world (built-in name or mesh file)")
    p.add_argument("--heading-deg", type=float, default=0.0, help="flight heading, 0 = north")
    p.add_argument(
        "--pairing",
        choices=sorted(PAIRINGS),
        default=None,
        help=f"model pairing (default {DEFAULT_PAIRING}; {CAVE_PAIRING} in a cave)",
    )
    p.add_argument(
        "--seed", type=int, default=None, help=f"the world's seed (default {CAVE_SEED} in a cave)"
    )
    p.add_argument("--config", default=str(EXAMPLE_CONFIG), help="daemon configuration")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="one more daemon override, after the demo's own (repeatable)",
    )
    p.add_argument("--quiet", action="store_true", help="no live status line")
    return p


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The demo's options, with the world's defaults filled in (pairing and seed: a cave's,
    or the obstacle course's)."""
    args = _parser().parse_args(argv)
    if args.pairing is None:
        args.pairing = CAVE_PAIRING if is_cave(args.world) else DEFAULT_PAIRING
    if args.seed is None and is_cave(args.world):
        args.seed = CAVE_SEED
    return args


def main(argv: list[str] | None = None) -> int:
    """Run the demo; 0 if the flight completed with no collision and no violation."""
    args = parse_args(argv)
    if not (math.isfinite(args.duration) and 2.0 <= args.duration <= 3600.0):
        print("demo: --duration must be in [2, 3600] s", file=sys.stderr)
        return 2
    if importlib.util.find_spec("mavsdk") is None:
        print("demo: the planner needs MAVSDK-Python (pip install mavsdk)", file=sys.stderr)
        return 2
    return Demo(args).run()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
