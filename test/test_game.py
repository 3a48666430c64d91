"""The grid stochastic game (SPEC section 1): moves, collisions, rewards, the exact model."""

from __future__ import annotations

from collections import defaultdict
from itertools import product

import numpy as np
import pytest

from liapq_ros.core.errors import ParameterError
from liapq_ros.core.game import ACTION_NAMES, NUM_ACTIONS, GridGame, JointModel

E, W, N, S = 0, 1, 2, 3
STEP, HIT = -0.04, -0.3


def corridor(width: int, starts, goals, **kwargs) -> GridGame:
    """Return a width x 1 corridor; cells are given by their x coordinate (cell index == x)."""
    return GridGame(width=width, height=1, starts=tuple((x, 0) for x in starts),
                    goals=tuple((x, 0) for x in goals), **kwargs)


# --------------------------------------------------------------------------------------
# Indices and moves
# --------------------------------------------------------------------------------------
def test_action_order_and_index_conventions():
    assert ACTION_NAMES == ("E", "W", "N", "S")
    game = GridGame(3, 2, ((0, 0), (2, 1)), ((2, 0), (0, 1)))
    # cell (x, y) -> x + width * y; state = c0 + C * c1 (robot 0 least significant)
    assert game.cell_index((2, 1)) == 5
    assert game.cell_of(5) == (2, 1)
    assert game.start_state == 0 + 6 * 5
    assert game.terminal_state == 2 + 6 * 3
    assert game.decode_state(game.start_state) == ((0, 0), (2, 1))
    assert game.robot_cells(game.encode_state([(1, 1), (2, 0)])) == (4, 2)
    assert game.encode_action([W, S]) == 1 + 4 * 3
    assert game.decode_action(13) == (W, S)
    assert game.num_joint_states == 36 and game.num_joint_actions == 16
    for s in range(game.num_joint_states):
        assert game.encode_cells(game.robot_cells(s)) == s
    for a in range(game.num_joint_actions):
        assert game.encode_action(game.decode_action(a)) == a


def test_move_table_walls_and_obstacles_keep_the_cell():
    # 3 x 2 grid, obstacle at (1, 0).   y=1: 3 4 5
    #                                   y=0: 0 # 2
    game = GridGame(3, 2, ((0, 0), (2, 0)), ((0, 1), (2, 1)), obstacles=frozenset({(1, 0)}))
    move = game.move_table
    assert move[0, E] == 0      # into the obstacle: stays
    assert move[0, W] == 0      # off the grid (west wall)
    assert move[0, S] == 0      # off the grid (south wall)
    assert move[0, N] == 3
    assert move[2, W] == 2      # into the obstacle from the east
    assert move[2, E] == 2
    assert move[4, S] == 4      # into the obstacle from above
    assert move[4, E] == 5 and move[4, W] == 3
    assert move[5, N] == 5      # north wall


def test_wall_and_obstacle_bumps_in_outcome_keep_the_cell_and_pay_step_reward():
    game = GridGame(3, 2, ((0, 0), (2, 0)), ((0, 1), (2, 1)), obstacles=frozenset({(1, 0)}))
    s = game.encode_state([(0, 0), (2, 0)])
    nxt, rewards = game.outcome(s, (E, E), (True, True))   # obstacle bump, east wall bump
    assert nxt == s
    assert rewards == (STEP, STEP)


# --------------------------------------------------------------------------------------
# Collision rules (resolve works on cell indices; in a corridor index == x)
# --------------------------------------------------------------------------------------
def test_same_target_cell_collides_and_both_keep_their_cells():
    game = corridor(3, (0, 2), (2, 0))
    end, collided = game.resolve([0, 2], [1, 1])
    assert end == [0, 2] and collided == [True, True]
    nxt, rewards = game.outcome(game.encode_cells([0, 2]), (E, W), (True, True))
    assert game.robot_cells(nxt) == (0, 2)
    assert rewards == (HIT, HIT)


def test_swap_collides():
    game = corridor(3, (0, 1), (1, 0))
    end, collided = game.resolve([0, 1], [1, 0])
    assert end == [0, 1] and collided == [True, True]
    nxt, rewards = game.outcome(game.encode_cells([0, 1]), (E, W), (True, True))
    assert game.robot_cells(nxt) == (0, 1) and rewards == (HIT, HIT)


