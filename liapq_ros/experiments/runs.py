"""
One learning run of the reproduction: its specification, its execution, its files.

A :class:`RunSpec` is everything that defines a run (game, algorithm, parameters, seed,
budget, checkpoint schedule). :func:`execute_run` runs it through the in-process
:class:`~liapq_ros.core.engine.Engine` (in a worker process), evaluates V^pi(s0) at
log-spaced checkpoints, writes the per-run trial CSV and returns a small, picklable
:class:`RunOutcome`.

Seeds: run seed k means ``world_seed = k`` and ``LearnerConfig.seed = k`` for every
learner (each learner draws its own stream from it), as ``liapq train --set seed=k``.
"""

from __future__ import annotations

import csv
import gzip
import io
import math
import resource
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from ..core.engine import DEFAULT_DEPLOYMENT_EPISODES, DEFAULT_VERIFICATION_TRIALS, Engine, RunConfig
from ..core.evaluation import MAX_MODEL_ENTRIES, TeamOptimum, solve_team_optimum
from ..core.game import GridGame
from ..core.learner import LearnerConfig
from ..core.evaluation import PolicyEvaluation
from ..core.referee import HALT_SOLVED, Budget, RunSummary, TrialRecord
from .evaluate import FastPolicyEvaluator
from .independent import IndependentQLearner

#: Algorithms of the reproduction: the core's three, and the independent learners.
ALGORITHM_LABELS = {
    "liapq": "LIAPQ", "iapq": "IAPQ", "apq": "APQ",
    "iql": "IQL",
}
LABELED = ("liapq",)

#: Rows of a trial CSV kept in full at the start of a run; later rows are thinned.
FULL_ROWS = 1000
#: Target number of rows of a thinned trial CSV.
TARGET_ROWS = 3000

CSV_FIELDS = TrialRecord.CSV_FIELDS + ("window_trials", "window_mean_length")


