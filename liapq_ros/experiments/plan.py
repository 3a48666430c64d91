"""
Which runs ``liapq reproduce`` makes: the figures, the side studies, their budgets.

Every budget is here, in one place, and the report prints them. ``quick`` keeps the same
structure with 3 seeds, small budgets and fewer settings, so that it finishes in a couple
of minutes (CI and a first look); its numbers are not a reproduction.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from .coordination import (ABLATIONS, CONFIDENCE, CONFIDENCE_SCENARIOS, CONFIG_SCENARIOS, RULES, WITHOUT_WIDTHS,
                           config_game, coordination_spec, rule_name, variant_games)
from .runs import RunSpec, with_seed

P_FIGURE = {"2": 0.99, "3": 0.8}
EPSILONS = (0.1, 0.01)

#: The defaults of the ambiguous readings (SPEC section 5) and the one-factor-at-a-time
#: alternatives of the sensitivity sweep: (parameter, label, alternative values).
DEFAULTS = {"learning_rate_decay": 2.0, "smoothing": 0.1, "discount": 0.9, "learning_rate": 0.5}
SWEEP_FACTORS = (
    ("learning_rate_decay", "τ", (20.0, 200.0)),
    ("smoothing", "μ", (0.01,)),
    ("discount", "γ", (0.8, 0.95)),
    ("learning_rate", "α0", (0.05,)),
)


@dataclass(frozen=True)
class Plan:
    quick: bool
    probabilities: tuple[float, ...]
    seeds: tuple[int, ...]
    iapq_trials: int                 # IAPQ's trial budget (it has no stopping rule)
    liapq_max_trials: int            # a safety cap on LIAPQ (reported when hit)
    liapq_max_iterations: int
    apq_seeds: tuple[int, ...]
    apq_max_iterations: int          # APQ and its IAPQ comparison share the figures' IAPQ runs
    iql_seeds: tuple[int, ...]
    iql_trials: int
    sweep_seeds: tuple[int, ...]
    sweep_variants: tuple[tuple[str, str, float], ...]   # (parameter, label, value)
    sweep_iapq_trials: int
    sweep_liapq_max_trials: int
    sweep_epsilons_p08: tuple[float, ...]  # LIAPQ epsilons of the sweep at p = 0.8
    scale_cases: tuple[tuple[int, int, int], ...]      # (width, height, robots)
    scale_seeds: tuple[int, ...]
    scale_max_trials: int
    scale_max_iterations: int
    scale_max_wall_time: float
    checkpoints_per_decade: int
    scale_max_iterations_3: int = 0   # the iteration cap of the three-robot scale runs
    sweep_liapq_max_iterations: int = 0
    scale_seeds_large: tuple[int, ...] = ()   # seeds of the scale cases above 8 x 8 or with 3 robots
    deployment_episodes: int = 200    # deployment episodes after every run (SPEC section 6)
    coordination_scenarios: tuple[str, ...] = ()      # config/<name>.yaml games of the coordination study
    coordination_seeds: tuple[int, ...] = ()
    coordination_seeds_large: tuple[int, ...] = ()    # seeds of the three-robot scenario
    # the settings run on the three-robot scenario (empty: all of them); see make_plan
    coordination_settings_large: tuple[str, ...] = ()
    coordination_iapq_trials: int = 30_000
    coordination_max_trials: int = 1_000_000          # LIAPQ's safety caps
    coordination_max_iterations: int = 3_000_000
    coordination_variants: tuple[str, ...] = ()       # names of experiments.coordination.variant_games()
    paper_rule_seeds: tuple[int, ...] = ()            # the figures' LIAPQ runs again, with the paper's rule
    width: int = 8                    # the figures' scenario (quick: a 4 x 4 version)
    height: int = 8
    starts: tuple[tuple[int, int], ...] = ((0, 0), (7, 0))
    goals: tuple[tuple[int, int], ...] = ((7, 4), (0, 4))

    @property
    def scenario_text(self) -> str:
        route = ", ".join(f"robot {j} {s} → {g}" for j, (s, g) in enumerate(zip(self.starts, self.goals)))
        return f"{self.width} × {self.height} grid, no obstacles, {route}"


def make_plan(quick: bool, figure: str, seeds: int, sweep: bool = False) -> Plan:
    """Return the plan; ``sweep``: the full plan includes the sensitivity sweep (quick always does)."""
    probabilities = tuple(P_FIGURE[f] for f in ("2", "3") if figure in (f, "all"))
    variants = tuple((param, label, value) for param, label, values in SWEEP_FACTORS for value in values)
    if quick:
        # The paper's crossing on a 4 x 4 grid, where LIAPQ halts within seconds, so that
        # every part of the tooling (halts, speed-ups, caps) is exercised.
        n = max(1, min(seeds, 3))
        return Plan(
            quick=True, probabilities=probabilities, seeds=tuple(range(1, n + 1)),
            iapq_trials=3000, liapq_max_trials=30_000, liapq_max_iterations=60_000,
            apq_seeds=(1,), apq_max_iterations=15_000, iql_seeds=(1,), iql_trials=3000,
            sweep_seeds=(1,), sweep_variants=(("learning_rate_decay", "τ", 20.0),), sweep_iapq_trials=1000,
            sweep_liapq_max_trials=30_000, sweep_epsilons_p08=(0.1,),
            scale_cases=((4, 4, 2), (5, 5, 2), (4, 4, 3)), scale_seeds=(1,), scale_max_trials=30_000,
            scale_max_iterations=40_000, scale_max_iterations_3=8_000, scale_max_wall_time=60.0,
            checkpoints_per_decade=6, sweep_liapq_max_iterations=60_000, width=4, height=4,
            starts=((0, 0), (3, 0)), goals=((3, 2), (0, 2)), deployment_episodes=20,
            coordination_scenarios=("pocket",), coordination_seeds=(1, 2), coordination_iapq_trials=2000,
            coordination_max_trials=30_000, coordination_max_iterations=100_000,
            coordination_variants=("pocket-L6-x4-p0.99",), paper_rule_seeds=(1,))
    return Plan(
        quick=False, probabilities=probabilities, seeds=tuple(range(1, max(1, seeds) + 1)),
        iapq_trials=30_000, liapq_max_trials=1_000_000, liapq_max_iterations=3_000_000,
        apq_seeds=(1, 2, 3), apq_max_iterations=300_000, iql_seeds=(1, 2, 3), iql_trials=30_000,
        # The sensitivity sweep only with --sweep (54 runs, ~45 CPU-minutes with the default rule).
        sweep_seeds=(1, 2, 3), sweep_variants=variants if sweep else (), sweep_iapq_trials=10_000,
        sweep_liapq_max_trials=1_000_000, sweep_epsilons_p08=(),
        scale_cases=((4, 4, 2), (6, 6, 2), (8, 8, 2), (12, 12, 2), (16, 16, 2),
                     (4, 4, 3), (6, 6, 3), (8, 8, 3)),
        scale_seeds=(1, 2), scale_seeds_large=(1,), scale_max_trials=1_000_000, scale_max_iterations=500_000,
        scale_max_iterations_3=150_000, scale_max_wall_time=900.0, checkpoints_per_decade=12,
        sweep_liapq_max_iterations=1_000_000,
        coordination_scenarios=CONFIG_SCENARIOS, coordination_seeds=tuple(range(1, max(1, seeds) + 1)),
        # Cut for compute (2 cores): with three robots LIAPQ's default rule runs on all seeds
        # (~2.5 CPU-minutes a run at eps = 0.1, ~5 at 0.01), IAPQ, IQL and the paper's rule not
        # (IAPQ's and IQL's budgets take ~5 CPU-minutes each); the paper scenario's runs with
        # the paper's rule (the "before" of the default rule) take 3 seeds.
        coordination_settings_large=("liapq-eps0.1", "liapq-eps0.01"),
        coordination_variants=tuple(v.name for v in variant_games()), paper_rule_seeds=(1, 2, 3))


def paper_spec(group: str, setting: str, algorithm: str, p: float, plan: Plan, **kwargs) -> RunSpec:
    base = RunSpec(key="", group=group, setting=setting, algorithm=algorithm, seed=0, success_probability=p,
                   width=plan.width, height=plan.height, starts=plan.starts, goals=plan.goals,
                   checkpoints_per_decade=plan.checkpoints_per_decade)
    return replace(base, **kwargs)


def p_label(p: float) -> str:
    return f"p{p:g}"


def liapq_name(eps: float) -> str:
    return f"liapq-eps{eps:g}"


def scale_layout(width: int, height: int, robots: int):
    """
    Return the starts and goals of the scale study: the paper's crossing, stretched to the grid.

    A third robot crosses both paths vertically in the middle column.
    """
    gy = height // 2
    starts = [(0, 0), (width - 1, 0)]
    goals = [(width - 1, gy), (0, gy)]
    if robots >= 3:
        mid = width // 2
        starts.append((mid, height - 1))
        goals.append((mid, 0))
    return tuple(starts), tuple(goals)


def build_runs(plan: Plan) -> list[RunSpec]:
    specs: list[RunSpec] = []

    def add(spec: RunSpec, seeds) -> None:
        specs.extend(with_seed(spec, s) for s in seeds)

    for p in plan.probabilities:
        pl = p_label(p)
        # Figures 2 and 3
        add(paper_spec("figures", f"{pl}/iapq", "iapq", p, plan, max_trials=plan.iapq_trials), plan.seeds)
        for eps in EPSILONS:
            add(paper_spec("figures", f"{pl}/{liapq_name(eps)}", "liapq", p, plan, epsilon=eps,
                           max_trials=plan.liapq_max_trials, max_iterations=plan.liapq_max_iterations), plan.seeds)
        # Initialization gain: APQ (uniform Q = 0) against the figures' IAPQ runs
        add(paper_spec("apq", f"{pl}/apq", "apq", p, plan, max_trials=plan.iapq_trials,
                       max_iterations=plan.apq_max_iterations), plan.apq_seeds)
        # Independent learners (the reference point)
        add(paper_spec("iql", f"{pl}/iql", "iql", p, plan, max_trials=plan.iql_trials), plan.iql_seeds)
        # Sensitivity sweep, one factor at a time around the defaults (IAPQ only at p = 0.99,
        # where the speed-up is compared)
        for param, label, value in plan.sweep_variants:
            variant = f"{param}={value:g}"
            if p == 0.99:
                add(paper_spec("sweep", f"{variant}/{pl}/iapq", "iapq", p, plan, max_trials=plan.sweep_iapq_trials,
                               **{param: value}), plan.sweep_seeds)
            epsilons = EPSILONS if p == 0.99 else plan.sweep_epsilons_p08
            for eps in epsilons:
                add(paper_spec("sweep", f"{variant}/{pl}/{liapq_name(eps)}", "liapq", p, plan, epsilon=eps,
                               max_trials=plan.sweep_liapq_max_trials,
                               max_iterations=plan.sweep_liapq_max_iterations,
                               **{param: value}), plan.sweep_seeds)
    if 0.99 in plan.probabilities:
        for width, height, robots in plan.scale_cases:
            starts, goals = scale_layout(width, height, robots)
            spec = RunSpec(key="", group="scale", setting=f"{width}x{height}-n{robots}/liapq-eps0.1",
                           algorithm="liapq", seed=0, width=width, height=height, starts=starts, goals=goals,
                           success_probability=0.99, epsilon=0.1, max_trials=plan.scale_max_trials,
                           max_iterations=plan.scale_max_iterations if robots == 2 else plan.scale_max_iterations_3,
                           max_wall_time=plan.scale_max_wall_time,
                           checkpoints_per_decade=0)
            large = robots > 2 or width * height > 64
            add(spec, plan.scale_seeds_large if large and plan.scale_seeds_large else plan.scale_seeds)
    if plan.probabilities == tuple(P_FIGURE.values()):     # --figure all: the coordination study too
        specs.extend(coordination_runs(plan))
    for p in plan.probabilities:
        for eps in EPSILONS:        # the figures' LIAPQ runs with the paper's rule, for before/after
            add(paper_spec("figures-paper-rule", f"{p_label(p)}/{liapq_name(eps)}", "liapq", p, plan, epsilon=eps,
                           max_trials=plan.liapq_max_trials, max_iterations=plan.liapq_max_iterations,
                           **RULES["paper"]), plan.paper_rule_seeds)
    specs = [replace(spec, deployment_episodes=plan.deployment_episodes) for spec in specs]
    keys = [s.key for s in specs]
    assert len(keys) == len(set(keys)), "run keys must be unique"
    return specs


def coordination_runs(plan: Plan) -> list[RunSpec]:
    """Return the coordination study's runs (``experiments/coordination.py``): scenarios, variants, ablation."""
    specs: list[RunSpec] = []
    budget = dict(max_trials=plan.coordination_max_trials, max_iterations=plan.coordination_max_iterations)
    for name in plan.coordination_scenarios:
        game = config_game(name)
        seeds = plan.coordination_seeds_large if game.num_robots > 2 and plan.coordination_seeds_large else \
            plan.coordination_seeds
        base = dict(checkpoints_per_decade=plan.checkpoints_per_decade)
        # Three robots: 64 joint actions a state, each step costs more; IAPQ's fixed budget is smaller.
        # LIAPQ keeps the whole cap: with the confidence widths the three-robot door at eps = 0.01
        # halted after 1,549,450 iterations (seed 1), above half of it.
        trials = plan.coordination_iapq_trials if game.num_robots == 2 else plan.coordination_iapq_trials // 3
        caps = dict(budget)
        runs = [("iapq", "iapq", dict(max_trials=trials)), ("iql", "iql", dict(max_trials=trials))]
        for eps in EPSILONS:
            for rule in ("default", "paper"):
                runs.append((f"{liapq_name(eps)}{rule_name(rule)}", "liapq", dict(epsilon=eps, **RULES[rule], **caps)))
        if game.num_robots > 2 and plan.coordination_settings_large:
            runs = [run for run in runs if run[0] in plan.coordination_settings_large]
        for label, algorithm, extra in runs:
            spec = coordination_spec("coordination", f"{name}/{label}", algorithm, game, **base, **extra)
            picture = label in ("liapq-eps0.1", "liapq-eps0.1-paper")      # seed 1's team is drawn
            specs.extend(replace(with_seed(spec, s), team_picture=picture and s == seeds[0]) for s in seeds)
        if name in ABLATIONS:
            for label, rule in ABLATIONS[name].items():
                spec = coordination_spec("coordination-ablation", f"{name}/{label}", "liapq", game, epsilon=0.1,
                                         checkpoints_per_decade=0, **rule, **budget)
                specs.extend(with_seed(spec, s) for s in plan.coordination_seeds)
        if name in CONFIDENCE_SCENARIOS:
            for eps in EPSILONS:
                spec = coordination_spec("coordination-confidence", f"{name}/{liapq_name(eps)}{WITHOUT_WIDTHS}",
                                         "liapq", game, epsilon=eps, confidence=CONFIDENCE, checkpoints_per_decade=0,
                                         **budget)
                specs.extend(with_seed(spec, s) for s in plan.coordination_seeds)
    variants = {v.name: v.game for v in variant_games()}
    for name in plan.coordination_variants:
        for eps, rule in ((0.1, "default"), (0.01, "default"), (0.1, "paper")):
            spec = coordination_spec("coordination-variants", f"{name}/{liapq_name(eps)}{rule_name(rule)}", "liapq",
                                     variants[name], epsilon=eps, checkpoints_per_decade=0, **RULES[rule], **budget)
            specs.extend(with_seed(spec, s) for s in plan.coordination_seeds)
    return specs


