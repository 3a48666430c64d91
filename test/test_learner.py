"""APQ / IAPQ learners (SPEC sections 2 and 3): initialization, decomposition, one update."""

from __future__ import annotations

from itertools import product

import numpy as np
import pytest

from liapq_ros.core.errors import ParameterError
from liapq_ros.core.game import GridGame
from liapq_ros.core.learner import (AdaptivePlayQLearner, LabeledAdaptivePlayQLearner, LearnerConfig,
                                    compute_relaxation, make_learner)
from liapq_ros.core.relaxation import solve_relaxation

E, W, N, S = 0, 1, 2, 3

# The 3 x 1 corridor used for hand computations, p = 1, gamma = 0.9, r = -0.04:
# robot 0 from (0,0) to (2,0), robot 1 from (2,0) to (0,0). Cells 0 1 2, state = c0 + 3 c1.
# Robot 0's relaxation (goal cell 2):  V(2) = 0, V(1) = -0.04, V(0) = -0.04 + 0.9 V(1) = -0.076
#   Q*(0, E) = -0.076;  Q*(0, W) = Q*(0, N) = Q*(0, S) = -0.04 + 0.9 V(0) = -0.1084   (bumps)
#   Q*(1, E) = -0.04;   Q*(1, W) = -0.04 + 0.9 V(0) = -0.1084;  Q*(1, N) = Q*(1, S) = -0.076
#   Q*(2, .) = 0
QSTAR_ROBOT0 = np.array([[-0.076, -0.1084, -0.1084, -0.1084],
                         [-0.04, -0.1084, -0.076, -0.076],
                         [0.0, 0.0, 0.0, 0.0]])


def corridor_game() -> GridGame:
    return GridGame(3, 1, ((0, 0), (2, 0)), ((2, 0), (0, 0)), success_probability=1.0, discount=0.9)


def learner(algorithm="iapq", robot=0, game=None, **kwargs):
    """Return one of the paper's learners: coordination adaptive_play (test_team_coordination.py: the team's)."""
    game = game or corridor_game()
    kwargs.setdefault("coordination", "adaptive_play")
    return make_learner(game, LearnerConfig(robot_index=robot, algorithm=algorithm, learning_rate=0.5,
                                            learning_rate_decay=2.0, **kwargs))


def state(c0: int, c1: int) -> int:
    return c0 + 3 * c1


def joint(a0: int, a1: int) -> int:
    return a0 + 4 * a1


def test_relaxation_of_the_corridor_by_hand():
    assert np.allclose(solve_relaxation(corridor_game(), 0), QSTAR_ROBOT0, atol=1e-12)
    assert np.allclose(solve_relaxation(corridor_game(), 1), QSTAR_ROBOT0[::-1][:, [W, E, N, S]], atol=1e-12)


# --------------------------------------------------------------------------------------
# Classes, configuration
# --------------------------------------------------------------------------------------
def test_make_learner_classes():
    assert type(learner("iapq")) is AdaptivePlayQLearner
    assert type(learner("apq")) is AdaptivePlayQLearner
    assert type(learner("liapq")) is LabeledAdaptivePlayQLearner
    assert learner("liapq").labeled and not learner("iapq").labeled


@pytest.mark.parametrize("kwargs, parameter", [
    (dict(robot_index=2), "robot_index"), (dict(robot_index=-1), "robot_index"),
    (dict(algorithm="sarsa"), "algorithm"), (dict(relaxation="magic"), "relaxation"),
    (dict(epsilon=0.0), "epsilon"), (dict(delta=0.0), "delta"), (dict(delta=1.5), "delta"),
    (dict(smoothing=0.0), "smoothing"), (dict(smoothing=1.0), "smoothing"),
    (dict(relaxation_episodes=0), "relaxation_episodes"),
    (dict(learning_rate=0.0), "learning_rate"), (dict(learning_rate_decay=0.0), "learning_rate_decay"),
    (dict(memory=0, sample_size=0), "memory"), (dict(memory=3, sample_size=4), "sample_size"),
    (dict(exploration=2.0), "exploration"),
])
def test_learner_config_validation(kwargs, parameter):
    kwargs = {"robot_index": 0, **kwargs}
    with pytest.raises(ParameterError) as info:
        make_learner(corridor_game(), LearnerConfig(**kwargs))
    assert info.value.parameter == parameter