@dataclass(frozen=True)
class RunSpec:
    """A run, as data (hashable, picklable, JSON-able)."""

    key: str                         # unique, file-safe: "<group>/<setting>/seed<NN>"
    group: str                       # figures | apq | iql | sweep | scale
    setting: str                     # what the seeds of one curve share
    algorithm: str                   # liapq | iapq | apq | iql
    seed: int
    width: int = 8
    height: int = 8
    starts: tuple[tuple[int, int], ...] = ((0, 0), (7, 0))
    goals: tuple[tuple[int, int], ...] = ((7, 4), (0, 4))
    obstacles: tuple[tuple[int, int], ...] = ()
    success_probability: float = 0.99
    step_reward: float = -0.04
    collision_reward: float = -0.3
    discount: float = 0.9
    epsilon: float = 0.1
    delta: float = 0.15
    smoothing: float = 0.1
    learning_rate: float = 0.5
    learning_rate_decay: float = 2.0
    exploration: float = 0.1
    memory: int = 10
    sample_size: int = 5
    max_trial_steps: int = 500
    max_trials: int = 0
    max_iterations: int = 0
    max_wall_time: float = 0.0
    checkpoints_per_decade: int = 12  # log-spaced V^pi(s0) checkpoints (0: final evaluation only)
    first_checkpoint: int = 10
    labeling: str = LearnerConfig.labeling    # LIAPQ's Converged(s): bellman | bellman_q | paper
    coordination: str = LearnerConfig.coordination   # team | adaptive_play
    verification_trials: int = DEFAULT_VERIFICATION_TRIALS   # 0: the paper's halt
    verification_value_check: bool = LearnerConfig.verification_value_check   # the learners' value check
    confidence: float = LearnerConfig.confidence     # kappa of the team's confidence widths (0: off)
    deployment_episodes: int = DEFAULT_DEPLOYMENT_EPISODES
    team_picture: bool = False        # draw the learned team (figures/teams/<key>.png beside data/)

    def __post_init__(self):
        if self.algorithm != "liapq" or self.coordination != "team":
            # read by LIAPQ's team labeling alone: the other runs are those of before the widths
            object.__setattr__(self, "confidence", 0.0)

    def __setstate__(self, state: dict) -> None:
        # a spec pickled (the reproduction's cache) before ``confidence`` existed had no widths,
        # whatever its default is today
        self.__dict__.update({"confidence": 0.0, **state})

    def game(self) -> GridGame:
        return GridGame(self.width, self.height, self.starts, self.goals, obstacles=frozenset(self.obstacles),
                        success_probability=self.success_probability, step_reward=self.step_reward,
                        collision_reward=self.collision_reward, discount=self.discount)

    def learner_configs(self, num_robots: int) -> tuple[LearnerConfig, ...]:
        core_algorithm = {"iql": "iapq"}.get(self.algorithm, self.algorithm)
        return tuple(LearnerConfig(
            robot_index=j, algorithm=core_algorithm, epsilon=self.epsilon, delta=self.delta,
            smoothing=self.smoothing, learning_rate=self.learning_rate,
            learning_rate_decay=self.learning_rate_decay, exploration=self.exploration,
            memory=self.memory, sample_size=self.sample_size, seed=self.seed, labeling=self.labeling,
            verification_value_check=self.verification_value_check, coordination=self.coordination,
            confidence=self.confidence)
            for j in range(num_robots))

    def run_config(self) -> RunConfig:
        game = self.game()
        return RunConfig(game=game, learners=self.learner_configs(game.num_robots), world_seed=self.seed,
                         max_trial_steps=self.max_trial_steps,
                         budget=Budget(max_trials=self.max_trials, max_iterations=self.max_iterations,
                                       max_wall_time=self.max_wall_time),
                         algorithm=self.algorithm, verification_trials=self.verification_trials,
                         deployment_episodes=self.deployment_episodes)

    @property
    def num_robots(self) -> int:
        return len(self.starts)

    @property
    def joint_states(self) -> int:
        return (self.width * self.height) ** self.num_robots

    def to_dict(self) -> dict:
        """
        Return the fields.

        ``verification_value_check`` only when set, ``confidence`` only when not 0: the digests
        of the runs made before them stay what they were.
        """
        fields = asdict(self)
        if not fields["verification_value_check"]:
            del fields["verification_value_check"]
        if not fields["confidence"]:
            del fields["confidence"]
        return fields


@dataclass
class Checkpoint:
    trial: int
    iterations: int
    v_pi: float
    expected_steps: float
    reach_probability: float
    reachable_states: int
    known_states: int
    solved_states: tuple[int, ...]


@dataclass
class RunOutcome:
    """What a worker sends back: the summary, the checkpoints and a thinned trial series."""

    spec: RunSpec
    halt_reason: str
    halted: bool
    trials: int
    iterations: int
    v_star: float | None
    expected_steps_star: float | None
    v_pi: float
    expected_steps_pi: float
    reach_probability_pi: float
    wall_s: float                    # the engine's own wall time (learning + checkpoints)
    eval_s: float                    # of which spent in checkpoint evaluations
    known_states: list[int]
    solved_states: list[int]
    table_entries: int               # Q-values held, summed over the learners
    table_bytes: int                 # bytes of the Q and count arrays, summed over the learners
    peak_rss_mb: float               # the worker process's peak resident memory
    checkpoints: list[Checkpoint] = field(default_factory=list)
    verification_trials: int = 0
    verification_failures: int = 0
    verification_steps: int = 0
    deployment: dict | None = None      # DeploymentReport.to_json_dict(), None if not measured
    picture_path: str = ""              # the team picture (RunSpec.team_picture), if drawn
    # The thinned per-trial series (the rows of the CSV), as arrays:
    rows_trial: np.ndarray | None = None
    rows_iterations: np.ndarray | None = None
    rows_window_trials: np.ndarray | None = None
    rows_window_mean_length: np.ndarray | None = None
    csv_path: str = ""
    error: str = ""

    @property
    def hit_cap(self) -> bool:
        return not self.halted and self.spec.algorithm in LABELED


