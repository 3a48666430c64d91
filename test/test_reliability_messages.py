"""
Bad messages at run time are dropped, counted, and change nothing.

An injector publishes malformed and out-of-protocol messages on every topic of the
graph during a real training run. No node may crash or stall, every
such message is dropped and counted, and the run is the same as without the injector
(the in-process engine's run, which the ROS graph reproduces bit for bit).

Among them are messages of another run (another coordinator's run id) and of processes the
coordinator did not take (another world, another learner instance): dropped as foreign.

What the injector does not send, because the protocol cannot tell it from the real thing
without authentication (docs/reliability.md): observations that are a possible next
step of the lock step, well-formed actions or reports for the current step from the right
robot, well-formed heartbeats, commands and halts of the coordinator.

The injector is ``test/message_injector.py``.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from rosgraph_util import REPO, TINY_GAME, node_counters, read_summary, read_tables, read_trials_csv, set_args

pytestmark = pytest.mark.ros
INJECTOR = REPO / "test" / "message_injector.py"

SUMMARY_KEYS = {"algorithm", "seed", "halted", "halt_reason", "trials", "iterations", "v_star_start", "v_pi_start",
                "expected_steps_star", "expected_steps_pi", "reach_probability_pi", "known_states", "solved_states",
                "final_policies_missing"}


def _launch_log_of(stderr: str, node: str) -> str:
    prefix = f"[{node}] "
    return "\n".join(line[len(prefix):] for line in stderr.splitlines() if line.startswith(prefix))


def test_injected_bad_messages_are_dropped_and_change_nothing(tmp_path, isolated_env, liapq):
    env = isolated_env()
    out = tmp_path / "ros"
    injector = subprocess.Popen([sys.executable, str(INJECTOR), "--seconds", "140"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
    graph = subprocess.Popen([sys.executable, "-m", "liapq_ros.cli", "launch", "--json", "--out", str(out),
                              *set_args(TINY_GAME)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
    try:
        stdout, stderr = graph.communicate(timeout=150)
    finally:
        if graph.poll() is None:
            graph.kill()
        try:
            inj_out, inj_err = injector.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            injector.kill()
            _, inj_err = injector.communicate()
            pytest.fail(f"the injector did not see the halt within 60 s of the graph's end: {inj_err[-2000:]}")
    assert graph.returncode == 0, stderr[-4000:]
    assert injector.returncode == 0, inj_err[-3000:]
    sent = json.loads(inj_out.strip().splitlines()[-1])
    print("injected:", sent)
    assert sum(sent.values()) > 300, sent
    assert "Traceback" not in stderr

    # Every node dropped and counted what was meant for it.
    counters = {name: node_counters(_launch_log_of(stderr, name))
                for name in ("world", "robot_0/learner", "robot_1/learner", "coordinator")}
    print("counters:", json.dumps(counters))
    for name, values in counters.items():
        assert values["dropped_malformed"] > 0, (name, values)
        assert values["dropped_out_of_protocol"] > 0, (name, values)
        assert values["dropped_foreign"] > 0, (name, values)     # another run's, or a process not taken
        assert values.get("aborted_trials", 0) == 0, (name, values)

    # The same run as in-process.
    local = tmp_path / "local"
    result = liapq("train", "--json", "--out", str(local), *set_args(TINY_GAME), timeout=120)
    assert result.returncode == 0, result.stderr
    assert read_trials_csv(out / "trials.csv") == read_trials_csv(local / "trials.csv")
    ros_summary, local_summary = read_summary(out), read_summary(local)
    for key in SUMMARY_KEYS:
        assert ros_summary[key] == local_summary[key], key
    for robot in (0, 1):
        ros_tables = read_tables(out / f"robot_{robot}_tables.npz")
        local_tables = read_tables(local / f"robot_{robot}_tables.npz")
        assert ros_tables.keys() == local_tables.keys()
        for key in ros_tables:
            assert np.array_equal(ros_tables[key], local_tables[key]), (robot, key)
