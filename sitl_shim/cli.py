"""``sitl-shim``: the simulated PX4 vehicle as a process, plus ``world-info`` and ``bench``.

    sitl-shim [--world NAME|FILE] [--seed N] [--start N,E,D] [--speed-factor X]
              [--lidar vlp16|depth|none] [--lidar-noise M] [--lidar-dropout P]
              [--disturbance SPEC] [--estimator ideal|px4-sih|POS,VEL,TAU]
              [--estimator-noise POS,VEL]
              [--mavlink-latency-ms MS] [--mavlink-loss P] [--drop-stream NAME ...]
              [--zenoh-listen ENDPOINT] [--zenoh-connect ENDPOINT] [--no-zenoh]
              [--api-port 14540] [--api-bind-port 14580] [--gcs-port 14550]
              [--gcs-bind-port 18570] [--no-gcs] [--param NAME=VALUE ...]
              [--summary FILE] [--duration S] [--pairing px4-v1.16|paper]
    sitl-shim world-info NAME [--seed N]
    sitl-shim bench [--json]

``--pairing`` chooses the vehicle (``sitl_shim.pairings``): ``px4-v1.16`` (default: PX4 v1.16's
position control, SIH drag and the px4-sih estimator) or ``paper`` (the paper's cascade, exact
estimate); ``--gains`` is its older name. ``--estimator`` overrides the pairing's estimator;
``--estimator-noise POS,VEL`` is ``--estimator POS,VEL,1``.

Ports as PX4 SITL (``px4-rc.mavlink``): the API/offboard link binds 14580 and sends to 14540
(MAVSDK ``udpin://0.0.0.0:14540``, MAVROS), the GCS link binds 18570 and sends to 14550
(QGroundControl). Each link answers whoever last sent to it. Zenoh by default listens on
tcp/127.0.0.1:7447 with multicast scouting off.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace

from sitl_shim import __version__

_SUBCOMMANDS = ("world-info", "bench", "run")


def _triple(text: str) -> tuple[float, float, float]:
    parts = [float(v) for v in text.split(",")]
    if len(parts) != 3 or not all(math.isfinite(v) for v in parts):
        raise argparse.ArgumentTypeError(f"{text!r}: expected three numbers N,E,D")
    return parts[0], parts[1], parts[2]


def _pair(text: str) -> tuple[float, float]:
    parts = [float(v) for v in text.split(",")]
    if len(parts) != 2 or not all(math.isfinite(v) and v >= 0 for v in parts):
        raise argparse.ArgumentTypeError(f"{text!r}: expected two non-negative numbers POS,VEL")
    return parts[0], parts[1]


def _port(text: str) -> int:
    value = int(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: a port is 0..65535 (0 = any free port)")
    return value


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=VALUE")
    return name.strip(), float(value)


def _run_parser() -> argparse.ArgumentParser:
    from sitl_shim.pairings import DEFAULT_PAIRING, PAIRINGS

    p = argparse.ArgumentParser(
        prog="sitl-shim",
        description="A PX4-like simulated quadrotor over MAVLink, lidar over Zenoh.",
        epilog="Subcommands: 'sitl-shim world-info NAME', 'sitl-shim bench [--json]'.",
    )
    p.add_argument("--version", action="version", version=f"sitl-shim {__version__}")
    p.add_argument("--world", default="wall", help="built-in world name or mesh file (PLY/OBJ/STL)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--start", type=_triple, default=None, metavar="N,E,D")
    p.add_argument("--speed-factor", type=float, default=1.0)
    p.add_argument("--lidar", choices=("vlp16", "depth", "none"), default="vlp16")
    p.add_argument("--lidar-noise", type=float, default=None, metavar="M", help="range std, m")
    p.add_argument("--lidar-dropout", type=float, default=None, metavar="P")
    p.add_argument("--disturbance", default="none", metavar="SPEC")
    p.add_argument("--estimator", default=None, metavar="ideal|px4-sih|POS,VEL,TAU")
    p.add_argument("--estimator-noise", type=_pair, default=None, metavar="POS,VEL")
    p.add_argument("--mavlink-latency-ms", type=float, default=0.0, metavar="MS")
    p.add_argument("--mavlink-loss", type=float, default=0.0, metavar="P")
    p.add_argument("--drop-stream", action="append", default=[], metavar="NAME", nargs="+")
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--no-zenoh", action="store_true", help="publish neither lidar nor truth")
    p.add_argument("--api-port", type=_port, default=14540, help="remote port of the API link")
    p.add_argument("--api-bind-port", type=_port, default=14580, help="local port, API link")
    p.add_argument(
        "--mavlink-bind-port", type=_port, default=None, help="alias of --gcs-bind-port (18570)"
    )
    p.add_argument("--gcs-port", type=_port, default=14550, help="remote port of the GCS link")
    p.add_argument("--gcs-bind-port", type=_port, default=18570, help="local port, GCS link")
    p.add_argument("--no-gcs", action="store_true", help="no GCS link")
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE")
    p.add_argument("--summary", default=None, metavar="FILE")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="simulated seconds")
    p.add_argument(
        "--pairing", "--gains", dest="pairing", choices=tuple(PAIRINGS), default=DEFAULT_PAIRING
    )
    p.add_argument("--physics-rate-hz", type=float, default=1000.0)
    return p


def _lidar_config(args):
    if args.lidar == "none":
        return None
    from sitl_shim.lidar import depth_camera, vlp16

    config = vlp16() if args.lidar == "vlp16" else depth_camera()
    if args.lidar_noise is not None:
        config = replace(config, range_noise_std_m=float(args.lidar_noise))
    if args.lidar_dropout is not None:
        config = replace(config, dropout_prob=float(args.lidar_dropout))
    return config.validate()


def _zenoh_config(args) -> dict:
    from sitl_shim.zenoh_io import default_config, loopback_config

    if not args.zenoh_listen and not args.zenoh_connect:
        return default_config()
    config = loopback_config(connect=args.zenoh_connect or None)
    config["listen"]["endpoints"] = list(args.zenoh_listen)
    return config


def _build_simulation(args):
    from sitl_shim.disturbance import DisturbanceProfile
    from sitl_shim.estimator import EstimatorModel
    from sitl_shim.pairings import pairing
    from sitl_shim.sim import Simulation
    from sitl_shim.worlds import load_world

    if args.estimator is not None and args.estimator_noise is not None:
        raise ValueError("give --estimator or --estimator-noise, not both")
    estimator = None
    if args.estimator is not None:
        estimator = EstimatorModel.from_spec(args.estimator)
    elif args.estimator_noise is not None:
        estimator = EstimatorModel.isotropic(*args.estimator_noise, 1.0)
    world = load_world(args.world, seed=args.seed, start_ned=args.start)
    disturbance = DisturbanceProfile.from_spec(args.disturbance)
    if disturbance.kind == "none":
        disturbance = None
    return Simulation(
        world,
        **pairing(args.pairing).simulation_kwargs(estimator),
        physics_rate_hz=args.physics_rate_hz,
        lidar=_lidar_config(args),
        disturbance=disturbance,
        seed=args.seed,
        params=dict(args.param),
        mavlink=False,
    )


def _run(argv: list[str]) -> int:
    from sitl_shim.realtime import RealtimeOptions, RealtimeRunner
    from sitl_shim.udp_link import LinkFaults, UdpLink, message_ids

    args = _run_parser().parse_args(argv)
    try:
        if not (math.isfinite(args.speed_factor) and 0.01 <= args.speed_factor <= 1000.0):
            raise ValueError(f"--speed-factor {args.speed_factor!r}: accepted range [0.01, 1000]")
        if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
            raise ValueError(f"--duration {args.duration!r} must be > 0 s")
        drop_names = [n for group in args.drop_stream for item in group for n in item.split(",")]
        drop_ids = message_ids(n for n in drop_names if n)
        latency_s = float(args.mavlink_latency_ms) / 1000.0
        sim = _build_simulation(args)
    except (ValueError, KeyError, OSError) as exc:
        text = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"sitl-shim: {text}", file=sys.stderr)
        return 2

    def faults(seed: int, drop=()) -> LinkFaults:
        return LinkFaults(latency_s, args.mavlink_loss, drop, seed=args.seed * 7919 + seed)

    links = []
    try:
        api_bind = args.api_bind_port
        gcs_bind = args.gcs_bind_port
        if args.mavlink_bind_port is not None:
            gcs_bind = args.mavlink_bind_port
        sim.add_link("onboard")
        links.append(
            UdpLink(
                ("127.0.0.1", api_bind),
                ("127.0.0.1", args.api_port),
                outgoing_faults=faults(1, drop_ids),
                incoming_faults=faults(2),
                name="api",
            )
        )
        if not args.no_gcs:
            sim.add_link("normal")
            links.append(
                UdpLink(
                    ("127.0.0.1", gcs_bind),
                    ("127.0.0.1", args.gcs_port),
                    outgoing_faults=faults(3, drop_ids),
                    incoming_faults=faults(4),
                    name="gcs",
                )
            )
    except OSError as exc:
        for link in links:
            link.close()
        print(f"sitl-shim: cannot bind a MAVLink port: {exc}", file=sys.stderr)
        return 2

    zenoh = None
    if not args.no_zenoh:
        try:
            from sitl_shim.zenoh_io import ShimZenoh

            zenoh = ShimZenoh(_zenoh_config(args))
        except Exception as exc:
            for link in links:
                link.close()
            print(f"sitl-shim: cannot open Zenoh: {exc}", file=sys.stderr)
            return 2

    options = RealtimeOptions(
        speed_factor=args.speed_factor,
        duration_s=args.duration,
        summary_path=args.summary,
        extra_summary={
            "world": sim.world.name,
            "seed": args.seed,
            "pairing": args.pairing,
            "estimator": sim.estimator.model.name,
        },
    )
    runner = RealtimeRunner(sim, links, options, zenoh)
    runner.install_signal_handlers()
    print(
        f"sitl-shim: world {sim.world.name}, MAVLink "
        + ", ".join(f"{link.name} {link.local_address[1]} -> {link.remote[1]}" for link in links)
        + ("" if zenoh is None else ", Zenoh on"),
        file=sys.stderr,
        flush=True,
    )
    try:
        summary = runner.run()
    finally:
        runner.restore_signal_handlers()
        for link in links:
            link.close()
        if zenoh is not None:
            zenoh.close()
    print(
        f"sitl-shim: done, {summary.get('sim_time_s', 0.0):.1f} s simulated, "
        f"collisions {summary.get('collisions')}",
        file=sys.stderr,
    )
    return 0


def _world_info(argv: list[str]) -> int:
    from sitl_shim.realtime import _jsonable
    from sitl_shim.worlds import BUILTIN_WORLDS, load_world, world_info

    p = argparse.ArgumentParser(prog="sitl-shim world-info")
    p.add_argument("world", help=f"one of {', '.join(BUILTIN_WORLDS)} or a mesh file")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    try:
        world = load_world(args.world, seed=args.seed)
    except (ValueError, OSError) as exc:
        print(f"sitl-shim world-info: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(_jsonable(world_info(world)), indent=2))
    return 0


def _time_sim(sim, sim_seconds: float, chunk_s: float = 0.5) -> dict:
    """Fly ``sim`` in offboard at 1 m/s north and time ``sim_seconds`` of it in chunks.

    The machine may be shared, so besides wall-clock figures the CPU time of this process is
    reported (``real_time_factor_cpu``: simulated seconds per CPU second on one core).
    """
    sim.arm()
    sim.takeoff()
    sim.run_until(sim.t_s + 4.0)
    sim.set_offboard_velocity([1.0, 0.0, 0.0])
    sim.run_for(0.2)
    sim.start_offboard()
    walls = []
    steps0 = sim._step_index
    cpu0 = time.process_time()
    for _ in range(max(1, int(round(sim_seconds / chunk_s)))):
        start = time.perf_counter()
        sim.run_for(chunk_s)
        walls.append(time.perf_counter() - start)
    cpu = time.process_time() - cpu0
    wall = sum(walls)
    steps = sim._step_index - steps0
    best = min(walls)
    return {
        "sim_seconds": round(len(walls) * chunk_s, 3),
        "wall_seconds": round(wall, 4),
        "steps_per_second": round(steps / wall, 1),
        "us_per_step": round(1e6 * wall / steps, 2),
        "real_time_factor": round(len(walls) * chunk_s / wall, 2),
        "real_time_factor_cpu": round(len(walls) * chunk_s / cpu, 2),
        "us_cpu_per_step": round(1e6 * cpu / steps, 2),
        "real_time_factor_best_chunk": round(chunk_s / best, 2),
        "real_time_factor_median_chunk": round(chunk_s / sorted(walls)[len(walls) // 2], 2),
    }


def bench(sim_seconds: float = 10.0) -> dict:
    """In-process steps/s and real-time factor at 1 kHz physics, without and with lidar."""
    from sitl_shim._bench_lidar import bench_lidar
    from sitl_shim.lidar import vlp16
    from sitl_shim.pairings import pairing
    from sitl_shim.sim import Simulation
    from sitl_shim.worlds import load_world

    result: dict = {"benchmark": "sitl_shim", "physics_rate_hz": 1000.0, "cores": 1}
    wall = load_world("wall")
    result["no_lidar"] = _time_sim(Simulation(wall, mavlink=False), sim_seconds)
    result["no_lidar_with_mavlink"] = _time_sim(Simulation(wall, mavlink=True), sim_seconds)
    # The default pairing, px4-v1.16 (PX4's position control and the px4-sih estimator); the
    # runs above fly Simulation's own defaults (the cascade on an exact estimate).
    result["no_lidar_px4_v1_16"] = _time_sim(
        Simulation(wall, mavlink=False, **pairing("px4-v1.16").simulation_kwargs()), sim_seconds
    )
    for name in ("cave-small", "pillars"):
        world = load_world(name, seed=0)
        result[f"lidar_10hz_{name.replace('-', '_')}"] = _time_sim(
            Simulation(world, lidar=vlp16(), mavlink=False), sim_seconds
        )
    result["targets"] = {"real_time_factor_no_lidar": 50.0, "real_time_factor_lidar": 20.0}
    # 200 scans = 100 m of passage at 5 m/s: the start of the passage alone is not typical.
    result["lidar"] = bench_lidar(scans=200, worlds=("cave",))
    return result


def _bench(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="sitl-shim bench")
    p.add_argument("--json", action="store_true", help="print JSON only")
    p.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per case")
    args = p.parse_args(argv)
    result = bench(args.seconds)
    if args.json:
        print(json.dumps(result))
    else:
        print(json.dumps(result, indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``sitl-shim [run flags] | world-info NAME | bench``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv and argv[0] == "world-info":
            return _world_info(argv[1:])
        if argv and argv[0] == "bench":
            return _bench(argv[1:])
        if argv and argv[0] == "run":
            argv = argv[1:]
        return _run(argv)
    except SystemExit as exc:  # argparse: --help (0) or a bad flag (2, message printed)
        return exc.code if isinstance(exc.code, int) else 2


def entry_point() -> None:
    sys.exit(main())


__all__ = ["bench", "entry_point", "main"]
