"""The three-robot scenario (config/three_robots.yaml) runs to its halt over ROS, as in-process."""

from __future__ import annotations

import pytest

from rosgraph_util import CONFIG, graph_log_tail, liapq, read_summary, read_trials_csv, require_rclpy

pytestmark = pytest.mark.ros


def test_three_robots_halt_with_liapq_launch_as_with_train(tmp_path):
    require_rclpy()
    scenario = str(CONFIG / "three_robots.yaml")
    ros_out, local_out = tmp_path / "ros", tmp_path / "train"
    launched = liapq("launch", "--params-file", scenario, "--json", "--out", str(ros_out), timeout=400)
    assert launched.returncode == 0, graph_log_tail(launched.stderr)
    for name in ("world", "robot_0/learner", "robot_1/learner", "robot_2/learner"):
        assert f"node '{name}' exited with code 0" in launched.stderr, graph_log_tail(launched.stderr)
    trained = liapq("train", "--params-file", scenario, "--json", "--out", str(local_out), timeout=300)
    assert trained.returncode == 0, trained.stderr
    ros, local = read_summary(ros_out), read_summary(local_out)
    assert ros["num_robots"] == 3 and ros["halted"] is True and ros["halt_reason"] == "all_start_states_solved"
    assert ros["final_policies_missing"] == []
    assert (ros["trials"], ros["iterations"]) == (local["trials"], local["iterations"])
    assert read_trials_csv(ros_out / "trials.csv") == read_trials_csv(local_out / "trials.csv")
    assert sorted(p.name for p in ros_out.iterdir()) == ["robot_0_tables.npz", "robot_1_tables.npz",
                                                         "robot_2_tables.npz", "summary.json", "team.png",
                                                         "trials.csv"]
    assert ros["deployment"] == local["deployment"] and ros["verification_trials"] == local["verification_trials"]
    print(f"three robots: {ros['trials']} trials, {ros['iterations']} iterations, wall {ros['wall_s']:.1f} s over ROS")
