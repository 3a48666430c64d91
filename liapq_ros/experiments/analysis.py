"""
Numbers of the report, computed from the runs' outcomes (nothing here runs a learner).

Definitions (also stated in the report):

* *Good* policy (SPEC section 5): reaches the terminal state with probability >= 0.99.
* *IAPQ iterations to LIAPQ's quality* for seed k: the cumulative iterations at the first
  V^pi(s0) checkpoint of IAPQ run k at which V^pi(s0) >= the V^pi(s0) at which LIAPQ run k
  halted ("first hit"). The *sustained* variant takes the first checkpoint from which on
  every later checkpoint of the run also satisfies it (censored when that is only the
  run's last checkpoint). The *good* variants also require
  the checkpoint's policy to be good. A seed whose IAPQ run never gets there within its
  budget is censored: its value is "> budget".
* *Halting speed-up* of LIAPQ over IAPQ for seed k: (IAPQ iterations to LIAPQ's quality) /
  (LIAPQ iterations to halt); > 1 means LIAPQ halted before IAPQ reached the quality.
* Medians over seeds count censored values as +infinity; a censored median is reported
  as "> x" with x the smallest censoring bound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from .runs import Checkpoint, RunOutcome

GOOD_REACH = 0.99


@dataclass(frozen=True)
class Censored:
    """A value known only to exceed ``bound`` (the quantity was not reached in the budget)."""

    bound: float


Value = float | Censored


def median(values: Sequence[Value]) -> Value:
    """Median with censored values as +inf; returns Censored when the median is censored."""
    if not values:
        return math.nan
    keyed = sorted(values, key=lambda v: (math.inf, v.bound) if isinstance(v, Censored) else (v, 0.0))
    n = len(keyed)
    lo, hi = keyed[(n - 1) // 2], keyed[n // 2]
    if isinstance(lo, Censored) or isinstance(hi, Censored):
        bounds = [v.bound for v in (lo, hi) if isinstance(v, Censored)]
        finite = [v for v in (lo, hi) if not isinstance(v, Censored)]
        return Censored(min(bounds + finite))
    return 0.5 * (lo + hi)


def quantiles(values: Sequence[float], qs=(25, 50, 75)) -> list[float]:
    arr = np.asarray([v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))],
                     dtype=float)
    if arr.size == 0:
        return [math.nan] * len(qs)
    with np.errstate(invalid="ignore"):   # inf (a policy that never arrives) - inf
        out = [float(np.percentile(arr, q)) for q in qs]
    return [math.inf if math.isnan(v) else v for v in out]


def is_good(checkpoint: Checkpoint) -> bool:
    return checkpoint.reach_probability >= GOOD_REACH


def first_reaching(checkpoints: Sequence[Checkpoint], threshold: float, good: bool = False,
                   sustained: bool = False) -> Checkpoint | None:
    """Return the first checkpoint with V^pi >= threshold (and good if ``good``); ``sustained``: from then on."""
    ok = [c.v_pi >= threshold - 1e-12 and (not good or is_good(c)) for c in checkpoints]
    if sustained:
        # Only the run's last checkpoint satisfying it says nothing about staying there:
        # that counts as not reached within the budget (censored).
        for i in range(len(ok) - 1):
            if all(ok[i:]):
                return checkpoints[i]
        return None
    for c, flag in zip(checkpoints, ok):
        if flag:
            return c
    return None


def iterations_to(run: RunOutcome, threshold: float, good: bool = False, sustained: bool = False) -> Value:
    c = first_reaching(run.checkpoints, threshold, good, sustained)
    return Censored(float(run.iterations)) if c is None else float(c.iterations)


def trials_to(run: RunOutcome, threshold: float, good: bool = False, sustained: bool = False) -> Value:
    c = first_reaching(run.checkpoints, threshold, good, sustained)
    return Censored(float(run.trials)) if c is None else float(c.trial)


def ratio(num: Value, den: float) -> Value:
    if isinstance(num, Censored):
        return Censored(num.bound / den)
    return num / den


def by_seed(runs: Iterable[RunOutcome]) -> dict[int, RunOutcome]:
    return {r.spec.seed: r for r in runs}


@dataclass
class SettingStats:
    """One curve of the figures: one algorithm and parameter set over its seeds."""

    setting: str
    algorithm: str
    runs: list[RunOutcome]

    @property
    def n(self) -> int:
        return len(self.runs)

    @property
    def halted(self) -> int:
        return sum(r.halted for r in self.runs)

    def values(self, name: str) -> list[float]:
        out = []
        for r in self.runs:
            v = getattr(r, name)
            out.append(float(max(v)) if isinstance(v, list) else (math.nan if v is None else float(v)))
        return out

    def med(self, name: str) -> float:
        return quantiles(self.values(name))[1]

    def iqr(self, name: str) -> tuple[float, float]:
        q = quantiles(self.values(name))
        return q[0], q[2]

    @property
    def good(self) -> int:
        return sum(r.reach_probability_pi >= GOOD_REACH for r in self.runs)

    def gaps(self) -> list[float]:
        return [r.v_star - r.v_pi for r in self.runs if r.v_star is not None]

    def learning_wall(self) -> list[float]:
        return [r.wall_s - r.eval_s for r in self.runs]


def group_settings(outcomes: Iterable[RunOutcome]) -> dict[tuple[str, str], SettingStats]:
    """(group, setting) -> SettingStats, seeds in order."""
    out: dict[tuple[str, str], SettingStats] = {}
    for r in sorted(outcomes, key=lambda r: (r.spec.group, r.spec.setting, r.spec.seed)):
        key = (r.spec.group, r.spec.setting)
        if key not in out:
            out[key] = SettingStats(r.spec.setting, r.spec.algorithm, [])
        out[key].runs.append(r)
    return out


@dataclass
class QualityMatch:
    """LIAPQ's halt against IAPQ reaching the same V^pi(s0), one row per seed."""

    seed: int
    liapq_trials: int
    liapq_iterations: int
    liapq_v_pi: float
    liapq_good: bool
    iapq_iterations: Value           # first hit
    iapq_trials: Value
    iapq_iterations_sustained: Value
    iapq_iterations_good: Value      # first hit of a good policy with that V^pi
    speedup: Value                   # iapq_iterations / liapq_iterations
    speedup_sustained: Value
    speedup_good: Value
    iapq_budget_iterations: int


