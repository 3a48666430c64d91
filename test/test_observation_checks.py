"""
What a learner checks of an observation it is given (``liapq_ros.messages``).

The world is not authenticated: a learner accepts a step only if it can be what the
world sends (a possible outcome of the game that continues the lock step).
"""

from __future__ import annotations

import numpy as np

from rosgraph_util import TINY_GAME

from liapq_ros.core.game import GridGame
from liapq_ros.core.parameters import parse_set_option
from liapq_ros.core.protocol import NO_ACTION, ActionReply, StepObservation
from liapq_ros.core.world import WorldSimulation
from liapq_ros.core.protocol import TrialKind
from liapq_ros.lockstep.checks import (PossibleOutcomes, is_possible_outcome, next_observation_problem,
                                       start_observation, start_observation_problem)


def _tiny_game() -> GridGame:
    values = dict(parse_set_option(s) for s in TINY_GAME)
    return GridGame.from_flat(width=values["width"], height=values["height"], starts=values["starts"],
                              goals=values["goals"], success_probability=0.9)


def test_the_learner_checks_accept_every_real_step_and_refuse_contradictions():
    game = _tiny_game()
    world = WorldSimulation(game, 3, 20)
    outcomes = PossibleOutcomes(game)
    rng = np.random.default_rng(0)
    checked = 0
    for trial in range(1, 30):
        obs = world.start_trial(trial, game.start_state)
        assert start_observation_problem(game, obs) is None
        while not obs.trial_end:
            actions = [int(a) for a in rng.integers(4, size=2)]
            solved = bool(rng.random() < 0.05)
            previous = obs
            obs = world.advance([ActionReply(trial, obs.step, j, actions[j], solved) for j in range(2)])
            for robot in (0, 1):
                assert next_observation_problem(game, 20, obs, previous, robot, actions[robot], solved) is None
                assert next_observation_problem(game, 20, obs, previous, robot, actions[robot], solved, 1,
                                                outcomes) is None
                checked += 1
                # The same observation with this robot's action changed is not the world's.
                if obs.has_transition:
                    other = list(game.decode_action(obs.joint_action))
                    other[robot] = (other[robot] + 1) % 4
                    fake = StepObservation(obs.trial, obs.step, obs.state, game.encode_action(other), obs.rewards,
                                           obs.next_state, obs.terminal, obs.trial_end)
                    assert next_observation_problem(game, 20, fake, previous, robot, actions[robot], solved)
                    assert next_observation_problem(game, 20, fake, previous, robot, actions[robot], solved, 1,
                                                    outcomes)
    assert checked > 100
    # Contradictions of one step.
    start = world.start_trial(99, game.start_state)
    obs = world.advance([ActionReply(99, 0, 0, 0, False), ActionReply(99, 0, 1, 1, False)])
    problem = lambda o: next_observation_problem(game, 20, o, start, 0, 0, False)  # noqa: E731
    replace = lambda **kw: StepObservation(**{**obs.__dict__, **kw})               # noqa: E731
    assert problem(obs) is None
    assert problem(replace(step=2)) == "not the next step of the trial"
    assert problem(replace(trial=98)) == "not the next step of the trial"
    teleported = game.encode_cells([game.num_cells - 1 - c for c in game.robot_cells(obs.next_state)])
    assert "possible outcome" in problem(replace(next_state=teleported))
    assert "possible outcome" in problem(replace(rewards=(-1.0, -0.04)))
    assert "solved stop" in problem(replace(joint_action=NO_ACTION, next_state=obs.state, trial_end=True))
    assert problem(replace(trial_end=True))         # neither terminal nor max_trial_steps
    assert start_observation_problem(game, replace(step=0))


def test_possible_outcomes_include_collisions_and_failures():
    game = _tiny_game()
    # Robot 0 at (1, 1) going N and robot 1 at (2, 2) going W meet in (1, 2): both stay, both pay.
    state = game.encode_state([(1, 1), (2, 2)])
    assert is_possible_outcome(game, state, [2, 1], state, (-0.3, -0.3))
    assert is_possible_outcome(game, state, [2, 1], state, (-0.04, -0.04))     # both moves failed
    moved = game.encode_state([(1, 2), (2, 2)])       # robot 0 moved, robot 1's move failed
    assert is_possible_outcome(game, state, [2, 1], moved, (-0.04, -0.04))
    certain = GridGame.from_flat(width=3, height=3, starts=[0, 0, 2, 0], goals=[2, 2, 0, 2], success_probability=1.0)
    assert not is_possible_outcome(certain, state, [2, 1], moved, (-0.04, -0.04))
    # Remembered, the same answers (asked twice: computed, then known).
    for g in (game, certain):
        remembered = PossibleOutcomes(g)
        for _ in range(2):
            for nxt, rewards in [(state, (-0.3, -0.3)), (state, (-0.04, -0.04)), (moved, (-0.04, -0.04)),
                                 (moved, (-0.3, -0.04))]:
                assert remembered.possible(state, g.encode_action([2, 1]), [2, 1], nxt, rewards) == \
                    is_possible_outcome(g, state, [2, 1], nxt, rewards)


def test_a_learner_builds_the_step_0_the_world_starts_a_trial_with():
    game = _tiny_game()
    world = WorldSimulation(game, 3, 20)
    for trial, (state, kind) in enumerate([(game.start_state, TrialKind.LEARN), (5, TrialKind.VERIFY),
                                           (game.terminal_state, TrialKind.PLAY),
                                           (game.start_state, TrialKind.VERIFY_PLAY)], start=1):
        assert start_observation(game, trial, state, int(kind)) == world.start_trial(trial, state, kind)
        assert start_observation_problem(game, start_observation(game, trial, state, kind)) is None
