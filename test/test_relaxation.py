"""The single-agent relaxation MDP_j (SPEC section 2): exact values and admissibility."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from liapq_ros.core.evaluation import solve_team_optimum
from liapq_ros.core.game import GridGame
from liapq_ros.core.relaxation import learn_relaxation, relaxation_reward, solve_relaxation

E, W, N, S = 0, 1, 2, 3
R = -0.04


def corridor_values(p: float, gamma: float, r: float, distances: int) -> list[float]:
    """
    V_d of a cell at shortest-path distance d from the goal, by hand.

    On the goal V_0 = 0 (absorbing, reward 0). Elsewhere the best action moves one cell
    closer with probability p and stays with probability 1 - p:
        V_d = r + gamma (p V_{d-1} + (1 - p) V_d)  =>  V_d = (r + gamma p V_{d-1}) / (1 - gamma (1 - p)).
    In particular V_1 = r / (1 - gamma (1 - p)).
    """
    values = [0.0]
    for _ in range(distances):
        values.append((r + gamma * p * values[-1]) / (1.0 - gamma * (1.0 - p)))
    return values


@pytest.mark.parametrize("p, gamma", [(0.8, 0.9), (1.0, 0.9), (0.99, 0.5)])
def test_value_iteration_on_a_1x4_corridor_by_hand(p, gamma):
    # cells 0 1 2 3, robot 0's goal is cell 3, robot 1's goal is cell 0.
    game = GridGame(4, 1, ((0, 0), (3, 0)), ((3, 0), (0, 0)), success_probability=p, discount=gamma)
    q = solve_relaxation(game, 0)
    assert q.shape == (4, 4)
    V = corridor_values(p, gamma, R, 3)       # V[d], d = distance to cell 3
    v = {3: V[0], 2: V[1], 1: V[2], 0: V[3]}
    assert V[1] == pytest.approx(R / (1 - gamma * (1 - p)), abs=1e-15)
    # the goal: every action is worth 0
    assert np.all(q[3] == 0.0)
    for cell in (0, 1, 2):
        assert q[cell, E] == pytest.approx(v[cell], abs=1e-10)
        # N and S bump the wall: keep the cell for sure -> r + gamma V(cell)
        assert q[cell, N] == pytest.approx(R + gamma * v[cell], abs=1e-10)
        assert q[cell, S] == pytest.approx(R + gamma * v[cell], abs=1e-10)
    # W: from cell 0 a wall bump, otherwise one step back
    assert q[0, W] == pytest.approx(R + gamma * v[0], abs=1e-10)
    for cell in (1, 2):
        assert q[cell, W] == pytest.approx(R + gamma * (p * v[cell - 1] + (1 - p) * v[cell]), abs=1e-10)
    # robot 1 mirrors robot 0: its goal is cell 0
    q1 = solve_relaxation(game, 1)
    assert np.allclose(q1[::-1, [W, E, N, S]], q, atol=1e-10)


def test_value_iteration_on_a_1x3_corridor_exact_numbers():
    # p = 0.8, gamma = 0.9, r = -0.04: 1 - gamma (1 - p) = 0.82
    #   V(goal) = 0
    #   V(next to goal) = -0.04 / 0.82                    = -0.04878048780...
    #   V(two away) = (-0.04 + 0.72 * V1) / 0.82           = -0.09161213563...
    game = GridGame(3, 1, ((0, 0), (2, 0)), ((2, 0), (0, 0)), success_probability=0.8, discount=0.9)
    q = solve_relaxation(game, 0)
    v1 = -0.04 / 0.82
    v2 = (-0.04 + 0.72 * v1) / 0.82
    assert q.max(axis=1) == pytest.approx([v2, v1, 0.0], abs=1e-12)
    assert v1 == pytest.approx(-0.0487804878, abs=1e-10)
    assert v2 == pytest.approx(-0.0916121356, abs=1e-10)


def bfs_distances(game: GridGame, goal: int) -> dict[int, int]:
    move = game.move_table
    dist, queue = {goal: 0}, deque([goal])
    while queue:
        c = queue.popleft()
        for d in range(game.num_cells):
            if d in dist or game.cell_of(d) in game.obstacles:
                continue
            if c in move[d]:
                dist[d] = dist[c] + 1
                queue.append(d)
    return dist


def test_relaxation_values_follow_the_shortest_path_distance_around_obstacles():
    # 4 x 3 with a wall segment: the value of a cell depends only on its distance.
    obstacles = frozenset({(1, 0), (1, 1), (2, 1)})
    game = GridGame(4, 3, ((0, 0), (3, 2)), ((3, 0), (0, 2)), obstacles=obstacles,
                    success_probability=0.85, discount=0.9)
    for robot in (0, 1):
        q = solve_relaxation(game, robot)
        dist = bfs_distances(game, game.goal_cells[robot])
        V = corridor_values(0.85, 0.9, R, max(dist.values()))
        for cell, d in dist.items():
            assert q[cell].max() == pytest.approx(V[d], abs=1e-10), (robot, game.cell_of(cell))
        assert q[game.goal_cells[robot]].tolist() == [0.0] * 4


def test_relaxation_reward():
    game = GridGame(3, 2, ((0, 0), (2, 0)), ((2, 1), (0, 1)))
    reward = relaxation_reward(game, 0)
    assert reward.shape == (6, 4)
    assert np.all(reward[game.cell_index((2, 1))] == 0.0)
    mask = np.ones(6, dtype=bool)
    mask[game.cell_index((2, 1))] = False
    assert np.all(reward[mask] == game.step_reward)


ADMISSIBILITY_GAMES = [
    GridGame(3, 3, ((0, 0), (2, 2)), ((2, 2), (0, 0)), success_probability=0.8),
    GridGame(3, 3, ((0, 0), (2, 0)), ((2, 0), (0, 0)), obstacles=frozenset({(1, 1)}), success_probability=0.9),
    GridGame(4, 3, ((0, 0), (3, 0)), ((3, 0), (0, 0)), obstacles=frozenset({(1, 1), (2, 1)}),
             success_probability=0.7, collision_reward=-1.0),
    GridGame(3, 2, ((0, 0), (1, 0)), ((1, 0), (2, 0)), success_probability=0.8),
]


@pytest.mark.parametrize("game", ADMISSIBILITY_GAMES, ids=range(len(ADMISSIBILITY_GAMES)))
def test_relaxation_is_an_upper_bound_of_the_team_optimum(game):
    # Two robots collide together, so each robot's own value under the team optimum is V*;
    # the relaxation drops the other robot, so max_a Q*_j(s_j, a) >= V*(s) for every s.
    optimum = solve_team_optimum(game)
    cells = game.joint_cells_array()
    valid = game.valid_state_mask
    for robot in range(game.num_robots):
        bound = solve_relaxation(game, robot).max(axis=1)[cells[robot]]
        assert np.all(bound[valid] >= optimum.value[valid] - 1e-12)
    # ... and it is tight where the robots do not meet: the terminal state.
    assert optimum.value[game.terminal_state] == 0.0


def test_relaxation_bounds_the_mean_team_value_for_three_robots():
    # For n = 3 the team reward is the robots' mean, so V*(s) <= mean_j max_a Q*_j(s_j, a).
    game = GridGame(3, 2, ((0, 0), (1, 0), (2, 1)), ((2, 1), (0, 0), (0, 1)), success_probability=0.8)
    optimum = solve_team_optimum(game)
    cells = game.joint_cells_array()
    bound = np.mean([solve_relaxation(game, j).max(axis=1)[cells[j]] for j in range(3)], axis=0)
    valid = game.valid_state_mask
    assert np.all(bound[valid] >= optimum.value[valid] - 1e-12)


def test_learned_relaxation_approaches_value_iteration():
    # Q-learning with rate learning_rate / visits converges slowly for gamma = 0.9 (its
    # error shrinks roughly like visits^-0.2), so the test asks for progress, the right
    # sign of the error (learned values start at the admissible 0 and stay optimistic)
    # and a modest distance after 8000 episodes.
    game = GridGame(3, 3, ((0, 0), (2, 2)), ((2, 2), (0, 0)), success_probability=0.9)
    goal = game.goal_cells[0]
    free = [c for c in range(game.num_cells) if c != goal]
    exact = solve_relaxation(game, 0).max(axis=1)[free]

    def error(episodes):
        learned = learn_relaxation(game, 0, np.random.default_rng(4), episodes=episodes)
        assert learned.shape == (game.num_cells, 4)
        assert np.all(learned[goal] == 0.0)
        diff = learned.max(axis=1)[free] - exact
        assert np.all(diff >= -0.005)
        return float(np.max(np.abs(diff)))

    coarse, fine = error(300), error(8000)
    assert fine < coarse
    assert fine < 0.04
    # next to the goal the values are already accurate
    learned = learn_relaxation(game, 0, np.random.default_rng(4), episodes=2000)
    for cell in (game.cell_index((1, 2)), game.cell_index((2, 1))):
        assert learned[cell].max() == pytest.approx(game.step_reward / (1 - 0.9 * 0.1), abs=2e-3)


def test_learned_relaxation_is_reproducible_with_a_seed():
    game = GridGame(3, 2, ((0, 0), (2, 1)), ((2, 1), (0, 0)), success_probability=0.8)
    a = learn_relaxation(game, 1, np.random.default_rng(9), episodes=200)
    b = learn_relaxation(game, 1, np.random.default_rng(9), episodes=200)
    c = learn_relaxation(game, 1, np.random.default_rng(10), episodes=200)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
