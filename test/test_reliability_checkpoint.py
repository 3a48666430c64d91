"""
Checkpoints of a learner: always the old or the new state, however the writer dies.

They are atomic (temporary file, fsync, os.replace) and loaded without pickle.

The stress test SIGKILLs a process that does what a learner node does with its tables
(restore its checkpoint at start, learn, save with ``save_learner``) at random moments
and while a write is in progress, at least 50 times during writes, and checks after every
kill that the file on disk loads and is the state of the last completed save or of the
one being written.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rosgraph_util import CONFIG, REPO, node_command

from liapq_ros.core.errors import ParameterError
from liapq_ros.core.game import GridGame
from liapq_ros.core.learner import LearnerConfig, make_learner
from liapq_ros.core.tables import load_checkpoint, remove_stale_temporaries, restore_learner, save_learner

KILLS_DURING_WRITES = 50

#: The writer: restore (if any), then learn and save forever, printing each completed save.
WRITER = r"""
import os, sys
import numpy as np
from liapq_ros.core.game import GridGame
from liapq_ros.core.learner import LearnerConfig, make_learner
from liapq_ros.core.tables import remove_stale_temporaries, restore_learner, save_learner

path = sys.argv[1]
game = GridGame.from_flat(width=8, height=8, starts=[0, 0, 7, 0], goals=[7, 4, 0, 4])
learner = make_learner(game, LearnerConfig(robot_index=0, seed=1))
remove_stale_temporaries(path)
generation = 0
if os.path.exists(path):
    generation = restore_learner(learner, path)["node"]["generation"]
rng = np.random.default_rng(generation)
while True:
    for _ in range(40):
        state, nxt = (int(s) for s in rng.integers(game.num_joint_states, size=2))
        learner.observe(state, int(rng.integers(game.num_joint_actions)), -0.04, nxt)
    learner.stats.trials += 1
    generation += 1
    save_learner(learner, path, {"generation": generation})
    print(generation, flush=True)
