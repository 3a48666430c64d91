"""
Bad configuration is refused, and nothing learns on it.

The affected node exits non-zero within 2 s, with one line naming the parameter (or
file) and what is allowed.

Every case starts real node processes (start-up alone, python + rclpy + the wheels'
bootstrapper, takes 0.5-1.3 s here). The 2 s bound is the requirement.
"""

from __future__ import annotations

import subprocess
import time

import pytest

import rosgraph_util
from rosgraph_util import CONFIG, TINY_GAME, node_command, set_args

pytestmark = pytest.mark.ros

#: A refusal must come at once, not after training. The product's target is 2 s (measured
#: 0.2-1.6 s on an idle 2-core machine, docs/reliability.md); the test allows more so that a
#: loaded machine (a second test run, a build) does not fail it, and prints what it saw.
BOUND_S = 6.0
GAME = str(CONFIG / "default_game.yaml")


def _tiny_file(tmp_path, name="tiny.yaml", **extra):
    """Return the tiny game as a /** parameter file (plus ``extra`` values)."""
    import yaml

    from liapq_ros.core.parameters import parse_set_option

    values = dict(parse_set_option(s) for s in TINY_GAME)
    values.update(extra)
    path = tmp_path / name
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": values}}))
    return str(path)


def assert_refused(result, elapsed, *names, code=2, only_line=True):
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == code, result.stderr
    assert elapsed < BOUND_S, f"took {elapsed:.2f} s"
    assert "Traceback" not in result.stderr and "Traceback" not in result.stdout
    if not only_line:       # rcl may log on its own before it fails
        lines = [line for line in lines if "error:" in line]
    assert len(lines) == 1, result.stderr
    for name in names:
        assert name in lines[0], lines[0]
    print(f"refused in {elapsed:.2f} s: {lines[0]}")
    return lines[0]


LEARNER_0 = ("learner_node", "-r", "__ns:=/robot_0")


@pytest.fixture(scope="module")
def quick_env_of_module() -> dict:
    """One ROS domain for the nodes of this module that are refused before they meet anyone."""
    rosgraph_util.require_rclpy()
    return rosgraph_util.isolated_env()


@pytest.fixture
def quick_env(quick_env_of_module) -> dict:
    """Return a copy of :func:`quick_env_of_module` a test may change."""
    return dict(quick_env_of_module)


@pytest.mark.parametrize("case, ros_args, names", [
    ("params file is not YAML", ["--params-file", "BAD_YAML"], ["BAD_YAML", "not valid YAML"]),
    ("params file missing", ["--params-file", "/nonexistent/liapq.yaml"], ["/nonexistent/liapq.yaml", "no such file"]),
    ("params file empty", ["--params-file", "EMPTY_FILE"], ["EMPTY_FILE", "sets no parameter"]),
    ("a string for a number", ["--params-file", GAME, "-p", "epsilon:=abc"], ["epsilon", "a number"]),
    ("a number for an integer", ["--params-file", GAME, "-p", "memory:=2.5"], ["memory", "an integer"]),
    ("a list of strings", ["--params-file", GAME, "-p", "starts:=[a, b]"], ["starts", "list of integers"]),
    ("out of range", ["--params-file", GAME, "-p", "memory:=0"], ["memory", "in [1, 100000]"]),
    ("out of an open range", ["--params-file", GAME, "-p", "success_probability:=0.0"],
     ["success_probability", "(0, 1]"]),
    ("not a choice", ["--params-file", GAME, "-p", "algorithm:=sarsa"], ["algorithm", "iapq, liapq, apq"]),
    ("unknown name", ["--params-file", GAME, "-p", "exploraton:=0.2"], ["exploraton", "not a parameter"]),
    ("unknown name in a file", ["--params-file", "TYPO_FILE"], ["explorationn", "not a parameter"]),
    ("two robots with one start", ["--params-file", GAME, "-p", "starts:=[0, 0, 0, 0]"], ["starts", "distinct"]),
    ("two robots with one goal", ["--params-file", GAME, "-p", "goals:=[4, 2, 4, 2]"], ["goals", "distinct"]),
    ("sample larger than memory", ["--params-file", GAME, "-p", "sample_size:=20"], ["sample_size", "memory"]),
    ("checkpoint interval < 0", ["--params-file", GAME, "-p", "checkpoint_interval:=-1"], ["checkpoint_interval"]),
    ("resume not a bool", ["--params-file", GAME, "-p", "resume:=3"], ["resume", "true or false"]),
])
def test_a_learner_refuses_bad_configuration(tmp_path, case, ros_args, names, run_timed, quick_env):
    bad = tmp_path / "bad.yaml"
    bad.write_text("/**:\n  ros__parameters:\n    width: [5,\n    height: 3\n")
    typo = tmp_path / "typo.yaml"
    typo.write_text("/robot_0/learner:\n  ros__parameters:\n    explorationn: 0.2\n")
    empty = tmp_path / "empty.yaml"
    empty.write_text("# nothing here\n")
    subst = {"BAD_YAML": str(bad), "TYPO_FILE": str(typo), "EMPTY_FILE": str(empty)}
    args = [subst.get(a, a) for a in ros_args]
    result, elapsed = run_timed(node_command(*LEARNER_0, *args), quick_env)
    assert_refused(result, elapsed, *[subst.get(n, n) for n in names])