def test_moving_into_a_staying_robot_collides_both():
    game = corridor(3, (0, 1), (2, 0))
    # robot 1 stays by bumping into the north wall (height 1)
    end, collided = game.resolve([0, 1], [1, 1])
    assert end == [0, 1] and collided == [True, True]
    nxt, rewards = game.outcome(game.encode_cells([0, 1]), (E, N), (True, True))
    assert game.robot_cells(nxt) == (0, 1) and rewards == (HIT, HIT)
    # robot 1 stays because its move failed: the same collision
    nxt, rewards = game.outcome(game.encode_cells([0, 1]), (E, E), (True, False))
    assert game.robot_cells(nxt) == (0, 1) and rewards == (HIT, HIT)


def test_failed_move_keeps_the_cell_and_avoids_the_collision_it_would_have_caused():
    game = corridor(3, (0, 2), (2, 0))
    s = game.encode_cells([0, 2])
    # both aim at cell 1; robot 0 fails, so robot 1 arrives alone
    nxt, rewards = game.outcome(s, (E, W), (False, True))
    assert game.robot_cells(nxt) == (0, 1) and rewards == (STEP, STEP)
    # both fail: nobody moves, nobody collides
    nxt, rewards = game.outcome(s, (E, W), (False, False))
    assert nxt == s and rewards == (STEP, STEP)


def test_train_following_is_not_a_collision():
    game = corridor(3, (0, 1), (1, 2))
    # robot 0 moves into robot 1's cell while robot 1 moves away
    end, collided = game.resolve([0, 1], [1, 2])
    assert end == [1, 2] and collided == [False, False]
    nxt, rewards = game.outcome(game.encode_cells([0, 1]), (E, E), (True, True))
    assert game.robot_cells(nxt) == (1, 2) and rewards == (STEP, STEP)


def test_three_robot_chain_revert_creates_a_new_conflict_and_every_reverted_robot_collided():
    # corridor 0 1 2 3: robot 2 at 0 -> 1 (follows robot 0), robot 0 at 1 -> 2, robot 1 at 3 -> 2.
    # Round 1: robots 0 and 1 target cell 2 -> both revert (0 back to 1, 1 back to 3).
    # Round 2: robot 2 now targets cell 1 where reverted robot 0 is -> robot 2 reverts too.
    game = corridor(4, (1, 3, 0), (3, 0, 2))
    end, collided = game.resolve([1, 3, 0], [2, 2, 1])
    assert end == [1, 3, 0]
    assert collided == [True, True, True]
    nxt, rewards = game.outcome(game.encode_cells([1, 3, 0]), (E, W, E), (True, True, True))
    assert game.robot_cells(nxt) == (1, 3, 0)
    assert rewards == (HIT, HIT, HIT)


def test_three_robot_train_without_conflict_moves_everyone():
    game = corridor(4, (0, 1, 2), (1, 2, 3))
    end, collided = game.resolve([0, 1, 2], [1, 2, 3])
    assert end == [1, 2, 3] and collided == [False, False, False]


def test_longer_chain_of_reverts_four_robots():
    # corridor 0..4: robots at 0, 1, 2 all move E (a train), robot 3 at 4 moves W into 3.
    # Round 1: robot 2 (2->3) and robot 3 (4->3) conflict -> revert.
    # Round 2: robot 1 (1->2) now meets reverted robot 2 -> revert.
    # Round 3: robot 0 (0->1) meets reverted robot 1 -> revert. Everyone collided.
    game = corridor(5, (0, 1, 2, 4), (1, 2, 3, 0))
    end, collided = game.resolve([0, 1, 2, 4], [1, 2, 3, 3])
    assert end == [0, 1, 2, 4]
    assert collided == [True, True, True, True]


def test_three_robot_rotation_is_not_a_collision():
    # 2 x 2 grid, cells 0 (0,0), 1 (1,0), 2 (0,1), 3 (1,1). Robots at 0, 1, 3 rotate:
    # 0 -> 1, 1 -> 3, 3 -> 2. No two end in the same cell and no two swap cells, so by the
    # rules (same cell or swap) nobody collides: a train around the corner.
    game = GridGame(2, 2, ((0, 0), (1, 0), (1, 1)), ((1, 1), (0, 0), (0, 1)))
    end, collided = game.resolve([0, 1, 3], [1, 3, 2])
    assert end == [1, 3, 2] and collided == [False, False, False]
    # a full 4-cycle needs 4 robots; with 3 robots and the cycle closed onto robot 0's cell
    # (3 -> 0 would be diagonal) it cannot happen, so check the pairwise swap inside it instead
    end, collided = game.resolve([0, 1, 3], [1, 0, 3])
    assert end == [0, 1, 3] and collided == [True, True, False]


