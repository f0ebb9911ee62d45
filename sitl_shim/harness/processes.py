"""The harness's child processes (shim, daemon, planner or explorer): ports, command lines,
start and stop.

One place for what the demo, the benchmarks, the PX4 failure measurement and the end-to-end
tests all do: pick free loopback ports, start ``sitl-shim``, ``backstop run`` and the MAVSDK
planner as a user would (each in its own session, output to a log file), and stop them without
leaving any process behind.

Harness code: it imports neither ``companion`` nor the shim's internals; the children are
started as ``python -m sitl_shim`` / ``python -m companion.cli run`` (the ``sitl-shim`` and
``backstop`` console scripts' own entry points) with this checkout first on ``PYTHONPATH``.
"""

from __future__ import annotations

import contextlib
import os
import random
import signal
import socket
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
EXAMPLE_CONFIG = REPO_ROOT / "deploy" / "backstop.toml"


def _ephemeral_range() -> tuple[int, int]:
    """The kernel's range for automatically assigned ports (Linux; its default elsewhere)."""
    try:
        low, high = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()
        return int(low), int(high)
    except (OSError, ValueError):
        return 32768, 60999


def free_ports(count: int, kind: int = socket.SOCK_DGRAM) -> list[int]:
    """``count`` distinct loopback ports that are free now (UDP by default;
    ``socket.SOCK_STREAM`` for TCP).

    Drawn below the kernel's ephemeral range: a port handed out by ``bind(0)`` is in that
    range, so any socket that sends before binding (a MAVSDK server, a Zenoh session, a
    pymavlink ``udpout`` of an earlier test still closing) can take it between our choice and
    the child's bind, which is how a CI run once failed with "address in use". Every probe
    socket stays open until all ``count`` are chosen, so the ports are distinct.
    """
    low, _ = _ephemeral_range()
    candidates = list(range(20000, low)) if low > 21024 else []
    random.shuffle(candidates)
    held: list[socket.socket] = []
    try:
        for port in candidates:
            if len(held) == count:
                break
            s = socket.socket(socket.AF_INET, kind)
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                s.close()
                continue
            held.append(s)
        while len(held) < count:  # no room below the range: let the kernel choose
            s = socket.socket(socket.AF_INET, kind)
            s.bind(("127.0.0.1", 0))
            held.append(s)
        return [s.getsockname()[1] for s in held]
    finally:
        for s in held:
            s.close()


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A loopback port that is free now; see :func:`free_ports` for several at once."""
    return free_ports(1, kind)[0]


class Ports:
    """Free loopback ports: the shim's API link -> Backstop's autopilot port; Backstop serves
    planners on ``planner``; Zenoh: the shim listens on ``shim_zenoh``, Backstop on
    ``daemon_zenoh`` (peers do not relay, so an observer connects to both)."""

    def __init__(self) -> None:
        self.autopilot, self.shim_bind, self.planner = free_ports(3)
        self.shim_zenoh, self.daemon_zenoh = free_ports(2, socket.SOCK_STREAM)


def child_env() -> dict:
    """The environment of a child: this checkout first on the path, unbuffered output (a log
    read while the child runs, or after a SIGKILL, must hold what it printed)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def start_process(args: list[str], log_path: Path, stdout=None) -> subprocess.Popen:
    """Start ``python ARGS`` in a session of its own, stderr (and stdout unless ``stdout`` is
    given, e.g. ``subprocess.PIPE``) to ``log_path``; :func:`stop_process_group` closes the log.

    A session of its own: a terminal's Ctrl-C reaches only the harness, which stops the
    children in order, and the whole group (the daemon's cloud worker too) can be signalled.
    """
    log = open(log_path, "w")  # noqa: SIM115 - closed by stop_process_group()
    proc = subprocess.Popen(
        [sys.executable, *args],
        cwd=REPO_ROOT,
        stdout=log if stdout is None else stdout,
        stderr=log,
        env=child_env(),
        start_new_session=True,
        text=True,
    )
    proc.log_file = log
    return proc


