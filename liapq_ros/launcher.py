r"""
Minimal process-graph launcher (a stand-in for ``ros2 launch``).

Stdlib only, and nothing from ROS is imported: this module starts the node
executables (world, learners, coordinator) as separate OS processes, streams
their output with a ``[name] `` prefix, and tears the graph down cleanly.

Behaviour of :func:`run_graph`:

* every command is started with :class:`subprocess.Popen` in its **own
  session / process group** (so a terminal Ctrl-C reaches only the launcher,
  which then stops the children in order, and grandchildren are signalled with
  their parent); on Linux each child also gets ``PR_SET_PDEATHSIG=SIGKILL`` so
  it cannot outlive a launcher that is itself SIGKILLed;
* the environment is passed through **completely** (only
  ``PYTHONUNBUFFERED=1`` is added so Python children stream live).  Never
  scrub ``LD_LIBRARY_PATH`` while keeping ``_ROS_WHEELS_BOOTSTRAP_COMPLETE``:
  the ROS-wheels bootstrapper would then skip its re-exec and rclpy would fail
  to load its shared libraries;
* each stdout/stderr line of a child is written to the launcher's
  stdout/stderr as ``[name] line``;
* it returns when the child named ``wait_for`` exits, with that exit code;
  the others first get ``settle`` seconds (default 15) to exit by themselves
  (one exiting non-zero then turns a 0 into its code), then the rest are
  stopped (SIGINT, SIGTERM after a grace period, then SIGKILL);
* if any other child exits non-zero first, everything is stopped and that
  child's code is returned, with a message naming it;
* SIGINT/SIGTERM to the launcher stops every child (well within 5 s) and
  returns 130/143; a ``timeout`` returns 124;
* ``exits`` (a dict, if given) receives the exit status of every child that
  ended by itself (not stopped by the launcher), so a caller can say who ended
  the run and how;
* a *status line* (:class:`StatusLine`, e.g. a progress display on a
  terminal) stays below the children's lines: it is cleared before each line
  and drawn again after it.

Negative Popen return codes (killed by signal N) are reported as ``128 + N``,
the shell convention, so they survive ``sys.exit``.

Command line (handy for manual runs)::

    python -m liapq_ros.launcher --wait-for coordinator \\
        world='world --ros-args -p seed:=1' coordinator='coordinator'
"""

from __future__ import annotations

import argparse
import ctypes
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from typing import IO, Callable, Iterable, Mapping, Sequence

__all__ = [
    'EXIT_SIGINT', 'EXIT_SIGTERM', 'EXIT_START_FAILED', 'EXIT_TIMEOUT',
    'NodeProcess', 'StatusLine',
    'normalize_returncode', 'run_graph', 'stop_all',
]

EXIT_TIMEOUT = 124
EXIT_SIGINT = 128 + signal.SIGINT
EXIT_SIGTERM = 128 + signal.SIGTERM
EXIT_START_FAILED = 127

#: After the awaited node's exit, the others get this long to exit by themselves (then they are
#: stopped); a node ending at the halt takes well under a second, a loaded machine several. Longer
#: than a node's exit watchdog (``nodes/exit_watchdog.py``: 8 s after its shutdown hook, 10.5 s if
#: the hang holds the GIL; a world may reach its hook up to 5 s after the coordinator's exit), so a
#: node whose ROS clean-up hangs ends by itself, with its own status and every thread's stack in
#: the log, before it is killed here.
SETTLE_S = 18.0
SIGINT_GRACE_S = 2.0
SIGTERM_GRACE_S = 1.5
POLL_INTERVAL_S = 0.02
OUTPUT_JOIN_S = 1.0

_PR_SET_PDEATHSIG = 1
_output_lock = threading.Lock()


def _load_prctl():
    """
    Return libc's ``prctl`` (Linux only) or ``None``.

    The library is loaded in the parent so that the ``preexec_fn`` run in the
    forked child only makes one plain C call (no imports, no allocation).
    """
    if not sys.platform.startswith('linux'):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl
    except (OSError, AttributeError):  # pragma: no cover - exotic libc
        return None


_PRCTL = _load_prctl()


def _child_preexec() -> None:  # pragma: no cover - runs in the forked child
    """Ask the kernel to SIGKILL the child if the launcher dies."""
    if _PRCTL is not None:
        _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)


def normalize_returncode(rc: int) -> int:
    """Map a Popen return code to a process exit status (``-N`` -> 128+N)."""
    return 128 - rc if rc < 0 else rc


