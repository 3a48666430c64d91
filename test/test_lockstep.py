"""
The lock-step protocol machines without ROS (``liapq_ros.lockstep``).

Driven together in one process they give the in-process engine's run, bit for bit; one
by one, each accepts, answers, resends, aborts and halts as docs/reliability.md says.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from liapq_ros.core.engine import Engine, RunConfig
from liapq_ros.core.errors import ParameterError
from liapq_ros.core.learner import make_learner
from liapq_ros.core.parameters import (COORDINATOR, LEARNER, WORLD, budget_from_parameters, game_from_parameters,
                                       learner_config_from_parameters, resolve_node_parameters)
from liapq_ros.core.protocol import ActionReply, TrialReport
from liapq_ros.core.referee import TrialReferee
from liapq_ros.lockstep.checks import protocol_parameters_json, start_observation
from liapq_ros.lockstep.coordinator import (FINAL_POLICY_TIMEOUT_S, CoordinatorPhase, CoordinatorProtocol, Finish,
                                            Halt, StartTrial)
from liapq_ros.lockstep.learner import CLAIM_PERIOD_S, LearnerPhase, LearnerProtocol
from liapq_ros.lockstep.membership import NOT_TAKEN_AFTER_S, REPLACE_SILENT_AFTER_S, TrialCommand
from liapq_ros.lockstep.world import MAX_EARLY_ACTIONS, RESEND_AFTER_S, WorldPhase, WorldProtocol

TINY = {"width": 3, "height": 3, "starts": [0, 0, 2, 0], "goals": [2, 2, 0, 2], "seed": 1}
#: The identities of the machines below: the coordinator's run, the world's and the learners' processes.
RUN, WORLD_ID, LEARNER_IDS = 900, 500, (7, 8)


def values_of(role: str, **extra) -> dict:
    return resolve_node_parameters(role, {**TINY, **extra})


class Graph:
    """
    The three machines wired by a FIFO of messages, as the topics would carry them.

    A trial command reaches the learners before the world (their first actions then come
    before the world has the command), or the world first (``world_first``). With
    ``lose_first_actions`` robot 0's first action of every that many trials is lost once
    (as before its subscriber matched): the run stalls until the world's timer says step 0
    (now for the first time) and the learner answers it with its cached reply.
    """

    def __init__(self, world_first: bool = False, lose_first_actions: int = 0, **extra):
        self.world_first = world_first
        self.lose_first_actions = lose_first_actions
        self.lost: set[int] = set()
        self.world_values = values_of(WORLD, **extra)
        coordinator_only = ("max_trials", "evaluation_interval", "verification_trials", "deployment_episodes")
        learner_extra = {k: v for k, v in extra.items() if k not in coordinator_only}
        self.learner_values = values_of(LEARNER, **learner_extra)
        self.coordinator_values = values_of(COORDINATOR, **extra)
        self.game = game = game_from_parameters(self.world_values)
        self.world = WorldProtocol(game, self.world_values, instance=WORLD_ID, on_started=self.started)
        self.learners = [
            LearnerProtocol(game, make_learner(game, learner_config_from_parameters(self.learner_values, j)),
                            self.learner_values, instance=100 + j, started_ns=j, started_at=0.0,
                            on_learning_over=lambda trial, j=j: self.final_policy(j, trial))
            for j in range(game.num_robots)]
        referee = TrialReferee(game, self.coordinator_values["algorithm"],
                               budget_from_parameters(self.coordinator_values),
                               verification_trials=self.coordinator_values["verification_trials"])
        self.coordinator = CoordinatorProtocol(game, referee, self.coordinator_values, run=RUN)
        self.queue: deque = deque()
        self.observations = 0
        self.step_0s = 0
        self.summary = None
        self.now = 0.0

    def start(self) -> None:
        text = protocol_parameters_json(self.coordinator_values, RUN)
        self.world.on_game_parameters(text)
        for learner in self.learners:
            learner.on_game_parameters(text)
        self.coordinator.on_presence([], True, self.now)
        self.coordinator.on_world_heartbeat(WORLD_ID, self.now, RUN)
        self.now = CLAIM_PERIOD_S
        for j, learner in enumerate(self.learners):
            self.coordinator.on_learner_heartbeat(j, learner.instance, self.now, RUN)
            self.coordinator_outputs(self.coordinator.on_report(j, learner.hello(True, self.now), learner.instance,
                                                                self.now))
        self.coordinator_outputs(self.coordinator.on_timer(True, self.now))

    def coordinator_outputs(self, outputs) -> None:
        for output in outputs:
            if isinstance(output, StartTrial):
                self.queue.append(("trial_start", self.coordinator.command(output)))
            elif isinstance(output, Halt):
                self.queue.append(("halt", output.reason))
            elif isinstance(output, Finish):
                self.summary = output.summary

    def final_policy(self, j: int, trial: int) -> None:
        """Publish learner j's final policy, as a learner node does when learning is over."""
        self.queue.append(("policy", j, trial, self.learners[j].learner.policy_table()))

    def learner_answer(self, j: int, answer) -> None:
        if answer is None:
            return
        if isinstance(answer.reply, ActionReply):
            reply = answer.reply
            if (self.lose_first_actions and j == 0 and reply.step == 0 and reply.trial % self.lose_first_actions == 0
                    and reply.trial not in self.lost):
                self.lost.add(reply.trial)
                return
            self.queue.append(("action", j, answer.reply))
        else:
            self.queue.append(("report", j, answer.reply))
            if answer.publish_policy:
                self.queue.append(("policy", j, answer.reply.trial, self.learners[j].learner.policy_table()))

    def run(self, limit: int = 10_000_000) -> None:
        for _ in range(limit):
            if not self.queue:
                if self.coordinator.done:
                    return
                self.now += 2 * RESEND_AFTER_S      # stalled: the world's timer
                self.observation(self.world.on_timer(True, True, self.now))
                if not self.queue:
                    raise AssertionError("the run stalled")
            kind, *body = self.queue.popleft()
            if kind == "trial_start":
                command = body[0]
                if self.world_first:
                    self.observation(self.world.on_trial_start(command, True, self.now))
                for j, learner in enumerate(self.learners):
                    self.learner_answer(j, learner.on_trial_start(command))
                if not self.world_first:
                    self.observation(self.world.on_trial_start(command, True, self.now))
            elif kind == "step":
                for j, learner in enumerate(self.learners):
                    self.learner_answer(j, learner.on_step(body[0], WORLD_ID))
            elif kind == "action":
                self.observation(self.world.on_action(body[0], body[1], self.now, 100 + body[0]))
            elif kind == "report":
                self.coordinator_outputs(self.coordinator.on_report(body[0], body[1], 100 + body[0], self.now))
            elif kind == "policy":
                j, trial, table = body
                self.coordinator_outputs(self.coordinator.on_policy(j, trial, j, table, self.now, 100 + j))
            elif kind == "outcome":
                self.coordinator_outputs(self.coordinator.on_trial_outcome(body[0], self.now, WORLD_ID))
            elif kind == "halt":
                self.world.on_halt(body[0], RUN)
                for j, learner in enumerate(self.learners):
                    if learner.on_halt(body[0], RUN) and not learner.deploying:
                        self.final_policy(j, learner.last_reported_trial)
        raise AssertionError("the run did not end")

    def started(self, start) -> None:
        """Take the start of a trial, whose step 0 the world does not send (the world node's hook)."""
        assert start.step == 0
        if start.trial_end:
            self.queue.append(("outcome", self.world.simulation.outcome))

    def observation(self, obs) -> None:
        if obs is not None:
            self.observations += 1
            self.step_0s += obs.step == 0
            self.queue.append(("step", obs))
            if obs.trial_end:       # the world node publishes the trial's outcome with it
                self.queue.append(("outcome", self.world.simulation.outcome))


