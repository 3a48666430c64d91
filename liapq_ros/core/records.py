"""
What a learner keeps per joint state: :class:`StateRecord`, and the labeling's :class:`LabelingSummary`.

Shared by the learners of ``learner.py`` and the team coordination of ``team_learner.py``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .adaptive_play import OpponentHistory
from .game import NUM_ACTIONS


#: Pr_j(Z | s, a_j) of a new record (copied: ``np.ones`` costs more than a copy).
_ONES = np.ones(NUM_ACTIONS)


class StateRecord:
    """Everything agent j has learned in one joint state s."""

    __slots__ = ("q", "updates", "total_updates", "history", "new_successor_probability", "transitions",
                 "reward_sums", "summary", "utilities", "greedy_successors", "choice",
                 "robot_successors", "expected", "reward_moments", "widths", "summary_widths",
                 "sample_next")

    def __init__(self, initial_q: np.ndarray, memory: int, team_size: int = 0):
        self.q = initial_q.copy()                                   # Q_j(s, a_j, a_-j)
        self.updates = np.zeros(initial_q.shape, dtype=np.int64)    # n(s, a)
        self.total_updates = 0
        self.history = OpponentHistory(memory, initial_q.shape[1])  # H_j(s)
        # Pr_j(Z | s, a_j), all 1; with coordination = team Pr_k(Z | s, a_k) of every robot k (rows)
        self.new_successor_probability = np.ones((team_size, NUM_ACTIONS)) if team_size else _ONES.copy()
        # transitions[a_j][s'][a_-j] = how often s -> s' followed the joint action (a_j, a_-j);
        # with ``updates`` and ``reward_sums`` it is the learner's empirical model of s.
        self.transitions: list[dict[int, dict[int, int]]] = [{} for _ in range(NUM_ACTIONS)]
        self.reward_sums = np.zeros(initial_q.shape)                 # sum of r_j after (a_j, a_-j)
        self.summary: "LabelingSummary | None" = None               # cache, reset on change
        self.utilities: list[float] | None = None                   # cache of U_j(Pi_hat(s), .), reset on change
        self.greedy_successors: tuple | None = None  # cache: (BR_j, Tr-successors[, the team choice's index])
        # coordination = team: (utilities, the convention's choice, max of the utilities), cached; and the s' seen
        # after robot k's a_k, robot_successors[k][a_k] (sets), for Pr_k(Z | s, a_k)
        self.choice: tuple[list[float], int, float] | None = None
        self.robot_successors: list[list[set[int]]] | None = (
            [[set() for _ in range(NUM_ACTIONS)] for _ in range(team_size)] if team_size else None)
        # LIAPQ's model: the expected values, cached with what they were computed from:
        # (total_updates, [(s', V(s')) of every non-terminal successor], {flat index: value})
        self.expected: "tuple[int, list[tuple[int, float]], dict[int, float]] | None" = None
        # coordination = team, LIAPQ with confidence > 0: the running mean and sum of squared deviations
        # (Welford) of the rewards seen after each (a_j, a_-j)
        self.reward_moments: "tuple[np.ndarray, np.ndarray] | None" = None
        # ... and the confidence widths, cached: (total_updates, [(s', V(s'))], widths)
        self.widths: "tuple[int, list[tuple[int, float]], np.ndarray] | None" = None
        self.summary_widths: tuple | None = None        # the widths ``summary`` was computed with
        # ... and the joint action (flat index) the team samples at its next step here, set where the
        # labeling failed on a width alone (team_learner.TeamLabeling._unconverged), None otherwise
        self.sample_next: int | None = None


def kept_for(cached: tuple | None, total_updates: int, value_of) -> bool:
    """
    Tell whether a record's cache ``(total_updates, [(s', V(s'))], ...)`` is still of its counts and values.

    The model's expected values and the confidence widths are pure functions of a state's
    counts (which change only with ``total_updates``) and its successors' values: kept with
    both, and reused while ``value_of(s')`` still gives every V(s') they came from.
    """
    if cached is None or cached[0] != total_updates:
        return False
    for nxt, v in cached[1]:
        if value_of(nxt) != v:
            return False
    return True


class LabelingSummary(NamedTuple):
    """What Definition 1 needs of one state, cached until the state changes."""

    greedy_action: int
    converged: bool
    successors: tuple[int, ...]     # s' with Tr(s, BR_j, s', delta) = 1