def test_uninvolved_robot_is_not_collided():
    game = corridor(5, (0, 2, 4), (1, 3, 0))
    # robots 0 and 1 conflict on cell 1, robot 2 moves freely from 4 to 3
    end, collided = game.resolve([0, 2, 4], [1, 1, 3])
    assert end == [0, 2, 3] and collided == [True, True, False]


# --------------------------------------------------------------------------------------
# Terminal state and rewards
# --------------------------------------------------------------------------------------
def test_terminal_state_is_absorbing_with_zero_reward():
    game = corridor(3, (0, 2), (1, 2))
    t = game.terminal_state
    assert game.is_terminal(t)
    rng = np.random.default_rng(0)
    for actions in product(range(NUM_ACTIONS), repeat=2):
        assert game.transitions(t, actions) == [(1.0, t, (0.0, 0.0))]
        assert game.sample_step(t, actions, rng) == (t, (0.0, 0.0))
        assert game.outcome(t, actions, (True, True)) == (t, (0.0, 0.0))


def test_robot_on_its_goal_still_pays_the_step_reward():
    game = corridor(3, (0, 2), (1, 2))
    s = game.encode_cells([0, 2])          # robot 1 already on its goal
    nxt, rewards = game.outcome(s, (W, N), (True, True))   # both bump walls
    assert nxt == s and rewards == (STEP, STEP)
    nxt, rewards = game.outcome(s, (E, N), (True, True))   # robot 0 arrives: terminal now
    assert game.is_terminal(nxt) and rewards == (STEP, STEP)


def test_lowest_reward():
    assert corridor(3, (0, 2), (1, 2)).lowest_reward == HIT
    assert corridor(3, (0, 2), (1, 2), step_reward=-1.0).lowest_reward == -1.0


# --------------------------------------------------------------------------------------
# Sampling and the exact model
# --------------------------------------------------------------------------------------
def test_sample_step_is_reproducible_with_a_seed():
    game = GridGame(3, 3, ((0, 0), (2, 2)), ((2, 2), (0, 0)), success_probability=0.6)

    def run(seed):
        rng = np.random.default_rng(seed)
        action_rng = np.random.default_rng(99)
        s, out = game.start_state, []
        for _ in range(200):
            actions = tuple(int(a) for a in action_rng.integers(NUM_ACTIONS, size=2))
            s, rewards = game.sample_step(s, actions, rng)
            out.append((s, rewards))
            if game.is_terminal(s):
                s = game.start_state
        return out

    assert run(5) == run(5)
    assert run(5) != run(6)


def test_sample_step_draws_exactly_one_random_vector_per_step():
    game = GridGame(3, 3, ((0, 0), (2, 2)), ((2, 2), (0, 0)), success_probability=0.6)
    rng, twin = np.random.default_rng(3), np.random.default_rng(3)
    game.sample_step(game.start_state, (E, W), rng)
    twin.random(2)
    assert rng.random() == twin.random()


def test_sample_step_frequencies_match_transitions():
    game = GridGame(3, 3, ((0, 0), (2, 0)), ((2, 0), (0, 0)), success_probability=0.7)
    s, actions = game.start_state, (E, W)
    rng = np.random.default_rng(11)
    counts = defaultdict(int)
    trials = 20000
    for _ in range(trials):
        counts[game.sample_step(s, actions, rng)[0]] += 1
    for prob, nxt, _ in game.transitions(s, actions):
        assert abs(counts[nxt] / trials - prob) < 0.015


def test_transitions_of_a_head_on_corridor_by_hand():
    # corridor 0 1 2, robots at 0 and 2 both move toward 1, p = 0.8:
    #   both succeed (0.64): same cell -> both stay, both collide (-0.3, -0.3)
    #   only robot 0 (0.16): (1, 2), step rewards;  only robot 1 (0.16): (0, 1)
    #   both fail (0.04): stay, step rewards.  Staying merges 0.64 + 0.04 = 0.68 with the
    #   conditional expected reward (0.64 * -0.3 + 0.04 * -0.04) / 0.68.
    game = corridor(3, (0, 2), (2, 0), success_probability=0.8)
    s = game.encode_cells([0, 2])
    out = {nxt: (prob, rewards) for prob, nxt, rewards in game.transitions(s, (E, W))}
    assert set(out) == {s, game.encode_cells([1, 2]), game.encode_cells([0, 1])}
    prob, rewards = out[s]
    assert prob == pytest.approx(0.68, abs=1e-15)
    expected = (0.64 * HIT + 0.04 * STEP) / 0.68
    assert rewards == pytest.approx((expected, expected), abs=1e-15)
    assert out[game.encode_cells([1, 2])][0] == pytest.approx(0.16, abs=1e-15)
    assert out[game.encode_cells([1, 2])][1] == (STEP, STEP)
    assert out[game.encode_cells([0, 1])][0] == pytest.approx(0.16, abs=1e-15)