def _log(message: str, stream: IO[str] | None = None) -> None:
    """Write a ``[launcher]`` line to ``stream`` (default ``sys.stderr``)."""
    _write_line(stream if stream is not None else sys.stderr,
                f'[launcher] {message}\n')


class StatusLine:
    """
    One line at the bottom of a terminal (``stream``), redrawn in place, under the children's lines.

    :meth:`show` replaces its text; every line the launcher writes first clears it and
    then draws it again, so the children's output scrolls above it. :meth:`close` ends
    it with a newline. Only one status line is active at a time.
    """

    active: 'StatusLine | None' = None

    def __init__(self, stream: IO[str]) -> None:
        self.stream = stream
        self.text = ''

    def show(self, text: str) -> None:
        with _output_lock:
            StatusLine.active = self
            self.text = text
            self._draw()

    def _clear(self) -> None:
        if self.text:
            self.stream.write('\r\x1b[K')

    def _draw(self) -> None:
        try:
            self.stream.write('\r\x1b[K' + self.text)
            self.stream.flush()
        except (ValueError, OSError):
            pass

    def close(self) -> None:
        with _output_lock:
            if StatusLine.active is self:
                StatusLine.active = None
                if self.text:
                    try:
                        self.stream.write('\n')
                        self.stream.flush()
                    except (ValueError, OSError):
                        pass


def _write_line(stream: IO[str], line: str) -> None:
    """Write one whole line atomically with respect to the other pumps (below a status line)."""
    with _output_lock:
        status = StatusLine.active
        try:
            if status is not None:
                status._clear()
                status.stream.flush()
            stream.write(line)
            stream.flush()
            if status is not None:
                status._draw()
        except (ValueError, OSError):  # closed / broken pipe: drop output
            pass