def test_q_learning_relaxation_is_seeded():
    game = GridGame(3, 2, ((0, 0), (2, 1)), ((2, 1), (0, 0)), success_probability=0.8)
    config = LearnerConfig(robot_index=1, relaxation="q_learning", relaxation_episodes=100, seed=4)
    a, b = compute_relaxation(game, config), compute_relaxation(game, config)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, compute_relaxation(game, LearnerConfig(
        robot_index=1, relaxation="q_learning", relaxation_episodes=100, seed=5)))
    assert np.array_equal(make_learner(game, config).relaxation_q, a)


# --------------------------------------------------------------------------------------
# Decomposition of joint indices
# --------------------------------------------------------------------------------------
def test_split_action_and_own_cell_two_robots():
    game = corridor_game()
    l0, l1 = learner(robot=0), learner(robot=1)
    for a0, a1 in product(range(4), repeat=2):
        ja = game.encode_action([a0, a1])
        assert l0.split_action(ja) == (a0, a1)
        assert l1.split_action(ja) == (a1, a0)
    for c0, c1 in product(range(3), repeat=2):
        assert l0.own_cell(state(c0, c1)) == c0
        assert l1.own_cell(state(c0, c1)) == c1


def test_split_action_and_own_cell_three_robots():
    game = GridGame(3, 2, ((0, 0), (1, 0), (2, 1)), ((2, 1), (0, 0), (0, 1)))
    learners = [learner(robot=j, game=game) for j in range(3)]
    for a0, a1, a2 in product(range(4), repeat=3):
        ja = game.encode_action([a0, a1, a2])
        # a_-j is the others' joint action index, the others in robot order
        assert learners[0].split_action(ja) == (a0, a1 + 4 * a2)
        assert learners[1].split_action(ja) == (a1, a0 + 4 * a2)
        assert learners[2].split_action(ja) == (a2, a0 + 4 * a1)
    for s in range(game.num_joint_states):
        cells = game.robot_cells(s)
        for j in range(3):
            assert learners[j].own_cell(s) == cells[j]
    assert learners[1].q_values(game.start_state).shape == (4, 16)


# --------------------------------------------------------------------------------------
# Initialization (eq. 3)
# --------------------------------------------------------------------------------------
def test_iapq_initial_q_is_the_relaxation_broadcast_over_the_others_actions():
    game = corridor_game()
    for robot in (0, 1):
        agent = learner("iapq", robot=robot)
        qstar = solve_relaxation(game, robot)
        for s in range(game.num_joint_states):
            q = agent.q_values(s)
            assert q.shape == (4, 4)
            own = game.robot_cells(s)[robot]
            assert np.array_equal(q, np.repeat(qstar[own][:, None], 4, axis=1))
            assert np.allclose(agent.expected_utilities(s), qstar[own], atol=1e-15)
    l0 = learner("iapq")
    assert np.allclose(l0.q_values(state(0, 2)), QSTAR_ROBOT0[0][:, None], atol=1e-12)
    assert l0.greedy_action(state(0, 2)) == E


def test_liapq_initializes_like_iapq_and_apq_with_zero():
    game = corridor_game()
    iapq, liapq, apq = learner("iapq"), learner("liapq"), learner("apq")
    for s in range(game.num_joint_states):
        assert np.array_equal(liapq.q_values(s), iapq.q_values(s))
        assert np.array_equal(apq.q_values(s), np.zeros((4, 4)))
    assert apq.records == {}