def checkpoint_schedule(first: int, per_decade: int, last: int) -> list[int]:
    """Log-spaced trial numbers first, ..., <= last (about per_decade per factor of 10)."""
    if per_decade <= 0 or last < first:
        return []
    out, k = [], 0
    while True:
        t = int(round(first * 10 ** (k / per_decade)))
        k += 1
        if t > last:
            return out
        if not out or t > out[-1]:
            out.append(t)


_OPTIMA: dict[tuple, TeamOptimum | None] = {}

#: V* is computed by exact value iteration up to this many joint-model entries (the 8 x 8
#: paper game has 262,144; a 6 x 6 grid with three robots 23.9 million, too slow here).
OPTIMUM_MODEL_ENTRIES = min(MAX_MODEL_ENTRIES, 10_000_000)


def team_optimum(game: GridGame) -> TeamOptimum | None:
    """V* by exact value iteration (cached per process), None when the model is too large."""
    key = (game.width, game.height, game.starts, game.goals, tuple(sorted(game.obstacles)),
           game.success_probability, game.step_reward, game.collision_reward, game.discount)
    if key not in _OPTIMA:
        entries = game.num_joint_states * game.num_joint_actions * 2 ** game.num_robots
        _OPTIMA[key] = solve_team_optimum(game) if entries <= OPTIMUM_MODEL_ENTRIES else None
    return _OPTIMA[key]


def thin_rows(records: Sequence[TrialRecord], keep_extra: set[int]) -> list[int]:
    """
    Return the indices of the trial rows kept in the CSV.

    The first FULL_ROWS, then a regular stride so that about TARGET_ROWS remain, plus
    checkpoint trials and the last trial.
    """
    n = len(records)
    if n <= FULL_ROWS + TARGET_ROWS:
        return list(range(n))
    stride = max(1, math.ceil((n - FULL_ROWS) / TARGET_ROWS))
    keep = set(range(FULL_ROWS))
    keep.update(range(FULL_ROWS - 1 + stride, n, stride))
    keep.update(i for i in range(n) if records[i].trial in keep_extra)
    keep.add(n - 1)
    return sorted(keep)


def trial_csv_text(records: Sequence[TrialRecord], kept: Sequence[int]) -> tuple[str, dict]:
    """
    Return the per-trial CSV (the core's columns plus the window mean length), and its arrays.

    ``window_trials`` and ``window_mean_length`` describe the trials since the previous
    kept row (this one included), so averages over any range of rows are exact.
    """
    lengths = np.fromiter((r.length for r in records), dtype=np.int64, count=len(records))
    cumulative = np.concatenate([[0], np.cumsum(lengths)])
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_FIELDS)
    previous = -1
    window_trials, window_mean = [], []
    for i in kept:
        count = i - previous
        mean = (cumulative[i + 1] - cumulative[previous + 1]) / count
        writer.writerow(records[i].csv_row() + [str(count), f"{mean:.4f}"])
        window_trials.append(count)
        window_mean.append(mean)
        previous = i
    arrays = {
        "rows_trial": np.array([records[i].trial for i in kept], dtype=np.int64),
        "rows_iterations": np.array([records[i].iterations for i in kept], dtype=np.int64),
        "rows_window_trials": np.array(window_trials, dtype=np.int64),
        "rows_window_mean_length": np.array(window_mean, dtype=np.float64),
    }
    return buffer.getvalue(), arrays


