"""
``liapq reproduce``: the paper's Figures 2 and 3, the side studies and ``results.md``.

    liapq reproduce [--figure 2|3|all] [--seeds N] [--jobs N] [--out DIR] [--quick]

Runs every learning run of the plan (``experiments/plan.py``) through the in-process
engine in ``--jobs`` worker processes, writes the per-run CSVs under ``DIR/data``, the
figures under ``DIR/figures`` and the report ``DIR/results.md``. One line per finished
run goes to stderr; on a terminal a status line below them shows, from the start, the runs
done of the total, the runs in progress and an estimate of the time left.

Ctrl-C or SIGTERM cancels the runs not started, stops the workers within a few seconds
(SIGTERM, then SIGKILL), removes the temporary files of the runs they were making and
exits 130 or 143 without writing the report: finished runs stay in the cache (below),
nothing is half written. Workers ignore the terminal's SIGINT (the main process decides)
and die with the main process (``PR_SET_PDEATHSIG``) if it is killed outright.

Environment (not options, so that the command line stays the one in the report):

* ``LIAPQ_REPRODUCE_CACHE=DIR``: keep each run's outcome in DIR, keyed by its full
  specification and the engine's behaviour (:func:`engine_version`), and reuse it when the
  same run is asked for again of the same engine (the report counts reused runs). Results
  are deterministic functions of the specification and the engine, except wall times.
"""

from __future__ import annotations

import csv
import functools
import gzip
import hashlib
import io
import json
import math
import multiprocessing
import os
import pickle
import shlex
import signal
import sys
import time
from collections import deque
from datetime import datetime, timezone
from pathlib import Path
from typing import Sequence

from .core.tables import atomic_write, atomic_write_text
from .experiments.plan import build_runs, estimated_cost, make_plan
from .experiments.runs import RunOutcome, RunSpec, failed_outcome, run_worker, team_optimum, write_gzip_text

RUNS_CSV_FIELDS = (
    "key", "group", "setting", "algorithm", "seed", "width", "height", "robots", "joint_states",
    "success_probability", "discount", "epsilon", "smoothing", "learning_rate", "learning_rate_decay",
    "max_trials", "max_iterations", "max_wall_time", "halt_reason", "halted", "trials", "iterations",
    "v_star", "v_pi", "expected_steps_star", "expected_steps_pi", "reach_probability_pi", "known_states",
    "solved_states", "table_entries", "table_bytes", "peak_rss_mb", "wall_s", "eval_s", "trials_csv",
    "labeling", "verification_required", "verification_trials", "verification_failures", "verification_steps",
    "verification_value_check", "deployment_episodes", "deployment_success", "deployment_mean_steps",
    "deployment_collisions")
CHECKPOINT_FIELDS = ("key", "trial", "iterations", "v_pi", "expected_steps", "reach_probability",
                     "reachable_states", "known_states", "solved_states")


def command_line(args) -> str:
    parts = ["liapq", "reproduce", "--figure", str(args.figure), "--seeds", str(args.seeds), "--jobs",
             str(args.jobs), "--out", str(args.out)]
    if args.quick:
        parts.append("--quick")
    if args.sweep:
        parts.append("--sweep")
    return " ".join(shlex.quote(p) for p in parts)


def spec_digest(spec: RunSpec) -> str:
    return hashlib.sha256(json.dumps(spec.to_dict(), sort_keys=True).encode()).hexdigest()[:20]


