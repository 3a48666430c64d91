"""
Inject bad messages into a running graph until its coordinator halts.

Malformed and out-of-protocol messages on every topic of the graph, beside a real
training run.

It sends what a node must drop and count (wrong sizes, NaN, cells off the grid, stale and
future trials and steps, other robots' indices, unknown instances, messages that cannot
continue the lock step, foreign games and halt reasons, messages of another run and of
processes the coordinator did not take). It does not send what the
protocol cannot tell from the real thing without authentication (docs/reliability.md):
observations that are a possible next step, well-formed actions or reports for the
current step from the right robot, well-formed heartbeats, commands and halts.

    python test/message_injector.py [--seconds 120]

prints one JSON object: how many messages of each kind it sent. Used by
``test_reliability_messages.py``; the game is the tests' tiny one (``TINY_GAME``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from rosgraph_util import TINY_GAME  # noqa: E402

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
    from liapq_ros.messages import decode_step, decode_trial_start, encode_step, halt_text, parse_halt
    from liapq_ros.nodes.topics import (COORDINATOR_HEARTBEAT_TOPIC, GAME_TOPIC, HALT_TOPIC, HEARTBEAT_QOS,
                                        LATCHED_QOS, LATCHED_SUB_QOS, PROTOCOL_QOS, STEP_TOPIC, TRIAL_OUTCOME_TOPIC,
                                        TRIAL_START_TOPIC, WORLD_HEARTBEAT_TOPIC, robot_topic)

    values = resolve_node_parameters("coordinator", dict(parse_set_option(s) for s in TINY_GAME))
    game = game_from_parameters(values)
    from liapq_ros.lockstep.checks import protocol_parameters_json

    game_parameters = json.loads(protocol_parameters_json(values, 1))
    rclpy.init()
    node = rclpy.create_node("injector")
    from collections import OrderedDict

    from liapq_ros.messages import HALT_REASONS

    real_steps: list = []          # the world's observations, in order
    real_actions: dict[int, object] = {}
    real_reports: dict[int, object] = {}
    commands: list = []            # the coordinator's trial commands (its run, the processes it took)
    halted = []
    ours: OrderedDict = OrderedDict()       # what we sent lately: our own messages come back to us

    def theirs(msg) -> bool:
        return tuple(msg.data) not in ours

    def on_command(msg) -> None:
        if theirs(msg):
            try:
                commands.append(decode_trial_start(game, msg))
            except Exception:  # noqa: BLE001 - not the coordinator's
                pass

    def on_halt(msg) -> None:
        try:
            reason, run = parse_halt(msg.data)
        except Exception:  # noqa: BLE001 - one of ours
            return
        if reason in HALT_REASONS and commands and run == commands[-1].run:
            halted.append(reason)

    node.create_subscription(Float64MultiArray, STEP_TOPIC,
                             lambda m: real_steps.append(m) if theirs(m) else None, PROTOCOL_QOS)
    node.create_subscription(Int64MultiArray, TRIAL_START_TOPIC, on_command, LATCHED_SUB_QOS)
    # depth 20: our own bad halts must not overwrite the real one
    node.create_subscription(String, HALT_TOPIC, on_halt, LATCHED_SUB_QOS)
    pub = {
        "step": node.create_publisher(Float64MultiArray, STEP_TOPIC, PROTOCOL_QOS),
        "trial_start": node.create_publisher(Int64MultiArray, TRIAL_START_TOPIC, LATCHED_QOS),
        "game": node.create_publisher(String, GAME_TOPIC, LATCHED_QOS),
        "halt": node.create_publisher(String, HALT_TOPIC, LATCHED_QOS),
        "world_heartbeat": node.create_publisher(Int64MultiArray, WORLD_HEARTBEAT_TOPIC, HEARTBEAT_QOS),
        "coordinator_heartbeat": node.create_publisher(Int64MultiArray, COORDINATOR_HEARTBEAT_TOPIC, HEARTBEAT_QOS),
        "outcome": node.create_publisher(Float64MultiArray, TRIAL_OUTCOME_TOPIC, PROTOCOL_QOS),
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
    while (not real_steps or not commands) and not halted and time.monotonic() < deadline:   # once the run goes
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
            latest, world = decode_step(game, latest_msg)
        except Exception:  # noqa: BLE001 - not the world's (ours, looped back)
            real_steps.pop()
            continue
        history.append(latest)
        history = history[-200:]
        trial, step = latest.trial, latest.step
        data = list(latest_msg.data)
        run, learners = commands[-1].run, commands[-1].learners
        terminal_at, trial_end_at, world_at = 2 + 6 * n, 3 + 6 * n, 5 + 6 * n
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
        flag[terminal_at] = 1.0 - flag[terminal_at]
        send("step_terminal_flag", "step", floats(flag))
        old = next((o for o in history if o.trial < trial - 1), None)
        if old is not None:
            send("step_stale", "step", encode_step(game, old, world))
        future = list(data)
        future[1] = step + FAR
        send("step_future_step", "step", floats(future))
        start = list(encode_step(game, StepLike.start(latest, trial + FAR, game.start_state, n), world).data)
        send("step_future_trial", "step", floats(start))
        other_world = list(data)                # the next step as another world would send it
        other_world[1] = step + 1
        other_world[world_at] = 424242.0
        send("step_other_world", "step", floats(other_world))
        # Fakes that no timing can make possible: robot 0 jumps two cells or more.
        jumped = jump_away(game, latest.state)
        jump = list(data)                        # the next step, starting where robot 0 cannot be
        jump[1] = step + 1
        jump[2:2 + 2 * n] = [v for cell in game.decode_state(jump_away(game, latest.next_state)) for v in cell]
        jump[2 + 4 * n:2 + 6 * n] = [v for cell in game.decode_state(jumped) for v in cell]
        jump[terminal_at] = float(game.is_terminal(jumped))
        jump[trial_end_at] = jump[terminal_at]
        send("step_does_not_continue", "step", floats(jump))
        teleport = list(data)                   # this step with an impossible next state
        teleport[2 + 4 * n:2 + 6 * n] = [v for cell in game.decode_state(jumped) for v in cell]
        teleport[terminal_at] = float(game.is_terminal(jumped))
        teleport[trial_end_at] = teleport[terminal_at]
        send("step_impossible_outcome", "step", floats(teleport))
        send("step_duplicate", "step", floats(data))
        # --- /robot_j/action: the world must drop all of these ---
        for j in range(n):
            me = learners[j]
            send("action_wrong_size", f"action{j}", ints([trial, step, j]))
            send("action_unknown_robot", f"action{j}", ints([trial, step, 5, 0, 0, me]))
            send("action_other_robot", f"action{j}", ints([trial, step, 1 - j, 0, 0, me]))
            send("action_out_of_range", f"action{j}", ints([trial, step, j, 9, 0, me]))
            if trial > 2:
                send("action_stale", f"action{j}", ints([trial - 2, 0, j, 0, 0, me]))
            send("action_future", f"action{j}", ints([trial, step + FAR, j, 0, 0, me]))
            send("action_negative", f"action{j}", ints([-1, step, j, 0, 0, me]))
            send("action_other_learner", f"action{j}", ints([trial, step, j, 0, 0, 424242]))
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
        taken = [run, world, *learners]
        send("trial_start_wrong_size", "trial_start", ints([trial + 1, game.start_state]))
        send("trial_start_cells_mismatch", "trial_start", ints([trial + 1, game.start_state, 1, 1, 1, 1, 0, *taken]))
        if trial > 5:
            send("trial_start_stale", "trial_start", ints([trial - 5, game.start_state, *start_cells, 0, *taken]))
        send("trial_start_future", "trial_start", ints([trial + FAR, game.start_state, *start_cells, 0, *taken]))
        send("trial_start_other_run", "trial_start",
             ints([trial + 1, game.start_state, *start_cells, 0, run + 1, world, *learners]))
        send("game_not_json", "game", String(data="{width: "))
        send("game_not_object", "game", String(data="[1, 2]"))
        send("game_no_run", "game", String(data=json.dumps({"width": 9})))
        send("game_other_run", "game", String(data=json.dumps(dict(game_parameters, run=run + 1))))
        send("halt_not_json", "halt", String(data="please stop"))
        send("halt_unknown_reason", "halt", String(data=halt_text("please stop", run)))
        send("halt_other_run", "halt", String(data=halt_text("max_trials", run + 1)))
        send("outcome_other_world", "outcome", floats([trial, 2, 3, 1, 0, -0.1, 424242]))
        # --- heartbeats and policies ---
        send("world_heartbeat_malformed", "world_heartbeat", ints([0, 1, 2]))
        send("world_heartbeat_other_run", "world_heartbeat", ints([424242, 0, 0, 0, 0, run + 1]))
        send("coordinator_heartbeat_malformed", "coordinator_heartbeat", ints([0]))
        for j in range(n):
            send("heartbeat_wrong_size", f"heartbeat{j}", ints([j, 99]))
            send("heartbeat_other_robot", f"heartbeat{j}", ints([1 - j, 99, 0, 0, 0, run]))
            # An earlier learner for robot j, but of another run: robot j's learner must not give way.
            send("heartbeat_other_run", f"heartbeat{j}", ints([j, 4242, 0, 0, 0, run + 1]))
            send("policy_even_size", f"policy{j}", ints([trial, j, learners[j], 3]))
            send("policy_other_robot", f"policy{j}", ints([trial, 1 - j, learners[j]]))
            send("policy_bad_state", f"policy{j}", ints([trial, j, learners[j], 10 ** 9, 0]))
            send("policy_other_learner", f"policy{j}", ints([trial, j, 424242]))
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


def main(argv=None) -> int:
    """Inject until the halt (or the time limit) and print what was sent."""
    parser = argparse.ArgumentParser(description="Publish bad messages on every topic of a running graph.")
    parser.add_argument("--seconds", type=float, default=120.0, help="give up after this long")
    args = parser.parse_args(argv)
    print(json.dumps(inject(args.seconds)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
