"""Exact evaluation on the joint model (SPEC sections 1 and 5)."""

from __future__ import annotations

import numpy as np
import pytest

from liapq_ros.core.evaluation import evaluate_joint_policy, solve_team_optimum
from liapq_ros.core.game import GridGame

E, W, N, S = 0, 1, 2, 3
R, HIT, GAMMA = -0.04, -0.3, 0.9


def parallel_game(p: float) -> GridGame:
    """
    2 x 2: robot 0 (0,0) -> (1,0) on row 0, robot 1 (0,1) -> (1,1) on row 1.

    cells: 0 = (0,0), 1 = (1,0), 2 = (0,1), 3 = (1,1); s0 = 0 + 4 * 2 = 8, terminal = 1 + 4 * 3 = 13.
    """
    return GridGame(2, 2, ((0, 0), (0, 1)), ((1, 0), (1, 1)), success_probability=p)


@pytest.mark.parametrize("p", [1.0, 0.99, 0.8, 0.5])
def test_team_optimum_of_two_independent_robots_by_hand(p):
    # Both robots move E; they never interact. With q = 1 - p:
    #   one robot left: V1 = r + gamma q V1          => V1 = r / (1 - gamma q)
    #   both left:      V2 = r + gamma (2 p q V1 + q^2 V2)  => V2 = (r + 2 gamma p q V1) / (1 - gamma q^2)
    #   steps:          T1 = 1 / p,  T2 = (1 + 2 p q T1) / (1 - q^2) = (1 + 2 q) / (1 - q^2)
    game = parallel_game(p)
    q = 1.0 - p
    v1 = R / (1 - GAMMA * q)
    v2 = (R + 2 * GAMMA * p * q * v1) / (1 - GAMMA * q * q)
    t2 = (1 + 2 * q) / (1 - q * q)
    optimum = solve_team_optimum(game)
    assert game.start_state == 8 and game.terminal_state == 13
    assert optimum.start_value == pytest.approx(v2, abs=1e-10)
    assert optimum.expected_steps == pytest.approx(t2, abs=1e-8)
    assert optimum.value[game.encode_state([(1, 0), (0, 1)])] == pytest.approx(v1, abs=1e-10)
    assert optimum.value[game.terminal_state] == 0.0
    assert game.decode_action(int(optimum.policy[game.start_state])) == (E, E)


def test_parallel_game_exact_numbers_p08():
    # p = 0.8, q = 0.2: V1 = -0.04 / 0.82 = -0.048780487..., V2 = (-0.04 + 0.288 V1) / 0.964
    #   = (-0.04 - 0.014048780...) / 0.964 = -0.056067200...; T2 = 1.4 / 0.96 = 1.458333...
    optimum = solve_team_optimum(parallel_game(0.8))
    assert round(optimum.start_value, 9) == round((-0.04 + 0.288 * (-0.04 / 0.82)) / 0.964, 9)
    assert optimum.start_value == pytest.approx(-0.0560672, abs=1e-7)
    assert optimum.expected_steps == pytest.approx(1.4583333333, abs=1e-8)


