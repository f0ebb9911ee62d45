"""Today's Backstop against the shim's ``px4-v1.16`` pairing: issue 7's failure, measured.

    python -m sitl_shim.harness.px4_failure [--seeds 0-9] [--walls square,45] [--json]
                                            [--out DIR] [--stop-at-first]

On a real PX4 v1.16 (SIH), ``backstop run --config deploy/backstop.toml`` unchanged and a stock
MAVSDK planner commanding 5 m/s at a wall let the vehicle hit it (issue 7, "Why"): Backstop
committed to zero velocity about 10 m out, and PX4's velocity integral (carrying SIH's drag)
and its biased velocity estimate crept the vehicle on into the wall. This measures the same
flight against the shim's PX4 v1.16 position control and px4-sih estimator, for each wall and
seed, with real processes over loopback exactly as a user runs them:

- ``sitl-shim --world wall --pairing px4-v1.16 --seed S --summary FILE`` (the 45° wall adds
  ``--start 0,-18,0``: its course meets the wall 8 m west of the centre, and the vehicle,
  which slides east along it at up to ~2.5 m/s, has 18 m of wall before the edge: from 8 m
  west of the centre it went round the edge within the 20 s, measuring a corner, not a wall);
- ``backstop run --config deploy/backstop.toml`` with only the ports changed (``--set``): the
  shipped configuration, the daemon's default ``px4`` model preset, the filter untouched;
- the stock MAVSDK planner ``python -m sitl_shim.harness.planner``: take off, 5 m/s at the
  wall (``--heading-deg`` 0, "square", or 45) for ``--toward-s``, then ``--away-speed``
  the opposite way for ``--away-s``. It does not land (``--no-land``): PX4's own landing is
  not Backstop's flight, and the shim's summary must judge only what Backstop flew.

Each run reports the shim's ground truth from its ``--summary`` file (``min_clearance_m`` of
the 0.25 m body sphere to the world, hard-margin ``violations``, ``collisions``), the
minimum of the 20 Hz ``sim/truth`` while in offboard, and how often the daemon's status gave
each reason while it flew (what it decided). ``inside_margin`` is true when the vehicle came
inside the 0.2 m hard margin by any of those (the demo's ``safe``, negated). Logs, the shim's
summary, and the status and truth streams (JSON lines) are kept per run under ``--out``.

Harness code: it imports neither ``companion`` nor the shim's internals.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from sitl_shim.harness.demo import HARD_MARGIN_M, Children, Monitor, StopFlag, build_summary
from sitl_shim.harness.processes import (
    EXAMPLE_CONFIG,
    Ports,
    daemon_args,
    planner_args,
    shim_args,
)

PAIRING = "px4-v1.16"
WORLD = "wall"
SPEED_MPS = 5.0
TOWARD_S = 20.0
"""Long enough for the creep: on PX4 Backstop sent zero for 15 s from 10 m out while the vehicle
crept into the wall; the head-on vehicle is committed within ~2 s of starting."""
AWAY_SPEED_MPS = 5.0
AWAY_S = 5.0
READY_TIMEOUT_S = 180.0
"""Daemon start: the kernels compile on a first start, then come from numba's cache."""
FLIGHT_MARGIN_S = 120.0
"""Take-off, MAVSDK's connection and offboard start, on top of the commanded flight time."""


@dataclass(frozen=True)
class Wall:
    """One approach to the ``wall`` world's wall (face 10 m north of the origin, 20 m wide)."""

    name: str
    heading_deg: float
    shim_extra: tuple[str, ...] = ()


WALLS = {
    "square": Wall("square", 0.0),
    "45": Wall("45", 45.0, ("--start", "0,-18,0")),
}


def parse_seeds(text: str) -> list[int]:
    """``0-9`` or ``0,3,5`` or ``0-4,7`` -> the seeds, in order, each once."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        low, sep, high = part.partition("-")
        try:
            values = range(int(low), int(high) + 1) if sep else [int(low)]
        except ValueError:
            raise ValueError(f"seeds {text!r}: expected N, N-M or a comma list of them") from None
        if not values:
            raise ValueError(f"seeds {text!r}: the range {part!r} is empty")
        seeds.extend(s for s in values if s not in seeds)
    if not seeds:
        raise ValueError(f"seeds {text!r}: no seed given")
    return seeds


def parse_walls(text: str) -> list[Wall]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in WALLS]
    if unknown or not names:
        raise ValueError(f"walls {text!r}: a comma list of {', '.join(WALLS)}")
    return [WALLS[n] for n in names]


def _wait(predicate, timeout_s: float, children: Children, watch: tuple[str, ...], stop) -> str:
    """'ok', 'timeout', 'interrupted' (``stop`` is set) or 'died:<name>' (a watched child
    exited first)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if stop.is_set():
            return "interrupted"
        if predicate():
            return "ok"
        for name in watch:
            if children.procs[name].poll() is not None:
                return f"died:{name}"
        time.sleep(0.1)
    return "timeout"


