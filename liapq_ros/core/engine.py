"""
The in-process engine: the world, n learners and the referee in one Python process.

It runs exactly the lock-step protocol of the ROS graph (``protocol.py``), with the same
objects, so the same seeds give the same learning run in both modes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Sequence

from .deployment import DeploymentReport, deploy_team
from .evaluation import MAX_MODEL_ENTRIES, PolicyEvaluation, TeamOptimum, solve_team_optimum
from .game import GridGame
from .learner import AdaptivePlayQLearner, LearnerConfig, make_learner
from .protocol import TrialReport
from .referee import HALT_INTERRUPTED, Budget, RunSummary, TrialDecision, TrialReferee
from .schema import SPECS
from .world import WorldSimulation

#: Verification trials the stopping rule asks for by default (``referee`` module doc).
DEFAULT_VERIFICATION_TRIALS = SPECS["verification_trials"].default
#: Deployment episodes after training, by default (``deployment`` module doc).
DEFAULT_DEPLOYMENT_EPISODES = SPECS["deployment_episodes"].default


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines a run: the game, the world, every learner, the budget."""

    game: GridGame
    learners: tuple[LearnerConfig, ...]
    world_seed: int = 0
    max_trial_steps: int = 500
    budget: Budget = Budget()
    algorithm: str = ""          # the coordinator's; "" means the learners' (robot 0's)
    verification_trials: int = DEFAULT_VERIFICATION_TRIALS   # 0: the paper's halt
    deployment_episodes: int = DEFAULT_DEPLOYMENT_EPISODES   # 0: no deployment after training

    @property
    def run_algorithm(self) -> str:
        return self.algorithm or self.learners[0].algorithm


@dataclass
class RunResult:
    summary: RunSummary
    referee: TrialReferee
    learners: list[AdaptivePlayQLearner]
    evaluation: PolicyEvaluation
    optimum: TeamOptimum | None
    deployment: DeploymentReport | None = None


def optimum_if_feasible(game: GridGame) -> TeamOptimum | None:
    """V* by exact value iteration, or None when the joint model is too large to build."""
    entries = game.num_joint_states * game.num_joint_actions * 2 ** game.num_robots
    return solve_team_optimum(game) if entries <= MAX_MODEL_ENTRIES else None


ProgressCallback = Callable[[TrialReferee, Sequence[TrialReport]], None]


class Engine:
    """Runs trials until every learner has solved s0 (LIAPQ) or the budget is spent."""

    def __init__(self, config: RunConfig):
        self.config = config
        game = config.game
        if len(config.learners) != game.num_robots:
            raise ValueError(f"need one learner per robot: {game.num_robots} robots, {len(config.learners)} learners")
        self.world = WorldSimulation(game, config.world_seed, config.max_trial_steps)
        self.learners = [make_learner(game, c) for c in sorted(config.learners, key=lambda c: c.robot_index)]
        self.referee = TrialReferee(game, config.run_algorithm, config.budget,
                                    verification_trials=config.verification_trials)

    def run_trial(self, decision: TrialDecision) -> list[TrialReport]:
        """One trial of the lock-step protocol; returns the learners' end-of-trial reports."""
        world = self.world
        observation = world.start_trial(decision.next_trial, decision.start_state, decision.kind)
        handlers = [learner.handle for learner in self.learners]
        advance = world.advance
        while True:
            replies = [handle(observation) for handle in handlers]
            if observation.trial_end:
                return replies
            observation = advance(replies)

    def run(self, progress: ProgressCallback | None = None, optimum: TeamOptimum | None = None,
            compute_optimum: bool = True) -> RunResult:
        referee = self.referee
        start = time.monotonic()
        decision = referee.first_trial()
        halt_reason, reports = None, []
        try:
            while halt_reason is None:
                reports = self.run_trial(decision)
                decision = referee.decide(reports, time.monotonic() - start)
                halt_reason = decision.halt_reason
                if referee.wants_evaluation(decision.next_trial - 1) and halt_reason is None:
                    referee.record_evaluation(referee.evaluate(self.policy_tables()))
                if progress is not None:
                    progress(referee, reports)
        except KeyboardInterrupt:
            halt_reason = HALT_INTERRUPTED
        wall_s = time.monotonic() - start
        evaluation = referee.evaluate(self.policy_tables())
        referee.record_evaluation(evaluation)
        if optimum is None and compute_optimum:
            optimum = optimum_if_feasible(self.config.game)
        summary = referee.summary(self.config.world_seed, halt_reason, evaluation, optimum, wall_s, reports)
        deployment = None
        if self.config.deployment_episodes and halt_reason != HALT_INTERRUPTED:
            deployment = self.deploy(self.config.deployment_episodes)
            summary.deployment = deployment.to_json_dict()
        return RunResult(summary, referee, self.learners, evaluation, optimum, deployment)

    def deploy(self, episodes: int, seed: int | None = None) -> DeploymentReport:
        """
        Deploy copies of the learners for ``episodes`` episodes (``core.deployment``).

        Every node's own seed by default, as over ROS; ``seed`` replaces all of them.
        """
        config = self.config
        if seed is None:
            return deploy_team(config.game, self.learners, episodes, config.world_seed, config.max_trial_steps)
        return deploy_team(config.game, self.learners, episodes, seed, config.max_trial_steps,
                           learner_seeds=[seed] * len(self.learners))

    def policy_tables(self) -> list[dict[int, int]]:
        return [learner.policy_table() for learner in self.learners]