@pytest.mark.parametrize("p", [0.99, 0.8])
def test_team_optimum_of_a_train_by_hand(p):
    # 3 x 2 grid: robot 0 at (0,0) -> (1,0), robot 1 at (1,0) -> (2,0). q = 1 - p.
    # From B = ((0,0), (2,0)) robot 0 moves alone: V_B = r / (1 - gamma q), T_B = 1 / p.
    # In s0 the two candidate plans are (detours through row 1 only cost more steps)
    #  (a) both move E (a train): p^2 terminal; p q robot 0 runs into the staying robot 1
    #      (collision, stay, reward -0.3); q p -> B; q^2 stay.
    #      V_a = (r (1 - p q) + p q HIT + gamma p q V_B) / (1 - gamma q)
    #  (b) robot 0 waits (bumps W or S), robot 1 moves: V_b = (r + gamma p V_B) / (1 - gamma q).
    # p = 0.99: V_a = -0.0433235..., V_b = -0.0766535... -> (a), T_a = (1 + q) / (1 - q) = 1.0202...
    # p = 0.8:  V_a = -0.1080785..., V_b = -0.0916121... -> (b), T_b = 1 / p + T_B = 2 / p = 2.5
    game = GridGame(3, 2, ((0, 0), (1, 0)), ((1, 0), (2, 0)), success_probability=p)
    q = 1.0 - p
    v_b_state = R / (1 - GAMMA * q)
    v_a = (R * (1 - p * q) + p * q * HIT + GAMMA * p * q * v_b_state) / (1 - GAMMA * q)
    v_b = (R + GAMMA * p * v_b_state) / (1 - GAMMA * q)
    optimum = solve_team_optimum(game)
    assert optimum.start_value == pytest.approx(max(v_a, v_b), abs=1e-10)
    assert optimum.value[game.encode_state([(0, 0), (2, 0)])] == pytest.approx(v_b_state, abs=1e-10)
    actions = game.decode_action(int(optimum.policy[game.start_state]))
    if p == 0.99:
        assert v_a == pytest.approx(-0.0433235, abs=1e-7) and v_b == pytest.approx(-0.0766535, abs=1e-7)
        assert actions == (E, E)
        assert optimum.expected_steps == pytest.approx((1 + q) / (1 - q), abs=1e-8)
    else:
        assert v_a == pytest.approx(-0.1080785, abs=1e-7) and v_b == pytest.approx(-0.0916121, abs=1e-7)
        assert actions[1] == E and actions[0] in (W, S)
        assert optimum.expected_steps == pytest.approx(2 / p, abs=1e-8)


def brute_force_value_iteration(game: GridGame, sweeps: int = 400) -> np.ndarray:
    """V* from game.transitions (the scalar rules), independent of JointModel."""
    S, A = game.num_joint_states, game.num_joint_actions
    P = np.zeros((S, A, S))
    reward = np.zeros((S, A))
    for s in range(S):
        for a in range(A):
            for p, n, r in game.transitions(s, game.decode_action(a)):
                P[s, a, n] += p
                reward[s, a] += p * sum(r) / len(r)
    value = np.zeros(S)
    for _ in range(sweeps):
        value = (reward + game.discount * P @ value).max(axis=1)
    return value


def test_team_optimum_agrees_with_brute_force_value_iteration():
    for game in (GridGame(3, 3, ((0, 0), (2, 0)), ((2, 0), (0, 0)), obstacles=frozenset({(1, 1)}),
                          success_probability=0.8),
                 GridGame(3, 2, ((0, 0), (2, 0)), ((2, 1), (0, 1)), success_probability=0.7,
                          collision_reward=-1.0)):
        optimum = solve_team_optimum(game)
        assert np.allclose(optimum.value, brute_force_value_iteration(game), atol=1e-11)
        assert np.all(optimum.value <= 0.0)


@pytest.mark.parametrize("p, value, steps", [(0.99, -0.27711, 11.211), (0.8, -0.31412, 14.764)])
def test_paper_scenario(p, value, steps):
    game = GridGame(8, 8, ((0, 0), (7, 0)), ((7, 4), (0, 4)), success_probability=p,
                    step_reward=-0.04, collision_reward=-0.3, discount=0.9)
    optimum = solve_team_optimum(game)
    assert round(optimum.start_value, 5) == value
    assert round(optimum.expected_steps, 3) == steps


def test_optimal_policy_evaluates_to_the_optimum():
    game = GridGame(3, 3, ((0, 0), (2, 0)), ((2, 0), (0, 0)), success_probability=0.8)
    optimum = solve_team_optimum(game)
    evaluation = evaluate_joint_policy(game, lambda s: int(optimum.policy[s]))
    assert evaluation.start_value == pytest.approx(optimum.start_value, abs=1e-10)
    assert evaluation.expected_steps == pytest.approx(optimum.expected_steps, abs=1e-6)
    assert evaluation.reach_probability == pytest.approx(1.0, abs=1e-12)


