"""
The coordination section of ``results.md``: corridors, doors and pockets (``coordination.py``).

Every number is computed from the runs' outcomes. A run is *good* when it halted by the
stopping rule and its learned team is what SPEC section 6 calls deployable, within eps:
V^pi(s0) >= V*(s0) - eps, frozen P(reach) >= 0.99 and deployment success >= 0.99.
"""

from __future__ import annotations

import math
from typing import Sequence

from .analysis import GOOD_REACH, SettingStats, median, quality_match
from .coordination import ABLATIONS, CONFIDENCE_SCENARIOS, RULES, WITHOUT_WIDTHS, config_game, variant_games
from .runs import RunOutcome, team_picture_name

DEFAULT_RULE = RULES["default"]

GOOD_DEPLOYMENT = 0.99


def deployment_rate(run: RunOutcome) -> float:
    """Return the run's deployment success rate (NaN if not measured)."""
    return run.deployment["success_rate"] if run.deployment else math.nan


def is_good(run: RunOutcome) -> bool:
    """
    Tell whether a run left a deployable team within its epsilon (LIAPQ: and halted by itself).

    IAPQ and IQL have no stopping rule: their team after the budget is judged.
    """
    gap_ok = run.v_star is None or run.v_pi >= run.v_star - run.spec.epsilon - 1e-12
    halted = run.halted or run.spec.algorithm != "liapq"
    return bool(halted and gap_ok and run.reach_probability_pi >= GOOD_REACH
                and deployment_rate(run) >= GOOD_DEPLOYMENT)


def _n(flags) -> str:
    flags = list(flags)
    return f"{sum(flags)}/{len(flags)}"


def _int(x) -> str:
    if isinstance(x, float) and not math.isfinite(x):
        return "n/a"
    return f"{round(x):,}" if not hasattr(x, "bound") else f"> {round(x.bound):,}"


