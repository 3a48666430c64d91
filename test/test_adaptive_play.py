"""Adaptive play (SPEC section 3) and the learning-rate schedule."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from liapq_ros.core.adaptive_play import AdaptivePlay, OpponentHistory, break_ties, greedy
from liapq_ros.core.errors import ParameterError
from liapq_ros.core.schedules import SearchThenConverge


# --------------------------------------------------------------------------------------
# Learning rate: alpha = alpha0 * tau / (tau + n)
# --------------------------------------------------------------------------------------
def test_search_then_converge_exact_values():
    schedule = SearchThenConverge(initial=0.5, decay=2.0)
    # n = 0: 0.5 * 2 / 2 = 0.5; n = 1: 0.5 * 2 / 3 = 1/3; n = 2: 0.5 * 2 / 4 = 0.25;
    # n = 8: 0.5 * 2 / 10 = 0.1
    assert schedule(0) == 0.5
    assert schedule(1) == pytest.approx(1 / 3, abs=1e-15)
    assert schedule(2) == 0.25
    assert schedule(8) == pytest.approx(0.1, abs=1e-15)
    other = SearchThenConverge(initial=1.0, decay=200.0)
    # 1 * 200 / (200 + 200) = 0.5;  200 / 201
    assert other(200) == 0.5
    assert other(1) == pytest.approx(200 / 201, abs=1e-15)
    values = [schedule(n) for n in range(50)]
    assert all(a > b for a, b in zip(values, values[1:]))


@pytest.mark.parametrize("kwargs, parameter", [
    (dict(initial=0.0), "learning_rate"), (dict(initial=1.5), "learning_rate"),
    (dict(decay=0.0), "learning_rate_decay"), (dict(decay=-1.0), "learning_rate_decay"),
])
def test_schedule_validation(kwargs, parameter):
    with pytest.raises(ParameterError) as info:
        SearchThenConverge(**kwargs)
    assert info.value.parameter == parameter


# --------------------------------------------------------------------------------------
# H_j(s)
# --------------------------------------------------------------------------------------
def counts(history: OpponentHistory) -> list[int]:
    return [int(c) for c in np.asarray(history.counts)]


def test_history_window_eviction_and_counts():
    history = OpponentHistory(memory=3, num_other_actions=4)
    assert len(history) == 0
    assert history.distribution().tolist() == [0.25] * 4      # uniform when empty
    for a in (0, 1, 1):
        history.record(a)
    assert list(history.window) == [0, 1, 1]
    assert counts(history) == [1, 2, 0, 0]
    history.record(2)                                          # evicts the oldest 0
    assert list(history.window) == [1, 1, 2]
    assert counts(history) == [0, 2, 1, 0]
    history.record(3)                                          # evicts a 1
    assert list(history.window) == [1, 2, 3]
    assert counts(history) == [0, 1, 1, 1]
    assert len(history) == 3
    assert history.distribution() == pytest.approx([0, 1 / 3, 1 / 3, 1 / 3], abs=1e-15)


def test_history_counts_always_match_the_window():
    rng = np.random.default_rng(0)
    history = OpponentHistory(memory=7, num_other_actions=16)
    for a in rng.integers(16, size=500):
        history.record(int(a))
        assert counts(history) == np.bincount(list(history.window), minlength=16).tolist()
        assert len(history) == min(7, len(history.window))
    assert len(history) == 7


# --------------------------------------------------------------------------------------
# The sampled empirical distribution
# --------------------------------------------------------------------------------------
def test_sampled_distribution_uniform_when_empty_or_missing():
    play = AdaptivePlay(memory=10, sample_size=3, exploration=0.0, num_actions=4)
    rng = np.random.default_rng(0)
    assert play.sampled_distribution(None, 4, rng).tolist() == [0.25] * 4
    assert play.sampled_distribution(OpponentHistory(10, 16), 16, rng).tolist() == [1 / 16] * 16


def test_sampled_distribution_uses_all_entries_when_fewer_than_sample_size():
    play = AdaptivePlay(memory=10, sample_size=5, exploration=0.0, num_actions=4)
    history = OpponentHistory(10, 4)
    for a in (2, 2, 0):
        history.record(a)
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    # 3 entries < 5: the whole window, 2/3 and 1/3; no draw from the generator
    assert play.sampled_distribution(history, 4, rng) == pytest.approx([1 / 3, 0, 2 / 3, 0], abs=1e-15)
    assert rng.bit_generator.state == state
    for a in (1, 1):
        history.record(a)               # exactly sample_size entries: all of them
    assert play.sampled_distribution(history, 4, rng) == pytest.approx([0.2, 0.4, 0.4, 0], abs=1e-15)


def test_sampled_distribution_draws_sample_size_entries_without_replacement():
    # Window: one 0 and nine 1s. Sampling 4 without replacement picks the single 0 at most
    # once, so Pi_hat(0) is 0 or 1/4 (with replacement it would sometimes be 2/4 or more).
    # Pi_hat(0) = 1/4 has probability 4/10.
    play = AdaptivePlay(memory=10, sample_size=4, exploration=0.0, num_actions=4)
    history = OpponentHistory(10, 4)
    for a in [0] + [1] * 9:
        history.record(a)
    seen = Counter()
    for seed in range(2000):
        dist = play.sampled_distribution(history, 4, np.random.default_rng(seed))
        assert dist.sum() == pytest.approx(1.0, abs=1e-15)
        assert np.allclose(dist * 4, np.round(dist * 4))         # denominator sample_size
        seen[dist[0]] += 1
    assert set(seen) == {0.0, 0.25}
    assert seen[0.25] / 2000 == pytest.approx(0.4, abs=0.04)


def test_sampled_distribution_of_distinct_entries():
    # Ten distinct entries, sample 3: three different actions, each with weight 1/3.
    play = AdaptivePlay(memory=10, sample_size=3, exploration=0.0, num_actions=4)
    history = OpponentHistory(10, 16)
    for a in range(10):
        history.record(a)
    for seed in range(200):
        dist = play.sampled_distribution(history, 16, np.random.default_rng(seed))
        assert sorted(dist[dist > 0].tolist()) == [1 / 3] * 3
        assert np.all(dist[10:] == 0.0)


# --------------------------------------------------------------------------------------
# Best response, ties, exploration
# --------------------------------------------------------------------------------------
def test_break_ties_uses_the_generator_and_never_picks_a_non_maximum():
    utilities = np.array([-1.0, 0.5, -0.2, 0.5])
    picks = Counter(break_ties(utilities, np.random.default_rng(seed)) for seed in range(400))
    assert set(picks) == {1, 3}
    assert min(picks.values()) > 120


def test_break_ties_unique_maximum_draws_nothing():
    rng = np.random.default_rng(1)
    state = rng.bit_generator.state
    assert break_ties(np.array([0.0, -1.0, 2.0, 1.0]), rng) == 2
    assert rng.bit_generator.state == state


def test_break_ties_tolerance():
    # values within 1e-12 of the maximum count as tied
    utilities = np.array([0.3, 0.3 - 1e-13, 0.2, 0.3 - 1e-9])
    picks = {break_ties(utilities, np.random.default_rng(seed)) for seed in range(200)}
    assert picks == {0, 1}


def test_greedy_is_the_lowest_tied_index():
    assert greedy(np.array([-1.0, 0.5, -0.2, 0.5])) == 1
    assert greedy(np.array([0.0, 0.0, 0.0, 0.0])) == 0
    assert greedy(np.array([-3.0, -2.0, -1.0, -1.0 + 1e-13])) == 2


def test_select_best_responds_to_the_sampled_distribution():
    play = AdaptivePlay(memory=10, sample_size=10, exploration=0.0, num_actions=4)
    # Q(a_j, a_-j): action 0 is best against opponent 0, action 1 against opponent 1
    q = np.full((4, 4), -1.0)
    q[0, 0] = 0.0
    q[1, 1] = 0.0
    history = OpponentHistory(10, 4)
    for a in [1] * 7 + [0] * 3:
        history.record(a)
    # U = q @ [0.3, 0.7, 0, 0] = [-0.7, -0.3, -1, -1] -> action 1
    for seed in range(50):
        assert play.select(q, history, np.random.default_rng(seed)) == 1
    # without history: uniform, U = [-0.75, -0.75, -1, -1] -> 0 or 1
    picks = {play.select(q, None, np.random.default_rng(seed)) for seed in range(100)}
    assert picks == {0, 1}


def test_exploration_one_gives_uniform_actions():
    play = AdaptivePlay(memory=10, sample_size=5, exploration=1.0, num_actions=4)
    q = np.zeros((4, 4))
    q[2] = 10.0                                  # action 2 is by far the best
    rng = np.random.default_rng(7)
    picks = Counter(play.select(q, None, rng) for _ in range(8000))
    assert set(picks) == {0, 1, 2, 3}
    for a in range(4):
        assert picks[a] / 8000 == pytest.approx(0.25, abs=0.02)


def test_exploration_zero_never_explores():
    play = AdaptivePlay(memory=10, sample_size=5, exploration=0.0, num_actions=4)
    q = np.zeros((4, 4))
    q[3] = 1.0
    rng = np.random.default_rng(7)
    assert {play.select(q, None, rng) for _ in range(3000)} == {3}


def test_exploration_rate_is_respected():
    # exploration 0.2 with a unique best action 3: P(3) = 0.8 + 0.2 / 4 = 0.85
    play = AdaptivePlay(memory=10, sample_size=5, exploration=0.2, num_actions=4)
    q = np.zeros((4, 4))
    q[3] = 1.0
    rng = np.random.default_rng(3)
    picks = Counter(play.select(q, None, rng) for _ in range(10000))
    assert picks[3] / 10000 == pytest.approx(0.85, abs=0.015)
    for a in range(3):
        assert picks[a] / 10000 == pytest.approx(0.05, abs=0.01)


def test_select_is_reproducible_with_a_seed():
    play = AdaptivePlay(memory=10, sample_size=3, exploration=0.3, num_actions=4)
    history = OpponentHistory(10, 4)
    for a in (0, 1, 2, 3, 0, 1, 2, 3, 3, 3):
        history.record(a)
    q = np.random.default_rng(0).normal(size=(4, 4))
    a = [play.select(q, history, rng) for rng in [np.random.default_rng(5)] for _ in range(100)]
    b = [play.select(q, history, rng) for rng in [np.random.default_rng(5)] for _ in range(100)]
    assert a == b


@pytest.mark.parametrize("kwargs, parameter", [
    (dict(memory=0, sample_size=1), "memory"),
    (dict(memory=5, sample_size=0), "sample_size"),
    (dict(memory=5, sample_size=6), "sample_size"),
    (dict(memory=5, sample_size=2, exploration=1.5), "exploration"),
    (dict(memory=5, sample_size=2, exploration=-0.1), "exploration"),
])
def test_adaptive_play_validation(kwargs, parameter):
    kwargs = {"exploration": 0.1, **kwargs}
    with pytest.raises(ParameterError) as info:
        AdaptivePlay(num_actions=4, **kwargs)
    assert info.value.parameter == parameter


# --------------------------------------------------------------------------------------
# The shortcuts of the learning loop are the plain formulas
# --------------------------------------------------------------------------------------
def test_frequent_count_gives_the_frequent_set():
    rng = np.random.default_rng(0)
    for num_other_actions in (1, 4, 16):
        for threshold in (0.0, 0.0625, 0.1, 0.15, 0.2, 0.25, 1 / 3, 0.5, 0.7, 1.0):
            for _ in range(300):
                history = OpponentHistory(int(rng.integers(1, 12)), num_other_actions)
                for a in rng.integers(num_other_actions, size=int(rng.integers(0, 25))):
                    history.record(int(a))
                least = history.frequent_count(threshold)
                by_count = frozenset(a for a, c in enumerate(history.counts) if c >= least)
                assert by_count == history.frequent(threshold), (threshold, history.counts, least)


def test_a_sample_distribution_is_the_bincount_of_the_picks():
    play = AdaptivePlay(memory=10, sample_size=5, exploration=0.0, num_actions=4)
    rng = np.random.default_rng(3)
    for num_other_actions in (4, 16):
        history = OpponentHistory(10, num_other_actions)
        for _ in range(300):
            history.record(int(rng.integers(num_other_actions)))
            if len(history) <= 5:
                continue
            twin = np.random.default_rng(rng.integers(1 << 30))
            state = twin.bit_generator.state
            distribution = play.draw_sample(history, num_other_actions, twin)
            twin.bit_generator.state = state
            picks = twin.choice(len(history), size=5, replace=False)
            window = list(history.window)
            expected = np.bincount([window[i] for i in picks], minlength=num_other_actions) / 5
            assert distribution.tobytes() == expected.tobytes()


def test_the_dot_products_are_the_matmul_products_bit_for_bit():
    # The learners use ndarray.dot for Q @ Pi_hat (less call overhead); both are one BLAS gemv.
    rng = np.random.default_rng(0)
    for shape in ((4, 4), (4, 16), (4, 64)):
        for _ in range(2000):
            q = rng.standard_normal(shape) * 10.0 ** rng.integers(-3, 3)
            counts = rng.integers(0, 4, size=shape[1])
            counts[0] += 1
            distribution = counts / counts.sum()
            assert q.dot(distribution).tobytes() == (q @ distribution).tobytes()
