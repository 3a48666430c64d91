"""
``liapq launch`` on a terminal shows a progress line; through a pipe it does not; a normal halt warns of nothing.

Before, a launch showed nothing after "trial 1", ``liapq train``'s line read ``solved
164/161`` (like a fraction), and every normal halt logged "world missing (liveliness
lost)". The progress line now says what each number is: ``solved states: robot 0 16,
robot 1 19``.
"""

from __future__ import annotations

import fcntl
import os
import pty
import re
import struct
import subprocess
import sys
import termios
import threading

import pytest

from rosgraph_util import REPO, TINY_RUN, set_args

pytestmark = pytest.mark.ros

PROGRESS = re.compile(r"trials [\d,]+ \| iterations [\d,]+ \| (?:[\d,]+ steps/s \| )?solved states: robot 0 \d+, "
                      r"robot 1 \d+ \| s0 solved by: [a-z0-9, ]+ \| [\d.]+ s")
MISSING = re.compile(r"missing \(liveliness lost\)|is missing|missing: ")
SETS = set_args([*TINY_RUN, "epsilon=0.02", "deployment_episodes=10"])


def on_a_terminal(args, env) -> tuple[int, str, str]:
    """Run ``liapq ARGS`` with its stderr on a pseudo-terminal; return (status, stdout, terminal text)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 200, 0, 0))     # 200 columns
    proc = subprocess.Popen([sys.executable, "-m", "liapq_ros.cli", *args], stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=slave, env=env, cwd=REPO)
    os.close(slave)
    chunks: list[bytes] = []

    def read() -> None:
        while True:
            try:
                data = os.read(master, 4096)
            except OSError:         # EIO: the terminal's other end is closed
                return
            if not data:
                return
            chunks.append(data)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    stdout, _ = proc.communicate(timeout=300)
    reader.join(timeout=10)
    os.close(master)
    return proc.returncode, stdout.decode(), b"".join(chunks).decode(errors="replace")


def test_a_launch_on_a_terminal_shows_progress_and_a_pipe_gets_none(tmp_path, isolated_env):
    code, stdout, terminal = on_a_terminal(["launch", "--out", str(tmp_path / "tty"), *SETS], isolated_env())
    assert code == 0, terminal[-3000:]
    shown = [text for text in re.split(r"[\r\n]", terminal) if PROGRESS.search(text)]
    assert len(shown) >= 2, terminal[-3000:]
    print("progress:", len(shown), "lines, the last:", PROGRESS.search(shown[-1]).group(0))
    assert "\x1b[K" in terminal                         # redrawn in place
    assert not MISSING.search(terminal + stdout)         # no warning at a normal halt
    piped = subprocess.run([sys.executable, "-m", "liapq_ros.cli", "launch", "--out", str(tmp_path / "pipe"), *SETS],
                           capture_output=True, text=True, timeout=300, env=isolated_env(), cwd=REPO)
    assert piped.returncode == 0, piped.stderr[-3000:]
    assert not PROGRESS.search(piped.stderr + piped.stdout) and "\x1b[K" not in piped.stderr
    assert not MISSING.search(piped.stderr + piped.stdout)


def test_liapq_train_says_what_its_numbers_are(isolated_env):
    code, _, terminal = on_a_terminal(["train", *SETS], isolated_env())
    assert code == 0, terminal[-3000:]
    shown = [text for text in re.split(r"[\r\n]", terminal) if PROGRESS.search(text)]
    assert shown, terminal[-3000:]
    assert not re.search(r"solved +\d+/\d+", terminal)          # the old line read like a fraction
    print("train:", PROGRESS.search(shown[-1]).group(0))