def test_transitions_with_p_one_is_deterministic():
    game = corridor(3, (0, 2), (2, 0), success_probability=1.0)
    s = game.encode_cells([0, 2])
    assert game.transitions(s, (E, E)) == [(1.0, game.encode_cells([1, 2]), (STEP, STEP))]


def _compare_with_joint_model(game: GridGame) -> None:
    model = game.joint_model()
    assert isinstance(model, JointModel)
    S, A = game.num_joint_states, game.num_joint_actions
    K = 2 ** game.num_robots
    assert model.next_state.shape == (S, A, K) and model.reward.shape == (S, A, K)
    assert model.probability.sum() == pytest.approx(1.0, abs=1e-12)
    for s in range(S):
        for a in range(A):
            actions = game.decode_action(a)
            outcomes = game.transitions(s, actions)
            assert abs(sum(p for p, _, _ in outcomes) - 1.0) < 1e-12
            mine = {nxt: p for p, nxt, _ in outcomes}
            assert len(mine) == len(outcomes)           # next states are merged
            theirs = defaultdict(float)
            for k in range(K):
                theirs[int(model.next_state[s, a, k])] += model.probability[k]
            theirs = {nxt: p for nxt, p in theirs.items() if p > 0}
            assert set(mine) == set(theirs), (s, actions)
            for nxt in mine:
                assert abs(mine[nxt] - theirs[nxt]) < 1e-12, (s, actions, nxt)
            expected_team = sum(p * sum(r) / len(r) for p, _, r in outcomes)
            assert abs(expected_team - float(model.reward[s, a] @ model.probability)) < 1e-12, (s, actions)


def test_transitions_match_joint_model_3x3_two_robots():
    _compare_with_joint_model(GridGame(3, 3, ((0, 0), (2, 2)), ((2, 2), (0, 0)), success_probability=0.8))


def test_transitions_match_joint_model_3x3_two_robots_with_obstacle():
    _compare_with_joint_model(GridGame(3, 3, ((0, 0), (2, 0)), ((2, 0), (0, 0)),
                                       obstacles=frozenset({(1, 1)}), success_probability=0.7))


def test_transitions_match_joint_model_three_robots():
    # 2 x 2 grid, 3 robots: 64 joint states x 64 joint actions, swaps, trains and chains.
    _compare_with_joint_model(GridGame(2, 2, ((0, 0), (1, 0), (1, 1)), ((1, 1), (0, 0), (0, 1)),
                                       success_probability=0.75))


def test_transitions_match_joint_model_three_robot_corridor():
    # 4 x 1 corridor: every chain-of-reverts case of three robots in a line.
    _compare_with_joint_model(GridGame(4, 1, ((0, 0), (1, 0), (3, 0)), ((3, 0), (2, 0), (0, 0)),
                                       success_probability=0.6))


def test_transitions_rewards_are_the_outcome_rewards_per_robot():
    # Per robot, not only the team mean: enumerate success patterns through outcome().
    game = GridGame(3, 2, ((0, 0), (2, 0), (1, 1)), ((2, 0), (0, 0), (1, 0)), success_probability=0.75)
    p = game.success_probability
    for s in np.flatnonzero(game.valid_state_mask)[::5]:
        for a in range(0, game.num_joint_actions, 3):
            actions = game.decode_action(a)
            expected = defaultdict(lambda: [0.0, np.zeros(3)])
            for pattern in product((True, False), repeat=3):
                prob = np.prod([p if ok else 1 - p for ok in pattern])
                nxt, rewards = game.outcome(int(s), actions, pattern)
                expected[nxt][0] += prob
                expected[nxt][1] += prob * np.array(rewards)
            for prob, nxt, rewards in game.transitions(int(s), actions):
                assert prob == pytest.approx(expected[nxt][0], abs=1e-12)
                assert np.allclose(np.array(rewards) * prob, expected[nxt][1], atol=1e-12)


def test_joint_model_terminal_row_is_absorbing():
    game = GridGame(3, 3, ((0, 0), (2, 2)), ((2, 2), (0, 0)))
    model = game.joint_model()
    t = game.terminal_state
    assert np.all(model.next_state[t] == t)
    assert np.all(model.reward[t] == 0.0)


