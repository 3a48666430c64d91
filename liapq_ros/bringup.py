"""
``liapq launch``: the whole ROS graph as separate processes, until the coordinator halts.

The stand-in for ``ros2 launch liapq_ros two_robots.launch.py`` where the launch system is
not installed: it starts the world, one learner per robot (namespace ``robot_<j>``) and
the coordinator, each with the same ``--params-file`` arguments and the ``--set``
overrides (in a last parameter file, so they win as they do in-process), shows their logs
prefixed by node, and returns the coordinator's exit code. Ctrl-C stops every process.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

from .core.scenario import default_parameter_files, scenario_from_files
from .launcher import run_graph


def node_command(executable: str, ros_args: list[str]) -> list[str]:
    """Return a node process: this interpreter running node ``executable`` (no PATH lookup needed)."""
    return [sys.executable, "-m", "liapq_ros.nodes", executable, "--ros-args", *ros_args]


def overrides_file(path: Path, overrides: list[tuple[str, object]], num_robots: int, output_dir: str) -> Path:
    """
    Return a parameter file that gives ``--set`` values and ``output_dir`` the last word.

    A ``-p`` argument is a ``/**`` entry, which rcl applies before a node's own section
    (say ``/coordinator`` in coordinator.yaml); a section per node name, passed after every
    other file, is merged into those sections and so wins, as ``--set`` does in-process.
    """
    import yaml

    values = dict(overrides)
    sections = {"/world": {"ros__parameters": dict(values)}}
    for j in range(num_robots):
        sections[f"/robot_{j}/learner"] = {"ros__parameters": dict(values, output_dir=output_dir)}
    sections["/coordinator"] = {"ros__parameters": dict(values, output_dir=output_dir)}

    class _NoAliases(yaml.SafeDumper):   # rcl refuses YAML anchors and aliases
        def ignore_aliases(self, data):
            return True

    path.write_text(yaml.dump(sections, Dumper=_NoAliases, sort_keys=False))
    return path


def graph_commands(files: list[str], num_robots: int) -> list[tuple[str, list[str]]]:
    """Return the node processes of the graph with their ROS arguments."""
    common = []
    for path in files:
        common += ["--params-file", str(path)]
    commands = [("world", node_command("world", common))]
    for j in range(num_robots):
        commands.append((f"robot_{j}/learner", node_command("learner", ["-r", f"__ns:=/robot_{j}", *common])))
    commands.append(("coordinator", node_command("coordinator", common)))
    return commands


def launch_graph(args) -> int:
    """Run the graph for the CLI; validates every parameter before starting a process."""
    from .console import format_summary, parameter_overrides
    from .core.results import SUMMARY_JSON

    overrides = parameter_overrides(args)
    files = [str(Path(f).resolve()) for f in args.params_file] or [str(p) for p in default_parameter_files()]
    scenario = scenario_from_files(files, overrides)   # ParameterError -> exit 2, nothing started
    output_dir = args.out or tempfile.mkdtemp(prefix="liapq-launch-")
    Path(output_dir).mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    num_robots = scenario.run.game.num_robots
    with tempfile.TemporaryDirectory(prefix="liapq-launch-params-") as scratch:
        last = overrides_file(Path(scratch) / "overrides.yaml", overrides, num_robots,
                              str(Path(output_dir).resolve()))
        commands = graph_commands([*files, str(last)], num_robots)
        log = sys.stderr if args.json else sys.stdout
        code = run_graph(commands, env, wait_for="coordinator", stdout=log, stderr=sys.stderr)
    summary_path = Path(output_dir) / SUMMARY_JSON
    if code == 0 and summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        if args.json:
            print(json.dumps(summary))
        else:
            print(format_summary(summary))
            print(f"results in {output_dir}")
    elif code == 0:
        print(f"liapq launch: error: the coordinator exited without writing {summary_path}", file=sys.stderr)
        code = 1
    return code
