"""
The ROS graph for real: world, learners and coordinator as separate processes.

Every test here starts node processes on this run's own ROS_DOMAIN_ID with discovery
limited to localhost (see rosgraph_util). Nothing of rclpy is mocked.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from rosgraph_util import (CONFIG, DEFAULT_FILES, TINY_RUN, file_args, graph_log_tail, read_summary, read_tables,
                           read_trials_csv, set_args)

from liapq_ros.core.engine import Engine
from liapq_ros.core.parameters import parse_set_option
from liapq_ros.core.scenario import scenario_from_files

SUMMARY_KEYS = {"algorithm", "seed", "halted", "trials", "iterations", "v_star_start", "v_pi_start",
                "expected_steps_star", "expected_steps_pi", "final_policies_missing", "wall_s",
                "reach_probability_pi", "verification_required", "verification_trials", "verification_failures",
                "verification_steps", "deployment"}


pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def default_ros_run(tmp_path_factory):
    """Run the README's main job: the default two-robot scenario over ROS, to its halt."""
    import rosgraph_util

    rosgraph_util.require_rclpy()
    out = tmp_path_factory.mktemp("ros_default")
    result = rosgraph_util.liapq("launch", "--json", "--out", str(out), timeout=400)
    return result, out


def test_default_scenario_halts_and_every_node_exits_0(default_ros_run):
    result, out = default_ros_run
    assert result.returncode == 0, graph_log_tail(result.stderr)
    summary = read_summary(out)
    assert SUMMARY_KEYS <= set(summary)
    assert summary["halted"] is True and summary["halt_reason"] == "all_start_states_solved"
    assert summary["final_policies_missing"] == []      # V^pi is of the complete final joint policy
    for name in ("world", "robot_0/learner", "robot_1/learner"):
        assert f"node '{name}' exited with code 0" in result.stderr, graph_log_tail(result.stderr)
    assert "coordinator exited with code 0" in result.stderr
    # The printed JSON is the summary file.
    printed = __import__("json").loads(result.stdout.strip().splitlines()[-1])
    assert printed == summary
    assert summary["v_pi_start"] >= summary["v_star_start"] - 0.1
    assert summary["reach_probability_pi"] >= 0.99


def test_ros_graph_and_in_process_engine_give_the_same_run(default_ros_run, tmp_path, liapq):
    _, ros_out = default_ros_run
    result = liapq("train", "--json", "--out", str(tmp_path), timeout=300)
    assert result.returncode == 0, result.stderr
    ros_rows, local_rows = read_trials_csv(ros_out / "trials.csv"), read_trials_csv(tmp_path / "trials.csv")
    assert len(ros_rows) == len(local_rows) > 100
    assert ros_rows == local_rows      # same trials, start states, lengths, iterations, labels
    ros_summary, local_summary = read_summary(ros_out), read_summary(tmp_path)
    for key in SUMMARY_KEYS - {"wall_s"}:
        assert ros_summary[key] == local_summary[key], key
    for robot in (0, 1):
        ros_tables = read_tables(ros_out / f"robot_{robot}_tables.npz")
        local_tables = read_tables(tmp_path / f"robot_{robot}_tables.npz")
        assert ros_tables.keys() == local_tables.keys()
        for key in ros_tables:
            assert np.array_equal(ros_tables[key], local_tables[key]), (robot, key)


def test_the_graph_runs_the_rule_without_confidence_widths_as_the_engine_does(tmp_path, liapq):
    # confidence 0 (the default labels with widths): every node gets it, and the learners then
    # keep no reward moments; the graph's run is the in-process one
    args = set_args([*TINY_RUN, "confidence=0", "max_trials=1000", "deployment_episodes=0"])
    ros = liapq("launch", "--json", "--out", str(tmp_path / "ros"), *args, timeout=300)
    assert ros.returncode == 0, graph_log_tail(ros.stderr)
    local = liapq("train", "--json", "--out", str(tmp_path / "local"), *args, timeout=300)
    assert local.returncode == 0, local.stderr
    ros_rows = read_trials_csv(tmp_path / "ros" / "trials.csv")
    local_rows = read_trials_csv(tmp_path / "local" / "trials.csv")
    assert len(ros_rows) == len(local_rows) == 1000 and ros_rows == local_rows
    for robot in (0, 1):
        ros_tables = read_tables(tmp_path / "ros" / f"robot_{robot}_tables.npz")
        local_tables = read_tables(tmp_path / "local" / f"robot_{robot}_tables.npz")
        assert "reward_m2" not in ros_tables and ros_tables.keys() == local_tables.keys()
        for key in ros_tables:
            assert np.array_equal(ros_tables[key], local_tables[key]), (robot, key)


