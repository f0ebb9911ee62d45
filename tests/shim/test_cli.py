"""The ``sitl-shim`` command: world-info, bad flags, a real-time run over UDP, Zenoh truth."""

from __future__ import annotations

import json
import signal
import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_shim.cli import main
from sitl_shim.pairings import DEFAULT_PAIRING
from tests.shim._shim_helpers import (
    free_tcp_port,
    free_udp_ports,
    start_shim,
    stop_shim,
)

m = mavlink


def test_world_info_prints_the_world_as_json(capsys):
    assert main(["world-info", "wall"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["name"] == "wall"
    assert info["triangle_count"] > 0


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--speed-factor", "0"], "speed-factor"),
        (["--drop-stream", "NOPE"], "NOPE"),
        (["--world", "no-such-world"], "no-such-world"),
        (["--disturbance", "bogus:1"], "bogus"),
        (["--estimator-noise=-1,0"], "POS,VEL"),
        (["--param", "MPC_XY_VEL_MAX=999"], "MPC_XY_VEL_MAX"),
        (["--pairing", "px4-v1.16", "--param", "MPC_XY_VEL_I_ACC=99"], "[0.0, 60.0]"),
        (["--pairing", "px4-v1.16", "--param", "NO_SUCH_PARAM=1"], "NO_SUCH_PARAM"),
        (["--pairing", "paper", "--param", "MPC_XY_VEL_P_ACC=1.8"], "MPC_XY_VEL_P_ACC"),
        (["--estimator=-0.1,0.2,1"], ">= 0"),
        (["--estimator", "0.1,0.2,0"], "correlation time"),
        (["--estimator", "kalman"], "px4-sih"),
        (["--estimator", "px4-sih", "--estimator-noise", "1,1"], "not both"),
        (["--pairing", "px4-v2"], "px4-v1.16"),
        (["world-info", "no-such-world"], "no-such-world"),
    ],
)
def test_bad_flags_fail_at_start_with_a_message_naming_them(argv, needle, capsys):
    assert main([*argv, "--no-zenoh"] if argv[0] != "world-info" else argv) == 2
    assert needle in capsys.readouterr().err


class _UdpPeer:
    """A pymavlink peer on a UDP port, collecting what the shim sends (like MAVSDK udpin)."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.1)
        self.parser = m.MAVLink(None)
        self.parser.robust_parsing = True
        self.mav = m.MAVLink(None, srcSystem=255, srcComponent=190)
        self.messages: list = []
        self.shim_address = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                data, address = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            self.shim_address = address
            self.messages.extend(self.parser.parse_buffer(data) or [])

    def send(self, msg) -> None:
        data = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sock.sendto(data, self.shim_address)

    def kinds(self) -> set[str]:
        return {msg.get_type() for msg in list(self.messages)}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()


def test_realtime_run_speaks_mavlink_on_px4_ports_and_writes_a_summary(tmp_path):
    # GIVEN the shim run in process for 4 simulated seconds at 2x, ODOMETRY dropped by fault
    api_port, api_bind, gcs_port, gcs_bind = free_udp_ports(4)
    peer = _UdpPeer(api_port)
    gcs = _UdpPeer(gcs_port)
    summary_path = tmp_path / "summary.json"
    argv = [
        "--world", "wall", "--lidar", "none", "--no-zenoh", "--speed-factor", "2",
        "--duration", "4", "--drop-stream", "ODOMETRY", "--summary", str(summary_path),
        "--api-port", str(api_port), "--api-bind-port", str(api_bind),
        "--gcs-port", str(gcs_port), "--gcs-bind-port", str(gcs_bind),
        "--param", "MIS_TAKEOFF_ALT=3.0",
    ]  # fmt: skip

    def client():
        # WHEN a peer on the API port hears the shim and asks for a parameter
        deadline = time.monotonic() + 5.0
        while peer.shim_address is None and time.monotonic() < deadline:
            time.sleep(0.02)
        if peer.shim_address is not None:
            peer.send(m.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1))

    thread = threading.Thread(target=client, daemon=True)
    thread.start()
    try:
        assert main(argv) == 0
    finally:
        thread.join(timeout=5)
        peer.close()
        gcs.close()
    # THEN the API link sends from its bound port (PX4: -u 14580 -o 14540) and answers the peer
    assert peer.shim_address == ("127.0.0.1", api_bind)
    assert gcs.shim_address == ("127.0.0.1", gcs_bind)
    values = [msg for msg in peer.messages if msg.get_type() == "PARAM_VALUE"]
    assert values
    assert values[0].param_value == pytest.approx(3.0)
    # and the dropped stream is missing while the others flow, on both links
    assert "ODOMETRY" not in peer.kinds()
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "SYS_STATUS"} <= peer.kinds()
    assert "HEARTBEAT" in gcs.kinds()
    summary = json.loads(summary_path.read_text())
    for key in (
        "duration_s",
        "min_clearance_m",
        "collisions",
        "distance_m",
        "mean_speed_mps",
        "violations",
        "speed_retention",
    ):
        assert key in summary
    assert summary["sim_time_s"] == pytest.approx(4.0, abs=0.01)
    assert summary["pairing"] == DEFAULT_PAIRING == "px4-v1.16"  # no --pairing given
    assert summary["links"][0]["dropped_out"] > 0


@pytest.mark.e2e
def test_process_publishes_truth_and_lidar_over_zenoh_and_stops_on_sigint(tmp_path):
    import zenoh

    from sitl_shim.zenoh_io import TRUTH_KEY, cloud_key, loopback_config

    # GIVEN the shim process listening for Zenoh on a free loopback port
    zenoh_port = free_tcp_port()
    api_port, api_bind = free_udp_ports(2)
    summary_path = tmp_path / "summary.json"
    proc = start_shim(
        [
            "--world", "wall", "--lidar", "vlp16", "--no-gcs",
            "--api-port", str(api_port), "--api-bind-port", str(api_bind),
            "--zenoh-listen", f"tcp/127.0.0.1:{zenoh_port}", "--summary", str(summary_path),
        ],
        tmp_path / "shim.log",
    )  # fmt: skip
    truths: list[dict] = []
    clouds: list[bytes] = []
    session = None
    try:
        # The shim prints its start line once its Zenoh session listens.
        log_path = tmp_path / "shim.log"
        deadline = time.monotonic() + 40.0
        while "Zenoh on" not in log_path.read_text() and time.monotonic() < deadline:
            assert proc.poll() is None, log_path.read_text()
            time.sleep(0.1)
        config = loopback_config(connect=f"tcp/127.0.0.1:{zenoh_port}")
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(config)))
        session.declare_subscriber(TRUTH_KEY, lambda s: truths.append(json.loads(bytes(s.payload))))
        session.declare_subscriber(cloud_key(), lambda s: clouds.append(bytes(s.payload)))
        # WHEN we listen until 20 truth records and a cloud have arrived
        deadline = time.monotonic() + 30.0
        while (len(truths) < 20 or not clouds) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        if session is not None:
            session.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        code = stop_shim(proc, timeout_s=15.0)
    # THEN truth comes at >= 10 Hz of simulated time with the true pose and clearance
    stamps = [t["t_s"] for t in truths]
    assert len(stamps) >= 20
    assert max(b - a for a, b in zip(stamps, stamps[1:], strict=False)) <= 0.1 + 1e-6
    record = truths[-1]
    assert len(record["position_ned"]) == 3
    assert "clearance_m" in record
    assert clouds
    # and SIGINT ended the process cleanly with its summary written
    assert code == 0, (tmp_path / "shim.log").read_text()
    assert "min_clearance_m" in json.loads(summary_path.read_text())
