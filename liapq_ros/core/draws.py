"""
The learning loop's random draws, made cheaper, bit for bit those of numpy's Generator.

The learners and the world draw a few numbers at every step (a uniform for exploration,
an index among tied actions, a sample of a window without replacement, one uniform per
robot for the moves), and numpy spends most of the time of such small calls on argument
handling, not on the generator: ``choice(10, size=5, replace=False)`` takes about 10 us
for 9 random words. :func:`draws_for` returns an object that makes the same draws from
the same generator, the same values and the generator left in the same state, for a
fraction of the cost. A test compares them with numpy's methods (``test/test_draws.py``),
and the run fingerprints (``benchmarks/fingerprint_core.py``) cover every draw of a run.

What numpy does with PCG64 (``numpy/random/_generator.pyx``, ``_bounded_integers.pyx``,
``src/distributions/distributions.c``):

* ``random()``: one 64-bit output x, ``(x >> 11) * 2**-53``; ``random(n)``: n of them.
* ``integers(n)`` (int64, ``n <= 2**32``): Lemire's method on one 32-bit word w,
  ``(w * n) >> 32``, with a rejection (and a further word) only when the low 32 bits of
  the product are below ``2**32 mod n`` (probability below ``n / 2**32``); no word for
  ``n = 1``.
* ``choice(population, size, replace=False)`` (no ``p``, population at most 10,000):
  Floyd's algorithm, a bounded integer on [0, j] as above for j = population - size, ...,
  population - 1 (``j`` itself when the value was picked already), then a Fisher-Yates
  shuffle of the picks, a bounded integer on [0, i] for i = size - 1, ..., 1. The
  shuffle only orders the picks: :meth:`Draws.choice_picks` draws its words (and checks
  them for rejections) but does not apply it, so it returns the same set in another order.
* 32-bit words come two per 64-bit output, low half first; the high half waits in the
  bit generator's state (``has_uint32``, ``uinteger``) for the next 32-bit draw, and
  64-bit draws (``random``) do not touch it.

:class:`Draws` draws 64-bit outputs with ``bit_generator.random_raw`` and reads and writes
the waiting half through ctypes views at its offset in numpy's ``pcg64_state`` (after
the state pointer). That layout and the methods' results are checked once per process
against numpy on a scratch generator; any other bit generator, or a failed check, gets
:class:`NumpyDraws`, which calls numpy's methods.
"""

from __future__ import annotations

import ctypes

import numpy as np

_WORD = 0xFFFFFFFF
#: Above this population numpy's choice shuffles the tail of a full permutation instead.
FLOYD_MAX_POPULATION = 10_000


class NumpyDraws:
    """The draws as numpy's Generator methods (the reference, and the fallback)."""

    __slots__ = ("rng",)

    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def __reduce__(self):
        # Copies and pickles are made anew for the copied generator: Draws' ctypes views
        # point into this generator's memory.
        return draws_for, (self.rng,)

    def random(self) -> float:
        """Return the next uniform on [0, 1), as numpy's ``Generator.random`` draws it."""
        return self.rng.random()

    def randoms(self, n: int) -> list[float]:
        """Return ``rng.random(n).tolist()``."""
        return self.rng.random(n).tolist()

    def integer(self, n: int) -> int:
        """Return ``int(rng.integers(n))``."""
        return int(self.rng.integers(n))

    def choice_picks(self, population: int, size: int) -> list[int]:
        """Return the indices ``rng.choice(population, size, replace=False)`` picks."""
        return self.rng.choice(population, size=size, replace=False).tolist()


