"""``liapq reproduce``: the paper's Figures 2 and 3, the side studies and ``results.md``.

    liapq reproduce [--figure 2|3|all] [--seeds N] [--jobs N] [--out DIR] [--quick]

Runs every learning run of the plan (``experiments/plan.py``) through the in-process
engine in ``--jobs`` worker processes, writes the per-run CSVs under ``DIR/data``, the
figures under ``DIR/figures`` and the report ``DIR/results.md``. One line per finished
run goes to stderr.

Environment (not options, so that the command line stays the one in the report):

* ``LIAPQ_REPRODUCE_CACHE=DIR``: keep each run's outcome in DIR, keyed by its full
  specification, and reuse it when the same run is asked for again (the report counts
  reused runs). Results are deterministic functions of the specification, except wall
  times.
"""

from __future__ import annotations

import csv
import gzip
import hashlib
import io
import json
import math
import multiprocessing
import os
import pickle
import shlex
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from datetime import datetime, timezone
from pathlib import Path
from typing import Sequence

from .core.tables import atomic_write_text
from .experiments.plan import build_runs, estimated_cost, make_plan
from .experiments.runs import RunOutcome, RunSpec, run_worker, write_gzip_text

RUNS_CSV_FIELDS = (
    "key", "group", "setting", "algorithm", "seed", "width", "height", "robots", "joint_states",
    "success_probability", "discount", "epsilon", "smoothing", "learning_rate", "learning_rate_decay",
    "max_trials", "max_iterations", "max_wall_time", "halt_reason", "halted", "trials", "iterations",
    "v_star", "v_pi", "expected_steps_star", "expected_steps_pi", "reach_probability_pi", "known_states",
    "solved_states", "table_entries", "table_bytes", "peak_rss_mb", "wall_s", "eval_s", "trials_csv")
CHECKPOINT_FIELDS = ("key", "trial", "iterations", "v_pi", "expected_steps", "reach_probability",
                     "reachable_states", "known_states", "solved_states")


def command_line(args) -> str:
    parts = ["liapq", "reproduce", "--figure", str(args.figure), "--seeds", str(args.seeds), "--jobs",
             str(args.jobs), "--out", str(args.out)]
    if args.quick:
        parts.append("--quick")
    return " ".join(shlex.quote(p) for p in parts)


def spec_digest(spec: RunSpec) -> str:
    return hashlib.sha256(json.dumps(spec.to_dict(), sort_keys=True).encode()).hexdigest()[:20]


class Progress:
    """One line per finished run on stderr, with a rough estimate of the time left."""

    def __init__(self, specs: Sequence[RunSpec], stream=sys.stderr):
        self.total = len(specs)
        self.cost = {s.key: estimated_cost(s) for s in specs}
        self.total_cost = sum(self.cost.values()) or 1.0
        self.done = 0
        self.done_cost = 0.0
        self.start = time.monotonic()
        self.stream = stream

    def finished(self, outcome: RunOutcome, reused: bool = False) -> None:
        self.done += 1
        self.done_cost += self.cost.get(outcome.spec.key, 0.0)
        elapsed = time.monotonic() - self.start
        left = ""
        if 0 < self.done_cost < self.total_cost and elapsed > 5 and not reused:
            left = f", ~{elapsed * (self.total_cost - self.done_cost) / self.done_cost / 60:.0f} min left"
        if outcome.error:
            what = "ERROR " + outcome.error.splitlines()[0]
        else:
            v_star = "n/a" if outcome.v_star is None else f"{outcome.v_star:.5f}"
            what = (f"{outcome.halt_reason}, {outcome.trials:,} trials, {outcome.iterations:,} it, "
                    f"V^pi {outcome.v_pi:.5f} (V* {v_star}), P(reach) {outcome.reach_probability_pi:.4f}, "
                    f"{outcome.wall_s:.1f} s{' (cached)' if reused else ''}")
        self.stream.write(f"[{self.done:>{len(str(self.total))}}/{self.total}] {outcome.spec.key}: {what}  "
                          f"({elapsed / 60:.1f} min{left})\n")
        self.stream.flush()


def run_all(specs: Sequence[RunSpec], jobs: int, data_dir: Path, cache_dir: Path | None) -> tuple[list[RunOutcome], int]:
    """Every run, in worker processes (the expensive ones first). Returns (outcomes, reused)."""
    progress = Progress(specs)
    outcomes: dict[str, RunOutcome] = {}
    todo: list[RunSpec] = []
    reused = 0
    for spec in specs:
        cached = _cache_load(cache_dir, spec)
        if cached is not None and (not cached.csv_path or Path(cached.csv_path).exists()
                                   or _restore_csv(cached, data_dir)):
            outcomes[spec.key] = cached
            reused += 1
            progress.finished(cached, reused=True)
        else:
            todo.append(spec)
    # Scale runs measure peak memory, so each gets a fresh process; the others share workers.
    shared = sorted((s for s in todo if s.group != "scale"), key=estimated_cost, reverse=True)
    fresh = sorted((s for s in todo if s.group == "scale"), key=estimated_cost, reverse=True)
    for batch, per_child in ((shared, None), (fresh, 1)):
        if not batch:
            continue
        for outcome in _pool_map(batch, jobs, data_dir, per_child):
            outcomes[outcome.spec.key] = outcome
            if not outcome.error:
                _cache_store(cache_dir, outcome)
            progress.finished(outcome)
    return [outcomes[s.key] for s in specs], reused


