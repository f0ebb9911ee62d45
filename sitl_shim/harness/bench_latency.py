"""Benchmark of Backstop's setpoint path over loopback (issue 4, DESIGN §6 "latency").

For each setpoint rate R (``--rates``) it starts real processes on free loopback ports:

- ``sitl-shim`` (world ``wall``, lidar on, paper gains) whose autopilot link points at a
  :class:`SetpointRelay` run in this process (a thread), which forwards both ways to
- ``backstop run --set planner.setpoint_rate_hz=R`` (paper preset: the same airframe model
  as the shim's), and
- a MAVSDK planner (a child of this module, ``--_planner``): take-off, offboard, then
  ``set_velocity_ned`` every 1/R s for ``--seconds`` (1 m/s north: after ~8 s the filter
  holds the vehicle in front of the wall, so most steps solve a real intervention).

It reads the daemon's own figures from its ``backstop/status`` JSON (``latency_ms``: planner
setpoint arrival -> filtered setpoint sent, over the last 1000 setpoints; ``step_ms``;
``counters.daemon.deadline_missed``) and measures the setpoint stream independently on the
autopilot side: the relay timestamps every SET_POSITION_TARGET_LOCAL_NED that Backstop sends
towards PX4 (the kernel's receive time, ``SO_TIMESTAMPNS``: on loopback that is when Backstop
sent it, without the relay thread's own wake-up delay) and reports the largest gap between
consecutive ones and the number of missed periods (a gap > 1.5 periods) over the streaming
window. A second relay in front of Backstop's planner port stamps each planner setpoint
the same way: ``end_to_end_ms`` is planner setpoint in -> Backstop's setpoint out as seen
from outside (matched by a marked north speed, so only steps where the filter passed the
command unchanged; it includes that relay's forwarding hop, so it is an upper bound on the
daemon's part and, unlike ``latency_ms``, includes time a datagram waits in the socket).

Also in each row: ``missed_periods_daemon``, the daemon's own count of late setpoints over
the window (``counters.daemon.late_periods``, stamped by the daemon after each send, so a
thread preempted just after sending counts a gap the kernel stamps do not show: an upper
bound); ``cloud_age_ms``, the age of the indexed cloud over the window's status documents
(the price of a lower-priority cloud worker); ``steal_ms``, CPU time the host of a virtual
machine took from it during the run (such stalls are outside the daemon's control).
``--daemon-set section.key=value`` passes more overrides to the daemon, e.g.
``service.realtime_priority=10``.

    python -m sitl_shim.harness.bench_latency --json --seconds 60 --rates 50,250

Targets (issue 4): latency p50 <= 1 ms, p99 <= 3 ms, no setpoint period missed over 60 s.
Harness code: it starts ``companion`` as a process and never imports it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import platform
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Iterable
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from sitl_shim.harness.processes import free_ports, start_process, stop_process_group

MISSED_FACTOR = 1.5
SPEED_MARK_MPS = 1e-3
READY_TIMEOUT_S = 60.0
#: the state streams the daemon needs (DESIGN §4): ODOMETRY, ATTITUDE, LOCAL_POSITION_NED
STATE_MSG_IDS = frozenset(
    {
        mavlink.MAVLINK_MSG_ID_ODOMETRY,
        mavlink.MAVLINK_MSG_ID_ATTITUDE,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    }
)
#: Linux SO_TIMESTAMPNS (= SCM_TIMESTAMPNS; not exported by Python's socket module)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_CMSG_BYTES = socket.CMSG_SPACE(16)
PAPER_PAIR = '[filter]\nmodel_preset = "paper"\nhard_margin_m = 0.2\nlink_latency_s = 0.04\n'


# ------------------------------------------------------------------------------ relay


def _frames(data: bytes) -> list[tuple[int, bytes]]:
    """(message id, frame bytes) of each MAVLink 1/2 frame in a datagram (no CRC check:
    the receiver checks; an unparsable tail is returned as one frame with id -1)."""
    out = []
    i = 0
    while i < len(data):
        magic = data[i]
        if magic == 0xFD and i + 10 <= len(data):
            n = data[i + 1]
            signed = data[i + 2] & 0x01
            end = i + 10 + n + 2 + (13 if signed else 0)
            msg_id = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
        elif magic == 0xFE and i + 6 <= len(data):
            n = data[i + 1]
            end = i + 6 + n + 2
            msg_id = data[i + 5]
        else:
            return [*out, (-1, data[i:])]
        out.append((msg_id, data[i:end]))
        i = end
    return out


class SetpointRelay:
    """A UDP relay between the shim's autopilot link and Backstop's autopilot port.

    The shim sends to ``shim_port`` (give it ``--api-port shim_port``); the relay forwards
    from a socket of its own to ``127.0.0.1:daemon_port`` (Backstop's ``udpin``) and sends
    Backstop's answers back to wherever the shim's datagrams came from. Every
    SET_POSITION_TARGET_LOCAL_NED from Backstop is recorded as (monotonic s, vn, ve, vd);
    every STATUSTEXT text too (``record_from_peer``: the peer's setpoints instead, e.g. a
    planner's in front of Backstop's planner port). Times are kernel receive stamps.
    ``drop_state = True`` stops forwarding the state streams
    (:data:`STATE_MSG_IDS`) to Backstop, as if PX4 stopped sending them.
    ``override_velocity_ned = (vn, ve, vd)`` replaces every setpoint Backstop sends with that
    velocity (yaw rate kept) before it reaches the shim, as if PX4 flew a stale setpoint:
    the vehicle goes where Backstop did not send it (the recorded setpoints stay Backstop's).
    """

    def __init__(self, daemon_port: int, record_from_peer: bool = False) -> None:
        self.record_from_peer = record_from_peer
        self.daemon_addr = ("127.0.0.1", int(daemon_port))
        self._shim_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._shim_sock.bind(("127.0.0.1", 0))
        self.shim_port = self._shim_sock.getsockname()[1]
        self._daemon_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._daemon_sock.bind(("127.0.0.1", 0))
        for sock in (self._shim_sock, self._daemon_sock):
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self._realtime_minus_monotonic_s = time.time() - time.monotonic()
        self.unstamped = 0
        self._shim_addr: tuple[str, int] | None = None
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.drop_state = False
        self.dropped_state = 0
        self.override_velocity_ned: tuple[float, float, float] | None = None
        self._encoder = mavlink.MAVLink(None)
        self.setpoints: list[tuple[float, float, float, float]] = []
        self.statustexts: list[tuple[float, str]] = []
        self._thread = threading.Thread(target=self._run, name="setpoint-relay", daemon=True)

    def start(self) -> SetpointRelay:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._shim_sock.close()
        self._daemon_sock.close()

    def __enter__(self) -> SetpointRelay:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _run(self) -> None:
        socks = [self._shim_sock, self._daemon_sock]
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select(socks, [], [], 0.1)
            except (OSError, ValueError):
                return
            for s in ready:
                try:
                    data, ancillary, _flags, addr = s.recvmsg(65535, _CMSG_BYTES)
                except OSError:
                    continue
                if s is self._shim_sock:
                    self._shim_addr = addr
                    self._to_daemon(data)
                    if self.record_from_peer:
                        self._record(data, self._kernel_stamp(ancillary))
                elif self._shim_addr is not None:
                    with contextlib.suppress(OSError):
                        self._shim_sock.sendto(self._overridden(data), self._shim_addr)
                    if not self.record_from_peer:
                        self._record(data, self._kernel_stamp(ancillary))

    def _kernel_stamp(self, ancillary) -> float:
        """The datagram's kernel receive time on the monotonic clock (loopback: its send
        time), so the relay thread's own wake-up delay is not in the gaps."""
        for level, kind, payload in ancillary:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= 16:
                sec, nsec = struct.unpack("qq", payload[:16])
                return sec + nsec * 1e-9 - self._realtime_minus_monotonic_s
        self.unstamped += 1
        return time.monotonic()

    def _to_daemon(self, data: bytes) -> None:
        if self.drop_state:
            kept = [f for msg_id, f in _frames(data) if msg_id not in STATE_MSG_IDS]
            self.dropped_state += len(_frames(data)) - len(kept)
            data = b"".join(kept)
            if not data:
                return
        with contextlib.suppress(OSError):
            self._daemon_sock.sendto(data, self.daemon_addr)

    def _overridden(self, data: bytes) -> bytes:
        """data with each SET_POSITION_TARGET_LOCAL_NED replaced by a velocity setpoint of
        ``override_velocity_ned`` (unchanged while that is None)."""
        v = self.override_velocity_ned
        if v is None:
            return data
        out = []
        for msg_id, frame in _frames(data):
            if msg_id == mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
                m = mavlink.MAVLink(None).parse_char(frame)
                if m is not None:
                    # velocity and yaw rate used; position, acceleration and yaw ignored
                    mask = 0b0000_0101_1100_0111
                    frame = self._encoder.set_position_target_local_ned_encode(
                        m.time_boot_ms, m.target_system, m.target_component,
                        m.coordinate_frame, mask, 0.0, 0.0, 0.0, v[0], v[1], v[2],
                        0.0, 0.0, 0.0, 0.0, m.yaw_rate,
                    ).pack(self._encoder)  # fmt: skip
            out.append(frame)
        return b"".join(out)

    def _record(self, data: bytes, t: float) -> None:
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception:  # a bad frame is the shim's business, not the benchmark's
            return
        with self._lock:
            for m in msgs:
                kind = m.get_type()
                if kind == "SET_POSITION_TARGET_LOCAL_NED":
                    self.setpoints.append((t, float(m.vx), float(m.vy), float(m.vz)))
                elif kind == "STATUSTEXT":
                    self.statustexts.append((t, str(m.text)))

    def setpoints_between(self, t0: float, t1: float) -> list[tuple[float, float, float, float]]:
        with self._lock:
            return [s for s in self.setpoints if t0 <= s[0] <= t1]

    def latest_setpoint(self) -> tuple[float, float, float, float] | None:
        with self._lock:
            return self.setpoints[-1] if self.setpoints else None

    def texts_since(self, t0: float) -> list[str]:
        with self._lock:
            return [text for t, text in self.statustexts if t >= t0]


def gap_stats(times_s: Iterable[float], period_s: float) -> dict:
    """Largest gap between consecutive times (ms) and the gaps > 1.5 periods."""
    ts = sorted(times_s)
    gaps = [b - a for a, b in zip(ts, ts[1:], strict=False)]
    return {
        "count": len(ts),
        "max_gap_ms": round(max(gaps) * 1e3, 3) if gaps else None,
        "missed_periods": sum(1 for g in gaps if g > MISSED_FACTOR * period_s),
        "largest_gaps_ms": [round(g * 1e3, 2) for g in sorted(gaps)[-5:][::-1]],
    }


def end_to_end_ms(planner_sps, daemon_sps, max_s: float = 0.1) -> dict:
    """Planner setpoint in -> Backstop's setpoint out, matched by the marked north speed.

    Each planner setpoint carries a distinct north speed (see ``_stream_planner``); its
    match is the first setpoint Backstop sent after it with the same value (float32), which
    exists whenever the filter passed the command unchanged; other steps are not matched.
    """
    out_t = [sp[0] for sp in daemon_sps]
    lat = []
    j0 = 0
    for t_in, vn_in, _ve, _vd in planner_sps:
        while j0 < len(out_t) and out_t[j0] < t_in:
            j0 += 1
        j = j0
        while j < len(out_t) and out_t[j] - t_in <= max_s:
            if abs(daemon_sps[j][1] - vn_in) < 2e-6:
                lat.append(out_t[j] - t_in)
                break
            j += 1
    if not lat:
        return {"matched": 0, "p50": None, "p99": None, "max": None}
    lat.sort()

    def pct(q: float) -> float:
        return round(lat[min(len(lat) - 1, int(q * len(lat)))] * 1e3, 3)

    return {"matched": len(lat), "p50": pct(0.5), "p99": pct(0.99), "max": pct(1.0)}


# -------------------------------------------------------------------------- processes


def stop_process(proc: subprocess.Popen, timeout_s: float = 10.0) -> int | None:
    """SIGTERM the process group, wait, then SIGKILL."""
    return stop_process_group(proc, signal.SIGTERM, timeout_s)


class StatusReader:
    """A Zenoh session that keeps ``backstop/status`` documents (with receive times): all of
    them, or the last ``keep`` (a long run)."""

    def __init__(self, endpoints: list[str], keep: int | None = None) -> None:
        import zenoh

        cfg = {
            "mode": "peer",
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "connect": {"endpoints": endpoints},
        }
        self._session = zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
        self._lock = threading.Lock()
        self.docs: deque[dict] = deque(maxlen=keep)
        self._sub = self._session.declare_subscriber("backstop/status", self._on)

    def _on(self, sample) -> None:
        doc = json.loads(sample.payload.to_bytes())
        doc["_rx"] = time.monotonic()
        with self._lock:
            self.docs.append(doc)

    def latest(self) -> dict | None:
        with self._lock:
            return self.docs[-1] if self.docs else None

    def wait(self, predicate, timeout_s: float) -> dict | None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            d = self.latest()
            if d is not None and predicate(d):
                return d
            time.sleep(0.05)
        return None

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()
        self._session.close()


# ----------------------------------------------------------------------------- planner


async def _stream_planner(url: str, rate_hz: float, seconds: float, speed_mps: float) -> None:
    from mavsdk.asyncio.plugins.offboard import VelocityNedYaw

    from sitl_shim.harness.planner import Planner

    def emit(event: str, **kw) -> None:
        print(json.dumps({"event": event, "t": time.monotonic(), **kw}), flush=True)

    async with Planner(url, log=lambda s: None) as p:
        await p.take_off()
        await p.start_offboard()
        period_s = 1.0 / rate_hz
        sent = 0
        t0 = time.monotonic()
        emit("streaming")
        next_t = t0
        while next_t < t0 + seconds:
            # a distinct north speed per setpoint (cycle of 100) marks it for end_to_end_ms
            marked_mps = speed_mps + SPEED_MARK_MPS * (sent % 100)
            await p.offboard.set_velocity_ned(VelocityNedYaw(marked_mps, 0.0, 0.0, 0.0))
            sent += 1
            next_t += period_s
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
        emit("done", sent=sent)
        await p.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))


