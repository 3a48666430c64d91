"""``docs/results.md``: every number is computed here from the runs' outcomes."""

from __future__ import annotations

import math
import platform
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .analysis import (GOOD_REACH, Censored, QualityMatch, SettingStats, Value, fmt, gap_targets_iterations,
                       length_settling, median, quality_match, value_float)
from .plan import DEFAULTS, EPSILONS, Plan, liapq_name, p_label
from .runs import RunOutcome

GAP_TARGETS = (0.05, 0.02, 0.01, 0.005, 0.002)
PARAM_LABELS = {"learning_rate_decay": "τ", "smoothing": "μ", "discount": "γ", "learning_rate": "α0"}


@dataclass
class Verdict:
    claim: str
    test: str
    result: str          # held | not held | partly held | not checked
    numbers: str


def fx(value: Value) -> str:
    """Format a speed-up factor: '×1.23', '> ×4.50', 'n/a'."""
    def num(x: float) -> str:
        return f"{x:,.0f}" if x >= 100 else f"{x:.3g}"

    if isinstance(value, Censored):
        return f"> ×{num(value.bound)}"
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return f"×{num(value)}"


def _settings(groups, group: str) -> dict[str, SettingStats]:
    return {setting: stats for (g, setting), stats in groups.items() if g == group}


def _med(stats: SettingStats | None, name: str) -> float:
    return math.nan if stats is None else stats.med(name)


def _verdict(flags: Sequence[bool]) -> str:
    if not flags:
        return "not checked"
    if all(flags):
        return "held"
    if any(flags):
        return "partly held"
    return "not held"


def _median_value(values: Sequence[Value]) -> Value:
    return median(list(values)) if values else math.nan


def _halting_trials(stats: SettingStats) -> Value:
    """Median trials to halt, runs that hit a cap counted as censored at their trials."""
    return median([float(r.trials) if r.halted else Censored(float(r.trials)) for r in stats.runs])


def _halting_iterations(stats: SettingStats) -> Value:
    return median([float(r.iterations) if r.halted else Censored(float(r.iterations)) for r in stats.runs])


def _less(a: Value, b: Value) -> bool | None:
    """Return whether a < b with censoring; None when it cannot be decided."""
    if isinstance(a, Censored) and isinstance(b, Censored):
        return None
    if isinstance(a, Censored):
        return False if a.bound >= value_float(b) else None
    if isinstance(b, Censored):
        return True if a <= b.bound else None
    return a < b


