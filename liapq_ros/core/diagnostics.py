"""
What a learned team does and why: the most likely joint path and each learner's view of a state.

* :func:`most_likely_path` follows the frozen greedy joint policy (SPEC section 5) from s0,
  taking the most likely outcome of every step, until the terminal state or a state comes
  back: the path a picture shows and where a livelocked team loops.
* :func:`learner_view` collects, for one learner and one joint state, everything that
  decides its greedy action and its label: the Q rows, the adaptive-play history and
  Pi_hat, Pr(Z), the upper and lower values of Definition 1, the Bellman error, the
  greedy action and its Tr-successors, and whether (and after which trial) the state was
  labeled solved.

``liapq trace`` prints these; ``liapq_ros.picture`` draws the path.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .game import ACTION_NAMES, GridGame


@dataclass(frozen=True)
class JointPath:
    """The most likely path of a deterministic joint policy from a start state."""

    states: tuple[int, ...]             # s_0, s_1, ... (the last is terminal, or the first repeat)
    actions: tuple[tuple[int, ...], ...]  # the joint action played in states[t], t < len(states) - 1
    probabilities: tuple[float, ...]    # the probability of each step's outcome
    reached_terminal: bool
    loop_start: int | None              # index in ``states`` where the repeated state first was

    @property
    def loops(self) -> bool:
        return self.loop_start is not None

    @property
    def loop_states(self) -> tuple[int, ...]:
        """Return the states of the loop (none when the path reaches the terminal state)."""
        return () if self.loop_start is None else self.states[self.loop_start:-1]


def greedy_joint_actions(learners: Sequence, state: int) -> tuple[int, ...]:
    """Return every learner's greedy action in ``state`` (the frozen policy of SPEC section 5)."""
    return tuple(learner.greedy_action(state) for learner in learners)


def most_likely_path(game: GridGame, learners: Sequence, start: int | None = None,
                     max_steps: int = 200) -> JointPath:
    """
    Follow the greedy joint policy from ``start`` (s0), the most likely outcome each step.

    Ends at the terminal state, at the first state visited twice (the policy is
    deterministic, so the most likely path loops from there on), or after ``max_steps``.
    Ties between equally likely outcomes go to the lowest joint state index.
    """
    state = game.start_state if start is None else start
    states, actions, probabilities = [state], [], []
    seen = {state: 0}
    for _ in range(max_steps):
        if state == game.terminal_state:
            return JointPath(tuple(states), tuple(actions), tuple(probabilities), True, None)
        joint = greedy_joint_actions(learners, state)
        probability, state = max((p, -nxt) for p, nxt, _ in game.transitions(state, joint))
        state = -state
        actions.append(joint)
        probabilities.append(probability)
        states.append(state)
        if state in seen:
            return JointPath(tuple(states), tuple(actions), tuple(probabilities), False, seen[state])
        seen[state] = len(states) - 1
    return JointPath(tuple(states), tuple(actions), tuple(probabilities), state == game.terminal_state, None)