PAPER_RULE = {"labeling": "paper", "verification_trials": 0, "deployment_episodes": 0}


@pytest.mark.parametrize("extra", [{"algorithm": "liapq"}, {"algorithm": "liapq", "evaluation_interval": 50},
                                   {"algorithm": "iapq", "max_trials": 120},
                                   {"algorithm": "liapq", **PAPER_RULE},
                                   {"algorithm": "liapq", "evaluation_interval": 50, **PAPER_RULE},
                                   {"algorithm": "liapq", "world_first": True},
                                   {"algorithm": "liapq", "lose_first_actions": 7}])
def test_the_machines_driven_together_give_the_engines_run(extra):
    graph = Graph(**extra)
    graph.start()
    graph.run()
    # Every observation sent is a step of the game (or a solved stop), or step 0 said again
    # because a first action was lost; the learners answer it from their cache.
    lost = len(graph.lost)
    assert graph.world.resent == graph.step_0s == lost and (lost > 5) == bool(graph.lose_first_actions)
    assert graph.world.steps_published == graph.observations - lost > 0
    assert graph.learners[0].resent == graph.learners[1].resent == lost
    assert graph.coordinator.phase is CoordinatorPhase.DONE and graph.world.phase is WorldPhase.HALTED
    assert all(learner.phase is LearnerPhase.HALTED for learner in graph.learners)
    configs = tuple(learner_config_from_parameters(graph.learner_values, j) for j in range(graph.game.num_robots))
    engine = Engine(RunConfig(graph.game, configs, world_seed=TINY["seed"],
                              max_trial_steps=graph.world_values["max_trial_steps"],
                              budget=budget_from_parameters(graph.coordinator_values),
                              verification_trials=graph.coordinator_values["verification_trials"],
                              deployment_episodes=graph.coordinator_values["deployment_episodes"]))
    result = engine.run()
    deployed = bool(graph.coordinator_values["deployment_episodes"])
    ours, theirs = graph.coordinator.referee.records, result.referee.records
    assert len(ours) == len(theirs) > 50
    for a, b in zip(ours, theirs):      # v_pi_start: nan unless evaluated, and nan != nan
        assert (a.trial, a.start_state, a.length, a.iterations, a.solved_states, a.start_state_solved) == \
               (b.trial, b.start_state, b.length, b.iterations, b.solved_states, b.start_state_solved)
        assert a.v_pi_start == b.v_pi_start or (np.isnan(a.v_pi_start) and np.isnan(b.v_pi_start))
    for mine, engines in zip(graph.learners, result.learners):
        assert sorted(mine.learner.records) == sorted(engines.records)
        for state, record in engines.records.items():
            assert np.array_equal(mine.learner.records[state].q, record.q)
        if not deployed:        # a deployed team draws from its deployment streams afterwards
            assert mine.learner.rng.bit_generator.state == engines.rng.bit_generator.state
    if not deployed:
        assert graph.world.simulation.rng.bit_generator.state == engine.world.rng.bit_generator.state
    expected = result.summary.to_json_dict()
    summary = graph.summary.to_json_dict()
    for key in ("halted", "halt_reason", "trials", "iterations", "v_pi_start", "known_states", "solved_states",
                "verification_trials", "verification_failures", "verification_steps", "deployment"):
        assert summary[key] == expected[key], key
    assert (summary["deployment"] is not None) == deployed


