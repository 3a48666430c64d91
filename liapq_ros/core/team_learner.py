"""
Team coordination (``coordination = team``): every learner learns the team's Q over joint actions.

With ``coordination = adaptive_play`` (the paper) robot j learns Q_j(s, a_j, a_-j) of its
own reward and best-responds to its adaptive-play beliefs about the others. Where the
robots must coordinate (a corridor, a door) that leaves two learners whose beliefs make
them wait for each other: each robot's best response is right against what it believes,
the team never arrives, and the paper's labeling certifies it (docs/coordination.md).

Here every learner learns the same thing from the same observations, and so holds the
same table: the team's Q(s, a) of the mean reward over joint actions, initialized with the
mean of all robots' relaxation values (an upper bound of the team's values, as Q*_j is of
robot j's; APQ starts from zeros), updated with the target r + gamma max_a' Q(s', a'). A convention picks the
joint action: the one with the lowest joint index among the maxima of Q(s, .). Robot j
plays its own part of it (with exploration while it learns): no robot needs to guess what
the others will do, because each one computes the same choice. This is team Q-learning
with a social convention (Boutilier 1996, "Planning, learning and coordination in
multiagent decision processes"); the world publishes every robot's reward, so it stays
decentralized: no learner sees more than before.

LIAPQ's labeling applies Definition 1 to every robot's part of the team's choice, with
the same rule in every learner, so every learner labels the same states after the same
trials. For each robot k (every learner tests all of them):

* Pr_k(Z | s, a_k): the chance that robot k's a_k in s leads to a successor not seen yet
  after it (the paper's estimate, kept for every robot from the joint actions observed);
* U_k(a_k) = max over the others' actions of Q(s, .), Q0_k(a_k) the same of Q0 (the mean of
  the relaxations); upper_k(a_k) = (1 - Pr) U_k + Pr Q0_k, lower_k(a_k) = (1 - Pr) U_k + Pr U_L;
  Converged(s) when lower_k(a*_k) + eps/2 >= upper_k(a_k) - eps/2 for every k and a_k, a* the
  convention's joint action;
* Tr(s, a*, s'): the successors observed after the chosen joint action itself (there is no
  belief about the others left to threshold: ``delta`` is not used), in increasing order;
* the Bellman test and the backups of ``labeling = bellman`` on the team's empirical model.

With ``confidence`` = kappa > 0 (1 by default; 0 is the rule without it) every observed joint
action's value gets a width kappa * sigma / sqrt(n), the standard error of the mean of its n
samples' backups r + gamma V(s'), with sigma = sd(r) + gamma sd(V(s')) (sample standard
deviations; an upper bound of the backups' by the triangle inequality; 0 with fewer than two
samples): Definition 1's upper bounds use min(Q0, Q + width), the chosen action's lower bound
Q - width. Definition 1's bound covers the successors not seen yet; the width covers an
estimate made from an unlucky sample of those that were (docs/coordination.md, the pocket's
miss). Where CheckSolved stops at a state whose test passes without the widths and fails
with them, the team samples the joint action that blocks it once, at its next step there
(when it does not explore); otherwise it acts as without widths.

For every learner to compute the same floats, each computation is the same in every
robot whatever its own index: the initial values sum the robots' relaxation values in
robot order, the model's expected values are exactly rounded sums (``math.fsum``, which
does not depend on the order in which robot j's tables list the successors).

The records keep the paper's learners' layout, (a_j, a_-j) from robot j's point of view
(the table files, the diagnostics and deployment read them as before); the values in them
are the team's, the same in every robot's file.
"""

from __future__ import annotations

import math

import numpy as np

from .adaptive_play import TIE_TOLERANCE
from .draws import draws_for
from .game import NUM_ACTIONS, GridGame
from .records import LabelingSummary, StateRecord, kept_for
from .relaxation import relaxation_of


def _value(sample: tuple[int, float]) -> float:
    return sample[1]


