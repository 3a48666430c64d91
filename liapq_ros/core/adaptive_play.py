"""
Young's adaptive play over the other robots' joint actions (SPEC section 3).

Agent j keeps, for each joint state s, the history H_j(s) of the last ``memory`` joint
actions of the other robots observed in s. To act it samples ``sample_size`` entries of
H_j(s) without replacement (all of them if fewer) and best-responds to their empirical
distribution, with random tie-breaking and ``exploration``.

Speed notes (the learning loop calls these for every step of every robot): the arrays
are tiny (4 x 4^(n-1)), so the scalar decisions (max, ties, argmax) run on Python lists,
which give exactly the floats numpy gives; the products Q @ Pi_hat stay numpy calls,
because a BLAS product may sum in another order than a Python loop. Empirical
distributions are shared read-only arrays looked up by their counts (there are few
distinct ones), so that a window's distribution is built once, not at every change.
"""

from __future__ import annotations

from .draws import NumpyDraws, draws_for
from .errors import ParameterError

from typing import Sequence

import numpy as np


def uniform_distribution(num_other_actions: int) -> np.ndarray:
    """Return the uniform distribution over the others' joint actions (a shared, read-only array)."""
    uniform = _UNIFORM.get(num_other_actions)
    if uniform is None:
        uniform = np.full(num_other_actions, 1.0 / num_other_actions)
        uniform.flags.writeable = False
        _UNIFORM[num_other_actions] = uniform
    return uniform


_UNIFORM: dict[int, np.ndarray] = {}

#: Empirical distributions by their counts, shared by every window (read-only arrays).
_DISTRIBUTIONS: dict[tuple[int, ...], np.ndarray] = {}
#: The frequent joint actions of the others by (threshold, counts), see OpponentHistory.frequent.
_FREQUENT: dict[tuple[float, tuple[int, ...]], frozenset[int]] = {}
#: OpponentHistory.frequent_count by (threshold, window length).
_LEAST_FREQUENT: dict[tuple[float, int], int] = {}

#: At most this many entries are kept in each cache by counts. Windows of up to 10 entries
#: over the K = 4 joint actions of one other robot have 1,000 possible counts and samples of
#: 5 have 56, so two robots never fill it; with three robots (K = 16) it keeps the first ones.
DISTRIBUTION_CACHE_SIZE = 4096


class OpponentHistory:
    """
    H_j(s): a bounded window of the others' joint actions with running counts.

    ``window`` is a list, oldest first, of at most ``memory`` entries (a list, not a
    ``deque(maxlen=memory)``: cheaper to make, one per joint state, and to index, as the
    sampling does; dropping the oldest of ten entries costs nothing). ``counts[a_-j]`` (a
    list) is how often a_-j occurs in the window. The empirical distribution is cached
    until the next :meth:`record`; do not modify it.
    """

    __slots__ = ("window", "counts", "memory", "_distribution")

    def __init__(self, memory: int, num_other_actions: int):
        self.window: list[int] = []
        self.memory = memory
        self.counts: list[int] = [0] * num_other_actions
        self._distribution: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.window)

    def record(self, other_action: int) -> None:
        window, counts = self.window, self.counts
        window.append(other_action)
        counts[other_action] += 1
        if len(window) > self.memory:
            counts[window.pop(0)] -= 1          # the oldest entry leaves the window
        self._distribution = None

    def distribution(self) -> np.ndarray:
        """Empirical distribution of the whole window (uniform when empty)."""
        distribution = self._distribution
        if distribution is None:
            total = len(self.window)
            if total == 0:
                distribution = uniform_distribution(len(self.counts))
            else:
                key = tuple(self.counts)            # the counts fix the total too
                distribution = _DISTRIBUTIONS.get(key)
                if distribution is None:
                    # The same floats as (int64 counts array) / total.
                    distribution = np.array([c / total for c in key])
                    if len(_DISTRIBUTIONS) < DISTRIBUTION_CACHE_SIZE:
                        distribution.flags.writeable = False
                        _DISTRIBUTIONS[key] = distribution
            self._distribution = distribution
        return distribution

    def frequent(self, threshold: float) -> frozenset[int]:
        """Return the a_-j whose probability in :meth:`distribution` is >= ``threshold``."""
        total = len(self.window)
        if total == 0:
            total, counts = len(self.counts), (1,) * len(self.counts)     # uniform: 1 / K each
        else:
            counts = tuple(self.counts)
        key = (threshold, counts)
        frequent = _FREQUENT.get(key)
        if frequent is None:
            frequent = frozenset(a for a, c in enumerate(counts) if c / total >= threshold)
            if len(_FREQUENT) < DISTRIBUTION_CACHE_SIZE:
                _FREQUENT[key] = frequent
        return frequent

    def frequent_count(self, threshold: float) -> int:
        """
        Return the least count c of an a_-j in :meth:`frequent` (``counts[a] >= c``).

        c / total >= threshold is monotone in c (IEEE division is), so the frequent a_-j
        are those with counts[a] >= c, c the least count that passes; an empty window's
        distribution is uniform: all or none.
        """
        total = len(self.window)
        if total == 0:
            return 0 if 1 / len(self.counts) >= threshold else 1
        least = _LEAST_FREQUENT.get((threshold, total))
        if least is None:
            least = _LEAST_FREQUENT[(threshold, total)] = next(
                (c for c in range(total + 1) if c / total >= threshold), total + 1)
        return least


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
        # The empirical distributions of samples by their counts (few distinct ones), per
        # number of the others' joint actions.
        self._sample_codings: dict[int, _SampleCoding] = {}
        self._draws: NumpyDraws | None = None       # draws_for(the generator of the last sample)

    def samples(self, history: OpponentHistory | None) -> bool:
        """Whether acting draws a sample of H_j(s) (the window is longer than ``sample_size``)."""
        return history is not None and len(history) > self.sample_size

    def sampled_distribution(self, history: OpponentHistory | None, num_other_actions: int,
                             rng: np.random.Generator) -> np.ndarray:
        """Pi_hat_-j(s) from ``sample_size`` entries drawn without replacement."""
        if history is None or len(history) == 0:
            return uniform_distribution(num_other_actions)
        if len(history) <= self.sample_size:
            return history.distribution()
        return self.draw_sample(history, num_other_actions, rng)

    def draw_sample(self, history: OpponentHistory, num_other_actions: int,
                    rng: np.random.Generator) -> np.ndarray:
        """
        Return the empirical distribution of ``sample_size`` entries of a longer window.

        The draws of one ``rng.choice(len(history), size=sample_size, replace=False)`` (the
        only draws), made by ``liapq_ros.core.draws``: the same entries.
        """
        draws = self._draws
        if draws is None or draws.rng is not rng:
            draws = self._draws = draws_for(rng)
        return self.sample_with(history, num_other_actions, draws)

    def sample_coding(self, num_other_actions: int) -> "_SampleCoding":
        """Return the coding of the samples over ``num_other_actions`` joint actions of the others (made once)."""
        coding = self._sample_codings.get(num_other_actions)
        if coding is None:
            coding = self._sample_codings[num_other_actions] = _SampleCoding(num_other_actions, self.sample_size)
        return coding

    def sample_with(self, history: OpponentHistory, num_other_actions: int, draws: NumpyDraws) -> np.ndarray:
        """Return :meth:`draw_sample` with the draws of ``draws`` (``liapq_ros.core.draws``)."""
        sample_size, window = self.sample_size, history.window
        coding = self.sample_coding(num_other_actions)
        # The sample's counts as one integer: sum over the picks of 2^(bits * a_-j).
        increments, key = coding.increments, 0
        for i in draws.choice_picks(len(window), sample_size):
            key += increments[window[i]]
        distribution = coding.distributions.get(key)
        if distribution is None:
            distribution = coding.distribution(key)
        return distribution

    def select(self, q: np.ndarray, history: OpponentHistory | None, rng: np.random.Generator) -> int:
        """
        Return an action for a state with joint Q-values ``q`` (own action x others' joint action).

        Draw order (fixed, so runs replay bit for bit): one uniform for exploration; if
        exploring, one integer for the action; else the history sample (when the window
        is longer than ``sample_size``) and one integer when the best response is tied.
        """
        if rng.random() < self.exploration:
            return int(rng.integers(self.num_actions))
        utilities = q @ self.sampled_distribution(history, q.shape[1], rng)
        return break_ties(utilities.tolist(), rng)


