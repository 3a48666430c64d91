"""Learning-rate schedules (SPEC section 3)."""

from __future__ import annotations

from .errors import ParameterError

from dataclasses import dataclass


@dataclass(frozen=True)
class SearchThenConverge:
    """
    alpha = alpha0 * tau / (tau + n), n the number of earlier updates of that Q-value.

    The paper's schedule: close to ``alpha0`` while ``n`` is small against ``tau``
    ("search"), then decaying like ``1 / n`` ("converge").
    """

    initial: float = 0.5
    decay: float = 2.0

    def __post_init__(self):
        if not (0.0 < self.initial <= 1.0):
            raise ParameterError("learning_rate", f"must be in (0, 1], got {self.initial}")
        if not (self.decay > 0.0):
            raise ParameterError("learning_rate_decay", f"must be > 0, got {self.decay}")

    def __call__(self, updates: int) -> float:
        return self.initial * self.decay / (self.decay + updates)