def write_gzip_text(path: Path, text: str) -> None:
    """Write gzip'd text atomically, with a fixed mtime so reruns give identical bytes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as raw:
        with gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0, compresslevel=9) as handle:
            handle.write(text.encode())
        raw.flush()
    tmp.replace(path)


def _table_size(learners) -> tuple[int, int]:
    entries, nbytes = 0, 0
    for learner in learners:
        for record in learner.records.values():
            entries += record.q.size
            nbytes += record.q.nbytes + record.updates.nbytes
    return entries, nbytes


def execute_run(spec: RunSpec, data_dir: str | None) -> RunOutcome:
    """Run ``spec`` to its halt or budget; write its trial CSV under ``data_dir``."""
    config = spec.run_config()
    game = config.game
    engine = Engine(config)
    if spec.algorithm == "iql":
        engine.learners = [IndependentQLearner(game, c, learner.relaxation_q)
                           for c, learner in zip(config.learners, engine.learners)]
    learners = engine.learners
    last = spec.max_trials if spec.max_trials else 10 ** 9
    schedule = checkpoint_schedule(spec.first_checkpoint, spec.checkpoints_per_decade, last)
    evaluator = FastPolicyEvaluator(game) if schedule else None
    checkpoints: list[Checkpoint] = []
    state = {"next": 0, "eval_s": 0.0}

    def progress(referee, reports) -> None:
        n = len(referee.records)
        k = state["next"]
        if k >= len(schedule) or n < schedule[k]:
            return
        while k < len(schedule) and schedule[k] <= n:
            k += 1
        state["next"] = k
        t0 = time.monotonic()
        evaluation = evaluator.evaluate(learners, referee)
        state["eval_s"] += time.monotonic() - t0
        referee.record_evaluation(evaluation)
        checkpoints.append(Checkpoint(n, referee.iterations, evaluation.start_value, evaluation.expected_steps,
                                      evaluation.reach_probability, evaluation.reachable_states,
                                      max(r.known_states for r in reports),
                                      tuple(r.solved_states for r in reports)))

    optimum = team_optimum(game)
    summary, final_evaluation = drive(engine, progress,
                                      lambda: _final_evaluation(evaluator, game, learners, engine.referee), optimum)
    records = engine.referee.records
    # The final evaluation closes the checkpoint series.
    final = Checkpoint(summary.trials, summary.iterations, summary.v_pi_start, summary.expected_steps_pi,
                       summary.reach_probability_pi, final_evaluation.reachable_states,
                       max(summary.known_states), tuple(summary.solved_states))
    if checkpoints and checkpoints[-1].trial == final.trial:
        checkpoints[-1] = final
    else:
        checkpoints.append(final)
    kept = thin_rows(records, {c.trial for c in checkpoints})
    text, arrays = trial_csv_text(records, kept)
    csv_path = ""
    if data_dir is not None:
        path = Path(data_dir) / f"{spec.key}.trials.csv.gz"
        write_gzip_text(path, text)
        csv_path = str(path)
    picture_path = ""
    if spec.team_picture and data_dir is not None:
        picture_path = str(draw_team(spec, game, learners, summary, Path(data_dir).parent / "figures" / "teams"))
    entries, nbytes = _table_size(learners)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rss_mb = rss / (1024.0 * 1024.0) if sys.platform == "darwin" else rss / 1024.0
    return RunOutcome(
        spec=spec, halt_reason=summary.halt_reason, halted=summary.halt_reason == HALT_SOLVED,
        trials=summary.trials, iterations=summary.iterations, v_star=summary.v_star_start,
        expected_steps_star=summary.expected_steps_star, v_pi=summary.v_pi_start,
        expected_steps_pi=summary.expected_steps_pi, reach_probability_pi=summary.reach_probability_pi,
        wall_s=summary.wall_s, eval_s=state["eval_s"], known_states=list(summary.known_states),
        solved_states=list(summary.solved_states), table_entries=entries, table_bytes=nbytes,
        peak_rss_mb=rss_mb, checkpoints=checkpoints, csv_path=csv_path,
        verification_trials=summary.verification_trials, verification_failures=summary.verification_failures,
        verification_steps=summary.verification_steps, deployment=summary.deployment, picture_path=picture_path,
        **arrays)


def team_picture_name(spec: RunSpec) -> str:
    """Return the file name of a run's team picture."""
    return spec.key.replace("/", "_") + ".png"