class _SampleCoding:
    """
    A sample's counts of the others' joint actions coded as one integer, and their distributions.

    Count c_a of a_-j = a in bits [bits * a, bits * (a + 1)) of the code, bits enough for
    ``sample_size``: the code of a sample is the sum of ``increments[a]`` over its entries.
    """

    __slots__ = ("bits", "sample_size", "increments", "distributions")

    def __init__(self, num_other_actions: int, sample_size: int):
        self.bits = sample_size.bit_length()
        self.sample_size = sample_size
        self.increments = [1 << (self.bits * a) for a in range(num_other_actions)]
        self.distributions: dict[int, np.ndarray] = {}      # by code, read-only arrays

    def distribution(self, code: int) -> np.ndarray:
        """Return the empirical distribution of the sample with this code (cached)."""
        mask, bits, sample_size = (1 << self.bits) - 1, self.bits, self.sample_size
        counts = [(code >> (bits * a)) & mask for a in range(len(self.increments))]
        # The same floats as np.bincount(...) / sample_size.
        distribution = np.array([c / sample_size for c in counts])
        if len(self.distributions) < DISTRIBUTION_CACHE_SIZE:
            distribution.flags.writeable = False
            self.distributions[code] = distribution
        return distribution


#: Utilities within this distance of the maximum count as tied.
TIE_TOLERANCE = 1e-12


def break_ties(utilities: Sequence[float] | np.ndarray, rng: np.random.Generator) -> int:
    """
    Return the argmax with ties broken uniformly by ``rng`` (no draw when the maximum is unique).

    Tied: within ``TIE_TOLERANCE`` of the maximum. One ``rng.integers(number of tied
    actions)`` when the maximum is tied.
    """
    if isinstance(utilities, np.ndarray):
        utilities = utilities.tolist()
    best_value = max(utilities)
    threshold = best_value - TIE_TOLERANCE
    if len(utilities) == 1 or sorted(utilities)[-2] < threshold:
        return utilities.index(best_value)           # the unique maximum (the usual case)
    best = [a for a, u in enumerate(utilities) if u >= threshold]
    return best[int(rng.integers(len(best)))]


def break_ties_with(utilities: list[float], draws: NumpyDraws) -> int:
    """Return :func:`break_ties` of a list with the draws of ``draws`` (``liapq_ros.core.draws``)."""
    best_value = max(utilities)
    threshold = best_value - TIE_TOLERANCE
    if len(utilities) == 1 or sorted(utilities)[-2] < threshold:
        return utilities.index(best_value)
    best = [a for a, u in enumerate(utilities) if u >= threshold]
    return best[draws.integer(len(best))]


def greedy(utilities: Sequence[float] | np.ndarray) -> int:
    """Deterministic argmax: the lowest action index among the tied maxima."""
    if isinstance(utilities, np.ndarray):
        utilities = utilities.tolist()
    threshold = max(utilities) - TIE_TOLERANCE
    for a, u in enumerate(utilities):
        if u >= threshold:
            return a
    return 0   # only reached with NaN utilities
