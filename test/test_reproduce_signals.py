"""
``liapq reproduce`` stops on Ctrl-C and SIGTERM, and shows its progress from the start.

Before this, two Ctrl-C were ignored for over 30 s while the workers went on, SIGTERM
exited 143 and left the two worker processes running, and nothing was shown until the
first run finished. Now: the queued runs are cancelled, the workers are stopped within
5 s, no process and no temporary file is left, the runs finished before stay in the
cache, and on a terminal a status line (runs done / total, running, time left) is there
from the start.
"""

from __future__ import annotations

import os
import pickle
import pty
import re
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FINISHED = re.compile(r"\[\s*(\d+)/(\d+)\] (\S+): ")

pytestmark = pytest.mark.ros


_STARTED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def no_process_outlives_its_test():
    yield
    while _STARTED:         # a failed test must not leave a reproduce run going
        proc = _STARTED.pop()
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()


def start_reproduce(out: Path, cache: Path, stderr=subprocess.PIPE) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               MPLBACKEND="Agg", LIAPQ_REPRODUCE_CACHE=str(cache))
    proc = subprocess.Popen([sys.executable, "-m", "liapq_ros.cli", "reproduce", "--quick", "--jobs", "2",
                             "--out", str(out)], cwd=REPO, env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=stderr, start_new_session=True)
    _STARTED.append(proc)
    return proc


def children(pid: int) -> set[int]:
    found = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            found.update(int(c) for c in (task / "children").read_text().split())
        except OSError:
            pass
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


class Reader(threading.Thread):
    """Collects a process's stderr (a pipe or a pty's master side) as it comes."""

    def __init__(self, fd: int):
        super().__init__(daemon=True)
        self.fd, self.text, self.lock = fd, "", threading.Lock()
        self.start()

    def run(self):
        while True:
            ready, _, _ = select.select([self.fd], [], [], 0.2)
            if not ready:
                continue
            try:
                data = os.read(self.fd, 65536)
            except OSError:
                return
            if not data:
                return
            with self.lock:
                self.text += data.decode(errors="replace")

    def wait_for(self, pattern: re.Pattern, timeout: float):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                match = pattern.search(self.text)
            if match:
                return match
            time.sleep(0.1)
        raise AssertionError(f"{pattern.pattern!r} not seen in {timeout} s:\n{self.text[-3000:]}")


def interrupt_after_first_run(tmp_path, send, stderr_fd=None, proc=None, reader=None):
    """Wait for a finished run, then ``send(proc)``; return what is left behind."""
    match = reader.wait_for(FINISHED, timeout=300)
    workers = children(proc.pid)
    assert len(workers) == 2, workers                 # two workers busy with the next runs
    time.sleep(1.0)                                   # into the next runs, files being written
    sent = time.monotonic()
    send(proc)
    code = proc.wait(timeout=30)
    elapsed = time.monotonic() - sent
    reader.join(timeout=5)
    return code, elapsed, workers, match


def check_nothing_left(tmp_path, out, cache, workers, text):
    for pid in workers:
        assert not alive(pid), f"worker {pid} still running"
    leftovers = [str(p) for d in (out, cache) if d.exists() for p in d.rglob("*") if p.name.endswith(".tmp")]
    assert leftovers == []
    assert not (out / "results.md").exists()          # no report from part of the runs
    finished = {m.group(3) for m in FINISHED.finditer(text)}
    entries = sorted(cache.glob("*.pkl"))
    assert len(entries) >= len(finished) >= 1
    keys = set()
    for entry in entries:                             # every cache entry is whole
        with open(entry, "rb") as handle:
            keys.add(pickle.load(handle)["outcome"].spec.key)
    assert finished <= keys
    for key in keys:                                  # and so is each of their trial CSVs
        csv_gz = out / "data" / f"{key}.trials.csv.gz"
        assert csv_gz.is_file()
        import gzip

        with gzip.open(csv_gz, "rt") as handle:
            assert handle.read().startswith("trial,")
    return finished