def _planner_main(url: str, rate_hz: float, seconds: float, speed_mps: float) -> int:
    try:
        flight = _stream_planner(url, rate_hz, seconds, speed_mps)
        asyncio.run(asyncio.wait_for(flight, seconds + 90.0))
    except Exception as exc:
        print(json.dumps({"event": "failed", "error": repr(exc)}), flush=True)
        return 1
    return 0


# ------------------------------------------------------------------------------- bench


def _read_events(proc: subprocess.Popen, events: dict) -> None:
    for line in proc.stdout:
        with contextlib.suppress(ValueError):
            doc = json.loads(line)
            events[doc.get("event")] = doc


def bench_rate(
    rate_hz: float,
    seconds: float,
    tmp: Path,
    speed_mps: float = 1.0,
    daemon_set: Iterable[str] = (),
) -> dict:
    """One run at ``rate_hz``; returns the row of the JSON report. ``daemon_set``: more
    ``section.key=value`` overrides for ``backstop run`` (e.g. service.realtime_priority=10)."""
    autopilot, planner_port, shim_bind = free_ports(3)
    shim_zenoh, daemon_zenoh = free_ports(2, socket.SOCK_STREAM)
    cfg = tmp / f"backstop_{rate_hz:g}.toml"
    cfg.write_text(
        f"""
[autopilot]
url = "udpin:127.0.0.1:{autopilot}"
[planner]
endpoints = ["udpin:127.0.0.1:{planner_port}"]
[zenoh]
connect = ["tcp/127.0.0.1:{shim_zenoh}"]
listen = ["tcp/127.0.0.1:{daemon_zenoh}"]
multicast_scouting = false
{PAPER_PAIR}
"""
    )
    procs: list[subprocess.Popen] = []
    relay = SetpointRelay(autopilot).start()
    planner_relay = SetpointRelay(planner_port, record_from_peer=True).start()
    reader = None
    try:
        procs.append(
            start_process(
                ["-m", "sitl_shim", "--world", "wall", "--gains", "paper",
                 "--api-port", str(relay.shim_port), "--api-bind-port", str(shim_bind),
                 "--no-gcs", "--zenoh-listen", f"tcp/127.0.0.1:{shim_zenoh}",
                 "--summary", str(tmp / f"summary_{rate_hz:g}.json"),
                 "--duration", str(seconds + 200)],
                tmp / f"shim_{rate_hz:g}.log",
            )
        )  # fmt: skip
        procs.append(
            start_process(
                ["-m", "companion.daemon.runtime", "--config", str(cfg),
                 "--set", f"planner.setpoint_rate_hz={rate_hz:g}",
                 *(a for kv in daemon_set for a in ("--set", kv))],
                tmp / f"daemon_{rate_hz:g}.log",
            )
        )  # fmt: skip
        time.sleep(0.5)
        reader = StatusReader([f"tcp/127.0.0.1:{shim_zenoh}", f"tcp/127.0.0.1:{daemon_zenoh}"])
        if reader.wait(lambda d: d.get("ready") and d.get("state_age_s") is not None,
                       READY_TIMEOUT_S) is None:  # fmt: skip
            raise RuntimeError(f"daemon not ready at {rate_hz:g} Hz; see {tmp}")
        planner = start_process(
            ["-m", "sitl_shim.harness.bench_latency", "--_planner",
             f"udpout://127.0.0.1:{planner_relay.shim_port}", str(rate_hz), str(seconds),
             str(speed_mps)],
            tmp / f"planner_{rate_hz:g}.log",
            stdout=subprocess.PIPE,
        )  # fmt: skip
        procs.append(planner)
        steal0_s = steal_s()
        events: dict = {}
        threading.Thread(target=_read_events, args=(planner, events), daemon=True).start()
        end = time.monotonic() + seconds + 90.0
        while "done" not in events and "failed" not in events and time.monotonic() < end:
            if planner.poll() is not None and "done" not in events:
                time.sleep(0.2)
                break
            time.sleep(0.1)
        if "done" not in events:
            raise RuntimeError(f"planner did not finish at {rate_hz:g} Hz: {events}; see {tmp}")
        steal1_s = steal_s()
        # the window's last status (published >= 10 Hz, includes the last setpoints)
        t0, t1 = events["streaming"]["t"], events["done"]["t"]
        reader.wait(lambda d: d["_rx"] > t1 + 0.15, 5.0)
        window = [d for d in reader.docs if t0 <= d["_rx"] <= t1]
        if not window:
            raise RuntimeError(f"no status during the run at {rate_hz:g} Hz; see {tmp}")
        status = window[-1]  # the last one before the planner's final zero setpoint
        period_s = 1.0 / rate_hz
        out_sps = relay.setpoints_between(t0, t1 + 0.1)
        gaps = gap_stats((s[0] for s in out_sps if s[0] <= t1), period_s)
        e2e = end_to_end_ms(planner_relay.setpoints_between(t0, t1), out_sps)
        start_doc = window[0]
        dc, sc = status["counters"]["daemon"], start_doc["counters"]["daemon"]
        p99s = [d["latency_ms"]["p99"] for d in window if d["latency_ms"]["p99"] is not None]
        ages = sorted(d["cloud_age_s"] for d in window if d["cloud_age_s"] is not None)
        return {
            "rate_hz": rate_hz,
            "seconds": round(t1 - t0, 3),
            "latency_p50_ms": status["latency_ms"]["p50"],
            "latency_p99_ms": status["latency_ms"]["p99"],
            "latency_p99_worst_window_ms": max(p99s) if p99s else None,
            "end_to_end_ms": e2e,
            "setpoints_sent": status["setpoints_sent"],
            "setpoints_in_window_daemon": dc["setpoints_sent"] - sc["setpoints_sent"],
            "setpoints_in_window_relay": gaps["count"],
            "planner_setpoints": events["done"].get("sent"),
            "max_gap_ms": gaps["max_gap_ms"],
            "missed_periods": gaps["missed_periods"],
            "largest_gaps_ms": gaps["largest_gaps_ms"],
            "missed_periods_daemon": dc.get("late_periods", 0) - sc.get("late_periods", 0),
            "gaps_unstamped": relay.unstamped,
            "deadline_misses": dc["deadline_missed"],
            "realtime_refused": dc.get("realtime_refused", 0),
            "steal_ms": None if steal0_s is None else round((steal1_s - steal0_s) * 1e3, 1),
            "cloud_age_ms": _quantiles_ms(ages),
            "step_p50_ms": status["step_ms"]["p50"],
            "step_p99_ms": status["step_ms"]["p99"],
            "step_max_ms": status["step_ms"]["max"],
            "immediate_steps": dc["immediate_steps"],
            "interventions": dc["interventions"],
            "intervening_fraction": round(
                sum(1 for d in window if d["intervening"]) / len(window), 3
            ),
        }
    finally:
        if reader is not None:
            reader.close()
        for p in reversed(procs):
            stop_process(p)
        relay.close()
        planner_relay.close()