class _Recorder:
    """An rclpy node in the test process that records every topic of the graph."""

    def __init__(self, num_robots: int):
        from diagnostic_msgs.msg import DiagnosticStatus
        from std_msgs.msg import Bool, Float64MultiArray, Int64MultiArray, String
        from visualization_msgs.msg import MarkerArray

        from liapq_ros.nodes.topics import HEARTBEAT_QOS, LATCHED_SUB_QOS, MONITOR_QOS, PROTOCOL_QOS
        from liapq_ros.observer import BackgroundNode

        self.observer = BackgroundNode("test_recorder")
        self.node = self.observer.node
        self.messages: dict[str, list] = {}
        topics = [("/world/step", Float64MultiArray, PROTOCOL_QOS), ("/world/markers", MarkerArray, LATCHED_SUB_QOS),
                  ("/world/trial_outcome", Float64MultiArray, PROTOCOL_QOS),
                  ("/world/status", DiagnosticStatus, MONITOR_QOS),
                  ("/coordinator/trial_start", Int64MultiArray, LATCHED_SUB_QOS),
                  ("/coordinator/halt", String, LATCHED_SUB_QOS),
                  ("/coordinator/game_parameters", String, LATCHED_SUB_QOS),
                  ("/coordinator/status", DiagnosticStatus, MONITOR_QOS),
                  ("/coordinator/heartbeat", Int64MultiArray, HEARTBEAT_QOS),
                  ("/world/heartbeat", Int64MultiArray, HEARTBEAT_QOS)]
        for j in range(num_robots):
            topics += [(f"/robot_{j}/action", Int64MultiArray, PROTOCOL_QOS),
                       (f"/robot_{j}/trial_report", Int64MultiArray, PROTOCOL_QOS),
                       (f"/robot_{j}/start_state_solved", Bool, LATCHED_SUB_QOS),
                       (f"/robot_{j}/policy", Int64MultiArray, LATCHED_SUB_QOS),
                       (f"/robot_{j}/progress", DiagnosticStatus, MONITOR_QOS),
                       (f"/robot_{j}/heartbeat", Int64MultiArray, HEARTBEAT_QOS)]
        for name, kind, qos in topics:
            self.messages[name] = []
            self.node.create_subscription(kind, name, lambda msg, name=name: self.messages[name].append(msg), qos)
        self.observer.start()

    def drain(self, quiet_s: float = 2.0, limit_s: float = 30.0):
        """Wait until nothing new has arrived for ``quiet_s`` (the backlog is processed)."""
        deadline = time.monotonic() + limit_s
        last, last_change = -1, time.monotonic()
        while time.monotonic() < deadline:
            count = sum(len(v) for v in self.messages.values())
            if count != last:
                last, last_change = count, time.monotonic()
            elif time.monotonic() - last_change > quiet_s:
                return
            time.sleep(0.2)

    def close(self):
        self.observer.close()