# --------------------------------------------------------------------------------------
def command(trial: int, start_state: int, kind=None, learners=LEARNER_IDS) -> TrialCommand:
    """Return a trial command of run RUN for world WORLD_ID and the learners LEARNER_IDS."""
    from liapq_ros.core.protocol import TrialKind

    return TrialCommand(trial, start_state, TrialKind.LEARN if kind is None else kind, RUN, WORLD_ID, learners)


# --------------------------------------------------------------------------------------
# The world
# --------------------------------------------------------------------------------------
def world_with_game():
    world = WorldProtocol(game_from_parameters(values_of(WORLD)), values_of(WORLD), instance=WORLD_ID)
    assert world.phase is WorldPhase.WAITING_FOR_GAME
    world.on_game_parameters(protocol_parameters_json(values_of(COORDINATOR), RUN))
    assert world.phase is WorldPhase.IDLE
    return world


def test_the_world_starts_a_commanded_trial_once_every_learner_is_ready_and_does_not_send_its_step_0():
    started = []
    world = world_with_game()
    world.on_started = started.append
    assert world.on_trial_start(command(1, world.game.start_state), ready=False, now=0.0) is None
    assert world.phase is WorldPhase.STARTING
    assert world.on_timer(ready=False, all_present=True, now=0.1) is None
    assert world.on_timer(ready=True, all_present=True, now=0.2) is None          # started: step 0 is not sent
    assert world.phase is WorldPhase.STEPPING and world.steps_published == 0
    (obs,) = started
    assert obs == start_observation(world.game, 1, world.game.start_state)      # what the learners build
    assert world.observation == obs


def test_the_world_takes_one_action_per_robot_for_the_current_step_and_then_steps():
    world = world_with_game()
    assert world.on_trial_start(command(1, world.game.start_state), ready=True, now=0.0) is None
    obs = world.observation
    first = LEARNER_IDS[0]
    assert world.on_action(0, ActionReply(1, 0, 1, 0, False), now=0.0, instance=first) is None  # robot 1 on 0's topic
    assert world.on_action(0, ActionReply(1, 5, 0, 0, False), now=0.0, instance=first) is None  # another step
    assert world.on_action(0, ActionReply(1, 0, 0, 0, False), now=0.0, instance=first) is None
    assert world.on_action(0, ActionReply(1, 0, 0, 1, False), now=0.0, instance=first) is None  # a second answer
    assert world.drops.out_of_protocol == 3
    nxt = world.on_action(1, ActionReply(1, 0, 1, 1, False), now=0.0, instance=LEARNER_IDS[1])
    assert (nxt.trial, nxt.step, nxt.state) == (1, 1, obs.next_state) and nxt.has_transition
    assert world.steps_published == 1


def test_the_world_keeps_first_actions_that_come_before_its_command_and_takes_the_commanded_learners_only():
    world = world_with_game()
    s0 = world.game.start_state
    assert world.on_action(0, ActionReply(1, 0, 0, 2, False), now=0.0, instance=LEARNER_IDS[0]) is None
    assert world.on_action(0, ActionReply(1, 0, 0, 2, False), now=0.0, instance=LEARNER_IDS[0]) is None  # again
    assert world.on_action(1, ActionReply(1, 0, 1, 3, False), now=0.0, instance=99) is None      # not the named one
    assert world.drops.out_of_protocol == 1
    assert world.on_trial_start(command(1, s0), ready=True, now=0.0) is None      # robot 1's action is missing
    assert world.drops.foreign == 1 and world.replies[0] == ActionReply(1, 0, 0, 2, False)
    nxt = world.on_action(1, ActionReply(1, 0, 1, 3, False), now=0.0, instance=LEARNER_IDS[1])
    assert (nxt.trial, nxt.step) == (1, 1) and world.simulation.game.decode_action(nxt.joint_action) == (2, 3)
    # Both first actions before the command: the command starts the trial and steps at once.
    world.on_trial_start(command(2, s0), ready=True, now=0.0)                    # aborts trial 1
    for robot in (0, 1):
        assert world.on_action(robot, ActionReply(3, 0, robot, 1, False), now=0.0,
                               instance=LEARNER_IDS[robot]) is None
    assert world.on_trial_start(command(3, s0), ready=True, now=0.0).step == 1
    # At most MAX_EARLY_ACTIONS per robot: the lowest trials stay.
    for trial in range(10, 10 + MAX_EARLY_ACTIONS + 2):
        world.on_action(0, ActionReply(trial, 0, 0, 0, False), now=0.0, instance=LEARNER_IDS[0])
    assert sorted(k[1] for k in world.early) == list(range(10, 10 + MAX_EARLY_ACTIONS))


