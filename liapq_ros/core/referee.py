"""
The coordinator's logic: the stopping criterion, budgets, the next start state, records.

Stopping (SPEC section 4, Definition 3, and what we add): when every learner reports s0
solved, the paper halts. With ``verification_trials = N > 0`` (the default) the referee
first tests the team: it runs verification trials from s0, first N // 2 with the team as
deployed (``protocol.TrialKind.VERIFY_PLAY``), then the rest with the team frozen
(``VERIFY``, the greedy joint policy the exact evaluation measures), and halts after N of
them in a row reached the terminal state. A verification trial that fails makes its
learners learn from it and drop the labels of the states it visited, so s0 is no longer
solved and learning trials go on; the count starts again at the next Definition 3.
``verification_trials = 0`` is the paper's halt.

Rule for the next trial's start state (SPEC section 4), the same in both modes:

* IAPQ and APQ: every trial starts in s0.
* LIAPQ: each learner that has not solved s0 proposes its least-updated unsolved joint
  state among those reachable from s0 through Tr under its greedy policy (ties: lowest
  state index). The referee takes the proposal with the fewest updates; ties go to the
  lowest robot index. Without any proposal the trial starts in s0.
"""

from __future__ import annotations

from .errors import ParameterError

import math
from dataclasses import asdict, dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from .evaluation import PolicyEvaluation, TeamOptimum, evaluate_joint_policy
from .game import GridGame
from .protocol import NO_STATE, TrialKind, TrialReport
from .relaxation import solve_relaxation

HALT_SOLVED = "all_start_states_solved"
HALT_MAX_TRIALS = "max_trials"
HALT_MAX_ITERATIONS = "max_iterations"
HALT_MAX_WALL_TIME = "max_wall_time"
HALT_INTERRUPTED = "interrupted"
#: Mode play: the deployment episodes were played (nothing was learned).
HALT_PLAYED = "episodes_played"
#: Over ROS: a peer (the world or a learner) was missing for the coordinator's ``peer_timeout``.
HALT_PEER_LOST = "peer_lost"


@dataclass(frozen=True)
class Budget:
    """Limits on a run; 0 means no limit. IAPQ has no stopping rule, so give it one."""

    max_trials: int = 0
    max_iterations: int = 0
    max_wall_time: float = 0.0
    evaluation_interval: int = 0     # evaluate V^pi(s0) every this many trials (0: at the end only)

    def __post_init__(self):
        for name in ("max_trials", "max_iterations", "evaluation_interval"):
            if getattr(self, name) < 0:
                raise ParameterError(name, f"must be an integer >= 0 (0 = no limit), got {getattr(self, name)}")
        if self.max_wall_time < 0:
            raise ParameterError("max_wall_time", f"must be >= 0 seconds (0 = no limit), got {self.max_wall_time}")


@dataclass
class TrialRecord:
    """One row of the per-trial CSV."""

    trial: int
    start_state: int
    length: int
    iterations: int
    solved_states: tuple[int, ...]
    start_state_solved: tuple[bool, ...]
    v_pi_start: float = math.nan
    kind: str = "learn"             # learn | verify (TrialKind, lower case)

    CSV_FIELDS = ("trial", "start_state", "length", "iterations", "solved_states", "start_state_solved",
                  "v_pi_start", "kind")

    def csv_row(self) -> list[str]:
        return [str(self.trial), str(self.start_state), str(self.length), str(self.iterations),
                " ".join(map(str, self.solved_states)),
                " ".join("1" if s else "0" for s in self.start_state_solved),
                "" if math.isnan(self.v_pi_start) else repr(self.v_pi_start), self.kind]


@dataclass(frozen=True, init=False)
class TrialDecision:
    """What comes after a trial: a halt, or the next trial's number, start state and kind."""

    halt_reason: str | None
    next_trial: int
    start_state: int
    kind: int = TrialKind.LEARN

    def __init__(self, halt_reason: str | None, next_trial: int, start_state: int, kind: int = TrialKind.LEARN):
        # One per trial: filled directly, as the protocol messages are (protocol.py).
        fields = self.__dict__
        fields["halt_reason"] = halt_reason
        fields["next_trial"] = next_trial
        fields["start_state"] = start_state
        fields["kind"] = kind