def _f(x, digits=4) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def _median(values) -> float:
    values = sorted(v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v)))
    if not values:
        return math.nan
    n = len(values)
    return 0.5 * (values[(n - 1) // 2] + values[n // 2])


def setting_row(label: str, stats: SettingStats) -> str:
    """Return one table row: what a setting's seeds did."""
    runs = stats.runs
    labeled = stats.algorithm == "liapq"
    gaps = [r.v_star - r.v_pi for r in runs if r.v_star is not None]
    halted = _n(r.halted for r in runs) if labeled else "(budget)"
    steps = [r.deployment["mean_steps"] for r in runs if r.deployment and r.deployment["mean_steps"] is not None]
    return (f"| {label} | {halted} | {_int(_median([r.trials for r in runs]))} "
            f"| {_int(_median([r.iterations for r in runs]))} | {_int(_median([r.verification_steps for r in runs]))} "
            f"| {_f(_median(gaps))} / {_f(max(gaps) if gaps else math.nan)} "
            f"| {_n(r.v_star is None or r.v_pi >= r.v_star - r.spec.epsilon - 1e-12 for r in runs)} "
            f"| {_n(r.reach_probability_pi >= GOOD_REACH for r in runs)} "
            f"| {_n(deployment_rate(r) >= GOOD_DEPLOYMENT for r in runs)} | {_f(_median(steps), 2)} "
            f"| **{_n(is_good(r) for r in runs)}** |")


TABLE_HEAD = ("| setting | halted | trials | iterations | verification steps | V* − V^π median / max "
              "| within ε | P(reach) ≥ 0.99 | deployed ≥ 0.99 | deployed steps | good |",
              "|---|---|---|---|---|---|---|---|---|---|---|")


def seed_rows(stats: SettingStats) -> list[str]:
    """Return the per-seed rows of a setting (inside a details block)."""
    out = []
    for r in sorted(stats.runs, key=lambda r: r.spec.seed):
        gap = None if r.v_star is None else r.v_star - r.v_pi
        dep = r.deployment or {}
        out.append(f"| {stats.setting} | {r.spec.seed} | {r.halt_reason} | {r.trials:,} | {r.iterations:,} "
                   f"| {r.verification_trials} ({r.verification_failures} failed) | {_f(r.v_pi, 5)} | {_f(gap)} "
                   f"| {_f(r.reach_probability_pi, 4)} | {_f(dep.get('success_rate'), 3)} "
                   f"| {_f(dep.get('mean_steps'), 2)} | {'yes' if is_good(r) else 'no'} |")
    return out


def coordination_section(groups: dict, plan, figures_dir_name: str = "figures") -> list[str]:
    """Return the lines of the coordination section (empty when the plan has none)."""
    coordination = {setting: st for (group, setting), st in groups.items() if group == "coordination"}
    if not coordination:
        return []
    L: list[str] = []
    add = L.append
    add("## Coordination: corridors, doors and pockets")
    add("")
    add("The paper's open grid needs little coordination. These games do: a one-cell corridor two robots pass in "
        "opposite directions, a wall with a door, three robots through one door, a corridor with one side pocket "
        "(`config/corridor.yaml`, `door.yaml`, `door_three_robots.yaml`, `pocket.yaml`). LIAPQ runs with the "
        f"defaults (`coordination: {DEFAULT_RULE['coordination']}`: every learner learns the team's Q over joint "
        "actions and plays its part of the joint action a shared convention picks; Bellman-error labeling, "
        f"`labeling: {DEFAULT_RULE['labeling']}`; {DEFAULT_RULE['verification_trials']} verification trials with "
        f"the learners' value check, `verification_trials: {DEFAULT_RULE['verification_trials']}`, "
        f"`verification_value_check: {str(DEFAULT_RULE['verification_value_check']).lower()}`) and with the "
        "paper's rule (`-paper`: `coordination: adaptive_play`, `labeling: paper`, `verification_trials: 0`); IAPQ "
        "(with the default coordination) and the independent learners (IQL) run for a trial budget. Why the "
        "paper's rule certifies teams that never arrive, and what each part of the default does: "
        "[coordination.md](coordination.md).")
    add("")
    add(f"A run is **good** when it halted by its stopping rule, V^π(s0) ≥ V*(s0) − ε, the frozen greedy policy "
        f"reaches the goals with probability ≥ 0.99 and the deployed team (SPEC section 6, "
        f"{plan.deployment_episodes} episodes from s0) succeeds in ≥ 99% of them; IAPQ and IQL have no stopping "
        "rule, so their team after the budget is judged (ε = 0.1). Columns: medians over the seeds (trials, "
        "learning iterations, joint steps of the verification trials that passed, deployed steps of the arriving "
        "episodes); counts of seeds.")
    add("")
    for name in plan.coordination_scenarios:
        settings = {s: st for s, st in coordination.items() if s.split("/")[0] == name}
        if not settings:
            continue
        game = config_game(name)
        any_run = next(iter(settings.values())).runs[0]
        v_star = any_run.v_star
        seeds = sorted({r.spec.seed for st in settings.values() for r in st.runs})
        add(f"### {name}: {game.width} × {game.height}, {game.num_robots} robots, p = {game.success_probability:g}")
        add("")
        add(f"V*(s0) = {_f(v_star, 5)}, {_f(any_run.expected_steps_star, 2)} expected steps (`liapq optimum "
            f"--params-file config/{name}.yaml`); seeds {seeds[0]}–{seeds[-1]}.")
        if game.num_robots > 2 and plan.coordination_settings_large:
            add("")
            add(f"Cut for compute: on this scenario only {', '.join(plan.coordination_settings_large)} ran, on "
                f"{len(seeds)} seeds (with three robots IAPQ's and IQL's budgets take about 5 CPU-minutes a run); "
                "the paper's rule and the comparison with IAPQ are not in this reproduction.")
        add("")
        add(TABLE_HEAD[0])
        add(TABLE_HEAD[1])
        for setting in sorted(settings, key=_setting_order):
            add(setting_row(setting.split("/", 1)[1], settings[setting]))
        add("")
        iapq = settings.get(f"{name}/iapq")
        for eps in (0.1, 0.01):
            liapq = settings.get(f"{name}/liapq-eps{eps:g}")
            if iapq is None or liapq is None:
                continue
            rows = quality_match(liapq.runs, iapq.runs)
            if rows:
                it = median([r.iapq_iterations_good for r in rows])
                ratio = median([r.speedup_good for r in rows])
                add(f"- IAPQ's iterations to the halted LIAPQ (ε = {eps:g}) team's V^π(s0) with P(reach) ≥ 0.99, "
                    f"first checkpoint: median {_int(it)} "
                    f"against LIAPQ's {_int(_median([r.liapq_iterations for r in rows]))} "
                    f"to its halt (ratio {_ratio(ratio)}; {len(rows)} seeds; IAPQ's budget "
                    f"{iapq.runs[0].spec.max_trials:,} trials).")
        pictures = [r for st in settings.values() for r in st.runs if r.picture_path]
        for run in sorted(pictures, key=lambda r: r.spec.coordination != DEFAULT_RULE["coordination"]):
            add("")
            add(f"![{run.spec.key}]({figures_dir_name}/teams/{team_picture_name(run.spec)})")
        add("")
        add("<details><summary>every seed</summary>")
        add("")
        add("| setting | seed | halt | trials | iterations | verification | V^π(s0) | V* − V^π | P(reach) | deployed "
            "| deployed steps | good |")
        add("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for setting in sorted(settings, key=_setting_order):
            L.extend(seed_rows(settings[setting]))
        add("")
        add("</details>")
        add("")
    L.extend(_ablation(groups))
    L.extend(_confidence(groups))
    L.extend(_variants(groups, plan))
    L.extend(_paper_scenario(groups, plan))
    return L


def _setting_order(setting: str) -> tuple:
    label = setting.split("/", 1)[1]
    return ("liapq" not in label, "paper" in label, "eps0.01" in label, label)


def _ratio(value) -> str:
    if hasattr(value, "bound"):
        return f"> {value.bound:.1f}"
    return "n/a" if isinstance(value, float) and math.isnan(value) else f"{value:.1f}"


def _ablation(groups: dict) -> list[str]:
    ablation = {setting: st for (group, setting), st in groups.items() if group == "coordination-ablation"}
    if not ablation:
        return []
    L = ["### What each part of the default rule does (ε = 0.1)", "",
         "The two parts alone on the corridor and the door, beside the default rule and the paper's (from the "
         "tables above): `bellman-only` is the Bellman-error labeling without verification trials "
         "(`verification_trials: 0`), `verification-only` the paper's labeling with the default's verification "
         f"({DEFAULT_RULE['verification_trials']} trials, the value check), `adaptive-play` the default stopping "
         "rule with the paper's adaptive play (`coordination: adaptive_play`, the default until 2026-12-24).", "",
         TABLE_HEAD[0], TABLE_HEAD[1]]
    for name in ABLATIONS:
        rows = [(f"{name}/liapq-eps0.1", groups.get(("coordination", f"{name}/liapq-eps0.1")))]
        rows += [(s, st) for s, st in sorted(ablation.items()) if s.startswith(name + "/")]
        rows.append((f"{name}/liapq-eps0.1-paper", groups.get(("coordination", f"{name}/liapq-eps0.1-paper"))))
        for setting, stats in rows:
            if stats is not None:
                L.append(setting_row(setting, stats))
    L.append("")
    return L


def _confidence(groups: dict) -> list[str]:
    confident = {setting: st for (group, setting), st in groups.items() if group == "coordination-confidence"}
    if not confident:
        return []
    L = ["### Without the confidence widths (`confidence: 0`)", "",
         "The default rule without its confidence widths (the default until 2026-12-24): Definition 1's bounds "
         "on the estimates alone, with no width κ · σ / √n for an estimate made from a few unlucky samples "
         "([coordination.md](coordination.md#confidence-widths-the-default)), beside the default's runs from "
         "the tables above: what the widths buy and what they cost.", "",
         TABLE_HEAD[0], TABLE_HEAD[1]]
    for name in CONFIDENCE_SCENARIOS:
        for eps in ("0.1", "0.01"):
            setting = f"{name}/liapq-eps{eps}"
            rows = ((setting, groups.get(("coordination", setting))),
                    (setting + WITHOUT_WIDTHS, confident.get(setting + WITHOUT_WIDTHS)))
            L.extend(setting_row(label, stats) for label, stats in rows if stats is not None)
    L.append("")
    return L


def _variants(groups: dict, plan) -> list[str]:
    variants = {setting: st for (group, setting), st in groups.items() if group == "coordination-variants"}
    if not variants:
        return []
    games = {v.name: v.game for v in variant_games()}
    L = ["### Games of the same kinds the default rule was not tuned on", "",
         "Other corridor lengths and side areas, door positions and grid sizes, pockets, and success probabilities "
         "(`experiments/coordination.py: variant_games`): how many seeds are good, and the median learning "
         "iterations.", "",
         "| game | V*(s0) | ε = 0.1 good | iterations | ε = 0.01 good | iterations | ε = 0.1, paper's rule good |",
         "|---|---|---|---|---|---|---|"]
    for name in plan.coordination_variants:
        cells = []
        for label in ("liapq-eps0.1", "liapq-eps0.01", "liapq-eps0.1-paper"):
            stats = variants.get(f"{name}/{label}")
            if stats is None:
                cells.append("n/a")
                continue
            good = _n(is_good(r) for r in stats.runs)
            cells.append(f"**{good}**" if "paper" not in label else good)
            if "paper" not in label:
                cells.append(_int(_median([r.iterations for r in stats.runs])))
        stats = next((st for s, st in variants.items() if s.startswith(name + "/")), None)
        v_star = stats.runs[0].v_star if stats else None
        game = games[name]
        desc = f"{name} ({game.width} × {game.height})"
        L.append(f"| {desc} | {_f(v_star, 5)} | " + " | ".join(cells) + " |")
    L.append("")
    return L


def _paper_scenario(groups: dict, plan) -> list[str]:
    before = {setting: st for (group, setting), st in groups.items() if group == "figures-paper-rule"}
    if not before:
        return []
    L = ["### The paper's scenario under both rules", "",
         "Figures 2 and 3's LIAPQ runs with the default rule (the figures above) and with the paper's rule "
         f"(`figures-paper-rule`, seeds {min(r.spec.seed for st in before.values() for r in st.runs)}–"
         f"{max(r.spec.seed for st in before.values() for r in st.runs)}).", "",
         TABLE_HEAD[0], TABLE_HEAD[1]]
    for setting in sorted(before):
        after = groups.get(("figures", setting))
        if after is not None:
            L.append(setting_row(setting, after))
        L.append(setting_row(f"{setting}-paper", before[setting]))
    L.append("")
    return L


def seeds_good(runs: Sequence[RunOutcome]) -> int:
    """Return how many of ``runs`` are good."""
    return sum(is_good(r) for r in runs)
