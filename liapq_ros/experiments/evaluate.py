"""
A faster exact evaluation of the learners' greedy joint policy, for frequent checkpoints.

It computes exactly what :meth:`liapq_ros.core.referee.TrialReferee.evaluate` computes
(SPEC section 5): in each joint state each learner plays its greedy action against the
whole history H_j(s) if it has learned in s, and its relaxation's greedy action otherwise;
the joint policy is evaluated on the states it can reach from s0, by direct sparse linear
solves when scipy is installed (the core's chain evaluator,
:func:`liapq_ros.core.evaluation.evaluate_markov_chain`, otherwise), giving the values of
:func:`liapq_ros.core.evaluation.evaluate_joint_policy`.

The differences are only in speed: the successors come from the vectorized joint model
(built once per game), and the greedy actions are computed only in the reachable states
(not over every learner's whole table). A test checks that both evaluators agree. For
joint models too large to build, the referee's evaluator is used.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..core.evaluation import MAX_MODEL_ENTRIES, PolicyEvaluation, evaluate_markov_chain
from ..core.game import NUM_ACTIONS, GridGame
from ..core.relaxation import solve_relaxation

try:  # direct sparse solves make frequent checkpoints cheap; without scipy: fixed points
    from scipy import sparse as _sparse
    from scipy.sparse.linalg import splu as _splu, spsolve as _spsolve
except ImportError:  # pragma: no cover - scipy is optional
    _sparse = None
    _spsolve = _splu = None


#: Above this many joint-model entries the referee's evaluator (which explores only the
#: states the policy reaches) is used instead of building the whole joint model.
FAST_MODEL_ENTRIES = min(MAX_MODEL_ENTRIES, 10_000_000)


class FastPolicyEvaluator:
    """Exact V^pi(s0), expected steps and reach probability of the learners' greedy policy."""

    def __init__(self, game: GridGame, use_sparse: bool | None = None):
        self.game = game
        self.use_sparse = (_sparse is not None) if use_sparse is None else (use_sparse and _sparse is not None)
        entries = game.num_joint_states * game.num_joint_actions * 2 ** game.num_robots
        self.feasible = entries <= FAST_MODEL_ENTRIES
        if not self.feasible:
            return
        model = game.joint_model()
        keep = model.probability > 0.0
        self.next_state = model.next_state[:, :, keep]
        self.reward = model.reward[:, :, keep]
        self.probability = model.probability[keep]
        n = game.num_robots
        fallback = [np.argmax(solve_relaxation(game, j), axis=1) for j in range(n)]
        cells = game.joint_cells_array()
        self.fallback_joint = sum(fallback[j][cells[j]] * NUM_ACTIONS ** j for j in range(n)).astype(np.int64)
        self.weights = [NUM_ACTIONS ** j for j in range(n)]

    def joint_actions(self, learners: Sequence, states: np.ndarray) -> np.ndarray:
        actions = self.fallback_joint[states].copy()
        for j, learner in enumerate(learners):
            records = learner.records
            weight = self.weights[j]
            own_fallback = (actions // weight) % NUM_ACTIONS
            for i, s in enumerate(states.tolist()):
                if s in records:
                    a = learner.greedy_action(s)
                    actions[i] += (a - own_fallback[i]) * weight
        return actions

    def evaluate(self, learners: Sequence, referee=None) -> PolicyEvaluation:
        if not self.feasible:
            return referee.evaluate([learner.policy_table() for learner in learners])
        game = self.game
        start, terminal = game.start_state, game.terminal_state
        seen = np.zeros(game.num_joint_states, dtype=bool)
        seen[start] = True
        order_states, order_actions = [], []
        frontier = np.array([start], dtype=np.int64)
        while frontier.size:
            acts = self.joint_actions(learners, frontier)
            order_states.append(frontier)
            order_actions.append(acts)
            successors = np.unique(self.next_state[frontier, acts].ravel())
            successors = successors[~seen[successors]]
            seen[successors] = True
            frontier = successors
        states = np.concatenate(order_states)
        actions = np.concatenate(order_actions)
        index = np.full(game.num_joint_states, -1, dtype=np.int64)
        index[states] = np.arange(states.size)
        nxt = index[self.next_state[states, actions]]               # (n, K)
        prob = np.broadcast_to(self.probability, nxt.shape)
        reward = self.reward[states, actions] @ self.probability     # expected team reward
        n_states = states.size
        t = int(index[terminal])
        if not self.use_sparse:
            return evaluate_markov_chain(nxt, np.ascontiguousarray(prob), reward, game.discount,
                                         t if t >= 0 else None)
        value, steps, reach = _solve_sparse(nxt, self.probability, reward, game.discount, t)
        return PolicyEvaluation(value, steps, reach, n_states)


def _solve_sparse(nxt: np.ndarray, probability: np.ndarray, reward: np.ndarray, gamma: float,
                  t: int) -> tuple[float, float, float]:
    """Direct sparse solves: V = r + gamma P V; reach and E[T 1{reach}] on the states that can reach t."""
    n, k = nxt.shape
    rows = np.repeat(np.arange(n), k)
    P = _sparse.csr_matrix((np.tile(probability, n), (rows, nxt.ravel())), shape=(n, n))
    identity = _sparse.identity(n, format="csc")
    value = _spsolve((identity - gamma * P).tocsc(), reward)
    v0 = float(np.atleast_1d(value)[0])
    if t < 0:
        return v0, float("inf"), 0.0
    # States from which the terminal state can be reached (reverse search over P's graph).
    can = np.zeros(n, dtype=bool)
    can[t] = True
    reverse = P.T.tocsr()
    frontier = np.array([t])
    while frontier.size:
        preds = np.unique(reverse[frontier].indices)
        preds = preds[~can[preds]]
        can[preds] = True
        frontier = preds
    if not can[0]:
        return v0, float("inf"), 0.0
    live = np.flatnonzero(can)
    live = live[live != t]
    reach = np.zeros(n)
    reach[t] = 1.0
    if live.size:
        P_ll = P[live][:, live]
        lu = _splu((_sparse.identity(live.size, format="csc") - P_ll).tocsc())
        to_t = np.asarray(P[live][:, [t]].todense()).ravel()
        reach[live] = lu.solve(to_t)
        # g = E[T 1{reach}]: g(s) = sum_s' p(s'|s) (reach(s') + g(s')), g(t) = 0, 0 where reach = 0
        g_rhs = np.asarray(P[live] @ reach).ravel()
        g = np.zeros(n)
        g[live] = lu.solve(g_rhs)
    else:  # s0 is the terminal state
        g = np.zeros(n)
    reach_probability = float(min(1.0, reach[0]))
    if reach_probability <= 0.0:
        return v0, float("inf"), 0.0
    return v0, float(g[0]) / reach_probability, reach_probability
