"""
The grid stochastic game of the paper's Section 6 (SPEC section 1).

A ``width`` x ``height`` grid, optional obstacle cells and ``n >= 2`` robots, each with
a start and a goal cell. Every robot has the four actions E, W, N, S. A move succeeds
with probability ``success_probability`` (independently per robot) and otherwise the
robot keeps its cell; a move off the grid or into an obstacle keeps the cell too.
Collisions are decided on the realized moves: robots that would end in the same cell
or would swap cells keep their cells and receive ``collision_reward``; reverting a robot
can create a new conflict, so reverting repeats until none is left. Every other robot
receives ``step_reward``. The joint state with every robot on its goal is terminal and
absorbing with reward 0.

States and actions are integers, so that tables, messages and files stay small:

* a cell ``(x, y)`` has index ``x + width * y``;
* a joint state ``(c_0, ..., c_{n-1})`` has index ``sum_j c_j * C**j`` with ``C`` the
  number of cells (robot 0 is the least significant digit);
* a joint action ``(a_0, ..., a_{n-1})`` has index ``sum_j a_j * 4**j``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from itertools import product
from typing import Sequence

import numpy as np

from .errors import ParameterError

ACTION_NAMES = ("E", "W", "N", "S")
ACTION_DELTAS = ((1, 0), (-1, 0), (0, 1), (0, -1))
NUM_ACTIONS = len(ACTION_NAMES)

Cell = tuple[int, int]


GameConfigError = ParameterError


def _pairs(flat: Sequence[int], parameter: str) -> tuple[Cell, ...]:
    values = [int(v) for v in flat]
    if len(values) % 2:
        raise GameConfigError(parameter, f"needs an even number of integers x0, y0, x1, y1, ..., got {len(values)}")
    return tuple((values[i], values[i + 1]) for i in range(0, len(values), 2))


@dataclass(frozen=True)
class GridGame:
    """The grid stochastic game: the rules, a sampled step and the exact joint model."""

    width: int
    height: int
    starts: tuple[Cell, ...]
    goals: tuple[Cell, ...]
    obstacles: frozenset[Cell] = frozenset()
    success_probability: float = 0.99
    step_reward: float = -0.04
    collision_reward: float = -0.3
    discount: float = 0.9

    @classmethod
    def from_flat(cls, width: int, height: int, starts: Sequence[int], goals: Sequence[int],
                  obstacles: Sequence[int] = (), **kwargs) -> "GridGame":
        """Build a game from the flat integer arrays of the parameter files (x0, y0, x1, y1, ...)."""
        return cls(width=int(width), height=int(height), starts=_pairs(starts, "starts"),
                   goals=_pairs(goals, "goals"), obstacles=frozenset(_pairs(obstacles, "obstacles")),
                   **kwargs)

    def __post_init__(self):
        object.__setattr__(self, "starts", tuple(tuple(int(v) for v in c) for c in self.starts))
        object.__setattr__(self, "goals", tuple(tuple(int(v) for v in c) for c in self.goals))
        object.__setattr__(self, "obstacles", frozenset(tuple(int(v) for v in c) for c in self.obstacles))
        object.__setattr__(self, "success_probability", float(self.success_probability))
        object.__setattr__(self, "step_reward", float(self.step_reward))
        object.__setattr__(self, "collision_reward", float(self.collision_reward))
        object.__setattr__(self, "discount", float(self.discount))
        self.validate()

    def validate(self) -> None:
        """Raise :class:`GameConfigError` naming the first parameter that is not allowed."""
        if self.width < 1:
            raise GameConfigError("width", f"must be an integer >= 1, got {self.width}")
        if self.height < 1:
            raise GameConfigError("height", f"must be an integer >= 1, got {self.height}")
        for name, cells in (("obstacles", sorted(self.obstacles)), ("starts", self.starts), ("goals", self.goals)):
            for x, y in cells:
                if not (0 <= x < self.width and 0 <= y < self.height):
                    raise GameConfigError(name, f"cell ({x}, {y}) is off the {self.width} x {self.height} grid "
                                                f"(allowed: 0 <= x < {self.width}, 0 <= y < {self.height})")
        if len(self.starts) < 2:
            raise GameConfigError("starts", f"needs at least 2 robots (x0, y0, x1, y1, ...), got {len(self.starts)}")
        if len(self.goals) != len(self.starts):
            raise GameConfigError("goals", f"needs one goal per robot: {len(self.starts)} starts but "
                                           f"{len(self.goals)} goals")
        for name, cells in (("starts", self.starts), ("goals", self.goals)):
            if len(set(cells)) != len(cells):
                raise GameConfigError(name, f"cells must be distinct, got {list(cells)}")
            for cell in cells:
                if cell in self.obstacles:
                    raise GameConfigError(name, f"cell {cell} is an obstacle")
        if not (0.0 < self.success_probability <= 1.0):
            raise GameConfigError("success_probability", f"must be in (0, 1], got {self.success_probability}")
        if not (0.0 < self.discount < 1.0):
            raise GameConfigError("discount", f"must be in (0, 1), got {self.discount}")
        for name in ("step_reward", "collision_reward"):
            value = getattr(self, name)
            if not np.isfinite(value) or value > 0:
                raise GameConfigError(name, f"must be a finite number <= 0 (action-penalty game), got {value}")

    # ----------------------------------------------------------------------------------
    # Sizes and index conversions
    # ----------------------------------------------------------------------------------
    @property
    def num_robots(self) -> int:
        return len(self.starts)

    @property
    def num_cells(self) -> int:
        return self.width * self.height

    @property
    def num_joint_states(self) -> int:
        return self.num_cells ** self.num_robots

    @property
    def num_joint_actions(self) -> int:
        return NUM_ACTIONS ** self.num_robots

    @property
    def lowest_reward(self) -> float:
        """R_L, the lowest reward of the game (SPEC section 4)."""
        return min(self.step_reward, self.collision_reward, 0.0)

    def cell_index(self, cell: Cell) -> int:
        return cell[0] + self.width * cell[1]

    def cell_of(self, index: int) -> Cell:
        return (index % self.width, index // self.width)

    def encode_state(self, cells: Sequence[Cell]) -> int:
        """Joint state index of a tuple of robot cells."""
        index, base = 0, 1
        for cell in cells:
            index += self.cell_index(cell) * base
            base *= self.num_cells
        return index

    def decode_state(self, state: int) -> tuple[Cell, ...]:
        """Robot cells of a joint state index."""
        return tuple(self.cell_of(c) for c in self.robot_cells(state))

    def robot_cells(self, state: int) -> tuple[int, ...]:
        """Cell indices of every robot in a joint state."""
        num_cells = self.width * self.height
        cells = []
        for _ in range(len(self.starts)):
            state, c = divmod(state, num_cells)
            cells.append(c)
        return tuple(cells)

    def encode_cells(self, cells: Sequence[int]) -> int:
        num_cells = self.width * self.height
        index, base = 0, 1
        for c in cells:
            index += c * base
            base *= num_cells
        return index

    def encode_action(self, actions: Sequence[int]) -> int:
        index, base = 0, 1
        for a in actions:
            index += int(a) * base
            base *= NUM_ACTIONS
        return index

    def decode_action(self, joint_action: int) -> tuple[int, ...]:
        actions = []
        for _ in range(self.num_robots):
            joint_action, a = divmod(joint_action, NUM_ACTIONS)
            actions.append(a)
        return tuple(actions)

    @cached_property
    def start_state(self) -> int:
        """s0: every robot on its start cell."""
        return self.encode_state(self.starts)

    @cached_property
    def terminal_state(self) -> int:
        """Return the absorbing joint state with every robot on its goal."""
        return self.encode_state(self.goals)

    def is_terminal(self, state: int) -> bool:
        return state == self.terminal_state

    @cached_property
    def goal_cells(self) -> tuple[int, ...]:
        return tuple(self.cell_index(g) for g in self.goals)

    # ----------------------------------------------------------------------------------
    # Moves and collisions
    # ----------------------------------------------------------------------------------
    @cached_property
    def move_table(self) -> np.ndarray:
        """``move_table[c, a]``: the cell reached from cell ``c`` by a successful action ``a``."""
        table = np.empty((self.num_cells, NUM_ACTIONS), dtype=np.int64)
        for c in range(self.num_cells):
            x, y = self.cell_of(c)
            for a, (dx, dy) in enumerate(ACTION_DELTAS):
                nx, ny = x + dx, y + dy
                inside = 0 <= nx < self.width and 0 <= ny < self.height
                table[c, a] = nx + self.width * ny if inside and (nx, ny) not in self.obstacles else c
        return table

    @cached_property
    def _move_lists(self) -> list[list[int]]:
        return self.move_table.tolist()

    def resolve(self, current: Sequence[int], proposed: Sequence[int]) -> tuple[list[int], list[bool]]:
        """
        Apply the collision rules to realized moves (cell indices).

        Returns the cells the robots end in and which robots collided. Two robots
        conflict when their proposed cells are equal or when they would swap cells; every
        robot in a conflict keeps its current cell and has collided. Reverting is repeated
        until no conflict is left (a reverted robot can block one behind it, n >= 3).
        """
        n = len(current)
        end = list(proposed)
        collided = [False] * n
        if n == 2:
            # The common case of two robots without a conflict, decided at once.
            a, b = end
            if a != b and not (a == current[1] and b == current[0]):
                return end, collided
        elif len(set(end)) == n:
            # No two robots in one cell: without a swap (the test below) there is no conflict.
            for i in range(n):
                for j in range(i + 1, n):
                    if end[i] == current[j] and end[j] == current[i] and end[i] != current[i]:
                        break
                else:
                    continue
                break
            else:
                return end, collided
        while True:
            # Conflicts are found on all pairs at once, then every conflicting robot reverts.
            conflict = [False] * n
            for i in range(n):
                for j in range(i + 1, n):
                    same_cell = end[i] == end[j]
                    swap = end[i] == current[j] and end[j] == current[i] and end[i] != current[i]
                    if same_cell or swap:
                        conflict[i] = conflict[j] = True
            reverted = False
            for k in range(n):
                if conflict[k]:
                    collided[k] = True
                    if end[k] != current[k]:
                        end[k] = current[k]
                        reverted = True
            if not reverted:
                return end, collided

    def outcome(self, state: int, actions: Sequence[int], successes: Sequence[bool]) -> tuple[int, tuple[float, ...]]:
        """Next state and rewards for given actions and per-robot success flags."""
        if state == self.terminal_state:
            return state, (0.0,) * self.num_robots
        num_cells, moves = self.width * self.height, self._move_lists
        current, proposed = [], []
        for a, ok in zip(actions, successes):         # robot_cells(state), inlined
            state, c = divmod(state, num_cells)
            current.append(c)
            proposed.append(moves[c][a] if ok else c)
        end, collided = self.resolve(current, proposed)
        collision_reward, step_reward = self.collision_reward, self.step_reward
        if True in collided:
            rewards = tuple([collision_reward if hit else step_reward for hit in collided])
        else:
            rewards = (step_reward,) * len(collided)
        return self.encode_cells(end), rewards

    def sample_step(self, state: int, actions: Sequence[int],
                    rng: np.random.Generator) -> tuple[int, tuple[float, ...]]:
        """
        Sample one step of the game with the world's generator.

        Draws exactly one ``rng.random(n)`` per non-terminal step, so a run is a
        deterministic function of the seed and the actions.
        """
        if state == self.terminal_state:
            return state, (0.0,) * self.num_robots
        draws = rng.random(len(self.starts))
        p = self.success_probability
        # The same comparisons as ``draws < p`` on the array, as Python bools.
        return self.outcome(state, actions, [d < p for d in draws.tolist()])

    def transitions(self, state: int, actions: Sequence[int]) -> list[tuple[float, int, tuple[float, ...]]]:
        """Exact outcome distribution of one joint action: ``[(probability, next_state, rewards)]``."""
        if state == self.terminal_state:
            return [(1.0, state, (0.0,) * self.num_robots)]
        p = self.success_probability
        merged: dict[int, list] = {}
        for successes in product((True, False), repeat=self.num_robots):
            prob = 1.0
            for ok in successes:
                prob *= p if ok else 1.0 - p
            if prob == 0.0:
                continue
            nxt, rewards = self.outcome(state, actions, successes)
            if nxt in merged:
                entry = merged[nxt]
                entry[0] += prob
                entry[1] = tuple(r0 + prob * r for r0, r in zip(entry[1], rewards))
            else:
                merged[nxt] = [prob, tuple(prob * r for r in rewards)]
        # Rewards returned are the expected rewards conditional on the next state.
        return [(prob, nxt, tuple(r / prob for r in rsum)) for nxt, (prob, rsum) in merged.items()]

    @cached_property
    def valid_state_mask(self) -> np.ndarray:
        """Joint states in which robots occupy distinct free cells (the reachable kind)."""
        cells = self.joint_cells_array()
        free = np.ones(self.num_cells, dtype=bool)
        for obstacle in self.obstacles:
            free[self.cell_index(obstacle)] = False
        mask = np.all(free[cells], axis=0)
        for i in range(self.num_robots):
            for j in range(i + 1, self.num_robots):
                mask &= cells[i] != cells[j]
        return mask

    def joint_cells_array(self) -> np.ndarray:
        """``cells[j, s]``: robot j's cell index in joint state s, for every joint state."""
        states = np.arange(self.num_joint_states, dtype=np.int64)
        cells = np.empty((self.num_robots, self.num_joint_states), dtype=np.int64)
        for j in range(self.num_robots):
            states, cells[j] = np.divmod(states, self.num_cells)
        return cells

    def joint_model(self) -> "JointModel":
        """Return the exact joint transition model, vectorized over all joint states."""
        return JointModel.build(self)