class TeamCoordination:
    """
    The team-Q behaviour, mixed in before ``learner.AdaptivePlayQLearner`` or its labeled subclass.

    Robot j's records hold the team's Q(s, a_j, a_-j); ``choice`` of a state is the flat
    index a_j * K + a_-j of the convention's joint action (the lowest joint index among the
    maxima), ``utilities`` U(a_j) = max over a_-j of Q(s, a_j, a_-j).
    """

    team = True

    def __init__(self, game: GridGame, config, relaxation_q: np.ndarray | None = None):
        super().__init__(game, config, relaxation_q)
        n, width = game.num_robots, self.num_other_actions
        relaxations = [self.relaxation_q if k == self.robot else relaxation_of(game, k, config) for k in range(n)]
        #: Q*_k(s_k, a_k) of every robot k: the team's initial values and upper bound
        self.team_relaxations = [np.asarray(r, dtype=float) for r in relaxations]
        # joint[a_j, a_-j] = the joint action index; robot k's action in it, per robot
        own = np.repeat(np.arange(NUM_ACTIONS)[:, None], width, axis=1)
        others = np.repeat(np.arange(width)[None, :], NUM_ACTIONS, axis=0)
        w = self._robot_weight
        joint = others % w + own * w + (others // w) * w * NUM_ACTIONS
        self._joint_index = joint
        self._robot_actions = [(joint // NUM_ACTIONS ** k) % NUM_ACTIONS for k in range(n)]
        #: flat indices a_j * K + a_-j in increasing joint index: the convention's order
        self._convention_order_array = np.argsort(joint.reshape(-1), kind="stable")
        self._convention_order = self._convention_order_array.tolist()
        #: per flat index, its position in the convention's order (the joint index)
        self._convention_rank = joint.reshape(-1).tolist()
        #: per robot k and action a_k, the flat indices of the joint actions in which k plays a_k
        self._robot_groups = [[np.flatnonzero(actions.reshape(-1) == a).tolist() for a in range(NUM_ACTIONS)]
                              for actions in self._robot_actions]
        #: per flat index, every robot's action in that joint action (robot order)
        self._flat_robot_actions = [tuple(int(actions.flat[f]) for actions in self._robot_actions)
                                    for f in range(joint.size)]
        #: the same as an array (robots, 4, joint actions in which k plays a_k)
        self._robot_group_indices = np.array(self._robot_groups)
        self._unlearned: dict[int, tuple[np.ndarray, list[float], int, float]] = {}
        #: per state, max of Q0 over the others' actions for every robot's every action (robots, 4)
        self._unlearned_highest: dict[int, np.ndarray] = {}
        self._team_size = n
        #: kappa of the confidence widths (``confidence``; LIAPQ's labeling alone reads them, so 0 for the
        #: other algorithms; 0: off, every run as without it)
        self._confidence = config.confidence if self.labeled else 0.0

    # -- the team's values -----------------------------------------------------------------
    def team_relaxation(self, state: int) -> np.ndarray:
        """Q0(s, a_j, a_-j) = mean over robots k of Q*_k(s_k, a_k), summed in robot order."""
        cells = self.game.robot_cells(state)
        total = self.team_relaxations[0][cells[0]][self._robot_actions[0]]
        for k in range(1, self._team_size):
            total = total + self.team_relaxations[k][cells[k]][self._robot_actions[k]]
        return total / self._team_size

    def _unlearned_entry(self, state: int) -> tuple[np.ndarray, list[float], int, float]:
        """Return (initial Q, utilities, choice, max of the utilities) of a state without a record, cached."""
        entry = self._unlearned.get(state)
        if entry is None:
            q0 = (self.team_relaxation(state) if self.initialized
                  else np.zeros((NUM_ACTIONS, self.num_other_actions)))
            q0.flags.writeable = False
            utilities = q0.max(axis=1).tolist()
            entry = self._unlearned[state] = (q0, utilities, self._choose(q0), max(utilities))
        return entry

    def _choose(self, q: np.ndarray) -> int:
        """Apply the convention: return the flat index of the lowest joint action among the maxima of q."""
        ordered = q.take(self._convention_order_array).tolist()     # q by joint index
        threshold = max(ordered) - TIE_TOLERANCE
        for position, value in enumerate(ordered):
            if value >= threshold:
                return self._convention_order[position]
        raise AssertionError("no maximum")     # unreachable: the maximum passes

    def _choice(self, record: StateRecord) -> int:
        """Return the convention's choice in a state with a record (cached with its utilities)."""
        utilities = record.utilities
        cached = record.choice
        if utilities is None or cached is None or cached[0] is not utilities:
            utilities = record.utilities = record.q.max(axis=1).tolist()
            cached = record.choice = (utilities, self._choose(record.q), max(utilities))
        return cached[1]

    def best_value(self, state: int) -> float:
        """max_a Q(s, a) of the team (= max of :meth:`utilities`; the terminal state is not asked)."""
        record = self.records.get(state)
        if record is None:
            return self._unlearned_entry(state)[3]
        cached = record.choice
        if cached is None or cached[0] is not record.utilities:
            self._choice(record)
            cached = record.choice
        return cached[2]

    #: V(s') in the model's expected values (learner._expected_values)
    _value_of = best_value

    def _update_choice(self, record: StateRecord, own: int, others: int, old: float, new: float) -> None:
        """
        Bring a record's cached utilities and choice up to date after Q(s, own, others) went from old to new.

        The same values :meth:`_choice` computes from scratch: a row's maximum is recomputed
        only when its maximum decreased, the convention only when the maxima may hold an
        entry they did not hold before besides this one (the maximum decreased) or lost the
        chosen one.
        """
        utilities, cached = record.utilities, record.choice
        if utilities is None or cached is None or cached[0] is not utilities:
            record.utilities = record.choice = None
            return
        row_max = utilities[own]
        if new >= row_max:
            row_max = new
        elif old >= row_max:            # the row's maximum (or one of them) decreased
            row_max = max(record.q[own].tolist())
        updated = list(utilities)
        updated[own] = row_max
        flat, choice = own * self.num_other_actions + others, cached[1]
        highest, rank = cached[2], self._convention_rank
        updated_highest = max(updated)
        if row_max > highest:          # new is the maximum: the maxima are new and old ones above new - tolerance
            if flat != choice:
                if record.q.item(*divmod(choice, self.num_other_actions)) >= new - TIE_TOLERANCE:
                    if rank[flat] < rank[choice]:
                        choice = flat
                else:
                    choice = self._choose(record.q)
        elif updated_highest != highest:
            choice = self._choose(record.q)
        elif new >= highest - TIE_TOLERANCE:
            if flat != choice and rank[flat] < rank[choice]:
                choice = flat
        elif flat == choice:            # the chosen joint action left the maxima
            choice = self._choose(record.q)
        record.utilities = updated
        record.choice = (updated, choice, updated_highest)

    def initial_q(self, state: int) -> np.ndarray:
        return self._unlearned_entry(state)[0]

    def empty_record(self, q: np.ndarray) -> StateRecord:
        record = StateRecord(q, self._memory, team_size=self._team_size)
        if self._confidence:
            record.reward_moments = (np.zeros(q.shape), np.zeros(q.shape))
        return record

    def _restored(self) -> None:
        """Rebuild what the tables do not save: the successors seen after each robot's action."""
        width = self.num_other_actions
        for record in self.records.values():
            record.robot_successors = [[set() for _ in range(NUM_ACTIONS)] for _ in range(self._team_size)]
            for own, successors in enumerate(record.transitions):
                for nxt, others in successors.items():
                    for other in others:
                        for k, a in enumerate(self._flat_robot_actions[own * width + other]):
                            record.robot_successors[k][a].add(nxt)

    def utilities(self, state: int) -> list[float]:
        """U(a_j) = max over a_-j of the team's Q(s, a_j, a_-j) (do not modify the list)."""
        record = self.records.get(state)
        if record is None:
            return self._unlearned_entry(state)[1]
        self._choice(record)
        return record.utilities

    def conventional_action(self, state: int) -> int:
        """Return the joint action index the convention chooses in ``state``: every learner computes the same."""
        record = self.records.get(state)
        flat = self._unlearned_entry(state)[2] if record is None else self._choice(record)
        return int(self._joint_index.reshape(-1)[flat])

    def greedy_action(self, state: int) -> int:
        """Robot j's part of the convention's joint action."""
        record = self.records.get(state)
        flat = self._unlearned_entry(state)[2] if record is None else self._choice(record)
        return flat // self.num_other_actions

    def reward_of(self, rewards) -> float:
        """Return the team's reward: the mean of the robots' rewards (the reward V*(s0) is of)."""
        return sum(rewards) / len(rewards)

    # -- acting and learning -----------------------------------------------------------------
    def act(self, state: int) -> int:
        """Robot j's part of the convention's joint action, or with ``exploration`` a uniformly random action."""
        draws = self._draws
        if draws.rng is not self.rng:
            draws = self._draws = draws_for(self.rng)
        if draws.random() < self._exploration:
            return draws.integer(NUM_ACTIONS)
        if self._confidence:
            record = self.records.get(state)
            if record is not None and record.sample_next is not None:
                return record.sample_next // self.num_other_actions
        return self.greedy_action(state)

    def confidence_widths(self, record: StateRecord) -> np.ndarray:
        """
        Return kappa * sigma / sqrt(n) of every joint action (flat a_j * K + a_-j; 0 where seen fewer than twice).

        sigma = sd(r) + gamma sd(V(s')) over the n samples of the joint action (sample standard
        deviations, n - 1 in the denominator; V = 0 at the terminal state): at least the standard
        deviation of its backups r + gamma V(s'). sd(r) comes from the rewards' running moments
        (Welford's, in the order of the observations, the same in every learner), sd(V(s')) from
        the counts of its successors and their current values with exactly rounded sums
        (``math.fsum``), whatever the order of robot j's tables; a joint action whose successors
        all have one value has sd(V(s')) = 0 exactly. Kept on the record with the samples' count
        and the V(s') it came from, and reused while those are unchanged (read-only: do not
        modify it).
        """
        best_value = self.best_value
        cached = record.widths
        if kept_for(cached, record.total_updates, best_value):
            return cached[2]
        widths = np.zeros(record.q.size)
        reward_m2 = record.reward_moments[1].reshape(-1)
        updates = record.updates.reshape(-1)
        terminal, width, fsum, sqrt = self._terminal, self.num_other_actions, math.fsum, math.sqrt
        values: dict[int, float] = {}                  # V(s') of every non-terminal successor
        samples: dict[int, list[tuple[int, float]]] = {}   # per joint action: (count, V(s')) of its successors
        for own, successors in enumerate(record.transitions):
            row = own * width
            for nxt, others in successors.items():
                if nxt == terminal:
                    v = 0.0
                else:
                    v = values.get(nxt)
                    if v is None:
                        v = values[nxt] = best_value(nxt)
                for other, count in others.items():
                    key = row + other
                    seen = samples.get(key)
                    if seen is None:
                        samples[key] = [(count, v)]
                    else:
                        seen.append((count, v))
        kappa, gamma = self._confidence, self._discount
        for key, seen in samples.items():
            n = updates.item(key)
            if n < 2:
                continue
            spread = sqrt(reward_m2.item(key) / (n - 1))
            if len(seen) > 1 and min(seen, key=_value)[1] != max(seen, key=_value)[1]:
                mean = fsum([count * v for count, v in seen]) / n
                spread += gamma * sqrt(fsum([count * (v - mean) ** 2 for count, v in seen]) / (n - 1))
            widths[key] = kappa * spread / sqrt(n)
        widths.flags.writeable = False
        record.widths = (record.total_updates, list(values.items()), widths)
        return widths

    def play(self, state: int) -> int:
        """Return a deployed robot's action: its part of the convention's joint action (no draw)."""
        return self.greedy_action(state)

    def observe(self, state: int, joint_action: int, reward: float, next_state: int,
                record_history: bool = True) -> None:
        """
        Learn from (s, a, r, s'), r the team's reward: Q(s, a) <- (1 - alpha) Q + alpha (r + gamma max Q(s', .)).

        Pr_k(Z | s, a_k) is kept for every robot k, the empirical model per joint action;
        H_j(s) is still recorded (diagnostics show it; the team's choice does not read it).
        """
        records = self.records
        record = records.get(state)
        if record is None:
            record = records[state] = self.empty_record(self._unlearned_entry(state)[0])
        own, others = self._splits[joint_action]
        if record_history:
            record.history.record(others)
        if next_state == self._terminal:
            target = reward
        else:
            target = reward + self._discount * self.best_value(next_state)
        q, updates = record.q, record.updates
        n = updates.item(own, others)
        alpha = self._alpha_numerator / (self._alpha_decay + n)
        old = q.item(own, others)
        new = (1.0 - alpha) * old + alpha * target
        q[own, others] = new
        updates[own, others] = n + 1
        record.total_updates += 1
        self._update_choice(record, own, others, old, new)
        reward_sums = record.reward_sums
        reward_sums[own, others] = reward_sums.item(own, others) + reward
        if self._confidence:            # Welford's running mean and sum of squared deviations
            mean, m2 = record.reward_moments
            old_mean = mean.item(own, others)
            deviation = reward - old_mean
            new_mean = old_mean + deviation / (n + 1)
            mean[own, others] = new_mean
            m2[own, others] = m2.item(own, others) + deviation * (reward - new_mean)
        successors = record.transitions[own]
        seen = successors.get(next_state)
        if seen is None:
            successors[next_state] = {others: 1}
            new_successor = True            # s' not seen after this joint action before
        else:
            count = seen.get(others)
            new_successor = count is None
            seen[others] = 1 if new_successor else count + 1
        mu = self._smoothing
        keep = 1.0 - mu
        pr, robot_successors = record.new_successor_probability, record.robot_successors
        flat = own * self.num_other_actions + others
        for k, a in enumerate(self._flat_robot_actions[flat]):
            after = robot_successors[k][a]
            if next_state in after:
                pr[k, a] = keep * pr.item(k, a)
            else:
                after.add(next_state)
                pr[k, a] = keep * pr.item(k, a) + mu
        record.summary = record.sample_next = None
        cached = record.greedy_successors
        if cached is not None:          # kept while the choice and its successors are unchanged
            choice = record.choice
            if (choice is None or choice[0] is not record.utilities or choice[1] != cached[2]
                    or (new_successor and flat == cached[2])):
                record.greedy_successors = None
        self.stats.iterations += 1
        if self.labeled:
            self._reachable.changed_states.add(state)


class TeamLabeling:
    """LIAPQ's labeling for the team, mixed in before :class:`TeamCoordination` (``learner.TeamLabeledLearner``)."""

    def robot_bounds(self, state: int) -> tuple[np.ndarray, np.ndarray]:
        """(upper, lower) of every robot k's every action a_k, shape (robots, 4), robot order."""
        record = self.records.get(state)
        groups = self._robot_group_indices
        highest_q0 = self._unlearned_highest.get(state)
        if highest_q0 is None:
            q0 = self._unlearned_entry(state)[0].reshape(-1)
            highest_q0 = self._unlearned_highest[state] = q0[groups].max(axis=2)
        if record is None:
            return highest_q0.copy(), np.full(highest_q0.shape, self.lowest_utility)    # Pr = 1
        pr = record.new_successor_probability
        q = record.q.reshape(-1)
        known = (1.0 - pr) * q[groups].max(axis=2)
        if not self._confidence:
            return known + pr * highest_q0, known + pr * self.lowest_utility
        # the widths: each joint action's value at most min(Q0, Q + width) in the upper bounds, the
        # chosen one's at least Q - width in the lower bounds (only the chosen actions' are read)
        widths = self.confidence_widths(record)
        optimistic = np.minimum(self._unlearned_entry(state)[0].reshape(-1), q + widths)
        upper = (1.0 - pr) * optimistic[groups].max(axis=2) + pr * highest_q0
        lower = known - (1.0 - pr) * widths.item(self._choice(record)) + pr * self.lowest_utility
        return upper, lower

    def _unconverged(self, state: int) -> None:
        """
        Sample what blocks Definition 1 at ``state`` (CheckSolved stopped there) where a width alone does.

        When the test passes without the widths and fails with them, the joint action with the
        highest optimistic value min(Q0, Q + width) (lowest joint index among equals) among those
        of the first robot k and action a_k whose upper bound fails the test is kept on the
        record: the team plays it at its next step in ``state`` (when it does not explore), and
        any observation there clears it. The width of a joint action the robots rarely play
        together shrinks only with its samples; undirected exploration finds it slowly. Every
        learner computes the same choice (its floats and the convention are the same in all).
        """
        record = self.records.get(state)
        if not self._confidence or record is None:
            return
        upper, lower = self.robot_bounds(state)
        flat = self._choice(record)
        chosen = self._flat_robot_actions[flat]
        eps = self._epsilon
        pr = record.new_successor_probability
        q = record.q.reshape(-1)
        known = (1.0 - pr) * q[self._robot_group_indices].max(axis=2)
        plain_upper = known + pr * self._unlearned_highest[state]       # robot_bounds kept it
        plain_lower = known + pr * self.lowest_utility
        if not all(plain_lower.item(k, a) + eps / 2.0 >= float(plain_upper[k].max()) - eps / 2.0
                   for k, a in enumerate(chosen)):
            return                              # not the widths: Definition 1's bound itself fails
        optimistic = np.minimum(self._unlearned_entry(state)[0].reshape(-1), q + self.confidence_widths(record))
        rank = self._convention_rank
        for k, own in enumerate(chosen):
            threshold = lower.item(k, own) + eps / 2.0
            for a in range(NUM_ACTIONS):
                if threshold < upper.item(k, a) - eps / 2.0:
                    target = min(self._robot_groups[k][a], key=lambda f: (-optimistic.item(f), rank[f]))
                    record.sample_next = None if target == flat else target
                    return

    def action_bounds(self, state: int) -> tuple[np.ndarray, np.ndarray]:
        """Robot j's row of :meth:`robot_bounds`: (upper, lower) of its own actions."""
        upper, lower = self.robot_bounds(state)
        return upper[self.robot], lower[self.robot]

    def summary(self, state: int) -> LabelingSummary:
        record = self.records.get(state)
        if record is None:
            return self._compute_summary(state, None)
        if self._confidence:        # kept while the widths it was computed with still hold
            summary, widths = record.summary, record.widths
            if (summary is None or widths is None or record.summary_widths is not widths
                    or not kept_for(widths, record.total_updates, self.best_value)):
                summary = record.summary = self._compute_summary(state, record)
                record.summary_widths = record.widths
            return summary
        summary = record.summary
        if summary is None:
            summary = record.summary = self._compute_summary(state, record)
        return summary

    def _greedy_successors(self, record: StateRecord) -> tuple[int, tuple[int, ...], int]:
        """(a*_j, the s' observed after the chosen joint action a* itself in increasing order, a*'s index), cached."""
        cached = record.greedy_successors
        if cached is None:
            flat = self._choice(record)
            own, others = divmod(flat, self.num_other_actions)
            successors = tuple(sorted(nxt for nxt, seen in record.transitions[own].items() if others in seen))
            cached = record.greedy_successors = (own, successors, flat)
        return cached

    def _compute_summary(self, state: int, record: StateRecord | None) -> LabelingSummary:
        if record is None:
            flat, successors = self._unlearned_entry(state)[2], ()
        else:
            successors = self._greedy_successors(record)[1]
            flat = self._choice(record)
        upper, lower = self.robot_bounds(state)
        eps = self._epsilon
        chosen = self._flat_robot_actions[flat]
        converged = all(lower.item(k, a) + eps / 2.0 >= float(upper[k].max()) - eps / 2.0
                        for k, a in enumerate(chosen))
        return LabelingSummary(flat // self.num_other_actions, converged, successors)

    def _model_expected_values(self, record: StateRecord) -> tuple[list[tuple[int, float]], dict[int, float]]:
        """
        Return sum_s' n(s, a, s') V(s') per observed joint action (flat index), exactly rounded (``math.fsum``).

        :meth:`_expected_values` (the learner's) keeps them with the counts and the V(s')
        they came from.
        """
        terms: dict[int, float | list[float]] = {}     # one term as a float, more in a list
        values: dict[int, float] = {}                   # V(s') of each non-terminal successor
        terminal, width, fsum, best_value = self._terminal, self.num_other_actions, math.fsum, self.best_value
        for own, successors in enumerate(record.transitions):
            row = own * width
            for nxt, others in successors.items():
                if nxt == terminal:
                    v = 0.0
                else:
                    v = values.get(nxt)
                    if v is None:
                        v = values[nxt] = best_value(nxt)
                for other, count in others.items():
                    key = row + other
                    term = terms.get(key)
                    if term is None:
                        terms[key] = count * v
                    elif term.__class__ is float:
                        terms[key] = [term, count * v]
                    else:
                        term.append(count * v)
        # fsum of one term is that term
        return list(values.items()), {key: term if term.__class__ is float else fsum(term)
                                      for key, term in terms.items()}

    def bellman_error(self, state: int) -> float:
        """|V(s) - max_a B'(s, a)|, B' the backup where a was observed and Q elsewhere."""
        record = self.records.get(state)
        if record is None:
            return 0.0
        backed_up = record.q.copy()
        for index, value in self._backups(record):
            backed_up.flat[index] = value
        return abs(self.state_value(state) - float(backed_up.max()))

    def q_bellman_error(self, state: int) -> float:
        record = self.records.get(state)
        if record is None:
            return 0.0
        q = record.q
        backed_up = q.copy()
        error = 0.0
        for index, value in self._backups(record):
            backed_up.flat[index] = value
            error = max(error, abs(q.item(index) - value))
        return max(error, abs(self.state_value(state) - float(backed_up.max())))
