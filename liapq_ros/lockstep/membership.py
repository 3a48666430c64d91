"""
Who takes part in a run: the run id, the processes the coordinator took, the coordinator's presence.

A run is its coordinator's: the coordinator draws a random run id and publishes it with the
game (``/coordinator/game_parameters``); its trial commands and its halt carry it, and every
trial command names the processes it takes for that trial: the world's instance and each
robot's learner instance (:class:`TrialCommand`). The world and the learners name themselves
in what they send (their instance), so every node can tell a message of its run from one of
another run, or of a process of its run that the coordinator did not take (a second world,
a duplicate learner). Those are dropped as *foreign*, counted, and said once per intruder
(docs/reliability.md, "Foreign nodes"); nothing they send reaches the learning.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from ..core.protocol import TrialKind
from .checks import MalformedMessage
from .drops import Drops

#: The coordinator takes a new world or learner process for one it knows only when the known
#: one has gone: its liveliness was lost, or it has not heartbeat for this long.
REPLACE_SILENT_AFTER_S = 3.0
#: A learner the coordinator has not taken this long after its hello, while it commands
#: another learner for the same robot, gives way (exit 2).
NOT_TAKEN_AFTER_S = 10.0
#: A world or learner waits this long by default for a coordinator that went missing
#: (``coordinator_timeout``), then saves what it has and exits with EXIT_COORDINATOR_LOST.
COORDINATOR_TIMEOUT_S = 30.0


@dataclass(frozen=True)
class TrialCommand:
    """``/coordinator/trial_start``: trial ``trial`` of ``kind`` from ``start_state``, for the processes named."""

    trial: int
    start_state: int
    kind: TrialKind = TrialKind.LEARN
    run: int = 0                        # the coordinator's run id
    world: int = 0                      # the world process taken for the trial (its instance)
    learners: tuple[int, ...] = ()      # robot j's learner process taken for the trial


def run_of(parameters: dict[str, Any]) -> int:
    """Return the run id of the coordinator's game parameters (:class:`MalformedMessage` if it has none)."""
    run = parameters.get("run")
    if not isinstance(run, int) or isinstance(run, bool) or run <= 0:
        raise MalformedMessage(f"game parameters carry no run id (run={run!r})")
    return run


def parse_halt(text: str) -> tuple[str, int]:
    """Return (reason, run) of a ``/coordinator/halt`` message (:class:`MalformedMessage` if it is not one)."""
    try:
        halt = json.loads(text)
    except ValueError:
        raise MalformedMessage("halt is not JSON") from None
    if not isinstance(halt, dict) or not isinstance(halt.get("reason"), str):
        raise MalformedMessage("halt has no reason")
    run = halt.get("run")
    if not isinstance(run, int) or isinstance(run, bool) or run <= 0:
        raise MalformedMessage("halt carries no run id")
    return halt["reason"], run


def halt_text(reason: str, run: int) -> str:
    """Return the ``/coordinator/halt`` message of ``reason`` in run ``run``."""
    return json.dumps({"reason": reason, "run": run})


def drop_foreign(drops: Drops, log, who: str, what: str, run: int | None) -> None:
    """Count a message of a process that is not part of the run; say it once per intruder."""
    if drops.drop_foreign(who):
        ours = f"run {run}" if run else "this node's run"
        log("warning", f"ignoring {what} of {who}: not part of {ours} (counted as dropped_foreign)")


class RunMembership:
    """
    The run a world or learner belongs to: that of the coordinator whose game it accepted.

    Until the node takes part in a trial (``joined``) it follows the coordinator it heard
    last, so that a coordinator restarted before trial 1 is followed; once it has joined, it
    belongs to that run, and another run's coordinator is foreign. ``ours(run)`` tells
    whether a coordinator's message is of this node's run: None while no run is known yet
    (the message is kept until the game parameters come), False for another run (dropped
    as foreign and said once).
    """

    def __init__(self, drops: Drops, log):
        self.drops = drops
        self.log = log
        self.run: int | None = None
        self.joined = False

    def follow(self, run: int) -> str:
        """Say what a coordinator's game parameters of ``run`` are: ``same``, ``new`` (to check) or ``foreign``."""
        if run == self.run:
            return "same"
        if self.joined:
            drop_foreign(self.drops, self.log, f"the coordinator of run {run}", "game parameters", self.run)
            return "foreign"
        return "new"

    def bind(self, run: int) -> None:
        """Belong to ``run`` (its game was accepted)."""
        if self.run is not None and run != self.run:
            self.log("info", f"following the coordinator of run {run} (it came after run {self.run}'s)")
        self.run = run

    def ours(self, run: int, what: str) -> bool | None:
        """Tell whether a coordinator's ``what`` of ``run`` is of this run (None: no run known yet)."""
        if self.run is None:
            return None
        if run != self.run:
            drop_foreign(self.drops, self.log, f"the coordinator of run {run}", what, self.run)
            return False
        return True