# --------------------------------------------------------------------------------------
# The update Q <- (1 - alpha) Q + alpha (r + gamma max_a' U(s', a'))
# --------------------------------------------------------------------------------------
def test_first_update_by_hand_uses_alpha0():
    # s = (0, 2), joint action (E, W): a_0 = E, a_-0 = W = 1; r = -0.3, s' = (1, 2).
    # s' unknown: U(s', .) = Q*(1, .), max = Q*(1, E) = -0.04.
    # target = -0.3 + 0.9 * -0.04 = -0.336; alpha = 0.5 * 2 / (2 + 0) = 0.5
    # Q(s, E, W) = 0.5 * Q*(0, E) + 0.5 * target = 0.5 * -0.076 + 0.5 * -0.336 = -0.206
    agent = learner("iapq")
    s, s_next = state(0, 2), state(1, 2)
    agent.observe(s, joint(E, W), -0.3, s_next)
    q = agent.q_values(s)
    assert q[E, W] == pytest.approx(-0.206, abs=1e-12)
    # every other entry keeps its initial value
    expected = np.repeat(QSTAR_ROBOT0[0][:, None], 4, axis=1)
    expected[E, W] = q[E, W]
    assert np.allclose(q, expected, atol=1e-12)
    record = agent.records[s]
    assert record.updates[E, W] == 1 and record.updates.sum() == 1 and record.total_updates == 1
    assert list(record.history.window) == [W]
    assert agent.stats.iterations == 1
    assert agent.state_updates(s) == 1 and agent.state_updates(s_next) == 0


def test_second_update_uses_the_decayed_rate():
    # alpha = 0.5 * 2 / (2 + 1) = 1/3; the target is again -0.336 (s' still unknown):
    # Q = (2/3) * -0.206 + (1/3) * -0.336 = -0.137333... - 0.112 = -0.2493333...
    agent = learner("iapq")
    s, s_next = state(0, 2), state(1, 2)
    agent.observe(s, joint(E, W), -0.3, s_next)
    agent.observe(s, joint(E, W), -0.3, s_next)
    assert agent.q_values(s)[E, W] == pytest.approx((2 / 3) * -0.206 + (1 / 3) * -0.336, abs=1e-12)
    assert agent.q_values(s)[E, W] == pytest.approx(-0.24933333333, abs=1e-10)
    # a different entry of the same state starts again at alpha0:
    # Q(s, E, E) = 0.5 * -0.076 + 0.5 * (-0.3 + 0.9 * -0.04) = -0.206
    agent.observe(s, joint(E, E), -0.3, s_next)
    assert agent.q_values(s)[E, E] == pytest.approx(-0.206, abs=1e-12)
    # third update of (E, W): alpha = 0.5 * 2 / 4 = 0.25
    before = agent.q_values(s)[E, W]
    agent.observe(s, joint(E, W), -0.3, s_next)
    assert agent.q_values(s)[E, W] == pytest.approx(0.75 * before + 0.25 * -0.336, abs=1e-12)
    assert agent.records[s].updates[E, W] == 3


def test_apq_update_by_hand():
    # APQ: Q = 0 everywhere, so target = -0.3 + 0.9 * 0 and Q = 0.5 * 0 + 0.5 * -0.3 = -0.15
    agent = learner("apq")
    agent.observe(state(0, 2), joint(E, W), -0.3, state(1, 2))
    assert agent.q_values(state(0, 2))[E, W] == pytest.approx(-0.15, abs=1e-15)


def test_terminal_successor_has_no_max_term():
    agent = learner("iapq")
    t = corridor_game().terminal_state
    assert t == state(2, 0)
    # Give the terminal state a record whose utilities are all -0.5 (learning there with
    # r = -1 and s' = t: target = -1, Q = 0.5 * 0 + 0.5 * -1 = -0.5 for (a, W), a = E..S).
    for a in range(4):
        agent.observe(t, joint(a, W), -1.0, t)
    assert np.allclose(agent.expected_utilities(t), -0.5)
    # s = (1, 0), (E, W) -> t with r = -0.3: target = r only, Q = 0.5 * -0.04 + 0.5 * -0.3 = -0.17
    agent.observe(state(1, 0), joint(E, W), -0.3, t)
    assert agent.q_values(state(1, 0))[E, W] == pytest.approx(-0.17, abs=1e-12)


def test_successor_utilities_use_the_whole_window_distribution():
    agent = learner("iapq")
    s, t = state(0, 2), state(2, 0)
    # Q(s, E, W) = 0.5 * -0.076 + 0.5 * 0 = -0.038 (reward 0 into the terminal state)
    agent.observe(s, joint(E, W), 0.0, t)
    assert agent.q_values(s)[E, W] == pytest.approx(-0.038, abs=1e-15)
    # H(s) = [W]: U(s, .) = Q(s, ., W) = [-0.038, -0.1084, -0.1084, -0.1084], max -0.038.
    # (With the uniform distribution U(s, E) would be (3 * -0.076 - 0.038) / 4 = -0.0665.)
    assert np.allclose(agent.expected_utilities(s), [-0.038, -0.1084, -0.1084, -0.1084], atol=1e-12)
    # Update in s2 = (1, 2) with (W, N) -> s: Q(s2, W, N) starts at Q*(1, W) = -0.1084;
    # target = -0.04 + 0.9 * -0.038 = -0.0742; Q = 0.5 * -0.1084 + 0.5 * -0.0742 = -0.0913
    s2 = state(1, 2)
    agent.observe(s2, joint(W, N), -0.04, s)
    assert agent.q_values(s2)[W, N] == pytest.approx(-0.0913, abs=1e-12)


