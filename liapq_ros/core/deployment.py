"""
Deploying a learned team (SPEC section 6): episodes from s0, and what they show.

A deployed team acts as adaptive play does, without exploration and without learning:
each robot samples its history H_j(s), best-responds to the sample and keeps updating
H_j(s) from the joint actions it observes (:meth:`AdaptivePlayQLearner.play`). The
episodes are trials of kind ``PLAY`` of the same lock-step protocol as training, so the
in-process run and the ROS graph play the same episodes for the same seeds. Randomness:
the world's stream ``[seed, 4]`` with the world's seed and robot j's ``[seed_j, 4, j]`` with
robot j's own seed (the run's ``seed`` unless a robot's file sets its own).
"""

from __future__ import annotations

import math
import pickle
from dataclasses import asdict, dataclass
from typing import Sequence

from .game import GridGame
from .protocol import TrialKind, TrialOutcome
from .world import WorldSimulation


@dataclass(frozen=True)
class DeploymentReport:
    """Monte Carlo statistics of deployment episodes from s0."""

    episodes: int
    successes: int                  # episodes that reached the terminal state within max_trial_steps
    success_rate: float
    success_ci95_low: float         # Wilson score interval, 95 %
    success_ci95_high: float
    mean_steps: float               # joint steps of the episodes that arrived (NaN if none did)
    mean_return: float              # discounted team return (mean reward of the robots)
    collisions_per_episode: float   # steps with a collision, per episode

    @property
    def deployable_rate(self) -> bool:
        """Return whether the success rate is SPEC's "deployable" one (>= 0.99)."""
        return self.success_rate >= 0.99

    def to_json_dict(self) -> dict:
        out = asdict(self)
        if math.isnan(out["mean_steps"]):
            out["mean_steps"] = None
        return out


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Return the Wilson score interval of a binomial proportion (95 % for the default z)."""
    if trials == 0:
        return 0.0, 1.0
    phat = successes / trials
    denominator = 1.0 + z * z / trials
    centre = (phat + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(phat * (1.0 - phat) / trials + z * z / (4 * trials * trials)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def summarize_outcomes(outcomes: Sequence[TrialOutcome]) -> DeploymentReport:
    """Return the statistics of a sequence of deployment episodes (as the world saw them)."""
    episodes = len(outcomes)
    arrived = [o for o in outcomes if o.reached_terminal]
    low, high = wilson_interval(len(arrived), episodes)
    mean = (lambda xs: sum(xs) / len(xs) if xs else math.nan)
    return DeploymentReport(
        episodes=episodes, successes=len(arrived), success_rate=len(arrived) / episodes if episodes else math.nan,
        success_ci95_low=low, success_ci95_high=high, mean_steps=mean([o.steps for o in arrived]),
        mean_return=mean([o.discounted_return for o in outcomes]),
        collisions_per_episode=mean([o.collisions for o in outcomes]))


def play_summary(seed: int, deployment: DeploymentReport | None, evaluation, optimum) -> dict:
    """
    Return what deploying saved tables reports (``liapq play --json``, a graph in mode play).

    The deployment statistics, and beside them the exact value of the frozen greedy policy
    (``evaluation``, a ``PolicyEvaluation``) and the team optimum (None if unknown).
    """
    return {"episodes": deployment.episodes if deployment else 0, "seed": seed,
            **(deployment.to_json_dict() if deployment else {}),
            "v_pi_start": evaluation.start_value, "reach_probability_pi": evaluation.reach_probability,
            "expected_steps_pi": evaluation.expected_steps,
            "v_star_start": None if optimum is None else optimum.start_value,
            "expected_steps_star": None if optimum is None else optimum.expected_steps}


def deployment_world(game: GridGame, seed: int, max_trial_steps: int) -> WorldSimulation:
    """Return a world that draws from the deployment stream ``[seed, 4]``."""
    world = WorldSimulation(game, seed, max_trial_steps)
    world.begin_deployment(seed)
    return world


def play_episodes(world: WorldSimulation, learners: Sequence, episodes: int,
                  first_trial: int = 1) -> list[TrialOutcome]:
    """Run ``episodes`` deployment episodes from s0 with ``learners`` (robot order)."""
    start = world.game.start_state
    outcomes = []
    for k in range(episodes):
        observation = world.start_trial(first_trial + k, start, TrialKind.PLAY)
        while True:
            replies = [learner.handle(observation) for learner in learners]
            if observation.trial_end:
                break
            observation = world.advance(replies)
        outcomes.append(world.outcome)
    return outcomes


def deploy_team(game: GridGame, learners: Sequence, episodes: int, seed: int, max_trial_steps: int,
                learner_seeds: Sequence[int] | None = None) -> DeploymentReport:
    """
    Deploy copies of trained ``learners`` (they stay as they are) for ``episodes`` episodes.

    ``seed`` is the world's; robot j draws from ``learner_seeds[j]`` (default: its own
    configured seed).
    """
    # A pickle round trip is a deep copy (shared references kept) at a fraction of
    # copy.deepcopy's time on the learners' many small records and caches.
    team = [pickle.loads(pickle.dumps(learner, pickle.HIGHEST_PROTOCOL)) for learner in learners]
    seeds = [learner.config.seed for learner in team] if learner_seeds is None else list(learner_seeds)
    for learner, learner_seed in zip(team, seeds):
        learner.begin_deployment(learner_seed)
    world = deployment_world(game, seed, max_trial_steps)
    return summarize_outcomes(play_episodes(world, team, episodes))
