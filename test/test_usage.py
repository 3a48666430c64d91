"""
``--help`` on every executable: usage, ROS arguments, parameters, where to read more.

Each exits 0 at once, without starting ROS (before this, ``world --help`` and
``coordinator --help`` started a node that waited forever, and ``learner --help`` said
"robot_index: is not set").
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from liapq_ros.core.parameters import SCHEMA, specs_for
from liapq_ros.usage import executable_role, format_default, help_requested

REPO = Path(__file__).resolve().parents[1]


def run(args, timeout=30):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env["ROS_DOMAIN_ID"] = "232"          # would a node start anyway, it meets no test graph
    started = time.monotonic()
    proc = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=timeout, env=env,
                          cwd=REPO)
    return proc, time.monotonic() - started


@pytest.mark.ros
@pytest.mark.parametrize("role", ["world", "learner", "coordinator"])
@pytest.mark.parametrize("where", [["--help"], ["-h"], ["--help", "--ros-args", "-r", "__ns:=/robot_0"],
                                   ["--ros-args", "-p", "seed:=3", "--", "--help"]])
def test_node_help_prints_usage_and_exits_0_without_ros(role, where):
    proc, elapsed = run(["-m", f"liapq_ros.nodes.{role}_node", *where])
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""                        # no ROS log line, no error
    out = proc.stdout
    assert out.startswith(f"usage: {role} [-h] [--ros-args")
    assert "--params-file FILE" in out and "-p NAME:=VALUE" in out
    assert "docs/running_on_ros.md" in out and "README.md" in out
    lines = out.splitlines()
    for spec in specs_for(role):
        line = next((line for line in lines if line.split()[:1] == [spec.name]), None)
        assert line is not None, f"{spec.name} missing from {role} --help"
        assert line.split()[1] == format_default(spec).split()[0], line
    others = {spec.name for spec in SCHEMA} - {spec.name for spec in specs_for(role)}
    assert not any(line.split()[:1] == [name] for line in lines for name in others)
    print(f"{role} {' '.join(where)}: exit 0 in {elapsed:.2f} s")


@pytest.mark.ros
def test_learner_help_names_its_namespace_argument():
    proc, _ = run(["-m", "liapq_ros.nodes.learner_node", "--help"])
    assert "-r __ns:=/robot_<j>" in proc.stdout


def test_help_is_looked_for_among_the_programs_own_arguments_only():
    assert help_requested(["world", "--help"])
    assert help_requested(["world", "--ros-args", "-p", "a:=1", "--", "-h"])
    assert not help_requested(["world"])
    assert not help_requested(["world", "--ros-args", "-p", "output_dir:=--help"])
    assert not help_requested(["world", "--ros-args", "--params-file", "--help"])


@pytest.mark.parametrize("argv0, role", [("/x/lib/liapq_ros/world", "world"), ("learner", "learner"),
                                         ("/repo/liapq_ros/nodes/coordinator_node.py", "coordinator"),
                                         ("/usr/bin/python3", None)])
def test_the_executable_is_known_by_its_name(argv0, role):
    assert executable_role(argv0) == role


@pytest.mark.ros
@pytest.mark.parametrize("args", [["--help"], ["train", "--help"], ["launch", "--help"], ["optimum", "--help"],
                                  ["reproduce", "--help"]])
def test_liapq_help(args):
    proc, _ = run(["-m", "liapq_ros.cli", *args])
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: liapq")
    assert "docs/running_on_ros.md" in proc.stdout or args[0] == "reproduce"
    if args[0] in ("train", "launch", "optimum"):
        for spec in SCHEMA:
            assert f"  {spec.name} " in proc.stdout, spec.name
