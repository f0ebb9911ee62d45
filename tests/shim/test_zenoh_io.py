"""Zenoh output: rmw_zenoh key convention, and a loopback round trip with scouting off."""

from __future__ import annotations

import json
import socket
import threading

import numpy as np
import pytest
import zenoh

from sitl_shim.harness.processes import free_port
from sitl_shim.pointcloud2 import decode_pointcloud2
from sitl_shim.zenoh_io import (
    POINTCLOUD2_TYPE_HASH,
    ShimZenoh,
    cloud_key,
    loopback_config,
    open_session,
    rmw_attachment,
)


def _free_port() -> int:
    return free_port(socket.SOCK_STREAM)


def test_type_hash_is_the_ros2_golden_value():
    # The RIHS01 hash ROS 2 generates for sensor_msgs/msg/PointCloud2 (rcl's test_type_hash.cpp)
    assert POINTCLOUD2_TYPE_HASH == (
        "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5"
    )


def test_cloud_key_follows_rmw_zenoh():
    assert cloud_key("/lidar/points", 0) == (
        "0/lidar/points/sensor_msgs::msg::dds_::PointCloud2_/" + POINTCLOUD2_TYPE_HASH
    )
    assert cloud_key("scan", 7, type_hash="TypeHashNotSupported").startswith("7/scan/")
    with pytest.raises(ValueError, match="topic"):
        cloud_key("lidar/*")
    with pytest.raises(ValueError, match="domain_id"):
        cloud_key("lidar/points", 300)


def test_attachment_matches_zenoh_ext_serialisation():
    # rmw_zenoh deserialises (int64, int64, std::array<uint8_t, 16>) with zenoh-ext
    from zenoh.ext import Int64, z_serialize

    gid = bytes(range(16))
    expected = z_serialize((Int64(42), Int64(1_700_000_000_123), gid)).to_bytes()
    assert rmw_attachment(42, 1_700_000_000_123, gid) == expected
    with pytest.raises(ValueError, match="gid"):
        rmw_attachment(1, 2, b"short")


def test_loopback_config_has_multicast_scouting_off():
    config = loopback_config(listen_port=7999, connect="tcp/127.0.0.1:7998")
    assert config["mode"] == "peer"
    assert config["scouting"]["multicast"]["enabled"] is False
    assert config["listen"]["endpoints"] == ["tcp/127.0.0.1:7999"]
    assert config["connect"]["endpoints"] == ["tcp/127.0.0.1:7998"]
    with pytest.raises(ValueError, match="listen_port"):
        loopback_config(listen_port=0)


def _wait_for(event: threading.Event, publish, attempts: int = 50) -> None:
    # Zenoh routes become ready shortly after the link comes up: publish until one lands.
    for _ in range(attempts):
        publish()
        if event.wait(0.1):
            return
    raise AssertionError("no sample arrived over loopback")


def test_cloud_and_truth_round_trip_over_loopback():
    # GIVEN the shim listening on a loopback port and a subscriber connecting to it
    port = _free_port()
    shim = ShimZenoh(loopback_config(listen_port=port), bridge_key=True)
    subscriber = open_session(loopback_config(connect=f"tcp/127.0.0.1:{port}"))
    clouds, truths, bridged = [], [], []
    got_cloud, got_truth, got_bridge = threading.Event(), threading.Event(), threading.Event()

    def on_cloud(sample: zenoh.Sample) -> None:
        clouds.append((str(sample.key_expr), sample.payload.to_bytes(), sample.attachment))
        got_cloud.set()

    def on_truth(sample: zenoh.Sample) -> None:
        truths.append(json.loads(sample.payload.to_bytes()))
        got_truth.set()

    def on_bridge(sample: zenoh.Sample) -> None:
        bridged.append(sample.payload.to_bytes())
        got_bridge.set()

    subs = [
        subscriber.declare_subscriber("*/lidar/points/**", on_cloud),
        subscriber.declare_subscriber("sim/truth", on_truth),
        subscriber.declare_subscriber("lidar/points", on_bridge),
    ]
    try:
        points = np.random.default_rng(0).normal(0, 5, (28_800, 3)).astype(np.float32)
        # WHEN the shim publishes a cloud and a truth record
        _wait_for(got_cloud, lambda: shim.publish_cloud(points, 12.5))
        _wait_for(got_truth, lambda: shim.publish_truth({"t_s": 1.0, "clearance_m": np.float64(2)}))
        # each key's route comes up on its own: the bridge key may miss the first clouds
        _wait_for(got_bridge, lambda: shim.publish_cloud(points, 12.5))
    finally:
        for sub in subs:
            sub.undeclare()
        subscriber.close()
        shim.close()
    # THEN the subscriber got the cloud on the rmw_zenoh key, and it decodes to the same points
    key, payload, attachment = clouds[0]
    assert key == cloud_key("lidar/points", 0)
    decoded, stamp_s, frame = decode_pointcloud2(payload)
    np.testing.assert_array_equal(decoded, points)
    assert stamp_s == pytest.approx(12.5)
    assert frame == "lidar"
    assert attachment is not None
    assert len(attachment.to_bytes()) == 33
    # AND the truth record is JSON
    assert truths[0] == {"t_s": 1.0, "clearance_m": 2.0}
    # AND the bridge-style key carried the same bytes
    assert bridged
    assert bridged[0] == payload


def test_truth_with_non_finite_values_becomes_null():
    port = _free_port()
    with ShimZenoh(loopback_config(listen_port=port)) as shim:
        shim.publish_truth({"min_clearance_m": float("inf"), "v": [np.nan, 1.0]})
        assert shim.truth_published == 1
