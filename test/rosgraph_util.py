"""Helpers for tests that start real ROS node processes (no mocked rclpy)."""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config"
DEFAULT_FILES = [CONFIG / name for name in ("default_game.yaml", "robot_0.yaml", "robot_1.yaml", "coordinator.yaml")]

# A 3 x 3 crossing that LIAPQ solves in about a thousand short trials.
TINY_GAME = ["width=3", "height=3", "starts=[0, 0, 2, 0]", "goals=[2, 2, 0, 2]"]


def require_rclpy():
    try:
        import rclpy  # noqa: F401
    except ImportError:
        pytest.fail("rclpy is not importable: install ros-jazzy-rclpy[fastrtps] (see README)")


_DOMAIN = None
_HELD_DOMAINS: dict[int, object] = {}     # domain id -> its open lock file (held until exit)


def reserve_domain(candidates) -> int:
    """A ROS_DOMAIN_ID from ``candidates`` that no other test run on this machine holds.

    Each test process holds an exclusive ``flock`` on a file per domain it uses until it
    exits, so two test runs on one machine (a CI clone beside a developer's run) never
    share a domain. Raises RuntimeError when every candidate is taken (also by this run).
    """
    import fcntl
    import tempfile

    lock_dir = Path(tempfile.gettempdir()) / "liapq_ros_test_domains"
    lock_dir.mkdir(exist_ok=True)
    order = list(candidates)
    random.SystemRandom().shuffle(order)
    for domain in order:
        if domain in _HELD_DOMAINS:
            continue
        handle = open(lock_dir / f"{domain}.lock", "a")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        _HELD_DOMAINS[domain] = handle
        return domain
    raise RuntimeError(f"no free ROS domain among {sorted(order)}: other test runs on this machine "
                       f"(or this one) hold them all")


def ros_domain_id() -> int:
    """One ROS_DOMAIN_ID (1-200) for this test run, held so parallel runs do not meet."""
    global _DOMAIN
    if _DOMAIN is None:
        _DOMAIN = reserve_domain(range(1, 201))
    return _DOMAIN


def ros_env(**extra) -> dict:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(ros_domain_id())
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.update(extra)
    return env


def liapq(*args: str, timeout: float = 300, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run the ``liapq`` command (as ``python -m liapq_ros.cli``) and capture its output."""
    return subprocess.run([sys.executable, "-m", "liapq_ros.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env or ros_env(), cwd=REPO)


def set_args(assignments) -> list[str]:
    out = []
    for a in assignments:
        out += ["--set", a]
    return out


def file_args(files) -> list[str]:
    out = []
    for f in files:
        out += ["--params-file", str(f)]
    return out


def node(module: str, *ros_args: str, env: dict | None = None, timeout: float = 30) -> subprocess.CompletedProcess:
    """Run one node process to its exit."""
    return subprocess.run([sys.executable, "-m", f"liapq_ros.nodes.{module}", "--ros-args", *ros_args],
                          capture_output=True, text=True, timeout=timeout, env=env or ros_env(), cwd=REPO)


def read_trials_csv(path) -> list[dict]:
    """The rows of a ``trials.csv``."""
    import csv

    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def read_tables(path) -> dict:
    """Every array of a learner's tables file but its ``meta`` (which holds wall times)."""
    import numpy as np

    with np.load(path, allow_pickle=False) as arrays:
        return {k: arrays[k] for k in arrays.files if k != "meta"}


def read_summary(out_dir: Path) -> dict:
    return json.loads((Path(out_dir) / "summary.json").read_text())