def test_every_topic_carries_its_documented_messages(tmp_path, graph_env, liapq):
    recorder = _Recorder(num_robots=2)
    try:
        time.sleep(1.0)  # let the recorder be discovered before the graph starts
        result = liapq("launch", "--json", "--out", str(tmp_path), *set_args(TINY_RUN), timeout=300)
        assert result.returncode == 0, graph_log_tail(result.stderr)
        recorder.drain()
    finally:
        recorder.close()
    m = recorder.messages
    summary = read_summary(tmp_path)
    steps = m["/world/step"]
    assert steps, "no /world/step message recorded"
    # The run: the coordinator's id, in its game parameters and every command; the processes it took.
    import json

    starts = m["/coordinator/trial_start"]
    run = json.loads(m["/coordinator/game_parameters"][-1].data)["run"]
    world = int(m["/world/heartbeat"][-1].data[0])
    learners = [int(m[f"/robot_{j}/heartbeat"][-1].data[1]) for j in (0, 1)]
    assert all(list(s.data[7:]) == [run, world, *learners] for s in starts), (run, world, learners)
    assert all(list(h.data)[-1] == run for h in m["/world/heartbeat"] + m["/robot_0/heartbeat"] if h.data[-1])
    assert m["/coordinator/heartbeat"] and m["/coordinator/heartbeat"][-1].data[0] == run
    assert m["/coordinator/heartbeat"][-1].layout.dim[0].label == "run,started_ns,trial,trials_done,iterations"
    # /world/step: trial, step, state_xy[4], actions[2], rewards[2], next_state_xy[4], terminal, trial_end, kind,
    # world
    assert all(len(s.data) == 18 and s.data[16] in (0.0, 1.0, 2.0, 3.0) and s.data[17] == world for s in steps)
    assert steps[0].layout.dim[0].label.startswith("trial,step,state_xy[4],actions[2],rewards[2]")
    assert steps[0].layout.dim[0].label.endswith(",terminal,trial_end,kind,world")
    by_trial: dict[int, list] = {}
    for s in steps:
        by_trial.setdefault(int(s.data[0]), []).append(list(s.data))
    learning = [trial for trial, rows in by_trial.items() if rows[0][16] == 0.0]
    played = [trial for trial, rows in by_trial.items() if rows[0][16] == 2.0]
    assert max(learning) <= summary["trials"] < min(played)           # the team is deployed after learning
    assert max(by_trial) <= summary["trials"] + summary["deployment"]["episodes"]
    # A monitoring subscriber is not part of the lock step: under heavy load it can miss
    # messages of this fast topic (the world keeps the last 1000). Every check below holds
    # on what it did receive.
    transitions = 0
    for trial, rows in by_trial.items():
        unique = []
        for row in rows:             # a resent observation is the same row again
            if not unique or row != unique[-1]:
                unique.append(row)
        numbers = [int(r[1]) for r in unique]
        assert numbers == sorted(set(numbers)), trial
        for row in unique:
            if row[1] == 0:
                assert row[6:8] == [-1.0, -1.0]          # step 0 carries no transition
        for prev, cur in zip(unique, unique[1:]):
            if cur[1] == prev[1] + 1:
                assert cur[2:6] == prev[10:14]           # lock step: state = previous next_state
        for row in unique:
            if row[6] >= 0 and row[16] == 0.0:       # a learning trial's transition
                transitions += 1
                assert set(row[8:10]) <= {-0.04, -0.3}   # step or collision reward
        assert sum(r[15] for r in unique) <= 1.0         # at most one observation ends the trial
    assert 0 < transitions <= summary["iterations"]
    # /robot_j/action: trial, step, robot, action, in_solved_state, instance — one per non-final observation
    for j in (0, 1):
        actions = m[f"/robot_{j}/action"]
        assert actions and all(len(a.data) == 6 and a.data[2] == j and 0 <= a.data[3] < 4 and a.data[5] == learners[j]
                               for a in actions)
        reports = [r for r in m[f"/robot_{j}/trial_report"] if r.data[0] > 0]
        seen = sorted({r.data[0] for r in reports})
        assert seen and seen[-1] <= summary["trials"] + summary["deployment"]["episodes"]   # a monitor may lag
        assert all(len(r.data) == 10 and r.data[1] == j and r.data[9] == learners[j] for r in reports)
        assert reports[-1].data[4] == 1                  # start_state_solved at the halt
        assert m[f"/robot_{j}/start_state_solved"][-1].data is True
        assert m[f"/robot_{j}/progress"], "no progress"
        keys = {kv.key for kv in m[f"/robot_{j}/progress"][-1].values}
        assert {"trials", "iterations", "solved_states", "dropped_malformed"} <= keys
        policy = m[f"/robot_{j}/policy"][-1].data
        assert policy[1] == j and policy[2] == learners[j] and len(policy) % 2 == 1     # trial, robot, instance, pairs
    assert json.loads(m["/coordinator/halt"][-1].data) == {"reason": "all_start_states_solved", "run": run}
    # trial, start_state, start_state_xy[4], kind, run, world, learners[2]; the last ones deploy the team (kind 2)
    assert all(s.data[0] >= 1 and len(s.data) == 11 and s.data[6] in (0, 1, 2, 3) for s in starts)
    assert starts[-1].data[6] == 2 and list(starts[-1].data[2:6]) == [0, 0, 2, 0]     # from s0 of TINY_GAME
    # /world/trial_outcome: trial, kind, steps, reached_terminal, collisions, discounted_return, world
    outcomes = {int(o.data[0]): list(o.data) for o in m["/world/trial_outcome"] if o.data[1] == 2.0}
    deployment = summary["deployment"]
    assert len(outcomes) <= deployment["episodes"] and outcomes     # a monitor may join late
    assert all(len(o) == 7 and o[2] >= 0 and o[3] in (0.0, 1.0) and o[5] <= 0.0 and o[6] == world
               for o in outcomes.values())
    if len(outcomes) == deployment["episodes"]:
        assert sum(o[3] for o in outcomes.values()) == deployment["successes"]
    markers = m["/world/markers"]
    assert markers, "no markers"
    namespaces = {mk.ns for mk in markers[-1].markers}
    assert {"grid", "goals", "robots"} <= namespaces