@dataclass
class RunSummary:
    """What a run reports (``liapq train --json`` and the coordinator's summary file)."""

    algorithm: str
    seed: int
    halted: bool
    halt_reason: str
    trials: int
    iterations: int
    v_star_start: float | None
    v_pi_start: float
    expected_steps_star: float | None
    expected_steps_pi: float
    reach_probability_pi: float
    wall_s: float
    num_robots: int
    known_states: list[int] = field(default_factory=list)
    solved_states: list[int] = field(default_factory=list)
    #: Robots whose final policy never reached the evaluation (ROS graph only: the
    #: coordinator waited 30 s). Non-empty means v_pi_start and the other ``_pi`` values
    #: are of an incomplete joint policy (those robots' last policy received, or none).
    final_policies_missing: list[int] = field(default_factory=list)
    #: The stopping rule's verification (module doc): how many trials in a row it asked
    #: for, how many it ran, how many failed, and the joint steps of the ones that passed
    #: (a failed one is learned from: its steps are learning iterations). The joint steps
    #: a run took are ``iterations + verification_steps``, the sum of trials.csv's lengths.
    verification_required: int = 0
    verification_trials: int = 0
    verification_failures: int = 0
    verification_steps: int = 0
    #: Deployment of the learned team (SPEC section 6), None when not measured.
    deployment: dict | None = None

    def to_json_dict(self) -> dict:
        out = asdict(self)
        for key, value in out.items():
            if isinstance(value, float) and not math.isfinite(value):
                out[key] = None if math.isnan(value) else ("inf" if value > 0 else "-inf")
        return out


def _robot(report: TrialReport) -> int:
    return report.robot


#: TrialRecord.kind of each trial kind.
_KIND_NAMES = {kind: kind.name.lower() for kind in TrialKind}


def choose_start_state(reports: Sequence[TrialReport], start_state: int) -> int:
    """Return the next trial's start state from the learners' reports (rule in the module doc)."""
    best, best_key = start_state, None
    for report in reports:
        if report.proposal == NO_STATE:
            continue
        key = (report.proposal_updates, report.robot)
        if best_key is None or key < best_key:
            best, best_key = report.proposal, key
    return best