def shim_args(
    ports: Ports, world: str, pairing: str, summary_path: Path, extra: Iterable[str] = ()
) -> list[str]:
    """``sitl-shim`` on ``world`` with ``pairing``, its API link towards Backstop's autopilot
    port, Zenoh listening for Backstop, no GCS link, the ground-truth summary at exit."""
    return [
        "-m", "sitl_shim", "--world", world, "--pairing", pairing,
        "--api-port", str(ports.autopilot), "--api-bind-port", str(ports.shim_bind),
        "--no-gcs", "--zenoh-listen", f"tcp/127.0.0.1:{ports.shim_zenoh}",
        "--summary", str(summary_path), *extra,
    ]  # fmt: skip


def daemon_args(ports: Ports, config: Path, extra_sets: Iterable[str] = ()) -> list[str]:
    """``backstop run --config CONFIG`` with only the ports changed by ``--set`` (then
    ``extra_sets``, each ``section.key=value``)."""
    sets = [
        f'autopilot.url="udpin:127.0.0.1:{ports.autopilot}"',
        f'planner.endpoints=["udpin:127.0.0.1:{ports.planner}"]',
        f'zenoh.connect=["tcp/127.0.0.1:{ports.shim_zenoh}"]',
        f'zenoh.listen=["tcp/127.0.0.1:{ports.daemon_zenoh}"]',
        *extra_sets,
    ]
    out = ["-m", "companion.cli", "run", "--config", str(config)]
    for s in sets:
        out += ["--set", s]
    return out


def replay_dump_args(logs: Iterable[Path]) -> list[str]:
    """``backstop replay --dump LOG...``: every record of the decision logs ``logs`` (in the
    order given) as one JSON line on stdout."""
    return ["-m", "companion.cli", "replay", "--dump", *(str(p) for p in logs)]


def planner_args(
    ports: Ports,
    *,
    speed_mps: float,
    heading_deg: float,
    toward_s: float,
    away_speed_mps: float,
    away_s: float,
) -> list[str]:
    """The stock MAVSDK planner through Backstop's planner port: take off, ``speed_mps`` along
    ``heading_deg`` for ``toward_s``, then ``away_speed_mps`` the opposite way, then land."""
    return [
        "-m", "sitl_shim.harness.planner", "--url", f"udpout://127.0.0.1:{ports.planner}",
        "--speed", f"{speed_mps:g}", "--heading-deg", f"{heading_deg:g}",
        "--toward-s", f"{toward_s:.1f}", "--away-speed", f"{away_speed_mps:g}",
        "--away-s", f"{away_s:.1f}",
    ]  # fmt: skip


def explorer_args(
    ports: Ports,
    *,
    box_ned: tuple[float, float, float, float],
    seconds: float,
    altitude_m: float = 1.5,
) -> list[str]:
    """The frontier explorer as a planner process (``sitl_shim.harness.explorer``) through
    Backstop's planner port, its clouds from the shim's Zenoh: take off to ``altitude_m``,
    explore the local-NED box ``box_ned`` (N0, E0, N1, E1) for up to ``seconds``, land."""
    return [
        "-m", "sitl_shim.harness.explorer", "--url", f"udpout://127.0.0.1:{ports.planner}",
        "--zenoh", f"tcp/127.0.0.1:{ports.shim_zenoh}",
        "--box", ",".join(f"{v:g}" for v in box_ned),
        "--seconds", f"{seconds:.1f}", "--altitude", f"{altitude_m:g}",
    ]  # fmt: skip


def stop_process_group(
    proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout_s: float = 10.0
) -> int | None:
    """Send ``sig`` to the process group of ``proc`` (started with ``start_new_session=True``),
    wait up to ``timeout_s``, then SIGKILL the group; close its log file; return the exit code.

    The group, not the process: the daemon has a cloud worker process and the planner may have
    a MAVSDK helper, and a test must not leave either running.
    """
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)
    # The group may hold grandchildren (the daemon's cloud worker): none may outlive it.
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    for stream in (getattr(proc, "log_file", None), proc.stdout):
        if stream is not None and not stream.closed:
            stream.close()
    return proc.returncode