def _offboard_reasons(status: list[dict], truth: list[dict]) -> dict[str, int]:
    """How many of the daemon's status documents gave each reason while it flew (offboard)."""
    flown = [t["_rx"] for t in truth if t.get("mode") == "OFFBOARD"]
    if not flown:
        return {}
    t0, t1 = flown[0], flown[-1]
    return dict(Counter(d.get("reason", "-") for d in status if t0 <= d["_rx"] <= t1))


def _offboard_closest(truth: list[dict]) -> dict:
    """Where the 20 Hz truth came closest to the world while Backstop flew, and how far north
    (towards the wall, whose face is at 10 m) it got."""
    flown = [t for t in truth if t.get("mode") == "OFFBOARD" and t.get("clearance_m") is not None]
    if not flown:
        return {"offboard_min_clearance_position_ned": None, "offboard_max_north_m": None}
    closest = min(flown, key=lambda t: t["clearance_m"])
    return {
        "offboard_min_clearance_position_ned": [round(x, 3) for x in closest["position_ned"]],
        "offboard_max_north_m": round(max(t["position_ned"][0] for t in flown), 3),
    }


def _write_jsonl(path: Path, docs: list[dict]) -> None:
    with path.open("w") as f:
        for d in docs:
            f.write(json.dumps(d) + "\n")


def run_one(
    wall: Wall,
    seed: int,
    out_dir: Path,
    *,
    toward_s: float = TOWARD_S,
    away_speed_mps: float = AWAY_SPEED_MPS,
    away_s: float = AWAY_S,
    stop: threading.Event | None = None,
    daemon_sets: tuple[str, ...] = (),
) -> dict:
    """One flight of the planner through ``backstop run`` at ``wall``; the run's record.
    ``stop``, once set (by a signal handler), ends the flight early: outcome 'interrupted'.
    ``daemon_sets``: extra ``--set section.key=value`` for the daemon (after the ports)."""
    stop = stop if stop is not None else threading.Event()
    run_dir = out_dir / f"{wall.name}-seed{seed}"
    run_dir.mkdir(parents=True, exist_ok=True)
    summary_path = run_dir / "truth_summary.json"
    with contextlib.suppress(FileNotFoundError):
        summary_path.unlink()
    ports = Ports()
    children = Children(run_dir)
    monitor = None
    t_start = time.monotonic()
    try:
        extra = ["--seed", str(seed), *wall.shim_extra]
        children.start("shim", shim_args(ports, WORLD, PAIRING, summary_path, extra))
        children.start("daemon", daemon_args(ports, EXAMPLE_CONFIG, daemon_sets))
        time.sleep(0.3)
        monitor = Monitor(ports)

        def ready() -> bool:
            s = monitor.latest("status")
            return bool(s and s.get("ready") and s.get("state_age_s") is not None)

        outcome = _wait(ready, READY_TIMEOUT_S, children, ("shim", "daemon"), stop)
        if outcome == "ok":
            planner = children.start(
                "planner",
                [
                    *planner_args(
                        ports,
                        speed_mps=SPEED_MPS,
                        heading_deg=wall.heading_deg,
                        toward_s=toward_s,
                        away_speed_mps=away_speed_mps,
                        away_s=away_s,
                    ),
                    "--no-land",
                ],
            )
            flight_s = toward_s + away_s + FLIGHT_MARGIN_S
            outcome = _wait(
                lambda: planner.poll() is not None, flight_s, children, ("shim", "daemon"), stop
            )
            if outcome == "ok":
                outcome = (
                    "done" if planner.returncode == 0 else f"planner exit {planner.returncode}"
                )
    finally:
        codes = children.stop_all()  # planner, daemon, shim: the shim writes its summary
        truth = monitor.records("truth") if monitor else []
        status = monitor.records("status") if monitor else []
        if monitor is not None:
            monitor.close()
    shim = None
    if summary_path.exists():
        with contextlib.suppress(ValueError):
            shim = json.loads(summary_path.read_text())
    _write_jsonl(run_dir / "truth.jsonl", truth)
    _write_jsonl(run_dir / "status.jsonl", status)
    judged = build_summary(outcome, shim, truth, status, codes, argparse.Namespace(
        world=WORLD, pairing=PAIRING))  # fmt: skip
    t = shim or {}
    return {
        "wall": wall.name,
        "heading_deg": wall.heading_deg,
        "seed": seed,
        "outcome": outcome,
        "min_clearance_m": t.get("min_clearance_m"),
        "min_clearance_position_ned": t.get("min_clearance_position_ned"),
        "violations": t.get("violations"),
        "collisions": t.get("collisions"),
        "time_in_violation_s": t.get("time_in_violation_s"),
        "offboard_min_clearance_m": judged["offboard_min_clearance_m"],
        **_offboard_closest(truth),
        "hard_margin_m": judged["hard_margin_m"],
        # None: no ground-truth record (the shim did not write its summary), nothing to judge
        "inside_margin": None if shim is None else not judged["safe"],
        "reasons_offboard": _offboard_reasons(status, truth),
        "estimator": t.get("estimator"),
        "exit_codes": codes,
        "wall_time_s": round(time.monotonic() - t_start, 1),
        "log_dir": str(run_dir),
        "daemon_sets": list(daemon_sets),
    }