class TrialReferee:
    """
    Collects each trial's reports, halts by Definition 3 or a budget, records the run.

    ``records`` holds every trial's :class:`TrialRecord`, unless a ``record_sink`` is
    given: then it holds only the latest (a checkpoint evaluation may still set its
    ``v_pi_start``), each earlier one goes to the sink, and :meth:`flush_records` hands
    over the last at the end. That keeps a long ROS run's memory flat.
    ``trials_recorded`` counts them either way.
    """

    def __init__(self, game: GridGame, algorithm: str, budget: Budget,
                 record_sink: Callable[[TrialRecord], None] | None = None, verification_trials: int = 0):
        if verification_trials < 0:
            raise ParameterError("verification_trials", f"must be an integer >= 0 (0: the paper's halt), "
                                                        f"got {verification_trials}")
        self.game = game
        self.algorithm = algorithm
        self.budget = budget
        self.verification_required = verification_trials
        self.verifying = False             # the trials in progress are verification trials
        self.commanded_kind = TrialKind.LEARN   # the kind of the trial last decided
        self.verified_in_a_row = 0
        self.verification_trials = 0
        self.verification_failures = 0
        self.verification_steps = 0
        self.records: list[TrialRecord] = []
        self.trials_recorded = 0
        self.record_sink = record_sink
        self.next_start = game.start_state
        self.iterations = 0
        self._fallback: list[np.ndarray] | None = None

    def first_trial(self) -> TrialDecision:
        return TrialDecision(None, 1, self.game.start_state)

    def decide(self, reports: Sequence[TrialReport], elapsed: float) -> TrialDecision:
        """Record trial ``reports[0].trial`` and decide what comes next."""
        reports = sorted(reports, key=_robot)
        trial = reports[0].trial
        if len(reports) != self.game.num_robots or [r.trial for r in reports].count(trial) != len(reports):
            raise ValueError(f"need one report per robot for trial {trial}, got {reports}")
        verification = self.verifying
        self.iterations = max([r.iterations for r in reports])
        if self.record_sink is not None:
            self.flush_records()
        start_state_solved = tuple([r.start_state_solved for r in reports])
        self.records.append(TrialRecord(
            trial, self.next_start, max([r.steps for r in reports]), self.iterations,
            tuple([r.solved_states for r in reports]), start_state_solved, math.nan,
            _KIND_NAMES[self.commanded_kind]))
        self.trials_recorded += 1
        all_solved = all(start_state_solved)
        if verification:
            self.verification_trials += 1
            if all_solved:      # the team reached the terminal state
                self.verified_in_a_row += 1
                self.verification_steps += max(r.steps for r in reports)
            else:
                self.verification_failures += 1
                self.verified_in_a_row = 0
                self.verifying = False
        halt = self.halt_reason(reports, trial, elapsed)
        if halt is None and all_solved and self.verification_required and not self.verifying:
            self.verifying, self.verified_in_a_row = True, 0
        if self.verifying and halt is None:
            self.next_start = self.game.start_state
            self.commanded_kind = self.next_verification_kind()
        else:
            # Unlabeled learners propose nothing, so their trials all start in s0.
            self.next_start = choose_start_state(reports, self.game.start_state)
            self.commanded_kind = TrialKind.LEARN
        return TrialDecision(halt, trial + 1, self.next_start, self.commanded_kind)

    def next_verification_kind(self) -> TrialKind:
        """
        Return the next verification trial's kind: deployed for the first N // 2 in a row, then frozen.

        The deployed trials change the learners' histories, the frozen ones change nothing,
        so every frozen trial of a passing series tests the one greedy joint policy the halt
        leaves (the one the exact evaluation measures and the tables hold).
        """
        deployed = self.verification_required // 2
        return TrialKind.VERIFY_PLAY if self.verified_in_a_row < deployed else TrialKind.VERIFY

    def halt_reason(self, reports: Sequence[TrialReport], trial: int, elapsed: float) -> str | None:
        budget = self.budget
        if all([r.start_state_solved for r in reports]) and self.verified_in_a_row >= self.verification_required:
            return HALT_SOLVED
        if budget.max_trials and trial >= budget.max_trials:
            return HALT_MAX_TRIALS
        if budget.max_iterations and self.iterations >= budget.max_iterations:
            return HALT_MAX_ITERATIONS
        if budget.max_wall_time and elapsed >= budget.max_wall_time:
            return HALT_MAX_WALL_TIME
        return None

    def wants_evaluation(self, trial: int) -> bool:
        interval = self.budget.evaluation_interval
        return bool(interval) and trial % interval == 0

    # ----------------------------------------------------------------------------------
    # Evaluation of the learned joint policy
    # ----------------------------------------------------------------------------------
    def relaxation_greedy(self) -> list[np.ndarray]:
        if self._fallback is None:
            self._fallback = [np.argmax(solve_relaxation(self.game, j), axis=1)
                              for j in range(self.game.num_robots)]
        return self._fallback

    def evaluate(self, policy_tables: Sequence[Mapping[int, int]]) -> PolicyEvaluation:
        """
        Exact V^pi(s0) of the joint policy of the learners' greedy tables (SPEC section 5).

        In a state a learner never learned in, it plays its relaxation's greedy action.
        """
        game = self.game
        fallback = self.relaxation_greedy()

        def joint_policy(state: int) -> int:
            cells = game.robot_cells(state)
            return game.encode_action([table.get(state, int(fallback[j][cells[j]]))
                                       for j, table in enumerate(policy_tables)])

        return evaluate_joint_policy(game, joint_policy)

    def flush_records(self) -> None:
        """Hand the records kept so far to the ``record_sink`` (none: keep them)."""
        if self.record_sink is not None:
            for record in self.records:
                self.record_sink(record)
            self.records.clear()

    def record_evaluation(self, evaluation: PolicyEvaluation) -> None:
        if self.records:
            self.records[-1].v_pi_start = evaluation.start_value

    def summary(self, seed: int, halt_reason: str, evaluation: PolicyEvaluation,
                optimum: TeamOptimum | None, wall_s: float, reports: Sequence[TrialReport],
                final_policies_missing: Sequence[int] = ()) -> RunSummary:
        return RunSummary(
            algorithm=self.algorithm, seed=seed, halted=halt_reason == HALT_SOLVED, halt_reason=halt_reason,
            trials=self.trials_recorded, iterations=self.iterations,
            v_star_start=None if optimum is None else optimum.start_value,
            v_pi_start=evaluation.start_value,
            expected_steps_star=None if optimum is None else optimum.expected_steps,
            expected_steps_pi=evaluation.expected_steps, reach_probability_pi=evaluation.reach_probability,
            wall_s=wall_s, num_robots=self.game.num_robots,
            known_states=[r.known_states for r in sorted(reports, key=lambda r: r.robot)],
            solved_states=[r.solved_states for r in sorted(reports, key=lambda r: r.robot)],
            final_policies_missing=sorted(final_policies_missing),
            verification_required=self.verification_required, verification_trials=self.verification_trials,
            verification_failures=self.verification_failures, verification_steps=self.verification_steps)
