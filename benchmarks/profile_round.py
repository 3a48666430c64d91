#!/usr/bin/env python3
"""
Where a lock-step round's CPU time goes in each node, without the middleware's transport.

The three protocol machines (``liapq_ros.lockstep``) run a training in one process, as
``test/test_lockstep.py`` drives them, and every message between them takes the path it
takes in the graph's nodes: the lock-step messages (observations, actions, reports) are
written and read as their serialized bytes (``messages.RawArray``: "encode", "decode"),
a trial command is built as a std_msgs message, serialized and deserialized by rclpy's
type support (the CDR bytes DDS carries; ``rclpy.init`` is not needed), and decoded; then
each message is given to the receiving machine (``--objects``: every message as a std_msgs
message object, serialized and deserialized, as the nodes did before; it runs on older
trees too, for a comparison). Each stage is timed per node (thread CPU time, so a loaded
machine does not count); the per-round figures are the node's time divided by the
rounds of the run (observations sent + trials: each trial adds the round of its reports
and its command). What it cannot see: the DDS
write and delivery inside ``publish`` and the executor's wake-ups (``py-spy record
--native`` on a running graph shows those, docs/benchmarks.md) and the timers.

    python benchmarks/profile_round.py [--params-file config/paper_p099.yaml] [--set algorithm=iapq]
                                       [--trials 1500] [--objects]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict, deque
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


class Clock:
    """CPU seconds spent per (node, stage): thread time, so that other processes on the machine do not count."""

    def __init__(self):
        self.spent: dict[tuple[str, str], float] = defaultdict(float)

    def time(self, node: str, stage: str, fn, *args):
        t0 = time.thread_time()
        try:
            return fn(*args)
        finally:
            self.spent[node, stage] += time.thread_time() - t0


def profile(values_by_role: dict, max_trials: int, objects: bool = False) -> dict:
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float64MultiArray, Int64MultiArray

    from liapq_ros import messages as m
    from liapq_ros.core.learner import make_learner
    from liapq_ros.core.parameters import budget_from_parameters, game_from_parameters, learner_config_from_parameters
    from liapq_ros.core.protocol import ActionReply
    from liapq_ros.core.referee import TrialReferee
    from liapq_ros.lockstep.checks import protocol_parameters_json
    from liapq_ros.lockstep.coordinator import CoordinatorProtocol, Finish, Halt, StartTrial
    from liapq_ros.lockstep.learner import CLAIM_PERIOD_S, LearnerProtocol
    from liapq_ros.lockstep.world import WorldProtocol

    run, world_id = 900, 500
    wv, lvs, cv = values_by_role["world"], values_by_role["learners"], values_by_role["coordinator"]
    game = game_from_parameters(wv)
    n = game.num_robots
    clock = Clock()
    queue: deque = deque()
    world = WorldProtocol(game, wv, instance=world_id)
    learners = [LearnerProtocol(game, make_learner(game, learner_config_from_parameters(lvs[j], j)), lvs[j],
                                instance=100 + j, started_ns=j, started_at=0.0) for j in range(n)]
    referee = TrialReferee(game, cv["algorithm"], budget_from_parameters(cv), verification_trials=cv[
        "verification_trials"])
    coordinator = CoordinatorProtocol(game, referee, cv, run=run)
    done = []

    def wire(node: str, msg, cls):
        data = clock.time(node, "serialize", serialize_message, msg)
        return data, cls

    def take(node: str, wired):
        data, cls = wired
        return clock.time(node, "deserialize", deserialize_message, data, cls)

    if objects:         # the message objects' path (also in trees without RawArray)
        def encode_action(reply, instance):
            return wire("learner", m.encode_action(reply, instance), Int64MultiArray)

        def encode_report(report, instance):
            return wire("learner", m.encode_report(report, instance), Int64MultiArray)

        def encode_step(obs, world):
            return wire("world", m.encode_step(game, obs, world), Float64MultiArray)

        def decode_step(wired):
            return m.decode_step(game, take("learner", wired))

        def decode_action(game, wired):
            return m.decode_action(game, take("world", wired))

        def decode_report(game, wired):
            return m.decode_report(game, take("coordinator", wired))
    else:
        encode_action, encode_report, decode_action, decode_report = (
            m.encode_action_raw, m.encode_report_raw, m.decode_action_raw, m.decode_report_raw)
        encode_step, decode_step = m.step_codec(game).encode_raw, m.step_codec(game).decode_raw
    sent = [0]

    def coordinator_outputs(outputs) -> None:
        for output in outputs:
            if isinstance(output, StartTrial):
                msg = clock.time("coordinator", "encode", m.encode_trial_start, game, coordinator.command(output))
                queue.append(("trial_start", wire("coordinator", msg, Int64MultiArray)))
            elif isinstance(output, Halt):
                queue.append(("halt", output.reason))
            elif isinstance(output, Finish):
                done.append(output)

    def learner_answer(j: int, answer) -> None:
        if answer is None:
            return
        if isinstance(answer.reply, ActionReply):
            queue.append(("action", j, clock.time("learner", "encode", encode_action, answer.reply, 100 + j)))
        else:
            queue.append(("report", j, clock.time("learner", "encode", encode_report, answer.reply, 100 + j)))
            if answer.publish_policy:
                queue.append(("policy", j, answer.reply.trial, learners[j].learner.policy_table()))

    def observation(obs) -> None:
        if obs is not None:
            sent[0] += 1
            queue.append(("step", clock.time("world", "encode", encode_step, obs, world_id)))

    text = protocol_parameters_json(cv, run)
    world.on_game_parameters(text)
    for learner in learners:
        learner.on_game_parameters(text)
    coordinator.on_presence([], True, 0.0)
    coordinator.on_world_heartbeat(world_id, 0.0, run)
    for j, learner in enumerate(learners):
        coordinator.on_learner_heartbeat(j, learner.instance, CLAIM_PERIOD_S, run)
        coordinator_outputs(coordinator.on_report(j, learner.hello(True, CLAIM_PERIOD_S), learner.instance,
                                                  CLAIM_PERIOD_S))
    t_start = time.perf_counter()
    coordinator_outputs(coordinator.on_timer(True, CLAIM_PERIOD_S))
    while queue and not done:
        kind, *body = queue.popleft()
        if kind == "trial_start":
            for j, learner in enumerate(learners):
                command = clock.time("learner", "decode", m.decode_trial_start, game, take("learner", body[0]))
                learner_answer(j, clock.time("learner", "protocol+learn", learner.on_trial_start, command))
            command = clock.time("world", "decode", m.decode_trial_start, game, take("world", body[0]))
            observation(clock.time("world", "protocol+simulate", world.on_trial_start, command, True, 0.0))
        elif kind == "step":
            for j, learner in enumerate(learners):
                obs, sender = clock.time("learner", "decode", decode_step, body[0])
                learner_answer(j, clock.time("learner", "protocol+learn", learner.on_step, obs, sender))
        elif kind == "action":
            j, wired = body
            reply, instance = clock.time("world", "decode", decode_action, game, wired)
            observation(clock.time("world", "protocol+simulate", world.on_action, j, reply, 0.0, instance))
        elif kind == "report":
            j, wired = body
            report, instance = clock.time("coordinator", "decode", decode_report, game, wired)
            coordinator_outputs(clock.time("coordinator", "protocol+decide", coordinator.on_report, j, report,
                                           instance, 0.0))
        elif kind == "policy":
            j, trial, table = body
            coordinator_outputs(coordinator.on_policy(j, trial, j, table, 0.0, 100 + j))
        elif kind == "halt":
            break
        if referee.trials_recorded >= max_trials:
            break
    wall = time.perf_counter() - t_start
    steps, trials = referee.iterations, referee.trials_recorded
    return {"steps": steps, "trials": trials, "observations": sent[0], "rounds": sent[0] + trials, "wall_s": wall,
            "spent": dict(clock.spent), "learners": n}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--params-file", action="append", default=None)
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    parser.add_argument("--trials", type=int, default=1500)
    parser.add_argument("--objects", action="store_true", help="std_msgs message objects for every message")
    args = parser.parse_args(argv)

    from liapq_ros.core.parameters import parse_set_option
    from liapq_ros.core.scenario import scenario_from_files

    files = args.params_file or [str(REPO / "config" / "paper_p099.yaml")]
    overrides = [parse_set_option(s) for s in args.set]
    scenario = scenario_from_files(files, overrides)
    values = {"world": scenario.world, "learners": scenario.learners, "coordinator": scenario.coordinator}
    result = profile(values, args.trials, args.objects)
    rounds = result["rounds"]
    print(f"{result['steps']} steps, {result['trials']} trials, {result['observations']} observations sent, "
          f"{rounds} rounds in {result['wall_s']:.2f} s (one process, no DDS); CPU per round, microseconds:")
    by_node: dict[str, float] = defaultdict(float)
    for (node, stage), seconds in sorted(result["spent"].items()):
        per_round = 1e6 * seconds / rounds
        by_node[node] += per_round
        print(f"  {node:12s} {stage:18s} {per_round:8.1f}")
    for node, total in by_node.items():
        print(f"  {node:12s} {'total':18s} {total:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