def learner_view(learner, state: int) -> dict:
    """Collect what decides ``learner``'s greedy action and label in ``state`` (JSON-able)."""
    game = learner.game
    others = [k for k in range(game.num_robots) if k != learner.robot]
    record = learner.records.get(state)
    view: dict = {"robot": learner.robot, "state": state, "cells": [list(c) for c in game.decode_state(state)],
                  "known": record is not None, "greedy_action": ACTION_NAMES[learner.greedy_action(state)],
                  "utilities": [float(u) for u in learner.utilities(state)]}
    if record is not None:
        view.update({
            "q": record.q.tolist(), "updates": record.updates.tolist(),
            "history": [_others_names(a, len(others)) for a in record.history.window],
            "pi_hat": {_others_names(a, len(others)): float(p)
                       for a, p in enumerate(record.history.distribution().tolist()) if p > 0},
        })
    if getattr(learner, "labeled", False):
        upper, lower = learner.action_bounds(state)
        summary = learner.summary(state)
        view.update({
            "new_successor_probability": ([1.0] * len(ACTION_NAMES) if record is None
                                          else _own_row(learner, record.new_successor_probability)),
            "upper": upper.tolist(), "lower": lower.tolist(),
            "labeling": learner.config.labeling, "bound_test": bool(summary.converged),
            "bellman_error": float(learner.bellman_error(state)),
            "q_bellman_error": float(learner.q_bellman_error(state)),
            "bellman_tolerance": float(learner.bellman_tolerance),
            "converged": bool(learner.converged(state)),
            "tr_successors": [[list(c) for c in game.decode_state(s)] for s in summary.successors],
            "solved": state in learner.solved, "solved_after_trial": learner.solved_at.get(state),
        })
    if getattr(learner, "team", False):
        # coordination = team: the joint action the convention picks, every robot's Pr_k(Z)
        pr = (np.ones((game.num_robots, len(ACTION_NAMES))) if record is None
              else record.new_successor_probability)
        view["team"] = {"joint_action": "".join(ACTION_NAMES[a]
                                                for a in game.decode_action(learner.conventional_action(state))),
                        "new_successor_probability_by_robot": pr.tolist()}
    return view


def _own_row(learner, pr: np.ndarray) -> list[float]:
    """Robot j's Pr_j(Z | s, a_j): the array itself, or its row when it holds every robot's (team)."""
    return (pr[learner.robot] if pr.ndim == 2 else pr).tolist()


def _others_names(other_action: int, count: int) -> str:
    """Return the others' joint action index as action letters in robot order ("W", "EN")."""
    names = []
    for _ in range(count):
        other_action, a = divmod(other_action, len(ACTION_NAMES))
        names.append(ACTION_NAMES[a])
    return "".join(names)


def format_view(view: dict) -> str:
    """Format a learner's view of one state as a few text lines (``liapq trace``)."""
    utility = "U(a) = max over a_-j of the team's Q" if "team" in view else "U(Pi_hat, a)"
    lines = [f"  robot {view['robot']}: greedy {view['greedy_action']}, {utility} = " + _vector(view["utilities"])]
    if not view["known"]:
        lines.append("    never learned in: relaxation values")
        return "\n".join(lines)
    if "team" in view:
        lines.append(f"    team: the convention's joint action {view['team']['joint_action']}; Pr_k(Z) by robot: "
                     + " ".join(_vector(row) for row in view["team"]["new_successor_probability_by_robot"]))
    lines.append("    history H_j(s) (oldest first): " + " ".join(view["history"]))
    lines.append("    Pi_hat: " + ", ".join(f"{a} {p:.2f}" for a, p in view["pi_hat"].items()))
    q = np.asarray(view["q"])
    lines.append("    Q(s, a_j, a_-j) rows a_j = E W N S:")
    for a, row in enumerate(q):
        lines.append(f"      {ACTION_NAMES[a]}: {_vector(row)}   updates {view['updates'][a]}")
    if "upper" in view:
        lines.append("    Pr(Z): " + _vector(view["new_successor_probability"]))
        lines.append("    upper: " + _vector(view["upper"]) + "   lower: " + _vector(view["lower"]))
        rule = {"bellman": "the rule tests the value's", "bellman_q": "the rule tests both"}.get(
            view["labeling"], "the paper's rule tests neither")
        lines.append(f"    bound test (Definition 1 i) {'passes' if view['bound_test'] else 'fails'}; Bellman error "
                     f"{view['bellman_error']:.4f} of the value, {view['q_bellman_error']:.4f} of the Q-values "
                     f"(tolerance {view['bellman_tolerance']:.4f}, {rule}); converged {view['converged']}")
        successors = "; ".join(" ".join(f"({x},{y})" for x, y in cells) for cells in view["tr_successors"])
        lines.append(f"    Tr-successors of the greedy action: {successors or 'none'}")
        when = view["solved_after_trial"]
        lines.append("    solved: " + (f"yes, labeled after trial {when}" if view["solved"] else "no"))
    return "\n".join(lines)


def _vector(values) -> str:
    return "[" + " ".join(f"{float(v):+.3f}" for v in values) + "]"
