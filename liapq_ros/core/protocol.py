"""
What the world, the learners and the referee say to each other, in both modes.

The in-process engine passes these objects directly; the ROS nodes carry the same fields
in standard messages (see ``liapq_ros/messages.py`` and the README). One step of the
lock-step protocol is:

1. The world sends a :class:`StepObservation`. Step 0 of a trial carries no transition
   (``joint_action == -1``), only the start state.
2. Each learner learns from the transition, if any. If the observation ends the trial it
   answers with a :class:`TrialReport`; otherwise with an :class:`ActionReply` for the
   new state, which also says whether that state is solved for it.
3. With every reply in, the world samples the next step, or ends the trial when the
   state is terminal, when ``max_trial_steps`` is reached, or when every learner said it
   stands in a state it has solved (LIAPQ).
4. With every report in, the referee (coordinator) halts or chooses the next start state.

A trial has a kind (:class:`TrialKind`), commanded by the referee and carried by every
observation of the trial:

* ``LEARN``: the learners act by adaptive play with exploration and learn (the paper's trials).
* ``VERIFY``: the learned team is tested as the exact evaluation sees it, frozen: every
  learner plays its greedy action (best response to its whole history, no exploration, no
  sampling) and changes nothing while the trial succeeds.
* ``VERIFY_PLAY``: the learned team is tested as it will be deployed: every learner plays
  as in ``PLAY`` (below) and keeps the history updates; nothing else changes while the
  trial succeeds.
* ``PLAY``: deployment (SPEC section 6): every learner samples its history and best-responds,
  no exploration, no Q-value update, histories still updated; the world runs from s0 to
  the terminal state or ``max_trial_steps``.

The world runs verification trials (both kinds) from s0 to the terminal state and ends
one as failed at ``max_trial_steps`` or when a joint state comes back more than
:data:`VERIFICATION_LOOP_VISITS` times (a livelock or deadlock). After a failed one every
learner learns from its transitions and drops the solved labels of the states it visited
(see ``TrialReferee`` for when these trials are run).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

NO_ACTION = -1
NO_STATE = -1


class TrialKind(IntEnum):
    """What a trial is for (module docstring); the value travels in the messages."""

    LEARN = 0
    VERIFY = 1
    PLAY = 2
    VERIFY_PLAY = 3

    @property
    def verifies(self) -> bool:
        return self in (TrialKind.VERIFY, TrialKind.VERIFY_PLAY)


#: A verification trial that enters one joint state more than this many times has failed:
#: the team loops (a livelock or a deadlock). A team that does reach the terminal state
#: comes back to a joint state only after failed moves or collisions; ten returns to one
#: state of a short path need about ten failures there.
VERIFICATION_LOOP_VISITS = 10


# The three messages of every step are frozen dataclasses with a hand-written __init__ that
# fills the instance dict directly: the generated frozen __init__ sets every field through
# object.__setattr__, about four times slower, and the engine makes n + 1 of them per step.


@dataclass(frozen=True, init=False)
class StepObservation:
    """One step of the game as every learner sees it."""

    trial: int
    step: int
    state: int                  # joint state before the step (the start state at step 0)
    joint_action: int           # joint action index played, NO_ACTION at step 0 and at a solved stop
    rewards: tuple[float, ...]  # every robot's reward for that joint action
    next_state: int             # joint state after the step
    terminal: bool              # next_state is the terminal state
    trial_end: bool             # the trial ends with this observation
    kind: int = TrialKind.LEARN  # the trial's kind (TrialKind)

    def __init__(self, trial: int, step: int, state: int, joint_action: int, rewards: tuple[float, ...],
                 next_state: int, terminal: bool, trial_end: bool, kind: int = TrialKind.LEARN):
        fields = self.__dict__
        fields["trial"] = trial
        fields["step"] = step
        fields["state"] = state
        fields["joint_action"] = joint_action
        fields["rewards"] = rewards
        fields["next_state"] = next_state
        fields["terminal"] = terminal
        fields["trial_end"] = trial_end
        fields["kind"] = kind

    @property
    def has_transition(self) -> bool:
        return self.joint_action != NO_ACTION


@dataclass(frozen=True, init=False)
class ActionReply:
    """A learner's action for ``next_state`` of observation (trial, step)."""

    trial: int
    step: int
    robot: int
    action: int
    in_solved_state: bool       # next_state is solved (or terminal) for this learner

    def __init__(self, trial: int, step: int, robot: int, action: int, in_solved_state: bool):
        fields = self.__dict__
        fields["trial"] = trial
        fields["step"] = step
        fields["robot"] = robot
        fields["action"] = action
        fields["in_solved_state"] = in_solved_state


@dataclass(frozen=True, init=False)
class TrialReport:
    """What a learner says after the end-of-trial labeling (CheckSolved)."""

    trial: int
    robot: int
    steps: int                  # joint steps of this trial (learned from in a learning trial)
    iterations: int             # transitions learned from since the run began
    start_state_solved: bool    # Definition 2: s0 is solved by this learner
    proposal: int               # proposed next start state, NO_STATE for none
    proposal_updates: int       # Q-value updates made so far in the proposed state
    solved_states: int          # joint states this learner has labeled solved
    known_states: int           # joint states this learner has updated Q-values in

    def __init__(self, trial: int, robot: int, steps: int, iterations: int, start_state_solved: bool,
                 proposal: int, proposal_updates: int, solved_states: int, known_states: int):
        fields = self.__dict__
        fields["trial"] = trial
        fields["robot"] = robot
        fields["steps"] = steps
        fields["iterations"] = iterations
        fields["start_state_solved"] = start_state_solved
        fields["proposal"] = proposal
        fields["proposal_updates"] = proposal_updates
        fields["solved_states"] = solved_states
        fields["known_states"] = known_states


@dataclass(frozen=True)
class TrialOutcome:
    """How a trial went, as the world saw it (deployment statistics, verification)."""

    trial: int
    kind: int                   # TrialKind
    steps: int                  # joint steps played
    reached_terminal: bool
    collisions: int             # steps in which at least one robot collided
    discounted_return: float    # sum_t gamma^t of the team reward (mean over robots)
