"""
The parameter schema: every parameter's name, type, default, range and meaning.

The single source for the ROS nodes (their declarations and descriptors), the parameter
files (``liapq_ros.core.parameters``), the ``liapq`` command and the learners' own
validation (``LearnerConfig.validate``). Every parameter is read-only while a node runs,
except the few marked live-tunable (``read_only=False``), which the nodes apply at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from .errors import ParameterError

WORLD, LEARNER, COORDINATOR = "world", "learner", "coordinator"
ALL_ROLES = (WORLD, LEARNER, COORDINATOR)
ALGORITHMS = ("iapq", "liapq", "apq")
RELAXATIONS = ("value_iteration", "q_learning")
#: LIAPQ's Converged(s) (Definition 1, i): ``bellman`` adds LRTDP's Bellman-error test and
#: backups to the paper's bound test; ``bellman_q`` tests the Bellman error of every observed
#: Q-value, not only of the state's value; ``paper`` is the paper's test alone (core/learner.py).
LABELINGS = ("bellman", "bellman_q", "paper")
#: How the learners coordinate: ``adaptive_play`` is the paper's (robot j learns its own reward and
#: best-responds to its adaptive-play beliefs); ``team`` has every learner learn the team's Q over
#: joint actions and play its part of the joint action a shared convention picks (core/team_learner.py).
COORDINATIONS = ("team", "adaptive_play")
#: What a run does: ``train`` learns; ``play`` deploys saved tables (SPEC section 6).
MODES = ("train", "play")


@dataclass(frozen=True)
class ParameterSpec:
    """One parameter: its type, default, meaning, allowed values and which nodes read it."""

    name: str
    type: str                       # "int", "double", "string", "int_array", "bool"
    default: Any
    description: str
    roles: tuple[str, ...]
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = True          # False: live-tunable, applied while the node runs
    game: bool = False              # part of the game every node must agree on
    reconstructed: bool = False     # a value the paper's text lost (SPEC, top)
    open_minimum: bool = False      # the minimum itself is not allowed
    open_maximum: bool = False      # the maximum itself is not allowed

    def allowed(self) -> str:
        """Return the allowed values in words ("a number in (0, 1]")."""
        if self.choices:
            return "one of " + ", ".join(self.choices)
        kind = {"int": "an integer", "double": "a number", "string": "a string", "bool": "true or false",
                "int_array": "a list of integers"}[self.type]
        lo = "(" if self.open_minimum else "["
        hi = ")" if self.open_maximum else "]"
        if self.minimum is not None and self.maximum is not None:
            return f"{kind} in {lo}{_fmt(self.minimum)}, {_fmt(self.maximum)}{hi}"
        if self.minimum is not None:
            return f"{kind} {'>' if self.open_minimum else '>='} {_fmt(self.minimum)}"
        if self.maximum is not None:
            return f"{kind} {'<' if self.open_maximum else '<='} {_fmt(self.maximum)}"
        return kind

    def coerce(self, value: Any) -> Any:
        """Return the value as this parameter's type, or :class:`ParameterError` naming it."""
        bad = ParameterError(self.name, f"must be {self.allowed()}, got {value!r}")
        if self.type == "bool":
            if not isinstance(value, bool):
                raise bad
            return value
        if self.type == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                raise bad
            self._check_range(value, bad)
            return int(value)
        if self.type == "double":
            # An integer given for a number is the number a user meant (2 -> 2.0).
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise bad
            value = float(value)
            if not math.isfinite(value):
                raise bad
            self._check_range(value, bad)
            return value
        if self.type == "string":
            if not isinstance(value, str):
                raise bad
            if self.choices and value not in self.choices:
                raise bad
            return value
        if self.type == "int_array":
            if not isinstance(value, (list, tuple)) or any(isinstance(v, bool) or not isinstance(v, int)
                                                           for v in value):
                raise bad
            return [int(v) for v in value]
        raise AssertionError(self.type)

    def _check_range(self, value: float, error: ParameterError) -> None:
        if self.minimum is not None and (value < self.minimum or (self.open_minimum and value == self.minimum)):
            raise error
        if self.maximum is not None and (value > self.maximum or (self.open_maximum and value == self.maximum)):
            raise error