class Draws(NumpyDraws):
    """
    The same draws as :class:`NumpyDraws` from a PCG64 generator, without numpy's call overhead.

    :meth:`choice_picks` returns the picks in another order than numpy (module doc).
    """

    __slots__ = ("_state", "_next_double", "_next_uint32", "_raw", "_buffered", "_half")

    def __init__(self, rng: np.random.Generator):
        super().__init__(rng)
        bit_generator = rng.bit_generator
        interface = bit_generator.ctypes
        self._state = interface.state_address
        # The bit generator's own next_double and next_uint32, called without releasing the
        # GIL (numpy's ctypes interface and random_raw(n) release it, which costs more than
        # the draw).
        self._next_double = _python_function(interface.next_double, ctypes.c_double)
        self._next_uint32 = _python_function(interface.next_uint32, ctypes.c_uint32)
        self._raw = bit_generator.random_raw
        self._buffered, self._half = _buffer_views(bit_generator)

    def random(self) -> float:
        """Return the next uniform on [0, 1), as numpy's ``Generator.random`` draws it."""
        return self._next_double(self._state)

    def randoms(self, n: int) -> list[float]:
        """Return ``rng.random(n).tolist()``."""
        next_double, state = self._next_double, self._state
        return [next_double(state) for _ in range(n)]

    def integer(self, n: int) -> int:
        """Return ``int(rng.integers(n))`` (``1 <= n <= 2**32``)."""
        if n == 1:
            return 0
        if n > 1 << 32:
            return int(self.rng.integers(n))
        next_uint32, state = self._next_uint32, self._state
        m = next_uint32(state) * n
        if (m & _WORD) < n:
            threshold = (1 << 32) % n
            while (m & _WORD) < threshold:
                m = next_uint32(state) * n
        return m >> 32

    def choice_picks(self, population: int, size: int) -> list[int]:
        """Return the indices ``rng.choice(population, size, replace=False)`` picks (another order)."""
        if population > FLOYD_MAX_POPULATION:
            return super().choice_picks(population, size)
        buffered = self._buffered.value
        straight = _CHOICES.get((population, size, buffered))
        if straight is None:
            straight = _CHOICES[(population, size, buffered)] = _straight_choice(population, size, buffered)
        picks = straight(self._raw, self._buffered, self._half)
        if picks is None:       # a word that may be a rejection: everything again, in order
            picks = self._choice_in_order(*_SUSPECT, population, size)
        return picks

    def _choice_in_order(self, words: list[int], last_raw: int | None, population: int, size: int) -> list[int]:
        """
        Floyd and the shuffle word by word, with Lemire's rejections (more words when needed).

        ``words``: the 32-bit words drawn so far (the waiting half first, if there was
        one), ``last_raw``: the last 64-bit output drawn (None: none).
        """
        raw = self._raw
        k = 0

        def bounded(j: int) -> int:
            nonlocal k, last_raw
            if j == 0:
                return 0
            bound = j + 1
            threshold = (1 << 32) % bound
            while True:
                if k == len(words):
                    last_raw = int(raw())
                    words.append(last_raw & _WORD)
                    words.append(last_raw >> 32)
                m = words[k] * bound
                k += 1
                if (m & _WORD) >= threshold:
                    return m >> 32

        chosen: list[int] = []
        for j in range(population - size, population):
            v = bounded(j)
            chosen.append(j if v in chosen else v)
        for i in range(size - 1, 0, -1):
            bounded(i)
        if k < len(words):      # the high half of the last output waits, as after next_uint32
            self._buffered.value = 1
            self._half.value = words[k]
        else:
            self._buffered.value = 0
            if last_raw is not None:
                self._half.value = last_raw >> 32
        return chosen


#: Straight-line choice functions by (population, size, a half waiting), see _straight_choice.
_CHOICES: dict[tuple[int, int, int], object] = {}
#: (words, last 64-bit output) handed from a straight-line choice to Draws._choice_in_order.
_SUSPECT: list = [None, None]


