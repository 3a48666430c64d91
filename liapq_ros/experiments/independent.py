"""
Independent Q-learners: the reference point that ignores the other robots' actions.

Each robot learns Q_j(s, a_j) over the *joint state* s and its *own* action only, as if
the other robots were part of the environment (Claus & Boutilier's "independent
learners"), with the same ingredients as IAPQ everywhere else:

* Q_j(s, a_j) initialized with the single-agent relaxation Q*_j(s_j, a_j) (eq. 3);
* the update Q <- (1 - alpha) Q + alpha [r_j + gamma max_a' Q_j(s', a')], 0 after the
  terminal state, with the same search-then-converge learning rate (per (s, a_j));
* acting: with probability ``exploration`` a random action, else the greedy one with ties
  broken by the learner's seeded generator;
* the greedy policy for evaluation: lowest action index on ties; the relaxation's greedy
  action in states never learned in (the referee's rule).

It speaks the same lock-step protocol as :class:`~liapq_ros.core.learner.AdaptivePlayQLearner`
(``handle()`` answers an observation with an :class:`ActionReply` or, at the end of a
trial, a :class:`TrialReport`), so it runs through the same
:class:`~liapq_ros.core.engine.Engine` by substituting ``engine.learners``. It is kept
self-contained (only the core's public protocol, game, relaxation and schedule) so that
optimizations of the core learners cannot change it. Every trial starts in s0; it has no
stopping criterion (like IAPQ, it runs for a budget).
"""

from __future__ import annotations

import numpy as np

from ..core.game import NUM_ACTIONS, GridGame
from ..core.learner import LearnerConfig, LearnerStatistics
from ..core.protocol import NO_STATE, ActionReply, StepObservation, TrialKind, TrialReport
from ..core.relaxation import solve_relaxation
from ..core.schedules import SearchThenConverge


class IndependentRecord:
    __slots__ = ("q", "updates", "total_updates")

    def __init__(self, initial_q: np.ndarray):
        self.q = initial_q.astype(float).copy()
        self.updates = np.zeros(NUM_ACTIONS, dtype=np.int64)
        self.total_updates = 0


class IndependentQLearner:
    """Initialized Q-learning over (joint state, own action) for robot ``config.robot_index``."""

    labeled = False

    def __init__(self, game: GridGame, config: LearnerConfig, relaxation_q: np.ndarray | None = None):
        config.validate(game.num_robots)
        self.game = game
        self.config = config
        self.robot = config.robot_index
        self.rng = np.random.default_rng([config.seed, 3, config.robot_index])
        self.learning_rate = SearchThenConverge(config.learning_rate, config.learning_rate_decay)
        if relaxation_q is None:
            relaxation_q = solve_relaxation(game, self.robot)
        self.relaxation_q = relaxation_q
        self.initialized = config.algorithm != "apq"
        self.records: dict[int, IndependentRecord] = {}
        self.stats = LearnerStatistics()
        self._cells = game.num_cells
        self._cell_weight = game.num_cells ** self.robot
        self._robot_weight = NUM_ACTIONS ** self.robot

    def own_cell(self, state: int) -> int:
        return (state // self._cell_weight) % self._cells

    def q_values(self, state: int) -> np.ndarray:
        record = self.records.get(state)
        if record is not None:
            return record.q
        return self.relaxation_q[self.own_cell(state)] if self.initialized else np.zeros(NUM_ACTIONS)

    def greedy_action(self, state: int) -> int:
        q = self.q_values(state)
        return int(np.argmax(q >= q.max() - 1e-12))

    def act(self, state: int) -> int:
        rng = self.rng
        if rng.random() < self.config.exploration:
            return int(rng.integers(NUM_ACTIONS))
        q = self.q_values(state)
        best = np.flatnonzero(q >= q.max() - 1e-12)
        return int(best[0]) if len(best) == 1 else int(best[rng.integers(len(best))])

    def observe(self, state: int, joint_action: int, reward: float, next_state: int) -> None:
        record = self.records.get(state)
        if record is None:
            record = self.records[state] = IndependentRecord(self.q_values(state))
        own = (joint_action // self._robot_weight) % NUM_ACTIONS
        target = reward if self.game.is_terminal(next_state) else \
            reward + self.game.discount * float(self.q_values(next_state).max())
        n = int(record.updates[own])
        alpha = self.learning_rate(n)
        record.q[own] = (1.0 - alpha) * record.q[own] + alpha * target
        record.updates[own] = n + 1
        record.total_updates += 1
        self.stats.iterations += 1

    def play(self, state: int) -> int:
        """Deployed: the greedy action, ties broken by the generator (no exploration)."""
        q = self.q_values(state)
        best = np.flatnonzero(q >= q.max() - 1e-12)
        return int(best[0]) if len(best) == 1 else int(best[self.rng.integers(len(best))])

    def begin_deployment(self, seed: int) -> None:
        self.rng = np.random.default_rng([seed, 4, self.robot])

    def handle(self, observation: StepObservation) -> ActionReply | TrialReport:
        if observation.kind == TrialKind.PLAY:       # deployment: act, learn nothing
            if observation.trial_end:
                return self.end_trial(observation.trial)
            return ActionReply(observation.trial, observation.step, self.robot, self.play(observation.next_state),
                               self.game.is_terminal(observation.next_state))
        stats = self.stats
        if observation.step == 0:
            stats.trial_steps = 0
            stats.trial_states = [observation.next_state]
        if observation.has_transition:
            self.observe(observation.state, observation.joint_action, observation.rewards[self.robot],
                         observation.next_state)
            stats.trial_steps += 1
            stats.trial_states.append(observation.next_state)
        if observation.trial_end:
            return self.end_trial(observation.trial)
        state = observation.next_state
        return ActionReply(observation.trial, observation.step, self.robot, self.act(state),
                           self.game.is_terminal(state))

    def end_trial(self, trial: int) -> TrialReport:
        self.stats.trials += 1
        return TrialReport(trial=trial, robot=self.robot, steps=self.stats.trial_steps,
                           iterations=self.stats.iterations, start_state_solved=False, proposal=NO_STATE,
                           proposal_updates=0, solved_states=0, known_states=len(self.records))

    def policy_table(self) -> dict[int, int]:
        return {state: self.greedy_action(state) for state in self.records}