def steal_s() -> float | None:
    """CPU time stolen from this (virtual) machine by its host since boot, all CPUs, s."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _quantiles_ms(sorted_s: list[float]) -> dict:
    """p50 / p99 / max of sorted samples in seconds, as ms (None when empty)."""
    if not sorted_s:
        return {"p50": None, "p99": None, "max": None}

    def q(f: float) -> float:
        return round(sorted_s[min(len(sorted_s) - 1, int(f * len(sorted_s)))] * 1e3, 1)

    return {"p50": q(0.5), "p99": q(0.99), "max": q(1.0)}


def machine() -> dict:
    cpu = platform.processor()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return {
        "cpu": cpu,
        "cpus": os.cpu_count(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def add_daemon_set_option(parser: argparse.ArgumentParser) -> None:
    """``--daemon-set SECTION.KEY=VALUE`` (repeatable): overrides passed to ``backstop run``."""
    parser.add_argument(
        "--daemon-set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="one more configuration override for the daemon (repeatable)",
    )


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--_planner"]:
        url, rate, seconds, speed = argv[1:5]
        return _planner_main(url, float(rate), float(seconds), float(speed))
    ap = argparse.ArgumentParser(prog="bench_latency", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--seconds", type=float, default=60.0, help="streaming time per rate, s")
    ap.add_argument("--rates", default="50,250", help="comma-separated setpoint rates, Hz")
    add_daemon_set_option(ap)
    args = ap.parse_args(argv)
    rates = [float(r) for r in args.rates.split(",") if r.strip()]
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_latency_") as tmp:
        for r in rates:
            rows.append(bench_rate(r, args.seconds, Path(tmp), daemon_set=args.daemon_set))
            if not args.json:
                print(rows[-1], file=sys.stderr)
    out = {"rates": rows, "machine": machine()}
    print(json.dumps(out, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