def test_update_in_a_self_loop():
    # s' = s (a wall bump of robot 0 would do it): the target uses s's own record.
    # Q(s, E, W): -0.076 -> target = -0.04 + 0.9 * max U(s), U(s) = Q(s, ., W) = Q*(0, .)
    #   -> max -0.076, target = -0.1084; Q = 0.5 * -0.076 + 0.5 * -0.1084 = -0.0922
    agent = learner("iapq")
    s = state(0, 2)
    agent.observe(s, joint(E, W), -0.04, s)
    assert agent.q_values(s)[E, W] == pytest.approx(-0.0922, abs=1e-12)


def test_robot_one_updates_its_own_entry():
    # Robot 1 (goal cell 0) in s = (0, 2) plays W, robot 0 plays E: a_1 = W, a_-1 = E = 0.
    # Q*_1(2, W) = -0.076 (mirror of Q*_0(0, E)); s' = (0, 1): max Q*_1(1, .) = -0.04.
    # target = -0.3 - 0.036 = -0.336; Q = 0.5 * -0.076 + 0.5 * -0.336 = -0.206
    agent = learner("iapq", robot=1)
    s = state(0, 2)
    agent.observe(s, joint(E, W), -0.3, state(0, 1))
    assert agent.q_values(s)[W, E] == pytest.approx(-0.206, abs=1e-12)
    assert list(agent.records[s].history.window) == [E]


def test_history_window_in_a_state_is_bounded_by_memory():
    agent = learner("iapq", memory=3, sample_size=2)
    s = state(0, 2)
    for other in (N, S, E, W):
        agent.observe(s, joint(E, other), -0.04, state(1, 2))
    assert list(agent.records[s].history.window) == [S, E, W]


# --------------------------------------------------------------------------------------
# Pr_j(Z | s, a_j)
# --------------------------------------------------------------------------------------
def test_new_successor_probability_sequence():
    # mu = 0.1. Start 1; new s' -> 0.9 * 1 + 0.1 = 1; repeat -> 0.9; repeat -> 0.81;
    # new -> 0.9 * 0.81 + 0.1 = 0.829; repeat (with another a_-j, same s') -> 0.7461
    agent = learner("liapq", smoothing=0.1)
    s = state(0, 2)
    a, b = state(1, 2), state(0, 1)
    agent.observe(s, joint(E, W), -0.04, a)
    record = agent.records[s]
    pr = record.new_successor_probability
    assert pr.tolist() == [1.0, 1.0, 1.0, 1.0]
    agent.observe(s, joint(E, W), -0.04, a)
    assert pr[E] == pytest.approx(0.9, abs=1e-15)
    agent.observe(s, joint(E, W), -0.04, a)
    assert pr[E] == pytest.approx(0.81, abs=1e-15)
    agent.observe(s, joint(E, W), -0.04, b)
    assert pr[E] == pytest.approx(0.829, abs=1e-15)
    agent.observe(s, joint(E, N), -0.04, b)
    assert pr[E] == pytest.approx(0.7461, abs=1e-15)
    assert pr[[W, N, S]].tolist() == [1.0, 1.0, 1.0]          # other own actions untouched
    # the successors seen, with the others' actions seen with each
    assert record.transitions[E] == {a: {W: 3}, b: {W: 1, N: 1}}
    # the empirical model: rewards summed per joint action
    assert record.reward_sums[E, W] == pytest.approx(-0.16) and record.reward_sums[E, N] == pytest.approx(-0.04)
    assert record.transitions[W] == {} and record.transitions[N] == {}