class Progress:
    """
    One line per finished run on stderr; on a terminal also a status line kept below them.

    The status line (runs done / total, runs in progress, elapsed, time left) is drawn from
    the start and refreshed every half second; it is shown only when ``stream`` is a
    terminal (``status=None``: decide by ``stream.isatty()``).
    """

    def __init__(self, specs: Sequence[RunSpec], stream=None, status: bool | None = None):
        self.stream = stream if stream is not None else sys.stderr
        self.total = len(specs)
        self.cost = {s.key: estimated_cost(s) for s in specs}
        self.total_cost = sum(self.cost.values()) or 1.0
        self.done = 0
        self.done_cost = 0.0
        self.computed_cost = 0.0          # of runs computed here (not taken from the cache)
        self.running: dict[str, float] = {}
        self.start = time.monotonic()
        self.compute_start: float | None = None
        self.status = _isatty(self.stream) if status is None else status
        self._drawn = False
        self._last_draw = 0.0

    def started(self, key: str) -> None:
        now = time.monotonic()
        if self.compute_start is None:
            self.compute_start = now
        self.running[key] = now
        self.draw(force=True)

    def time_left(self) -> float | None:
        """Seconds left, from the estimated cost of the runs left and the pace so far."""
        if self.compute_start is None or self.computed_cost <= 0:
            return None
        left = self.total_cost - self.done_cost
        return (time.monotonic() - self.compute_start) * max(0.0, left) / self.computed_cost

    def finished(self, outcome: RunOutcome, reused: bool = False) -> None:
        self.done += 1
        self.running.pop(outcome.spec.key, None)
        cost = self.cost.get(outcome.spec.key, 0.0)
        self.done_cost += cost
        if not reused:
            self.computed_cost += cost
        elapsed = time.monotonic() - self.start
        left = ""
        remaining = self.time_left()
        if remaining is not None and self.done < self.total and not reused and elapsed > 5:
            left = f", ~{remaining / 60:.0f} min left"
        if outcome.error:
            what = "ERROR " + outcome.error.splitlines()[0]
        else:
            v_star = "n/a" if outcome.v_star is None else f"{outcome.v_star:.5f}"
            what = (f"{outcome.halt_reason}, {outcome.trials:,} trials, {outcome.iterations:,} it, "
                    f"V^pi {outcome.v_pi:.5f} (V* {v_star}), P(reach) {outcome.reach_probability_pi:.4f}, "
                    f"{outcome.wall_s:.1f} s{' (cached)' if reused else ''}")
        self._clear()
        self.stream.write(f"[{self.done:>{len(str(self.total))}}/{self.total}] {outcome.spec.key}: {what}  "
                          f"({elapsed / 60:.1f} min{left})\n")
        self.stream.flush()
        self.draw(force=True)

    def status_line(self) -> str:
        now = time.monotonic()
        remaining = self.time_left()
        eta = "time left: estimating" if remaining is None else f"~{_duration(remaining)} left"
        running = sorted(self.running.items(), key=lambda item: item[1])
        names = ", ".join(f"{key} {now - since:.0f} s" for key, since in running)
        return (f"runs {self.done}/{self.total} done, {len(running)} running, {_duration(now - self.start)} "
                f"elapsed, {eta}" + (f" | {names}" if names else ""))

    def draw(self, force: bool = False) -> None:
        """Redraw the status line (terminal only), at most twice a second unless ``force``."""
        now = time.monotonic()
        if not self.status or (not force and now - self._last_draw < 0.5):
            return
        import shutil

        width = max(20, shutil.get_terminal_size((100, 24)).columns - 1)
        self.stream.write("\r\x1b[K" + self.status_line()[:width])
        self.stream.flush()
        self._drawn = True
        self._last_draw = now

    def _clear(self) -> None:
        if self._drawn:
            self.stream.write("\r\x1b[K")
            self._drawn = False

    def close(self) -> None:
        if self.status:
            self._clear()
            self.stream.flush()


def _isatty(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def _duration(seconds: float) -> str:
    seconds = max(0.0, seconds)
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


class Cancelled(Exception):
    """SIGINT or SIGTERM arrived: the runs were cancelled and the workers stopped."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class StopSignals:
    """
    While active (main thread), SIGINT and SIGTERM only set :attr:`signum`.

    The loops that wait for workers look at it and stop. Nothing is interrupted half way (a
    cache entry, a file being written by the main process).
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self) -> "StopSignals":
        import threading

        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, _frame) -> None:
        if self.signum is None:
            self.signum = signum

    def check(self) -> None:
        if self.signum is not None:
            raise Cancelled(self.signum)

    def __exit__(self, *_exc) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)


def run_all(specs: Sequence[RunSpec], jobs: int, data_dir: Path, cache_dir: Path | None,
            stop: StopSignals | None = None) -> tuple[list[RunOutcome], int]:
    """
    Run every spec in worker processes (the expensive ones first); return (outcomes, reused).

    Raises :class:`Cancelled` when ``stop`` saw a signal: the workers are gone by then and
    the temporary files of their runs removed; the runs finished before stay in the cache.
    """
    stop = stop if stop is not None else StopSignals()
    remove_temporaries(data_dir, cache_dir)        # of a run killed earlier
    progress = Progress(specs)
    outcomes: dict[str, RunOutcome] = {}
    todo: list[RunSpec] = []
    reused = 0
    try:
        for spec in specs:
            stop.check()
            cached = _cache_load(cache_dir, spec)
            # A reused run's trial CSV and team picture go to this invocation's output (their
            # cached copies), wherever the run that computed them wrote them.
            if cached is not None and (not cached.csv_path or _restore_csv(cached, data_dir)):
                _restore_picture(cached, data_dir)
                outcomes[spec.key] = cached
                reused += 1
                progress.finished(cached, reused=True)
            else:
                todo.append(spec)
        progress.draw(force=True)
        # Scale runs measure peak memory, so each gets a fresh process; the others share workers.
        shared = sorted((s for s in todo if s.group != "scale"), key=estimated_cost, reverse=True)
        fresh = sorted((s for s in todo if s.group == "scale"), key=estimated_cost, reverse=True)
        for batch, one_run_each in ((shared, False), (fresh, True)):
            if not batch:
                continue
            for outcome in WorkerPool(jobs, data_dir, one_run_each, stop, progress).run(batch):
                outcomes[outcome.spec.key] = outcome
                if not outcome.error:
                    _cache_store(cache_dir, outcome)
                progress.finished(outcome)
    except Cancelled:
        remove_temporaries(data_dir, cache_dir)
        raise
    finally:
        progress.close()
    return [outcomes[s.key] for s in specs], reused