def _straight_choice(population: int, size: int, buffered: int):
    """
    Return a function of (random_raw, has_uint32 view, uinteger view) making one choice's draws.

    The loops of Floyd's algorithm and of the shuffle unrolled into straight-line code
    (generated, as ``collections.namedtuple`` and ``dataclasses`` generate theirs), for
    one (population, size) and whether a half word is waiting: one ``random_raw`` call for
    all the words, Lemire's products, the picks. When a product's low word is below its
    bound (a possible rejection; never for a power of two, whose threshold is 0), it puts
    the words in ``_SUSPECT`` and returns None: ``Draws._choice_in_order`` decides again.
    """
    bounds = [j + 1 for j in range(population - size, population)] + [i + 1 for i in range(size - 1, 0, -1)]
    drawn = [b for b in bounds if b > 1]            # j = 0 draws no word
    raws = (len(drawn) - buffered + 1) // 2
    words = (["half.value"] if buffered else []) + [
        f"x{r} {'&' if h == 0 else '>>'} {'4294967295' if h == 0 else '32'}" for r in range(raws) for h in (0, 1)]
    lines = ["def choice(raw, buffered, half):"]
    if raws:
        targets = ", ".join(f"x{r}" for r in range(raws))
        lines.append(f"    {targets}, = raw({raws}).tolist()")
    lines += [f"    w{k} = {expression}" for k, expression in enumerate(words)]
    last = f"x{raws - 1}" if raws else "None"
    suspect = (f"        _SUSPECT[0], _SUSPECT[1] = [{', '.join(f'w{k}' for k in range(len(words)))}], {last}\n"
               f"        return None")
    picks, k = [], 0
    for n, bound in enumerate(bounds):
        is_floyd = n < size
        if bound == 1:
            lines.append(f"    p{n} = 0")
            picks.append(f"p{n}")
            continue
        if is_floyd:
            lines.append(f"    m = w{k} * {bound}")
            if bound & (bound - 1):
                lines += [f"    if (m & 4294967295) < {bound}:", suspect]
            if picks:
                test = f"v == {picks[0]}" if len(picks) == 1 else f"v in ({', '.join(picks)})"
                lines += ["    v = m >> 32", f"    p{n} = {bound - 1} if {test} else v"]
            else:
                lines.append(f"    p{n} = m >> 32")
            picks.append(f"p{n}")
        elif bound & (bound - 1):
            lines += [f"    if ((w{k} * {bound}) & 4294967295) < {bound}:", suspect]
        k += 1
    if k < len(words):
        lines += ["    buffered.value = 1", f"    half.value = w{k}"]
    else:
        lines.append("    buffered.value = 0")
        if raws:
            lines.append(f"    half.value = {last} >> 32")
    lines.append(f"    return [{', '.join(picks)}]")
    namespace = {"_SUSPECT": _SUSPECT}
    exec("\n".join(lines), namespace)      # our own source, generated above
    return namespace["choice"]


def draws_for(rng: np.random.Generator) -> NumpyDraws:
    """Return the cheapest exact draws for ``rng``: :class:`Draws` for PCG64 (checked), else numpy's."""
    if type(rng.bit_generator) is np.random.PCG64 and _checked():
        return Draws(rng)
    return NumpyDraws(rng)


def _python_function(function, result):
    """Return the C function of a ctypes function pointer as one that keeps the GIL."""
    return ctypes.PYFUNCTYPE(result, ctypes.c_void_p)(ctypes.cast(function, ctypes.c_void_p).value)


def _buffer_views(bit_generator: np.random.PCG64) -> tuple[ctypes.c_int, ctypes.c_uint32]:
    """Return ctypes views of ``has_uint32`` and ``uinteger`` in numpy's ``pcg64_state``."""
    address = bit_generator.ctypes.state_address
    pointer = ctypes.sizeof(ctypes.c_void_p)
    return ctypes.c_int.from_address(address + pointer), ctypes.c_uint32.from_address(address + pointer + 4)


_CHECKED: bool | None = None


def _checked() -> bool:
    """Whether :class:`Draws` is numpy's on this numpy (decided once per process)."""
    global _CHECKED
    if _CHECKED is None:
        try:
            _CHECKED = compare_with_numpy(np.random.default_rng(20070514), 200)
        except Exception:       # any surprise: numpy's methods
            _CHECKED = False
    return _CHECKED


def compare_with_numpy(scratch: np.random.Generator, rounds: int) -> bool:
    """
    Return whether :class:`Draws` on a copy of ``scratch`` makes numpy's draws for ``rounds`` rounds.

    Each round makes every kind of draw, with sizes from a separate generator; the values
    and the generators' states (the waiting half included) must stay equal.
    """
    state = scratch.bit_generator.state
    copy = np.random.Generator(np.random.PCG64())
    copy.bit_generator.state = state
    buffered, half = _buffer_views(copy.bit_generator)
    if (buffered.value, half.value) != (state["has_uint32"], state["uinteger"]):
        return False
    reference, fast = NumpyDraws(scratch), Draws(copy)
    shapes = np.random.default_rng(rounds)
    for _ in range(rounds):
        population = int(shapes.integers(1, 21))
        size = int(shapes.integers(1, population + 1))
        bound = int(shapes.integers(1, 40))
        count = int(shapes.integers(1, 4))
        # Word by word (the straight-line functions make the same draws, test/test_draws.py).
        words = [fast._half.value] if fast._buffered.value else []
        if sorted(reference.choice_picks(population, size)) != sorted(
                fast._choice_in_order(words, None, population, size)):
            return False
        if reference.integer(bound) != fast.integer(bound):
            return False
        if reference.random() != fast.random() or reference.randoms(count) != fast.randoms(count):
            return False
        if scratch.bit_generator.state != copy.bit_generator.state:
            return False
    return True