def _fmt_setting_table(stats_list: Sequence[SettingStats]) -> list[str]:
    lines = ["| setting | seeds | halted | trials (median [IQR]) | iterations (median [IQR]) | V^π(s0) median (worst) "
             "| V*(s0) | gap V*−V^π median (max) | expected steps median (optimum) | P(reach) worst | good "
             "| joint states visited (median) | learning wall s (median) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in stats_list:
        trials_q = s.iqr("trials")
        its_q = s.iqr("iterations")
        v = s.values("v_pi")
        gaps = s.gaps()
        v_star = s.runs[0].v_star
        steps_star = s.runs[0].expected_steps_star
        lines.append(
            f"| {s.setting} | {s.n} | {s.halted}/{s.n} "
            f"| {fmt(s.med('trials'))} [{fmt(trials_q[0])}–{fmt(trials_q[1])}] "
            f"| {fmt(s.med('iterations'))} [{fmt(its_q[0])}–{fmt(its_q[1])}] "
            f"| {fmt(float(np.median(v)), 5)} ({fmt(min(v), 5)}) | {fmt(v_star, 5)} "
            f"| {fmt(float(np.median(gaps)), 5) if gaps else 'n/a'} ({fmt(max(gaps), 5) if gaps else 'n/a'}) "
            f"| {fmt(s.med('expected_steps_pi'), 3)} ({fmt(steps_star, 3)}) "
            f"| {fmt(min(s.values('reach_probability_pi')), 6)} | {s.good}/{s.n} "
            f"| {fmt(s.med('known_states'))} | {fmt(float(np.median(s.learning_wall())), 1)} |")
    return lines


def _quality_lines(rows: Sequence[QualityMatch]) -> list[str]:
    lines = ["| seed | LIAPQ trials | LIAPQ iterations | LIAPQ V^π(s0) | LIAPQ good | IAPQ iterations, first hit "
             "| IAPQ trials, first hit | IAPQ iterations, sustained | IAPQ iterations, good policy "
             "| speed-up (first hit) | speed-up (sustained) | speed-up (good) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.seed} | {fmt(r.liapq_trials)} | {fmt(r.liapq_iterations)} | {fmt(r.liapq_v_pi, 5)} "
                     f"| {'yes' if r.liapq_good else 'no'} | {fmt(r.iapq_iterations)} | {fmt(r.iapq_trials)} "
                     f"| {fmt(r.iapq_iterations_sustained)} | {fmt(r.iapq_iterations_good)} "
                     f"| {fx(r.speedup)} | {fx(r.speedup_sustained)} | {fx(r.speedup_good)} |")
    if rows:
        lines.append(f"| **median** | {fmt(float(np.median([r.liapq_trials for r in rows])))} "
                     f"| {fmt(float(np.median([r.liapq_iterations for r in rows])))} "
                     f"| {fmt(float(np.median([r.liapq_v_pi for r in rows])), 5)} "
                     f"| {sum(r.liapq_good for r in rows)}/{len(rows)} "
                     f"| {fmt(median([r.iapq_iterations for r in rows]))} "
                     f"| {fmt(median([r.iapq_trials for r in rows]))} "
                     f"| {fmt(median([r.iapq_iterations_sustained for r in rows]))} "
                     f"| {fmt(median([r.iapq_iterations_good for r in rows]))} "
                     f"| **{fx(median([r.speedup for r in rows]))}** "
                     f"| {fx(median([r.speedup_sustained for r in rows]))} "
                     f"| {fx(median([r.speedup_good for r in rows]))} |")
    return lines


def claim_speedup(figs: dict[str, SettingStats], probabilities, prefix: str = "",
                  sustained: bool = False) -> tuple[list[bool], list[str], list]:
    """C1 per (p, eps): median first-hit (or sustained) speed-up >= 1 (LIAPQ halts no later)."""
    flags, parts, speedups = [], [], []
    for p in probabilities:
        iapq = figs.get(f"{prefix}{p_label(p)}/iapq")
        for eps in EPSILONS:
            liapq = figs.get(f"{prefix}{p_label(p)}/{liapq_name(eps)}")
            if iapq is None or liapq is None:
                continue
            rows = quality_match(liapq.runs, iapq.runs)
            if not rows:
                continue
            s = median([r.speedup_sustained if sustained else r.speedup for r in rows])
            s_sus = median([r.speedup_sustained for r in rows])
            speedups.append(s)
            if isinstance(s, Censored) and s.bound < 1.0:
                # IAPQ did not reach LIAPQ's quality within its budget, which is too small to decide
                parts.append(f"p={p:g}, ε={eps:g}: {fx(s)}, undecided (IAPQ's budget ends first)")
                continue
            flags.append(value_float(s) >= 1.0)
            parts.append(f"p={p:g}, ε={eps:g}: {fx(s)}" + ("" if sustained else f" (sustained {fx(s_sus)})"))
    return flags, parts, speedups


def claim_epsilon(figs: dict[str, SettingStats], probabilities, prefix: str = "") -> tuple[list[bool], list[str]]:
    flags, parts = [], []
    for p in probabilities:
        a = figs.get(f"{prefix}{p_label(p)}/{liapq_name(0.1)}")
        b = figs.get(f"{prefix}{p_label(p)}/{liapq_name(0.01)}")
        if a is None or b is None:
            continue
        ta, tb = _halting_trials(a), _halting_trials(b)
        ia, ib = _halting_iterations(a), _halting_iterations(b)
        lt, li = _less(ta, tb), _less(ia, ib)
        if lt is None or li is None:
            parts.append(f"p={p:g}: undecided (both capped: {fmt(ta)} vs {fmt(tb)} trials)")
            continue
        flags.append(bool(lt and li))
        seeds_b = {r.spec.seed: r for r in b.runs}
        pairs = [(r, seeds_b[r.spec.seed]) for r in a.runs if r.spec.seed in seeds_b]
        wins = sum(1 for x, y in pairs if x.halted and (x.trials < y.trials or not y.halted))
        parts.append(f"p={p:g}: {fmt(ta)} vs {fmt(tb)} trials, {fmt(ia)} vs {fmt(ib)} iterations "
                     f"(ε=0.1 earlier in {wins}/{len(pairs)} seeds)")
    return flags, parts


def claim_probability(figs: dict[str, SettingStats], epsilons=EPSILONS,
                      prefix: str = "") -> tuple[list[bool], list[str]]:
    flags, parts = [], []
    for eps in epsilons:
        hi = figs.get(f"{prefix}{p_label(0.99)}/{liapq_name(eps)}")
        lo = figs.get(f"{prefix}{p_label(0.8)}/{liapq_name(eps)}")
        if hi is None or lo is None:
            continue
        t_hi, t_lo = _halting_trials(hi), _halting_trials(lo)
        more_trials = _less(t_hi, t_lo)
        k_hi, k_lo = hi.med("known_states"), lo.med("known_states")
        if more_trials is None:
            parts.append(f"ε={eps:g}: undecided (both capped)")
            continue
        ok = bool(more_trials and k_lo > k_hi)
        flags.append(ok)
        parts.append(f"ε={eps:g}: {fmt(t_lo)} (p=0.8) vs {fmt(t_hi)} (p=0.99) trials; "
                     f"{fmt(k_lo)} vs {fmt(k_hi)} joint states visited")
    return flags, parts


def claim_tradeoff(figs: dict[str, SettingStats], probabilities, prefix: str = "") -> tuple[list[bool], list[str]]:
    """Check that eps trades quality for speed: eps=0.1 halts earlier with a gap no smaller; every gap <= eps."""
    flags, parts = [], []
    for p in probabilities:
        a = figs.get(f"{prefix}{p_label(p)}/{liapq_name(0.1)}")
        b = figs.get(f"{prefix}{p_label(p)}/{liapq_name(0.01)}")
        medians = {}
        for eps, s in ((0.1, a), (0.01, b)):
            gaps = [] if s is None else [r.v_star - r.v_pi for r in s.runs if r.halted and r.v_star is not None]
            if not gaps:
                continue
            medians[eps] = float(np.median(gaps))
            within = sum(1 for g in gaps if g <= eps)
            parts.append(f"p={p:g}, ε={eps:g}: median gap at the halt {fmt(medians[eps], 5)}, gap ≤ ε in "
                         f"{within}/{len(gaps)} halted runs")
        if len(medians) == 2:
            flags.append(medians[0.1] >= medians[0.01] - 1e-12)
    return flags, parts


def init_gain_rows(iapq: SettingStats, apq: SettingStats | None, iql: SettingStats | None):
    seeds = {r.spec.seed for r in apq.runs} if apq is not None else set()
    iapq_same = [r for r in iapq.runs if r.spec.seed in seeds] or iapq.runs
    rows = []
    for gap in GAP_TARGETS:
        a = _median_value(gap_targets_iterations(iapq_same, gap))
        b = _median_value(gap_targets_iterations(apq.runs, gap)) if apq is not None else None
        c = _median_value(gap_targets_iterations(iql.runs, gap)) if iql is not None else None
        rows.append((gap, a, b, c))
    return rows, len(iapq_same)


def _gain(apq: Value, iapq: Value) -> Value:
    if isinstance(iapq, Censored):
        return math.nan
    if isinstance(apq, Censored):
        return Censored(apq.bound / iapq)
    return apq / iapq


def claim_initialization(groups, probabilities) -> tuple[list[bool], list[str]]:
    figs, apqs = _settings(groups, "figures"), _settings(groups, "apq")
    flags, parts = [], []
    for p in probabilities:
        iapq, apq = figs.get(f"{p_label(p)}/iapq"), apqs.get(f"{p_label(p)}/apq")
        if iapq is None or apq is None:
            continue
        rows, _ = init_gain_rows(iapq, apq, None)
        for gap, a, b, _c in rows:
            if isinstance(a, Censored) and isinstance(b, Censored):
                continue
            flags.append(_less(a, b) is True)
        g = rows[2]
        parts.append(f"p={p:g}: to within {g[0]:g} of V* (good policy) IAPQ {fmt(g[1])} vs APQ {fmt(g[2])} iterations")
    return flags, parts


def write_report(plan: Plan, outcomes: Sequence[RunOutcome], command: str, info: dict) -> str:
    from .analysis import group_settings

    groups = group_settings(o for o in outcomes if not o.error)
    figs = _settings(groups, "figures")
    probabilities = plan.probabilities
    L: list[str] = []
    add = L.append
    mode = "quick (tiny budgets: NOT a reproduction, a smoke test of the tooling)" if plan.quick else "full"
    add("# Reproduction of Burkov & Chaib-draa (AAMAS 2007), Figures 2 and 3")
    add("")
    add(f"*Generated by `liapq reproduce`; do not edit by hand — rerun the command below.* Mode: **{mode}**.")
    add("")
    # ------------------------------------------------------------------ how
    add("## Command, seeds, machine")
    add("")
    add("```")
    add(command)
    add("```")
    add("")
    add(f"- Figure runs: seeds {_seed_text(plan.seeds)} for every setting (seed k: world seed k, every learner's "
        "seed k, as `liapq train --set seed=k`). APQ: seeds " + _seed_text(plan.apq_seeds) +
        "; independent learners: seeds " + _seed_text(plan.iql_seeds) +
        ("; sweep: seeds " + _seed_text(plan.sweep_seeds) if plan.sweep_variants else "") +
        "; scale: seeds " + _seed_text(plan.scale_seeds) +
        (f" ({_seed_text(plan.scale_seeds_large)} above 8 × 8 and with three robots)" if plan.scale_seeds_large else "")
        + ".")
    reused = ("; " + str(info["reused"]) + " runs reused from the cache (computed by earlier invocations of this "
              "command with the same run specifications, `LIAPQ_REPRODUCE_CACHE`; their wall times are those of the "
              "original runs)" if info.get("reused") else "")
    add(f"- Runs: {len(outcomes)} ({sum(1 for o in outcomes if o.error)} failed); wall time of the whole command "
        f"{info['wall_s'] / 60:.1f} min with {info['jobs']} worker process(es) on {info['cpus']} CPU(s)"
        f"{reused}. "
        f"Sum of the runs' learning wall times {info['learning_s'] / 60:.1f} min, of their V^π checkpoint "
        f"evaluations {info['eval_s'] / 60:.1f} min.")
    speeds = []
    for key in sorted(figs):
        st = figs[key]
        rates = [r.iterations / max(1e-9, r.wall_s - r.eval_s) for r in st.runs]
        speeds.append(f"{key} {fmt(float(np.median(rates)))}")
    if speeds:
        add("- Learned transitions per second of learning wall time (median over seeds; checkpoint evaluations "
            "excluded; wall clock on a machine shared with other jobs, so not a benchmark of the engine): "
            + ", ".join(speeds) + ".")
    add(f"- Python {platform.python_version()}, numpy {np.__version__}; {info['date']}. The machine was shared with "
        "other work, so wall times are indicative only (every other number is a deterministic function of the "
        "seeds).")
    add("")
    # ------------------------------------------------------------------ setup
    add("## Setup and definitions")
    add("")
    add(f"- Scenario: {plan.scenario_text}, step reward −0.04, collision reward −0.3, γ = 0.9; p = 0.99 (Figure 2) "
        "and p = 0.8 (Figure 3)" + (". **Quick mode uses this 4 × 4 version of the paper's 8 × 8 crossing (SPEC §1) "
                                    "so that LIAPQ halts within seconds.**" if plan.quick else
                                    " (SPEC §1, reconstructed)."))
    add("- Learners (SPEC §3–4): α0 = 0.5, τ = 2, δ = 0.15, μ = 0.1, exploration 0.1, memory 10, sample 5, "
        "max 500 steps per trial; ε ∈ {0.1, 0.01}. τ, μ, γ, α0 are readings of digits the PDF lost; "
        "the sweep below tests the alternatives.")
    add(f"- Budgets: IAPQ (no stopping rule) {plan.iapq_trials:,} trials per run; LIAPQ runs until it halts "
        f"(Definition 3) with a safety cap of {plan.liapq_max_trials:,} trials"
        + (f" / {plan.liapq_max_iterations:,} iterations" if plan.liapq_max_iterations else "") +
        f" (a capped run is reported as such); APQ {plan.iapq_trials:,} trials or {plan.apq_max_iterations:,} "
        f"iterations, whichever first; independent learners {plan.iql_trials:,} trials"
        + ((f"; sweep: IAPQ {plan.sweep_iapq_trials:,} trials, LIAPQ cap {plan.sweep_liapq_max_trials:,} trials"
            + (f" / {plan.sweep_liapq_max_iterations:,} iterations" if plan.sweep_liapq_max_iterations else ""))
           if plan.sweep_variants else "; no sensitivity sweep (`--sweep` adds it)") +
        f"; scale: cap {plan.scale_max_trials:,} trials"
        + (f" / {plan.scale_max_iterations:,} iterations (three robots: {plan.scale_max_iterations_3:,})"
           if plan.scale_max_iterations else "")
        + f" / {plan.scale_max_wall_time:g} s wall per run.")
    add(f"- V^π(s0) checkpoints: the learners' greedy joint policy (SPEC §5) is evaluated exactly on the joint "
        f"model at log-spaced trials (trial 10, then ×10^(1/{plan.checkpoints_per_decade}), i.e. "
        f"{plan.checkpoints_per_decade} per decade, "
        f"≈ {100 * (10 ** (1 / max(1, plan.checkpoints_per_decade)) - 1):.0f}% "
        "apart) and at the end of every run; they are the `v_pi_start` column of the trial CSVs. An *iteration* is "
        "one learned transition (the paper's footnote 1); *trials*, *iterations* are cumulative from the start of "
        "the run.")
    add(f"- A policy is **good** if it reaches the terminal state with probability ≥ {GOOD_REACH} (SPEC §5); "
        "every V^π below is reported with it.")
    add("- **IAPQ iterations to LIAPQ's quality** (per seed k): the cumulative iterations at the first checkpoint "
        "of IAPQ run k with V^π(s0) ≥ the V^π(s0) at which LIAPQ run k halted (*first hit*); *sustained*: the first "
        "checkpoint from which every later checkpoint also satisfies it; *good*: the first checkpoint that satisfies "
        "it with a good policy. Not reached within the budget: \"> budget\". "
        "**Halting speed-up** = that / LIAPQ's iterations to halt (> 1: LIAPQ halted before IAPQ reached its "
        "quality). Medians are over seeds, censored values counted as +∞.")
    add("")
    # ------------------------------------------------------------------ claims
    verdicts = []
    flags, parts, speedups = claim_speedup(figs, probabilities)
    best = max(speedups, key=lambda v: (v.bound if isinstance(v, Censored) else v), default=math.nan)
    verdicts.append(Verdict(
        "“LIAPQ stops up to three times earlier than IAPQ” (Sec. 6)",
        "per (p, ε): median halting speed-up ≥ 1, i.e. LIAPQ halts no later (in iterations) than IAPQ first "
        "reaches LIAPQ's halting V^π(s0); “up to three” read as the largest median speed-up ≈ 3",
        _verdict(flags), "; ".join(parts) + (f"; largest {fx(best)}" if parts else "")))
    flags, parts, speedups = claim_speedup(figs, probabilities, sustained=True)
    best = max(speedups, key=lambda v: (v.bound if isinstance(v, Censored) else v), default=math.nan)
    verdicts.append(Verdict(
        "the same claim, *sustained* reading",
        "as above, with IAPQ's iterations to the first checkpoint from which its V^π(s0) stays ≥ LIAPQ's "
        "(IAPQ has no stopping rule, so a quality it leaves again is not one it could stop at)",
        _verdict(flags), "; ".join(parts) + (f"; largest {fx(best)}" if parts else "")))
    flags, parts = claim_epsilon(figs, probabilities)
    verdicts.append(Verdict("“a larger ε stops earlier” (Sec. 6)",
                            "per p: median trials and iterations to halt lower for ε = 0.1 than for ε = 0.01",
                            _verdict(flags), "; ".join(parts)))
    if len(probabilities) == 2:
        flags, parts = claim_probability(figs)
    else:
        flags, parts = [], ["needs both figures"]
    verdicts.append(Verdict("“p = 0.8 needs more trials than p = 0.99 and explores more joint states” (Sec. 6)",
                            "per ε: median trials to halt and median joint states visited higher at p = 0.8",
                            _verdict(flags), "; ".join(parts)))
    flags, parts = claim_tradeoff(figs, probabilities)
    verdicts.append(Verdict("“ε is a trade-off” (Sec. 6): a larger ε stops earlier with a worse policy",
                            "per p: median gap V*−V^π of ε = 0.1 ≥ that of ε = 0.01 (and: is each gap ≤ ε?)",
                            _verdict(flags), "; ".join(parts)))
    flags, parts = claim_initialization(groups, probabilities)
    verdicts.append(Verdict("initialization gives a significant gain (Sec. 6, [3])",
                            f"IAPQ reaches V* − g with a good policy in fewer iterations than APQ, g ∈ "
                            f"{{{', '.join(f'{g:g}' for g in GAP_TARGETS)}}}",
                            _verdict(flags), "; ".join(parts)))
    add("## The paper's claims, checked")
    add("")
    add("| claim | test | result | numbers |")
    add("|---|---|---|---|")
    for v in verdicts:
        undecided = v.numbers.count("undecided")
        note = f" ({undecided} setting(s) undecided)" if undecided and v.result != "not checked" else ""
        add(f"| {v.claim} | {v.test} | **{v.result}**{note} | {v.numbers} |")
    add("")
    short = ("“up to three times earlier than IAPQ” (first-hit reading)",
             "“up to three times earlier than IAPQ” (sustained reading)", "“a larger ε stops earlier”",
             "“p = 0.8 needs more trials and explores more joint states”", "“ε is a trade-off”",
             "“initialization gives a significant gain”")
    for result in ("held", "partly held", "not held", "not checked"):
        names = [n for n, v in zip(short, verdicts) if v.result == result]
        if names:
            label = {"held": "Reproduced", "partly held": "Reproduced only in part",
                     "not held": "Not reproduced", "not checked": "Not checked"}[result]
            add(f"- **{label}:** {'; '.join(names)}.")
    if plan.quick:
        add("- These verdicts come from the quick mode's tiny budgets on a 4 × 4 grid and say nothing about the "
            "paper; run without `--quick` for the reproduction.")
    add("")
    # ------------------------------------------------------------------ figures
    for p in probabilities:
        number = 2 if p == 0.99 else 3
        pl = p_label(p)
        stats = [figs[s] for s in (f"{pl}/iapq", f"{pl}/{liapq_name(0.1)}", f"{pl}/{liapq_name(0.01)}") if s in figs]
        if not stats:
            continue
        add(f"## Figure {number}: p = {p:g}")
        add("")
        add(f"![Figure {number}](figures/figure{number}.png)")
        add("")
        add(f"![V^pi against iterations, p = {p:g}](figures/value_{pl}.png)")
        add("")
        add("Per setting (IAPQ: trials and iterations are its budget; LIAPQ: to its halt):")
        add("")
        L.extend(_fmt_setting_table(stats))
        add("")
        liapq_halts = []
        for eps in EPSILONS:
            s = figs.get(f"{pl}/{liapq_name(eps)}")
            if s is not None:
                liapq_halts.append(f"ε = {eps:g}: LIAPQ halted in {s.halted}/{s.n} runs after a median of "
                                   f"{fmt(_halting_trials(s))} trials and {fmt(_halting_iterations(s))} iterations")
        add("- " + "; ".join(liapq_halts) + ".")
        iapq = figs.get(f"{pl}/iapq")
        settling = length_settling(iapq.runs) if iapq is not None else None
        if settling is not None:
            add(f"- IAPQ's trial length (median over seeds, bins of {settling.trials // 100:,} trials) goes from "
                f"{settling.first:.2f} actions in the first bin to {settling.final:.2f} over the last 20% of its "
                f"{settling.trials:,}-trial budget, and stays within 0.1 actions of that level from trial "
                f"{settling.settle_trial:,} on (the paper's IAPQ curve decreases up to roughly 100 thousand trials).")
        add("")
        for eps in EPSILONS:
            s = figs.get(f"{pl}/{liapq_name(eps)}")
            if s is None or iapq is None:
                continue
            rows = quality_match(s.runs, iapq.runs)
            add(f"### p = {p:g}, ε = {eps:g}: LIAPQ's halt against IAPQ at the same V^π(s0)")
            add("")
            L.extend(_quality_lines(rows))
            add("")
    # ------------------------------------------------------------------ initialization gain
    apqs, iqls = _settings(groups, "apq"), _settings(groups, "iql")
    if apqs or iqls:
        add("## Initialization gain (APQ against IAPQ) and independent learners")
        add("")
        add("APQ is IAPQ with Q = 0 instead of the relaxation's Q* (SPEC §2); IQL is the reference point: "
            "independent Q-learners over (joint state, own action), initialized with Q* like IAPQ, ε-greedy with the "
            "same exploration and learning rate (`liapq_ros/experiments/independent.py`), same budgets as IAPQ. "
            "Entries: median iterations to the first checkpoint with a good policy within g of V*(s0) "
            "(\"> x\": not reached within the run's x iterations); IAPQ over the same seeds as APQ.")
        add("")
        for p in probabilities:
            pl = p_label(p)
            iapq = figs.get(f"{pl}/iapq")
            if iapq is None:
                continue
            apq, iql = apqs.get(f"{pl}/apq"), iqls.get(f"{pl}/iql")
            rows, n_iapq = init_gain_rows(iapq, apq, iql)
            add(f"### p = {p:g}")
            add("")
            add(f"![Initialization gain, p = {p:g}](figures/init_gain_{pl}.png)")
            add("")
            add(f"| V*(s0) − g, g = | IAPQ ({n_iapq} seeds) | APQ ({apq.n if apq else 0} seeds) | APQ / IAPQ "
                f"| IQL ({iql.n if iql else 0} seeds) |")
            add("|---|---|---|---|---|")
            for gap, a, b, c in rows:
                add(f"| {gap:g} | {fmt(a)} | {fmt(b)} | {fmt(_gain(b, a), 1) if b is not None else 'n/a'} "
                    f"| {fmt(c)} |")
            add("")
            extra = [s for s in (apq, iql) if s is not None]
            if extra:
                L.extend(_fmt_setting_table(extra))
                add("")
    # ------------------------------------------------------------------ sweep
    sweep = _settings(groups, "sweep")
    if sweep:
        add("## Sensitivity to the ambiguous readings")
        add("")
        add("One factor at a time around the defaults (τ = 2, μ = 0.1, γ = 0.9, α0 = 0.5; the `default` row "
            f"reuses the figure runs of seeds {_seed_text(plan.sweep_seeds)}), seeds {_seed_text(plan.sweep_seeds)}: "
            "with this compute a full factorial design was out of reach, so interactions between the readings are "
            f"not tested. IAPQ budget {plan.sweep_iapq_trials:,} trials; "
            + (f"at p = 0.8 only ε ∈ {{{', '.join(f'{e:g}' for e in plan.sweep_epsilons_p08)}}}. "
               if plan.sweep_epsilons_p08 else
               "no runs at p = 0.8 (cut for compute), so C3 is not checked under the alternative readings. ")
            + "V* changes with γ.")
        add("")
        add("![Sensitivity sweep](figures/sweep.png)")
        add("")
        combos = _sweep_combos(plan)
        speed_combos = [(p, e) for p, e in combos if p == 0.99]
        add("| reading | " + " | ".join(f"LIAPQ trials to halt, p={p:g} ε={e:g} (halted)" for p, e in combos) +
            " | " + " | ".join(f"speed-up first hit / sustained, ε={e:g}" for _p, e in speed_combos) +
            " | C1 LIAPQ earlier than IAPQ at equal V^π | C2 larger ε earlier | C3 p = 0.8 more trials & states "
            "| ε trade-off | worst gap V*−V^π of a halted LIAPQ run | worst P(reach) of a halted LIAPQ run |")
        add("|---" * (1 + len(combos) + len(speed_combos) + 6) + "|")
        verdict_rows = []
        for variant, table in _sweep_tables(plan, figs, sweep):
            cells = []
            for p, e in combos:
                st = table.get(f"{p_label(p)}/{liapq_name(e)}")
                cells.append("n/a" if st is None else f"{fmt(_halting_trials(st))} ({st.halted}/{st.n})")
            for p, e in speed_combos:
                st, i = table.get(f"{p_label(p)}/{liapq_name(e)}"), table.get(f"{p_label(p)}/iapq")
                rows = quality_match(st.runs, i.runs) if st is not None and i is not None else []
                cells.append(f"{fx(median([r.speedup for r in rows]))} / "
                             f"{fx(median([r.speedup_sustained for r in rows]))}" if rows else "n/a")
            f_c1, _, _ = claim_speedup(table, (0.99,))
            f_eps, _ = claim_epsilon(table, (0.99,))
            f_p, _ = claim_probability(table, epsilons=plan.sweep_epsilons_p08)
            f_t, _ = claim_tradeoff(table, (0.99,))
            verdicts_here = (_verdict(f_c1), _verdict(f_eps), _verdict(f_p), _verdict(f_t))
            verdict_rows.append((variant, verdicts_here))
            halted_runs = [r for k, st in table.items() if "liapq" in k for r in st.runs if r.halted]
            gaps = [r.v_star - r.v_pi for r in halted_runs if r.v_star is not None]
            reach = [r.reach_probability_pi for r in halted_runs]
            add(f"| {variant} | " + " | ".join(cells) + " | " + " | ".join(f"**{v}**" for v in verdicts_here) +
                f" | {fmt(max(gaps), 5) if gaps else 'n/a'} | {fmt(min(reach), 6) if reach else 'n/a'} |")
        add("")
        if verdict_rows:
            base = verdict_rows[0][1]
            names = ("C1", "C2", "C3", "trade-off")
            same = [v for v, verdicts_here in verdict_rows[1:] if verdicts_here == base]
            differ = [f"{v} ({', '.join(f'{n}: {a}' for n, a, b in zip(names, verdicts_here, base) if a != b)})"
                      for v, verdicts_here in verdict_rows[1:] if verdicts_here != base]
            add(f"With the defaults (on these {len(plan.sweep_seeds)} seeds, p = 0.99 for C1, C2 and the trade-off): "
                + ", ".join(f"{n} {v}" for n, v in zip(names, base)) + ". "
                + (f"The same verdicts under: {', '.join(same)}. " if same else "")
                + (f"Different verdicts under: {'; '.join(differ)}." if differ else
                   "No alternative reading changes a verdict."))
            add("")
        add("Choice of the defaults: the PDF lost every 0, 4 and 8, so the printed \"τ = 2\" and \"µ = .1\" "
            "are read with no lost digit (τ = 2, µ = 0.1) and γ, lost entirely, as 0.9 (SPEC §5); α0 = 0.5 as "
            "printed (\".5\"; 0.05 is the reading with a lost 0). The table shows what each alternative does to "
            "the halting time and to the verdicts; the defaults are kept because no measurement here singles out "
            "another reading as the paper's, and they are the fewest-inserted-digits readings.")
        add("")
    # ------------------------------------------------------------------ scale
    scale = _settings(groups, "scale")
    if scale:
        add("## Scale: LIAPQ (ε = 0.1, p = 0.99) on larger grids and with three robots")
        add("")
        add("Robots 0 and 1 cross as in the paper's scenario stretched to the grid ((0, 0) → (W−1, ⌊H/2⌋) and "
            "(W−1, 0) → (0, ⌊H/2⌋)); a third robot goes down the middle column ((⌊W/2⌋, H−1) → (⌊W/2⌋, 0)). "
            "Memory: the bytes of the Q and update-count arrays of both learners' state records (other per-state "
            "bookkeeping excluded), and the worker process's peak RSS (each scale run in a fresh process).")
        add("")
        add("![Scale](figures/scale.png)")
        add("")
        add("| grid | robots | joint states | seeds | halted | trials to halt (median; > : capped) "
            "| iterations to halt (median) "
            "| joint states visited (median, % of all) | tables MB (median) | peak RSS MB (median) "
            "| learning wall s (median) | V^π(s0) median | V*(s0) | P(reach) worst |")
        add("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for setting, s in sorted(scale.items(),
                                 key=lambda kv: (kv[1].runs[0].spec.num_robots, kv[1].runs[0].spec.joint_states)):
            spec = s.runs[0].spec
            known = s.med("known_states")
            add(f"| {spec.width} × {spec.height} | {spec.num_robots} | {spec.joint_states:,} | {s.n} "
                f"| {s.halted}/{s.n} "
                f"| {fmt(_halting_trials(s))} | {fmt(_halting_iterations(s))} | {fmt(known)} "
                f"({100 * known / spec.joint_states:.2f}%) | {fmt(s.med('table_bytes') / 1e6, 2)} "
                f"| {fmt(s.med('peak_rss_mb'), 0)} | {fmt(float(np.median(s.learning_wall())), 1)} "
                f"| {fmt(s.med('v_pi'), 5)} | {fmt(s.runs[0].v_star, 5)} "
                f"| {fmt(min(s.values('reach_probability_pi')), 6)} |")
        add("")
    # ------------------------------------------------------------------ coordination
    from .coordination_report import coordination_section

    L.extend(coordination_section(groups, plan))
    # ------------------------------------------------------------------ caps
    capped = [o for o in outcomes if not o.error and o.spec.algorithm == "liapq" and not o.halted]
    add("## Runs that hit a cap")
    add("")
    if capped:
        add(f"{len(capped)} LIAPQ run(s) stopped at a budget before halting (Definition 3); they are counted as "
            "censored (\"> value\") in the medians above:")
        add("")
        for o in sorted(capped, key=lambda o: o.spec.key):
            add(f"- `{o.spec.key}`: {o.halt_reason} after {o.trials:,} trials, {o.iterations:,} iterations, "
                f"{o.wall_s:.0f} s; solved states {o.solved_states}, known {o.known_states}")
    else:
        add("None: every LIAPQ run halted by its own stopping criterion.")
    failed = [o for o in outcomes if o.error]
    if failed:
        add("")
        add("Failed runs:")
        for o in failed:
            add(f"- `{o.spec.key}`: {o.error.splitlines()[0]}")
    add("")
    # ------------------------------------------------------------------ files
    add("## Files")
    add("")
    add("- `data/runs.csv`: one row per run (its parameters, halt reason, trials, iterations, V*, V^π, expected "
        "steps, P(reach), joint states visited and solved per robot, memory, wall times).")
    add("- `data/checkpoints.csv.gz`: every V^π(s0) checkpoint of every run (trial, iterations, V^π(s0), expected "
        "steps, P(reach), states the policy reaches, states known and solved).")
    add("- `data/<group>/<setting>/seed<NN>.trials.csv.gz`: the per-trial CSV of each run, with the columns of "
        "`liapq train --out` (trial, start_state, length, iterations (cumulative), solved_states and "
        "start_state_solved per robot, v_pi_start at checkpoints) plus `window_trials` and `window_mean_length`. "
        f"The first {1000:,} trials are kept in full; after that rows are thinned to ≈ 3,000 per run at a regular "
        "stride (checkpoint trials and the last trial always kept); `window_mean_length` is the exact mean length "
        "of the `window_trials` trials since the previous row, so binned averages are exact.")
    add("- `figures/*.png`: the figures above.")
    add("")
    return "\n".join(L) + "\n"


def _seed_text(seeds: Sequence[int]) -> str:
    seeds = list(seeds)
    if not seeds:
        return "none"
    if seeds == list(range(seeds[0], seeds[-1] + 1)) and len(seeds) > 2:
        return f"{seeds[0]}–{seeds[-1]}"
    return ", ".join(map(str, seeds))


def _truncated(run: RunOutcome, trials: int) -> RunOutcome:
    """``run`` as if its budget had been ``trials`` trials (checkpoints up to there)."""
    from dataclasses import replace

    kept = [c for c in run.checkpoints if c.trial <= trials]
    if not kept or len(kept) == len(run.checkpoints):
        return run
    last = kept[-1]
    return replace(run, checkpoints=kept, trials=last.trial, iterations=last.iterations, v_pi=last.v_pi,
                   reach_probability_pi=last.reach_probability, expected_steps_pi=last.expected_steps)


def _sweep_combos(plan: Plan) -> list[tuple[float, float]]:
    combos = []
    for p in plan.probabilities:
        for e in (EPSILONS if p == 0.99 else plan.sweep_epsilons_p08):
            combos.append((p, e))
    return combos


def _sweep_tables(plan: Plan, figs: dict[str, SettingStats], sweep: dict[str, SettingStats]):
    """[(variant label, {"p0.99/liapq-eps0.1": SettingStats, ...})], the default first."""
    seeds = set(plan.sweep_seeds)
    default = {}
    for key, s in figs.items():
        runs = [r for r in s.runs if r.spec.seed in seeds]
        if s.algorithm == "iapq":   # the sweep's IAPQ budget, for equal horizons
            runs = [_truncated(r, plan.sweep_iapq_trials) for r in runs]
        if runs:
            default[key] = SettingStats(s.setting, s.algorithm, runs)
    out = [("default", default)]
    variants = {}
    for key, s in sweep.items():
        variant, rest = key.split("/", 1)
        variants.setdefault(variant, {})[rest] = s
    for variant, table in variants.items():
        param, value = variant.split("=")
        out.append((f"{PARAM_LABELS.get(param, param)} = {value}", table))
    return out


def sweep_plot_rows(plan: Plan, figs, sweep) -> list[dict]:
    rows = []
    for variant, table in _sweep_tables(plan, figs, sweep):
        for p, e in _sweep_combos(plan):
            s = table.get(f"{p_label(p)}/{liapq_name(e)}")
            if s is None:
                continue
            rows.append({"variant": variant, "p": p, "eps": e, "trials": [r.trials for r in s.runs],
                         "halted": [r.halted for r in s.runs]})
    return rows


def scale_plot_rows(scale: dict[str, SettingStats]) -> list[dict]:
    rows = []
    for s in scale.values():
        spec = s.runs[0].spec
        rows.append({"robots": spec.num_robots, "joint_states": spec.joint_states,
                     "iterations": [r.iterations for r in s.runs],
                     "known_states": [max(r.known_states) for r in s.runs],
                     "table_mb": [r.table_bytes / 1e6 for r in s.runs],
                     "wall_s": [r.wall_s - r.eval_s for r in s.runs], "halted": [r.halted for r in s.runs]})
    rows.sort(key=lambda r: (r["robots"], r["joint_states"]))
    return rows


__all__ = ["write_report", "sweep_plot_rows", "scale_plot_rows", "DEFAULTS"]