def test_the_world_says_an_overdue_observation_again_but_not_while_a_learner_is_missing():
    world = world_with_game()
    assert world.on_trial_start(command(1, world.game.start_state), ready=True, now=10.0) is None
    obs = world.observation                                                    # step 0, not sent yet
    assert world.on_timer(ready=True, all_present=True, now=10.0 + RESEND_AFTER_S / 2) is None
    assert world.on_timer(ready=False, all_present=False, now=10.0 + 2 * RESEND_AFTER_S) is None
    assert world.on_timer(ready=True, all_present=True, now=10.0 + 2 * RESEND_AFTER_S) == obs   # overdue: sent
    assert world.resent == 1 and world.steps_published == 0
    world.on_presence([0], all_present=False, ready=False, now=20.0)
    assert world.paused
    assert world.on_presence([], all_present=True, ready=True, now=20.5) is None and not world.paused
    assert world.on_timer(ready=True, all_present=True, now=20.5) == obs      # at once when everyone is back


def test_the_world_takes_only_the_next_trial_and_a_new_command_aborts_the_trial_in_progress():
    world = world_with_game()
    world.on_trial_start(command(1, world.game.start_state), ready=True, now=0.0)
    assert world.on_trial_start(command(3, world.game.start_state), ready=True, now=0.0) is None
    assert world.drops.out_of_protocol == 1 and world.observation.trial == 1
    world.on_trial_start(command(2, world.game.start_state), ready=True, now=0.0)
    assert world.observation.trial == 2 and world.aborted_trials == 1


def test_the_world_halts_on_a_known_reason_only():
    world = world_with_game()
    assert not world.on_halt("please stop", RUN) and world.drops.malformed == 1
    assert world.on_halt("max_trials", RUN) and world.phase is WorldPhase.HALTED
    assert not world.on_halt("max_trials", RUN)


def test_a_different_game_is_refused_before_the_run_and_another_coordinator_is_foreign_after():
    import json

    from liapq_ros.core.parameters import game_signature

    world = WorldProtocol(game_from_parameters(values_of(WORLD)), values_of(WORLD), instance=WORLD_ID)
    other = protocol_parameters_json(values_of(COORDINATOR, width=4), RUN + 1)
    with pytest.raises(ParameterError, match="width"):
        world.on_game_parameters(other)
    world.on_game_parameters("{not json")
    world.on_game_parameters(json.dumps(game_signature(values_of(COORDINATOR))))     # no run id
    assert world.drops.malformed == 2 and not world.game_checked
    world.on_game_parameters(protocol_parameters_json(values_of(COORDINATOR), RUN))
    assert world.game_checked and world.run == RUN
    world.on_trial_start(command(1, world.game.start_state), ready=True, now=0.0)
    world.on_game_parameters(other)                                     # joined: another run is foreign
    assert world.run == RUN and world.drops.foreign == 1 and world.drops.out_of_protocol == 0


def test_before_its_first_trial_the_world_follows_the_coordinator_it_heard_last():
    world = world_with_game()
    world.on_game_parameters(protocol_parameters_json(values_of(COORDINATOR), RUN + 1))    # a restarted coordinator
    assert world.run == RUN + 1
    assert world.on_trial_start(command(1, world.game.start_state), ready=True, now=0.0) is None   # the old run's
    assert world.drops.foreign == 1


def test_the_world_takes_only_its_runs_commands_for_itself_and_actions_of_the_learners_named():
    world = WorldProtocol(game_from_parameters(values_of(WORLD)), values_of(WORLD), instance=WORLD_ID)
    s0 = world.game.start_state
    assert world.on_trial_start(command(1, s0), ready=True, now=0.0) is None     # before the game: kept
    assert world.on_halt("max_trials", RUN + 1) is False                         # likewise
    assert world.on_game_parameters(protocol_parameters_json(values_of(COORDINATOR), RUN), ready=True, now=0.0) \
        is None
    assert world.observation.trial == 1 and not world.halted                     # played back: the halt is foreign
    assert world.drops.foreign == 1
    other_world = TrialCommand(2, s0, run=RUN, world=WORLD_ID + 1, learners=LEARNER_IDS)
    assert world.on_trial_start(other_world, ready=True, now=0.0) is None        # the coordinator took another world
    assert world.phase is WorldPhase.IDLE                                        # this one stops its trial
    world.on_trial_start(command(3, s0), ready=True, now=0.0)
    assert world.on_action(0, ActionReply(3, 0, 0, 0, False), now=0.0, instance=99) is None     # not robot 0's
    assert world.drops.foreign == 2 and world.replies == [None, None]
    world.on_action(0, ActionReply(3, 0, 0, 0, False), now=0.0, instance=LEARNER_IDS[0])
    assert world.on_action(1, ActionReply(3, 0, 1, 0, False), now=0.0, instance=LEARNER_IDS[1]).step == 1
    assert not world.on_halt("max_trials", RUN + 1) and world.on_halt("max_trials", RUN)


# --------------------------------------------------------------------------------------
# A learner
# --------------------------------------------------------------------------------------
def ready_learner(robot: int = 0) -> LearnerProtocol:
    values = values_of(LEARNER)
    game = game_from_parameters(values)
    learner = LearnerProtocol(game, make_learner(game, learner_config_from_parameters(values, robot)), values,
                              instance=LEARNER_IDS[robot], started_ns=1000, started_at=0.0)
    assert learner.phase is LearnerPhase.JOINING
    assert learner.hello(True, now=CLAIM_PERIOD_S) is None                    # the game is not checked yet
    learner.on_game_parameters(protocol_parameters_json(values_of(COORDINATOR), RUN))
    assert learner.hello(True, now=CLAIM_PERIOD_S / 2) is None                # still claiming its robot
    assert learner.hello(False, now=CLAIM_PERIOD_S) is None                   # the peers are not matched
    hello = learner.hello(True, now=CLAIM_PERIOD_S)
    assert isinstance(hello, TrialReport) and hello.trial == 0 and learner.phase is LearnerPhase.READY
    return learner


