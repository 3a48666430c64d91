"""
What a node can check of a message without authentication, and the game every node must share.

The world is not authenticated (this ROS build has no DDS security): a learner accepts an
observation only if it can be what the world sends, a possible outcome of the game that
continues the lock step (docs/reliability.md, "Bad messages").
"""

from __future__ import annotations

import json
from itertools import product
from typing import Any, Mapping, Sequence

from ..core.errors import ParameterError
from ..core.game import GridGame
from ..core.protocol import NO_ACTION, VERIFICATION_LOOP_VISITS, StepObservation, TrialKind
from ..core.referee import (HALT_INTERRUPTED, HALT_MAX_ITERATIONS, HALT_MAX_TRIALS, HALT_MAX_WALL_TIME, HALT_PEER_LOST,
                            HALT_PLAYED, HALT_SOLVED)
from ..core.parameters import game_signature

#: What ``/coordinator/halt`` may say; anything else is dropped as malformed.
HALT_REASONS = (HALT_SOLVED, HALT_MAX_TRIALS, HALT_MAX_ITERATIONS, HALT_MAX_WALL_TIME, HALT_INTERRUPTED, HALT_PLAYED,
                HALT_PEER_LOST)


class MalformedMessage(ValueError):
    """A message that does not follow the protocol (wrong size, out-of-range field, NaN)."""


#: A learner remembers the possible outcomes of this many (state, joint action) pairs.
OUTCOME_MEMORY = 1 << 16


def start_observation(game: GridGame, trial: int, start_state: int, kind: int = TrialKind.LEARN) -> StepObservation:
    """
    Return step 0 of ``trial`` from ``start_state``: what ``WorldSimulation.start_trial`` returns.

    A learner takes a trial's step 0 from the coordinator's command (the world does not
    send it unless the learners' first actions are overdue), so both must build the same
    observation: the start state, no transition, no rewards, the trial over at once only
    in the terminal state.
    """
    terminal = start_state == game.terminal_state
    return StepObservation(trial, 0, start_state, NO_ACTION, (0.0,) * game.num_robots, start_state, terminal,
                           terminal, TrialKind(kind))


def start_observation_problem(game: GridGame, obs: StepObservation) -> str | None:
    """Why ``obs`` (step 0 of a trial) cannot be what the world sends, or None."""
    if obs.step != 0:
        return "not step 0"
    if obs.has_transition or obs.next_state != obs.state:
        return "step 0 carries a transition"
    if any(r != 0.0 for r in obs.rewards):
        return "step 0 has rewards"
    if obs.trial_end != obs.terminal:
        return "step 0 ends the trial without starting in the terminal state"
    return None


def next_observation_problem(game: GridGame, max_trial_steps: int, obs: StepObservation,
                             previous: StepObservation, robot: int, my_action: int,
                             my_in_solved_state: bool, next_state_entries: int = 1,
                             outcomes: "PossibleOutcomes | None" = None) -> str | None:
    """
    Why ``obs`` cannot follow ``previous`` given this learner's reply, or None.

    ``obs`` must continue the lock step: the same trial (and kind), the next step, starting
    where ``previous`` ended, with the action this learner sent, and an outcome the game
    can produce (a possible next state with its exact rewards). ``next_state_entries`` is
    how often the trial has entered ``obs.next_state`` with this step (the start counts):
    a verification trial also ends after more than ``VERIFICATION_LOOP_VISITS``. A message
    that passes is indistinguishable from the world's own: without DDS security the topic
    is not authenticated. ``outcomes`` remembers the game's outcomes (the same answers, faster).
    """
    if obs.trial != previous.trial or obs.step != previous.step + 1 or obs.kind != previous.kind:
        return "not the next step of the trial"
    if obs.state != previous.next_state:
        return "does not start where the previous step ended"
    if not obs.has_transition:
        # The world stops a trial without a move only when every learner stands in a state it solved.
        if obs.kind != TrialKind.LEARN:
            return "a solved stop in a trial that is not a learning trial"
        if not my_in_solved_state:
            return "a solved stop although this learner did not say its state is solved"
        if obs.next_state != obs.state or any(r != 0.0 for r in obs.rewards) or obs.terminal or not obs.trial_end:
            return "a solved stop must keep the state, pay nothing and end the trial"
        return None
    actions = game.decode_action(obs.joint_action)
    if actions[robot] != my_action:
        return f"carries action {actions[robot]} for this robot, which sent {my_action}"
    possible = (outcomes.possible(obs.state, obs.joint_action, actions, obs.next_state, obs.rewards)
                if outcomes is not None else is_possible_outcome(game, obs.state, actions, obs.next_state, obs.rewards))
    if not possible:
        return "the next state and rewards are not a possible outcome of the joint action"
    loop = TrialKind(obs.kind).verifies and next_state_entries > VERIFICATION_LOOP_VISITS
    if obs.trial_end != (obs.terminal or obs.step >= max_trial_steps or loop):
        return "trial_end does not follow from the terminal state, max_trial_steps and the loop rule"
    return None


