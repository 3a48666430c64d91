"""The DDS environment a node sets up before rclpy.init (``liapq_ros.nodes.dds``): no process, no ROS."""

from __future__ import annotations

from pathlib import Path

import pytest

from liapq_ros.nodes import dds


@pytest.fixture
def clean_env(monkeypatch, tmp_path):
    # setenv first, so that monkeypatch restores each variable as it was, also one that
    # default_fastdds_profile sets (delenv of an absent variable records nothing; a profile
    # file left in os.environ would reach every node the later tests start).
    for name in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE", "RMW_IMPLEMENTATION",
                 "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_STATIC_PEERS"):
        monkeypatch.setenv(name, "")
        monkeypatch.delenv(name)
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    import tempfile
    monkeypatch.setattr(tempfile, "tempdir", None)      # gettempdir() reads TMPDIR again
    return monkeypatch


def _set_up() -> tuple[str, str]:
    import os

    dds.default_discovery_range()
    dds.default_fastdds_profile()
    return os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"], Path(os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"]).read_text()


def test_the_default_localhost_range_runs_over_udp_on_the_loopback(clean_env):
    assert _set_up() == ("SYSTEM_DEFAULT", dds.FASTDDS_LOCALHOST_PROFILE)
    profile = dds.FASTDDS_LOCALHOST_PROFILE
    assert "<useBuiltinTransports>false</useBuiltinTransports>" in profile and "<type>UDPv4</type>" in profile
    assert "<address>127.0.0.1</address></interfaceWhiteList>" in profile
    assert "SHM" not in profile


def test_writers_heartbeat_every_2_ms_across_machines_and_every_100_ms_on_one():
    import xml.etree.ElementTree as ElementTree

    def heartbeat_ns(profile: str) -> int:
        ns = {"p": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
        period = ElementTree.fromstring(profile).find("p:data_writer/p:times/p:heartbeatPeriod", ns)
        return int(period.find("p:sec", ns).text) * 10**9 + int(period.find("p:nanosec", ns).text)

    assert heartbeat_ns(dds.FASTDDS_PROFILE) == 2_000_000
    assert heartbeat_ns(dds.FASTDDS_LOCALHOST_PROFILE) == 100_000_000
    assert "<nackResponseDelay><sec>0</sec><nanosec>0</nanosec></nackResponseDelay>" in dds.FASTDDS_LOCALHOST_PROFILE


def test_a_users_localhost_is_kept_in_meaning_and_subnet_or_static_peers_as_they_are(clean_env):
    clean_env.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "localhost")
    assert _set_up() == ("SYSTEM_DEFAULT", dds.FASTDDS_LOCALHOST_PROFILE)
    clean_env.delenv("FASTRTPS_DEFAULT_PROFILES_FILE")
    clean_env.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET")
    assert _set_up() == ("SUBNET", dds.FASTDDS_PROFILE)
    assert "<useBuiltinTransports>false</useBuiltinTransports>" in dds.FASTDDS_PROFILE
    assert "interfaceWhiteList" not in dds.FASTDDS_PROFILE
    clean_env.delenv("FASTRTPS_DEFAULT_PROFILES_FILE")
    clean_env.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    clean_env.setenv("ROS_STATIC_PEERS", "10.0.0.2")
    assert _set_up() == ("LOCALHOST", dds.FASTDDS_PROFILE)


def test_a_profile_of_the_users_is_left_alone(clean_env, tmp_path):
    import os

    mine = tmp_path / "mine.xml"
    mine.write_text("<profiles/>")
    clean_env.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", str(mine))
    dds.default_discovery_range()
    dds.default_fastdds_profile()
    assert os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(mine)
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"


def test_the_environment_is_restored_after_these_tests():
    import os

    assert "liapq_ros_fastdds" not in os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE", "")
    assert os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE") != "SYSTEM_DEFAULT"