def _pool_map(specs: Sequence[RunSpec], jobs: int, data_dir: Path, per_child: int | None):
    if per_child is None:
        context = multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn")
        executor = ProcessPoolExecutor(max_workers=jobs, mp_context=context)
    else:
        executor = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                                       max_tasks_per_child=per_child)
    with executor:
        pending = {executor.submit(run_worker, spec, str(data_dir)) for spec in specs}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                yield future.result()


def _cache_path(cache_dir: Path, spec: RunSpec) -> Path:
    return cache_dir / f"{spec_digest(spec)}.pkl"


def _cache_load(cache_dir: Path | None, spec: RunSpec) -> RunOutcome | None:
    if cache_dir is None:
        return None
    path = _cache_path(cache_dir, spec)
    if not path.exists():
        return None
    try:
        with open(path, "rb") as handle:
            payload = pickle.load(handle)
    except Exception:  # noqa: BLE001 - a broken cache entry is recomputed
        return None
    outcome, csv_bytes = payload["outcome"], payload["csv"]
    if outcome.spec != spec:
        return None
    outcome._cached_csv = csv_bytes  # type: ignore[attr-defined]
    return outcome


def _restore_csv(outcome: RunOutcome, data_dir: Path) -> bool:
    data = getattr(outcome, "_cached_csv", None)
    if data is None:
        return False
    path = data_dir / f"{outcome.spec.key}.trials.csv.gz"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    outcome.csv_path = str(path)
    return True


def _cache_store(cache_dir: Path | None, outcome: RunOutcome) -> None:
    if cache_dir is None:
        return
    cache_dir.mkdir(parents=True, exist_ok=True)
    csv_bytes = Path(outcome.csv_path).read_bytes() if outcome.csv_path else None
    tmp = _cache_path(cache_dir, outcome.spec).with_suffix(".tmp")
    with open(tmp, "wb") as handle:
        pickle.dump({"outcome": outcome, "csv": csv_bytes}, handle)
    tmp.replace(_cache_path(cache_dir, outcome.spec))


def _num(x) -> str:
    if x is None:
        return ""
    if isinstance(x, float):
        return "" if math.isnan(x) else repr(x)
    return str(x)


def runs_csv_text(outcomes: Sequence[RunOutcome], out: Path) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(RUNS_CSV_FIELDS)
    for o in outcomes:
        s = o.spec
        rel = os.path.relpath(o.csv_path, out) if o.csv_path else ""
        writer.writerow([
            s.key, s.group, s.setting, s.algorithm, s.seed, s.width, s.height, s.num_robots, s.joint_states,
            _num(s.success_probability), _num(s.discount), _num(s.epsilon), _num(s.smoothing),
            _num(s.learning_rate), _num(s.learning_rate_decay), s.max_trials, s.max_iterations,
            _num(float(s.max_wall_time)), o.halt_reason, int(o.halted), o.trials, o.iterations, _num(o.v_star),
            _num(o.v_pi), _num(o.expected_steps_star), _num(o.expected_steps_pi), _num(o.reach_probability_pi),
            " ".join(map(str, o.known_states)), " ".join(map(str, o.solved_states)), o.table_entries,
            o.table_bytes, f"{o.peak_rss_mb:.1f}", f"{o.wall_s:.3f}", f"{o.eval_s:.3f}", rel.replace(os.sep, "/")])
    return buffer.getvalue()


def checkpoints_csv_text(outcomes: Sequence[RunOutcome]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CHECKPOINT_FIELDS)
    for o in outcomes:
        for c in o.checkpoints:
            writer.writerow([o.spec.key, c.trial, c.iterations, _num(c.v_pi), _num(c.expected_steps),
                             _num(c.reach_probability), c.reachable_states, c.known_states,
                             " ".join(map(str, c.solved_states))])
    return buffer.getvalue()


def remove_stale_trial_csvs(data_dir: Path, keep: set[Path]) -> None:
    """Trial CSVs of runs that are not in this plan (e.g. an earlier --quick) are removed."""
    if not data_dir.exists():
        return
    for path in data_dir.rglob("*.trials.csv.gz"):
        if path.resolve() not in keep:
            path.unlink()
    for directory in sorted((d for d in data_dir.rglob("*") if d.is_dir()), key=lambda d: -len(d.parts)):
        if not any(directory.iterdir()):
            directory.rmdir()