def test_a_robot_parameter_file_changes_that_robot_only(tmp_path, liapq):
    robot_1 = tmp_path / "robot_1_explores.yaml"
    robot_1.write_text("/robot_1/learner:\n  ros__parameters:\n    robot_index: 1\n    exploration: 0.6\n")
    files = [CONFIG / "default_game.yaml", CONFIG / "robot_0.yaml", robot_1, CONFIG / "coordinator.yaml"]
    extra = ["max_trials=40", "algorithm=iapq", "deployment_episodes=10"]
    ros_out = tmp_path / "ros"
    result = liapq("launch", "--json", "--out", str(ros_out), *file_args(files), *set_args(extra), timeout=300)
    assert result.returncode == 0, graph_log_tail(result.stderr)
    metas = {}
    for robot in (0, 1):
        with np.load(ros_out / f"robot_{robot}_tables.npz", allow_pickle=False) as arrays:
            metas[robot] = __import__("json").loads(bytes(arrays["meta"]).decode())["config"]
    assert metas[0]["exploration"] == 0.1 and metas[1]["exploration"] == 0.6
    # It is a different run from the one without that file, and the same as in-process.
    scenario = scenario_from_files(files, [parse_set_option(a) for a in extra])
    default = scenario_from_files(DEFAULT_FILES, [parse_set_option(a) for a in extra])
    assert scenario.learners[1]["exploration"] == 0.6 and scenario.learners[0]["exploration"] == 0.1
    local = Engine(scenario.run).run()
    base = Engine(default.run).run()
    ros_rows = read_trials_csv(ros_out / "trials.csv")
    assert [int(r["iterations"]) for r in ros_rows] == [r.iterations for r in local.referee.records]
    assert [r.iterations for r in local.referee.records] != [r.iterations for r in base.referee.records]


@pytest.mark.parametrize("args, name", [
    (["-p", "memory:=0"], "memory"),
    (["-p", "algorithm:=sarsa"], "algorithm"),
    (["-p", "no_such_parameter:=3"], "no_such_parameter"),
    (["-p", "success_probability:=1.5"], "success_probability"),
])
def test_a_bad_parameter_is_refused_with_its_name(args, name, run_node):
    started = time.monotonic()
    result = run_node("learner_node", "-r", "__ns:=/robot_0", "--params-file", str(CONFIG / "default_game.yaml"),
                      *args, timeout=30)
    assert result.returncode == 2
    assert name in result.stderr and "Traceback" not in result.stderr
    assert time.monotonic() - started < 10


def test_launch_refuses_bad_input_before_starting_anything(tmp_path, liapq):
    result = liapq("launch", "--set", "starts=[0, 0, 9, 9]", "--out", str(tmp_path / "never"), timeout=60)
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "starts" in result.stderr
    assert not (tmp_path / "never").exists()
