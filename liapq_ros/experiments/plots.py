"""
The figures of the report (matplotlib, Agg backend).

Curves are medians over seeds with the interquartile band; LIAPQ halts are marked per seed.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from .analysis import GOOD_REACH, SettingStats, binned_mean_lengths
from .runs import RunOutcome


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 9, "axes.grid": True, "grid.alpha": 0.3, "figure.dpi": 100,
                         "savefig.dpi": 110, "axes.spines.top": False, "axes.spines.right": False})
    return plt


COLORS = {"iapq": "tab:blue", "liapq-eps0.1": "tab:red", "liapq-eps0.01": "tab:green", "apq": "tab:gray",
          "iql": "tab:purple"}


def _color(setting: str) -> str:
    for key, color in COLORS.items():
        if setting.endswith(key):
            return color
    return "black"


def _save(fig, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, metadata={"Software": None})
    tmp.replace(path)


def _plain_minor(ax) -> None:
    """No labels on minor ticks of log axes (they crowd short ranges)."""
    from matplotlib.ticker import NullFormatter

    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.yaxis.set_minor_formatter(NullFormatter())


binned_lengths = binned_mean_lengths


def cumulative_at(run: RunOutcome, points: np.ndarray) -> np.ndarray:
    """Cumulative iterations after trial ``points`` (NaN beyond the run's last trial)."""
    values = np.interp(points, np.concatenate([[0], run.rows_trial]), np.concatenate([[0], run.rows_iterations]))
    return np.where(points <= run.rows_trial[-1], values, np.nan)


def _band(ax, x, matrix, color, label, min_fraction=0.5):
    """Median and IQR over rows of ``matrix`` (runs x points) where enough runs have data."""
    present = np.sum(~np.isnan(matrix), axis=0)
    need = max(1, math.ceil(min_fraction * matrix.shape[0]))
    mask = present >= need
    if not mask.any():
        return
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            q25, q50, q75 = (np.nanpercentile(matrix[:, mask], q, axis=0) for q in (25, 50, 75))
    ax.plot(x[mask], q50, color=color, lw=1.4, label=label)
    ax.fill_between(x[mask], q25, q75, color=color, alpha=0.2, lw=0)


def label_of(setting: str) -> str:
    name = setting.split("/")[-1]
    if name.startswith("liapq-eps"):
        return f"LIAPQ (ε = {name[len('liapq-eps'):]})"
    return {"iapq": "IAPQ", "apq": "APQ", "iql": "IQL"}.get(name, name)


def learning_dynamics_figure(path: Path, title: str, settings: Sequence[SettingStats], bins: int = 120) -> None:
    """Figures 2 / 3: left, average trial length; right, cumulative iterations; vs trials."""
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    xmax = max(int(r.trials) for s in settings for r in s.runs)
    edges = np.linspace(0, xmax, bins + 1)
    centers = 0.5 * (edges[1:] + edges[:-1])
    points = edges[1:]
    for s in settings:
        color = _color(s.setting)
        lengths = np.array([binned_lengths(r, edges) for r in s.runs])
        _band(left, centers / 1000.0, lengths, color, label_of(s.setting))
        cumulative = np.array([cumulative_at(r, points) for r in s.runs])
        _band(right, points / 1000.0, cumulative / 1e5, color, label_of(s.setting))
        halted = [r for r in s.runs if r.halted]
        if halted:
            ht = np.array([r.trials for r in halted]) / 1000.0
            hi = np.array([r.iterations for r in halted]) / 1e5
            right.scatter(ht, hi, marker="x", color=color, s=22, zorder=3,
                          label=f"{label_of(s.setting)} halts ({len(halted)}/{s.n})")
            left.plot(ht, np.zeros_like(ht), "|", color=color, ms=12, mew=1.5, clip_on=False, zorder=3)
            left.axvline(np.median(ht), color=color, ls=":", lw=1)
    left.set_xlabel("number of trials (thousands)")
    left.set_ylabel("length of a trial (actions), bin mean")
    left.set_ylim(bottom=0)
    left.set_xlim(0, xmax / 1000.0)
    left.set_title("trial length (median, IQR over seeds; | = a LIAPQ halt)")
    right.set_xlabel("number of trials (thousands)")
    right.set_ylabel("total number of iterations (×10⁵)")
    right.set_xlim(0, xmax / 1000.0)
    right.set_ylim(bottom=0)
    right.set_title("cumulative iterations (× = a LIAPQ halt)")
    left.legend(loc="upper right", fontsize=8)
    right.legend(loc="upper left", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def _step_values(run: RunOutcome, grid: np.ndarray, attr: str = "v_pi") -> np.ndarray:
    its = np.array([c.iterations for c in run.checkpoints], dtype=float)
    vals = np.array([getattr(c, attr) for c in run.checkpoints], dtype=float)
    idx = np.searchsorted(its, grid, side="right") - 1
    out = np.where(idx >= 0, vals[np.clip(idx, 0, None)], np.nan)
    return np.where(grid <= its[-1] * 1.0000001, out, np.nan)


def _iteration_grid(settings: Sequence[SettingStats]) -> np.ndarray:
    """Return 300 log-spaced iteration counts from the first checkpoint to the longest run."""
    lo = min(c.iterations for s in settings for r in s.runs for c in r.checkpoints if c.iterations > 0)
    hi = max(r.iterations for s in settings for r in s.runs)
    return np.geomspace(max(lo, 1), hi, 300)


def value_figure(path: Path, title: str, settings: Sequence[SettingStats], v_star: float) -> None:
    """V^pi(s0) against cumulative iterations (left) and the gap V* - V^pi (right, log)."""
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    grid = _iteration_grid(settings)
    for s in settings:
        color = _color(s.setting)
        values = np.array([_step_values(r, grid) for r in s.runs])
        _band(left, grid, values, color, label_of(s.setting))
        gaps = np.maximum(v_star - values, 1e-6)
        gaps[np.isnan(values)] = np.nan
        _band(right, grid, gaps, color, label_of(s.setting))
        halted = [r for r in s.runs if r.halted]
        if halted:
            left.scatter([r.iterations for r in halted], [r.v_pi for r in halted], marker="x", color=color, s=22,
                         zorder=3, label=f"{label_of(s.setting)} halts")
            right.scatter([r.iterations for r in halted], [max(v_star - r.v_pi, 1e-6) for r in halted],
                          marker="x", color=color, s=22, zorder=3)
    left.axhline(v_star, color="black", ls="--", lw=1, label=f"V*(s0) = {v_star:.5f}")
    left.set_xscale("log")
    left.set_ylim(v_star - 0.12, v_star + 0.01)
    left.set_xlabel("cumulative iterations")
    left.set_ylabel("V^π(s0) (exact, greedy joint policy)")
    left.set_title("V^π(s0) → V*(s0) (median, IQR over seeds)")
    left.legend(loc="lower right", fontsize=8)
    right.set_xscale("log")
    right.set_yscale("log")
    right.set_xlabel("cumulative iterations")
    right.set_ylabel("V*(s0) − V^π(s0)  (floored at 1e-6)")
    right.set_title("quality gap")
    fig.suptitle(title)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def sweep_figure(path: Path, rows: Sequence[dict]) -> None:
    """
    Draw the halting trials of LIAPQ under each reading (one-factor-at-a-time), per p and epsilon.

    ``rows``: dicts with variant, p, eps, trials (list over seeds), halted (list of bools).
    """
    plt = _pyplot()
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    combos = list(dict.fromkeys((r["p"], r["eps"]) for r in rows))
    fig, ax = plt.subplots(figsize=(11, 4.2))
    width = 0.8 / max(1, len(combos))
    markers = {0: "o", 1: "s", 2: "^", 3: "D"}
    colors = ["tab:red", "tab:green", "tab:orange", "tab:cyan"]
    for ci, combo in enumerate(combos):
        for vi, variant in enumerate(variants):
            match = [r for r in rows if r["variant"] == variant and (r["p"], r["eps"]) == combo]
            if not match:
                continue
            r = match[0]
            x = vi - 0.4 + width * (ci + 0.5)
            trials = np.array(r["trials"], dtype=float)
            halted = np.array(r["halted"], dtype=bool)
            ax.scatter(np.full(halted.sum(), x), trials[halted], color=colors[ci % 4], marker=markers[ci % 4],
                       s=18, label=f"p = {combo[0]}, ε = {combo[1]}" if vi == 0 else None)
            ax.scatter(np.full((~halted).sum(), x), trials[~halted], facecolors="none",
                       edgecolors=colors[ci % 4], marker=markers[ci % 4], s=30)
            if trials.size:
                ax.hlines(np.median(trials), x - width / 2, x + width / 2, color=colors[ci % 4], lw=1.5)
    ax.set_xticks(range(len(variants)))
    ax.set_xticklabels(variants, rotation=0)
    ax.set_yscale("log")
    _plain_minor(ax)
    ax.set_ylabel("LIAPQ trials to halt (hollow: hit the cap)")
    ax.set_title("sensitivity to the ambiguous readings (one factor at a time; bar = median over seeds)")
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def scale_figure(path: Path, rows: Sequence[dict]) -> None:
    """
    Draw LIAPQ's cost against the joint state space: iterations, states visited, memory, wall.

    ``rows``: dicts with label, robots, joint_states, and per-seed lists iterations,
    known_states, table_mb, wall_s, halted.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(14, 3.6))
    panels = (("iterations", "iterations (to halt or cap)"), ("known_states", "joint states visited"),
              ("table_mb", "Q/count tables (MB, both robots)"), ("wall_s", "wall time (s)"))
    for ax, (key, ylabel) in zip(axes, panels):
        for robots, marker, color in ((2, "o", "tab:blue"), (3, "s", "tab:orange")):
            sel = [r for r in rows if r["robots"] == robots]
            if not sel:
                continue
            xs = [r["joint_states"] for r in sel]
            meds = [float(np.median(r[key])) for r in sel]
            ax.plot(xs, meds, color=color, marker=marker, lw=1, label=f"{robots} robots")
            for r in sel:
                halted = np.array(r["halted"], dtype=bool)
                vals = np.array(r[key], dtype=float)
                ax.scatter(np.full((~halted).sum(), r["joint_states"]), vals[~halted], facecolors="none",
                           edgecolors="red", marker=marker, s=40, zorder=3)
        ax.set_xscale("log")
        ax.set_yscale("log")
        _plain_minor(ax)
        ax.set_xlabel("joint states |S|")
        ax.set_title(ylabel, fontsize=9)
    axes[0].legend(fontsize=8)
    fig.suptitle("LIAPQ (ε = 0.1, p = 0.99) against the joint state space (median over seeds; red: hit the cap)")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def init_gain_figure(path: Path, title: str, settings: Sequence[SettingStats], v_star: float) -> None:
    """Draw the quality gap against iterations for APQ, IAPQ, IQL (and LIAPQ halts)."""
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    grid = _iteration_grid(settings)
    for s in settings:
        color = _color(s.setting)
        values = np.array([_step_values(r, grid) for r in s.runs])
        gaps = np.maximum(v_star - values, 1e-6)
        gaps[np.isnan(values)] = np.nan
        _band(left, grid, gaps, color, label_of(s.setting))
        reach = np.array([_step_values(r, grid, "reach_probability") for r in s.runs])
        _band(right, grid, reach, color, label_of(s.setting))
    left.set_xscale("log")
    left.set_yscale("log")
    left.set_xlabel("cumulative iterations")
    left.set_ylabel("V*(s0) − V^π(s0)  (floored at 1e-6)")
    left.legend(fontsize=8)
    left.set_title("quality gap (median, IQR)")
    right.axhline(GOOD_REACH, color="black", ls="--", lw=1, label="0.99 (good policy)")
    right.set_xscale("log")
    right.set_xlabel("cumulative iterations")
    right.set_ylabel("P(reach the terminal state)")
    right.set_title("probability of reaching the terminal state")
    right.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