def test_a_learner_answers_a_command_with_its_first_action_and_takes_no_step_0_from_the_world():
    learner = ready_learner()
    world = world_with_game()
    world.on_trial_start(command(1, world.game.start_state), ready=True, now=0.0)
    step0 = world.observation
    assert learner.on_step(step0, WORLD_ID) is None                   # before its command: not a trial's start
    assert learner.drops.out_of_protocol == 0 and learner.drops.foreign == 1     # no trial's world yet
    answer = learner.on_trial_start(command(1, world.game.start_state))
    assert isinstance(answer.reply, ActionReply) and (answer.reply.trial, answer.reply.step) == (1, 0)
    assert learner.phase is LearnerPhase.IN_TRIAL and learner.last_obs == step0
    assert learner.on_trial_start(command(1, world.game.start_state)) is None      # not the next command
    assert learner.drops.out_of_protocol == 1
    future = type(step0)(**{**step0.__dict__, "trial": 5})
    assert learner.on_step(future, WORLD_ID) is None and learner.drops.out_of_protocol == 2   # not commanded


def test_a_learner_answers_a_repeat_with_its_cached_reply_and_drops_what_does_not_continue():
    learner = ready_learner()
    world = world_with_game()
    first = learner.on_trial_start(command(1, world.game.start_state))
    world.on_trial_start(command(1, world.game.start_state), ready=True, now=0.0)
    step0 = world.on_timer(ready=True, all_present=True, now=2 * RESEND_AFTER_S)     # overdue: the world sends it
    again = learner.on_step(step0, WORLD_ID)
    assert again.repeated and again.reply == first.reply and learner.resent == 1
    other_action = ActionReply(1, 0, 1, (first.reply.action + 1) % 4, False)
    nxt = world.on_action(1, other_action, now=0.0, instance=LEARNER_IDS[1])
    nxt = world.on_action(0, first.reply, now=0.0, instance=LEARNER_IDS[0])
    answer = learner.on_step(nxt, WORLD_ID)
    assert answer is not None and not answer.repeated
    iterations = learner.learner.stats.iterations
    assert learner.on_step(nxt, WORLD_ID).repeated
    assert learner.learner.stats.iterations == iterations     # nothing learned twice
    jumped = type(nxt)(**{**nxt.__dict__, "step": nxt.step + 2})
    assert learner.on_step(jumped, WORLD_ID) is None and learner.drops.out_of_protocol == 1


def test_a_learner_gives_way_to_an_earlier_one_for_its_robot():
    learner = ready_learner()
    learner.on_own_heartbeat(learner.instance, learner.started_ns)          # its own
    learner.on_own_heartbeat(99, learner.started_ns + 1)                    # a later one gives way
    with pytest.raises(ParameterError, match="already controlled"):
        learner.on_own_heartbeat(98, learner.started_ns - 1)


def test_a_learner_halts_once():
    learner = ready_learner()
    assert not learner.on_halt("bye", RUN) and learner.drops.malformed == 1
    assert not learner.on_halt("all_start_states_solved", RUN + 1) and learner.drops.foreign == 1
    assert learner.on_halt("all_start_states_solved", RUN) and learner.phase is LearnerPhase.HALTED
    assert not learner.on_halt("all_start_states_solved", RUN)


def test_a_learner_drops_what_another_run_or_another_world_sends():
    learner = ready_learner()
    world = world_with_game()
    s0 = world.game.start_state
    assert learner.on_trial_start(TrialCommand(1, s0, run=RUN + 1, world=WORLD_ID, learners=LEARNER_IDS)) is None
    assert learner.drops.foreign == 1 and learner.last_command is None
    answer = learner.on_trial_start(command(1, s0))
    world.on_trial_start(command(1, s0), ready=True, now=0.0)
    assert learner.on_step(world.observation, WORLD_ID + 1) is None     # step 0 of another world
    assert learner.on_step(world.observation, WORLD_ID).repeated       # the commanded world's: a repeat
    nxt = world.on_action(0, answer.reply, now=0.0, instance=LEARNER_IDS[0])
    nxt = world.on_action(1, ActionReply(1, 0, 1, 0, False), now=0.0, instance=LEARNER_IDS[1])
    iterations = learner.learner.stats.iterations
    assert learner.on_step(nxt, WORLD_ID + 1) is None and learner.learner.stats.iterations == iterations
    assert learner.drops.foreign == 3
    assert learner.on_step(nxt, WORLD_ID) is not None


def test_a_new_learner_for_another_robot_in_a_command_costs_the_labels_and_a_stray_one_nothing():
    learner = ready_learner()
    s0 = learner.game.start_state
    learner.learner.solved.update({1, 2, 3})
    learner.on_trial_start(command(1, s0))
    learner.trial_open, learner.current_trial = False, 1          # as if trial 1 was played and reported
    assert learner.learner.num_solved == 3                        # the first command only introduces robot 1
    learner.on_own_heartbeat(55, learner.started_ns + 5)          # a stray learner for robot 0: it gives way
    learner.on_trial_start(command(2, s0))
    assert learner.learner.num_solved == 3                        # the same processes
    learner.on_trial_start(command(3, s0, learners=(LEARNER_IDS[0], 77)))      # robot 1's learner restarted
    assert learner.learner.num_solved == 0 and learner.partner_instances == {1: 77}


