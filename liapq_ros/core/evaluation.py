"""
Exact evaluation on the joint model (SPEC section 5).

* :func:`solve_team_optimum`: value iteration on the joint model for V*(s0), the value of
  the team-optimal joint policy, and the expected number of joint steps it takes.
* :func:`evaluate_joint_policy`: V^pi(s0), expected steps and the probability of reaching
  the terminal state for any deterministic joint policy, over the states it can reach.

The team reward is the mean of the robots' rewards, which for two robots is each robot's
reward (a collision always involves both).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .game import GridGame, JointModel

#: Above this many (state, joint action, outcome) entries the exact joint model is refused.
MAX_MODEL_ENTRIES = 60_000_000


@dataclass(frozen=True)
class TeamOptimum:
    """V* of the team-optimal joint policy and what it takes to reach the terminal state."""

    value: np.ndarray           # V*(s) for every joint state
    policy: np.ndarray          # greedy joint action index per joint state
    start_value: float          # V*(s0)
    expected_steps: float       # expected joint steps from s0 under the greedy policy
    iterations: int


@dataclass(frozen=True)
class PolicyEvaluation:
    """Exact value of a deterministic joint policy from s0."""

    start_value: float          # V^pi(s0)
    expected_steps: float       # expected joint steps to the terminal state, over the runs that arrive
    reach_probability: float    # probability of ever reaching the terminal state
    reachable_states: int       # joint states the policy can visit from s0


def solve_team_optimum(game: GridGame, tolerance: float = 1e-12, max_iterations: int = 100_000,
                       model: JointModel | None = None) -> TeamOptimum:
    """Value iteration on the exact joint model (vectorized over all joint states)."""
    entries = game.num_joint_states * game.num_joint_actions * 2 ** game.num_robots
    if model is None:
        if entries > MAX_MODEL_ENTRIES:
            raise ValueError(f"the exact joint model would hold {entries:,} entries (limit {MAX_MODEL_ENTRIES:,}); "
                             "use a smaller grid or fewer robots for exact value iteration")
        model = game.joint_model()
    gamma, prob = game.discount, model.probability
    expected_reward = model.reward @ prob          # (S, A)
    value = np.zeros(game.num_joint_states)
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        q = expected_reward + gamma * (value[model.next_state] @ prob)
        new_value = q.max(axis=1)
        delta = np.max(np.abs(new_value - value))
        value = new_value
        if delta < tolerance:
            break
    q = expected_reward + gamma * (value[model.next_state] @ prob)
    # Ties go to the lowest joint action index, so the optimum's step count is reproducible.
    policy = np.argmax(q >= q.max(axis=1, keepdims=True) - 1e-12, axis=1)
    # Steps are counted over the states the greedy policy reaches from s0 only: elsewhere
    # (say, robots in the wrong order in a corridor) the terminal state may be unreachable.
    steps = evaluate_joint_policy(game, lambda s: int(policy[s])).expected_steps
    return TeamOptimum(value=value, policy=policy, start_value=float(value[game.start_state]),
                       expected_steps=float(steps), iterations=iterations)


def evaluate_joint_policy(game: GridGame, policy: Callable[[int], int], start: int | None = None,
                          tolerance: float = 1e-12, max_iterations: int = 1_000_000) -> PolicyEvaluation:
    """
    Evaluate a deterministic joint policy (joint state -> joint action index) exactly.

    The states reachable from ``start`` are found by search over the exact transitions;
    then V^pi, the probability of reaching the terminal state and the expected number of
    steps are solved on that set by fixed-point iteration, or by direct linear solves
    where the iteration converges too slowly (a policy that rarely arrives).
    """
    start = game.start_state if start is None else start
    index = {start: 0}
    order = [start]
    rows: list[list[tuple[float, int, float]]] = []
    k = 0
    while k < len(order):
        state = order[k]
        k += 1
        outcomes = []
        actions = game.decode_action(policy(state))
        for prob, nxt, rewards in game.transitions(state, actions):
            if nxt not in index:
                index[nxt] = len(order)
                order.append(nxt)
            outcomes.append((prob, index[nxt], sum(rewards) / len(rewards)))
        rows.append(outcomes)
    n_states = len(order)
    width = max(len(r) for r in rows)
    nxt = np.zeros((n_states, width), dtype=np.int64)
    prob = np.zeros((n_states, width))
    reward = np.zeros(n_states)
    for i, outcomes in enumerate(rows):
        for w, (p, j, r) in enumerate(outcomes):
            nxt[i, w] = j
            prob[i, w] = p
            reward[i] += p * r
    terminal_index = index.get(game.terminal_state)
    return evaluate_markov_chain(nxt, prob, reward, game.discount, terminal_index, tolerance, max_iterations)


#: A fixed point that has not converged after this many sweeps is replaced by a direct
#: solve when the chain is small enough (slowly leaking loops: a policy that rarely arrives).
ITERATIVE_SWEEPS = 20_000
#: Largest chain solved directly: a dense matrix over the states that can reach the
#: terminal state (128 MiB and about a second at 4,096 states, every joint state of two
#: robots on the paper's 8 x 8 grid).
DIRECT_SOLVE_STATES = 4_096


def evaluate_markov_chain(nxt: np.ndarray, prob: np.ndarray, reward: np.ndarray, gamma: float,
                          terminal_index: int | None, tolerance: float = 1e-12,
                          max_iterations: int = 1_000_000) -> PolicyEvaluation:
    """
    V, reach probability and expected steps from state 0 of a Markov chain.

    ``nxt[i, w]`` and ``prob[i, w]`` are the successors of state i and their probabilities
    (padding entries have probability 0), ``reward[i]`` the expected reward in state i,
    ``terminal_index`` the absorbing terminal state (None: not reachable).

    Fixed-point iterations first; a reach or step count that has not converged after
    :data:`ITERATIVE_SWEEPS` sweeps is solved directly (when the chain has at most
    :data:`DIRECT_SOLVE_STATES` states), else iterated on up to ``max_iterations``.
    """
    n_states = nxt.shape[0]
    value, _ = _fixed_point(lambda v: reward + gamma * (prob * v[nxt]).sum(axis=1), n_states,
                            tolerance, max_iterations)
    if terminal_index is None:
        return PolicyEvaluation(float(value[0]), float("inf"), 0.0, n_states)
    goal = np.zeros(n_states)
    goal[terminal_index] = 1.0
    direct = n_states <= DIRECT_SOLVE_STATES
    sweeps = min(max_iterations, ITERATIVE_SWEEPS) if direct else max_iterations

    def reach_step(x):
        out = (prob * x[nxt]).sum(axis=1)
        out[terminal_index] = 1.0
        return out

    # E[T 1{reach}]: g(s) = sum_s' p(s'|s) (reach(s') + g(s')), g = 0 at the terminal state;
    # divided by the reach probability it is the expected number of steps of the runs
    # that arrive (all of them when the policy arrives with probability 1).
    def steps_step(x):
        out = (prob * (reach[nxt] + x[nxt])).sum(axis=1)
        out[terminal_index] = 0.0
        return out

    reach, converged = _fixed_point(reach_step, n_states, 1e-13, sweeps, start_value=goal)
    if not converged and direct:
        reach, arrivals = _solve_reach_and_arrivals(nxt, prob, terminal_index)
    elif float(min(1.0, reach[0])) > 0.0:
        arrivals, converged = _fixed_point(steps_step, n_states, 1e-10, sweeps)
        if not converged and direct:
            reach, arrivals = _solve_reach_and_arrivals(nxt, prob, terminal_index)
    reach_probability = float(min(1.0, reach[0]))
    if reach_probability <= 0.0:
        return PolicyEvaluation(float(value[0]), float("inf"), 0.0, n_states)
    steps = float(arrivals[0]) / reach_probability
    return PolicyEvaluation(float(value[0]), steps, reach_probability, n_states)


def _solve_reach_and_arrivals(nxt: np.ndarray, prob: np.ndarray, terminal: int) -> tuple[np.ndarray, np.ndarray]:
    """
    Reach probability and E[T 1{reach}] of every state by direct linear solves.

    Only the states that can reach the terminal state enter the systems: on them the
    chain restricted away from the terminal state is transient, so I - P is invertible.
    Memory: one dense matrix over those states.
    """
    n_states = nxt.shape[0]
    edge = prob > 0.0
    can_reach = np.zeros(n_states, dtype=bool)
    can_reach[terminal] = True
    while True:         # backwards from the terminal state, one step per sweep
        grown = can_reach | (edge & can_reach[nxt]).any(axis=1)
        if np.array_equal(grown, can_reach):
            break
        can_reach = grown
    live = np.flatnonzero(can_reach)
    live = live[live != terminal]
    reach = np.zeros(n_states)
    reach[terminal] = 1.0
    arrivals = np.zeros(n_states)
    if live.size:
        position = np.full(n_states, -1, dtype=np.int64)
        position[live] = np.arange(live.size)
        rows = np.repeat(np.arange(live.size), nxt.shape[1])
        cols = position[nxt[live]].ravel()
        weights = prob[live].ravel()
        inside = cols >= 0
        system = np.eye(live.size)
        np.subtract.at(system, (rows[inside], cols[inside]), weights[inside])
        to_terminal = (prob[live] * (nxt[live] == terminal)).sum(axis=1)
        reach[live] = np.linalg.solve(system, to_terminal)
        arrivals[live] = np.linalg.solve(system, (prob[live] * reach[nxt[live]]).sum(axis=1))
    return reach, arrivals


def _fixed_point(update, size: int, tolerance: float, max_iterations: int,
                 start_value: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
    """
    Iterate ``update`` from ``start_value`` (zeros) until a sweep changes less than ``tolerance``.

    Return the last iterate and whether it converged.
    """
    x = np.zeros(size) if start_value is None else start_value
    for _ in range(max_iterations):
        new_x = update(x)
        if np.max(np.abs(new_x - x)) < tolerance:
            return new_x, True
        x = new_x
    return x, False