"""


def _game():
    return GridGame.from_flat(width=8, height=8, starts=[0, 0, 7, 0], goals=[7, 4, 0, 4])


def _temporaries(path: Path) -> list[Path]:
    return list(path.parent.glob(f".{path.name}.*.tmp"))


@pytest.mark.ros
def test_sigkill_while_writing_leaves_the_old_or_the_new_checkpoint(tmp_path, ros_env):
    path = tmp_path / "robot_0_tables.npz"
    env = dict(ros_env, PYTHONPATH=str(REPO))
    during_writes = attempts = 0
    last_generation = 0
    started = time.monotonic()
    while during_writes < KILLS_DURING_WRITES:
        attempts += 1
        assert attempts <= 4 * KILLS_DURING_WRITES, f"only {during_writes} kills hit a write in {attempts}"
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True,
                                env=env, cwd=REPO)
        first = proc.stdout.readline()          # it restored the checkpoint and saved once
        assert first.strip().isdigit(), f"the writer failed: {first!r}"
        printed = [int(first)]
        if attempts % 4 == 1:
            # At a random moment of its life.
            time.sleep(random.uniform(0.0, 0.05))
        else:
            # As soon as a write is in progress (its temporary file exists).
            deadline = time.monotonic() + 5
            while not _temporaries(path) and time.monotonic() < deadline:
                time.sleep(0.0005)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        printed += [int(line) for line in proc.stdout.read().split()]
        proc.stdout.close()
        if _temporaries(path):
            during_writes += 1          # killed between the temporary file and os.replace
        arrays, meta = load_checkpoint(path)     # complete: the digest of its arrays matches
        generation = meta["node"]["generation"]
        assert generation in (printed[-1], printed[-1] + 1), (generation, printed)   # old or new
        assert generation >= last_generation
        last_generation = generation
        assert not any(a.dtype == object for a in arrays.values())
        restore_learner(make_learner(_game(), LearnerConfig(robot_index=0, seed=1)), path)
    print(f"{attempts} kills, {during_writes} during a write, {last_generation} saves, "
          f"{time.monotonic() - started:.1f} s")
    remove_stale_temporaries(path)
    assert not _temporaries(path)


def _trained(tmp_path, **config) -> tuple[Path, object]:
    learner = make_learner(_game(), LearnerConfig(robot_index=0, seed=1, **config))
    rng = np.random.default_rng(0)
    for _ in range(500):
        state, nxt = (int(s) for s in rng.integers(learner.game.num_joint_states, size=2))
        learner.observe(state, int(rng.integers(16)), -0.04, nxt)
    return save_learner(learner, tmp_path / "robot_0_tables.npz", {"generation": 1}), learner


def test_a_damaged_checkpoint_is_refused_naming_the_file(tmp_path):
    path, _ = _trained(tmp_path)
    data = bytearray(path.read_bytes())
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(ValueError, match="truncated.npz"):
        load_checkpoint(truncated)
    # A flipped byte inside an array: the zip CRC or the digest catches it.
    with np.load(path, allow_pickle=False) as npz:
        q = npz["q"]
    flipped = tmp_path / "flipped.npz"
    target = bytes(q.tobytes()[100:116])
    position = bytes(data).find(target)
    assert position > 0
    data[position] ^= 0xFF
    flipped.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="flipped.npz"):
        load_checkpoint(flipped)
    # Another learner configuration, or another game.
    with pytest.raises(ValueError, match=r"saved with other learner parameters: seed 1 \(here 2\)"):
        restore_learner(make_learner(_game(), LearnerConfig(robot_index=0, seed=2)), path)
    small = GridGame.from_flat(width=3, height=3, starts=[0, 0, 2, 0], goals=[2, 2, 0, 2])
    with pytest.raises(ValueError, match="another game"):
        restore_learner(make_learner(small, LearnerConfig(robot_index=0, seed=1)), path)


def test_a_restored_learner_is_the_saved_one(tmp_path):
    path, learner = _trained(tmp_path)
    other = make_learner(_game(), LearnerConfig(robot_index=0, seed=1))
    meta = restore_learner(other, path)
    assert meta["node"] == {"generation": 1}
    assert other.records.keys() == learner.records.keys()
    for state, record in learner.records.items():
        assert np.array_equal(other.records[state].q, record.q)
        assert list(other.records[state].history.window) == list(record.history.window)
    assert other.stats.iterations == learner.stats.iterations
    assert other.rng.bit_generator.state == learner.rng.bit_generator.state


@pytest.mark.ros
def test_a_learner_node_refuses_to_resume_from_a_damaged_checkpoint(tmp_path, isolated_env, run_timed):
    out = tmp_path / "out"
    out.mkdir()
    (out / "robot_0_tables.npz").write_bytes(b"PK\x03\x04 not really a zip file")
    (out / ".robot_0_tables.npz.abc123.tmp").write_bytes(b"left by a killed writer")
    result, elapsed = run_timed(node_command("learner_node", "-r", "__ns:=/robot_0", "--params-file",
                                             str(CONFIG / "default_game.yaml"), "-p", f"output_dir:={out}",
                                             "-p", "resume:=true"), isolated_env())
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "resume" in lines[0] and "robot_0_tables.npz" in lines[0], result.stderr
    assert "Traceback" not in result.stderr and elapsed < 2.0
    assert not list(out.glob("*.tmp"))          # the leftover temporary was removed
    assert os.path.exists(out / "robot_0_tables.npz")      # the damaged file is kept for a human


class _Logger:
    def info(self, text: str) -> None:
        pass

    def warning(self, text: str) -> None:
        raise AssertionError(f"unexpected warning: {text}")


def _tables(directory: Path, **parameters):
    from liapq_ros.core.parameters import LEARNER, resolve_node_parameters
    from liapq_ros.nodes.learner_tables import LearnerTables

    values = resolve_node_parameters(LEARNER, {"width": 8, "height": 8, "starts": [0, 0, 7, 0],
                                               "goals": [7, 4, 0, 4], "output_dir": str(directory), **parameters})
    return LearnerTables(values, 0, 77, _Logger())


def test_a_background_checkpoint_is_the_tables_when_it_was_taken_and_a_failed_one_is_raised(tmp_path):
    path, learner = _trained(tmp_path / "reference")
    tables = _tables(tmp_path / "run")
    assert tables.checkpoint(learner, 5)
    learner.observe(1, 2, -0.04, 3)         # the node goes on learning: not in this checkpoint
    tables.wait()
    arrays, meta = load_checkpoint(tables.path)
    reference, _ = load_checkpoint(path)
    assert meta["node"]["trial"] == 5 and not meta["node"]["halted"] and tables.saves == 1
    for name in ("q", "updates", "history", "states"):
        assert np.array_equal(arrays[name], reference[name]), name
    # The final save waits for a background one, so no older snapshot replaces it.
    assert tables.checkpoint(learner, 6)
    assert tables.save(learner, 7, True)
    assert load_checkpoint(tables.path)[1]["node"]["trial"] == 7 and tables.saves == 3
    # A background checkpoint that cannot be written: its error, at the next look.
    directory = tables.path.parent
    directory.rename(tmp_path / "moved")
    directory.write_text("a file where the output directory was")
    assert tables.checkpoint(learner, 8)
    with pytest.raises(OSError, match=r"cannot write .*robot_0_tables.npz: \[Errno \d+ E[A-Z]+\]"):
        tables.wait()
    tables.wait()                           # said once
    tables.poll()


def test_a_checkpoint_from_before_a_game_parameter_existed_resumes_with_its_value_of_then(tmp_path):
    # The node meta of a checkpoint names the game parameters of its day; ``confidence`` came
    # later, with 0 (no widths) before it existed and 1 by default today.
    import json
    tables = _tables(tmp_path / "run")
    _, learner = _trained(tmp_path / "reference", confidence=0.0)
    assert tables.save(learner, 4, False)
    arrays = dict(np.load(tables.path))
    meta = json.loads(arrays.pop("meta").tobytes())
    del meta["node"]["game"]["confidence"], meta["config"]["confidence"]
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez(tables.path, **arrays)
    # a node of today's defaults: refused, naming the parameter and both values
    with pytest.raises(ParameterError, match=r"resume: checkpoint .* confidence 0\.0 \(here 1\.0\)"):
        tables.resume(make_learner(_game(), LearnerConfig(robot_index=0, seed=1)))
    old_rule = _tables(tmp_path / "run", confidence=0.0)
    twin = make_learner(_game(), LearnerConfig(robot_index=0, seed=1, confidence=0.0))
    assert old_rule.resume(twin)["node"]["trial"] == 4
    assert twin.records.keys() == learner.records.keys()
    meta["node"]["game"]["confidence"] = 0.5            # another value than this node's: refused, named
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez(tables.path, **arrays)
    with pytest.raises(ParameterError, match=r"resume: checkpoint .* another game: confidence 0\.5 \(here 0\.0\)"):
        old_rule.resume(make_learner(_game(), LearnerConfig(robot_index=0, seed=1, confidence=0.0)))


class _HangingTables:
    """LearnerTables whose forked checkpoint child never finishes (as one stuck on a lock)."""

    @staticmethod
    def make(directory: Path):
        tables = _tables(directory)
        parent = os.getpid()
        write = tables._write

        def hanging_write(learner, trial, halted):
            if os.getpid() != parent:           # the forked child: start a temporary, then hang
                (tables.path.parent / f".{tables.path.name}.hung.tmp").write_bytes(b"half")
                time.sleep(3600)
            write(learner, trial, halted)

        tables._write = hanging_write
        tables.checkpoint_timeout = 1.0
        return tables


def test_a_hung_background_checkpoint_is_killed_and_the_tables_are_written_after_all(tmp_path):
    _, learner = _trained(tmp_path / "reference")
    tables = _HangingTables.make(tmp_path / "run")
    warnings = []
    tables.logger.warning = warnings.append
    assert tables.save(learner, 3, False)                     # an older checkpoint on disk
    assert tables.checkpoint(learner, 5)
    pid = tables._child[0]
    assert not tables.checkpoint(learner, 6)                  # still "writing"
    begin = time.monotonic()
    assert tables.wait() is False                             # killed after the timeout: the caller must write
    assert 0.5 < time.monotonic() - begin < 5.0
    with pytest.raises(ChildProcessError):
        os.waitpid(pid, os.WNOHANG)                           # reaped, not left as a zombie
    assert len(warnings) == 1 and "killed" in warnings[0] and "robot_0_tables.npz" in warnings[0]
    assert not list(tables.path.parent.glob("*.tmp"))          # its temporary removed
    assert load_checkpoint(tables.path)[1]["node"]["trial"] == 3   # the file on disk unchanged
    assert tables.wait() is True                              # nothing pending any more
    # A hung one found by the non-blocking look is killed too, and the next checkpoint may start.
    assert tables.checkpoint(learner, 7)
    time.sleep(1.2)
    tables.poll()
    assert tables._child is None and len(warnings) == 2
    # The final save (after a hung one) writes the tables itself.
    assert tables.checkpoint(learner, 8)
    assert tables.save(learner, 9, True)
    assert load_checkpoint(tables.path)[1]["node"]["trial"] == 9 and len(warnings) == 3
