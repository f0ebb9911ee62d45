"""Daemon configuration: the key table, the example file, overrides and error messages."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import pytest

from companion import config as cfgmod
from companion.config import KEY_SPECS, ConfigError, load_config, load_config_text
from companion.core.filter_config import FIELD_SPECS, FilterConfig

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "backstop.toml"
KEY = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"


def test_section_dataclasses_mirror_the_key_table():
    # GIVEN the spec table and the frozen dataclasses WHEN compared field by field
    for section, specs in KEY_SPECS.items():
        cls = cfgmod._SECTION_CLASSES[section]
        names = [f.name for f in dataclasses.fields(cls)]
        # THEN they have the same keys in the same order and the same defaults
        assert names == list(specs), section
        instance = cls()
        for name, spec in specs.items():
            assert getattr(instance, name) == spec.default, f"{section}.{name}"
            assert spec.meaning
            assert spec.accepted()


def test_every_spec_default_is_accepted_by_its_own_validator():
    for section, specs in KEY_SPECS.items():
        for name, spec in specs.items():
            value = list(spec.default) if isinstance(spec.default, tuple) else spec.default
            assert cfgmod._validate_value(f"{section}.{name}", value, spec) is not None


def test_defaults_load():
    cfg = load_config(None)
    assert cfg.autopilot.source_component == 191
    assert cfg.planner.setpoint_rate_hz == 50.0
    assert cfg.filter.command_period_s == pytest.approx(0.02)
    assert cfg.step_deadline_s == pytest.approx(0.015)
    assert cfg.command_timeout_s == cfg.filter.command_timeout_s


def test_deploy_example_is_the_generated_one():
    # GIVEN the shipped example WHEN compared with what the key specs generate THEN they are
    # the same, so no default or range in deploy/ can drift from the code
    # (regenerate: python -m companion.config --example > deploy/backstop.toml)
    assert DEPLOY.read_text() == cfgmod.example_toml()


def test_deploy_example_loads_and_lists_every_key():
    # GIVEN the shipped example config WHEN loaded THEN it validates to the defaults
    cfg = load_config(DEPLOY)
    assert cfg.autopilot == cfgmod.AutopilotConfig()
    assert cfg.planner == cfgmod.PlannerConfig()
    text = DEPLOY.read_text()
    # AND every key appears (filter keys commented out at their defaults), with a comment
    for section, specs in KEY_SPECS.items():
        assert f"[{section}]" in text
        for name in specs:
            assert re.search(rf"^{name} = ", text, re.M), f"{section}.{name}"
    regenerate = "regenerate it: python -m companion.config --example > deploy/backstop.toml"
    for name in FIELD_SPECS:
        assert re.search(rf"^# {name} = ", text, re.M), f"filter.{name} missing; {regenerate}"
    assert "# model_preset = " in text


def test_example_toml_renders_a_loadable_file_with_every_key():
    text = cfgmod.example_toml()
    assert load_config_text(text, source="<defaults>") == load_config(None)
    for name in [*FIELD_SPECS, *(k for specs in KEY_SPECS.values() for k in specs)]:
        assert f"{name} = " in text


def test_overrides_are_parsed_as_toml_values_or_bare_strings():
    cfg = load_config(
        DEPLOY,
        [
            "planner.setpoint_rate_hz=100",
            "autopilot.url=udpin:0.0.0.0:14540",
            'planner.endpoints=["udpout:127.0.0.1:14541", "udpin:127.0.0.1:14560"]',
            "pilot.manual_control=true",
            "cloud.translation_m=[0.1, 0, -0.05]",
            "filter.hard_margin_m=0.3",
            "planner.allowed_system_ids=[245, 255]",
        ],
    )
    assert cfg.planner.setpoint_rate_hz == 100.0
    assert cfg.filter.command_period_s == pytest.approx(0.01)  # follows the setpoint rate
    assert cfg.autopilot.url == "udpin:0.0.0.0:14540"
    assert cfg.planner.endpoints == ("udpout:127.0.0.1:14541", "udpin:127.0.0.1:14560")
    assert cfg.pilot.manual_control is True
    assert cfg.cloud.translation_m == (0.1, 0.0, -0.05)
    assert cfg.filter.hard_margin_m == 0.3
    assert cfg.planner.allowed_system_ids == (245, 255)
    assert cfg.cloud.extrinsics().translation_m == (0.1, 0.0, -0.05)


@pytest.mark.parametrize(
    ("override", "must_name"),
    [
        ("planner.setpoint_rate_hz=300", ["planner.setpoint_rate_hz", "300", "[10, 250]"]),
        ("planner.setpoint_rate_hz=5", ["planner.setpoint_rate_hz", "5", "[10, 250]"]),
        ("autopilot.state_rate_hz=20", ["autopilot.state_rate_hz", "20", "[50, 1000]"]),
        ("autopilot.source_component=0", ["autopilot.source_component", "0", "[1, 255]"]),
        ("autopilot.baud=1.5", ["autopilot.baud", "1.5", "integer"]),
        ("autopilot.heartbeat_hz=nan", ["autopilot.heartbeat_hz", "nan"]),
        ("autopilot.url=http://x:1", ["autopilot.url", "http://x:1", "udpin"]),
        ("autopilot.url=udpin:127.0.0.1:70000", ["autopilot.url", "70000"]),
        ("zenoh.mode=server", ["zenoh.mode", "server", "'peer'"]),
        ("zenoh.status_hz=5", ["zenoh.status_hz", "5", "[10, 100]"]),
        ("zenoh.key_convention=dds", ["zenoh.key_convention", "dds", "rmw_zenoh"]),
        ('zenoh.cloud_topic="lidar/*"', ["zenoh.cloud_topic", "lidar/*"]),
        ("cloud.frame_convention=enu", ["cloud.frame_convention", "enu", "'flu'"]),
        ("cloud.translation_m=[0, 0]", ["cloud.translation_m", "3 numbers"]),
        ("cloud.roll_deg=270", ["cloud.roll_deg", "270", "[-180, 180]"]),
        ("pilot.manual_control=1", ["pilot.manual_control", "true or false"]),
        ("planner.allowed_system_ids=[0]", ["planner.allowed_system_ids", "0", "[1, 255]"]),
        ("planner.endpoints=['/dev/ttyUSB0']", ["planner.endpoints", "network"]),
        ("filter.hard_margin_m=9", ["filter.hard_margin_m", "9", "[0.0, 5.0]"]),
        ("filter.soft_margin_m=0.1", ["filter.soft_margin_m", "hard_margin_m"]),
        ("security.planner_signing_key=abc", ["security.planner_signing_key", "64 hex"]),
        ("service.realtime_priority=100", ["service.realtime_priority", "100", "[0, 99]"]),
        ("service.realtime_priority=-1", ["service.realtime_priority", "-1", "[0, 99]"]),
        ("service.realtime_priority=2.5", ["service.realtime_priority", "integer"]),
        ("service.cloud_worker_nice=20", ["service.cloud_worker_nice", "20", "[0, 19]"]),
        ("service.cloud_worker_nice=-5", ["service.cloud_worker_nice", "-5", "[0, 19]"]),
        ("autopilot.system_ids=[256]", ["autopilot.system_ids", "256", "[1, 255]"]),
        ("router.route_max_age_s=0.5", ["router.route_max_age_s", "0.5", "[1, 3600]"]),
        ("router.duplicate_window_s=-1", ["router.duplicate_window_s", "-1", "[0, 10]"]),
    ],
)
def test_bad_values_name_the_key_the_value_and_the_range(override, must_name):
    # GIVEN a bad override WHEN loading THEN ConfigError names what is needed to fix it
    with pytest.raises(ConfigError) as info:
        load_config(DEPLOY, [override])
    message = str(info.value)
    for fragment in must_name:
        assert fragment in message, (fragment, message)


def test_signing_key_is_never_echoed():
    bad = "g" * 64
    with pytest.raises(ConfigError) as info:
        load_config(None, [f"security.autopilot_signing_key={bad}"])
    assert bad not in str(info.value)


def test_unknown_sections_and_keys_are_rejected():
    with pytest.raises(ConfigError, match=r"unknown section\(s\) \[autopilott\]"):
        load_config_text("[autopilott]\nurl = 'udpin:127.0.0.1:1'\n")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) planner.rate_hz"):
        load_config(None, ["planner.rate_hz=50"])
    with pytest.raises(ConfigError, match=r"unknown key\(s\) filter.margin"):
        load_config(None, ["filter.margin=1"])
    with pytest.raises(ConfigError, match="section.key=value"):
        load_config(None, ["rate=50"])
    with pytest.raises(ConfigError, match="must be a table"):
        load_config_text("planner = 3\n")


def test_toml_syntax_errors_and_missing_files_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config_text("[planner\n")
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")


def test_command_period_follows_the_setpoint_rate_or_must_agree():
    cfg = load_config(None, ["planner.setpoint_rate_hz=250", "filter.command_period_s=0.004"])
    assert cfg.filter.command_period_s == pytest.approx(0.004)
    with pytest.raises(ConfigError, match="filter.command_period_s = 0.01 disagrees"):
        load_config(None, ["filter.command_period_s=0.01"])


def test_step_deadline_defaults_to_most_of_a_period_and_must_fit_in_one():
    assert load_config(None, ["planner.setpoint_rate_hz=250"]).step_deadline_s == pytest.approx(
        0.003
    )
    assert load_config(None, ["watchdog.step_deadline_ms=5"]).step_deadline_s == 0.005
    with pytest.raises(ConfigError, match=r"watchdog.step_deadline_ms = 25.0 .*\[0, 20\]"):
        load_config(None, ["watchdog.step_deadline_ms=25"])


def test_planner_endpoints_must_be_loopback_unless_allowed():
    with pytest.raises(ConfigError, match="not a loopback address"):
        load_config(None, ['planner.endpoints=["udpout:192.168.1.5:14541"]'])
    cfg = load_config(
        None,
        ['planner.endpoints=["udpout:192.168.1.5:14541"]', "planner.allow_non_loopback=true"],
    )
    assert cfg.planner.endpoints == ("udpout:192.168.1.5:14541",)
    assert load_config(None, ['planner.endpoints=["udpin:[::1]:14541"]'])


def test_zenoh_config_file_excludes_inline_session_keys():
    with pytest.raises(ConfigError, match="zenoh.config_file .* zenoh.mode"):
        load_config(None, ['zenoh.config_file="/etc/backstop/zenoh.json5"', "zenoh.mode=client"])
    cfg = load_config(None, ['zenoh.config_file="/etc/backstop/zenoh.json5"'])
    assert cfg.zenoh.config_file.endswith("zenoh.json5")
    session = load_config(None).zenoh.session_config()
    assert session["scouting"]["multicast"]["enabled"] is False
    assert session["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]


def test_scheduling_defaults_and_overrides():
    # GIVEN no [service] section THEN the loop is not real-time and the worker runs 10 below
    svc = load_config(None).service
    assert (svc.realtime_priority, svc.cloud_worker_nice) == (0, 10)
    # WHEN both are set THEN they are taken, and the summary says so
    cfg = load_config_text("[service]\nrealtime_priority = 20\ncloud_worker_nice = 0\n")
    assert (cfg.service.realtime_priority, cfg.service.cloud_worker_nice) == (20, 0)
    assert "scheduling: control loop SCHED_FIFO 20, cloud worker nice +0" in cfg.summary()


def test_routing_defaults_and_pins_on_one_side_only():
    # GIVEN no [router] section THEN routes age out after 5 s and loops are caught in 0.5 s,
    # and no id is pinned
    cfg = load_config(None)
    assert (cfg.router.route_max_age_s, cfg.router.duplicate_window_s) == (5.0, 0.5)
    assert cfg.autopilot.system_ids == ()
    # WHEN ids are pinned to each side THEN they are taken, and the summary says so
    cfg = load_config(None, ["autopilot.system_ids=[1]", "planner.allowed_system_ids=[245]"])
    assert cfg.autopilot.system_ids == (1,)
    assert any("autopilot ids pinned: 1" in line for line in cfg.summary())
    # WHEN one id is pinned to both sides THEN the error names both keys and the id
    with pytest.raises(
        ConfigError, match="autopilot.system_ids .* planner.allowed_system_ids .*245"
    ):
        load_config(None, ["autopilot.system_ids=[1, 245]", "planner.allowed_system_ids=[245]"])


def test_cloud_range_relation():
    with pytest.raises(ConfigError, match="cloud.min_range_m"):
        load_config(None, ["cloud.min_range_m=5", "cloud.max_range_m=4"])


def test_parse_mavlink_url():
    assert cfgmod.parse_mavlink_url("udpin:0.0.0.0:14540") == ("udpin", "0.0.0.0", 14540)
    assert cfgmod.parse_mavlink_url("udp:127.0.0.1:14540")[0] == "udpin"
    assert cfgmod.parse_mavlink_url("/dev/ttyAMA0")[0] == "serial"
    assert cfgmod.parse_mavlink_url("tcp:localhost:5760") == ("tcp", "localhost", 5760)
    for bad in ("", "udpin:14540", "udpin:host:port", "mavlink://x:1"):
        with pytest.raises(ValueError, match=r"URL|scheme|expected|port"):
            cfgmod.parse_mavlink_url(bad)


def test_signing_keys_hex_and_file(tmp_path):
    (tmp_path / "planner.key").write_text(KEY + "\n")
    cfg = load_config(
        None,
        [
            f"security.autopilot_signing_key={KEY}",
            'security.planner_signing_key="file:planner.key"',
        ],
    )
    assert cfgmod.resolve_signing_key(cfg.security.autopilot_signing_key) == bytes.fromhex(KEY)
    assert cfgmod.resolve_signing_key(cfg.security.planner_signing_key, tmp_path) == bytes.fromhex(
        KEY
    )
    assert cfgmod.resolve_signing_key("") is None
    with pytest.raises(ValueError, match="cannot read key file"):
        cfgmod.resolve_signing_key("file:nope.key", tmp_path)


def test_daemon_reads_key_files_next_to_the_config(tmp_path):
    # GIVEN a config file and a key file beside it, referenced by a relative path
    (tmp_path / "autopilot.key").write_text(KEY)
    conf = tmp_path / "backstop.toml"
    conf.write_text('[security]\nautopilot_signing_key = "file:autopilot.key"\n')
    # WHEN the daemon asks for the key THEN it gets the bytes; the planner link has none
    cfg = load_config(conf)
    assert cfg.signing_key("autopilot") == bytes.fromhex(KEY)
    assert cfg.signing_key("planner") is None


def test_digit_only_hex_key_override_stays_a_string():
    digits = "1234567890" * 6 + "1234"
    cfg = load_config(None, [f"security.planner_signing_key={digits}"])
    assert cfg.signing_key("planner") == bytes.fromhex(digits)


def test_zenoh_endpoints_are_checked():
    with pytest.raises(ConfigError, match="zenoh.connect .* not a Zenoh endpoint"):
        load_config(None, ['zenoh.connect=["127.0.0.1:7447"]'])


def test_check_config_main_ok_and_error(tmp_path, capsys):
    # GIVEN the example file WHEN checked THEN "ok" and a summary, exit 0
    assert cfgmod.check_config_main([str(DEPLOY)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("ok: ")
    assert "setpoints at 50 Hz" in out
    # GIVEN a file with a bad value WHEN checked THEN the error names it, exit 2
    bad = tmp_path / "bad.toml"
    bad.write_text("[planner]\nsetpoint_rate_hz = 1000\n")
    assert cfgmod.check_config_main([str(bad)]) == 2
    err = capsys.readouterr().err
    assert "planner.setpoint_rate_hz = 1000" in err
    assert "[10, 250]" in err
    # AND overrides are applied, and a missing key file fails the check
    assert cfgmod.check_config_main([str(DEPLOY), "--set", "planner.setpoint_rate_hz=100"]) == 0
    assert "100 Hz" in capsys.readouterr().out
    code = cfgmod.check_config_main(
        [str(DEPLOY), "--set", 'security.planner_signing_key="file:/nonexistent/key"']
    )
    assert code == 2
    assert "security.planner_signing_key" in capsys.readouterr().err


def test_describe_keys_covers_every_key():
    table = cfgmod.describe_keys()
    for section, specs in KEY_SPECS.items():
        for name in specs:
            assert f"`{section}.{name}`" in table
    for name in FIELD_SPECS:
        assert f"`filter.{name}`" in table


def test_filter_section_reaches_filter_config():
    cfg = load_config_text("[filter]\nhard_margin_m = 0.25\nmodel_preset = 'paper'\n")
    assert isinstance(cfg.filter, FilterConfig)
    assert cfg.filter.hard_margin_m == 0.25
    assert cfg.filter.model_preset == "paper"
    assert math.isclose(cfg.filter.command_period_s, 0.02)
