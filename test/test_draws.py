"""
The learning loop's cheaper draws are numpy's draws (``liapq_ros.core.draws``).

Every method of :class:`Draws` against numpy's Generator on twin generators: the same
values (the same set for a choice) and the same generator state afterwards, the waiting
32-bit half included, for mixed sequences of draws; the rejection branches of Lemire's
method on planted words, against numpy's algorithm transcribed; copies and pickles.
"""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from liapq_ros.core import draws as draws_module
from liapq_ros.core.draws import Draws, NumpyDraws, compare_with_numpy, draws_for

_WORD = 0xFFFFFFFF


def twins(seed) -> tuple[np.random.Generator, np.random.Generator]:
    return np.random.default_rng(seed), np.random.default_rng(seed)


def test_pcg64_generators_get_the_cheaper_draws_and_others_numpys():
    assert type(draws_for(np.random.default_rng(1))) is Draws
    assert type(draws_for(np.random.Generator(np.random.MT19937(1)))) is NumpyDraws
    assert compare_with_numpy(np.random.default_rng(7), 200)


@pytest.mark.parametrize("seed", range(40))
def test_every_draw_and_the_state_are_numpys(seed):
    reference, tested = twins([seed, 1, 0])
    fast = draws_for(tested)
    shapes = np.random.default_rng(seed + 1000)
    for _ in range(150):
        population = int(shapes.integers(1, 16))
        size = int(shapes.integers(1, population + 1))
        kind = int(shapes.integers(4))
        if kind == 0:
            assert fast.random() == reference.random()
        elif kind == 1:
            n = int(shapes.integers(1, 4))
            assert fast.randoms(n) == reference.random(n).tolist()
        elif kind == 2:
            bound = int(shapes.integers(1, 40))
            assert fast.integer(bound) == int(reference.integers(bound))
        else:
            expected = reference.choice(population, size=size, replace=False).tolist()
            assert sorted(fast.choice_picks(population, size)) == sorted(expected)
        assert tested.bit_generator.state == reference.bit_generator.state


def test_numpy_draws_are_the_generator_methods():
    reference, tested = twins(3)
    plain = NumpyDraws(tested)
    assert plain.random() == reference.random()
    assert plain.integer(7) == int(reference.integers(7))
    assert plain.randoms(3) == reference.random(3).tolist()
    assert plain.choice_picks(10, 5) == reference.choice(10, size=5, replace=False).tolist()


def floyd_reference(words: list[int], population: int, size: int) -> tuple[list[int], int]:
    """Return what numpy's choice without replacement picks (Floyd, then the shuffle) from a stream of 32-bit words."""
    k = 0

    def bounded(j: int) -> int:
        nonlocal k
        if j == 0:
            return 0
        bound = j + 1
        m = words[k] * bound
        k += 1
        leftover = m & _WORD
        if leftover < bound:
            threshold = (_WORD - j) % bound
            while leftover < threshold:
                m = words[k] * bound
                k += 1
                leftover = m & _WORD
        return m >> 32

    picks: list[int] = []
    for j in range(population - size, population):
        v = bounded(j)
        picks.append(j if v in picks else v)
    for i in range(size - 1, 0, -1):
        bounded(i)
    return sorted(picks), k


class PlantedOutputs:
    """A ``random_raw`` that returns planted 64-bit outputs, in order."""

    def __init__(self, outputs: list[int]):
        self.outputs = list(outputs)
        self.drawn = 0

    def __call__(self, size=None):
        if size is None:
            self.drawn += 1
            return self.outputs.pop(0)
        self.drawn += size
        return np.array([self.outputs.pop(0) for _ in range(size)], dtype=np.uint64)


def test_rejections_and_the_waiting_half_on_planted_words():
    # A word 0 is rejected by every bound that is not a power of two (Lemire's threshold
    # 2**32 mod bound > 0), so planting zeros exercises the straight-line functions' hand-over
    # to the word-by-word path and the extra words of a rejection.
    fast = draws_for(np.random.default_rng(0))
    planter = np.random.default_rng(5)
    for _ in range(3000):
        population = int(planter.integers(1, 12))
        size = int(planter.integers(1, population + 1))
        outputs = [int(x) for x in planter.integers(0, 2 ** 63, size=12)]
        for _ in range(int(planter.integers(0, 4))):
            i = int(planter.integers(0, 12))
            outputs[i] &= ~_WORD if planter.integers(2) else _WORD
        waiting = int(planter.integers(2))
        half = int(planter.integers(0, 2 ** 32))
        words = ([half] if waiting else []) + [w for x in outputs for w in (x & _WORD, x >> 32)]
        expected, used = floyd_reference(words, population, size)
        planted = PlantedOutputs(outputs)
        fast._raw = planted
        fast._buffered.value, fast._half.value = waiting, half
        assert sorted(fast.choice_picks(population, size)) == expected
        available = waiting + 2 * planted.drawn
        assert available - used in (0, 1)                 # never a whole output too many
        assert fast._buffered.value == available - used
        if available > used:
            assert fast._half.value == words[used]         # the high half waits
        elif planted.drawn:
            assert fast._half.value == outputs[planted.drawn - 1] >> 32


def test_copies_and_pickles_draw_from_their_own_generator():
    rng = np.random.default_rng(11)
    owner = {"rng": rng, "draws": draws_for(rng)}
    before = rng.bit_generator.state
    for clone in (copy.deepcopy(owner), pickle.loads(pickle.dumps(owner))):
        assert clone["draws"].rng is clone["rng"] and clone["rng"] is not rng
        values = [clone["draws"].integer(9) for _ in range(5)]
        assert rng.bit_generator.state == before            # the original did not move
        twin = np.random.default_rng(11)
        assert values == [int(twin.integers(9)) for _ in range(5)]


def test_generated_choice_functions_are_cached_per_shape():
    fast = draws_for(np.random.default_rng(2))
    fast.choice_picks(10, 5)
    fast.choice_picks(10, 5)
    assert (10, 5, 0) in draws_module._CHOICES or (10, 5, 1) in draws_module._CHOICES