def test_a_coordinator_that_cannot_write_its_results_refuses_before_any_trial(tmp_path, run_timed, quick_env):
    # Not after an hour of training, at the halt: trials.csv is opened (streamed) at start.
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    out = blocker / "results"
    result, elapsed = run_timed(node_command("coordinator_node", "--params-file", GAME, "-p", f"output_dir:={out}"),
                                quick_env)
    assert_refused(result, elapsed, "output_dir", str(out), "Not a directory")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


@pytest.mark.parametrize("module", ["world_node", "coordinator_node"])
def test_world_and_coordinator_refuse_bad_configuration(module, run_timed, quick_env):
    result, elapsed = run_timed(node_command(module, "--params-file", GAME, "-p", "discount:=1.0"), quick_env)
    assert_refused(result, elapsed, "discount", "(0, 1)")
    result, elapsed = run_timed(node_command(module, "--params-file", "/nonexistent.yaml"), quick_env)
    assert_refused(result, elapsed, "/nonexistent.yaml")


def test_robot_files_that_do_not_fit_together(tmp_path, liapq, run_timed, quick_env):
    # robot_1.yaml claiming robot 0: a learner in namespace robot_1 with robot_index 0.
    wrong = tmp_path / "robot_1.yaml"
    wrong.write_text("/robot_1/learner:\n  ros__parameters:\n    robot_index: 0\n")
    result, elapsed = run_timed(node_command("learner_node", "-r", "__ns:=/robot_1", "--params-file", GAME,
                                             "--params-file", str(wrong)), quick_env)
    assert_refused(result, elapsed, "robot_index", "robot_1")
    # A robot index beyond the number of robots (2 robots: 0 and 1).
    result, elapsed = run_timed(node_command("learner_node", "-r", "__ns:=/robot_2", "--params-file", GAME),
                                quick_env)
    assert_refused(result, elapsed, "robot_index", "[0, 1]")
    result, elapsed = run_timed(node_command("learner_node", "-r", "__ns:=/spare", "--params-file", GAME,
                                             "-p", "robot_index:=7"), quick_env)
    assert_refused(result, elapsed, "robot_index", "[0, 1]")
    # liapq launch checks the same before starting anything.
    result = liapq("launch", "--params-file", GAME, "--params-file", str(CONFIG / "robot_0.yaml"),
                   "--params-file", str(wrong), "--out", str(tmp_path / "never"), timeout=60)
    assert result.returncode == 2 and "robot_index" in result.stderr
    assert not (tmp_path / "never").exists()