def draw_team(spec: RunSpec, game: GridGame, learners, summary: RunSummary, directory: Path) -> Path:
    """Draw the learned team's most likely path from s0 (``liapq_ros.picture``)."""
    from ..core.diagnostics import most_likely_path
    from ..picture import team_picture

    directory.mkdir(parents=True, exist_ok=True)
    deployment = summary.deployment or {}
    rule = "the paper's rule" if spec.labeling == "paper" and not spec.verification_trials else "the default rule"
    title = (f"{spec.setting.split('/')[0]}, LIAPQ eps = {spec.epsilon:g}, {rule}, seed {spec.seed}: "
             f"V^pi(s0) {summary.v_pi_start:.4f} (V* {summary.v_star_start:.4f}), P(reach) "
             f"{summary.reach_probability_pi:.3f}, deployed {deployment.get('success_rate', float('nan')):.3f}")
    return team_picture(game, most_likely_path(game, learners), directory / team_picture_name(spec), title)


def _final_evaluation(evaluator, game, learners, referee):
    evaluator = evaluator if evaluator is not None else FastPolicyEvaluator(game)
    return evaluator.evaluate(learners, referee)


def drive(engine: Engine, progress, evaluate, optimum: TeamOptimum | None) -> tuple[RunSummary, PolicyEvaluation]:
    """
    Run :meth:`Engine.run`'s loop without its final evaluation by the core's evaluator.

    The same loop over the engine's trials and the referee's decisions; the final V^pi(s0)
    comes from ``evaluate()`` (the fast evaluator, same definition, same values), which
    computes greedy actions only in the states the policy reaches instead of building
    every learner's whole policy table. ``wall_s`` is the time of the loop, checkpoints
    included.
    """
    referee = engine.referee
    start = time.monotonic()
    decision = referee.first_trial()
    halt_reason, reports = None, []
    while halt_reason is None:
        reports = engine.run_trial(decision)
        decision = referee.decide(reports, time.monotonic() - start)
        halt_reason = decision.halt_reason
        progress(referee, reports)
    wall_s = time.monotonic() - start
    evaluation = evaluate()
    referee.record_evaluation(evaluation)
    summary = referee.summary(engine.config.world_seed, halt_reason, evaluation, optimum, wall_s, reports)
    if engine.config.deployment_episodes:
        summary.deployment = engine.deploy(engine.config.deployment_episodes).to_json_dict()
    return summary, evaluation


def run_worker(spec: RunSpec, data_dir: str | None) -> RunOutcome:
    """:func:`execute_run` for a process pool: an exception becomes ``RunOutcome.error``."""
    try:
        return execute_run(spec, data_dir)
    except Exception as exc:  # noqa: BLE001 - reported per run, the others go on
        import traceback

        return failed_outcome(spec, f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}")


def failed_outcome(spec: RunSpec, error: str) -> RunOutcome:
    """Return the outcome of a run that did not finish: ``error`` says why (its first line is shown)."""
    nan = float("nan")
    return RunOutcome(spec=spec, halt_reason="error", halted=False, trials=0, iterations=0, v_star=None,
                      expected_steps_star=None, v_pi=nan, expected_steps_pi=nan, reach_probability_pi=nan,
                      wall_s=0.0, eval_s=0.0, known_states=[], solved_states=[], table_entries=0,
                      table_bytes=0, peak_rss_mb=0.0, error=error)


def with_seed(spec: RunSpec, seed: int) -> RunSpec:
    return replace(spec, seed=seed, key=f"{spec.group}/{spec.setting}/seed{seed:02d}")