def test_new_successor_probability_with_another_smoothing():
    # mu = 0.5: 1 -> (new) 1 -> (repeat) 0.5 -> (repeat) 0.25 -> (new) 0.625
    agent = learner("iapq", smoothing=0.5)
    s, a, b = state(0, 2), state(1, 2), state(0, 1)
    for nxt in (a, a, a, b):
        agent.observe(s, joint(N, W), -0.04, nxt)
    assert agent.records[s].new_successor_probability[N] == pytest.approx(0.625, abs=1e-15)


# --------------------------------------------------------------------------------------
# Acting
# --------------------------------------------------------------------------------------
def test_act_is_reproducible_and_seeded_per_robot():
    game = GridGame(3, 3, ((0, 0), (2, 2)), ((2, 2), (0, 0)), success_probability=0.8)

    def actions(robot, seed):
        agent = learner("iapq", robot=robot, game=game, seed=seed, exploration=0.5)
        return [agent.act(s) for s in range(game.num_joint_states) for _ in range(3)]

    assert actions(0, 1) == actions(0, 1)
    assert actions(0, 1) != actions(0, 2)
    assert actions(0, 1) != actions(1, 1)


def test_act_without_exploration_is_the_relaxation_greedy_action():
    # Before any update the best response is Q*'s greedy action (ties broken at random).
    game = GridGame(3, 3, ((0, 0), (2, 2)), ((2, 2), (0, 0)), success_probability=0.8)
    agent = learner("iapq", game=game, exploration=0.0)
    qstar = solve_relaxation(game, 0)
    for s in range(game.num_joint_states):
        own = game.robot_cells(s)[0]
        a = agent.act(s)
        assert qstar[own, a] >= qstar[own].max() - 1e-12


def test_policy_table_covers_the_learned_states():
    agent = learner("iapq")
    agent.observe(state(0, 2), joint(E, W), -0.04, state(1, 2))
    agent.observe(state(1, 2), joint(E, W), -0.04, state(1, 1))
    table = agent.policy_table()
    assert set(table) == {state(0, 2), state(1, 2)}
    assert table[state(0, 2)] == E


def _trained(game, seed=0, **kwargs):
    agent = learner("iapq", game=game, seed=seed, **kwargs)
    rng = np.random.default_rng(seed + 100)
    states = [int(s) for s in np.flatnonzero(game.valid_state_mask)[:6]]
    for _ in range(300):
        s = states[int(rng.integers(len(states)))]
        nxt = states[int(rng.integers(len(states)))]
        agent.observe(s, int(rng.integers(game.num_joint_actions)), float(rng.choice([-0.04, -0.3])), nxt)
    return agent, states


def test_act_is_the_adaptive_play_strategy_draw_for_draw():
    # The learner's act() must be AdaptivePlay.select on its tables: the same action and
    # the same generator draws, for known states (windows longer and shorter than
    # sample_size) and unknown ones.
    game = GridGame(3, 3, ((0, 0), (2, 2)), ((2, 2), (0, 0)), success_probability=0.8)
    trained, states = _trained(game, exploration=0.3, memory=6, sample_size=3)
    short = learner("iapq", game=game, exploration=0.3, memory=6, sample_size=3)
    short.observe(states[0], 5, -0.04, states[1])          # a window of 1 < sample_size
    for agent in (trained, short):
        for s in list(range(game.num_joint_states)) * 3:
            twin = np.random.default_rng()
            twin.bit_generator.state = agent.rng.bit_generator.state
            record = agent.records.get(s)
            expected = agent.strategy.select(agent.q_values(s), None if record is None else record.history, twin)
            assert agent.act(s) == expected, s
            assert agent.rng.bit_generator.state == twin.bit_generator.state


def test_learner_exploration_one_is_uniform_and_zero_is_greedy():
    game = GridGame(3, 3, ((0, 0), (2, 2)), ((2, 2), (0, 0)), success_probability=0.8)
    s = game.start_state            # robot 0 at (0,0): Q* prefers E and N (tied)
    explorer = learner("iapq", game=game, exploration=1.0)
    picks = [explorer.act(s) for _ in range(8000)]
    for a in range(4):
        assert picks.count(a) / 8000 == pytest.approx(0.25, abs=0.02)
    greedy_learner = learner("iapq", game=game, exploration=0.0)
    picks = {greedy_learner.act(s) for _ in range(500)}
    assert picks == {E, N}