def test_a_learner_the_coordinator_does_not_take_gives_way():
    learner = ready_learner()
    s0 = learner.game.start_state
    taken_other = command(1, s0, learners=(31, LEARNER_IDS[1]))
    assert learner.on_trial_start(taken_other, now=CLAIM_PERIOD_S + 1.0) is None       # not (yet) taken: waits
    with pytest.raises(ParameterError, match="robot 0 is controlled by another learner"):
        learner.on_trial_start(command(2, s0, learners=(31, LEARNER_IDS[1])),
                               now=CLAIM_PERIOD_S + NOT_TAKEN_AFTER_S + 0.1)
    joined = ready_learner()
    joined.on_trial_start(command(1, s0))
    with pytest.raises(ParameterError, match="took another learner"):
        joined.on_trial_start(command(2, s0, learners=(31, LEARNER_IDS[1])))


def test_the_coordinator_watch_says_a_missing_coordinator_and_times_out():
    from liapq_ros.lockstep.membership import CoordinatorWatch

    lines = []
    watch = CoordinatorWatch(30.0, lambda level, text: lines.append((level, text)))
    watch.on_presence(False, now=0.0)
    assert not watch.expired(100.0) and lines == []               # never seen: nothing is missing
    watch.on_presence(True, now=1.0)
    watch.on_presence(False, now=2.0)
    assert lines[-1][0] == "warning" and "missing" in lines[-1][1]
    assert not watch.expired(31.9) and watch.expired(32.0)
    watch.on_presence(True, now=10.0)
    assert not watch.expired(100.0) and "back" in lines[-1][1]
    quiet = CoordinatorWatch(0.0, lambda level, text: lines.append((level, text)))
    quiet.on_presence(True, now=0.0)
    count = len(lines)
    quiet.on_presence(False, now=1.0, halted=True)                # it leaves at the halt: no warning
    assert len(lines) == count and not quiet.expired(1e9)


# --------------------------------------------------------------------------------------
# The coordinator
# --------------------------------------------------------------------------------------
def report(trial: int, robot: int, solved: bool = False) -> TrialReport:
    return TrialReport(trial, robot, 3, 3 * trial, solved, -1, 0, 0, 1)


def running_coordinator(**extra) -> CoordinatorProtocol:
    values = values_of(COORDINATOR, **extra)
    game = game_from_parameters(values)
    referee = TrialReferee(game, "liapq", budget_from_parameters(values),
                           verification_trials=values["verification_trials"])
    coordinator = CoordinatorProtocol(game, referee, values, run=RUN)
    assert coordinator.phase is CoordinatorPhase.WAITING_FOR_PEERS
    assert coordinator.on_report(0, report(0, 0), 10, now=0.0) == []        # a hello without a heartbeat
    assert coordinator.drops.out_of_protocol == 1
    coordinator.on_presence([], True, now=0.0)
    for j in (0, 1):
        coordinator.on_learner_heartbeat(j, 10 + j, now=0.0)
        coordinator.on_report(j, report(0, j), 10 + j, now=0.0)
    assert coordinator.on_timer(True, now=0.1) == []                        # no world heard yet
    coordinator.on_world_heartbeat(5, now=0.0)
    assert coordinator.on_timer(False, now=0.1) == []                       # nobody hears the commands yet
    (start,) = coordinator.on_timer(True, now=0.2)
    assert (start.trial, start.start_state) == (1, game.start_state)
    assert coordinator.phase is (CoordinatorPhase.DEPLOYING if values["mode"] == "play" else CoordinatorPhase.IN_TRIAL)
    return coordinator


def test_the_coordinator_decides_after_every_report_and_waits_for_a_missing_peer():
    coordinator = running_coordinator()
    assert coordinator.on_report(0, report(1, 0), 10, now=1.0) == []
    assert coordinator.on_report(0, report(1, 0), 10, now=1.0) == []        # a second report
    assert coordinator.on_report(1, report(1, 0), 11, now=1.0) == []        # robot 0's on robot 1's topic
    assert coordinator.drops.out_of_protocol == 3
    coordinator.on_presence(["world"], False, now=1.0)
    assert coordinator.on_report(1, report(1, 1), 11, now=1.0) == []
    assert coordinator.phase is CoordinatorPhase.DECIDING_WHEN_BACK
    start = coordinator.game.start_state
    assert coordinator.on_presence([], True, now=2.0) == [StartTrial(2, start)]


def test_a_peer_missing_for_peer_timeout_ends_the_run_with_what_it_has():
    coordinator = running_coordinator(peer_timeout=5.0, deployment_episodes=10)
    coordinator.on_report(0, report(1, 0), 10, now=1.0)
    coordinator.on_report(1, report(1, 1), 11, now=1.0)
    coordinator.on_presence(["robot_1"], False, now=2.0)                    # robot 1's learner died for good
    coordinator.on_report(0, report(2, 0), 10, now=2.5)
    assert coordinator.on_timer(True, now=6.9) == []                          # 4.9 s: it may come back
    assert coordinator.phase is CoordinatorPhase.IN_TRIAL
    assert coordinator.on_timer(True, now=7.0) == [Halt("peer_lost")]        # waits for robot 0's final policy
    coordinator.on_presence(["robot_1", "world", "robot_0"], False, now=7.2)  # the others end at the halt
    # Robot 0 finished trial 2, which is never recorded (robot 1 did not): its policy is tagged 2.
    outputs = coordinator.on_policy(0, 2, 0, {}, now=7.5, instance=10)
    # No deployment; the results as soon as robot 0's policy is in (robot 1's, gone, is not waited for).
    assert [type(o) for o in outputs] == [Finish]
    summary = outputs[0].summary
    assert summary.halt_reason == "peer_lost" and not summary.halted and summary.trials == 1
    assert summary.final_policies_missing == [1]


