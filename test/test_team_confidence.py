"""
The team's confidence widths (``confidence`` = kappa > 0, 1 by default, core/team_learner.py).

A width by hand, the bounds it changes, the sample it asks for where it alone blocks the
labeling, the pocket run the rule without widths labels too early, tables on disk, the
learners that ignore it.
"""

from __future__ import annotations

import math
import statistics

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


def test_a_width_by_hand_is_kappa_times_the_standard_error_of_the_backups():
    game = door_game()
    s0 = game.start_state
    [learner, other] = team(game, confidence=0.5)
    joint, steady = game.encode_action([E, S]), game.encode_action([N, N])
    moved = game.encode_cells([game.cell_index((1, 0)), game.cell_index((2, 0))])
    samples = ((-0.04, moved), (-0.04, moved), (-0.17, s0), (-0.04, moved))
    for learner_k in (learner, other):
        for reward, nxt in samples:
            learner_k.observe(s0, joint, reward, nxt)
        for _ in range(50):
            learner_k.observe(s0, steady, -0.04, s0)     # one outcome, seen 50 times
    record = learner.records[s0]
    v = {moved: learner.best_value(moved), s0: learner.best_value(s0)}
    sigma = statistics.stdev(r for r, _ in samples) + 0.9 * statistics.stdev(v[nxt] for _, nxt in samples)
    flat = np.ravel_multi_index(learner.split_action(joint), record.q.shape)
    widths = learner.confidence_widths(record)
    assert widths[flat] == pytest.approx(0.5 * sigma / math.sqrt(4), abs=1e-15)
    assert widths[np.ravel_multi_index(learner.split_action(steady), record.q.shape)] == 0.0   # exactly
    assert np.count_nonzero(widths) == 1          # no width where nothing (or one outcome) was observed
    # every learner computes the same widths (its own layout aside)
    other_flat = np.ravel_multi_index(other.split_action(joint), record.q.shape)
    assert other.confidence_widths(other.records[s0])[other_flat] == widths[flat]


def test_one_sample_has_no_width():
    game = door_game()
    s0 = game.start_state
    [learner] = team(game)[:1]
    learner.observe(s0, game.encode_action([E, S]), -0.3, s0)
    assert not learner.confidence_widths(learner.records[s0]).any()


def test_the_widths_widen_the_bounds_and_kappa_zero_is_the_rule_without_them():
    game = door_game()
    s0 = game.start_state
    plain, wide = team(game, confidence=0.0)[0], team(game, confidence=1.0)[0]
    wait = game.encode_action([W, E])
    for learner in (plain, wide):
        learner.records[s0] = learner.empty_record(np.full(learner.initial_q(s0).shape, -5.0))
        for reward in (-0.04, -0.3) * 10:           # a joint action whose reward varies
            learner.observe(s0, wait, reward, s0)
    upper_plain, lower_plain = plain.robot_bounds(s0)
    upper_wide, lower_wide = wide.robot_bounds(s0)
    assert np.array_equal(plain.q_values(s0), wide.q_values(s0))
    assert plain.records[s0].reward_moments is None            # kappa 0 keeps no moments
    own, other = plain.split_action(wait)
    pr = plain.records[s0].new_successor_probability
    width = wide.confidence_widths(wide.records[s0])[own * plain.num_other_actions + other]
    assert width == pytest.approx(statistics.stdev((-0.04, -0.3) * 10) / math.sqrt(20))
    # robot 0 plays W in the wait: its upper bound of W is raised by (1 - Pr) * width, its lower lowered
    assert upper_wide[0, W] == pytest.approx(upper_plain[0, W] + (1 - pr[0, W]) * width)
    assert lower_wide[0, W] == pytest.approx(lower_plain[0, W] - (1 - pr[0, W]) * width)
    assert np.all(upper_wide >= upper_plain) and np.all(lower_wide <= lower_plain)


def _width_blocked_team(game, confidence):
    """Two learners in s0: (N, N) sampled 100 times with one outcome, (E, W) 20 times with two rewards."""
    s0 = game.start_state
    learners = team(game, confidence=confidence, exploration=0.0, epsilon=0.01, labeling="paper")
    sampled, rare = game.encode_action([N, N]), game.encode_action([E, W])
    for learner in learners:
        learner.records[s0] = learner.empty_record(np.full(learner.initial_q(s0).shape, -2.0))
        for _ in range(100):
            learner.observe(s0, sampled, -0.04, s0)
        for reward in (-0.04, -0.3) * 10:
            learner.observe(s0, rare, reward, s0)
        record = learner.records[s0]
        record.q[learner.split_action(sampled)], record.q[learner.split_action(rare)] = -0.30, -0.31
        record.new_successor_probability[...] = 0.0     # every successor seen: Definition 1 on Q alone
        record.utilities = record.choice = record.summary = record.greedy_successors = None   # set by hand
    return learners, sampled, rare