def test_valid_state_mask():
    game = GridGame(3, 1, ((0, 0), (2, 0)), ((2, 0), (0, 0)), obstacles=frozenset({(1, 0)}))
    # cells 0 and 2 are free; valid: robots on distinct free cells -> (0, 2) and (2, 0)
    valid = {int(s) for s in np.flatnonzero(game.valid_state_mask)}
    assert valid == {game.encode_cells([0, 2]), game.encode_cells([2, 0])}


# --------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------
def _error(**kwargs) -> ParameterError:
    base = dict(width=3, height=3, starts=((0, 0), (2, 2)), goals=((2, 2), (0, 0)))
    base.update(kwargs)
    with pytest.raises(ParameterError) as info:
        GridGame(**base)
    return info.value


@pytest.mark.parametrize("kwargs, parameter", [
    (dict(starts=((3, 0), (2, 2))), "starts"),                          # x off grid
    (dict(starts=((0, -1), (2, 2))), "starts"),                         # y off grid
    (dict(goals=((2, 3), (0, 0))), "goals"),
    (dict(obstacles=frozenset({(5, 5)})), "obstacles"),
    (dict(obstacles=frozenset({(0, 0)})), "starts"),                    # start on an obstacle
    (dict(obstacles=frozenset({(0, 0)}), starts=((1, 0), (2, 2))), "goals"),  # goal on an obstacle
    (dict(starts=((1, 1), (1, 1))), "starts"),                          # shared start
    (dict(goals=((1, 1), (1, 1))), "goals"),                            # shared goal
    (dict(starts=((0, 0),), goals=((2, 2),)), "starts"),                # one robot
    (dict(goals=((2, 2),)), "goals"),                                   # goal count
    (dict(success_probability=0.0), "success_probability"),
    (dict(success_probability=-0.1), "success_probability"),
    (dict(success_probability=1.5), "success_probability"),
    (dict(discount=0.0), "discount"),
    (dict(discount=1.0), "discount"),
    (dict(discount=1.2), "discount"),
    (dict(step_reward=0.5), "step_reward"),
    (dict(collision_reward=float("nan")), "collision_reward"),
    (dict(width=0), "width"),
    (dict(height=0), "height"),
])
def test_invalid_games_name_the_parameter(kwargs, parameter):
    error = _error(**kwargs)
    assert error.parameter == parameter
    assert str(error).startswith(parameter + ":")


def test_boundary_values_are_accepted():
    GridGame(3, 3, ((0, 0), (2, 2)), ((2, 2), (0, 0)), success_probability=1.0, discount=0.999)
    GridGame(3, 3, ((0, 0), (2, 2)), ((2, 2), (0, 0)), success_probability=1e-9, discount=1e-9)


def test_from_flat():
    game = GridGame.from_flat(4, 2, [0, 0, 3, 0], [3, 1, 0, 1], [1, 0], success_probability=0.8)
    assert game.starts == ((0, 0), (3, 0)) and game.goals == ((3, 1), (0, 1))
    assert game.obstacles == frozenset({(1, 0)})
    assert game.success_probability == 0.8
    with pytest.raises(ParameterError) as info:
        GridGame.from_flat(4, 2, [0, 0, 3], [3, 1, 0, 1])
    assert info.value.parameter == "starts"


def plain_resolve(current, proposed):
    """Apply the collision rules of GridGame.resolve without its shortcuts: revert conflicts until none is left."""
    n, end, collided = len(current), list(proposed), [False] * len(current)
    while True:
        conflict = [False] * n
        for i in range(n):
            for j in range(i + 1, n):
                swap = end[i] == current[j] and end[j] == current[i] and end[i] != current[i]
                if end[i] == end[j] or swap:
                    conflict[i] = conflict[j] = True
        reverted = False
        for k in range(n):
            if conflict[k]:
                collided[k] = True
                if end[k] != current[k]:
                    end[k], reverted = current[k], True
        if not reverted:
            return end, collided


@pytest.mark.parametrize("num_robots", [2, 3, 4])
def test_resolve_shortcuts_are_the_plain_rules(num_robots):
    game = corridor(8, range(num_robots), range(7, 7 - num_robots, -1))     # resolve reads only the cells
    rng = np.random.default_rng(num_robots)
    for _ in range(5000):
        current = [int(c) for c in rng.integers(0, 4, size=num_robots)]    # a few cells: many conflicts
        proposed = [c if rng.random() < 0.3 else int(rng.integers(0, 4)) for c in current]
        assert game.resolve(current, proposed) == plain_resolve(current, proposed), (current, proposed)
