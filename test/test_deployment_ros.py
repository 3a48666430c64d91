"""
Deploying a trained team over ROS: a graph in mode play, and the deployment after training.

The same seeds give the same episodes as in-process (``liapq play``); ``step_rate`` paces
the world.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from liapq_ros.cli import main
from rosgraph_util import CONFIG, graph_log_tail

pytestmark = pytest.mark.ros

POCKET = str(CONFIG / "pocket.yaml")


def in_process(capsys, argv) -> dict:
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


@pytest.fixture
def trained(tmp_path, capsys):
    """Return the directory of the pocket team's tables, trained in-process."""
    out = tmp_path / "trained"
    in_process(capsys, ["train", "--params-file", POCKET, "--set", "deployment_episodes=0", "--out", str(out),
                        "--json"])
    return out


def test_a_graph_in_mode_play_plays_the_episodes_liapq_play_plays(tmp_path, trained, capsys, liapq):
    expected = in_process(capsys, ["play", "--params-file", POCKET, "--tables", str(trained), "--episodes", "30",
                                   "--seed", "4", "--json"])
    out = tmp_path / "played"
    result = liapq("launch", "--params-file", POCKET, "--set", "mode=play", "--set", f"tables_dir={trained}",
                   "--set", "deployment_episodes=30", "--set", "seed=4", "--out", str(out), "--json", timeout=300)
    assert result.returncode == 0, graph_log_tail(result.stderr)
    played = json.loads((out / "play_summary.json").read_text())
    assert played == expected
    assert json.loads(result.stdout) == expected
    assert not (out / "summary.json").exists() and not (out / "robot_0_tables.npz").exists()   # nothing learned
    assert (out / "team.png").is_file()


def test_the_world_paces_a_deployed_team_at_step_rate(tmp_path, trained, liapq):
    out = tmp_path / "paced"
    started = time.monotonic()
    result = liapq("launch", "--params-file", POCKET, "--set", "mode=play", "--set", f"tables_dir={trained}",
                   "--set", "deployment_episodes=2", "--set", "step_rate=10", "--out", str(out), "--json",
                   timeout=300)
    elapsed = time.monotonic() - started
    assert result.returncode == 0, graph_log_tail(result.stderr)
    played = json.loads((out / "play_summary.json").read_text())
    steps = round(played["mean_steps"] * played["successes"]) if played["successes"] == 2 else None
    assert steps is not None and steps >= 10
    # Two episodes of `steps` moves (plus their step 0s) at 10 observations a second at most
    print(f"{steps} steps at step_rate 10: {elapsed:.1f} s for the whole launch")
    assert elapsed >= (steps + 2) / 10.0


def test_a_learner_in_mode_play_without_tables_is_refused_with_one_line(tmp_path, liapq):
    result = liapq("launch", "--params-file", POCKET, "--set", "mode=play", "--set", f"tables_dir={tmp_path}",
                   "--out", str(tmp_path / "out"), timeout=120)
    assert result.returncode == 2
    assert "tables_dir" in result.stderr and "robot_0_tables.npz" in result.stderr
    assert "Traceback" not in result.stderr


def test_a_coordination_scenario_over_ros_is_the_in_process_run(tmp_path, capsys, liapq):
    """The pocket trained over ROS: the same trials, verification, deployment and tables as in-process."""
    local_out, ros_out = tmp_path / "local", tmp_path / "ros"
    local = in_process(capsys, ["train", "--params-file", POCKET, "--out", str(local_out), "--json"])
    result = liapq("launch", "--params-file", POCKET, "--out", str(ros_out), "--json", timeout=300)
    assert result.returncode == 0, graph_log_tail(result.stderr)
    ros = json.loads((ros_out / "summary.json").read_text())
    assert local["halted"] and local["verification_trials"] >= 1000 and local["deployment"]["episodes"] == 200
    for key in set(local) - {"wall_s"}:
        assert ros[key] == local[key], key
    assert (ros_out / "trials.csv").read_text() == (local_out / "trials.csv").read_text()
    for robot in (0, 1):
        with np.load(ros_out / f"robot_{robot}_tables.npz") as a, np.load(local_out / f"robot_{robot}_tables.npz") as b:
            for name in ("q", "updates", "history", "reward_sums", "solved", "transitions"):
                assert np.array_equal(a[name], b[name]), (robot, name)