def test_where_only_a_width_blocks_the_labeling_the_team_samples_what_blocks_it_once():
    game = door_game()
    s0 = game.start_state
    wide, sampled, rare = _width_blocked_team(game, 1.0)
    plain = _width_blocked_team(game, 0.0)[0]
    # (E, W) is 0.01 below (N, N): within eps without widths; its width (sd 0.13 over sqrt(20)) blocks it
    assert plain[0].summary(s0).converged and not wide[0].summary(s0).converged
    for learner, twin in zip(wide, plain):
        assert not learner.check_solved(s0) and twin.check_solved(s0)
        flat = np.ravel_multi_index(learner.split_action(rare), learner.records[s0].q.shape)
        assert learner.records[s0].sample_next == flat and twin.records[s0].sample_next is None
        # learning, the team plays the blocking joint action (every learner its part); deployed, the greedy one
        assert learner.act(s0) == game.decode_action(rare)[learner.robot]
        assert learner.play(s0) == twin.play(s0) == game.decode_action(sampled)[learner.robot]
    for learner in wide:                                 # one sample: any observation here clears it
        learner.observe(s0, rare, -0.3, s0)
        assert learner.records[s0].sample_next is None
        assert learner.act(s0) == game.decode_action(sampled)[learner.robot]


def test_where_definition_1_fails_without_the_widths_too_the_team_plays_as_without_them():
    game = door_game()
    s0 = game.start_state
    wide, sampled, _ = _width_blocked_team(game, 1.0)
    for learner in wide:
        learner.records[s0].new_successor_probability[...] = 0.5    # unseen successors: the paper's bound fails
        learner.records[s0].summary = None
        assert not learner.check_solved(s0)
        assert learner.records[s0].sample_next is None
        assert learner.act(s0) == game.decode_action(sampled)[learner.robot]


def pocket_run(confidence: float):
    game = config_game("pocket")
    config = RunConfig(game, tuple(LearnerConfig(j, seed=1, epsilon=0.01, confidence=confidence) for j in range(2)),
                       world_seed=1, budget=Budget(max_trials=200_000), deployment_episodes=0)
    return Engine(config).run()


def test_the_widths_keep_the_pocket_from_being_labeled_on_unlucky_samples():
    # docs/coordination.md: pocket, eps = 0.01, seed 1 halts 0.0115 below V* without widths (a
    # better joint action's estimate made low by 3 collisions in 14 samples); with the default
    # widths (kappa 1) it learns on until its team is within eps.
    plain, wide = pocket_run(0.0), pocket_run(LearnerConfig.confidence)
    assert plain.summary.halted and wide.summary.halted
    assert plain.summary.v_star_start - plain.summary.v_pi_start > 0.01
    assert wide.summary.v_star_start - wide.summary.v_pi_start <= 0.01
    assert wide.summary.reach_probability_pi > 0.99
    assert wide.summary.iterations > plain.summary.iterations
    first, second = wide.learners                      # still the same table in every learner
    assert first.solved == second.solved and first.records.keys() == second.records.keys()


def test_confidence_tables_go_to_disk_and_back_with_their_reward_moments(tmp_path):
    game = config_game("pocket")
    config = RunConfig(game, tuple(LearnerConfig(j, seed=1, confidence=0.5) for j in range(2)),
                       world_seed=1, budget=Budget(max_trials=300), deployment_episodes=0)
    original = Engine(config).run().learners[0]
    loaded = load_learner(game, save_learner(original, tmp_path / "robot_0_tables.npz"))
    assert loaded.config.confidence == 0.5
    for state, record in original.records.items():
        twin = loaded.records[state]
        assert np.array_equal(twin.reward_moments[0], record.reward_moments[0])
        assert np.array_equal(twin.reward_moments[1], record.reward_moments[1])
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


def test_a_kept_summary_follows_the_widths_it_was_computed_with():
    # With widths, a state's labeling summary is kept while its record and the successors'
    # values it read are unchanged: a moved V(s') must give what a fresh computation gives.
    game = door_game()
    s0 = game.start_state
    [learner] = team(game, epsilon=0.01)[:1]
    joint = game.encode_action([E, S])
    moved = game.encode_cells([game.cell_index((1, 0)), game.cell_index((2, 0))])
    for reward, nxt in ((-0.04, moved), (-0.17, s0), (-0.04, moved)):
        learner.observe(s0, joint, reward, nxt)
    first = learner.summary(s0)
    assert learner.summary(s0) is first                             # kept: nothing changed
    before = learner.confidence_widths(learner.records[s0])
    for _ in range(3):
        for every in range(game.num_joint_actions):
            learner.observe(moved, every, -0.3, moved)      # V(moved) falls, s0's record unchanged
    record = learner.records[s0]
    assert not np.array_equal(learner.confidence_widths(record), before)
    kept = learner.summary(s0)
    record.summary = None
    assert kept == learner.summary(s0) and kept is not first


@pytest.mark.parametrize("changes", [dict(coordination="adaptive_play"), dict(algorithm="iapq"),
                                     dict(algorithm="apq")])
def test_learners_without_the_teams_labeling_ignore_confidence(changes):
    game = door_game()
    s0 = game.start_state
    with_widths, without = (make_learner(game, LearnerConfig(0, confidence=kappa, **changes)) for kappa in (2.0, 0.0))
    for learner in (with_widths, without):
        for reward in (-0.04, -0.3) * 5:
            learner.observe(s0, game.encode_action([E, W]), reward, s0)
    assert with_widths.records[s0].reward_moments is None
    assert np.array_equal(with_widths.q_values(s0), without.q_values(s0))


def test_a_negative_confidence_is_refused_with_its_name():
    with pytest.raises(ParameterError) as error:
        LearnerConfig(0, confidence=-0.5).validate(2)
    assert error.value.parameter == "confidence"
