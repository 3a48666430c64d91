"""Young's adaptive play over the other robots' joint actions (SPEC section 3).

Agent j keeps, for each joint state s, the history H_j(s) of the last ``memory`` joint
actions of the other robots observed in s. To act it samples ``sample_size`` entries of
H_j(s) without replacement (all of them if fewer) and best-responds to their empirical
distribution, with random tie-breaking and ``exploration``.
"""

from __future__ import annotations

from .errors import ParameterError

from collections import deque

import numpy as np


class OpponentHistory:
    """H_j(s): a bounded window of the others' joint actions with running counts."""

    __slots__ = ("window", "counts")

    def __init__(self, memory: int, num_other_actions: int):
        self.window: deque[int] = deque(maxlen=memory)
        self.counts = np.zeros(num_other_actions, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.window)

    def record(self, other_action: int) -> None:
        if len(self.window) == self.window.maxlen:
            self.counts[self.window[0]] -= 1
        self.window.append(other_action)
        self.counts[other_action] += 1

    def distribution(self) -> np.ndarray:
        """Empirical distribution of the whole window (uniform when empty)."""
        total = len(self.window)
        if total == 0:
            return np.full(len(self.counts), 1.0 / len(self.counts))
        return self.counts / total


class AdaptivePlay:
    """The adaptive-play strategy: sampled empirical distribution, best response, exploration."""

    def __init__(self, memory: int, sample_size: int, exploration: float, num_actions: int):
        if memory < 1:
            raise ParameterError("memory", f"must be an integer >= 1, got {memory}")
        if not (1 <= sample_size <= memory):
            raise ParameterError("sample_size", f"must be an integer in [1, memory={memory}], got {sample_size}")
        if not (0.0 <= exploration <= 1.0):
            raise ParameterError("exploration", f"must be in [0, 1], got {exploration}")
        self.memory = memory
        self.sample_size = sample_size
        self.exploration = exploration
        self.num_actions = num_actions

    def sampled_distribution(self, history: OpponentHistory | None, num_other_actions: int,
                             rng: np.random.Generator) -> np.ndarray:
        """Pi_hat_-j(s) from ``sample_size`` entries drawn without replacement."""
        if history is None or len(history) == 0:
            return np.full(num_other_actions, 1.0 / num_other_actions)
        if len(history) <= self.sample_size:
            return history.distribution()
        picks = rng.choice(len(history), size=self.sample_size, replace=False)
        window = history.window
        counts = np.bincount([window[i] for i in picks], minlength=num_other_actions)
        return counts / self.sample_size

    def select(self, q: np.ndarray, history: OpponentHistory | None, rng: np.random.Generator) -> int:
        """An action for a state with joint Q-values ``q`` (own action x others' joint action).

        Draw order (fixed, so runs replay bit for bit): one uniform for exploration; if
        exploring, one integer for the action; else the history sample (when the window
        is longer than ``sample_size``) and one integer when the best response is tied.
        """
        if rng.random() < self.exploration:
            return int(rng.integers(self.num_actions))
        utilities = q @ self.sampled_distribution(history, q.shape[1], rng)
        return break_ties(utilities, rng)


#: Utilities within this distance of the maximum count as tied.
TIE_TOLERANCE = 1e-12


def break_ties(utilities: np.ndarray, rng: np.random.Generator) -> int:
    """argmax with ties broken uniformly by ``rng`` (no draw when the maximum is unique)."""
    best = np.flatnonzero(utilities >= utilities.max() - TIE_TOLERANCE)
    if len(best) == 1:
        return int(best[0])
    return int(best[rng.integers(len(best))])


def greedy(utilities: np.ndarray) -> int:
    """Deterministic argmax: the lowest action index among the tied maxima."""
    return int(np.argmax(utilities >= utilities.max() - TIE_TOLERANCE))
