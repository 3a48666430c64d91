"""
Isolation by default: ``liapq launch`` runs on a ROS domain of its own unless told to share.

Before this, two ``liapq launch`` runs started together on one machine with no
ROS_DOMAIN_ID met on domain 0: one ended with another number of trials than its seed
gives (exit 0), the other was refused. Now each takes a free domain under a lock
(:mod:`liapq_ros.domains`) and both give what ``liapq train`` gives with their seeds.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys

import pytest

from rosgraph_util import REPO, TINY_GAME, TINY_RUN, read_summary, read_trials_csv, require_rclpy, ros_env, set_args

from liapq_ros.domains import NoFreeDomain, domain_in_use, domain_ports, reserve_domain

DOMAIN_LINE = re.compile(r"^liapq launch: ROS domain (\d+), this run's own", re.M)

pytestmark = pytest.mark.ros


def cli(*args: str, env: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "liapq_ros.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)


def env_without_domain() -> dict:
    env = ros_env()
    env.pop("ROS_DOMAIN_ID")            # as a user runs it: no domain set
    return env


# --------------------------------------------------------------------------------------
# The domain reservation (no ROS)
# --------------------------------------------------------------------------------------
HOLDER = r"""
import sys, time
from liapq_ros.domains import reserve_domain
r = reserve_domain([int(sys.argv[1])], check_ports=False)
print(r.domain, flush=True)
time.sleep(60)
"""


def test_a_domain_held_by_another_process_is_not_taken():
    mine = reserve_domain(range(150, 200), check_ports=False)
    domain = mine.domain
    mine.release()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(domain)], stdout=subprocess.PIPE, text=True,
                              env=env)
    try:
        assert holder.stdout.readline().strip() == str(domain)
        with pytest.raises(NoFreeDomain):
            reserve_domain([domain], check_ports=False)
    finally:
        holder.kill()
        holder.wait()
    with reserve_domain([domain], check_ports=False) as again:      # the lock died with its holder
        assert again.domain == domain


def test_a_domain_with_a_participant_on_this_machine_is_not_taken():
    held = reserve_domain(range(60, 101), check_ports=False)        # RTPS ports below the ephemeral range
    domain = held.domain
    held.release()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(("127.0.0.1", domain_ports(domain).start + 10))      # participant 0's discovery port
        assert domain_in_use(domain)
        with pytest.raises(NoFreeDomain):
            reserve_domain([domain])
    finally:
        sock.close()
    assert not domain_in_use(domain)


def test_ports_in_the_ephemeral_range_say_nothing():
    # Domain 150's RTPS ports lie in Linux's ephemeral range, where any program's socket
    # may be: a port bound there does not make the domain look used (the lock still counts).
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
        domain = (port - 7400) // 250
        if not 100 < domain <= 232:
            pytest.skip(f"the ephemeral port {port} is outside the RTPS ports of domains 101-232")
        assert not domain_in_use(domain)
    finally:
        sock.close()


def test_rtps_ports_of_a_domain():
    assert domain_ports(0) == range(7400, 7650)
    assert domain_ports(77).start == 26650          # what a Fast DDS node on domain 77 binds: 26660, 26661


# --------------------------------------------------------------------------------------
# liapq launch
# --------------------------------------------------------------------------------------
def test_two_launches_at_once_without_a_domain_each_give_their_seeds_run(tmp_path):
    require_rclpy()
    runs = {}
    for seed in (1, 2):
        out = tmp_path / f"ros_seed{seed}"
        runs[seed] = (out, cli("launch", "--json", "--out", str(out), *set_args([*TINY_RUN, f"seed={seed}"]),
                               env=env_without_domain()))
    domains = {}
    for seed, (out, proc) in runs.items():
        _, stderr = proc.communicate(timeout=400)
        assert proc.returncode == 0, stderr[-3000:]
        match = DOMAIN_LINE.search(stderr)
        assert match, stderr[:2000]
        domains[seed] = int(match.group(1))
        print(match.group(0))
    assert domains[1] != domains[2]
    for seed, (ros_out, _) in runs.items():
        local_out = tmp_path / f"train_seed{seed}"
        train = subprocess.run([sys.executable, "-m", "liapq_ros.cli", "train", "--json", "--out", str(local_out),
                                *set_args([*TINY_RUN, f"seed={seed}"])], capture_output=True, text=True,
                               timeout=300, env=ros_env(), cwd=REPO)
        assert train.returncode == 0, train.stderr
        ros, local = read_summary(ros_out), read_summary(local_out)
        assert ros["halted"] is True and ros["seed"] == seed
        assert (ros["trials"], ros["iterations"]) == (local["trials"], local["iterations"]), seed
        assert read_trials_csv(ros_out / "trials.csv") == read_trials_csv(local_out / "trials.csv")
        print(f"seed {seed}: {ros['trials']} trials, {ros['iterations']} iterations over ROS and in-process")
    assert read_summary(runs[1][0])["trials"] != read_summary(runs[2][0])["trials"]   # two different runs


@pytest.mark.parametrize("how", ["option", "environment"])
def test_sharing_a_domain_is_asked_for_and_said(tmp_path, how):
    require_rclpy()
    env = ros_env()                                     # this test run's own domain
    domain = env["ROS_DOMAIN_ID"]
    args = ["launch", "--out", str(tmp_path), *set_args([*TINY_GAME, "max_trials=5", "deployment_episodes=10"])]
    if how == "option":
        env.pop("ROS_DOMAIN_ID")
        args += ["--domain-id", domain]
    proc = cli(*args, env=env)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    source = "--domain-id" if how == "option" else "ROS_DOMAIN_ID from the environment"
    assert f"liapq launch: ROS domain {domain} ({source}): shared" in err
    assert read_summary(tmp_path)["trials"] == 5


@pytest.mark.parametrize("args, env_domain, name", [(["--domain-id", "233"], None, "--domain-id"),
                                                    (["--domain-id", "-1"], None, "--domain-id"),
                                                    ([], "seven", "ROS_DOMAIN_ID")])
def test_a_bad_domain_is_refused_before_any_node_starts(tmp_path, args, env_domain, name):
    env = ros_env()
    if env_domain is not None:
        env["ROS_DOMAIN_ID"] = env_domain
    proc = cli("launch", "--out", str(tmp_path / "out"), *args, env=env)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and name in lines[0] and "[0, 232]" in lines[0], err
    assert "[launcher] started" not in err
