"""The world side of the lock-step protocol: trials and steps of the grid game."""

from __future__ import annotations

from .errors import ParameterError

from typing import Sequence

import numpy as np

from .game import GridGame
from .protocol import NO_ACTION, ActionReply, StepObservation


class WorldSimulation:
    """
    Runs trials of the game: a start state, then one sampled step per set of replies.

    A trial ends when the state is terminal, after ``max_trial_steps`` steps, or (LIAPQ)
    when every learner replied that it stands in a state it has solved. The generator is
    drawn only by :meth:`GridGame.sample_step`.
    """

    def __init__(self, game: GridGame, seed: int, max_trial_steps: int):
        if max_trial_steps < 1:
            raise ParameterError("max_trial_steps", f"must be >= 1, got {max_trial_steps}")
        self.game = game
        self.max_trial_steps = max_trial_steps
        self.rng = np.random.default_rng([seed, 0])
        self.trial = 0
        self.step = 0
        self.state = game.start_state
        self._terminal = game.terminal_state
        self.trial_over = True
        self.iterations = 0

    def start_trial(self, trial: int, start_state: int) -> StepObservation:
        """Reset to ``start_state`` for ``trial``: step 0, no transition."""
        self.trial, self.step, self.state = trial, 0, start_state
        terminal = self.game.is_terminal(start_state)
        self.trial_over = terminal
        zeros = (0.0,) * self.game.num_robots
        return StepObservation(trial, 0, start_state, NO_ACTION, zeros, start_state, terminal, terminal)

    def advance(self, replies: Sequence[ActionReply]) -> StepObservation:
        """Return the next observation, given every robot's reply to the current one (robot order)."""
        if self.trial_over:
            raise RuntimeError("advance() after the trial ended; call start_trial() first")
        game = self.game
        self.step += 1
        for reply in replies:
            if not reply.in_solved_state:
                break
        else:                                   # every robot stands in a state it has solved
            self.trial_over = True
            zeros = (0.0,) * game.num_robots
            return StepObservation(self.trial, self.step, self.state, NO_ACTION, zeros, self.state,
                                   False, True)
        actions = [reply.action for reply in replies]
        next_state, rewards = game.sample_step(self.state, actions, self.rng)
        joint_action = game.encode_action(actions)
        terminal = next_state == self._terminal
        self.trial_over = terminal or self.step >= self.max_trial_steps
        observation = StepObservation(self.trial, self.step, self.state, joint_action, rewards, next_state,
                                      terminal, self.trial_over)
        self.state = next_state
        self.iterations += 1
        return observation