class NodeProcess:
    """
    One child process of the graph, with prefixed output streaming.

    :param name: label used in the ``[name] `` output prefix and messages.
    :param argv: command and arguments (no shell).
    :param env: full environment for the child (``None``: inherit).
    :param cwd: working directory (``None``: inherit).
    :param stdout: text stream receiving the child's prefixed stdout lines
        (default: ``sys.stdout`` at start time).
    :param stderr: text stream receiving prefixed stderr lines (default:
        ``sys.stderr`` at start time).
    """

    def __init__(self, name: str, argv: Sequence[str],
                 env: Mapping[str, str] | None = None,
                 cwd: str | None = None,
                 stdout: IO[str] | None = None,
                 stderr: IO[str] | None = None) -> None:
        if not argv:
            raise ValueError(f'empty command for node {name!r}')
        self.name = name
        self.argv = list(argv)
        self.env = dict(env) if env is not None else None
        self.cwd = cwd
        self._out = stdout
        self._err = stderr
        self.popen: subprocess.Popen | None = None
        self._pumps: list[threading.Thread] = []

    # -- lifecycle ---------------------------------------------------------
    def start(self) -> None:
        """Start the child in a new session and begin streaming its output."""
        out = self._out if self._out is not None else sys.stdout
        err = self._err if self._err is not None else sys.stderr
        self.popen = subprocess.Popen(
            self.argv, env=self.env, cwd=self.cwd,
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, start_new_session=True,
            preexec_fn=_child_preexec if _PRCTL is not None else None,
            close_fds=True)
        for pipe, sink in ((self.popen.stdout, out),
                           (self.popen.stderr, err)):
            pump = threading.Thread(
                target=self._pump, args=(pipe, sink),
                name=f'launcher-pump-{self.name}', daemon=True)
            pump.start()
            self._pumps.append(pump)

    def _pump(self, pipe: IO[bytes], sink: IO[str]) -> None:
        """Copy ``pipe`` to ``sink`` line by line with the name prefix."""
        prefix = f'[{self.name}] '
        try:
            for raw in iter(pipe.readline, b''):
                text = raw.decode('utf-8', errors='replace').rstrip('\r\n')
                _write_line(sink, prefix + text + '\n')
        except (ValueError, OSError):  # pragma: no cover - pipe torn down
            pass
        finally:
            try:
                pipe.close()
            except OSError:  # pragma: no cover
                pass

    @property
    def pid(self) -> int | None:
        """Return the child's process id (also its process group's), once started."""
        return self.popen.pid if self.popen is not None else None

    @property
    def returncode(self) -> int | None:
        """Return the normalized exit status, or ``None`` while running / not started."""
        if self.popen is None or self.popen.returncode is None:
            return None
        return normalize_returncode(self.popen.returncode)

    def poll(self) -> int | None:
        """Reap the child if it exited; return :attr:`returncode`."""
        if self.popen is not None:
            self.popen.poll()
        return self.returncode

    def running(self) -> bool:
        """Whether the child was started and has not exited yet."""
        return self.popen is not None and self.poll() is None

    def signal_group(self, sig: int) -> None:
        """
        Send ``sig`` to the child's whole process group.

        Also used after the leader exited, to reach leftover grandchildren;
        a vanished group is ignored.
        """
        if self.popen is None:
            return
        try:
            os.killpg(self.popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def join_output(self, timeout: float = OUTPUT_JOIN_S) -> None:
        """Wait (bounded) until the child's output has been fully copied."""
        deadline = time.monotonic() + timeout
        for pump in self._pumps:
            pump.join(max(0.0, deadline - time.monotonic()))

    def __repr__(self) -> str:  # pragma: no cover - debugging aid
        return (f'NodeProcess({self.name!r}, pid={self.pid}, '
                f'returncode={self.returncode})')


def stop_all(procs: Iterable[NodeProcess],
             sigint_grace: float = SIGINT_GRACE_S,
             sigterm_grace: float = SIGTERM_GRACE_S,
             log: IO[str] | None = None,
             hurry: Callable[[], bool] | None = None) -> None:
    """
    Stop ``procs`` in parallel: SIGINT, then SIGTERM, then SIGKILL.

    Every still-running child's process group gets SIGINT; those alive after
    ``sigint_grace`` seconds get SIGTERM; those alive ``sigterm_grace``
    seconds later get SIGKILL. Finally every group (including ones whose
    leader already exited) is swept with SIGKILL so no grandchild survives.
    If ``hurry()`` becomes true (e.g. a second Ctrl-C), the current grace
    period is cut short.
    """
    procs = list(procs)
    for sig, grace in ((signal.SIGINT, sigint_grace),
                       (signal.SIGTERM, sigterm_grace),
                       (signal.SIGKILL, 2.0)):
        alive = [p for p in procs if p.running()]
        if not alive:
            break
        if sig != signal.SIGINT:
            _log(f'sending {signal.Signals(sig).name} to '
                 + ', '.join(p.name for p in alive), log)
        for p in alive:
            p.signal_group(sig)
        deadline = time.monotonic() + grace
        while time.monotonic() < deadline and any(p.running() for p in alive):
            if hurry is not None and hurry():
                break
            time.sleep(POLL_INTERVAL_S)
    for p in procs:
        p.signal_group(signal.SIGKILL)
        if p.popen is not None and p.popen.returncode is None:
            try:
                p.popen.wait(timeout=1.0)
            except subprocess.TimeoutExpired:  # pragma: no cover - D state
                _log(f'{p.name} (pid {p.pid}) did not die after SIGKILL', log)


class _SignalCatcher:
    """Temporarily route SIGINT/SIGTERM to a flag (main thread only)."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self.count = 0
        self._old: dict[int, object] = {}

    def __enter__(self) -> '_SignalCatcher':
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def _handler(self, signum, _frame) -> None:
        if self.signum is None:
            self.signum = signum
        self.count += 1

    def __exit__(self, *_exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def run_graph(commands: list[tuple[str, list[str]]],
              env: dict | None = None,
              wait_for: str = 'coordinator',
              timeout: float | None = None,
              *,
              cwd: str | None = None,
              unbuffered: bool = True,
              sigint_grace: float = SIGINT_GRACE_S,
              sigterm_grace: float = SIGTERM_GRACE_S,
              settle: float = SETTLE_S,
              stdout: IO[str] | None = None,
              stderr: IO[str] | None = None,
              exits: dict | None = None) -> int:
    """
    Run a graph of processes until the ``wait_for`` process exits.

    :param commands: ``(name, argv)`` pairs, started in this order; names must
        be unique.
    :param env: complete environment for every child (default
        ``os.environ``); it is passed through as is, plus
        ``PYTHONUNBUFFERED=1`` when ``unbuffered`` and not already set.
    :param wait_for: name of the process whose exit ends the run; the others
        then get ``settle`` seconds to exit on their own (a node that exits
        non-zero then turns a 0 into its code) before they are stopped.
    :param timeout: seconds before giving up (``None``: no limit).
    :param exits: if given, receives ``name -> exit status`` of every child
        that exited by itself.
    :returns: exit status of ``wait_for``; or the status of another child
        that exited non-zero first; 124 on timeout; 130/143 when the launcher
        got SIGINT/SIGTERM; 127 if a command could not be started.
    """
    names = [name for name, _argv in commands]
    if len(set(names)) != len(names):
        raise ValueError(f'duplicate node names in {names}')
    if wait_for not in names:
        raise ValueError(f'wait_for={wait_for!r} is not one of {names}')
    child_env = dict(os.environ if env is None else env)
    if unbuffered:
        child_env.setdefault('PYTHONUNBUFFERED', '1')

    procs = [NodeProcess(name, argv, env=child_env, cwd=cwd,
                         stdout=stdout, stderr=stderr)
             for name, argv in commands]
    by_name = {p.name: p for p in procs}
    log = stderr
    exits = {} if exits is None else exits

    def shutdown(reason: str, code: int) -> int:
        if any(p.running() for p in procs):
            _log(f'{reason}; stopping all nodes', log)
        stop_all(procs, sigint_grace, sigterm_grace, log,
                 hurry=lambda: caught.count > 1)
        for p in procs:
            p.join_output()
        return code

    with _SignalCatcher() as caught:
        for p in procs:
            try:
                p.start()
            except OSError as exc:
                _log(f'cannot start node {p.name!r} ({p.argv[0]}): {exc}', log)
                return shutdown(f'start of {p.name!r} failed',
                                EXIT_START_FAILED)
            _log(f'started {p.name} (pid {p.pid}): {shlex.join(p.argv)}', log)

        deadline = None if timeout is None else time.monotonic() + timeout
        target = by_name[wait_for]
        reported: set[str] = set()
        while True:
            if caught.signum is not None:
                name = signal.Signals(caught.signum).name
                return shutdown(f'received {name}', 128 + caught.signum)
            rc = target.poll()
            if rc is not None:
                _log(f'{wait_for} exited with code {rc}', log)
                reported.add(wait_for)
                exits[wait_for] = rc
                rc = _settle(procs, reported, settle, log, rc, caught, exits)
                return shutdown(f'{wait_for} finished', rc)
            for p in procs:
                if p is target or p.name in reported:
                    continue
                prc = p.poll()
                if prc is None:
                    continue
                reported.add(p.name)
                exits[p.name] = prc
                if prc != 0:
                    _log(f'ERROR: node {p.name!r} exited with code {prc} '
                         f'before {wait_for!r}', log)
                    return shutdown(f'node {p.name!r} failed', prc)
                _log(f'node {p.name!r} exited with code 0 before '
                     f'{wait_for!r}', log)
            if deadline is not None and time.monotonic() > deadline:
                _log(f'ERROR: timeout after {timeout:g} s waiting for '
                     f'{wait_for!r}', log)
                return shutdown('timeout', EXIT_TIMEOUT)
            time.sleep(POLL_INTERVAL_S)


def _settle(procs: list[NodeProcess], reported: set[str], settle: float, log: IO[str] | None, rc: int,
            caught: '_SignalCatcher', exits: dict) -> int:
    """Give the other nodes ``settle`` seconds to exit by themselves; report their codes."""
    deadline = time.monotonic() + settle
    while time.monotonic() < deadline and caught.signum is None:
        if not any(p.running() for p in procs):
            break
        time.sleep(POLL_INTERVAL_S)
    for p in procs:
        if p.name in reported or p.running():
            continue
        reported.add(p.name)
        prc = p.poll()
        exits[p.name] = prc
        _log(f'node {p.name!r} exited with code {prc}', log)
        if prc != 0 and rc == 0:
            rc = prc
    return rc


def _parse_node(spec: str) -> tuple[str, list[str]]:
    """Parse ``name=command line`` (shell-quoted) into ``(name, argv)``."""
    name, sep, cmd = spec.partition('=')
    if not sep or not name or not cmd.strip():
        raise argparse.ArgumentTypeError(
            f'expected NAME=COMMAND, got {spec!r}')
    return name, shlex.split(cmd)


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line front end: ``python -m liapq_ros.launcher``."""
    parser = argparse.ArgumentParser(
        prog='python -m liapq_ros.launcher',
        description='Run processes as a graph; exit with the code of '
                    '--wait-for.')
    parser.add_argument('--wait-for', required=True,
                        help='name of the process whose exit ends the run')
    parser.add_argument('--timeout', type=float, default=None,
                        help='give up after this many seconds (exit 124)')
    parser.add_argument('--settle', type=float, default=SETTLE_S,
                        help='seconds the others get to exit by themselves '
                             'after --wait-for exits (default %(default)s)')
    parser.add_argument('nodes', nargs='+', type=_parse_node,
                        metavar='NAME=COMMAND',
                        help='a process, e.g. world="world --ros-args"')
    args = parser.parse_args(argv)
    return run_graph(args.nodes, dict(os.environ), args.wait_for,
                     args.timeout, settle=args.settle)


if __name__ == '__main__':
    sys.exit(main())