def test_a_policy_that_never_arrives():
    # Both robots bump a wall forever (robot 0 south, robot 1 north): V = r / (1 - gamma)
    # = -0.4, never arrives, only s0 is visited.
    game = parallel_game(0.8)
    evaluation = evaluate_joint_policy(game, lambda s: game.encode_action([S, N]))
    assert evaluation.start_value == pytest.approx(R / (1 - GAMMA), abs=1e-9)
    assert evaluation.start_value == pytest.approx(-0.4, abs=1e-9)
    assert evaluation.reach_probability == 0.0
    assert evaluation.expected_steps == float("inf")
    assert evaluation.reachable_states == 1


def test_a_policy_that_arrives_with_probability_below_one_by_hand():
    # parallel_game, p = 0.8, q = 0.2. Robot 0 gives up (bumps S) once robot 1 is on its
    # goal without it; robot 1 always moves E until it arrives.
    #   A = (1, 2): robot 0 arrived, robot 1 moves: reach 1, V_A = r / (1 - gamma q), T_A = 1 / p
    #   trap = (0, 3): V = r / (1 - gamma), reach 0
    #   s0:  P = p^2 + p q + q^2 P                    => P = p / (1 - q^2) = 1 / (1 + q) = 0.8333...
    #        V0 = r + gamma (p q V_A + q p V_trap + q^2 V0)
    #        G0 = E[T 1{reach}] = p^2 + p q (1 + T_A) + q^2 (P + G0),  steps = G0 / P
    game = parallel_game(0.8)
    p, q = 0.8, 0.2

    def policy(state):
        c0, c1 = game.robot_cells(state)
        a0 = E if (c0 == 0 and c1 == 2) else S
        a1 = E if c1 == 2 else N
        return game.encode_action([a0, a1])

    v_a = R / (1 - GAMMA * q)
    v_trap = R / (1 - GAMMA)
    v0 = (R + GAMMA * (p * q * v_a + q * p * v_trap)) / (1 - GAMMA * q * q)
    reach = p / (1 - q * q)
    g0 = (p * p + p * q * (1 + 1 / p) + q * q * reach) / (1 - q * q)
    evaluation = evaluate_joint_policy(game, policy)
    assert evaluation.reach_probability == pytest.approx(reach, abs=1e-10)
    assert evaluation.reach_probability == pytest.approx(1 / 1.2, abs=1e-10)
    assert evaluation.start_value == pytest.approx(v0, abs=1e-10)
    assert evaluation.expected_steps == pytest.approx(g0 / reach, abs=1e-7)
    assert evaluation.reachable_states == 4      # s0, A, trap, terminal


def test_any_policy_is_no_better_than_the_optimum():
    game = GridGame(3, 2, ((0, 0), (2, 0)), ((2, 1), (0, 1)), success_probability=0.8)
    optimum = solve_team_optimum(game)
    rng = np.random.default_rng(0)
    for _ in range(20):
        table = rng.integers(game.num_joint_actions, size=game.num_joint_states)
        evaluation = evaluate_joint_policy(game, lambda s: int(table[s]))
        assert evaluation.start_value <= optimum.start_value + 1e-12
        assert 0.0 <= evaluation.reach_probability <= 1.0


def test_expected_steps_of_the_optimum_ignore_states_it_never_visits():
    # 4 x 1 corridor, p = 1: robot 0 at 0 -> 1, robot 1 at 3 -> 2: one joint step (E, W).
    # Joint states with robot 0 to the right of robot 1 can never reach the terminal state
    # (robots cannot pass in a corridor), but s0 never leads there: the optimum arrives in
    # exactly 1 step, so expected_steps must be 1, not inf. (While this fails the test takes
    # several seconds: the step iteration runs its full 1e6 iterations.)
    game = GridGame(4, 1, ((0, 0), (3, 0)), ((1, 0), (2, 0)), success_probability=1.0)
    optimum = solve_team_optimum(game)
    assert optimum.start_value == pytest.approx(R, abs=1e-12)
    evaluation = evaluate_joint_policy(game, lambda s: int(optimum.policy[s]))
    assert evaluation.expected_steps == 1.0
    assert optimum.expected_steps == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("p", [1e-3, 1e-4])
