"""
launch/liapq.launch.py and launch/two_robots.launch.py, as far as this environment allows.

``ros2 launch`` (the ``launch`` and ``launch_ros`` packages) is not installable here, so
the launch description is built with stand-ins that record what it asks for: the launch
arguments, the nodes with their executables, namespaces and parameter files in order, and
the shutdown when the coordinator exits. The OpaqueFunction that makes the nodes is run
with a stand-in launch context holding the arguments' values, as ``ros2 launch`` runs it.
"""

from __future__ import annotations

import importlib.util
import shutil
import sys
import types
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
LAUNCH_FILES = ("liapq.launch.py", "two_robots.launch.py")


class _Recorded:
    made: list = []

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs
        _Recorded.made.append(self)


class _Node(_Recorded):
    pass


class _LaunchConfiguration:
    def __init__(self, name):
        self.name = name

    def perform(self, context):
        return context.arguments[self.name]


class _Context:
    def __init__(self, arguments):
        self.arguments = arguments


@pytest.fixture
def share(monkeypatch, tmp_path):
    """Make the package's share directory, as an install has it, and install the launch stand-ins."""
    share = tmp_path / "share" / "liapq_ros"
    shutil.copytree(REPO / "config", share / "config")
    modules = {
        "launch": {"LaunchDescription": _Recorded},
        "launch.actions": {"DeclareLaunchArgument": _Recorded, "EmitEvent": _Recorded,
                           "RegisterEventHandler": _Recorded, "OpaqueFunction": _Recorded},
        "launch.event_handlers": {"OnProcessExit": _Recorded},
        "launch.events": {"Shutdown": _Recorded},
        "launch.substitutions": {"LaunchConfiguration": _LaunchConfiguration},
        "launch_ros": {}, "launch_ros.actions": {"Node": _Node},
        "ament_index_python": {},
        "ament_index_python.packages": {"get_package_share_directory": lambda name: str(share)},
    }
    for name, attrs in modules.items():
        module = types.ModuleType(name)
        for key, value in attrs.items():
            setattr(module, key, value)
        monkeypatch.setitem(sys.modules, name, module)
    _Recorded.made = []
    return share


def load(launch_file: str):
    spec = importlib.util.spec_from_file_location(launch_file.replace(".", "_"), REPO / "launch" / launch_file)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.generate_launch_description()


def run_launch(launch_file: str, **arguments):
    """Return the declared arguments and the actions the OpaqueFunction returns for ``arguments``."""
    description = load(launch_file)
    actions = description.args[0]
    declared = {a.args[0]: a.kwargs["default_value"] for a in actions if a.args and isinstance(a.args[0], str)}
    unknown = set(arguments) - set(declared)
    assert not unknown, f"not launch arguments: {unknown}"
    opaque = [a for a in actions if "function" in a.kwargs]
    assert len(opaque) == 1 and actions[-1] is opaque[0]
    context = _Context({**declared, **{k: str(v) for k, v in arguments.items()}})
    return declared, opaque[0].kwargs["function"](context)


def nodes_of(actions):
    return [a for a in actions if isinstance(a, _Node)]


def read_sections(path) -> dict:
    return yaml.safe_load(Path(path).read_text())


@pytest.mark.parametrize("launch_file", LAUNCH_FILES)
def test_default_launch_starts_world_two_learners_and_coordinator(share, launch_file):
    declared, actions = run_launch(launch_file)
    assert declared["game"] == "default_game.yaml" and declared["coordinator_config"] == "coordinator.yaml"
    for name in ("num_robots", "robot_config_dir", "seed", "epsilon", "algorithm", "max_trials", "output_dir"):
        assert declared[name] == ""
    nodes = nodes_of(actions)
    assert [(n.kwargs["executable"], n.kwargs["name"], n.kwargs["namespace"]) for n in nodes] == [
        ("world", "world", "/"), ("learner", "learner", "/robot_0"), ("learner", "learner", "/robot_1"),
        ("coordinator", "coordinator", "/")]
    config = (share / "config").resolve()
    game = str(config / "default_game.yaml")
    assert nodes[0].kwargs["parameters"] == [game]
    assert nodes[1].kwargs["parameters"] == [game, str(config / "robot_0.yaml")]
    assert nodes[2].kwargs["parameters"] == [game, str(config / "robot_1.yaml")]
    assert nodes[3].kwargs["parameters"] == [game, str(config / "coordinator.yaml")]
    handlers = [a for a in actions if a.args and isinstance(a.args[0], _Recorded)
                and a.args[0].kwargs.get("target_action") is nodes[-1]]
    assert handlers, "the launch must end when the coordinator exits"


@pytest.mark.parametrize("launch_file", LAUNCH_FILES)
def test_three_robots_from_the_game_file(share, launch_file):
    _, actions = run_launch(launch_file, game="three_robots.yaml")
    nodes = nodes_of(actions)
    assert [(n.kwargs["executable"], n.kwargs["namespace"]) for n in nodes] == [
        ("world", "/"), ("learner", "/robot_0"), ("learner", "/robot_1"), ("learner", "/robot_2"),
        ("coordinator", "/")]
    config = (share / "config").resolve()
    game = str(config / "three_robots.yaml")
    assert all(n.kwargs["parameters"][0] == game for n in nodes)
    # robot_<j>.yaml by convention, where the package has one (it has none for robot 2)
    assert [n.kwargs["parameters"][1:] for n in nodes[1:4]] == [
        [str(config / "robot_0.yaml")], [str(config / "robot_1.yaml")], []]


