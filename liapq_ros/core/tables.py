"""
Saving and restoring a learner's tables: plain numpy arrays in an ``.npz`` file.

No pickle: every field is a numeric array, and the generator state and the configuration
are stored as JSON text in a uint8 array. Files are written atomically (a temporary file
in the same directory, fsync, ``os.replace``), so a reader sees the old or the new file,
never a partial one. A file that cannot be written (disk full, read-only file system)
raises :class:`~liapq_ros.core.errors.OutputWriteError` after its temporary file is
removed; the old file stays as it was. New files get the mode an ordinary ``open()``
gives them (``0o666`` less the umask), so others can read results.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from dataclasses import asdict
from pathlib import Path
from typing import Any, BinaryIO, Callable

import numpy as np

from .errors import OutputWriteError
from .game import NUM_ACTIONS
from .learner import AdaptivePlayQLearner, LabeledAdaptivePlayQLearner, LearnerConfig
from .schema import EARLIER_VALUES

#: 2: transition counts and reward sums (the empirical model), solved_at.
FORMAT_VERSION = 2


def learner_arrays(learner: AdaptivePlayQLearner, extra_meta: dict | None = None) -> dict[str, np.ndarray]:
    """Everything a learner knows, as arrays (``states`` orders the per-state rows)."""
    states = np.fromiter(learner.records.keys(), dtype=np.int64, count=len(learner.records))
    records = [learner.records[int(s)] for s in states]
    shape = (len(states), *learner._initial_rows.shape[1:])
    memory = learner.config.memory
    q = np.empty(shape)
    updates = np.empty(shape, dtype=np.int64)
    history = np.full((len(states), memory), -1, dtype=np.int64)
    pr_shape = records[0].new_successor_probability.shape if records else (NUM_ACTIONS,)   # team: (robots, 4)
    pr = np.empty((len(states), *pr_shape))
    reward_sums = np.empty(shape)
    transitions = []
    for i, record in enumerate(records):
        q[i] = record.q
        updates[i] = record.updates
        window = list(record.history.window)
        history[i, :len(window)] = window
        pr[i] = record.new_successor_probability
        reward_sums[i] = record.reward_sums
        for own, successors in enumerate(record.transitions):
            for nxt, others in successors.items():
                for other in sorted(others):
                    transitions.append((i, own, nxt, other, others[other]))
    solved_states = sorted(getattr(learner, "solved", ()))
    solved = np.array(solved_states, dtype=np.int64)
    solved_at_map = getattr(learner, "solved_at", {})
    solved_at = np.array([solved_at_map.get(s, 0) for s in solved_states], dtype=np.int64)
    meta = {
        "format_version": FORMAT_VERSION,
        "config": asdict(learner.config),
        "game": game_description(learner.game),
        "rng": learner.rng.bit_generator.state,
        "iterations": learner.stats.iterations,
        "trials": learner.stats.trials,
    }
    if extra_meta:
        meta["node"] = dict(extra_meta)
    arrays = {
        "states": states, "q": q, "updates": updates, "history": history,
        "new_successor_probability": pr,
        "transitions": np.array(transitions, dtype=np.int64).reshape(-1, 5),
        "reward_sums": reward_sums, "solved": solved, "solved_at": solved_at, "relaxation_q": learner.relaxation_q,
    }
    if records and records[0].reward_moments is not None:     # coordination team, LIAPQ with confidence > 0
        arrays["reward_mean"] = np.array([record.reward_moments[0] for record in records]).reshape(shape)
        arrays["reward_m2"] = np.array([record.reward_moments[1] for record in records]).reshape(shape)
    meta["sha256"] = arrays_digest(arrays)
    arrays["meta"] = np.frombuffer(json.dumps(meta, default=int).encode(), dtype=np.uint8)
    return arrays


def game_description(game) -> dict:
    """Describe the game a table file was learned on (JSON-able), checked by :func:`load_learner`."""
    return {"width": game.width, "height": game.height, "starts": [list(c) for c in game.starts],
            "goals": [list(c) for c in game.goals], "obstacles": sorted(list(c) for c in game.obstacles),
            "success_probability": game.success_probability, "step_reward": game.step_reward,
            "collision_reward": game.collision_reward, "discount": game.discount}


def arrays_digest(arrays: dict[str, np.ndarray]) -> str:
    """
    SHA-256 over every array's name, dtype, shape and bytes (``meta`` excluded).

    Stored in the meta so that a reader can tell a complete file of one state from any
    other content: :func:`verify_arrays` recomputes it.
    """
    digest = hashlib.sha256()
    for name in sorted(arrays):
        if name == "meta":
            continue
        array = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}|{array.dtype.str}|{array.shape}|".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def save_learner(learner: AdaptivePlayQLearner, path: str | Path, extra_meta: dict | None = None) -> Path:
    """
    Write the learner's tables to ``path`` (``.npz``) atomically.

    ``extra_meta`` (JSON-able) is stored under ``meta["node"]`` (the learner node keeps
    its checkpoint bookkeeping there: game parameters, trial number, instance).
    """
    return atomic_write_npz(path, learner_arrays(learner, extra_meta))


def read_meta(arrays: Any) -> dict:
    return json.loads(bytes(arrays["meta"]).decode())


def load_checkpoint(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """
    Every array of a saved learner and its meta, checked: no pickle, complete, one state.

    Raises ``ValueError`` (naming the file) when the file is not a learner table file of
    this format or its content does not match the digest it carries.
    """
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise ValueError(f"{path}: not a readable table file ({exc})") from None
    if "meta" not in arrays:
        raise ValueError(f"{path}: has no meta entry")
    try:
        meta = read_meta(arrays)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: meta is not JSON ({exc})") from None
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: unsupported table format {meta.get('format_version')!r} (this version "
                         f"reads format {FORMAT_VERSION}; tables of format 1 lack the transition counts)")
    missing = [name for name in _ARRAY_NAMES if name not in arrays]
    if missing:
        raise ValueError(f"{path}: missing {', '.join(missing)}")
    expected = meta.get("sha256")
    if expected is not None and arrays_digest(arrays) != expected:
        raise ValueError(f"{path}: content does not match its digest (corrupt)")
    return arrays, meta


def saved_config(meta: dict) -> LearnerConfig:
    """
    Return the :class:`LearnerConfig` a table file was saved with (``TypeError`` if it does not fit).

    Files from before a parameter existed were learned with its value then
    (``schema.EARLIER_VALUES``: the paper's adaptive play, no confidence widths).
    """
    config = {**EARLIER_VALUES, **meta["config"]}
    return LearnerConfig(**config)


_ARRAY_NAMES = ("states", "q", "updates", "history", "new_successor_probability", "transitions", "reward_sums",
                "solved", "solved_at", "relaxation_q")


def restore_learner(learner: AdaptivePlayQLearner, path: str | Path) -> dict:
    """
    Load tables saved by :func:`save_learner` into a learner built with the same config.

    Returns the file's meta. Raises ``ValueError`` naming the file when it cannot be used.

    Transition sets are rebuilt in saved (sorted) order; the run continues bit for bit only
    where iteration order of those sets does not matter (it does not for labeling, which
    only asks whether some action passes the threshold).
    """
    arrays, meta = load_checkpoint(path)
    try:
        saved = saved_config(meta)
    except TypeError as exc:
        raise ValueError(f"{path}: the saved configuration does not fit this version ({exc})") from None
    if saved != learner.config:
        here = learner.config
        differ = ", ".join(f"{name} {getattr(saved, name)!r} (here {getattr(here, name)!r})"
                           for name in saved.__dataclass_fields__ if getattr(saved, name) != getattr(here, name))
        raise ValueError(f"{path}: saved with other learner parameters: {differ}")
    expected_rows = learner._initial_rows.shape[1:]
    if (arrays["relaxation_q"].shape != learner.relaxation_q.shape or arrays["q"].shape[1:] != expected_rows
            or arrays["history"].shape[1:] != (learner.config.memory,)):
        raise ValueError(f"{path}: the tables are for another game (shapes {arrays['q'].shape[1:]}, "
                         f"{arrays['relaxation_q'].shape}; this learner has {expected_rows}, "
                         f"{learner.relaxation_q.shape})")
    learner.records.clear()
    states = arrays["states"]
    for i, state in enumerate(states.tolist()):
        record = learner.empty_record(arrays["q"][i])
        record.updates[...] = arrays["updates"][i]
        record.total_updates = int(record.updates.sum())
        for other in arrays["history"][i].tolist():
            if other >= 0:
                record.history.record(other)
        record.new_successor_probability[...] = arrays["new_successor_probability"][i]
        record.reward_sums[...] = arrays["reward_sums"][i]
        if record.reward_moments is not None:
            if "reward_m2" not in arrays:
                raise ValueError(f"{path}: has no reward moments (reward_mean, reward_m2), which confidence > 0 "
                                 "needs (a file of a version before 2026-12-24's widths, or learned with "
                                 "confidence 0)")
            record.reward_moments[0][...] = arrays["reward_mean"][i]
            record.reward_moments[1][...] = arrays["reward_m2"][i]
        learner.records[state] = record
    for i, own, nxt, other, count in arrays["transitions"].tolist():
        learner.records[int(states[i])].transitions[own].setdefault(nxt, {})[other] = count
    learner._restored()
    if isinstance(learner, LabeledAdaptivePlayQLearner):
        learner.solved = set(arrays["solved"].tolist())
        learner.solved_at = dict(zip(arrays["solved"].tolist(), arrays["solved_at"].tolist()))
    learner.rng.bit_generator.state = meta["rng"]
    learner.stats.iterations = meta["iterations"]
    learner.stats.trials = meta["trials"]
    if isinstance(learner, LabeledAdaptivePlayQLearner):
        learner.invalidate_reachable()     # the records and labels were replaced
    return meta


def load_learner(game, path: str | Path) -> AdaptivePlayQLearner:
    """
    Rebuild a learner from a table file alone: its saved configuration, then its tables.

    For deployment (``liapq play``, a learner node in mode ``play``): the file says how the
    robot learned, ``game`` must be the game it learned (else ``ValueError`` naming the file).
    """
    from .learner import make_learner

    _, meta = load_checkpoint(path)
    saved_game = meta.get("game")
    if saved_game != game_description(game):
        raise ValueError(f"{path}: learned on another game ({saved_game}), not on this one "
                         f"({game_description(game)})")
    try:
        config = saved_config(meta)
        learner = make_learner(game, config)
    except (TypeError, ValueError) as exc:      # ParameterError is a ValueError
        raise ValueError(f"{path}: the saved configuration does not fit this game ({exc})") from None
    restore_learner(learner, path)
    return learner


class AtomicFile:
    """
    A file that replaces ``path`` all at once, when it is committed.

    The data goes to a temporary file ``.<name>.<random>.tmp`` in the same directory;
    :meth:`commit` fsyncs it, moves it over ``path`` (``os.replace``) and fsyncs the directory:
    a reader, also after a crash at any moment, finds the old file or the new one, never
    a part of it. :meth:`discard` (or leaving a ``with`` block by an exception) removes
    the temporary file and leaves ``path`` as it was. The file may stay open for a long
    time (the coordinator streams ``trials.csv`` through one).

    The new file's mode is ``0o666`` less the process umask, as for a file made by
    ``open()`` (``mkstemp`` alone would make it ``0o600``, unreadable to other users).
    Every failure of the file system (creating, writing through :meth:`write`, committing)
    raises :class:`OutputWriteError` naming ``path``, with the temporary file removed.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.temporary = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, self.temporary = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp",
                                                  dir=self.path.parent)
        except OSError as exc:
            raise OutputWriteError(self.path, exc) from None
        try:
            os.fchmod(fd, 0o666 & ~current_umask())
        except OSError:
            pass    # a file system without modes (vfat): its own defaults
        self.handle: BinaryIO = os.fdopen(fd, "wb")

    def write(self, data: bytes) -> None:
        """Append ``data``; a failure discards the file and raises :class:`OutputWriteError`."""
        try:
            self.handle.write(data)
        except OSError as exc:
            self.discard()
            raise OutputWriteError(self.path, exc) from None

    def commit(self) -> Path:
        try:
            self.handle.flush()
            os.fsync(self.handle.fileno())
            self.handle.close()
            os.replace(self.temporary, self.path)
        except OSError as exc:
            self.discard()
            raise OutputWriteError(self.path, exc) from None
        except BaseException:
            self.discard()
            raise
        _fsync_directory(self.path.parent)
        return self.path

    def discard(self) -> None:
        """Remove the temporary file (``path`` keeps what it had); never raises."""
        if not self.handle.closed:
            try:
                self.handle.close()     # flushes: fails again on a full disk, and closes anyway
            except OSError:
                pass
        try:
            os.unlink(self.temporary)
        except FileNotFoundError:
            pass
        except OSError:
            pass    # nothing more can be done; remove_stale_temporaries() finds it later

    def __enter__(self) -> "AtomicFile":
        return self

    def __exit__(self, exc_type, exc, _tb) -> None:
        if exc_type is None:
            self.commit()
            return
        self.discard()
        if isinstance(exc, OSError) and not isinstance(exc, OutputWriteError):
            raise OutputWriteError(self.path, exc) from None


