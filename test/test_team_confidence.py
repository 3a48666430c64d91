"""
The team's confidence widths (``confidence`` = kappa > 0, core/team_learner.py).

A width by hand, the bounds it changes, the optimistic play while learning, the pocket run
the default labels too early, tables on disk, the parameter's refusal.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from liapq_ros.core.engine import Engine, RunConfig
from liapq_ros.core.errors import ParameterError
from liapq_ros.core.game import GridGame
from liapq_ros.core.learner import LearnerConfig, make_learner
from liapq_ros.core.referee import Budget
from liapq_ros.core.tables import load_learner, save_learner
from liapq_ros.experiments.coordination import config_game

E, W, N, S = 0, 1, 2, 3


def door_game() -> GridGame:
    """3 x 3, a wall at y = 1 with the door (1, 1); robot 0 (0,0) -> (0,2), robot 1 (2,0) -> (2,2)."""
    return GridGame(3, 3, ((0, 0), (2, 0)), ((0, 2), (2, 2)), obstacles=frozenset({(0, 1), (2, 1)}),
                    success_probability=1.0)


def team(game: GridGame, **kwargs):
    return [make_learner(game, LearnerConfig(robot_index=j, coordination="team", **kwargs))
            for j in range(game.num_robots)]


def test_a_width_by_hand_is_kappa_times_the_range_of_the_backups_over_root_n():
    game = door_game()
    s0 = game.start_state
    [learner, other] = team(game, confidence=0.5)
    joint = game.encode_action([E, S])
    moved = game.encode_cells([game.cell_index((1, 0)), game.cell_index((2, 0))])
    for learner_k in (learner, other):
        for reward, nxt in ((-0.04, moved), (-0.04, moved), (-0.17, s0), (-0.04, moved)):
            learner_k.observe(s0, joint, reward, nxt)
    record = learner.records[s0]
    v_moved, v_s0 = learner.best_value(moved), learner.best_value(s0)
    spread = (-0.04 - -0.17) + 0.9 * abs(v_moved - v_s0)
    flat = np.ravel_multi_index(learner.split_action(joint), record.q.shape)
    widths = learner.confidence_widths(record)
    assert widths[flat] == pytest.approx(0.5 * spread / math.sqrt(4), abs=1e-15)
    assert np.count_nonzero(widths) == 1          # no width where nothing was observed
    # every learner computes the same widths (its own layout aside)
    other_flat = np.ravel_multi_index(other.split_action(joint), record.q.shape)
    assert other.confidence_widths(other.records[s0])[other_flat] == widths[flat]


def test_the_widths_widen_the_bounds_and_kappa_zero_is_the_rule_without_them():
    game = door_game()
    s0 = game.start_state
    plain, wide = team(game)[0], team(game, confidence=1.0)[0]
    wait = game.encode_action([W, E])
    for learner in (plain, wide):
        learner.records[s0] = learner.empty_record(np.full(learner.initial_q(s0).shape, -5.0))
        for reward in (-0.04, -0.3) * 10:           # a joint action whose reward varies
            learner.observe(s0, wait, reward, s0)
    upper_plain, lower_plain = plain.robot_bounds(s0)
    upper_wide, lower_wide = wide.robot_bounds(s0)
    assert np.array_equal(plain.q_values(s0), wide.q_values(s0))
    own, other = plain.split_action(wait)
    pr = plain.records[s0].new_successor_probability
    width = wide.confidence_widths(wide.records[s0])[own * plain.num_other_actions + other]
    assert width == pytest.approx(1.0 * (0.26 + 0.0) / math.sqrt(20))
    # robot 0 plays W in the wait: its upper bound of W is raised by (1 - Pr) * width, its lower lowered
    assert upper_wide[0, W] == pytest.approx(upper_plain[0, W] + (1 - pr[0, W]) * width)
    assert lower_wide[0, W] == pytest.approx(lower_plain[0, W] - (1 - pr[0, W]) * width)
    assert np.all(upper_wide >= upper_plain) and np.all(lower_wide <= lower_plain)


def test_while_learning_the_team_plays_the_optimistic_joint_action_and_deployed_the_greedy_one():
    game = door_game()
    s0 = game.start_state
    learners = team(game, confidence=1.0, exploration=0.0)
    sampled, rare = game.encode_action([N, N]), game.encode_action([E, W])
    for learner in learners:
        q = np.full(learner.initial_q(s0).shape, -2.0)
        learner.records[s0] = learner.empty_record(q)
    for learner in learners:
        for _ in range(100):
            learner.observe(s0, sampled, -0.04, s0)     # many samples, one outcome: no width
        for reward in (-0.04, -0.3):
            learner.observe(s0, rare, reward, s0)       # two samples that disagree: a wide one
    for learner in learners:
        record = learner.records[s0]
        record.q[learner.split_action(sampled)], record.q[learner.split_action(rare)] = -0.30, -0.35
        record.utilities = record.choice = record.summary = record.greedy_successors = None   # values set by hand
        q = learner.q_values(s0)
        assert q[learner.split_action(sampled)] > q[learner.split_action(rare)]    # greedy: the sampled one
        assert learner.conventional_action(s0) == sampled
        assert learner.play(s0) == game.decode_action(sampled)[learner.robot]
        # learning: the rare one, whose value could be min(Q0, Q + width) > Q(sampled)
        assert learner.act(s0) == game.decode_action(rare)[learner.robot]
    plain = team(game, exploration=0.0)[0]
    plain.records[s0] = plain.empty_record(learners[0].records[s0].q.copy())
    assert plain.act(s0) == game.decode_action(sampled)[0]


def pocket_run(confidence: float):
    game = config_game("pocket")
    config = RunConfig(game, tuple(LearnerConfig(j, seed=1, epsilon=0.01, confidence=confidence) for j in range(2)),
                       world_seed=1, budget=Budget(max_trials=200_000), deployment_episodes=0)
    return Engine(config).run()


def test_the_widths_keep_the_pocket_from_being_labeled_on_unlucky_samples():
    # docs/coordination.md: pocket, eps = 0.01, seed 1 halts 0.0115 below V* without widths (a
    # better joint action's estimate made low by 3 collisions in 14 samples); with kappa 0.5 it
    # learns on until its team is within eps, at about three times the iterations.
    plain, wide = pocket_run(0.0), pocket_run(0.5)
    assert plain.summary.halted and wide.summary.halted
    assert plain.summary.v_star_start - plain.summary.v_pi_start > 0.01
    assert wide.summary.v_star_start - wide.summary.v_pi_start <= 0.01
    assert wide.summary.reach_probability_pi > 0.99
    assert wide.summary.iterations > plain.summary.iterations
    first, second = wide.learners                      # still the same table in every learner
    assert first.solved == second.solved and first.records.keys() == second.records.keys()


def test_confidence_tables_go_to_disk_and_back_with_their_reward_ranges(tmp_path):
    game = config_game("pocket")
    config = RunConfig(game, tuple(LearnerConfig(j, seed=1, confidence=0.5) for j in range(2)),
                       world_seed=1, budget=Budget(max_trials=300), deployment_episodes=0)
    original = Engine(config).run().learners[0]
    loaded = load_learner(game, save_learner(original, tmp_path / "robot_0_tables.npz"))
    assert loaded.config.confidence == 0.5
    for state, record in original.records.items():
        twin = loaded.records[state]
        assert np.array_equal(twin.reward_range[0], record.reward_range[0])
        assert np.array_equal(twin.reward_range[1], record.reward_range[1])
        assert np.array_equal(loaded.confidence_widths(twin), original.confidence_widths(record))
        assert loaded.summary(state) == original.summary(state)


def test_the_widths_kept_on_a_record_follow_its_samples_and_its_successors_values():
    # A record keeps its widths with its samples' count and the V(s') they came from: a new
    # sample of it, or a successor whose value moved, must give what a fresh computation gives.
    game = door_game()
    s0 = game.start_state
    [learner] = team(game, confidence=0.5)[:1]
    joint = game.encode_action([E, S])
    moved = game.encode_cells([game.cell_index((1, 0)), game.cell_index((2, 0))])

    def fresh(record):
        kept, record.widths = record.widths, None
        widths = learner.confidence_widths(record)
        record.widths = kept
        return widths

    for reward, nxt in ((-0.04, moved), (-0.17, s0)):
        learner.observe(s0, joint, reward, nxt)
    record = learner.records[s0]
    first = learner.confidence_widths(record)
    assert learner.confidence_widths(record) is first               # kept: nothing changed
    learner.observe(s0, joint, -0.04, moved)                         # a new sample
    assert np.array_equal(learner.confidence_widths(record), fresh(record)) and record.widths[2] is not first
    second = learner.confidence_widths(record)
    for _ in range(3):
        for every in range(game.num_joint_actions):
            learner.observe(moved, every, -0.3, moved)      # V(moved) falls, s0's record unchanged
    assert not np.array_equal(fresh(record), second)
    assert np.array_equal(learner.confidence_widths(record), fresh(record))


@pytest.mark.parametrize("changes", [dict(coordination="adaptive_play"), dict(algorithm="iapq")])
def test_confidence_without_the_team_or_labeling_is_refused_with_its_name(changes):
    with pytest.raises(ParameterError) as error:
        LearnerConfig(0, confidence=0.5, **changes).validate(2)
    assert error.value.parameter == "confidence" and "coordination is team and algorithm liapq" in str(error.value)
    LearnerConfig(0, confidence=0.0, **changes).validate(2)
