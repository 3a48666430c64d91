"""What the world, the learners and the referee say to each other, in both modes.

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
"""

from __future__ import annotations

from dataclasses import dataclass

NO_ACTION = -1
NO_STATE = -1


@dataclass(frozen=True)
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

    @property
    def has_transition(self) -> bool:
        return self.joint_action != NO_ACTION


@dataclass(frozen=True)
class ActionReply:
    """A learner's action for ``next_state`` of observation (trial, step)."""

    trial: int
    step: int
    robot: int
    action: int
    in_solved_state: bool       # next_state is solved (or terminal) for this learner


@dataclass(frozen=True)
class TrialReport:
    """What a learner says after the end-of-trial labeling (CheckSolved)."""

    trial: int
    robot: int
    steps: int                  # transitions learned from in this trial
    iterations: int             # transitions learned from since the run began
    start_state_solved: bool    # Definition 2: s0 is solved by this learner
    proposal: int               # proposed next start state, NO_STATE for none
    proposal_updates: int       # Q-value updates made so far in the proposed state
    solved_states: int          # joint states this learner has labeled solved
    known_states: int           # joint states this learner has updated Q-values in