def make_figures(plan, outcomes: Sequence[RunOutcome], figures_dir: Path) -> list[Path]:
    from .experiments import plots
    from .experiments.analysis import group_settings
    from .experiments.plan import EPSILONS, liapq_name, p_label
    from .experiments.report import scale_plot_rows, sweep_plot_rows

    groups = group_settings(o for o in outcomes if not o.error)
    figs = {s: st for (g, s), st in groups.items() if g == "figures"}
    written = []
    for p in plan.probabilities:
        pl = p_label(p)
        number = 2 if p == 0.99 else 3
        stats = [figs[k] for k in (f"{pl}/iapq", *(f"{pl}/{liapq_name(e)}" for e in EPSILONS)) if k in figs]
        if not stats:
            continue
        v_star = next((r.v_star for s in stats for r in s.runs if r.v_star is not None), None)
        path = figures_dir / f"figure{number}.png"
        plots.learning_dynamics_figure(path, f"Figure {number}: learning dynamics in the {plan.width} × {plan.height} "
                                             f"grid, p = {p:g} ({stats[0].n} seeds per curve)"
                                             + (" — QUICK MODE" if plan.quick else ""), stats)
        written.append(path)
        if v_star is not None:
            path = figures_dir / f"value_{pl}.png"
            plots.value_figure(path, f"V^π(s0) of the greedy joint policy, p = {p:g}", stats, v_star)
            written.append(path)
            extra = [st for (g, s), st in groups.items() if g in ("apq", "iql") and s.startswith(pl + "/")]
            if extra:
                path = figures_dir / f"init_gain_{pl}.png"
                plots.init_gain_figure(path, f"Initialization gain and independent learners, p = {p:g}",
                                       [figs[f"{pl}/iapq"], *extra] if f"{pl}/iapq" in figs else extra, v_star)
                written.append(path)
    sweep = {s: st for (g, s), st in groups.items() if g == "sweep"}
    if sweep:
        path = figures_dir / "sweep.png"
        plots.sweep_figure(path, sweep_plot_rows(plan, figs, sweep))
        written.append(path)
    scale = {s: st for (g, s), st in groups.items() if g == "scale"}
    if scale:
        path = figures_dir / "scale.png"
        plots.scale_figure(path, scale_plot_rows(scale))
        written.append(path)
    return written


def reproduce(args) -> int:
    from .experiments.report import write_report

    start = time.monotonic()
    plan = make_plan(bool(args.quick), str(args.figure), int(args.seeds))
    specs = build_runs(plan)
    jobs = args.jobs if args.jobs and args.jobs > 0 else (os.cpu_count() or 1)
    jobs = max(1, min(jobs, len(specs)))
    out = Path(args.out)
    data_dir, figures_dir = out / "data", out / "figures"
    cache = os.environ.get("LIAPQ_REPRODUCE_CACHE")
    cache_dir = Path(cache) if cache else None
    sys.stderr.write(f"liapq reproduce: {len(specs)} runs ({'quick' if plan.quick else 'full'}), "
                     f"{jobs} worker process(es), output in {out}\n")
    outcomes, reused = run_all(specs, jobs, data_dir, cache_dir)
    remove_stale_trial_csvs(data_dir, {Path(o.csv_path).resolve() for o in outcomes if o.csv_path})
    atomic_write_text(data_dir / "runs.csv", runs_csv_text(outcomes, out))
    os.chmod(data_dir / "runs.csv", 0o644)
    write_gzip_text(data_dir / "checkpoints.csv.gz", checkpoints_csv_text(outcomes))
    make_figures(plan, outcomes, figures_dir)
    info = {"wall_s": time.monotonic() - start, "jobs": jobs, "cpus": os.cpu_count(), "reused": reused,
            "learning_s": sum(o.wall_s - o.eval_s for o in outcomes),
            "eval_s": sum(o.eval_s for o in outcomes),
            "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}
    report = write_report(plan, outcomes, command_line(args), info)
    atomic_write_text(out / "results.md", report)
    os.chmod(out / "results.md", 0o644)
    failed = [o for o in outcomes if o.error]
    sys.stderr.write(f"liapq reproduce: wrote {out / 'results.md'} ({len(outcomes)} runs, {len(failed)} failed) "
                     f"in {info['wall_s'] / 60:.1f} min\n")
    for o in failed:
        sys.stderr.write(f"  failed: {o.spec.key}: {o.error}\n")
    return 1 if failed else 0


def read_gzip_csv(path: Path) -> list[dict[str, str]]:
    with gzip.open(path, "rt", newline="") as handle:
        return list(csv.DictReader(handle))