def quality_match(liapq: Sequence[RunOutcome], iapq: Sequence[RunOutcome]) -> list[QualityMatch]:
    """Pair the seeds of a LIAPQ setting with the same seeds of IAPQ (same p, parameters)."""
    iapq_by_seed = by_seed(iapq)
    rows = []
    for run in sorted(liapq, key=lambda r: r.spec.seed):
        if not run.halted:       # a capped LIAPQ run has no halt to compare
            continue
        other = iapq_by_seed.get(run.spec.seed)
        if other is None or not other.checkpoints:
            continue
        threshold = run.v_pi
        it = iterations_to(other, threshold)
        it_s = iterations_to(other, threshold, sustained=True)
        it_g = iterations_to(other, threshold, good=True)
        rows.append(QualityMatch(
            seed=run.spec.seed, liapq_trials=run.trials, liapq_iterations=run.iterations, liapq_v_pi=run.v_pi,
            liapq_good=run.reach_probability_pi >= GOOD_REACH, iapq_iterations=it,
            iapq_trials=trials_to(other, threshold), iapq_iterations_sustained=it_s, iapq_iterations_good=it_g,
            speedup=ratio(it, run.iterations), speedup_sustained=ratio(it_s, run.iterations),
            speedup_good=ratio(it_g, run.iterations), iapq_budget_iterations=other.iterations))
    return rows


def gap_targets_iterations(runs: Sequence[RunOutcome], gap: float) -> list[Value]:
    """Return, per run, the iterations to the first good checkpoint with V^pi >= V* - gap."""
    out = []
    for r in runs:
        if r.v_star is None:
            continue
        out.append(iterations_to(r, r.v_star - gap, good=True))
    return out


def fmt(value: Value | None, digits: int = 0, thousands: bool = True) -> str:
    """Format a number for the report: '12,345', '0.27711', '> 500,000', 'n/a'."""
    if value is None:
        return "n/a"
    if isinstance(value, Censored):
        return "> " + fmt(value.bound, digits, thousands)
    if isinstance(value, (int, np.integer)):
        return f"{value:,}" if thousands else str(value)
    if not math.isfinite(value):
        return "n/a" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if digits == 0:
        return f"{round(value):,}" if thousands else str(round(value))
    return f"{value:,.{digits}f}" if thousands else f"{value:.{digits}f}"


def value_float(value: Value) -> float:
    return math.inf if isinstance(value, Censored) else float(value)


def binned_mean_lengths(run: RunOutcome, edges: np.ndarray) -> np.ndarray:
    """Mean trial length of ``run`` in each bin of trials (NaN where the run has no trial)."""
    total = np.zeros(len(edges) - 1)
    count = np.zeros(len(edges) - 1)
    idx = np.searchsorted(edges, run.rows_trial, side="left") - 1
    ok = (idx >= 0) & (idx < len(total))
    np.add.at(total, idx[ok], (run.rows_window_trials * run.rows_window_mean_length)[ok])
    np.add.at(count, idx[ok], run.rows_window_trials[ok])
    out = np.full(len(total), np.nan)
    np.divide(total, count, out=out, where=count > 0)
    return out


@dataclass
class LengthSettling:
    first: float        # median trial length over the first bin
    final: float        # ... over the last 20% of the trials
    settle_trial: int   # from the start of this bin on, every bin is within tolerance of final
    trials: int


def length_settling(runs: Sequence[RunOutcome], tolerance: float = 0.1, bins: int = 100) -> LengthSettling | None:
    """When the median (over seeds) trial length of an unlabeled learner stops decreasing."""
    runs = [r for r in runs if r.rows_trial is not None and r.trials >= bins]
    if not runs:
        return None
    horizon = min(r.trials for r in runs)
    edges = np.linspace(0, horizon, bins + 1)
    curves = np.array([binned_mean_lengths(r, edges) for r in runs])
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(curves, axis=0)
    tail = med[int(0.8 * bins):]
    final = float(np.nanmean(tail))
    settle = bins - 1
    for i in range(bins - 1, -1, -1):
        if not np.isnan(med[i]) and abs(med[i] - final) <= tolerance:
            settle = i
        else:
            break
    return LengthSettling(first=float(med[0]), final=final, settle_trial=int(edges[settle]), trials=int(horizon))
