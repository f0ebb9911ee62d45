"""The ``backstop`` command line: each subcommand is a function ``main(argv) -> int``."""

from __future__ import annotations

import argparse
import importlib
import sys

# Subcommands that own their argument parsing: name -> (module, function, one-line help).
_DELEGATED = {
    "run": ("companion.daemon.runtime", "run_main", "run the daemon: --config FILE [--set ...]"),
    "check-config": ("companion.config", "check_config_main", "validate a config file"),
    "replay": ("companion.replay", "replay_main", "re-run the filter on a decision log"),
}


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="backstop",
        description="Backstop: backup-flow safety filter for PX4 offboard velocity setpoints.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (_, _, help_text) in _DELEGATED.items():
        sub.add_parser(name, help=help_text, add_help=False)

    demo = sub.add_parser("demo", help="closed-loop demo: filter + model plant + aggressive pilot")
    demo.add_argument("--duration", type=float, default=40.0, help="simulated seconds")
    demo.add_argument("--preset", default=None, help="prediction-model preset (default: paper)")
    demo.add_argument("--out", default="demo_out", help="folder for the plot and summary")
    demo.add_argument("--quiet", action="store_true", help="no live status line")

    bench = sub.add_parser("bench", help="benchmarks (JSON on stdout)")
    bench.add_argument(
        "target",
        choices=["filter", "cave", "campaign"],
        help="filter: the filter step's timing; cave: the exploration benchmark (issue 11); "
        "campaign: the randomized scenario campaign (issue 10; its own options: "
        "'backstop bench campaign --help')",
    )
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument(
        "--sizes",
        default="1000,10000,30000,100000,300000",
        help="comma-separated cloud sizes",
    )
    bench.add_argument("--repeats", type=int, default=400, help="filter steps per size")
    bench.add_argument(
        "--presets",
        default=None,
        help="comma-separated model presets (default: the default preset, then paper)",
    )
    bench.add_argument(
        "--scenes",
        default=None,
        help="comma-separated rooms, room and/or hall (default: both; see companion.core._bench)",
    )
    bench.add_argument(
        "--no-memory-floor",
        action="store_true",
        help="clouds without the remembered floor under the vehicle and its point ages",
    )
    cave = bench.add_argument_group("cave", "options of 'backstop bench cave'")
    cave.add_argument("--world", choices=["cave", "cave-small"], default="cave-small")
    cave.add_argument("--seed", type=int, default=1, help="the cave's seed")
    cave.add_argument("--minutes", type=float, default=5.0, help="simulated minutes to fly")
    cave.add_argument("--out", default=None, help="folder for the plots and the JSON report")
    cave.add_argument("--preset", default="paper", help="the filter's model preset")
    cave.add_argument("--shim", default="paper", help="the shim's vehicle pairing")
    cave.add_argument(
        "--gust-n",
        type=float,
        default=1.0,
        help="bound of the gusting disturbance in newtons (the paper's 1 N; 0 turns it off)",
    )
    cave.add_argument(
        "--estimator",
        default="px4-sih",
        help="the shim's estimator: px4-sih (EKF2's measured errors), ideal, or POS,VEL,TAU",
    )
    cave.add_argument(
        "--max-wall-minutes",
        type=float,
        default=None,
        help="end the flight after this much wall time (default: no cap)",
    )
    cave.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in _DELEGATED:
        module_name, function_name, _ = _DELEGATED[argv[0]]
        function = getattr(importlib.import_module(module_name), function_name)
        return int(function(argv[1:]))
    if argv[:2] == ["bench", "campaign"]:
        from companion.bench import run_campaign

        return run_campaign(argv[2:])
    args = _build_parser().parse_args(argv)
    if args.command == "bench" and args.target == "campaign":
        # options came before the target: the campaign's own parser never saw them
        print("backstop bench campaign: put its options after 'campaign'", file=sys.stderr)
        return 2
    if args.command == "demo":
        from companion.demo_inprocess import run_demo

        return run_demo(
            duration_s=args.duration, preset=args.preset, out_dir=args.out, quiet=args.quiet
        )
    if args.command == "bench" and args.target == "cave":
        from companion.bench import run_cave

        return run_cave(
            world=args.world,
            seed=args.seed,
            minutes=args.minutes,
            out_dir=args.out,
            as_json=args.json,
            preset=args.preset,
            shim_gains=args.shim,
            quiet=args.quiet,
            gust_n=args.gust_n,
            estimator=args.estimator,
            max_wall_minutes=args.max_wall_minutes,
        )
    if args.command == "bench":
        from companion.bench import run_bench

        sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
        presets = [p.strip() for p in (args.presets or "").split(",") if p.strip()] or None
        scenes = [p.strip() for p in (args.scenes or "").split(",") if p.strip()] or None
        return run_bench(
            args.target,
            sizes=sizes,
            repeats=args.repeats,
            as_json=args.json,
            presets=presets,
            scenes=scenes,
            memory_floor=not args.no_memory_floor,
        )
    return 2


def entry_point() -> None:
    sys.exit(main(sys.argv[1:]))


if __name__ == "__main__":
    entry_point()