def test_a_policy_that_arrives_very_slowly_is_evaluated_exactly(p):
    # The optimum of parallel_game with a tiny success probability: the fixed-point
    # iterations for the reach probability and the steps would need ~30 / p sweeps (the
    # increments shrink like q^k); the evaluator solves these chains directly instead.
    game = parallel_game(p)
    q = 1.0 - p
    v1 = R / (1 - GAMMA * q)
    v2 = (R + 2 * GAMMA * p * q * v1) / (1 - GAMMA * q * q)
    t2 = (1 + 2 * q) / (1 - q * q)
    evaluation = evaluate_joint_policy(game, lambda s: game.encode_action([E, E]))
    assert evaluation.start_value == pytest.approx(v2, abs=1e-10)
    assert evaluation.reach_probability == pytest.approx(1.0, abs=1e-9)
    assert evaluation.expected_steps == pytest.approx(t2, rel=1e-9)
    assert evaluation.reachable_states == 4


def test_direct_and_iterative_evaluations_agree():
    # Random policies on a small game, some that arrive, some that do not: the direct
    # solve gives what the fixed-point iterations converge to.
    from liapq_ros.core import evaluation as ev

    game = GridGame(3, 2, ((0, 0), (2, 0)), ((2, 1), (0, 1)), success_probability=0.8)
    optimum = solve_team_optimum(game)
    rng = np.random.default_rng(1)
    compared = 0
    for _ in range(30):
        # The optimum, with a random joint action in about a third of the states.
        table = np.where(rng.random(game.num_joint_states) < 0.3,
                         rng.integers(game.num_joint_actions, size=game.num_joint_states), optimum.policy)
        iterative = evaluate_joint_policy(game, lambda s: int(table[s]))
        if iterative.reach_probability == 0.0:
            continue
        index, nxt, prob, reward, terminal = _chain_of(game, table)
        reach, arrivals = ev._solve_reach_and_arrivals(nxt, prob, terminal)
        assert reach[0] == pytest.approx(iterative.reach_probability, abs=1e-11)
        assert arrivals[0] / reach[0] == pytest.approx(iterative.expected_steps, abs=1e-7)
        compared += 1
    assert compared >= 10


def _chain_of(game, table):
    """Return the Markov chain of a joint policy table, in evaluate_joint_policy's state order."""
    start = game.start_state
    index, order, rows = {start: 0}, [start], []
    k = 0
    while k < len(order):
        state = order[k]
        k += 1
        outcomes = []
        for prob, nxt, rewards in game.transitions(state, game.decode_action(int(table[state]))):
            if nxt not in index:
                index[nxt] = len(order)
                order.append(nxt)
            outcomes.append((prob, index[nxt], sum(rewards) / len(rewards)))
        rows.append(outcomes)
    width = max(len(r) for r in rows)
    nxt = np.zeros((len(order), width), dtype=np.int64)
    prob = np.zeros((len(order), width))
    reward = np.zeros(len(order))
    for i, outcomes in enumerate(rows):
        for w, (p, j, r) in enumerate(outcomes):
            nxt[i, w], prob[i, w] = j, p
            reward[i] += p * r
    return index, nxt, prob, reward, index[game.terminal_state]


def test_the_cached_team_optimum_of_reproduce_tells_games_apart_by_their_walls():
    # config/corridor.yaml and the variant corridor-L5-p0.95-side1 differ only in their walls;
    # a cache key without them gave the variant the corridor's V* (0.023 too high).
    from liapq_ros.experiments.coordination import config_game, variant_games
    from liapq_ros.experiments.runs import team_optimum

    corridor = config_game("corridor")
    variant = {v.name: v.game for v in variant_games()}["corridor-L5-p0.95-side1"]
    assert (corridor.width, corridor.height, corridor.starts, corridor.success_probability) == \
        (variant.width, variant.height, variant.starts, variant.success_probability)
    assert corridor.obstacles != variant.obstacles
    for game in (corridor, variant, corridor):
        assert team_optimum(game).start_value == solve_team_optimum(game).start_value
    assert team_optimum(variant).start_value == pytest.approx(-0.311752, abs=1e-6)
    assert team_optimum(corridor).start_value == pytest.approx(-0.289025, abs=1e-6)
