"""The world side of the lock-step protocol: trials and steps of the grid game."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .draws import NumpyDraws, draws_for
from .errors import ParameterError
from .game import NUM_ACTIONS, GridGame
from .protocol import (NO_ACTION, VERIFICATION_LOOP_VISITS, ActionReply, StepObservation, TrialKind,
                       TrialOutcome)


#: The world remembers the outcomes of this many (state, joint action, successes) (~150 bytes each).
OUTCOME_MEMORY = 1 << 16


class WorldSimulation:
    """
    Runs trials of the game: a start state, then one sampled step per set of replies.

    A trial ends when the state is terminal or after ``max_trial_steps`` steps; a learning
    trial (LIAPQ) also when every learner replied that it stands in a state it has solved;
    a verification trial also when a joint state comes back too often (a livelock, see
    ``protocol.py``). The generator is drawn only for the moves of a step, as by
    :meth:`GridGame.sample_step` (inlined in :meth:`advance` with ``liapq_ros.core.draws``).

    ``iterations`` counts the joint steps the learners learn from: every step of a
    learning trial, and every step of a verification trial that failed.
    """

    def __init__(self, game: GridGame, seed: int, max_trial_steps: int):
        if max_trial_steps < 1:
            raise ParameterError("max_trial_steps", f"must be >= 1, got {max_trial_steps}")
        self.game = game
        self.max_trial_steps = max_trial_steps
        self.rng = np.random.default_rng([seed, 0])
        self._draws: NumpyDraws = draws_for(self.rng)    # the same draws as self.rng's methods, cheaper
        self.trial = 0
        self.step = 0
        self.kind = TrialKind.LEARN
        self.state = game.start_state
        self._terminal = game.terminal_state
        self.trial_over = True
        self.iterations = 0
        self.steps_played = 0
        self._outcome: TrialOutcome | tuple | None = None     # of the last trial that ended (see outcome)
        self._visits: dict[int, int] = {}
        self._played = 0
        self._collisions = 0
        self._return = 0.0
        self._discount_power = 1.0
        self._verifies = False
        self._zeros = (0.0,) * game.num_robots
        self._counts_collisions = game.collision_reward != game.step_reward
        # (state, joint action, each robot's success) -> (next state, rewards, a collision, team reward):
        # the game's outcome, computed once (at most OUTCOME_MEMORY of them), by one integer
        # ((state * joint actions + joint action) * 2^n + the successes' bits, see advance).
        self._outcomes: dict[int, tuple[int, tuple[float, ...], bool, float]] = {}
        self._num_joint_actions = game.num_joint_actions

    @property
    def outcome(self) -> TrialOutcome | None:
        """How the last trial that ended went (None before the first), made when asked for."""
        outcome = self._outcome
        if type(outcome) is tuple:      # _finish keeps the fields: most trials' outcomes are never read
            outcome = self._outcome = TrialOutcome(*outcome)
        return outcome

    def begin_deployment(self, seed: int) -> None:
        """Draw from the deployment stream ``[seed, 4]`` from now on (``core.deployment``)."""
        self.rng = np.random.default_rng([seed, 4])

    def start_trial(self, trial: int, start_state: int, kind: int = TrialKind.LEARN) -> StepObservation:
        """Reset to ``start_state`` for ``trial`` of ``kind``: step 0, no transition."""
        kind = kind if type(kind) is TrialKind else TrialKind(kind)
        self.trial, self.step, self.state, self.kind = trial, 0, start_state, kind
        self._verifies = kind.verifies
        self._visits = {start_state: 1}
        self._played, self._collisions, self._return, self._discount_power = 0, 0, 0.0, 1.0
        terminal = start_state == self._terminal
        self.trial_over = terminal
        observation = StepObservation(trial, 0, start_state, NO_ACTION, self._zeros, start_state, terminal, terminal,
                                      kind)
        if terminal:
            self._finish(terminal=True)
        return observation

    def advance(self, replies: Sequence[ActionReply]) -> StepObservation:
        """Return the next observation, given every robot's reply to the current one (robot order)."""
        if self.trial_over:
            raise RuntimeError("advance() after the trial ended; call start_trial() first")
        game = self.game
        kind = self.kind
        self.step += 1
        # One pass over the replies: game.encode_action(actions), and whether every robot
        # stands in a state it has solved.
        joint_action, base, all_solved = 0, 1, True
        for reply in replies:
            joint_action += int(reply.action) * base
            base *= NUM_ACTIONS
            if not reply.in_solved_state:
                all_solved = False
        if all_solved and not kind:                 # TrialKind.LEARN: the trial ends here
            self.trial_over = True
            zeros = (0.0,) * game.num_robots
            self._finish(terminal=False)
            return StepObservation(self.trial, self.step, self.state, NO_ACTION, zeros, self.state,
                                   False, True, kind)
        state = self.state
        if state == self._terminal:                 # game.sample_step(state, actions, self.rng), inlined
            next_state, rewards = state, (0.0,) * game.num_robots
            collided, team_reward = False, 0.0
        else:
            draws = self._draws
            if draws.rng is not self.rng:
                draws = self._draws = draws_for(self.rng)
            p = game.success_probability
            # The same comparisons as ``rng.random(n) < p``, as the bits of one integer:
            # robot i succeeded when bit i of ``moved`` is set.
            moved, bit = 0, 1
            for d in draws.randoms(len(replies)):
                if d < p:
                    moved |= bit
                bit <<= 1
            key = (state * self._num_joint_actions + joint_action) * bit + moved
            known = self._outcomes.get(key)
            if known is None:
                actions = [reply.action for reply in replies]
                next_state, rewards = game.outcome(state, actions, [bool(moved >> i & 1) for i in range(len(actions))])
                known = (next_state, rewards, self._counts_collisions and game.collision_reward in rewards,
                         sum(rewards) / len(rewards))
                if len(self._outcomes) < OUTCOME_MEMORY:
                    self._outcomes[key] = known
            next_state, rewards, collided, team_reward = known
        terminal = next_state == self._terminal
        trial_over = terminal or self.step >= self.max_trial_steps
        if self._verifies and not trial_over:
            visits = self._visits[next_state] = self._visits.get(next_state, 0) + 1
            trial_over = visits > VERIFICATION_LOOP_VISITS
        self.trial_over = trial_over
        observation = StepObservation(self.trial, self.step, state, joint_action, rewards, next_state,
                                      terminal, trial_over, kind)
        self.state = next_state
        self.steps_played += 1
        self._played += 1
        if not kind:
            self.iterations += 1
        if collided:
            self._collisions += 1
        self._return += self._discount_power * team_reward
        self._discount_power *= game.discount
        if trial_over:
            self._finish(terminal)
        return observation

    def _finish(self, terminal: bool) -> None:
        if self.kind.verifies and not terminal:
            self.iterations += self._played     # a failed verification trial is learned from
        self._outcome = (self.trial, int(self.kind), self._played, terminal, self._collisions, self._return)
