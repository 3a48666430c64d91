"""
Full disks and unwritable outputs in the nodes: one line naming the file and errno, no traceback.

A learner that cannot write its ``output_dir`` refuses at start (exit 2), as the
coordinator does; a checkpoint, ``trials.csv`` or ``summary.json`` that cannot be written
(a full disk) ends its node with one line and status 1, leaves no temporary file and the
previous checkpoint as it was; ``liapq launch`` says which node ended the run. Before,
``liapq launch --out`` on a 200 KiB tmpfs ended with six tracebacks and four ``.tmp``
files left behind, and a learner started its run on a directory it could not write.

The file systems are small tmpfs mounts (we run as root; without mount permission the
tests skip and say why).
"""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

from rosgraph_util import REPO, TINY_GAME, node_command, run_timed, set_args
from test_outputs import fill, temporaries, tmpfs

from liapq_ros.core.tables import load_checkpoint

pytestmark = pytest.mark.ros

ERROR_LINE = re.compile(r"error: cannot write (\S+): \[Errno 28 ENOSPC\] No space left on device$")


@pytest.fixture
def small_disk(tmp_path):
    with tmpfs(tmp_path / "small", "size=200k") as directory:
        yield directory


def error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if "error:" in line]


def test_a_learner_refuses_an_output_dir_it_cannot_write_at_start(tmp_path, isolated_env):
    with tmpfs(tmp_path / "ro", "ro,size=16k") as directory:
        result, elapsed = run_timed(node_command("learner", "-r", "__ns:=/robot_0", *sum(
            (["-p", a.replace("=", ":=", 1)] for a in TINY_GAME), []), "-p", f"output_dir:={directory}/run"),
            isolated_env(), timeout=30)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert "output_dir: the learner cannot write its tables there: cannot write" in lines[0], lines[0]
    assert "EROFS" in lines[0] and "Traceback" not in result.stderr + result.stdout
    print(f"refused in {elapsed:.2f} s: {lines[0]}")


def launch(out, sets, env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "liapq_ros.cli", "launch", "--json", "--out", str(out),
                           *set_args([*TINY_GAME, "deployment_episodes=10", *sets])], capture_output=True, text=True,
                          timeout=300, env=env, cwd=REPO)


def test_a_full_disk_ends_a_launch_with_one_line_per_node_that_cannot_write(small_disk, isolated_env):
    out = small_disk / "run"
    fill(small_disk)
    result = launch(out, ["checkpoint_interval=10"], isolated_env())
    assert result.returncode == 1, result.stderr[-3000:]
    assert "Traceback" not in result.stderr
    nodes = [line for line in error_lines(result.stderr) if not line.startswith("liapq launch:")]
    assert nodes and all(ERROR_LINE.search(line) for line in nodes), nodes
    assert any("robot_0_tables.npz" in line or "robot_1_tables.npz" in line for line in nodes), nodes
    assert len(nodes) == len({line.split("]")[0] for line in nodes})        # one line per node
    summary = [line for line in result.stderr.splitlines() if line.startswith("liapq launch: error:")]
    assert len(summary) == 1 and "exited with status 1 (a result could not be written" in summary[0], summary
    assert temporaries(small_disk) == []
    print("\n".join([*nodes, *summary]))


def test_a_full_disk_keeps_the_previous_checkpoint_and_stops_the_coordinator_cleanly(small_disk, isolated_env):
    out = small_disk / "run"
    # Room for the first checkpoints (a few kB each), not for a run's trials.csv and more.
    first = launch(out, ["checkpoint_interval=50", "max_trials=60"], isolated_env())
    assert first.returncode == 0, first.stderr[-3000:]
    before = {j: load_checkpoint(out / f"robot_{j}_tables.npz")[1]["trials"] for j in (0, 1)}
    (out / "summary.json").unlink()
    (out / "trials.csv").unlink()
    fill(small_disk)
    result = launch(out, ["checkpoint_interval=0", "resume=true"], isolated_env())
    assert result.returncode == 1, result.stderr[-3000:]
    assert "Traceback" not in result.stderr
    nodes = [line for line in error_lines(result.stderr) if not line.startswith("liapq launch:")]
    coordinator = [line for line in nodes if line.startswith("[coordinator]")]
    assert coordinator and ERROR_LINE.search(coordinator[0]) and "trials.csv" in coordinator[0], nodes
    assert all(ERROR_LINE.search(line) for line in nodes), nodes
    assert temporaries(small_disk) == [] and not (out / "trials.csv").exists() and not (out / "summary.json").exists()
    after = {j: load_checkpoint(out / f"robot_{j}_tables.npz")[1]["trials"] for j in (0, 1)}
    assert after == before, (before, after)           # the previous checkpoints, whole
    print("\n".join(nodes), "\ncheckpoints kept:", before)