def current_umask() -> int:
    """Return the process umask, read without changing it (``/proc``), else by setting it back at once."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(path: str | Path, write: Callable[[BinaryIO], None]) -> Path:
    """
    Replace ``path`` atomically with what ``write`` writes to a binary file handle.

    See :class:`AtomicFile`; a failed ``write`` leaves ``path`` as it was and removes the
    temporary file; a failure of the file system raises :class:`OutputWriteError`.
    """
    with AtomicFile(path) as target:
        write(target.handle)
    return target.path


def atomic_write_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    """Save ``arrays`` as an uncompressed ``.npz`` at ``path`` with :func:`atomic_write`."""
    return atomic_write(path, lambda handle: np.savez(handle, **arrays))


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` with :func:`atomic_write`."""
    return atomic_write(path, lambda handle: handle.write(text.encode("utf-8")))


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


def remove_stale_temporaries(path: str | Path) -> list[Path]:
    """
    Delete the temporary files an interrupted :class:`AtomicFile` of ``path`` left.

    A process killed while writing leaves ``.<name>.<random>.tmp`` beside ``path``; the
    file itself is intact (the old or the new state). Call only while no other process
    writes ``path``.
    """
    path = Path(path)
    removed = []
    if path.parent.is_dir():
        for candidate in path.parent.glob(f".{path.name}.*.tmp"):
            try:
                candidate.unlink()
                removed.append(candidate)
            except OSError:
                pass
    return removed
