"""
The coordination study of ``liapq reproduce``: corridors, doors and pockets.

Two sets of games:

* the scenarios of ``config/`` (:data:`CONFIG_SCENARIOS`): a corridor two robots pass in
  opposite directions, a wall with a door, three robots through a door, a corridor with a
  side pocket. Each is run with IAPQ (a trial budget; it has no stopping rule), LIAPQ with
  the default rule and with the paper's rule (``labeling = paper``, no verification
  trials) at eps = 0.1 and 0.01, and the independent learners;
* variants of the same kinds that the default rule was not tuned on
  (:func:`variant_games`): other sizes, corridor lengths, door positions and success
  probabilities, with LIAPQ's default rule at both epsilons and the paper's at 0.1.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..core.game import GridGame
from ..core.schema import SPECS
from .runs import RunSpec

CONFIG_SCENARIOS = ("corridor", "door", "pocket", "door_three_robots")
#: LIAPQ's rules: the default (the schema's defaults: the team's Q with a convention,
#: Bellman-error labeling, verification trials with the learners' value check) and the
#: paper's (adaptive play, Definition 1 alone, the halt at Definition 3).
RULE_PARAMETERS = ("coordination", "labeling", "verification_trials", "verification_value_check")
RULES = {"default": {name: SPECS[name].default for name in RULE_PARAMETERS},
         "paper": {"coordination": "adaptive_play", "labeling": "paper", "verification_trials": 0,
                   "verification_value_check": False}}


#: What each part of the default rule buys (run on these scenarios at eps = 0.1): the
#: Bellman-error labeling alone, the verification trials with the paper's labeling, and the
#: stopping rule with the paper's adaptive play (the default until 2026-12-24).
ABLATIONS = {name: {"liapq-eps0.1-bellman-only": {"labeling": RULES["default"]["labeling"], "verification_trials": 0},
                    "liapq-eps0.1-verification-only": dict(RULES["default"], labeling="paper"),
                    "liapq-eps0.1-adaptive-play": dict(RULES["default"], coordination="adaptive_play")}
             for name in ("corridor", "door")}

#: The default rule without its confidence widths (``confidence: 0``, the default until
#: 2026-12-24, which labeled a pocket seed on an unlucky sample of collisions at eps = 0.01,
#: docs/coordination.md) on these scenarios at both eps, beside the default's runs: what the
#: widths cost and what they buy. Settings ``<scenario>/liapq-eps<eps>`` + WITHOUT_WIDTHS.
CONFIDENCE_SCENARIOS = ("corridor", "door", "pocket")
CONFIDENCE = 0.0
WITHOUT_WIDTHS = "-no-widths"


def rule_name(rule: str) -> str:
    """Return the setting suffix of a stopping rule ('' for the default, '-paper')."""
    return "" if rule == "default" else f"-{rule}"


def coordination_spec(group: str, setting: str, algorithm: str, game: GridGame, **kwargs) -> RunSpec:
    """Return the run of ``algorithm`` on ``game`` (seed 0: give it one with ``with_seed``)."""
    return RunSpec(key="", group=group, setting=setting, algorithm=algorithm, seed=0, width=game.width,
                   height=game.height, starts=game.starts, goals=game.goals, obstacles=tuple(sorted(game.obstacles)),
                   success_probability=game.success_probability, step_reward=game.step_reward,
                   collision_reward=game.collision_reward, discount=game.discount, **kwargs)


def config_directory() -> Path:
    from ..core.scenario import config_directory as directory

    return directory()


def config_game(name: str) -> GridGame:
    """Return the game of ``config/<name>.yaml``."""
    from ..core.scenario import scenario_from_files

    return scenario_from_files([config_directory() / f"{name}.yaml"]).run.game


def corridor_game(length: int, p: float, side: int = 2) -> GridGame:
    """Return a one-cell-wide corridor of ``length`` cells between two open 3-high areas ``side`` wide."""
    width = length + 2 * side
    walls = {(x, y) for x in range(side, side + length) for y in (0, 2)}
    return GridGame(width, 3, ((0, 1), (width - 1, 1)), ((width - 1, 1), (0, 1)), obstacles=frozenset(walls),
                    success_probability=p)


def door_game(width: int, height: int, door_x: int, p: float) -> GridGame:
    """Return a wall across the middle row with one door: robots from the bottom corners to the opposite top ones."""
    wall_y = height // 2
    walls = {(x, wall_y) for x in range(width) if x != door_x}
    return GridGame(width, height, ((0, 0), (width - 1, 0)), ((width - 1, height - 1), (0, height - 1)),
                    obstacles=frozenset(walls), success_probability=p)


def pocket_game(length: int, pocket_x: int, p: float) -> GridGame:
    """Return a corridor of ``length`` cells with one side pocket above ``pocket_x``; the robots swap ends."""
    walls = {(x, 1) for x in range(length) if x != pocket_x}
    return GridGame(length, 2, ((0, 0), (length - 1, 0)), ((length - 1, 0), (0, 0)), obstacles=frozenset(walls),
                    success_probability=p)


@dataclass(frozen=True)
class Variant:
    name: str
    game: GridGame


def variant_games() -> tuple[Variant, ...]:
    """Return the untuned variants: other sizes, corridor lengths, door positions, p."""
    return (
        Variant("corridor-L1-p0.9", corridor_game(1, 0.9)),
        Variant("corridor-L2-p0.99", corridor_game(2, 0.99)),
        Variant("corridor-L4-p0.8", corridor_game(4, 0.8)),
        Variant("corridor-L5-p0.95-side1", corridor_game(5, 0.95, side=1)),
        Variant("door-5x5-x0-p0.95", door_game(5, 5, 0, 0.95)),
        Variant("door-5x5-x4-p0.8", door_game(5, 5, 4, 0.8)),
        Variant("door-6x5-x1-p0.9", door_game(6, 5, 1, 0.9)),
        Variant("door-7x5-x5-p0.99", door_game(7, 5, 5, 0.99)),
        Variant("pocket-L7-x2-p0.9", pocket_game(7, 2, 0.9)),
        Variant("pocket-L6-x4-p0.99", pocket_game(6, 4, 0.99)),
    )
