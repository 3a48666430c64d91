"""
One domain, one run: processes that are not part of a run change nothing in it.

Every message of a run names its sender: the coordinator's by the run id it drew (in
``/coordinator/game_parameters``, every trial command and the halt), the world's and each
learner's by its process instance, and every trial command names the processes the
coordinator took for the trial. A node drops what another run or a process the
coordinator did not take sends, and says so once per intruder (docs/reliability.md, "Foreign
nodes"). Here the domain is shared on purpose (``ROS_DOMAIN_ID`` set for both graphs):

* a stray learner for robot 0, refused because robot 0 has its learner, leaves robot 1's
  labels alone, and the run is the in-process one bit for bit;
* a second graph started beside a running one is refused (its coordinator exits 2 with a
  line naming the other run), and the first run is the in-process one bit for bit.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time

import numpy as np
import pytest

from rosgraph_util import (REPO, TINY_RUN, node_counters, read_summary, read_tables, read_trials_csv, set_args,
                           trials_done)

pytestmark = pytest.mark.ros

SUMMARY_KEYS = {"algorithm", "seed", "halted", "halt_reason", "trials", "iterations", "v_star_start", "v_pi_start",
                "expected_steps_star", "expected_steps_pi", "reach_probability_pi", "known_states", "solved_states",
                "final_policies_missing", "deployment"}
# epsilon 0.02: a run long enough (~3,000 trials) for the strangers to come while labels exist.
SETS = [*TINY_RUN, "epsilon=0.02", "deployment_episodes=10", "checkpoint_interval=0"]


def assert_same_as_in_process(out, tmp_path, liapq, sets=SETS):
    local = tmp_path / "local"
    result = liapq("train", "--json", "--out", str(local), *set_args(sets), timeout=200)
    assert result.returncode == 0, result.stderr
    ros, here = read_summary(out), read_summary(local)
    for key in SUMMARY_KEYS:
        assert ros[key] == here[key], (key, ros[key], here[key])
    assert read_trials_csv(out / "trials.csv") == read_trials_csv(local / "trials.csv")
    for robot in (0, 1):
        ours, theirs = read_tables(out / f"robot_{robot}_tables.npz"), read_tables(local / f"robot_{robot}_tables.npz")
        assert ours.keys() == theirs.keys()
        for key in ours:
            assert np.array_equal(ours[key], theirs[key]), (robot, key)
    print(f"the same run as in-process: {ros['trials']} trials, {ros['iterations']} iterations")


def wait_for_labels(monitor, graph, robot: int = 1, at_least: int = 3):
    """Wait until robot ``robot`` has solved states (what a foreign process must not take away)."""
    def labelled():
        if graph.procs["coordinator"].poll() is not None:
            raise AssertionError("the run ended before the strangers came:\n" + graph.all_logs())
        return int(monitor.latest(f"/robot_{robot}/progress").get("solved_states", 0)) >= at_least
    monitor.wait_for(labelled, 120, f"robot {robot} to label {at_least} states")
    return trials_done(monitor)


def test_a_refused_duplicate_learner_changes_nothing(tmp_path, isolated, make_graph, make_monitor, liapq):
    graph = make_graph(SETS, env=isolated)
    monitor = make_monitor()
    time.sleep(1.0)
    graph.start_all()
    trials = wait_for_labels(monitor, graph)
    stray = subprocess.run([*graph.commands["robot_0/learner"]], capture_output=True, text=True, timeout=30,
                           env=graph.env, cwd=REPO)
    assert stray.returncode == 2, stray.stderr
    assert "robot 0 is already controlled by another learner" in stray.stderr
    print(f"after {trials} trials a stray learner for robot 0 was refused: "
          + stray.stderr.strip().splitlines()[-1])
    assert graph.wait("coordinator", timeout=240) == 0, graph.all_logs()
    for name in ("world", "robot_0/learner", "robot_1/learner"):
        assert graph.wait(name, timeout=30) == 0, graph.all_logs()
    assert "labels dropped" not in graph.log("robot_1/learner"), graph.log("robot_1/learner")
    assert "took over" not in graph.log("coordinator"), graph.log("coordinator")
    assert node_counters(graph.log("coordinator"))["aborted_trials"] == 0
    assert_same_as_in_process(graph.out, tmp_path, liapq)


def test_a_second_graph_on_the_same_domain_is_refused_and_changes_nothing(tmp_path, isolated, make_graph,
                                                                          make_monitor, liapq):
    graph = make_graph(SETS, env=isolated)
    monitor = make_monitor()
    time.sleep(1.0)
    graph.start_all()
    wait_for_labels(monitor, graph)
    # The same game with another seed, on the same domain (shared on purpose).
    other = subprocess.run([sys.executable, "-m", "liapq_ros.cli", "launch", "--out", str(tmp_path / "other"),
                            *set_args([*SETS, "seed=2"])], capture_output=True, text=True, timeout=120,
                           env=graph.env, cwd=REPO)
    # Refused by whichever of its nodes meets the first graph first: its coordinator (another
    # coordinator's run), or a learner (its robot's learner of the first graph).
    assert other.returncode == 2, other.stderr[-3000:]
    intruder = re.search(r"error: (ROS_DOMAIN_ID: another coordinator \(run \d+\)|robot_index: robot \d is already "
                         r"controlled by another learner \(instance \d+).*", other.stderr)
    assert intruder, other.stderr[-3000:]
    print("the second graph:", intruder.group(0))
    assert graph.wait("coordinator", timeout=240) == 0, graph.all_logs()
    for name in ("world", "robot_0/learner", "robot_1/learner"):
        assert graph.wait(name, timeout=30) == 0, graph.all_logs()
    assert "labels dropped" not in graph.log("robot_0/learner") + graph.log("robot_1/learner")
    assert "restarted" not in graph.log("coordinator"), graph.log("coordinator")
    assert node_counters(graph.log("coordinator"))["aborted_trials"] == 0
    assert_same_as_in_process(graph.out, tmp_path, liapq)