def test_ctrl_c_at_the_terminal_stops_everything_within_5_s(tmp_path):
    out, cache = tmp_path / "docs", tmp_path / "cache"
    proc = start_reproduce(out, cache)
    reader = Reader(proc.stderr.fileno())
    # A terminal's Ctrl-C goes to the whole foreground process group, workers included.
    code, elapsed, workers, _ = interrupt_after_first_run(
        tmp_path, lambda p: os.killpg(p.pid, signal.SIGINT), proc=proc, reader=reader)
    assert code == 130, reader.text[-3000:]
    assert elapsed < 5.0, f"took {elapsed:.1f} s"
    assert "Traceback" not in reader.text
    assert "stopped by SIGINT" in reader.text and str(cache) in reader.text
    finished = check_nothing_left(tmp_path, out, cache, workers, reader.text)
    print(f"SIGINT: exit {code} after {elapsed:.2f} s, {len(finished)} finished runs kept in the cache")


def test_sigterm_stops_everything_and_shows_progress_on_a_terminal(tmp_path):
    out, cache = tmp_path / "docs", tmp_path / "cache"
    master, slave = pty.openpty()
    proc = start_reproduce(out, cache, stderr=slave)
    os.close(slave)
    reader = Reader(master)
    # From the start, before any run finished: done / total, running, time left.
    status = reader.wait_for(re.compile(r"runs 0/(\d+) done, 2 running, \d+ s elapsed, time left: estimating"),
                             timeout=60)
    with reader.lock:
        assert not FINISHED.search(reader.text)
    code, elapsed, workers, _ = interrupt_after_first_run(
        tmp_path, lambda p: os.kill(p.pid, signal.SIGTERM), proc=proc, reader=reader)
    os.close(master)
    assert code == 143, reader.text[-3000:]
    assert elapsed < 5.0, f"took {elapsed:.1f} s"
    assert "Traceback" not in reader.text and "stopped by SIGTERM" in reader.text
    assert re.search(r"runs [1-9]\d*/\d+ done, \d running, .* left", reader.text)   # a time left once a run is in
    finished = check_nothing_left(tmp_path, out, cache, workers, reader.text)
    print(f"SIGTERM: exit {code} after {elapsed:.2f} s, {len(finished)} finished; status: {status.group(0)}")


def test_no_status_line_when_stderr_is_not_a_terminal(tmp_path):
    from liapq_ros.experiments.plan import build_runs, make_plan
    from liapq_ros.reproduce import Progress
    import io

    stream = io.StringIO()
    progress = Progress(build_runs(make_plan(True, "all", 10))[:3], stream=stream)
    progress.started("a")
    progress.draw(force=True)
    progress.close()
    assert stream.getvalue() == ""
    progress = Progress(build_runs(make_plan(True, "all", 10))[:3], stream=stream, status=True)
    progress.started("figures/x")
    assert "runs 0/3 done, 1 running" in stream.getvalue() and "figures/x 0 s" in stream.getvalue()


def _dies_on_seed_2(spec, data_dir):
    from liapq_ros.experiments.runs import failed_outcome

    if spec.seed == 2:
        os._exit(3)                                   # a worker killed mid-run (out of memory, say)
    return failed_outcome(spec, "not run (test)")


def test_a_dead_worker_is_one_failed_run_and_the_others_go_on(tmp_path, monkeypatch):
    import io

    import liapq_ros.reproduce as reproduce
    from liapq_ros.experiments.plan import build_runs, make_plan

    monkeypatch.setattr(reproduce, "run_worker", _dies_on_seed_2)     # forked workers inherit it
    specs = [s for s in build_runs(make_plan(True, "all", 10)) if s.group == "figures"][:6]
    assert {s.seed for s in specs} >= {1, 2}
    progress = reproduce.Progress(specs, stream=io.StringIO())
    pool = reproduce.WorkerPool(2, tmp_path, False, reproduce.StopSignals(), progress)
    outcomes = {o.spec.key: o for o in pool.run(specs)}
    assert set(outcomes) == {s.key for s in specs}
    for spec in specs:
        expected = "the worker process died (exit code 3)" if spec.seed == 2 else "not run (test)"
        assert outcomes[spec.key].error == expected
    assert pool.workers == []