class CoordinatorWatch:
    """
    The coordinator as a world or learner sees it: alive (QoS liveliness of its heartbeat) or missing.

    ``on_presence`` logs when it goes missing and comes back; ``expired(now)`` is true once
    it has been missing for ``timeout_s`` (0: never), and the node then saves what it has
    and exits with ``EXIT_COORDINATOR_LOST``.
    """

    def __init__(self, timeout_s: float, log):
        self.timeout_s = timeout_s
        self.log = log
        self.seen = False
        self.missing_since: float | None = None

    def on_presence(self, present: bool, now: float, halted: bool = False) -> None:
        """Follow the coordinator's liveliness (``halted``: the run is over, its leaving is expected)."""
        if present:
            if self.missing_since is not None:
                self.log("info", f"the coordinator is back after {now - self.missing_since:.1f} s")
            self.seen, self.missing_since = True, None
            return
        if not self.seen or self.missing_since is not None:
            return
        self.missing_since = now
        if not halted:
            wait = f"waiting {self.timeout_s:g} s for it" if self.timeout_s else "waiting for it"
            self.log("warning", f"the coordinator is missing (liveliness lost); {wait} (coordinator_timeout)")

    def expired(self, now: float) -> bool:
        """Tell whether the coordinator has been missing for ``timeout_s``."""
        return bool(self.timeout_s) and self.missing_since is not None and now - self.missing_since >= self.timeout_s


#: A process heard within this long is alive (heartbeats come every 0.5 s).
ALIVE_WITHIN_S = 1.0
#: A process not heard for this long is forgotten.
FORGET_AFTER_S = 30.0


class Roster:
    """
    The processes the coordinator takes for its run: the world and one learner per robot.

    Peers are named ``world`` and ``robot_<j>``. ``heard`` notes a heartbeat of this run
    (another run's is foreign); ``take`` makes a process the one that takes part; a new
    process replaces a taken one only once that one has gone (``may_take``: its liveliness
    was lost since it was taken, or it has not heartbeat for :data:`REPLACE_SILENT_AFTER_S`),
    so a second process of the same kind (a stray world, a duplicate learner) is never
    taken while the first one lives. :meth:`command` names the taken processes in a trial
    command.
    """

    def __init__(self, num_robots: int, run: int, drops: Drops, log):
        self.num_robots = num_robots
        self.run = run
        self.drops = drops
        self.log = log
        self.taken: dict[str, int] = {}                 # peer -> the process taking part
        self.beats: dict[str, dict[int, float]] = {}    # peer -> instance -> last heard (this run)
        self.lost: set[str] = set()                     # peers whose liveliness was lost since taken
        self._told: set[tuple[str, int]] = set()

    def heard(self, peer: str, instance: int, run: int, now: float) -> bool:
        """Note a heartbeat of ``peer`` process ``instance`` in run ``run``; False if not of this run."""
        if run != self.run:
            if run:         # 0: a process that has not accepted a coordinator's game yet
                drop_foreign(self.drops, self.log, f"{peer} instance {instance} of run {run}", "heartbeats",
                             self.run)
            return False
        beats = self.beats.setdefault(peer, {})
        beats[instance] = now
        if instance == self.taken.get(peer):
            self.lost.discard(peer)         # the taken process is back (it had stalled)
        for old in [i for i, last in beats.items() if now - last > FORGET_AFTER_S]:
            del beats[old]
        return True

    def heartbeats(self, peer: str, instance: int) -> bool:
        """Tell whether process ``instance`` of ``peer`` heartbeats in this run."""
        return instance in self.beats.get(peer, {})

    def may_take(self, peer: str, instance: int, now: float) -> bool:
        """Tell whether ``instance`` may take ``peer``'s place: none taken yet, or the taken one has gone."""
        known = self.taken.get(peer)
        if known is None or known == instance or peer in self.lost:
            return True
        last = self.beats.get(peer, {}).get(known)
        return last is None or now - last > REPLACE_SILENT_AFTER_S

    def take(self, peer: str, instance: int) -> int | None:
        """Take ``instance`` for ``peer``; return the process it replaces (None: the first)."""
        known = self.taken.get(peer)
        self.taken[peer] = instance
        self.lost.discard(peer)
        return known

    def not_taken(self, peer: str, instance: int) -> None:
        """Count a second process of ``peer`` while the taken one lives; say it once."""
        if (peer, instance) not in self._told:
            self._told.add((peer, instance))
            self.log("warning", f"a second {peer} process (instance {instance}) heartbeats in run {self.run}; "
                                f"ignored while instance {self.taken.get(peer)} takes part")
        self.drops.drop_foreign(f"{peer} instance {instance}")

    def on_lost(self, peers) -> None:
        """Note the peers whose liveliness was lost (their taken process may be replaced)."""
        self.lost.update(peer for peer in peers if peer in self.taken)

    def learner(self, robot: int) -> int | None:
        """Return robot ``robot``'s learner process taking part (None: none yet)."""
        return self.taken.get(f"robot_{robot}")

    @property
    def world(self) -> int | None:
        """Return the world process taking part (None: none yet)."""
        return self.taken.get("world")

    def command(self, trial: int, start_state: int, kind: TrialKind = TrialKind.LEARN) -> TrialCommand:
        """Return the command of ``trial``, naming the processes taken for it."""
        return TrialCommand(trial, start_state, TrialKind(kind), self.run, self.world or 0,
                            tuple(self.learner(j) or 0 for j in range(self.num_robots)))