def remove_temporaries(data_dir: Path, cache_dir: Path | None) -> None:
    """Delete the temporary files of runs that did not finish (their workers were stopped)."""
    patterns = [(data_dir, "*.trials.csv.gz.tmp")]
    if cache_dir is not None:
        patterns.append((cache_dir, "*.pkl.tmp"))
        patterns.append((cache_dir, "*.tmp"))
    for directory, pattern in patterns:
        if directory.is_dir():
            for path in directory.rglob(pattern):
                try:
                    path.unlink()
                except OSError:
                    pass


_WORKER_STOP_GRACE_S = 2.0


def _worker_main(conn, data_dir: str) -> None:  # pragma: no cover - runs in the worker process
    """Serve as a worker: run the specs the main process sends, send each outcome back; None ends it."""
    # A terminal's Ctrl-C reaches the whole process group: the main process decides what
    # happens (it stops the workers with SIGTERM, whose default action ends them at once).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    from .launcher import _child_preexec

    _child_preexec()        # PR_SET_PDEATHSIG: a worker does not outlive a killed main process
    while True:
        try:
            spec = conn.recv()
        except (EOFError, OSError):
            return
        if spec is None:
            return
        conn.send(run_worker(spec, data_dir))


class _Worker:
    def __init__(self, context, data_dir: str):
        import multiprocessing.connection  # noqa: F401 - Pipe

        self.conn, child = context.Pipe()
        self.process = context.Process(target=_worker_main, args=(child, data_dir), daemon=True)
        self.process.start()
        child.close()
        self.spec: RunSpec | None = None
        self.runs = 0

    def assign(self, spec: RunSpec) -> None:
        self.spec = spec
        self.runs += 1
        self.conn.send(spec)


