"""The learners: APQ, IAPQ (SPEC section 3) and LIAPQ (SPEC section 4).

A learner is robot j's decision maker. It sees only what the world publishes (joint
state, joint action, rewards, next joint state), keeps its tables for the joint states it
has learned in, and draws all its randomness from its own seeded generator. The same
object runs inside the in-process engine and inside the ROS learner node.

Decisions where SPEC leaves room (also in the README):

* Acting samples ``sample_size`` entries of H_j(s); the update target, the labeling and
  the greedy policy use the distribution of the whole window H_j(s) (no sampling, so they
  draw nothing from the generator).
* The greedy action for labeling and evaluation breaks ties by the lowest action index.
* A joint state's record (Q-values, counts, history, Pr(Z), observed transitions) is
  created on the first update in that state; elsewhere the initial values are implied.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import ParameterError
from .adaptive_play import AdaptivePlay, OpponentHistory, greedy
from .game import NUM_ACTIONS, GridGame
from .protocol import NO_STATE, ActionReply, StepObservation, TrialReport
from .relaxation import learn_relaxation, solve_relaxation
from .schedules import SearchThenConverge

ALGORITHMS = ("iapq", "liapq", "apq")
RELAXATIONS = ("value_iteration", "q_learning")


@dataclass(frozen=True)
class LearnerConfig:
    """A learner's parameters, named as in the parameter files."""

    robot_index: int
    algorithm: str = "liapq"
    epsilon: float = 0.1              # labeling error (Definition 1)
    delta: float = 0.15               # Tr threshold on the others' joint-action probability
    smoothing: float = 0.1            # mu of the Pr(Z) moving average
    learning_rate: float = 0.5        # alpha0
    learning_rate_decay: float = 2.0  # tau
    exploration: float = 0.1
    memory: int = 10
    sample_size: int = 5
    relaxation: str = "value_iteration"
    relaxation_episodes: int = 2000
    seed: int = 0

    def validate(self, num_robots: int) -> None:
        if not (0 <= self.robot_index < num_robots):
            raise ParameterError("robot_index", f"must be in [0, {num_robots - 1}] for {num_robots} robots, "
                             f"got {self.robot_index}")
        if self.algorithm not in ALGORITHMS:
            raise ParameterError("algorithm", f"must be one of {', '.join(ALGORITHMS)}, got {self.algorithm!r}")
        if self.relaxation not in RELAXATIONS:
            raise ParameterError("relaxation", f"must be one of {', '.join(RELAXATIONS)}, got {self.relaxation!r}")
        if not (self.epsilon > 0.0):
            raise ParameterError("epsilon", f"must be > 0, got {self.epsilon}")
        if not (0.0 < self.delta <= 1.0):
            raise ParameterError("delta", f"must be in (0, 1], got {self.delta}")
        if not (0.0 < self.smoothing < 1.0):
            raise ParameterError("smoothing", f"must be in (0, 1), got {self.smoothing}")
        if self.relaxation_episodes < 1:
            raise ParameterError("relaxation_episodes", f"must be >= 1, got {self.relaxation_episodes}")


class StateRecord:
    """Everything agent j has learned in one joint state s."""

    __slots__ = ("q", "updates", "total_updates", "history", "new_successor_probability", "transitions",
                 "summary")

    def __init__(self, initial_q: np.ndarray, memory: int):
        self.q = initial_q.copy()                                   # Q_j(s, a_j, a_-j)
        self.updates = np.zeros(initial_q.shape, dtype=np.int64)    # n(s, a)
        self.total_updates = 0
        self.history = OpponentHistory(memory, initial_q.shape[1])  # H_j(s)
        self.new_successor_probability = np.ones(NUM_ACTIONS)      # Pr_j(Z | s, a_j)
        # transitions[a_j][s'] = set of the others' joint actions seen with s -> s' after a_j
        self.transitions: list[dict[int, set[int]]] = [{} for _ in range(NUM_ACTIONS)]
        self.summary: "LabelingSummary | None" = None               # cache, reset on change


@dataclass(frozen=True)
class LabelingSummary:
    """What Definition 1 needs of one state, cached until the state changes."""

    greedy_action: int
    converged: bool
    successors: tuple[int, ...]     # s' with Tr(s, BR_j, s', delta) = 1