def estimated_cost(spec: RunSpec) -> float:
    """
    Return a run's rough cost in CPU-seconds: the longest runs start first, and it gives the time left.

    Medians per kind of run of a full reproduction's times on the 2-core machine (docs/data/runs.csv
    of 2026-12-22, 2026-12-23's three-robot runs, 2026-12-24's with the team learner); a run may
    take a third to three times the median of its kind. ``liapq reproduce``'s "~N min left" is the
    cost of the runs left, scaled by the pace so far.
    """
    states = spec.joint_states
    if spec.group.startswith("coordination"):
        if spec.num_robots > 2:         # the three-robot door
            if spec.algorithm != "liapq":
                return 250.0
            if spec.coordination == "team":     # ~150 s at epsilon 0.1, ~630-800 s at 0.01 (2026-12-24)
                return 35.0 / spec.epsilon ** 0.65
            return 77.0 / spec.epsilon ** 0.38  # adaptive play: ~185 s at epsilon 0.1, ~440 s at 0.01
        if spec.algorithm == "liapq":   # ~7 s (epsilon 0.1), ~17 s (0.01) per 1000 joint states
            return 3.0 / spec.epsilon ** 0.38 * states / 1000
        return (67.0 if spec.algorithm == "iapq" else 87.0) * states / 1000     # a trial budget
    if spec.group == "scale":
        return (spec.max_iterations or 1e6) / 1e5 * (2.0 if spec.num_robots == 2 else 17.0)
    if spec.algorithm == "liapq":
        # The paper's grid. Adaptive play: ~28 s (p 0.99, epsilon 0.1) to ~270 s (p 0.8, 0.01). The team
        # learner's (the default's) runs grow faster with 1/epsilon: at p 0.8 ~95-190 s at epsilon 0.1,
        # ~515-620 s at 0.01 (1.7M iterations; 2026-12-24's reproduction).
        exponent = 0.74 if spec.coordination == "team" else 0.45
        cost = 9.8 / 0.1 ** 0.45 * (spec.epsilon / 0.1) ** -exponent
        cost *= (3.5 if spec.success_probability < 0.9 else 1.0) * states / 4096
        if spec.smoothing < 0.1:
            cost *= 5
        return cost
    if spec.algorithm == "apq":
        return 24.0 * spec.max_iterations / 1e5
    return (9.4 if spec.algorithm == "iapq" else 7.7) * spec.max_trials / 1e4 * states / 4096
