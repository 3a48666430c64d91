"""
Result files: readable by others (the umask), and what a full or read-only disk does.

A write that fails leaves one line naming the file and its errno, a non-zero exit, no
traceback, no temporary file, and the previous file (a checkpoint, an earlier run's
results) as it was. The full disk is a real one: a 200 KiB tmpfs (we run as root; the
tests skip with the reason where mounting is not permitted).
"""

from __future__ import annotations

import contextlib
import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from liapq_ros.core.errors import OutputWriteError
from liapq_ros.core.game import GridGame
from liapq_ros.core.learner import LearnerConfig, make_learner
from liapq_ros.core.referee import TrialRecord
from liapq_ros.core.results import TrialsCsvWriter
from liapq_ros.core.tables import atomic_write_text, load_checkpoint, save_learner

REPO = Path(__file__).resolve().parents[1]
PAPER_P099 = REPO / "config" / "paper_p099.yaml"


@contextlib.contextmanager
def umask(mask: int):
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def cli_subprocess(*args, timeout=120):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "liapq_ros.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=REPO)


def temporaries(directory: Path) -> list[str]:
    return sorted(p.name for p in Path(directory).rglob("*.tmp"))


def assert_one_error_line(stderr: str, *needles: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert "Traceback" not in stderr, stderr
    assert len(lines) == 1, stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


# --------------------------------------------------------------------------------------
# Modes: like ordinary files (0o666 less the umask), not mkstemp's 0o600
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("mask, expected", [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_train_results_honour_the_umask(tmp_path, cli, mask, expected):
    out = tmp_path / "run"
    with umask(mask):
        status, _, err = cli(["train", "--max-trials", "3", "--out", str(out)])
    assert status == 0, err
    files = sorted(out.iterdir())
    assert [p.name for p in files] == ["robot_0_tables.npz", "robot_1_tables.npz", "summary.json", "team.png",
                                       "trials.csv"]
    assert {p.name: oct(mode(p)) for p in files} == {p.name: oct(expected) for p in files}


def test_streamed_trials_csv_honours_the_umask(tmp_path):
    with umask(0o022):
        writer = TrialsCsvWriter(tmp_path)
        writer.write(TrialRecord(1, 0, 3, 3, (0, 0), (False, False)))
        path = writer.commit()
    assert mode(path) == 0o644


# --------------------------------------------------------------------------------------
# --out naming a file, or a directory that cannot be written: exit 2, one line, no run
# --------------------------------------------------------------------------------------
@pytest.mark.ros
@pytest.mark.parametrize("command", ["train", "launch"])
def test_out_naming_an_existing_file_is_refused(tmp_path, command):
    existing = tmp_path / "results.txt"
    existing.write_text("keep me\n")
    proc = cli_subprocess(command, "--out", str(existing))
    assert proc.returncode == 2, proc.stderr
    assert_one_error_line(proc.stderr, f"liapq {command}: error: --out", str(existing), "existing file")
    assert proc.stdout == ""
    assert existing.read_text() == "keep me\n"


@pytest.mark.ros
@pytest.mark.parametrize("command", ["train", "launch"])
def test_out_below_a_file_is_refused(tmp_path, command):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    proc = cli_subprocess(command, "--out", str(blocker / "run"))
    assert proc.returncode == 2, proc.stderr
    assert_one_error_line(proc.stderr, "--out", str(blocker / "run"), "ENOTDIR")


# --------------------------------------------------------------------------------------
# Small file systems: full, read-only
# --------------------------------------------------------------------------------------
@contextlib.contextmanager
def tmpfs(directory: Path, options: str):
    directory.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(directory)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({proc.stderr.strip() or proc.returncode}): needs root "
                    "and mount permission")
    try:
        yield directory
    finally:
        subprocess.run(["umount", "-l", str(directory)], capture_output=True)


@pytest.fixture
def small_disk(tmp_path):
    with tmpfs(tmp_path / "small", "size=200k") as directory:
        yield directory


def fill(directory: Path, leave: int = 0) -> Path:
    """Write a file that takes every free byte of ``directory``'s file system but ``leave``."""
    filler = directory / "filler"
    free = os.statvfs(directory).f_bavail * os.statvfs(directory).f_frsize
    with open(filler, "wb") as handle:
        try:
            handle.write(b"\0" * max(0, free - leave))
            handle.flush()
        except OSError:
            pass
    return filler


@pytest.mark.ros
def test_train_on_a_full_disk_says_which_file_in_one_line(small_disk):
    out = small_disk / "run"
    out.mkdir()
    (out / "summary.json").write_text('{"earlier": "run"}\n')
    fill(small_disk, leave=16 * 1024)
    proc = cli_subprocess("train", "--params-file", str(PAPER_P099), "--max-trials", "300", "--out", str(out))
    assert proc.returncode == 1, proc.stderr
    line = assert_one_error_line(proc.stderr, "liapq train: error: cannot write", str(out), "[Errno 28 ENOSPC]",
                                 "No space left on device")
    print(line)
    assert temporaries(small_disk) == []
    # summary.json is written last: the earlier run's stays, nothing claims this run finished
    assert json.loads((out / "summary.json").read_text()) == {"earlier": "run"}


@pytest.mark.ros
def test_train_fits_the_same_disk_when_there_is_room(small_disk):
    # The run above fails for the disk, not for anything else: with room it succeeds.
    out = small_disk / "run"
    proc = cli_subprocess("train", "--max-trials", "20", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert (out / "summary.json").is_file()


def _learner(trials: int):
    game = GridGame.from_flat(width=5, height=3, starts=[0, 0, 4, 0], goals=[4, 2, 0, 2])
    learner = make_learner(game, LearnerConfig(robot_index=0, seed=1))
    rng = np.random.default_rng(trials)
    for _ in range(trials * 30):
        state, nxt = (int(s) for s in rng.integers(game.num_joint_states, size=2))
        learner.observe(state, int(rng.integers(game.num_joint_actions)), -0.04, nxt)
    learner.stats.trials = trials
    return learner


@pytest.mark.ros
def test_a_full_disk_keeps_the_previous_checkpoint(small_disk):
    path = small_disk / "robot_0_tables.npz"
    save_learner(_learner(2), path)
    before, meta = load_checkpoint(path)
    fill(small_disk, leave=4 * 1024)
    with pytest.raises(OutputWriteError) as info:
        save_learner(_learner(40), path)
    assert info.value.errno == 28 and info.value.path == path
    assert str(info.value).startswith(f"cannot write {path}: [Errno 28 ENOSPC]")
    after, meta_after = load_checkpoint(path)
    assert meta_after["trials"] == meta["trials"] == 2
    assert all(np.array_equal(before[k], after[k]) for k in before)
    assert temporaries(small_disk) == []


@pytest.mark.ros
def test_streamed_trials_csv_on_a_full_disk(small_disk):
    out = small_disk / "run"
    writer = TrialsCsvWriter(out)
    fill(small_disk)
    with pytest.raises(OutputWriteError) as info:
        for trial in range(1, 100_000):
            writer.write(TrialRecord(trial, 0, 3, 3 * trial, (0, 0), (False, False)))
        writer.commit()
    assert info.value.path == out / "trials.csv" and info.value.errno == 28
    assert temporaries(small_disk) == [] and not (out / "trials.csv").exists()
    with pytest.raises(OutputWriteError):       # the writer stays failed: it says so again
        writer.commit()
    writer.discard()                            # and a discard after that is quiet


@pytest.mark.ros
def test_a_read_only_file_system(tmp_path, cli):
    with tmpfs(tmp_path / "ro", "ro,size=16k") as directory:
        with pytest.raises(OutputWriteError) as info:
            atomic_write_text(directory / "summary.json", "{}")
        assert info.value.errno == 30 and "EROFS" in str(info.value)
        status, out, err = cli(["train", "--max-trials", "2", "--out", str(directory / "run")])
        assert status == 2
        assert_one_error_line(err, "liapq train: error: --out: cannot write", str(directory / "run"), "EROFS")
