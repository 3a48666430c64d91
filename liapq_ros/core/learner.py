"""
The learners: APQ, IAPQ (SPEC section 3) and LIAPQ (SPEC section 4).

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

Speed (the results are bit for bit those of the plain formulas, which a fingerprint of
whole runs checks: ``benchmarks/fingerprint_core.py``):

* Derived values are cached and dropped when their inputs change: per record the
  whole-window utilities U_j(Pi_hat(s), .), the greedy action with its Tr-successors and
  the labeling summary (all reset by :meth:`AdaptivePlayQLearner.observe`); per own cell
  the values of states without a record; per LIAPQ learner the unsolved states reachable
  from s0 through Tr (:class:`ReachableStates`, updated from the states that changed
  instead of searched after every trial).
* Scalar arithmetic on the 4 action values runs on Python floats in the order of
  operations of the numpy expressions, which gives identical IEEE results; products
  Q @ Pi_hat stay numpy (BLAS may sum in another order than a Python loop would).
* The hot paths inline a few small methods (marked "inlined" with the method's name);
  the methods stay the reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import ParameterError
from .adaptive_play import (TIE_TOLERANCE, AdaptivePlay, OpponentHistory, break_ties_with, greedy,
                            uniform_distribution)
from .draws import NumpyDraws, draws_for
from .game import NUM_ACTIONS, GridGame
from .protocol import NO_ACTION, NO_STATE, ActionReply, StepObservation, TrialKind, TrialReport
from .reachable import ReachableStates
from .records import LabelingSummary, StateRecord, kept_for
from .relaxation import relaxation_of
from .team_learner import TeamCoordination, TeamLabeling
from .schedules import SearchThenConverge
from .schema import ALGORITHMS, COORDINATIONS, LABELINGS, RELAXATIONS, SPECS  # noqa: F401 - the choices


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
    labeling: str = "bellman"         # LIAPQ's Converged(s): bellman | bellman_q | paper (LABELINGS)
    coordination: str = "team"        # team | adaptive_play (the paper) (COORDINATIONS, core/team_learner.py)
    verification_value_check: bool = True   # also test the frozen team's returns against V_j(s0)
    confidence: float = 1.0           # kappa of the team's confidence widths, LIAPQ only (0: off; core/team_learner.py)

    def validate(self, num_robots: int) -> None:
        """
        Refuse a value the parameter schema does not allow (``liapq_ros.core.schema``).

        Every field but ``robot_index`` is checked against its parameter's type and range
        in the schema, so the two cannot differ; ``robot_index`` must name one of the
        ``num_robots`` robots, and ``sample_size`` cannot exceed ``memory``.
        """
        if not (0 <= self.robot_index < num_robots):
            raise ParameterError("robot_index", f"must be in [0, {num_robots - 1}] for {num_robots} robots, "
                                                f"got {self.robot_index}")
        for name in self.__dataclass_fields__:
            if name != "robot_index":
                SPECS[name].coerce(getattr(self, name))
        if self.sample_size > self.memory:
            raise ParameterError("sample_size", f"must be at most memory={self.memory}, got {self.sample_size}")


@dataclass
class LearnerStatistics:
    """A learner's counters: joint steps learned from, trials, and the open trial's steps."""

    iterations: int = 0
    trials: int = 0
    trial_steps: int = 0
    trial_states: list[int] = field(default_factory=list)
    value_check_failures: int = 0     # verification runs failed by the value check


class AdaptivePlayQLearner:
    """
    APQ / IAPQ for robot ``config.robot_index``: joint-action Q-learning with adaptive play.

    IAPQ initializes Q_j(s, a_j, a_-j) with Q*_j(s_j, a_j) of the single-agent relaxation
    (eq. 3); APQ with 0. The update after (s, a, r_j, s') is
    Q <- (1 - alpha) Q + alpha [r_j + gamma max_a' U_j(Pi_hat(s'), a')], the max term 0 at
    the terminal state, alpha following the search-then-converge schedule.
    """

    labeled = False
    team = False

    def __init__(self, game: GridGame, config: LearnerConfig, relaxation_q: np.ndarray | None = None):
        config.validate(game.num_robots)
        self.game = game
        self.config = config
        self.robot = config.robot_index
        self.rng = np.random.default_rng([config.seed, 1, config.robot_index])
        self._draws: NumpyDraws = draws_for(self.rng)    # the same draws as self.rng's methods, cheaper
        self.strategy = AdaptivePlay(config.memory, config.sample_size, config.exploration, NUM_ACTIONS)
        self.learning_rate = SearchThenConverge(config.learning_rate, config.learning_rate_decay)
        self.num_other_actions = NUM_ACTIONS ** (game.num_robots - 1)
        if relaxation_q is None:
            relaxation_q = compute_relaxation(game, config)
        self.relaxation_q = relaxation_q                              # Q*_j(s_j, a_j), (cells, 4)
        #: IAPQ and LIAPQ start from the relaxation, APQ from zeros (the team learner reads it too)
        self.initialized = config.algorithm != "apq"
        self._initial_rows = (np.repeat(relaxation_q[:, :, None], self.num_other_actions, axis=2)
                              if self.initialized else np.zeros((game.num_cells, NUM_ACTIONS, self.num_other_actions)))
        self.records: dict[int, StateRecord] = {}
        self.stats = LearnerStatistics()
        self._verification_transitions: list[tuple[int, int, float, int]] = []
        #: the value check of the verification trials (:meth:`_check_verification_value`):
        #: this robot's discounted return of each frozen verification trial in a row so far,
        #: and the states they visited
        self.verification_returns: list[float] = []
        self._verification_visited: dict[int, None] = {}
        self._cells = game.num_cells
        self._cell_weight = game.num_cells ** self.robot
        self._robot_weight = NUM_ACTIONS ** self.robot
        #: split_action of every joint action, precomputed (4^n pairs)
        self._splits = [self.split_action(a) for a in range(game.num_joint_actions)]
        #: initial_q of every own cell (views of ``_initial_rows``)
        self._initial_by_cell = list(self._initial_rows)
        #: the coded sample distributions of AdaptivePlay.sample_with, for ``act``
        self._sample_coding = self.strategy.sample_coding(self.num_other_actions)
        self._terminal = game.terminal_state
        self._discount = game.discount
        self._memory = config.memory
        self._sample_size = config.sample_size
        self._exploration = config.exploration
        self._smoothing = config.smoothing
        # alpha0 * tau / (tau + n) of SearchThenConverge, with alpha0 * tau computed first as there
        self._alpha_numerator = self.learning_rate.initial * self.learning_rate.decay
        self._alpha_decay = self.learning_rate.decay
        # States without a record hold the initial Q of the own cell: their utilities are
        # per cell. Evaluation uses the mean over a_-j (the empty window's distribution);
        # acting uses the product with the uniform distribution, as AdaptivePlay.select does.
        uniform = uniform_distribution(self.num_other_actions)
        self._unlearned_utilities = [self._initial_rows[c].mean(axis=1).tolist() for c in range(game.num_cells)]
        self._unlearned_play_utilities = [(self._initial_rows[c] @ uniform).tolist()
                                          for c in range(game.num_cells)]

    # ----------------------------------------------------------------------------------
    # Decomposing joint indices from robot j's point of view
    # ----------------------------------------------------------------------------------
    def own_cell(self, state: int) -> int:
        return (state // self._cell_weight) % self._cells

    def split_action(self, joint_action: int) -> tuple[int, int]:
        """(a_j, index of the others' joint action a_-j), both from the joint action index."""
        w = self._robot_weight
        own = (joint_action // w) % NUM_ACTIONS
        others = joint_action % w + (joint_action // (w * NUM_ACTIONS)) * w
        return own, others

    def initial_q(self, state: int) -> np.ndarray:
        return self._initial_rows[self.own_cell(state)]

    def empty_record(self, q: np.ndarray) -> StateRecord:
        """Return a new record holding ``q`` (restoring tables)."""
        return StateRecord(q, self._memory)

    def _restored(self) -> None:
        """Rebuild what the tables do not save, after they were restored (nothing here)."""

    def reward_of(self, rewards) -> float:
        """Return the reward this learner learns from, of the world's rewards of every robot: r_j."""
        return rewards[self.robot]

    def q_values(self, state: int) -> np.ndarray:
        record = self.records.get(state)
        return record.q if record is not None else self.initial_q(state)

    def expected_utilities(self, state: int) -> np.ndarray:
        """U_j(Pi_hat_-j(s), a_j) for every a_j, Pi_hat from the whole window H_j(s)."""
        return np.array(self.utilities(state))

    def utilities(self, state: int) -> list[float]:
        """:meth:`expected_utilities` as a cached list (do not modify it)."""
        record = self.records.get(state)
        if record is None:
            return self._unlearned_utilities[(state // self._cell_weight) % self._cells]
        utilities = record.utilities
        if utilities is None:
            utilities = record.utilities = record.q.dot(record.history.distribution()).tolist()
        return utilities

    def greedy_action(self, state: int) -> int:
        """BR_j against the whole window (no sampling, no exploration), lowest index on ties."""
        return greedy(self.utilities(state))

    # ----------------------------------------------------------------------------------
    # Acting and learning
    # ----------------------------------------------------------------------------------
    def act(self, state: int) -> int:
        """
        Adaptive play in ``state``: sampled best response with exploration.

        The same draws and the same action as ``self.strategy.select(q, H_j(s), rng)``
        (see there for the draw order), drawn through ``liapq_ros.core.draws``. When no
        sample is drawn (the window is not longer than ``sample_size``) the product
        Q @ Pi_hat is the cached whole-window one.
        """
        draws = self._draws
        if draws.rng is not self.rng:
            draws = self._draws = draws_for(self.rng)
        if draws.random() < self._exploration:
            return draws.integer(NUM_ACTIONS)
        record = self.records.get(state)
        if record is None:
            utilities = self._unlearned_play_utilities[(state // self._cell_weight) % self._cells]
        elif len(record.history.window) <= self._sample_size:
            utilities = record.utilities                           # self.utilities(state), inlined
            if utilities is None:
                utilities = record.utilities = record.q.dot(record.history.distribution()).tolist()
        else:
            coding = self._sample_coding     # self.strategy.sample_with(H_j(s), K, draws), inlined
            increments, window, key = coding.increments, record.history.window, 0
            for i in draws.choice_picks(len(window), self._sample_size):
                key += increments[window[i]]
            sample = coding.distributions.get(key)
            if sample is None:
                sample = coding.distribution(key)
            utilities = record.q.dot(sample).tolist()
        best_value = max(utilities)                    # break_ties_with(utilities, draws), inlined
        threshold = best_value - TIE_TOLERANCE
        if sorted(utilities)[-2] < threshold:          # the unique maximum (NUM_ACTIONS > 1)
            return utilities.index(best_value)
        best = [a for a, u in enumerate(utilities) if u >= threshold]
        return best[draws.integer(len(best))]

    def observe(self, state: int, joint_action: int, reward: float, next_state: int,
                record_history: bool = True) -> None:
        """
        Learn from one transition (s, a, r_j, s'): one learning iteration.

        ``record_history=False``: the others' joint action is in H_j(s) already (a failed
        verification trial of the deployed team recorded it while it played).
        """
        records = self.records
        record = records.get(state)
        if record is None:                           # self.initial_q(state), inlined
            initial = self._initial_by_cell[(state // self._cell_weight) % self._cells]
            record = records[state] = StateRecord(initial, self._memory)
        own, others = self._splits[joint_action]     # self.split_action(joint_action)
        if record_history:
            history = record.history                  # record.history.record(others), inlined
            window, counts = history.window, history.counts
            window.append(others)
            counts[others] += 1
            if len(window) > self._memory:
                counts[window.pop(0)] -= 1
            history._distribution = None
        record.utilities = None          # the window changed (s' may be s)
        if next_state == self._terminal:
            target = reward
        else:
            next_record = records.get(next_state)                 # self.utilities(s'), inlined
            if next_record is None:
                next_utilities = self._unlearned_utilities[(next_state // self._cell_weight) % self._cells]
            else:
                next_utilities = next_record.utilities
                if next_utilities is None:
                    next_utilities = next_record.utilities = \
                        next_record.q.dot(next_record.history.distribution()).tolist()
            target = reward + self._discount * max(next_utilities)
        # Python floats and ints (``item``): the same IEEE arithmetic as on numpy scalars.
        q, updates = record.q, record.updates
        n = updates.item(own, others)
        alpha = self._alpha_numerator / (self._alpha_decay + n)     # self.learning_rate(n), inlined
        q[own, others] = (1.0 - alpha) * q.item(own, others) + alpha * target
        updates[own, others] = n + 1
        record.total_updates += 1
        record.utilities = None          # again: s' = s computed them from the old Q above
        reward_sums = record.reward_sums
        reward_sums[own, others] = reward_sums.item(own, others) + reward
        # The observed transition and Pr_j(Z | s, a_j) <- (1 - mu) Pr + mu [s' is new for (s, a_j)].
        successors = record.transitions[own]
        seen = successors.get(next_state)
        is_new = seen is None
        if is_new:
            seen = successors[next_state] = {}
        seen[others] = seen.get(others, 0) + 1
        mu = self._smoothing
        pr = record.new_successor_probability
        pr[own] = (1.0 - mu) * pr.item(own) + mu * is_new
        record.summary = record.greedy_successors = None
        self.stats.iterations += 1
        if self.labeled:
            self._reachable.changed_states.add(state)     # LIAPQ keeps the reachable set up to date

    # ----------------------------------------------------------------------------------
    # The lock-step protocol (see protocol.py); identical in both modes
    # ----------------------------------------------------------------------------------
    def handle(self, observation: StepObservation) -> ActionReply | TrialReport:
        """
        Answer one observation of the world: an action, or the end-of-trial report.

        The observation's ``kind`` (``protocol.TrialKind``) says how: learning trials learn
        and act by adaptive play; verification and deployment trials go to
        :meth:`_handle_verification` and :meth:`_handle_play`.
        """
        kind = observation.kind
        if kind:                                      # not TrialKind.LEARN (0)
            if kind == TrialKind.PLAY:
                return self._handle_play(observation)
            return self._handle_verification(observation)
        stats = self.stats
        state = observation.next_state
        if observation.step == 0:
            stats.trial_steps = 0
            stats.trial_states = [state]
            if self.verification_returns:             # a learning trial ends the verification run
                self.verification_returns, self._verification_visited = [], {}
        if observation.joint_action != NO_ACTION:     # observation.has_transition
            self.observe(observation.state, observation.joint_action, self.reward_of(observation.rewards), state)
            stats.trial_steps += 1
            stats.trial_states.append(state)
        if observation.trial_end:
            return self.end_trial(observation.trial)
        return ActionReply(observation.trial, observation.step, self.robot, self.act(state),
                           self.is_solved(state))

    def _handle_verification(self, observation: StepObservation) -> ActionReply | TrialReport:
        """
        Answer an observation of a verification trial: the team frozen (``VERIFY``) or deployed (``VERIFY_PLAY``).

        Frozen: the greedy action, no draw from the generator, nothing changes. Deployed:
        :meth:`play` with the history updates of deployment. Nothing else is learned while
        the trial goes on; if it ends without reaching the terminal state the learner learns
        from its transitions (they happened) and drops the labels of the states the trial
        visited (:meth:`forget_labels_of`): the team did not do what those labels claimed.
        No labeling at its end.
        """
        stats = self.stats
        deployed = observation.kind == TrialKind.VERIFY_PLAY
        if observation.step == 0:
            stats.trial_steps = 0
            stats.trial_states = [observation.next_state]
            self._verification_transitions = []
        if observation.joint_action != NO_ACTION:
            self._verification_transitions.append(
                (observation.state, observation.joint_action, self.reward_of(observation.rewards),
                 observation.next_state))
            stats.trial_states.append(observation.next_state)
            if deployed:
                self._record_history(observation.state, observation.joint_action)
        if observation.trial_end:
            stats.trial_steps = len(self._verification_transitions)
            if not observation.terminal:
                for transition in self._verification_transitions:
                    self.observe(*transition, record_history=not deployed)
                self.verification_failed(stats.trial_states)
                self.verification_returns, self._verification_visited = [], {}
            elif not deployed and self.config.verification_value_check:
                self._check_verification_value()
            self._verification_transitions = []
            return self.report_trial(observation.trial)
        state = observation.next_state
        action = self.play(state) if deployed else self.greedy_action(state)
        return ActionReply(observation.trial, observation.step, self.robot, action, self.is_solved(state))

    def _check_verification_value(self) -> None:
        """
        Apply the value check of ``verification_value_check`` after a frozen verification trial that arrived.

        Labeling claims V_j(s0) within eps of the optimum. The frozen verification trials are
        Monte Carlo samples of what the team really gets: once :data:`VALUE_CHECK_MIN_TRIALS`
        of them in a row have arrived, a mean discounted return of this robot more than
        eps / 2 below V_j(s0), by more than :data:`VALUE_CHECK_Z` standard errors, fails the
        verification like a trial that did not arrive: the labels of every state those trials
        visited are dropped (:meth:`verification_failed`), so s0 is no longer solved.
        """
        gamma, discounted, factor = self._discount, 0.0, 1.0
        for transition in self._verification_transitions:
            discounted += factor * transition[2]
            factor *= gamma
        returns = self.verification_returns
        returns.append(discounted)
        self._verification_visited.update(dict.fromkeys(self.stats.trial_states))
        n = len(returns)
        if n < VALUE_CHECK_MIN_TRIALS:
            return
        mean = math.fsum(returns) / n
        spread = math.sqrt(math.fsum([(g - mean) ** 2 for g in returns]) / (n - 1) / n)
        claimed = max(self.utilities(self.game.start_state))
        if mean + VALUE_CHECK_Z * spread < claimed - self.config.epsilon / 2.0:
            self.stats.value_check_failures += 1
            self.verification_failed(list(self._verification_visited))
            self.verification_returns, self._verification_visited = [], {}

    def _record_history(self, state: int, joint_action: int) -> None:
        """Deployment's learning: the others' joint action goes into H_j(s) (if s has a record)."""
        record = self.records.get(state)
        if record is not None:
            w = self._robot_weight
            record.history.record(joint_action % w + (joint_action // (w * NUM_ACTIONS)) * w)
            record.utilities = None
            record.summary = record.greedy_successors = None
            if self.labeled:
                self._reachable.changed_states.add(state)

    def _handle_play(self, observation: StepObservation) -> ActionReply | TrialReport:
        """Answer an observation of a deployment episode (SPEC section 6): histories updated, nothing learned."""
        if observation.joint_action != NO_ACTION:
            self._record_history(observation.state, observation.joint_action)
        if observation.trial_end:
            self.stats.trial_steps = observation.step
            return self.report_trial(observation.trial)
        state = observation.next_state
        return ActionReply(observation.trial, observation.step, self.robot, self.play(state),
                           self.is_solved(state))

    def play(self, state: int) -> int:
        """
        Return a deployed robot's action: adaptive play without exploration (SPEC section 6).

        The best response to ``sample_size`` entries of H_j(s) (the whole window when it is
        not longer), ties broken by the generator; in a state without a record, the
        relaxation's best response to the uniform distribution.
        """
        draws = self._draws
        if draws.rng is not self.rng:
            draws = self._draws = draws_for(self.rng)
        record = self.records.get(state)
        if record is None:
            utilities = self._unlearned_play_utilities[(state // self._cell_weight) % self._cells]
        elif len(record.history.window) <= self._sample_size:
            utilities = self.utilities(state)
        else:
            sample = self.strategy.sample_with(record.history, self.num_other_actions, draws)
            utilities = record.q.dot(sample).tolist()
        return break_ties_with(utilities, draws)

    def begin_deployment(self, seed: int) -> None:
        """Draw the deployed robot's randomness from stream ``[seed, 4, j]`` from now on."""
        self.rng = np.random.default_rng([seed, 4, self.robot])

    def verification_failed(self, states) -> None:
        """Handle a failed verification trial through ``states`` (after it was learned from): LIAPQ's hook."""

    def end_trial(self, trial: int) -> TrialReport:
        """End of a learning trial; LIAPQ adds the labeling (CheckSolved) first."""
        return self.report_trial(trial)

    def report_trial(self, trial: int) -> TrialReport:
        """Count the trial and report it, with the next start proposal."""
        stats = self.stats
        stats.trials += 1
        proposal, updates = self.propose_start_state()
        return TrialReport(trial, self.robot, stats.trial_steps, stats.iterations, self.start_state_solved, proposal,
                           updates, self.num_solved, len(self.records))

    # Unlabeled learners: no solved states, every trial from s0.
    def is_solved(self, state: int) -> bool:
        return state == self._terminal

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
        """Return the learned greedy action in every joint state this learner has learned in."""
        return {state: self.greedy_action(state) for state in self.records}

    def state_updates(self, state: int) -> int:
        record = self.records.get(state)
        return 0 if record is None else record.total_updates


class LabeledAdaptivePlayQLearner(AdaptivePlayQLearner):
    """
    LIAPQ: IAPQ plus labeling of solved joint states (SPEC section 4, Algorithm 1).

    Pr_j(Z | s, a_j) estimates the chance that a_j in s leads to a successor not seen yet
    from (s, a_j). With U_L = R_L / (1 - gamma), the action values are bounded by
    upper = (1 - Pr) U + Pr Q*_j(s_j, a_j) and lower = (1 - Pr) U + Pr U_L; the paper's
    Converged(s) holds when lower(BR_j) + eps/2 >= upper(a_j) - eps/2 for every a_j, and
    s is solved when it is converged and every Tr-successor of the greedy action is
    solved or terminal.

    ``labeling = "bellman"`` (the default) adds what the paper's source, LRTDP, has and
    the paper's adaptation left out (docs/coordination.md shows why it matters):

    * Converged(s) also needs a small Bellman error of the learner's values on its own
      experience: |V_j(s) - max_a sum_{a_-j} Pi_hat(a_-j) B(s, a, a_-j)| <= eps (1 - gamma),
      with V_j(s) = max_a U_j(Pi_hat(s), a) and B the backup on the empirical model of
      the observed joint actions (mean reward plus gamma times the mean V_j of the
      successors seen); a joint action never observed in s keeps its Q-value. A residual
      of at most eps (1 - gamma) on every state of the greedy closure bounds the error of
      the values by eps there. The bound test alone only says that no *unexplored*
      successor can still change the values; with the slowly decaying learning rate the
      values of explored ones can still be far from their fixed point (a livelocked team
      keeps the optimistic initial values of the states it loops in).
    * A CheckSolved that fails backs up every state it examined (LRTDP's ``update``): each
      observed (a_j, a_-j) gets Q = B, so that the values reach their fixed point on the
      experience instead of averaging stale targets.

    ``labeling = "bellman_q"`` tests the Bellman error of every observed Q-value as well:
    |Q_j(s, a_j, a_-j) - B(s, a_j, a_-j)| <= eps (1 - gamma) for each observed joint action.
    The value's residual only sees the best action; a stale Q-value of another action can
    sit just below it and take over when the history moves after the label (a team that
    arrives, more than eps below the optimum: docs/coordination.md).

    ``labeling = "paper"`` is the paper's rule alone.
    """

    labeled = True

    def __init__(self, game: GridGame, config: LearnerConfig, relaxation_q: np.ndarray | None = None):
        super().__init__(game, config, relaxation_q)
        self.lowest_utility = game.lowest_reward / (1.0 - game.discount)   # U_L
        self.solved: set[int] = set()
        #: state -> the number of the trial after which it was labeled (diagnostics)
        self.solved_at: dict[int, int] = {}
        self.bellman_labeling = config.labeling in ("bellman", "bellman_q")
        self.q_value_labeling = config.labeling == "bellman_q"
        self.bellman_tolerance = config.epsilon * (1.0 - game.discount)
        self._epsilon, self._delta = config.epsilon, config.delta
        # OpponentHistory.frequent_count(delta) of a window of each length 0..memory
        self._frequent_counts = [_frequent_count(length, self.num_other_actions, config.delta)
                                 for length in range(config.memory + 1)]
        self._relaxation_rows = self.relaxation_q.tolist()                  # Q*_j(s_j, .) per cell
        self._unlearned_summaries: list[LabelingSummary | None] = [None] * game.num_cells
        self.invalidate_reachable()

    def is_solved(self, state: int) -> bool:
        return state in self.solved or state == self._terminal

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
        """Greedy action, Converged(s) and the Tr-successors of the greedy action, cached."""
        record = self.records.get(state)
        if record is None:
            cell = (state // self._cell_weight) % self._cells
            summary = self._unlearned_summaries[cell]
            if summary is None:
                summary = self._unlearned_summaries[cell] = self._compute_summary(state, None)
            return summary
        summary = record.summary
        if summary is None:
            summary = record.summary = self._compute_summary(state, record)
        return summary

    def _greedy_successors(self, record: StateRecord) -> tuple[int, tuple[int, ...]]:
        """
        (BR_j, the s' with Tr(s, BR_j, s', delta) = 1) of a state with a record, cached.

        The searches over Tr need only this part of the summary.
        """
        cached = record.greedy_successors
        if cached is None:
            utilities = record.utilities
            if utilities is None:
                utilities = record.utilities = record.q.dot(record.history.distribution()).tolist()
            threshold, best = max(utilities) - TIE_TOLERANCE, 0          # greedy(utilities), inlined
            for a, u in enumerate(utilities):
                if u >= threshold:
                    best = a
                    break
            # Tr: some a_-j seen after (s, BR_j, s') is frequent, Pi_hat(a_-j) >= delta, i.e. not
            # record.history.frequent(delta).isdisjoint(others), by the counts.
            history = record.history
            counts, least = history.counts, self._frequent_counts[len(history.window)]  # frequent_count(delta)
            successors = []
            for nxt, others in record.transitions[best].items():
                for other in others:
                    if counts[other] >= least:
                        successors.append(nxt)
                        break
            cached = record.greedy_successors = (best, tuple(successors))
        return cached

    def _compute_summary(self, state: int, record: StateRecord | None) -> LabelingSummary:
        if record is None:
            utilities = self.utilities(state)
            best, successors = greedy(utilities), ()
        else:
            best, successors = self._greedy_successors(record)
            utilities = record.utilities                # set by _greedy_successors
        pr = _ALL_NEW if record is None else record.new_successor_probability.tolist()
        relaxed = self._relaxation_rows[(state // self._cell_weight) % self._cells]
        # upper and lower as in action_bounds, term by term in the same order of operations
        # (so the same floats): upper = (1 - Pr) U + Pr Q*, lower = (1 - Pr) U + Pr U_L.
        upper_max = max([(1.0 - p) * u + p * r for p, u, r in zip(pr, utilities, relaxed)])
        p = pr[best]
        lower_best = (1.0 - p) * utilities[best] + p * self.lowest_utility
        eps = self._epsilon
        converged = lower_best + eps / 2.0 >= upper_max - eps / 2.0
        return LabelingSummary(best, converged, successors)

    def _unconverged(self, state: int) -> None:
        """Take note that CheckSolved stopped at ``state`` (not converged); the team's widths do (here: nothing)."""

    def converged(self, state: int) -> bool:
        """Converged(s): Definition 1 (i), plus the Bellman-error test with ``labeling = bellman`` or ``bellman_q``."""
        if not self.summary(state).converged:
            return False
        if not self.bellman_labeling:
            return True
        return self.labeling_error(state) <= self.bellman_tolerance

    def labeling_error(self, state: int) -> float:
        """Return the Bellman error the labeling tests: with ``bellman_q`` :meth:`q_bellman_error`."""
        return self.q_bellman_error(state) if self.q_value_labeling else self.bellman_error(state)

    # ----------------------------------------------------------------------------------
    # The empirical model: Bellman error and backups (labeling = bellman)
    # ----------------------------------------------------------------------------------
    def state_value(self, state: int) -> float:
        """V_j(s) = max_a U_j(Pi_hat(s), a), 0 at the terminal state."""
        return 0.0 if state == self._terminal else max(self.utilities(state))

    def model_backups(self, state: int) -> np.ndarray | None:
        """
        B(s, a_j, a_-j) of every joint action observed in ``state`` (NaN elsewhere).

        B = mean reward + gamma * sum_s' n(s, a, s') / n(s, a) V_j(s'), from the learner's
        own counts; None for a state without a record.
        """
        record = self.records.get(state)
        if record is None:
            return None
        backups = np.full(record.q.shape, np.nan)
        for index, value in self._backups(record):     # flat index a_j * K + a_-j
            backups.flat[index] = value
        return backups

    def _backups(self, record: StateRecord) -> list[tuple[int, float]]:
        """
        (a_j * K + a_-j, B) of every observed joint action (n(s, a) > 0) of ``record``.

        K is the number of the others' joint actions (the flat index into the (4, K) tables).
        B = (reward_sums + gamma * expected) / n(s, a), as the array expression, in Python
        floats (the same IEEE results), with ``expected`` of :meth:`_expected_values`.
        """
        gamma = self._discount
        reward_sums, updates = record.reward_sums.item, record.updates.item     # item(flat index)
        return [(i, (reward_sums(i) + gamma * e) / updates(i)) for i, e in self._expected_values(record).items()]

    def _expected_values(self, record: StateRecord) -> dict[int, float]:
        """
        Return sum_s' n(s, a, s') V_j(s') of every observed joint action a of ``record``, by flat index.

        In Python floats, in the order of operations of the array expression
        ``expected[a] += n(s, a, s') V_j(s')`` over the transitions in their order, from 0.0:
        the same IEEE results. The observed joint actions are those met in the transitions
        (``observe`` counts a joint action in ``updates`` and in ``transitions`` together),
        in the order met there. Reused while ``total_updates`` (the counts) and every V_j(s')
        are what they were; do not modify the dict.
        """
        cached = record.expected
        if kept_for(cached, record.total_updates, self._value_of):
            return cached[2]
        values, expected = self._model_expected_values(record)
        # A pure function of the counts and the successors' values: kept with both.
        record.expected = (record.total_updates, values, expected)
        return expected

    def _model_expected_values(self, record: StateRecord) -> tuple[list[tuple[int, float]], dict[int, float]]:
        """Compute :meth:`_expected_values` from scratch: ([(s', V_j(s')) of the non-terminal successors], sums)."""
        terminal, width, value_of = self._terminal, self.num_other_actions, self._value_of
        expected: dict[int, float] = {}        # by flat index a_j * width + a_-j
        values: dict[int, float] = {}          # V_j(s') of each non-terminal successor
        row = 0
        for successors in record.transitions:
            for nxt, others in successors.items():
                if nxt == terminal:
                    v = 0.0
                else:
                    v = values.get(nxt)
                    if v is None:
                        v = values[nxt] = value_of(nxt)
                for other, count in others.items():
                    key = row + other
                    expected[key] = expected.get(key, 0.0) + count * v
            row += width
        return list(values.items()), expected

    def _value_of(self, state: int) -> float:
        """V_j(s) = max of U_j(Pi_hat(s), .) of a non-terminal state, as :meth:`state_value`."""
        record = self.records.get(state)
        if record is None:
            return max(self._unlearned_utilities[(state // self._cell_weight) % self._cells])
        utilities = record.utilities
        if utilities is None:
            utilities = record.utilities = record.q.dot(record.history.distribution()).tolist()
        return max(utilities)

    def bellman_error(self, state: int) -> float:
        """Return LRTDP's residual |V_j(s) - max_a sum Pi_hat B(s, a, .)| on the empirical model."""
        record = self.records.get(state)
        if record is None:
            return 0.0
        # B where observed, Q elsewhere: np.where(np.isnan(model_backups), q, model_backups)
        backed_up = record.q.copy()
        for index, value in self._backups(record):     # flat index a_j * K + a_-j
            backed_up.flat[index] = value
        return abs(self.state_value(state) - max(backed_up.dot(record.history.distribution()).tolist()))

    def q_bellman_error(self, state: int) -> float:
        """
        Return the larger of :meth:`bellman_error` and max |Q_j(s, a) - B(s, a)| over the observed joint actions a.

        The test of ``labeling = bellman_q``: every Q-value the learner has experience of
        agrees with its backup on that experience, so no stale value is left to take over
        the greedy action later.
        """
        record = self.records.get(state)
        if record is None:
            return 0.0
        q = record.q
        backed_up = q.copy()
        flat, value_of = backed_up.reshape(-1), q.item
        error = 0.0
        for index, value in self._backups(record):     # flat index a_j * K + a_-j
            flat[index] = value
            error = max(error, abs(value_of(index) - value))
        return max(error, abs(self.state_value(state) - max(backed_up.dot(record.history.distribution()).tolist())))

    def backup(self, state: int) -> None:
        """Apply LRTDP's update: Q(s, a_j, a_-j) <- B(s, a_j, a_-j) for every observed joint action."""
        record = self.records.get(state)
        if record is None:
            return
        # self._backups(record) set in Q (every V_j(s') is computed before any Q is set)
        expected = self._expected_values(record)
        gamma = self._discount
        reward_sums, updates = record.reward_sums.item, record.updates.item     # item(flat index)
        q = record.q.reshape(-1)                       # a view: q[a_j * K + a_-j] is Q(s, a_j, a_-j)
        for i, e in expected.items():
            q[i] = (reward_sums(i) + gamma * e) / updates(i)
        record.utilities = None
        record.summary = record.greedy_successors = None
        self._reachable.changed_states.add(state)

    def tr_successors(self, state: int) -> tuple[int, ...]:
        """
        Return the s' with Tr(s, BR_j(Pi_hat_-j(s)), s', delta) = 1: ``summary(state).successors``.

        Computed without deciding Converged(s) (the searches over Tr need only this); an
        instance whose ``summary`` is replaced (tests) is followed.
        """
        record = self.records.get(state)
        if "summary" in self.__dict__:
            return self.summary(state).successors
        if record is None:
            return ()
        cached = record.greedy_successors
        return (cached if cached is not None else self._greedy_successors(record))[1]

    def check_solved(self, state: int) -> bool:
        """
        Algorithm 1: depth-first over Tr-successors, stopping at the first unconverged state.

        If every state met is converged, all of them (the closed stack) are labeled solved;
        otherwise, with ``labeling = bellman``, they are backed up (LRTDP).
        """
        solved, terminal = self.solved, self._terminal
        solved_flag = True
        open_stack: list[int] = []
        closed: list[int] = []
        in_search: set[int] = set()
        if not (state in solved or state == terminal):
            open_stack.append(state)
            in_search.add(state)
        while open_stack:
            s = open_stack.pop()
            closed.append(s)
            if not self.converged(s):
                solved_flag = False
                self._unconverged(s)
                break
            for nxt in self.summary(s).successors:
                if not (nxt in solved or nxt == terminal) and nxt not in in_search:
                    open_stack.append(nxt)
                    in_search.add(nxt)
        if solved_flag:
            solved.update(closed)
            trial = self.stats.trials + 1
            for s in closed:
                self.solved_at[s] = trial
        elif self.bellman_labeling:
            for s in reversed(closed):
                self.backup(s)
        return solved_flag

    def end_trial(self, trial: int) -> TrialReport:
        # As in LRTDP: CheckSolved on the trial's states in reverse order of visit, stopping
        # at the first that fails.
        solved, terminal = self.solved, self._terminal
        for state in reversed(self.stats.trial_states):
            if state in solved or state == terminal:
                continue
            if not self.check_solved(state):
                break
        return super().end_trial(trial)

    # ----------------------------------------------------------------------------------
    # The states reachable from s0 through Tr (the next start state is chosen among them)
    # ----------------------------------------------------------------------------------
    def invalidate_reachable(self) -> None:
        """Forget the maintained reachable set (call after changing records or labels by hand)."""
        self._reachable = ReachableStates(self)

    def forget_labels(self) -> int:
        """
        Drop every solved label; labeling decides them again from the current tables.

        A label is a claim about the joint behaviour, made against what the other robots
        did. When another robot's learner restarts from an older checkpoint (or this one
        does), that behaviour changed, so the labels no longer hold. Returns how many were
        dropped.
        """
        dropped = len(self.solved)
        self.solved = set()
        self.solved_at = {}
        self.invalidate_reachable()
        return dropped

    def verification_failed(self, states) -> None:
        """
        Drop the labels of the states a failed verification trial visited; re-solve their values.

        With ``labeling = bellman`` the values of those states are backed up on the
        learner's empirical model until their Bellman error is below
        :data:`RESOLVE_TOLERANCE` (at most :data:`RESOLVE_SWEEPS` sweeps), the other states'
        values held: a loop the team was caught in (two robots waiting for each other) gets
        the value of looping, not the one its slowly averaged Q-values still remember.
        """
        self.forget_labels_of(states)
        if not self.bellman_labeling:
            return
        visited = [s for s in dict.fromkeys(states) if s in self.records]
        for _ in range(RESOLVE_SWEEPS):
            for state in visited:
                self.backup(state)
            if max((self.labeling_error(state) for state in visited), default=0.0) < RESOLVE_TOLERANCE:
                break

    def forget_labels_of(self, states) -> int:
        """Drop the solved labels of ``states`` (a failed verification trial visited them)."""
        dropped = [s for s in set(states) if s in self.solved]
        if dropped:
            self.solved.difference_update(dropped)
            for s in dropped:
                self.solved_at.pop(s, None)
            self.invalidate_reachable()
        return len(dropped)

    def _search_reachable(self) -> tuple[list[int], dict[int, tuple[int, ...]]]:
        """
        Breadth-first search from s0 over Tr under the current greedy policy.

        Returns the states in search order and the expanded ones (unsolved, non-terminal:
        the search does not continue past solved or terminal states) with their successors.
        """
        start = self.game.start_state
        order, seen, expanded = [start], {start}, {}
        solved, terminal = self.solved, self._terminal
        k = 0
        while k < len(order):
            s = order[k]
            k += 1
            if s in solved or s == terminal:
                continue
            successors = expanded[s] = self.tr_successors(s)
            for nxt in successors:
                if nxt not in seen:
                    seen.add(nxt)
                    order.append(nxt)
        return order, expanded

    def reachable_states(self) -> list[int]:
        """
        Joint states reachable from s0 through Tr under the current greedy policy.

        The search does not continue past solved or terminal states (their Tr-successors
        were solved when they were labeled).
        """
        return self._search_reachable()[0]

    def propose_start_state(self) -> tuple[int, int]:
        """Return the least-updated unsolved state reachable from s0 (ties: lowest index), or none."""
        if self.start_state_solved:
            return NO_STATE, 0
        return self._reachable.least_updated()


#: After a failed verification trial, its states are backed up until their Bellman error is
#: below this, in at most this many sweeps (``LabeledAdaptivePlayQLearner.verification_failed``).
RESOLVE_TOLERANCE = 1e-9
RESOLVE_SWEEPS = 500
#: The value check of the verification trials (``verification_value_check``) starts after
#: this many frozen verification trials in a row and fails the run when the mean return is
#: this many standard errors below V_j(s0) - eps / 2.
VALUE_CHECK_MIN_TRIALS = 20
VALUE_CHECK_Z = 2.0

#: Pr_j(Z | s, a_j) of a state without a record: every successor is still new.
_ALL_NEW = [1.0] * NUM_ACTIONS


def _frequent_count(length: int, num_other_actions: int, threshold: float) -> int:
    """Return ``OpponentHistory.frequent_count(threshold)`` of any window of ``length`` entries."""
    history = OpponentHistory(max(1, length), num_other_actions)
    for _ in range(length):
        history.record(0)
    return history.frequent_count(threshold)


def compute_relaxation(game: GridGame, config: LearnerConfig) -> np.ndarray:
    """Q*_j by value iteration (known model) or by Q-learning on MDP_j (unknown model)."""
    return relaxation_of(game, config.robot_index, config)


class TeamAdaptivePlayQLearner(TeamCoordination, AdaptivePlayQLearner):
    """IAPQ (or APQ) with ``coordination = team``: team Q-learning with the convention, no labeling."""


class TeamLabeledLearner(TeamLabeling, TeamCoordination, LabeledAdaptivePlayQLearner):
    """LIAPQ with ``coordination = team``: Definition 1 for every robot's part of the team's choice, alike in all."""


def make_learner(game: GridGame, config: LearnerConfig,
                 relaxation_q: np.ndarray | None = None) -> AdaptivePlayQLearner:
    """Return a learner of the class for ``config.algorithm`` and ``config.coordination``."""
    config.validate(game.num_robots)
    if config.coordination == "team":
        cls = TeamLabeledLearner if config.algorithm == "liapq" else TeamAdaptivePlayQLearner
    else:
        cls = LabeledAdaptivePlayQLearner if config.algorithm == "liapq" else AdaptivePlayQLearner
    return cls(game, config, relaxation_q)
