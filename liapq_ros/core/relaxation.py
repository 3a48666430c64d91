"""
Single-agent relaxation MDP_j and its optimal Q-values (SPEC section 2, paper 4.1.2).

MDP_j leaves robot j alone on the grid with the same moves and failure probability. Its
reward (eq. 5) is the best reward over the other robots' cells and actions: 0 on j's own
goal, which is absorbing, and ``step_reward`` elsewhere. Q*_j initializes IAPQ (eq. 3)
and is the upper bound of LIAPQ's labeling (SPEC section 4).
"""

from __future__ import annotations

import numpy as np

from .game import NUM_ACTIONS, GridGame


def relaxation_reward(game: GridGame, robot: int) -> np.ndarray:
    """R(s_j, a_j) of eq. 5 for every cell and action: 0 on the goal, ``step_reward`` elsewhere."""
    reward = np.full((game.num_cells, NUM_ACTIONS), game.step_reward)
    reward[game.goal_cells[robot]] = 0.0
    return reward


def solve_relaxation(game: GridGame, robot: int, tolerance: float = 1e-12,
                     max_iterations: int = 100_000) -> np.ndarray:
    """Q*_j(s_j, a_j) of MDP_j by value iteration on its known model; shape (cells, 4)."""
    move = game.move_table
    p = game.success_probability
    goal = game.goal_cells[robot]
    reward = relaxation_reward(game, robot)
    cells = np.arange(game.num_cells)
    value = np.zeros(game.num_cells)
    for _ in range(max_iterations):
        q = reward + game.discount * (p * value[move] + (1.0 - p) * value[cells, None])
        q[goal] = 0.0
        new_value = q.max(axis=1)
        if np.max(np.abs(new_value - value)) < tolerance:
            value = new_value
            break
        value = new_value
    q = reward + game.discount * (p * value[move] + (1.0 - p) * value[cells, None])
    q[goal] = 0.0
    return q


def learn_relaxation(game: GridGame, robot: int, rng: np.random.Generator, episodes: int = 2000,
                     max_episode_steps: int = 200, learning_rate: float = 0.5,
                     exploration: float = 0.2) -> np.ndarray:
    """
    Q*_j learned by single-agent Q-learning on MDP_j, for when its model is unknown.

    Each episode starts in a uniformly drawn free cell and runs epsilon-greedy to the goal;
    the learning rate of each (cell, action) is ``learning_rate / visits``. Unvisited pairs
    keep the admissible value 0.
    """
    move = game.move_table
    p = game.success_probability
    goal = game.goal_cells[robot]
    reward = relaxation_reward(game, robot)
    free = [c for c in range(game.num_cells) if game.cell_of(c) not in game.obstacles and c != goal]
    q = np.zeros((game.num_cells, NUM_ACTIONS))
    visits = np.zeros((game.num_cells, NUM_ACTIONS), dtype=np.int64)
    for _ in range(episodes):
        cell = free[int(rng.integers(len(free)))]
        for _ in range(max_episode_steps):
            if rng.random() < exploration:
                action = int(rng.integers(NUM_ACTIONS))
            else:
                best = np.flatnonzero(q[cell] == q[cell].max())
                action = int(best[rng.integers(len(best))])
            nxt = move[cell, action] if rng.random() < p else cell
            target = reward[cell, action] + (0.0 if nxt == goal else game.discount * q[nxt].max())
            visits[cell, action] += 1
            alpha = learning_rate / visits[cell, action]
            q[cell, action] += alpha * (target - q[cell, action])
            cell = int(nxt)
            if cell == goal:
                break
    q[goal] = 0.0
    return q


def relaxation_of(game: GridGame, robot: int, config) -> np.ndarray:
    """
    Q*_k of robot ``robot`` as a learner with ``config`` finds it (``config.relaxation``).

    Value iteration on the known model, or Q-learning on MDP_k with the generator stream
    ``[seed, 2, robot]``, ``config.relaxation_episodes`` episodes: the same values in every
    learner that computes robot k's relaxation.
    """
    if config.relaxation == "q_learning":
        rng = np.random.default_rng([config.seed, 2, robot])
        return learn_relaxation(game, robot, rng, episodes=config.relaxation_episodes)
    return solve_relaxation(game, robot)