@dataclass
class LearnerStatistics:
    iterations: int = 0
    trials: int = 0
    trial_steps: int = 0
    trial_states: list[int] = field(default_factory=list)


class AdaptivePlayQLearner:
    """APQ / IAPQ for robot ``config.robot_index``: joint-action Q-learning with adaptive play.

    IAPQ initializes Q_j(s, a_j, a_-j) with Q*_j(s_j, a_j) of the single-agent relaxation
    (eq. 3); APQ with 0. The update after (s, a, r_j, s') is
    Q <- (1 - alpha) Q + alpha [r_j + gamma max_a' U_j(Pi_hat(s'), a')], the max term 0 at
    the terminal state, alpha following the search-then-converge schedule.
    """

    labeled = False

    def __init__(self, game: GridGame, config: LearnerConfig, relaxation_q: np.ndarray | None = None):
        config.validate(game.num_robots)
        self.game = game
        self.config = config
        self.robot = config.robot_index
        self.rng = np.random.default_rng([config.seed, 1, config.robot_index])
        self.strategy = AdaptivePlay(config.memory, config.sample_size, config.exploration, NUM_ACTIONS)
        self.learning_rate = SearchThenConverge(config.learning_rate, config.learning_rate_decay)
        self.num_other_actions = NUM_ACTIONS ** (game.num_robots - 1)
        if relaxation_q is None:
            relaxation_q = compute_relaxation(game, config)
        self.relaxation_q = relaxation_q                              # Q*_j(s_j, a_j), (cells, 4)
        initialized = config.algorithm != "apq"
        self._initial_rows = (np.repeat(relaxation_q[:, :, None], self.num_other_actions, axis=2)
                              if initialized else np.zeros((game.num_cells, NUM_ACTIONS, self.num_other_actions)))
        self.records: dict[int, StateRecord] = {}
        self.stats = LearnerStatistics()
        self._cells = game.num_cells
        self._robot_weight = NUM_ACTIONS ** self.robot

    # ----------------------------------------------------------------------------------
    # Decomposing joint indices from robot j's point of view
    # ----------------------------------------------------------------------------------
    def own_cell(self, state: int) -> int:
        return (state // self._cells ** self.robot) % self._cells

    def split_action(self, joint_action: int) -> tuple[int, int]:
        """(a_j, index of the others' joint action a_-j), both from the joint action index."""
        w = self._robot_weight
        own = (joint_action // w) % NUM_ACTIONS
        others = joint_action % w + (joint_action // (w * NUM_ACTIONS)) * w
        return own, others

    def initial_q(self, state: int) -> np.ndarray:
        return self._initial_rows[self.own_cell(state)]

    def q_values(self, state: int) -> np.ndarray:
        record = self.records.get(state)
        return record.q if record is not None else self.initial_q(state)

    def expected_utilities(self, state: int) -> np.ndarray:
        """U_j(Pi_hat_-j(s), a_j) for every a_j, Pi_hat from the whole window H_j(s)."""
        record = self.records.get(state)
        if record is None:
            q = self.initial_q(state)
            return q.mean(axis=1)
        return record.q @ record.history.distribution()

    def greedy_action(self, state: int) -> int:
        """BR_j against the whole window (no sampling, no exploration), lowest index on ties."""
        return greedy(self.expected_utilities(state))

    # ----------------------------------------------------------------------------------
    # Acting and learning
    # ----------------------------------------------------------------------------------
    def act(self, state: int) -> int:
        """Adaptive play in ``state``: sampled best response with exploration."""
        record = self.records.get(state)
        if record is None:
            return self.strategy.select(self.initial_q(state), None, self.rng)
        return self.strategy.select(record.q, record.history, self.rng)

    def observe(self, state: int, joint_action: int, reward: float, next_state: int) -> None:
        """Learn from one transition (s, a, r_j, s'): one learning iteration."""
        record = self.records.get(state)
        if record is None:
            record = self.records[state] = StateRecord(self.initial_q(state), self.config.memory)
        own, others = self.split_action(joint_action)
        record.history.record(others)
        if self.game.is_terminal(next_state):
            target = reward
        else:
            target = reward + self.game.discount * float(self.expected_utilities(next_state).max())
        n = int(record.updates[own, others])
        alpha = self.learning_rate(n)
        record.q[own, others] = (1.0 - alpha) * record.q[own, others] + alpha * target
        record.updates[own, others] = n + 1
        record.total_updates += 1
        self._observe_successor(record, own, others, next_state)
        self.stats.iterations += 1

    def _observe_successor(self, record: StateRecord, own: int, others: int, next_state: int) -> None:
        successors = record.transitions[own]
        seen = successors.get(next_state)
        is_new = seen is None
        if is_new:
            seen = successors[next_state] = set()
        seen.add(others)
        mu = self.config.smoothing
        record.new_successor_probability[own] = (1.0 - mu) * record.new_successor_probability[own] + mu * is_new
        record.summary = None

    # ----------------------------------------------------------------------------------
    # The lock-step protocol (see protocol.py); identical in both modes
    # ----------------------------------------------------------------------------------
    def handle(self, observation: StepObservation) -> ActionReply | TrialReport:
        """Answer one observation of the world: an action, or the end-of-trial report."""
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
                           self.is_solved(state))

    def end_trial(self, trial: int) -> TrialReport:
        """End-of-trial bookkeeping; LIAPQ adds the labeling and the next start proposal."""
        self.stats.trials += 1
        proposal, updates = self.propose_start_state()
        return TrialReport(trial=trial, robot=self.robot, steps=self.stats.trial_steps,
                           iterations=self.stats.iterations, start_state_solved=self.start_state_solved,
                           proposal=proposal, proposal_updates=updates, solved_states=self.num_solved,
                           known_states=len(self.records))

    # Unlabeled learners: no solved states, every trial from s0.
    def is_solved(self, state: int) -> bool:
        return self.game.is_terminal(state)

    @property
    def start_state_solved(self) -> bool:
        return False

    @property
    def num_solved(self) -> int:
        return 0

    def propose_start_state(self) -> tuple[int, int]:
        return NO_STATE, 0

    # ----------------------------------------------------------------------------------
    # Results
    # ----------------------------------------------------------------------------------
    def policy_table(self) -> dict[int, int]:
        """The learned greedy action in every joint state this learner has learned in."""
        return {state: self.greedy_action(state) for state in self.records}

    def state_updates(self, state: int) -> int:
        record = self.records.get(state)
        return 0 if record is None else record.total_updates


class LabeledAdaptivePlayQLearner(AdaptivePlayQLearner):
    """LIAPQ: IAPQ plus labeling of solved joint states (SPEC section 4, Algorithm 1).

    Pr_j(Z | s, a_j) estimates the chance that a_j in s leads to a successor not seen yet
    from (s, a_j). With U_L = R_L / (1 - gamma), the action values are bounded by
    upper = (1 - Pr) U + Pr Q*_j(s_j, a_j) and lower = (1 - Pr) U + Pr U_L; s is converged
    when lower(BR_j) + eps/2 >= upper(a_j) - eps/2 for every a_j, and solved when it is
    converged and every Tr-successor of the greedy action is solved or terminal.
    """

    labeled = True

    def __init__(self, game: GridGame, config: LearnerConfig, relaxation_q: np.ndarray | None = None):
        super().__init__(game, config, relaxation_q)
        self.lowest_utility = game.lowest_reward / (1.0 - game.discount)   # U_L
        self.solved: set[int] = set()

    def is_solved(self, state: int) -> bool:
        return state in self.solved or self.game.is_terminal(state)

    @property
    def start_state_solved(self) -> bool:
        return self.game.start_state in self.solved

    @property
    def num_solved(self) -> int:
        return len(self.solved)

    def action_bounds(self, state: int) -> tuple[np.ndarray, np.ndarray]:
        """(upper, lower) action values of every a_j in ``state``."""
        utilities = self.expected_utilities(state)
        record = self.records.get(state)
        pr = np.ones(NUM_ACTIONS) if record is None else record.new_successor_probability
        upper = (1.0 - pr) * utilities + pr * self.relaxation_q[self.own_cell(state)]
        lower = (1.0 - pr) * utilities + pr * self.lowest_utility
        return upper, lower

    def summary(self, state: int) -> LabelingSummary:
        record = self.records.get(state)
        if record is not None and record.summary is not None:
            return record.summary
        utilities = self.expected_utilities(state)
        best = greedy(utilities)
        upper, lower = self.action_bounds(state)
        eps = self.config.epsilon
        converged = bool(lower[best] + eps / 2.0 >= upper.max() - eps / 2.0)
        if record is None:
            return LabelingSummary(best, converged, ())
        distribution = record.history.distribution()
        delta = self.config.delta
        successors = tuple(nxt for nxt, others in record.transitions[best].items()
                           if any(distribution[o] >= delta for o in others))
        record.summary = LabelingSummary(best, converged, successors)
        return record.summary

    def converged(self, state: int) -> bool:
        return self.summary(state).converged

    def tr_successors(self, state: int) -> tuple[int, ...]:
        """The s' with Tr(s, BR_j(Pi_hat_-j(s)), s', delta) = 1."""
        return self.summary(state).successors

    def check_solved(self, state: int) -> bool:
        """Algorithm 1: depth-first over Tr-successors, stopping at the first unconverged state.

        If every state met is converged, all of them (the closed stack) are labeled solved.
        """
        solved_flag = True
        open_stack: list[int] = []
        closed: list[int] = []
        in_search: set[int] = set()
        if not self.is_solved(state):
            open_stack.append(state)
            in_search.add(state)
        while open_stack:
            s = open_stack.pop()
            closed.append(s)
            if not self.converged(s):
                solved_flag = False
                break
            for nxt in self.tr_successors(s):
                if not self.is_solved(nxt) and nxt not in in_search:
                    open_stack.append(nxt)
                    in_search.add(nxt)
        if solved_flag:
            self.solved.update(closed)
        return solved_flag

    def end_trial(self, trial: int) -> TrialReport:
        # As in LRTDP: CheckSolved on the trial's states in reverse order of visit, stopping
        # at the first that fails.
        for state in reversed(self.stats.trial_states):
            if self.is_solved(state):
                continue
            if not self.check_solved(state):
                break
        return super().end_trial(trial)

    def reachable_states(self) -> list[int]:
        """Joint states reachable from s0 through Tr under the current greedy policy.

        The search does not continue past solved or terminal states (their Tr-successors
        were solved when they were labeled).
        """
        start = self.game.start_state
        order, seen = [start], {start}
        solved, terminal = self.solved, self.game.terminal_state
        k = 0
        while k < len(order):
            s = order[k]
            k += 1
            if s in solved or s == terminal:
                continue
            for nxt in self.summary(s).successors:
                if nxt not in seen:
                    seen.add(nxt)
                    order.append(nxt)
        return order

    def propose_start_state(self) -> tuple[int, int]:
        """The least-updated unsolved state reachable from s0 (ties: lowest index), or none."""
        if self.start_state_solved:
            return NO_STATE, 0
        best, best_key = NO_STATE, None
        solved, terminal, records = self.solved, self.game.terminal_state, self.records
        for state in self.reachable_states():
            if state in solved or state == terminal:
                continue
            record = records.get(state)
            key = (0 if record is None else record.total_updates, state)
            if best_key is None or key < best_key:
                best, best_key = state, key
        return best, best_key[0]


def compute_relaxation(game: GridGame, config: LearnerConfig) -> np.ndarray:
    """Q*_j by value iteration (known model) or by Q-learning on MDP_j (unknown model)."""
    if config.relaxation == "q_learning":
        rng = np.random.default_rng([config.seed, 2, config.robot_index])
        return learn_relaxation(game, config.robot_index, rng, episodes=config.relaxation_episodes)
    return solve_relaxation(game, config.robot_index)


def make_learner(game: GridGame, config: LearnerConfig,
                 relaxation_q: np.ndarray | None = None) -> AdaptivePlayQLearner:
    """The learner class for ``config.algorithm``."""
    config.validate(game.num_robots)
    cls = LabeledAdaptivePlayQLearner if config.algorithm == "liapq" else AdaptivePlayQLearner
    return cls(game, config, relaxation_q)
