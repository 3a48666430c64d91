"""Saving and restoring a learner's tables: plain numpy arrays in an ``.npz`` file.

No pickle: every field is a numeric array, and the generator state and the configuration
are stored as JSON text in a uint8 array. Files are written atomically (a temporary file
in the same directory, fsync, ``os.replace``), so a reader sees the old or the new file,
never a partial one.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from .learner import AdaptivePlayQLearner, LabeledAdaptivePlayQLearner, LearnerConfig, StateRecord

FORMAT_VERSION = 1


def learner_arrays(learner: AdaptivePlayQLearner) -> dict[str, np.ndarray]:
    """Everything a learner knows, as arrays (``states`` orders the per-state rows)."""
    states = np.fromiter(learner.records.keys(), dtype=np.int64, count=len(learner.records))
    records = [learner.records[int(s)] for s in states]
    shape = (len(states), *learner._initial_rows.shape[1:])
    memory = learner.config.memory
    q = np.empty(shape)
    updates = np.empty(shape, dtype=np.int64)
    history = np.full((len(states), memory), -1, dtype=np.int64)
    pr = np.empty((len(states), shape[1]))
    transitions = []
    for i, record in enumerate(records):
        q[i] = record.q
        updates[i] = record.updates
        window = list(record.history.window)
        history[i, :len(window)] = window
        pr[i] = record.new_successor_probability
        for own, successors in enumerate(record.transitions):
            for nxt, others in successors.items():
                for other in sorted(others):
                    transitions.append((i, own, nxt, other))
    solved = np.array(sorted(getattr(learner, "solved", ())), dtype=np.int64)
    meta = {
        "format_version": FORMAT_VERSION,
        "config": asdict(learner.config),
        "rng": learner.rng.bit_generator.state,
        "iterations": learner.stats.iterations,
        "trials": learner.stats.trials,
    }
    return {
        "states": states, "q": q, "updates": updates, "history": history,
        "new_successor_probability": pr,
        "transitions": np.array(transitions, dtype=np.int64).reshape(-1, 4),
        "solved": solved, "relaxation_q": learner.relaxation_q,
        "meta": np.frombuffer(json.dumps(meta, default=int).encode(), dtype=np.uint8),
    }


def save_learner(learner: AdaptivePlayQLearner, path: str | Path) -> Path:
    """Write the learner's tables to ``path`` (``.npz``) atomically."""
    return atomic_write_npz(path, learner_arrays(learner))


def read_meta(arrays: Any) -> dict:
    return json.loads(bytes(arrays["meta"]).decode())


def restore_learner(learner: AdaptivePlayQLearner, path: str | Path) -> None:
    """Load tables saved by :func:`save_learner` into a learner built with the same config.

    Transition sets are rebuilt in saved (sorted) order; the run continues bit for bit only
    where iteration order of those sets does not matter (it does not for labeling, which
    only asks whether some action passes the threshold).
    """
    with np.load(path, allow_pickle=False) as arrays:
        meta = read_meta(arrays)
        if meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{path}: unsupported table format {meta.get('format_version')!r}")
        saved = LearnerConfig(**meta["config"])
        if saved != learner.config:
            raise ValueError(f"{path}: saved for {saved}, not for {learner.config}")
        learner.records.clear()
        memory = learner.config.memory
        states = arrays["states"]
        for i, state in enumerate(states.tolist()):
            record = StateRecord(arrays["q"][i], memory)
            record.updates[...] = arrays["updates"][i]
            record.total_updates = int(record.updates.sum())
            for other in arrays["history"][i].tolist():
                if other >= 0:
                    record.history.record(other)
            record.new_successor_probability[...] = arrays["new_successor_probability"][i]
            learner.records[state] = record
        for i, own, nxt, other in arrays["transitions"].tolist():
            learner.records[int(states[i])].transitions[own].setdefault(nxt, set()).add(other)
        if isinstance(learner, LabeledAdaptivePlayQLearner):
            learner.solved = set(arrays["solved"].tolist())
        learner.rng.bit_generator.state = meta["rng"]
        learner.stats.iterations = meta["iterations"]
        learner.stats.trials = meta["trials"]


def atomic_write_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            np.savez(handle, **arrays)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_directory(path.parent)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_directory(path.parent)
    return path


def _fsync_directory(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