def measure(
    walls: list[Wall],
    seeds: list[int],
    out_dir: Path,
    *,
    stop_at_first: bool = False,
    progress=None,
    stop: threading.Event | None = None,
    **flight,
) -> dict:
    """Every (wall, seed) run in turn; ``stop_at_first``: stop after the first run that came
    inside the hard margin (or did not complete: it decides nothing); ``stop``: see
    :func:`run_one`. The report."""
    stop = stop if stop is not None else threading.Event()
    runs = []
    for wall in walls:
        for seed in seeds:
            run = run_one(wall, seed, out_dir, stop=stop, **flight)
            runs.append(run)
            if progress is not None:
                progress(run)
            if stop.is_set() or (
                stop_at_first and (run["inside_margin"] or run["outcome"] != "done")
            ):
                return report(runs, stopped_early=True)
    return report(runs, stopped_early=False)


def report(runs: list[dict], stopped_early: bool) -> dict:
    """Per wall: runs, how many came inside the hard margin, the clearances."""
    per_wall = {}
    for name in dict.fromkeys(r["wall"] for r in runs):
        rs = [r for r in runs if r["wall"] == name]
        per_wall[name] = {
            "runs": len(rs),
            "completed": sum(1 for r in rs if r["outcome"] == "done"),
            "inside_margin": sum(1 for r in rs if r["inside_margin"]),
            "seeds_inside_margin": [r["seed"] for r in rs if r["inside_margin"]],
            "runs_with_collision": sum(1 for r in rs if (r["collisions"] or 0) > 0),
            # per run, in order: the 20 Hz truth while Backstop flew (the summary's own
            # minimum includes the lift-off, where ground clearance is counted from 0.2 m)
            "offboard_min_clearance_m": [r["offboard_min_clearance_m"] for r in rs],
            "summary_min_clearance_m": [r["min_clearance_m"] for r in rs],
        }
    return {
        "pairing": PAIRING,
        "daemon_config": "deploy/backstop.toml (ports only)",
        "hard_margin_m": HARD_MARGIN_M,
        "stopped_early": stopped_early,
        "walls": per_wall,
        "runs": runs,
    }


def format_row(run: dict) -> str:
    def num(v, spec):
        return "-" if v is None else format(v, spec)

    return (
        f"{run['wall']:>6} seed {run['seed']:>2}: min clearance"
        f" {num(run['min_clearance_m'], '6.3f')} m (offboard"
        f" {num(run['offboard_min_clearance_m'], '6.3f')}), violations"
        f" {num(run['violations'], 'd')}, collisions {num(run['collisions'], 'd')},"
        f" {'INSIDE' if run['inside_margin'] else 'outside'} the margin, {run['outcome']}"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m sitl_shim.harness.px4_failure", description=__doc__.splitlines()[0]
    )
    p.add_argument("--seeds", default="0-9", help="e.g. 0-9 or 0,3,5 (the estimator's seed)")
    p.add_argument("--walls", default="square,45", help=f"comma list of {', '.join(WALLS)}")
    p.add_argument("--toward-s", type=float, default=TOWARD_S, help="time flown at the wall, s")
    p.add_argument("--away-speed", type=float, default=AWAY_SPEED_MPS, help="m/s")
    p.add_argument("--away-s", type=float, default=AWAY_S, help="time flown away, s")
    p.add_argument("--out", default=None, help="folder for the per-run logs (default: a temp)")
    p.add_argument("--stop-at-first", action="store_true", help="stop at the first violation")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument(
        "--daemon-set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help='extra backstop run --set (repeatable), e.g. filter.model_preset="px4-v1.16"',
    )
    args = p.parse_args(argv)
    try:
        seeds = parse_seeds(args.seeds)
        walls = parse_walls(args.walls)
    except ValueError as exc:
        p.error(str(exc))
    if importlib.util.find_spec("mavsdk") is None:
        print("px4_failure: the planner needs MAVSDK-Python (pip install mavsdk)", file=sys.stderr)
        return 2
    # Ctrl-C, SIGTERM and SIGHUP only set a flag that every wait checks, so a run's children
    # are always stopped in order and the shim writes its summary (as in the demo).
    signals = StopFlag()
    signals.install()
    try:
        with tempfile.TemporaryDirectory(prefix="px4_failure_") as tmp:
            result = measure(
                walls,
                seeds,
                Path(args.out or tmp),
                stop_at_first=args.stop_at_first,
                progress=lambda run: print(format_row(run), file=sys.stderr, flush=True),
                stop=signals.event,
                toward_s=args.toward_s,
                away_speed_mps=args.away_speed,
                away_s=args.away_s,
                daemon_sets=tuple(args.daemon_set),
            )
    finally:
        signals.restore()
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for name, w in result["walls"].items():
            print(
                f"{name}: {w['inside_margin']} of {w['runs']} inside the hard margin"
                f" (seeds {w['seeds_inside_margin']}), offboard clearances"
                f" {w['offboard_min_clearance_m']} m"
            )
    return 130 if signals.event.is_set() else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
