"""A learner node's tables on disk: mode play's load, ``resume``'s restore, the checkpoints."""

from __future__ import annotations

import json
import os
import re
import signal
import time
from pathlib import Path

from ..core.errors import OutputWriteError, ParameterError
from ..core.learner import LabeledAdaptivePlayQLearner
from ..core.parameters import game_signature
from ..core.schema import EARLIER_VALUES, GAME_PARAMETERS, SPECS
from ..core.results import check_output_dir, learner_table_path
from ..core.tables import load_learner, remove_stale_temporaries, restore_learner, save_learner


class LearnerTables:
    """
    Robot ``robot``'s ``robot_<j>_tables.npz`` in ``output_dir`` (``path`` None: no output_dir).

    At start the directory is checked (:class:`ParameterError` of ``output_dir`` when it
    cannot be written, exit 2) and temporaries a killed writer left are removed. A save is
    atomic (a temporary file, fsync, rename): one that fails (a full disk) raises
    :class:`OutputWriteError` with the temporary removed and the previous checkpoint intact.

    The periodic checkpoints are written in the background (:meth:`checkpoint`): a forked
    copy of the process holds the tables as they were and writes them, while the node goes
    on with the lock step. Taking the tables apart into arrays and writing them costs a
    learner with a few thousand known states a second or more, every
    ``checkpoint_interval`` trials, and the whole graph waited for it. A failed background
    write raises its :class:`OutputWriteError` at the next :meth:`poll`, :meth:`save` or
    :meth:`wait`; :meth:`save` (the final tables, a stop) first waits for it, so that no
    older snapshot replaces a newer file.

    A child forked from a process with DDS threads could, in principle, hang on a lock one
    of them held at the fork. One that is still writing after :attr:`checkpoint_timeout`
    seconds is killed (its temporary removed, the file on disk unchanged) and said once;
    :meth:`wait` then returns False, so that the caller writes the tables itself.
    """

    #: Seconds a background checkpoint may take before it is taken for hung and killed.
    checkpoint_timeout = 300.0

    def __init__(self, values: dict, robot: int, instance: int, logger):
        self.values = values
        self.robot = robot
        self.instance = instance
        self.logger = logger
        self.saves = 0
        self._child: tuple[int, int, float] | None = None   # a background checkpoint: (pid, pipe, start)
        output_dir = values["output_dir"]
        self.path = learner_table_path(output_dir, robot) if output_dir and values["mode"] != "play" else None
        if self.path is not None:
            try:
                check_output_dir(output_dir)
            except OutputWriteError as exc:
                raise ParameterError("output_dir", f"the learner cannot write its tables there: {exc}") from None
            remove_stale_temporaries(self.path)

    def load_for_play(self, game):
        """Mode play: the learner saved in ``tables_dir`` (else ``output_dir``), or refuse (exit 2)."""
        directory = self.values["tables_dir"] or self.values["output_dir"]
        if not directory:
            raise ParameterError("tables_dir", "mode play needs the trained tables: set tables_dir (or output_dir) "
                                               "to the directory with robot_<index>_tables.npz")
        path = learner_table_path(directory, self.robot)
        if not Path(path).is_file():
            raise ParameterError("tables_dir", f"{path} does not exist (mode play loads the tables a training run "
                                               "saved there)")
        try:
            learner = load_learner(game, path)
        except ValueError as exc:
            raise ParameterError("tables_dir", str(exc)) from None
        if learner.robot != self.robot:
            raise ParameterError("tables_dir", f"{path} holds robot {learner.robot}'s tables, not robot {self.robot}'s")
        self.logger.info(f"mode play: tables of {learner.stats.trials} trials loaded from {path}")
        return learner

    def resume(self, learner) -> dict | None:
        """Restore ``learner`` from the checkpoint (``resume: true``); return its meta (None: no checkpoint)."""
        path = self.path
        if path is None:
            return None
        if not Path(path).is_file():
            self.logger.info(f"resume: no checkpoint at {path}, starting from scratch")
            return None
        try:
            meta = restore_learner(learner, path)
        except ValueError as exc:
            raise ParameterError("resume", f"checkpoint {exc}") from None
        saved_game = meta.get("node", {}).get("game")
        if saved_game is not None:
            # a game parameter added since the file was written had its value of then
            saved_game = {**{name: EARLIER_VALUES.get(name, SPECS[name].default) for name in GAME_PARAMETERS},
                          **saved_game}
        here = json.loads(json.dumps(game_signature(self.values)))
        if saved_game is not None and saved_game != here:
            differ = ", ".join(f"{name} {saved_game.get(name)!r} (here {here[name]!r})" for name in here
                               if saved_game.get(name) != here[name])
            raise ParameterError("resume", f"checkpoint {path} was saved for another game: {differ}")
        self.logger.info(f"resumed from {path}: {learner.stats.trials} trials, {learner.stats.iterations} "
                         f"iterations, {learner.num_solved} solved states")
        # The other learners went on while this one was down: its labels are out of date.
        if isinstance(learner, LabeledAdaptivePlayQLearner) and learner.num_solved:
            learner.forget_labels()
            self.logger.info("solved labels dropped: the other robots learned on meanwhile")
        return meta

    def save(self, learner, trial: int, halted: bool) -> bool:
        """Checkpoint ``learner`` now (``halted``: the tables learning ended with); False without output_dir."""
        if self.path is None:
            return False
        self.wait()                                 # a background checkpoint first (it is older)
        self._write(learner, trial, halted)         # OutputWriteError: the old checkpoint stays
        self.saves += 1
        return True

    def _write(self, learner, trial: int, halted: bool) -> None:
        meta = {"game": game_signature(self.values), "robot": self.robot, "instance": self.instance,
                "trial": trial, "halted": halted}
        save_learner(learner, self.path, meta)

    def checkpoint(self, learner, trial: int) -> bool:
        """
        Checkpoint ``learner`` in the background; False without output_dir or while the last one is written.

        The forked child writes the file and leaves at once (``os._exit``: no ROS, no clean-up
        of the parent's), and dies with the node: a checkpoint of a killed node's tables must
        not replace one its successor writes.
        """
        if self.path is None or (self._child is not None and not self._reap(block=False)):
            return False
        read_end, write_end = os.pipe()
        pid = os.fork()
        if pid == 0:                                            # the child
            code = 0
            try:
                os.close(read_end)
                for sig in (signal.SIGINT, signal.SIGTERM):     # the node's stop is not the checkpoint's
                    signal.signal(sig, signal.SIG_IGN)
                _die_with_parent()
                self._write(learner, trial, False)
            except OutputWriteError as exc:
                os.write(write_end, json.dumps([str(exc.path), exc.errno, exc.strerror]).encode())
                code = 1
            except BaseException as exc:  # noqa: BLE001 - said by the parent, then the child leaves
                os.write(write_end, json.dumps([str(self.path), None, repr(exc)]).encode())
                code = 1
            os._exit(code)
        os.close(write_end)
        self._child = (pid, read_end, time.monotonic())
        self.saves += 1
        return True

    def poll(self) -> None:
        """Raise the :class:`OutputWriteError` of a background checkpoint that failed (once it is over)."""
        if self._child is not None:
            self._reap(block=False)

    def wait(self) -> bool:
        """
        Wait for a background checkpoint; raise its :class:`OutputWriteError` if it failed.

        False: it hung and was killed (:attr:`checkpoint_timeout`), so the file on disk is
        older than the tables it was given; True otherwise (also when there was none).
        """
        if self._child is not None:
            return self._reap(block=True)
        return True

    def _reap(self, block: bool) -> bool:
        """
        Tell whether the background checkpoint is over (raising its failure); False while it writes.

        ``block``: wait until it is over or until :attr:`checkpoint_timeout`; then it is killed
        and False returned. Without ``block``, one past the timeout is killed too (and True
        returned: the way is free for the next checkpoint).
        """
        pid, read_end, started = self._child
        deadline = started + self.checkpoint_timeout
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done != 0:
                break
            if time.monotonic() >= deadline:
                self._kill_hung_child(pid, read_end)
                return not block
            if not block:
                return False
            time.sleep(min(0.05, max(0.0, deadline - time.monotonic())))
        self._child = None
        with os.fdopen(read_end, "rb") as pipe:
            said = pipe.read()
        if os.waitstatus_to_exitcode(status) != 0:
            path, code, text = json.loads(said) if said else (str(self.path), None, f"status {status}")
            raise OutputWriteError(path, OSError(code, text) if code is not None else OSError(text))
        return True

    def _kill_hung_child(self, pid: int, read_end: int) -> None:
        self._child = None
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        os.close(read_end)
        removed = remove_stale_temporaries(self.path)
        self.logger.warning(f"a background checkpoint of {self.path} was still writing after "
                            f"{self.checkpoint_timeout:g} s: killed ({len(removed)} temporary file(s) removed, "
                            "the file on disk unchanged); the tables are written again")


def _die_with_parent() -> None:
    """Ask Linux to kill this process when its parent dies (``PR_SET_PDEATHSIG``); elsewhere nothing."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)                   # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


def check_namespace(robot_index: int, namespace: str) -> None:
    """Refuse a robot_index that contradicts the namespace ``robot_<k>`` (a learner there controls k)."""
    match = re.fullmatch(r"/?robot_(\d+)/?", namespace)
    if robot_index >= 0 and match is not None and int(match.group(1)) != robot_index:
        raise ParameterError("robot_index", f"is {robot_index} but the learner runs in namespace {namespace}, "
                                            f"which is robot {match.group(1)}'s; each robot has one learner, "
                                            "in its own namespace robot_<index>")