def test_a_peer_back_before_peer_timeout_does_not_end_the_run_and_0_waits_forever():
    coordinator = running_coordinator(peer_timeout=5.0)
    coordinator.on_presence(["world"], False, now=1.0)
    coordinator.on_presence([], True, now=5.5)                                # back after 4.5 s
    coordinator.on_presence(["world"], False, now=6.0)                        # missing again: a new 5 s
    assert coordinator.on_timer(True, now=10.9) == [] and coordinator.halt_reason is None
    assert coordinator.on_timer(True, now=11.0)[0] == Halt("peer_lost")
    forever = running_coordinator(peer_timeout=0.0)
    forever.on_presence(["world"], False, now=1.0)
    assert forever.on_timer(True, now=1e6) == [] and forever.halt_reason is None


def test_a_restarted_learner_aborts_the_trial_in_progress():
    coordinator = running_coordinator()
    s0 = coordinator.game.start_state
    coordinator.on_presence(["robot_1"], False, now=1.0)                    # robot 1's learner died
    coordinator.on_learner_heartbeat(1, 99, now=2.0)
    outputs = coordinator.on_report(1, report(0, 1), 99, now=2.0)          # the new process's hello
    assert outputs == [StartTrial(2, s0)] and coordinator.aborted_trials == 1
    assert coordinator.command(outputs[0]) == TrialCommand(2, s0, run=RUN, world=5, learners=(10, 99))
    coordinator.on_presence([], True, now=2.0)
    assert coordinator.on_report(1, report(2, 1), 55, now=2.0) == []        # a process that never heartbeat
    assert coordinator.drops.foreign == 1
    assert coordinator.on_world_heartbeat(5, now=2.0) == []
    coordinator.on_presence(["world"], False, now=2.5)                      # the world died
    assert coordinator.on_world_heartbeat(6, now=3.0) == [StartTrial(3, s0)]
    coordinator.on_presence([], True, now=3.0)


def test_a_second_process_for_a_peer_is_not_taken_while_the_first_lives():
    coordinator = running_coordinator()
    s0 = coordinator.game.start_state
    for now in (1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5):      # both heartbeat: a duplicate learner, a stray world
        coordinator.on_learner_heartbeat(0, 10, now)
        coordinator.on_learner_heartbeat(0, 77, now)
        assert coordinator.on_report(0, report(0, 0), 77, now) == []       # its hello is not taken
        assert coordinator.on_world_heartbeat(5, now) == [] and coordinator.on_world_heartbeat(6, now) == []
        assert coordinator.on_timer(True, now) == []
    assert coordinator.aborted_trials == 0 and coordinator.drops.foreign >= 16
    assert coordinator.on_report(0, report(1, 0), 77, now=4.6) == []        # nor its report
    assert coordinator.on_report(0, report(1, 0), 10, now=4.6) == []
    assert coordinator.on_report(1, report(1, 1), 11, now=4.6) == [StartTrial(2, s0)]
    # The first world stops heartbeating without its liveliness lost (the stray's keeps the topic alive):
    # the stray is taken once the first has been silent for REPLACE_SILENT_AFTER_S.
    assert coordinator.on_world_heartbeat(6, now=5.0) == []
    assert coordinator.on_world_heartbeat(6, now=4.5 + REPLACE_SILENT_AFTER_S + 0.1) == [StartTrial(3, s0)]
    assert coordinator.roster.world == 6


def test_heartbeats_of_another_run_and_another_coordinator():
    coordinator = running_coordinator()
    coordinator.on_learner_heartbeat(0, 33, now=1.0, run=RUN + 1)
    coordinator.on_report(0, report(0, 0), 33, now=1.0)                     # no heartbeat in this run
    assert coordinator.roster.learner(0) == 10 and coordinator.drops.foreign == 1
    coordinator.on_learner_heartbeat(0, 34, now=1.0, run=0)                  # not in any run yet: not counted
    assert coordinator.drops.foreign == 1
    coordinator.on_game_parameters(protocol_parameters_json(values_of(COORDINATOR), RUN))         # its own
    coordinator.on_game_parameters(protocol_parameters_json(values_of(COORDINATOR), RUN + 1))     # after trial 1
    assert coordinator.drops.foreign == 2
    values = values_of(COORDINATOR)
    waiting = CoordinatorProtocol(game_from_parameters(values), TrialReferee(
        game_from_parameters(values), "liapq", budget_from_parameters(values)), values, run=RUN)
    with pytest.raises(ParameterError, match=r"ROS_DOMAIN_ID: another coordinator \(run 901\)"):
        waiting.on_game_parameters(protocol_parameters_json(values, RUN + 1))      # before trial 1: refused


