"""Bad messages at run time: an injector publishes malformed and out-of-protocol messages
on every topic of the graph during a real training run. No node may crash or stall, every
such message is dropped and counted, and the run is the same as without the injector
(the in-process engine's run, which the ROS graph reproduces bit for bit).

What the injector does not send, because the protocol cannot tell it from the real thing
without authentication (README, "Reliability"): observations that are a possible next
step of the lock step, well-formed actions or reports for the current step from the right
robot, well-formed heartbeats, commands and halts of the coordinator.

Run as a script (``python test/test_reliability_messages.py inject``) it is the injector.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rosgraph_util import REPO, TINY_GAME, liapq, read_summary, read_tables, read_trials_csv, require_rclpy, set_args
from test_reliability_support import isolated_env, node_counters

SUMMARY_KEYS = {"algorithm", "seed", "halted", "halt_reason", "trials", "iterations", "v_star_start", "v_pi_start",
                "expected_steps_star", "expected_steps_pi", "reach_probability_pi", "known_states", "solved_states",
                "final_policies_missing"}


def setup_module():
    require_rclpy()


def _launch_log_of(stderr: str, node: str) -> str:
    prefix = f"[{node}] "
    return "\n".join(line[len(prefix):] for line in stderr.splitlines() if line.startswith(prefix))


def test_injected_bad_messages_are_dropped_and_change_nothing(tmp_path):
    env = isolated_env()
    out = tmp_path / "ros"
    injector = subprocess.Popen([sys.executable, __file__, "inject", "--seconds", "140"],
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


# --------------------------------------------------------------------------------------
# The injector
# --------------------------------------------------------------------------------------
#: "Future" trials and steps are this far ahead: the injector's view of the run lags
#: behind the nodes', and a near future could be their present (a valid-looking message).
FAR = 10 ** 6
#: One round of every kind of bad message (about 80) every this many seconds.
ROUND_S = 0.1

def inject(seconds: float, num_robots: int = 2) -> dict:
    """Publish bad messages on every topic until the coordinator halts (or ``seconds``)."""
    import rclpy
    from std_msgs.msg import Float64MultiArray, Int64MultiArray, String

    from liapq_ros.core.parameters import game_from_parameters, parse_set_option, resolve_node_parameters
    from liapq_ros.messages import decode_step, encode_step
    from liapq_ros.nodes.common import (GAME_TOPIC, HALT_TOPIC, HEARTBEAT_QOS, LATCHED_QOS, LATCHED_SUB_QOS,
                                        PROTOCOL_QOS, STEP_TOPIC, TRIAL_START_TOPIC, WORLD_HEARTBEAT_TOPIC,
                                        robot_topic)

    game = game_from_parameters(resolve_node_parameters("world", dict(parse_set_option(s) for s in TINY_GAME)))
    rclpy.init()
    node = rclpy.create_node("injector")
    from collections import OrderedDict

    from liapq_ros.nodes.common import HALT_REASONS

    real_steps: list = []          # the world's observations, in order
    real_actions: dict[int, object] = {}
    real_reports: dict[int, object] = {}
    halted = []
    ours: OrderedDict = OrderedDict()       # what we sent lately: our own messages come back to us

    def theirs(msg) -> bool:
        return tuple(msg.data) not in ours

    node.create_subscription(Float64MultiArray, STEP_TOPIC,
                             lambda m: real_steps.append(m) if theirs(m) else None, PROTOCOL_QOS)
    node.create_subscription(String, HALT_TOPIC,
                             lambda m: halted.append(m.data) if m.data in HALT_REASONS else None,
                             LATCHED_SUB_QOS)   # depth 20: our own bad halts must not overwrite the real one
    pub = {
        "step": node.create_publisher(Float64MultiArray, STEP_TOPIC, PROTOCOL_QOS),
        "trial_start": node.create_publisher(Int64MultiArray, TRIAL_START_TOPIC, LATCHED_QOS),
        "game": node.create_publisher(String, GAME_TOPIC, LATCHED_QOS),
        "halt": node.create_publisher(String, HALT_TOPIC, LATCHED_QOS),
        "world_heartbeat": node.create_publisher(Int64MultiArray, WORLD_HEARTBEAT_TOPIC, HEARTBEAT_QOS),
    }
    for j in range(num_robots):
        pub[f"action{j}"] = node.create_publisher(Int64MultiArray, robot_topic(j, "action"), PROTOCOL_QOS)
        pub[f"report{j}"] = node.create_publisher(Int64MultiArray, robot_topic(j, "trial_report"), PROTOCOL_QOS)
        pub[f"policy{j}"] = node.create_publisher(Int64MultiArray, robot_topic(j, "policy"), LATCHED_QOS)
        pub[f"heartbeat{j}"] = node.create_publisher(Int64MultiArray, robot_topic(j, "heartbeat"), HEARTBEAT_QOS)
        node.create_subscription(Int64MultiArray, robot_topic(j, "action"),
                                 lambda m, j=j: real_actions.__setitem__(j, m) if theirs(m) else None, PROTOCOL_QOS)
        node.create_subscription(Int64MultiArray, robot_topic(j, "trial_report"),
                                 lambda m, j=j: real_reports.__setitem__(j, m) if theirs(m) else None, PROTOCOL_QOS)
    sent: dict[str, int] = {}

    def send(kind: str, topic: str, msg) -> None:
        if hasattr(msg, "data") and not isinstance(msg.data, str):
            ours[tuple(msg.data)] = True
            while len(ours) > 20000:
                ours.popitem(last=False)
        pub[topic].publish(msg)
        sent[kind] = sent.get(kind, 0) + 1

    def ints(values):
        return Int64MultiArray(data=[int(v) for v in values])

    def floats(values):
        return Float64MultiArray(data=[float(v) for v in values])

    executor = rclpy.executors.SingleThreadedExecutor()
    executor.add_node(node)
    deadline = time.monotonic() + seconds
    while not real_steps and not halted and time.monotonic() < deadline:   # inject once the run is going
        executor.spin_once(timeout_sec=0.05)
    history = []
    n = num_robots
    start_cells = [v for cell in game.decode_state(game.start_state) for v in cell]
    while not halted and time.monotonic() < deadline:
        for _ in range(500):                    # take in what came (our own messages too)
            executor.spin_once(timeout_sec=0.0)
        if not real_steps:
            time.sleep(0.01)
            continue
        latest_msg = real_steps[-1]
        try:
            latest = decode_step(game, latest_msg)
        except Exception:  # noqa: BLE001 - not the world's (ours, looped back)
            real_steps.pop()
            continue
        history.append(latest)
        history = history[-200:]
        trial, step = latest.trial, latest.step
        data = list(latest_msg.data)
        # --- /world/step: learners must drop all of these ---
        send("step_wrong_size", "step", floats(data[:5]))
        nan = list(data)
        nan[2 + 3 * n] = math.nan
        send("step_nan_reward", "step", floats(nan))
        off = list(data)
        off[2] = game.width + 3
        send("step_off_grid", "step", floats(off))
        bad_action = list(data)
        bad_action[2 + 2 * n] = 7
        send("step_action_out_of_range", "step", floats(bad_action))
        flag = list(data)
        flag[-2] = 1.0 - flag[-2]
        send("step_terminal_flag", "step", floats(flag))
        old = next((o for o in history if o.trial < trial - 1), None)
        if old is not None:
            send("step_stale", "step", encode_step(game, old))
        future = list(data)
        future[1] = step + FAR
        send("step_future_step", "step", floats(future))
        start = list(encode_step(game, StepLike.start(latest, trial + FAR, game.start_state, n)).data)
        send("step_future_trial", "step", floats(start))
        # Fakes that no timing can make possible: robot 0 jumps two cells or more.
        jumped = jump_away(game, latest.state)
        jump = list(data)                        # the next step, starting where robot 0 cannot be
        jump[1] = step + 1
        jump[2:2 + 2 * n] = [v for cell in game.decode_state(jump_away(game, latest.next_state)) for v in cell]
        jump[2 + 4 * n:2 + 6 * n] = [v for cell in game.decode_state(jumped) for v in cell]
        jump[-2] = float(game.is_terminal(jumped))
        send("step_does_not_continue", "step", floats(jump))
        teleport = list(data)                   # this step with an impossible next state
        teleport[2 + 4 * n:2 + 6 * n] = [v for cell in game.decode_state(jumped) for v in cell]
        teleport[-2] = float(game.is_terminal(jumped))
        send("step_impossible_outcome", "step", floats(teleport))
        send("step_duplicate", "step", floats(data))
        # --- /robot_j/action: the world must drop all of these ---
        for j in range(n):
            send("action_wrong_size", f"action{j}", ints([trial, step, j]))
            send("action_unknown_robot", f"action{j}", ints([trial, step, 5, 0, 0]))
            send("action_other_robot", f"action{j}", ints([trial, step, 1 - j, 0, 0]))
            send("action_out_of_range", f"action{j}", ints([trial, step, j, 9, 0]))
            if trial > 2:
                send("action_stale", f"action{j}", ints([trial - 2, 0, j, 0, 0]))
            send("action_future", f"action{j}", ints([trial, step + FAR, j, 0, 0]))
            send("action_negative", f"action{j}", ints([-1, step, j, 0, 0]))
            if j in real_actions:
                send("action_duplicate", f"action{j}", real_actions[j])
        # --- /robot_j/trial_report: the coordinator must drop all of these ---
        for j in range(n):
            report = list(real_reports[j].data) if j in real_reports else None
            send("report_wrong_size", f"report{j}", ints([trial, j, 1, 1, 0, -1, 0, 0, 0]))
            send("report_unknown_robot", f"report{j}", ints([trial, 7, 1, 1, 0, -1, 0, 0, 0, 1]))
            send("report_bad_proposal", f"report{j}", ints([trial, j, 1, 1, 0, 10 ** 9, 0, 0, 0, 1]))
            send("report_unknown_hello", f"report{j}", ints([0, j, 0, 0, 0, -1, 0, 0, 0, 424242]))
            send("report_wrong_instance", f"report{j}", ints([trial, j, 1, 1, 0, -1, 0, 0, 0, 424243]))
            if report is not None:
                instance = report[-1]
                if trial > 3:
                    send("report_stale", f"report{j}", ints([trial - 3, j, 1, 1, 0, -1, 0, 0, 0, instance]))
                send("report_future", f"report{j}", ints([trial + FAR, j, 1, 1, 0, -1, 0, 0, 0, instance]))
                send("report_duplicate", f"report{j}", real_reports[j])
        # --- coordinator topics: world and learners must drop these ---
        send("trial_start_wrong_size", "trial_start", ints([trial + 1, game.start_state]))
        send("trial_start_cells_mismatch", "trial_start", ints([trial + 1, game.start_state, 1, 1, 1, 1]))
        if trial > 5:
            send("trial_start_stale", "trial_start",
                 ints([trial - 5, game.start_state, *start_cells]))
        send("trial_start_future", "trial_start",
             ints([trial + FAR, game.start_state, *start_cells]))
        send("game_not_json", "game", String(data="{width: "))
        send("game_not_object", "game", String(data="[1, 2]"))
        send("game_different", "game", String(data=json.dumps({"width": 9})))
        send("halt_unknown_reason", "halt", String(data="please stop"))
        # --- heartbeats and policies ---
        send("world_heartbeat_malformed", "world_heartbeat", ints([0, 1, 2]))
        for j in range(n):
            send("heartbeat_wrong_size", f"heartbeat{j}", ints([j, 99]))
            send("heartbeat_other_robot", f"heartbeat{j}", ints([1 - j, 99, 0, 0, 0]))
            send("policy_odd_size", f"policy{j}", ints([trial, j, 3]))
            send("policy_other_robot", f"policy{j}", ints([trial, 1 - j]))
            send("policy_bad_state", f"policy{j}", ints([trial, j, 10 ** 9, 0]))
        time.sleep(ROUND_S)
    node.destroy_node()
    rclpy.try_shutdown()
    return sent


def jump_away(game, state: int) -> int:
    """``state`` with robot 0 moved to a cell at least two moves from its own."""
    cells = list(game.robot_cells(state))
    x, y = game.cell_of(cells[0])
    for candidate in range(game.num_cells):
        cx, cy = game.cell_of(candidate)
        if abs(cx - x) + abs(cy - y) >= 2 and candidate not in cells[1:]:
            cells[0] = candidate
            return game.encode_cells(cells)
    raise AssertionError("the grid is too small")


class StepLike:
    @staticmethod
    def start(like, trial: int, state: int, n: int):
        from liapq_ros.core.protocol import NO_ACTION, StepObservation

        return StepObservation(trial, 0, state, NO_ACTION, (0.0,) * n, state, False, False)


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "inject":
        import argparse

        parser = argparse.ArgumentParser()
        parser.add_argument("command")
        parser.add_argument("--seconds", type=float, default=120.0)
        args = parser.parse_args()
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        print(json.dumps(inject(args.seconds)))
    else:
        sys.exit(pytest.main([__file__, "-q"]))