class WorkerPool:
    """
    ``jobs`` worker processes that the main process feeds one run at a time.

    Each worker has its own pipe (no shared queue, no lock a killed worker could hold),
    so the pool can always be stopped: :meth:`stop` sends SIGTERM to every worker, then
    SIGKILL to those still alive after a grace period, and reaps them all. With
    ``one_run_each`` every run gets a fresh process (spawned, for its peak memory).
    """

    def __init__(self, jobs: int, data_dir: Path, one_run_each: bool, stop: StopSignals, progress: Progress):
        start_method = "spawn" if one_run_each or "fork" not in multiprocessing.get_all_start_methods() else "fork"
        self.context = multiprocessing.get_context(start_method)
        self.jobs = max(1, jobs)
        self.data_dir = str(data_dir)
        self.one_run_each = one_run_each
        self.stop_signals = stop
        self.progress = progress
        self.workers: list[_Worker] = []

    def run(self, specs: Sequence[RunSpec]):
        """Yield the outcome of every spec as it finishes (in no fixed order)."""
        from multiprocessing.connection import wait as wait_for

        todo = deque(specs)
        try:
            while todo or any(w.spec is not None for w in self.workers):
                self.stop_signals.check()
                self._assign(todo)
                busy = [w for w in self.workers if w.spec is not None]
                wait_for([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout=0.25)
                for worker in busy:
                    outcome = self._collect(worker)
                    if outcome is not None:
                        yield outcome
                self.progress.draw()
        except BaseException:
            self.stop()
            raise
        self.close()

    def _assign(self, todo: deque) -> None:
        for worker in [w for w in self.workers if w.spec is None]:
            if not todo:
                break
            self.stop_signals.check()
            worker.assign(todo.popleft())
            self.progress.started(worker.spec.key)
        while todo and len(self.workers) < self.jobs:
            self.stop_signals.check()
            worker = _Worker(self.context, self.data_dir)
            self.workers.append(worker)
            worker.assign(todo.popleft())
            self.progress.started(worker.spec.key)

    def _collect(self, worker: _Worker) -> RunOutcome | None:
        spec = worker.spec
        outcome = None
        try:
            if worker.conn.poll():
                outcome = worker.conn.recv()
        except (EOFError, OSError):
            outcome = None
        if outcome is None:
            if worker.process.is_alive():
                return None
            # killed (out of memory?) or crashed
            outcome = failed_outcome(spec, f"the worker process died (exit code {worker.process.exitcode})")
            self._retire(worker, kill=True)
            return outcome
        worker.spec = None
        if self.one_run_each:
            self._retire(worker)
        return outcome

    def _retire(self, worker: _Worker, kill: bool = False) -> None:
        if not kill:
            try:
                worker.conn.send(None)
            except (OSError, ValueError):
                pass
        worker.process.join(timeout=_WORKER_STOP_GRACE_S if not kill else 0.1)
        if worker.process.is_alive():
            worker.process.kill()
            worker.process.join(timeout=1.0)
        worker.conn.close()
        self.workers.remove(worker)

    def close(self) -> None:
        """Every run is done: let the workers end by themselves."""
        for worker in list(self.workers):
            self._retire(worker)

    def stop(self) -> None:
        """Stop every worker now: SIGTERM, SIGKILL after a grace period, reap them."""
        for worker in self.workers:
            if worker.process.is_alive():
                worker.process.terminate()
        deadline = time.monotonic() + _WORKER_STOP_GRACE_S
        for worker in self.workers:
            worker.process.join(timeout=max(0.0, deadline - time.monotonic()))
        for worker in self.workers:
            if worker.process.is_alive():
                worker.process.kill()
                worker.process.join(timeout=1.0)
            worker.conn.close()
        self.workers.clear()


#: The engine's recorded behaviour: every scenario's run fingerprint (benchmarks/fingerprint_core.py),
#: which the test suite checks the engine against (test/test_core_fingerprints.py).
FINGERPRINT_BASELINE = Path(__file__).resolve().parents[1] / "benchmarks" / "fingerprint_core_baseline.json"


@functools.lru_cache(maxsize=None)
def engine_version() -> str:
    """
    Return what a cached outcome must have been computed by, besides its specification.

    The hash of the engine's fingerprint baseline: an engine whose runs change gets a new
    baseline (the suite fails until it has one), so a cached outcome of another engine is
    never taken for this one's, while a change that leaves every run bit for bit the same
    (speed, style) keeps the cache. Without the baseline (an installed package, no source
    tree) the hash of the core's and the experiments' source files stands in.
    """
    digest = hashlib.sha256()
    if FINGERPRINT_BASELINE.is_file():
        digest.update(FINGERPRINT_BASELINE.read_bytes())
    else:
        package = Path(__file__).resolve().parent
        for path in sorted([*package.glob("core/*.py"), *package.glob("experiments/*.py")]):
            digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:12]


def _cache_path(cache_dir: Path, spec: RunSpec) -> Path:
    return cache_dir / f"{spec_digest(spec)}-e{engine_version()}.pkl"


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
    # V* is taken afresh (it is exact and cached per game): until 2026-12-22 the per-process
    # cache of ``team_optimum`` ignored the walls, and a run could get the V* of another game
    # of the same size, starts, goals and p (corridor-L5-p0.95-side1 got config/corridor's).
    optimum = team_optimum(spec.game())
    outcome.v_star = None if optimum is None else optimum.start_value
    outcome.expected_steps_star = None if optimum is None else optimum.expected_steps
    outcome._cached_csv = csv_bytes  # type: ignore[attr-defined]
    outcome._cached_picture = payload.get("picture")  # type: ignore[attr-defined]
    return outcome


def _restore_picture(outcome: RunOutcome, data_dir: Path) -> None:
    """Put a reused run's team picture in this invocation's ``figures/teams`` (the cached copy)."""
    if not outcome.picture_path:
        return
    source = Path(outcome.picture_path)
    data = getattr(outcome, "_cached_picture", None)
    if data is None and source.is_file():     # a cache entry written before pictures were cached
        data = source.read_bytes()
    if data is None:
        outcome.picture_path = ""       # the report leaves it out
        return
    outcome.picture_path = str(_write_cached(data_dir.parent / "figures" / "teams" / source.name, data))


def _restore_csv(outcome: RunOutcome, data_dir: Path) -> bool:
    data = getattr(outcome, "_cached_csv", None)
    if data is None:
        return False
    outcome.csv_path = str(_write_cached(data_dir / f"{outcome.spec.key}.trials.csv.gz", data))
    return True