@dataclass
class JointModel:
    """
    Exact joint model of the game in arrays.

    For each state s, joint action a and success pattern k: ``next_state[s, a, k]`` with
    probability ``probability[k]`` and team reward ``reward[s, a, k]`` (the mean of the
    robots' rewards; every robot's for n = 2).

    The terminal state maps to itself with reward 0. Built with the same collision rules
    as :meth:`GridGame.resolve`, applied to arrays (a test checks both agree on every
    state of small games).
    """

    next_state: np.ndarray   # (S, A, K) int64
    reward: np.ndarray       # (S, A, K) float64, team reward
    probability: np.ndarray  # (K,) float64

    @classmethod
    def build(cls, game: GridGame) -> "JointModel":
        n, S, C = game.num_robots, game.num_joint_states, game.num_cells
        cells = game.joint_cells_array()
        patterns = list(product((True, False), repeat=n))
        p = game.success_probability
        probability = np.array([np.prod([p if ok else 1.0 - p for ok in pat]) for pat in patterns])
        A = game.num_joint_actions
        next_state = np.empty((S, A, len(patterns)), dtype=np.int64)
        reward = np.empty((S, A, len(patterns)), dtype=np.float64)
        weights = C ** np.arange(n, dtype=np.int64)
        for a in range(A):
            actions = game.decode_action(a)
            for k, pat in enumerate(patterns):
                proposed = np.stack([game.move_table[cells[j], actions[j]] if pat[j] else cells[j]
                                     for j in range(n)])
                end, collided = _resolve_arrays(cells, proposed)
                next_state[:, a, k] = weights @ end
                rewards = np.where(collided, game.collision_reward, game.step_reward)
                reward[:, a, k] = rewards.mean(axis=0)
        terminal = game.terminal_state
        next_state[terminal] = terminal
        reward[terminal] = 0.0
        return cls(next_state=next_state, reward=reward, probability=probability)


def _resolve_arrays(current: np.ndarray, proposed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`GridGame.resolve` over many states at once (arrays of shape (n, S))."""
    n = current.shape[0]
    end = proposed.copy()
    collided = np.zeros(current.shape, dtype=bool)
    while True:
        conflict = np.zeros(current.shape, dtype=bool)
        for i in range(n):
            for j in range(i + 1, n):
                same_cell = end[i] == end[j]
                swap = (end[i] == current[j]) & (end[j] == current[i]) & (end[i] != current[i])
                hit = same_cell | swap
                conflict[i] |= hit
                conflict[j] |= hit
        collided |= conflict
        revert = conflict & (end != current)
        if not revert.any():
            return end, collided
        end = np.where(revert, current, end)
