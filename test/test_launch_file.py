"""
launch/two_robots.launch.py, as far as this environment allows (no `launch` package).

The launch description is built with stand-ins for `launch`, `launch_ros` and
`ament_index_python` that record what it asks for: the nodes, their executables,
namespaces and parameter files, and the shutdown when the coordinator exits.
"""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


class _Recorded:
    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


@pytest.fixture
def description(monkeypatch, tmp_path):
    share = tmp_path / "share" / "liapq_ros"
    (share / "config").mkdir(parents=True)
    modules = {
        "launch": {"LaunchDescription": _Recorded},
        "launch.actions": {"DeclareLaunchArgument": _Recorded, "EmitEvent": _Recorded,
                           "RegisterEventHandler": _Recorded},
        "launch.event_handlers": {"OnProcessExit": _Recorded},
        "launch.events": {"Shutdown": _Recorded},
        "launch.substitutions": {"LaunchConfiguration": _Recorded, "PathJoinSubstitution": _Recorded},
        "launch_ros": {}, "launch_ros.actions": {"Node": _Recorded},
        "ament_index_python": {},
        "ament_index_python.packages": {"get_package_share_directory": lambda name: str(share)},
    }
    for name, attrs in modules.items():
        module = types.ModuleType(name)
        for key, value in attrs.items():
            setattr(module, key, value)
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location("two_robots_launch", REPO / "launch" / "two_robots.launch.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.generate_launch_description(), share


def test_launch_file_starts_world_two_learners_and_coordinator(description):
    desc, share = description
    actions = desc.args[0]
    nodes = [a for a in actions if a.kwargs.get("package") == "liapq_ros"]
    assert [(n.kwargs["executable"], n.kwargs.get("namespace")) for n in nodes] == [
        ("world", None), ("learner", "robot_0"), ("learner", "robot_1"), ("coordinator", None)]
    for node in nodes:
        assert node.kwargs["name"] in ("world", "learner", "coordinator")
        game = node.kwargs["parameters"][0]
        assert game.args[0][0] == str(share / "config")          # the game file from the share dir
    learner_files = [n.kwargs["parameters"][1] for n in nodes if n.kwargs["executable"] == "learner"]
    assert learner_files == [str(share / "config" / "robot_0.yaml"), str(share / "config" / "robot_1.yaml")]
    coordinator = nodes[-1]
    assert coordinator.kwargs["parameters"][1] == str(share / "config" / "coordinator.yaml")
    handlers = [a for a in actions if isinstance(a, _Recorded) and a.args and isinstance(a.args[0], _Recorded)
                and a.args[0].kwargs.get("target_action") is coordinator]
    assert handlers, "the launch must end when the coordinator exits"


def test_launch_file_defaults_name_installed_config_files(description):
    desc, _ = description
    arguments = {a.args[0]: a.kwargs["default_value"] for a in desc.args[0]
                 if a.args and isinstance(a.args[0], str)}
    assert arguments["game"] == "default_game.yaml"
    assert (REPO / "config" / arguments["game"]).is_file()
    for j in (0, 1):
        assert (REPO / "config" / f"robot_{j}.yaml").is_file()
    assert (REPO / "config" / "coordinator.yaml").is_file()