def _write_cached(path: Path, data: bytes) -> Path:
    """Write a cached file's ``data`` to ``path`` atomically (its directory made); return ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda handle: handle.write(data))
    return path


def _cache_store(cache_dir: Path | None, outcome: RunOutcome) -> None:
    if cache_dir is None:
        return
    cache_dir.mkdir(parents=True, exist_ok=True)
    csv_bytes = Path(outcome.csv_path).read_bytes() if outcome.csv_path else None
    picture = Path(outcome.picture_path).read_bytes() if outcome.picture_path else None
    tmp = _cache_path(cache_dir, outcome.spec).with_suffix(".pkl.tmp")
    with open(tmp, "wb") as handle:
        pickle.dump({"outcome": outcome, "csv": csv_bytes, "picture": picture}, handle)
    tmp.replace(_cache_path(cache_dir, outcome.spec))


def _num(x) -> str:
    if x is None:
        return ""
    if isinstance(x, float):
        return "" if math.isnan(x) else repr(x)
    return str(x)


def _deployment_columns(deployment: dict | None) -> list[str]:
    if not deployment:
        return ["", "", "", ""]
    return [str(deployment["episodes"]), _num(deployment["success_rate"]), _num(deployment["mean_steps"]),
            _num(deployment["collisions_per_episode"])]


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
            o.table_bytes, f"{o.peak_rss_mb:.1f}", f"{o.wall_s:.3f}", f"{o.eval_s:.3f}", rel.replace(os.sep, "/"),
            s.labeling, s.verification_trials, o.verification_trials, o.verification_failures, o.verification_steps,
            int(s.verification_value_check), *_deployment_columns(o.deployment)])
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
    """``liapq reproduce``; 130 / 143 after Ctrl-C / SIGTERM (the runs cancelled, no report)."""
    with StopSignals() as stop:
        try:
            return _reproduce(args, stop)
        except Cancelled as cancelled:
            cache = os.environ.get("LIAPQ_REPRODUCE_CACHE")
            kept = (f"the runs finished so far are kept in {cache} (LIAPQ_REPRODUCE_CACHE) and reused next time"
                    if cache else "set LIAPQ_REPRODUCE_CACHE=DIR to keep finished runs across an interruption")
            sys.stderr.write(f"liapq reproduce: stopped by {cancelled}: runs cancelled, workers stopped, "
                             f"no report written; {kept}\n")
            return 128 + cancelled.signum


def _reproduce(args, stop: StopSignals) -> int:
    from .experiments.report import write_report

    start = time.monotonic()
    plan = make_plan(bool(args.quick), str(args.figure), int(args.seeds), bool(args.sweep))
    specs = build_runs(plan)
    jobs = args.jobs if args.jobs and args.jobs > 0 else (os.cpu_count() or 1)
    jobs = max(1, min(jobs, len(specs)))
    out = Path(args.out)
    data_dir, figures_dir = out / "data", out / "figures"
    cache = os.environ.get("LIAPQ_REPRODUCE_CACHE")
    cache_dir = Path(cache) if cache else None
    sys.stderr.write(f"liapq reproduce: {len(specs)} runs ({'quick' if plan.quick else 'full'}), "
                     f"{jobs} worker process(es), output in {out}\n")
    outcomes, reused = run_all(specs, jobs, data_dir, cache_dir, stop)
    stop.check()
    remove_stale_trial_csvs(data_dir, {Path(o.csv_path).resolve() for o in outcomes if o.csv_path})
    atomic_write_text(data_dir / "runs.csv", runs_csv_text(outcomes, out))
    write_gzip_text(data_dir / "checkpoints.csv.gz", checkpoints_csv_text(outcomes))
    stop.check()
    make_figures(plan, outcomes, figures_dir)
    stop.check()
    info = {"wall_s": time.monotonic() - start, "jobs": jobs, "cpus": os.cpu_count(), "reused": reused,
            "learning_s": sum(o.wall_s - o.eval_s for o in outcomes),
            "eval_s": sum(o.eval_s for o in outcomes),
            "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}
    report = write_report(plan, outcomes, command_line(args), info)
    atomic_write_text(out / "results.md", report)
    failed = [o for o in outcomes if o.error]
    sys.stderr.write(f"liapq reproduce: wrote {out / 'results.md'} ({len(outcomes)} runs, {len(failed)} failed) "
                     f"in {info['wall_s'] / 60:.1f} min\n")
    for o in failed:
        sys.stderr.write(f"  failed: {o.spec.key}: {o.error}\n")
    return 1 if failed else 0


def read_gzip_csv(path: Path) -> list[dict[str, str]]:
    with gzip.open(path, "rt", newline="") as handle:
        return list(csv.DictReader(handle))