def _fmt(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else repr(float(x))


_G = (WORLD, LEARNER, COORDINATOR)
_GAME = dict(roles=_G, game=True)
SCHEMA: tuple[ParameterSpec, ...] = (
    # --- the game (every node, the same everywhere) ---
    ParameterSpec("width", "int", 8, "Grid width in cells", minimum=1, maximum=64, **_GAME),
    ParameterSpec("height", "int", 8, "Grid height in cells", minimum=1, maximum=64, **_GAME),
    ParameterSpec("obstacles", "int_array", [], "Obstacle cells, flat x0, y0, x1, y1, ...", **_GAME),
    ParameterSpec("starts", "int_array", [0, 0, 7, 0], "Start cell of every robot, flat x0, y0, x1, y1, ...",
                  **_GAME),
    ParameterSpec("goals", "int_array", [7, 4, 0, 4], "Goal cell of every robot, flat x0, y0, x1, y1, ...",
                  **_GAME),
    ParameterSpec("success_probability", "double", 0.99, "p: probability that a robot's move succeeds",
                  minimum=0.0, maximum=1.0, open_minimum=True, **_GAME),
    ParameterSpec("step_reward", "double", -0.04, "Reward of every action that does not collide",
                  maximum=0.0, reconstructed=True, **_GAME),
    ParameterSpec("collision_reward", "double", -0.3, "Reward of each robot in a collision",
                  maximum=0.0, reconstructed=True, **_GAME),
    ParameterSpec("discount", "double", 0.9, "gamma, the discount factor", minimum=0.0, maximum=1.0,
                  reconstructed=True, open_minimum=True, open_maximum=True, **_GAME),
    ParameterSpec("max_trial_steps", "int", 500, "A trial ends after this many steps at the latest",
                  minimum=1, maximum=1_000_000, **_GAME),
    ParameterSpec("seed", "int", 0, "Seed of the run; each node draws its own stream from it",
                  _G, 0, 2**62),
    ParameterSpec("algorithm", "string", "liapq", "Learning algorithm", (LEARNER, COORDINATOR),
                  choices=ALGORITHMS),
    # --- a learner ---
    ParameterSpec("robot_index", "int", -1, "The robot this learner controls (-1: from the namespace "
                  "robot_<index>)", (LEARNER,), -1, 63),
    ParameterSpec("epsilon", "double", 0.1, "Labeling error eps of Definition 1", (LEARNER,), 0.0, 10.0,
                  reconstructed=True, open_minimum=True),
    ParameterSpec("delta", "double", 0.15, "Tr threshold on the others' joint-action probability",
                  (LEARNER,), 0.0, 1.0, open_minimum=True),
    ParameterSpec("smoothing", "double", 0.1, "mu, smoothing factor of the Pr(Z) moving average",
                  (LEARNER,), 0.0, 1.0, reconstructed=True, open_minimum=True, open_maximum=True),
    ParameterSpec("learning_rate", "double", 0.5, "alpha0 of the search-then-converge schedule",
                  (LEARNER,), 0.0, 1.0, open_minimum=True),
    ParameterSpec("learning_rate_decay", "double", 2.0, "tau of the search-then-converge schedule",
                  (LEARNER,), 0.0, 1e12, reconstructed=True, open_minimum=True),
    ParameterSpec("exploration", "double", 0.1, "Probability of a uniformly random action",
                  (LEARNER,), 0.0, 1.0),
    ParameterSpec("memory", "int", 10, "Length of the history H_j(s) of the others' joint actions",
                  (LEARNER,), 1, 100_000),
    ParameterSpec("sample_size", "int", 5, "Entries of H_j(s) sampled to estimate the others' strategy",
                  (LEARNER,), 1, 100_000),
    ParameterSpec("relaxation", "string", "value_iteration", "How Q*_j of the single-agent relaxation is "
                  "found: value_iteration (known model) or q_learning (unknown model)", (LEARNER,),
                  choices=RELAXATIONS),
    ParameterSpec("relaxation_episodes", "int", 2000, "Episodes of relaxation Q-learning",
                  (LEARNER,), 1, 10_000_000),
    ParameterSpec("labeling", "string", "bellman", "LIAPQ's Converged(s): bellman (the paper's bound test plus "
                  "LRTDP's Bellman-error test of the state's value and backups on the learner's own experience), "
                  "bellman_q (the same test on every Q-value the learner has observed) or paper (the paper's "
                  "bound test alone)", (LEARNER,), choices=LABELINGS),
    ParameterSpec("coordination", "string", "team", "How the robots coordinate, the same for every node: team "
                  "(every learner learns the team's mean reward over joint actions, all of them the same table, and "
                  "plays its part of the joint action a shared convention picks: the lowest joint index among the "
                  "best) or adaptive_play (the paper: each learns its own reward and best-responds to its "
                  "adaptive-play beliefs)", choices=COORDINATIONS, **_GAME),
    ParameterSpec("confidence", "double", 1.0, "kappa, LIAPQ with coordination team (other learners ignore it): "
                  "a width kappa * sigma / sqrt(n) on every joint action's value seen at least twice (sigma: the "
                  "sample standard deviation of its rewards plus gamma times that of its successors' values, n its "
                  "samples), added to the upper bounds of Definition 1 and taken from the chosen action's lower "
                  "bound, so that an estimate from a few unlucky samples is not certified; where a width alone "
                  "blocks the test, the team samples the joint action that blocks it once; the same for every node "
                  "(0: off, the rule without widths)", minimum=0.0, maximum=10.0, **_GAME),
    ParameterSpec("verification_value_check", "bool", True, "LIAPQ: a verification run also fails when this "
                  "robot's mean discounted return over the frozen verification trials is more than eps/2 (and 2 "
                  "standard errors) below its V_j(s0), after 20 of them (false: arriving is enough)", (LEARNER,)),
    ParameterSpec("mode", "string", "train", "train: learn from scratch (or resume); play: load the tables "
                  "(tables_dir, else output_dir) and deploy the team without learning", (LEARNER, COORDINATOR),
                  choices=MODES),
    ParameterSpec("tables_dir", "string", "", "mode play: the directory with robot_<index>_tables.npz "
                  "('': output_dir)", (LEARNER,)),
    ParameterSpec("checkpoint_interval", "int", 1000, "Save the learner's tables to output_dir every this "
                  "many trials (0: only at halt and on SIGINT/SIGTERM); live-tunable", (LEARNER,), 0, 2**62,
                  read_only=False),
    ParameterSpec("resume", "bool", False, "At start, continue from the checkpoint "
                  "output_dir/robot_<index>_tables.npz if it exists", (LEARNER,)),
    # --- the coordinator ---
    ParameterSpec("max_trials", "int", 0, "Halt after this many trials (0: no limit); live-tunable",
                  (COORDINATOR,), 0, 2**62, read_only=False),
    ParameterSpec("max_iterations", "int", 0, "Halt after this many learning iterations (0: no limit)",
                  (COORDINATOR,), 0, 2**62),
    ParameterSpec("max_wall_time", "double", 0.0, "Halt after this many seconds (0: no limit)",
                  (COORDINATOR,), 0.0, 1e9),
    ParameterSpec("evaluation_interval", "int", 0, "Evaluate V^pi(s0) every this many trials (0: at halt only); "
                  "the learners publish their greedy policy then", (COORDINATOR,), 0, 2**62),
    ParameterSpec("verification_trials", "int", 1000, "Halt only after this many verification trials in a row "
                  "(the learned team from s0, the first half as deployed, then as frozen) reached the goals; 0: "
                  "the paper's halt at Definition 3", (COORDINATOR,), 0, 1_000_000),
    ParameterSpec("deployment_episodes", "int", 200, "Episodes of the deployed team from s0: after training "
                  "(success rate in the summary; 0: none), or the whole run in mode play",
                  (COORDINATOR,), 0, 100_000_000),
    ParameterSpec("step_rate", "double", 0.0, "Steps per second the world plays at most (0: as fast as the "
                  "learners answer), e.g. 2 to watch a deployed team in RViz", (WORLD,), 0.0, 1e6),
    ParameterSpec("output_dir", "string", "", "Where results are written ('' : nowhere)",
                  (LEARNER, COORDINATOR)),
    ParameterSpec("coordinator_timeout", "double", 30.0, "Seconds a world or learner waits for a coordinator that "
                  "went missing (liveliness lost) before it saves what it has and exits with status 3 (0: wait "
                  "forever)", (WORLD, LEARNER), 0.0, 1e9),
    ParameterSpec("peer_timeout", "double", 600.0, "Seconds the coordinator waits for the world or a learner that "
                  "went missing (liveliness lost) before it ends the run: halt 'peer_lost', the results so far "
                  "written, exit status 3 (0: wait forever)", (COORDINATOR,), 0.0, 1e9),
)

SPECS: dict[str, ParameterSpec] = {spec.name: spec for spec in SCHEMA}


def specs_for(role: str) -> list[ParameterSpec]:
    """Return the parameters node ``role`` declares, in schema order."""
    return [spec for spec in SCHEMA if role in spec.roles]


#: The game's parameters: every node must have the same (checked at start-up).
GAME_PARAMETERS = tuple(spec.name for spec in SCHEMA if spec.game)
#: The value a parameter had before it existed, where that is not its default today: what a
#: table file or checkpoint that does not name it was learned with.
EARLIER_VALUES = {"coordination": "adaptive_play", "confidence": 0.0}