def is_possible_outcome(game: GridGame, state: int, actions: Sequence[int], next_state: int,
                        rewards: Sequence[float]) -> bool:
    """Whether some success/failure of the robots' moves gives exactly ``next_state`` and ``rewards``."""
    rewards = tuple(rewards)
    can_fail = game.success_probability < 1.0
    for successes in product((True, False) if can_fail else (True,), repeat=game.num_robots):
        nxt, paid = game.outcome(state, actions, successes)
        if nxt == next_state and tuple(paid) == rewards:
            return True
    return False


class PossibleOutcomes:
    """
    :func:`is_possible_outcome`, remembered: the outcomes of a (state, joint action) are computed once.

    A learner checks every observation; the outcomes of one joint action in one state are
    at most 2^n (every robot's move succeeds or fails), and the same pairs come back
    trial after trial. At most :data:`OUTCOME_MEMORY` pairs are kept (then it computes).
    """

    def __init__(self, game: GridGame):
        self.game = game
        self._known: dict[tuple[int, int], frozenset] = {}
        self._successes = list(product((True, False) if game.success_probability < 1.0 else (True,),
                                       repeat=game.num_robots))

    def possible(self, state: int, joint_action: int, actions: Sequence[int], next_state: int,
                 rewards: Sequence[float]) -> bool:
        """Whether some success/failure of ``actions`` in ``state`` gives exactly ``next_state`` and ``rewards``."""
        key = (state, joint_action)
        known = self._known.get(key)
        if known is None:
            known = frozenset((nxt, tuple(paid)) for nxt, paid in
                              (self.game.outcome(state, actions, successes) for successes in self._successes))
            if len(self._known) < OUTCOME_MEMORY:
                self._known[key] = known
        return (next_state, tuple(rewards)) in known


def protocol_parameters_json(values: Mapping[str, Any], run: int) -> str:
    """Return what the coordinator of run ``run`` publishes on ``/coordinator/game_parameters``."""
    return json.dumps(dict(game_signature(values), evaluation_interval=values["evaluation_interval"],
                           mode=values["mode"], run=run), sort_keys=True)


def parse_game_parameters(text: str) -> dict[str, Any]:
    """Return the JSON object of ``/coordinator/game_parameters`` (:class:`MalformedMessage` if it is not one)."""
    try:
        theirs = json.loads(text)
    except ValueError:
        raise MalformedMessage("game parameters are not JSON") from None
    if not isinstance(theirs, dict):
        raise MalformedMessage("game parameters are not a JSON object")
    return theirs


def compare_game_parameters(mine: Mapping[str, Any], theirs_json: str, me: str, them: str) -> dict[str, Any]:
    """
    Return the coordinator's parameters, or refuse to run a game different from its game.

    :class:`MalformedMessage` for what is not a JSON object; :class:`ParameterError` (the
    node stops with status 2) naming the first parameter that differs.
    """
    theirs = parse_game_parameters(theirs_json)
    for name, value in game_signature(mine).items():
        if name not in theirs:
            raise ParameterError(name, f"{them} does not publish it; nodes of different versions?")
        if theirs[name] != value:
            raise ParameterError(name, f"{me} has {value!r} but {them} has {theirs[name]!r}; the game "
                                       "parameters must be the same for every node")
    return theirs