def test_the_halt_waits_for_the_final_policies_then_evaluates_what_came():
    coordinator = running_coordinator(max_trials=1, deployment_episodes=0)
    coordinator.on_report(0, report(1, 0), 10, now=1.0)
    outputs = coordinator.on_report(1, report(1, 1), 11, now=1.0)
    assert outputs == [Halt("max_trials")] and coordinator.phase is CoordinatorPhase.HALTING
    assert coordinator.on_policy(0, 1, 0, {}, now=2.0, instance=10) == []
    assert coordinator.on_timer(True, now=1.0 + FINAL_POLICY_TIMEOUT_S / 2) == []
    (finish,) = coordinator.on_timer(True, now=1.0 + FINAL_POLICY_TIMEOUT_S)
    assert isinstance(finish, Finish) and finish.summary.final_policies_missing == [1]
    assert finish.summary.halt_reason == "max_trials" and coordinator.phase is CoordinatorPhase.DONE


# --------------------------------------------------------------------------------------
# Trial kinds: verification, deployment, mode play
# --------------------------------------------------------------------------------------
def outcome(trial, steps=4, reached=True, collisions=0, ret=-0.1):
    from liapq_ros.core.protocol import TrialKind, TrialOutcome

    return TrialOutcome(trial, TrialKind.PLAY, steps, reached, collisions, ret)


def test_learning_over_the_team_is_deployed_then_the_halt_counts_the_episodes():
    from liapq_ros.core.protocol import TrialKind

    coordinator = running_coordinator(max_trials=1, deployment_episodes=2)
    coordinator.on_report(0, report(1, 0), 10, now=1.0)
    outputs = coordinator.on_report(1, report(1, 1), 11, now=1.0)
    s0 = coordinator.game.start_state
    assert outputs == [StartTrial(2, s0, TrialKind.PLAY)] and coordinator.phase is CoordinatorPhase.DEPLOYING
    assert coordinator.on_trial_outcome(outcome(2, steps=5), now=1.1, world=5) == []
    coordinator.on_report(0, report(2, 0), 10, now=1.2)
    assert coordinator.on_report(1, report(2, 1), 11, now=1.2) == [StartTrial(3, s0, TrialKind.PLAY)]
    coordinator.on_report(0, report(3, 0), 10, now=1.3)
    assert coordinator.on_report(1, report(3, 1), 11, now=1.3) == [Halt("max_trials")]
    assert coordinator.on_policy(0, 1, 0, {}, now=1.4, instance=10) == []
    assert coordinator.on_policy(1, 1, 1, {}, now=1.4, instance=11) == []
    (finish,) = coordinator.on_trial_outcome(outcome(3, steps=7, reached=False, collisions=2), now=1.5, world=5)
    deployment = finish.summary.deployment
    assert (deployment["episodes"], deployment["successes"], deployment["mean_steps"]) == (2, 1, 5.0)
    assert deployment["collisions_per_episode"] == 1.0 and finish.summary.halt_reason == "max_trials"
    assert finish.summary.wall_s == pytest.approx(0.8)    # the learning's: trial 1 from 0.2 to its end at 1.0


def test_in_mode_play_every_trial_is_an_episode_and_the_result_is_a_play_summary():
    from liapq_ros.core.protocol import TrialKind

    coordinator = running_coordinator(mode="play", deployment_episodes=1)
    assert coordinator.trial == 1 and coordinator.deploying
    coordinator.on_trial_outcome(outcome(1), now=1.0, world=5)
    coordinator.on_report(0, report(1, 0), 10, now=1.0)
    assert coordinator.on_report(1, report(1, 1), 11, now=1.0) == [Halt("episodes_played")]
    coordinator.on_policy(0, 0, 0, {}, now=1.1, instance=10)
    (finish,) = coordinator.on_policy(1, 0, 1, {}, now=1.1, instance=11)
    assert finish.summary is None and finish.play["episodes"] == 1 and finish.play["success_rate"] == 1.0
    assert set(finish.play) >= {"v_pi_start", "reach_probability_pi", "v_star_start", "seed"}
    assert TrialKind.PLAY == 2


def test_a_learner_takes_a_trial_only_of_the_commanded_kind():
    from dataclasses import replace

    from liapq_ros.core.protocol import TrialKind

    learner = ready_learner()
    game = learner.game
    world = world_with_game()
    world.on_trial_start(command(1, game.start_state), ready=True, now=0.0)
    start = world.observation
    answer = learner.on_trial_start(command(1, game.start_state, TrialKind.VERIFY))
    assert answer.reply.action == learner.learner.greedy_action(game.start_state)
    assert learner.last_obs == replace(start, kind=TrialKind.VERIFY)
    assert learner.on_step(start, WORLD_ID) is None                    # a learning step 0: not what was commanded
    assert learner.on_step(replace(start, kind=TrialKind.VERIFY), WORLD_ID).repeated


def test_the_first_deployment_episode_ends_learning_once():
    from liapq_ros.core.protocol import TrialKind

    calls = []
    learner = ready_learner()
    learner.on_learning_over = calls.append
    game = learner.game
    world = world_with_game()
    for trial in (1, 2):
        answer = learner.on_trial_start(command(trial, game.start_state, TrialKind.PLAY))
        assert answer is not None and learner.last_obs.kind == TrialKind.PLAY
        world.on_trial_start(command(trial, game.start_state, TrialKind.PLAY), ready=True, now=0.0)
        assert world.observation.kind == TrialKind.PLAY
    assert calls == [0] and learner.deploying
    assert world.deploying      # the world switched to its deployment stream at the first episode