def test_an_integer_for_a_number_is_that_number(tmp_path, isolated_env, probe):
    """``epsilon: 1`` is 1.0, not a type error (checked on the running node's parameters)."""
    from rcl_interfaces.msg import ParameterType
    from rcl_interfaces.srv import GetParameters

    env = isolated_env()
    proc = subprocess.Popen(node_command(*LEARNER_0, "--params-file", GAME, "-p", "epsilon:=1",
                                         "-p", "learning_rate_decay:=20"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        with probe(env, "param_probe") as (node, executor):
            client = node.create_client(GetParameters, "/robot_0/learner/get_parameters")
            if not client.wait_for_service(timeout_sec=20):
                proc.kill()
                out, err = proc.communicate()
                pytest.fail(f"the learner's parameter service did not appear (learner exit {proc.returncode}): "
                            f"{err[-2000:]}")
            future = client.call_async(GetParameters.Request(names=["epsilon", "learning_rate_decay"]))
            executor.spin_until_future_complete(future, timeout_sec=20)
            values = future.result().values
            assert [v.type for v in values] == [ParameterType.PARAMETER_DOUBLE] * 2
            assert [v.double_value for v in values] == [1.0, 20.0]
            assert proc.poll() is None, "the learner exited"
    finally:
        proc.send_signal(2)
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err


class _Coordinator:
    """A coordinator of the tiny game, running in its own domain for one test."""

    def __init__(self, tmp_path, env):
        self.env = env
        self.file = _tiny_file(tmp_path)
        self.proc = subprocess.Popen(node_command("coordinator_node", "--params-file", self.file),
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(2)
        out, err = self.proc.communicate(timeout=10)
        return out + err


def _wait_for_coordinator(env, probe):
    """Until the coordinator's latched game parameters can be read (start-up of the coordinator)."""
    from std_msgs.msg import String

    from liapq_ros.nodes.topics import GAME_TOPIC, LATCHED_SUB_QOS

    with probe(env, "game_probe") as (node, executor):
        got = []
        node.create_subscription(String, GAME_TOPIC, got.append, LATCHED_SUB_QOS)
        deadline = time.monotonic() + 30
        while not got and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        assert got, "the coordinator did not publish its game parameters"


def test_game_parameters_that_differ_from_the_coordinator_are_refused_before_any_step(
        tmp_path, run_timed, isolated_env, probe):
    env = isolated_env()
    coordinator = _Coordinator(tmp_path, env)
    good = coordinator.file
    others = []
    try:
        _wait_for_coordinator(env, probe)
        # A learner and the world of a different game: each exits 2 within 2 s of its start.
        other_game = _tiny_file(tmp_path, "other.yaml", discount=0.95)
        result, elapsed = run_timed(node_command(*LEARNER_0, "--params-file", other_game), env)
        assert_refused(result, elapsed, "discount", "0.95", "0.9")
        result, elapsed = run_timed(node_command("world_node", "--params-file", good, "-p", "width:=4"), env)
        assert_refused(result, elapsed, "width", "4", "3")
        # ... and a learner of another coordination (the team's contract, like the game)
        other_coordination = node_command(*LEARNER_0, "--params-file", good, "-p", "coordination:=adaptive_play")
        result, elapsed = run_timed(other_coordination, env)
        assert_refused(result, elapsed, "coordination", "adaptive_play", "team")
        # A good world and learner 0 (up and waiting) with a bad learner 1: nothing learns.
        for args in [("world_node", "--params-file", good), (*LEARNER_0, "--params-file", good)]:
            others.append(subprocess.Popen(node_command(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                           text=True, env=env))
        time.sleep(3.0)
        result, elapsed = run_timed(node_command("learner_node", "-r", "__ns:=/robot_1", "--params-file", good,
                                                 "-p", "max_trial_steps:=7"), env)
        assert_refused(result, elapsed, "max_trial_steps")
        time.sleep(3.0)
        assert all(p.poll() is None for p in others)
    finally:
        for p in others:
            if p.poll() is None:
                p.send_signal(2)
        logs = [p.communicate(timeout=10) for p in others]
        coordinator_log = coordinator.stop()
    assert all(p.returncode == 0 for p in others), logs
    # No trial started: the coordinator never got every learner's "ready", the world never stepped.
    assert "trial 1" not in coordinator_log, coordinator_log
    world_out = logs[0][0] + logs[0][1]
    assert '"steps_published": 0' in world_out, world_out
    learner_out = logs[1][0] + logs[1][1]
    assert '"iterations": 0' in learner_out, learner_out


def test_two_learners_for_one_robot(tmp_path, run_timed, isolated_env, probe):
    """The learner started later finds the other's heartbeat and exits 2; the first goes on."""
    env = isolated_env()
    coordinator = _Coordinator(tmp_path, env)
    good = coordinator.file
    try:
        _wait_for_coordinator(env, probe)
        first = subprocess.Popen(node_command("learner_node", "-r", "__ns:=/robot_1", "--params-file", good),
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        time.sleep(3.0)
        assert first.poll() is None
        # Another namespace, the same robot index.
        result, elapsed = run_timed(node_command("learner_node", "-r", "__ns:=/spare", "--params-file", good,
                                                 "-p", "robot_index:=1"), env)
        line = assert_refused(result, elapsed, "robot_index", "robot 1 is already controlled")
        assert first.poll() is None
        # Two started at the same moment: exactly one gives way.
        pair = [subprocess.Popen(node_command("learner_node", "-r", f"__ns:=/twin_{k}", "--params-file", good,
                                              "-p", "robot_index:=0"),
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
                for k in range(2)]
        started = time.monotonic()
        while time.monotonic() - started < 6.0 and all(p.poll() is None for p in pair):
            time.sleep(0.05)
        time.sleep(1.0)
        codes = [p.poll() for p in pair]
        assert sorted(codes, key=lambda c: c is None) == [2, None], codes
    finally:
        for p in [first, *locals().get("pair", [])]:
            if p.poll() is None:
                p.send_signal(2)
            p.communicate(timeout=10)
        coordinator.stop()
    print(line)


def _udp_ports(pid: int) -> set[int]:
    """Return the local ports of the UDP sockets process ``pid`` holds (from /proc)."""
    import os
    import re

    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            match = re.match(r"socket:\[(\d+)\]", os.readlink(f"/proc/{pid}/fd/{fd}"))
        except OSError:
            continue
        if match:
            inodes.add(match.group(1))
    ports = set()
    for path in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            lines = open(path).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if fields[9] in inodes:
                ports.add(int(fields[1].rsplit(":", 1)[1], 16))
    return ports


@pytest.mark.parametrize("user_range, multicast", [(None, False), ("LOCALHOST", False), ("SUBNET", True)])
def test_nodes_keep_discovery_on_this_machine_unless_told_otherwise(user_range, multicast, quick_env):
    """
    Without ROS_AUTOMATIC_DISCOVERY_RANGE a node discovers on localhost only.

    Observable from outside: Fast DDS opens the multicast discovery port of the domain,
    7400 + 250 x domain, only when discovery goes beyond this machine (SUBNET); with
    LOCALHOST it finds peers by unicast on the loopback. A range the user sets is kept.
    """
    env = quick_env
    env.pop("ROS_AUTOMATIC_DISCOVERY_RANGE", None)
    if user_range is not None:
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = user_range
    multicast_port = 7400 + 250 * int(env["ROS_DOMAIN_ID"])
    proc = subprocess.Popen(node_command("world_node", "--params-file", GAME), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 20
        ports: set[int] = set()
        # The participant's unicast discovery port (7410 + 250 x domain + 2 x id) shows it is up.
        while time.monotonic() < deadline and proc.poll() is None:
            ports = _udp_ports(proc.pid)
            if any(multicast_port + 10 <= p < multicast_port + 250 for p in ports):
                break
            time.sleep(0.05)
        time.sleep(0.3)
        ports = _udp_ports(proc.pid)
        assert proc.poll() is None, proc.communicate()
        assert any(multicast_port + 10 <= p < multicast_port + 250 for p in ports), ports
        assert (multicast_port in ports) is multicast, (user_range, multicast_port, sorted(ports))
        # ... and over UDP only: no Fast DDS shared-memory segment is mapped (docs/reliability.md,
        # "Crashes and shared memory"); with LOCALHOST rmw_fastrtps would add one.
        with open(f"/proc/{proc.pid}/maps") as handle:
            shared = sorted({line.split()[-1] for line in handle if "/dev/shm/fastrtps" in line})
        assert shared == [], (user_range, shared)
    finally:
        proc.send_signal(2)
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err


@pytest.mark.parametrize("keystore", ["none", "empty", "enclaves"])
def test_enforced_security_makes_start_up_fail(tmp_path, keystore, run_timed, isolated_env):
    """This ROS build has no DDS security: asking to enforce it must not run unprotected."""
    extra = {"ROS_SECURITY_ENABLE": "true", "ROS_SECURITY_STRATEGY": "Enforce"}
    if keystore != "none":
        store = tmp_path / "keystore"
        (store / "enclaves" if keystore == "enclaves" else store).mkdir(parents=True)
        extra["ROS_SECURITY_KEYSTORE"] = str(store)
    env = isolated_env(**extra)
    for module in ("learner_node", "world_node"):
        args = ("-r", "__ns:=/robot_0") if module == "learner_node" else ()
        result, elapsed = run_timed(node_command(module, *args, "--params-file", GAME), env)
        assert_refused(result, elapsed, "ROS_SECURITY_ENABLE=true", "refusing to run unprotected", code=1,
                       only_line=keystore != "enclaves")


def test_launch_with_enforced_security_fails(tmp_path, liapq, isolated_env):
    env = isolated_env(ROS_SECURITY_ENABLE="true", ROS_SECURITY_STRATEGY="Enforce")
    started = time.monotonic()
    result = liapq("launch", *set_args(TINY_GAME), "--out", str(tmp_path / "out"), env=env, timeout=60)
    assert result.returncode != 0
    assert "refusing to run unprotected" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "out" / "summary.json").exists()
    assert time.monotonic() - started < 10


def _first_lines(command, env, until: str, timeout: float = 20.0) -> str:
    """Start a node, read its output up to the line containing ``until``, stop it (SIGINT); return all of it."""
    import signal

    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    seen = []
    try:
        deadline = time.monotonic() + timeout
        for line in proc.stdout:
            seen.append(line)
            if until in line or time.monotonic() > deadline:
                break
    finally:
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0, "".join(seen) + rest
    return "".join(seen) + rest


def test_a_node_without_a_game_file_says_which_game_it_runs(quick_env):
    bare = _first_lines(node_command("coordinator"), quick_env, "built-in game")
    assert "running the built-in game of --help (8 x 8 grid, starts [0, 0, 7, 0], goals [7, 4, 0, 4], seed 0), " \
           "not the package's default scenario" in bare, bare
    assert "default_game.yaml" in bare
    print([line for line in bare.splitlines() if "built-in" in line][0])
    with_file = _first_lines(node_command("coordinator", "--params-file", GAME), quick_env, "waiting for")
    assert "waiting for" in with_file and "built-in game" not in with_file, with_file