def test_num_robots_agreeing_with_the_game_is_taken(share):
    _, actions = run_launch("liapq.launch.py", game="three_robots.yaml", num_robots=3)
    assert len(nodes_of(actions)) == 5


@pytest.mark.parametrize("arguments, needles", [
    ({"game": "no_such_game.yaml"}, ["game:=no_such_game.yaml", "no such file"]),
    ({"coordinator_config": "/nonexistent/coordinator.yaml"}, ["coordinator_config", "no such file"]),
    ({"robot_config_dir": "/nonexistent/robots"}, ["robot_config_dir", "no such directory"]),
    ({"game": "EMPTY"}, ["EMPTY", "sets no parameter"]),
    ({"game": "NOT_YAML"}, ["NOT_YAML", "not valid YAML"]),
    ({"num_robots": 3}, ["num_robots:=3", "has 2 robots"]),
    ({"epsilon": "abc"}, ["epsilon", "a number"]),
    ({"algorithm": "sarsa"}, ["algorithm", "one of"]),
    ({"max_trials": "-5"}, ["max_trials"]),
    ({"output_dir": "A_FILE/run"}, ["A_FILE/run", "ENOTDIR"]),
])
def test_a_missing_or_bad_file_or_argument_is_refused_before_any_node_starts(share, tmp_path, arguments, needles):
    from liapq_ros.launch_description import LaunchRefused

    (tmp_path / "empty.yaml").write_text("# nothing\n")
    (tmp_path / "bad.yaml").write_text("/**:\n  ros__parameters:\n    width: [5,\n")
    (tmp_path / "a_file").write_text("")
    subst = {"EMPTY": str(tmp_path / "empty.yaml"), "NOT_YAML": str(tmp_path / "bad.yaml"),
             "A_FILE": str(tmp_path / "a_file")}

    def fill(text):
        for key, value in subst.items():
            text = text.replace(key, value)
        return text

    arguments = {k: fill(str(v)) for k, v in arguments.items()}
    with pytest.raises(LaunchRefused) as info:
        run_launch("liapq.launch.py", **arguments)
    message = str(info.value)
    assert "\n" not in message and "no node was started" in message
    for needle in needles:
        assert fill(needle) in message, message
    assert not [made for made in _Recorded.made if isinstance(made, _Node)]     # nothing to start
    print(message)


def test_arguments_win_over_every_file_as_in_process(share, tmp_path):
    from liapq_ros.core.scenario import scenario_from_files

    out = tmp_path / "results"
    _, actions = run_launch("liapq.launch.py", game="paper_p099.yaml", seed=3, epsilon=0.01, algorithm="liapq",
                            max_trials=50, output_dir=out)
    nodes = nodes_of(actions)
    last = {n.kwargs["parameters"][-1] for n in nodes}
    assert len(last) == 1                               # one last file, given to every node
    sections = read_sections(last.pop())
    assert sections["/coordinator"]["ros__parameters"] == {"seed": 3, "epsilon": 0.01, "algorithm": "liapq",
                                                           "max_trials": 50, "output_dir": str(out.resolve())}
    assert sections["/robot_1/learner"]["ros__parameters"]["output_dir"] == str(out.resolve())
    assert "output_dir" not in sections["/world"]["ros__parameters"]
    # What each node reads from its files, as rcl resolves them: the arguments won
    # (coordinator.yaml's own /coordinator section says max_trials: 100000).
    coordinator = scenario_from_files(nodes[-1].kwargs["parameters"]).coordinator
    assert (coordinator["max_trials"], coordinator["seed"], coordinator["output_dir"]) == (50, 3, str(out.resolve()))
    learner = scenario_from_files(nodes[1].kwargs["parameters"]).learners[0]
    assert learner["epsilon"] == 0.01 and learner["seed"] == 3 and learner["output_dir"] == str(out.resolve())
    world = scenario_from_files(nodes[0].kwargs["parameters"]).world
    assert world["seed"] == 3 and world["success_probability"] == 0.99
    assert out.is_dir()                                 # checked writable before the start


def test_per_robot_files_from_an_override_directory(share, tmp_path):
    from liapq_ros.core.scenario import scenario_from_files

    robots = tmp_path / "robots"
    robots.mkdir()
    (robots / "robot_1.yaml").write_text("/robot_1/learner:\n  ros__parameters:\n    exploration: 0.2\n")
    _, actions = run_launch("liapq.launch.py", robot_config_dir=robots)
    nodes = nodes_of(actions)
    config = (share / "config").resolve()
    assert nodes[1].kwargs["parameters"][1:] == [str(config / "robot_0.yaml")]
    assert nodes[2].kwargs["parameters"][1:] == [str(config / "robot_1.yaml"), str((robots / "robot_1.yaml").resolve())]
    scenario = scenario_from_files(nodes[2].kwargs["parameters"])
    assert scenario.learners[1]["exploration"] == 0.2 and scenario.learners[0]["exploration"] == 0.1


def test_shipped_launch_files_are_installed_and_name_shipped_config():
    assert sorted(p.name for p in (REPO / "launch").glob("*.launch.py")) == sorted(LAUNCH_FILES)
    for name in ("default_game.yaml", "robot_0.yaml", "robot_1.yaml", "coordinator.yaml", "three_robots.yaml"):
        assert (REPO / "config" / name).is_file()
