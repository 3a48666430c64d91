"""
The graph across machines: one network namespace per node, real UDP between them.

Each node runs on a host of its own (liapq_ros.multihost: a namespace with its own veth
into one bridge, its own address on 10.231.0.0/24, hostname and /dev/shm), started with
exactly the command docs/multi_machine.md gives for that machine. Skipped, saying why,
where the process is not root or iproute2/iptables are missing (CI installs iptables).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from multihost import (DEFAULT_GAME, PAPER_GAME, ROBOT_FILES, HostGraph, assert_counters_agree,
                       assert_same_run, default_commands, host_env, in_process_run, relative,
                       skip_unless_multihost_possible, summary_rate)
from rosgraph_util import REPO, read_summary, require_rclpy

from liapq_ros.multihost import (HOSTS, VirtualNetwork, cleanup_leftovers, discovery_environment, export_line,
                                 machine_commands)

pytestmark = [pytest.mark.ros, pytest.mark.multihost]

DOCS = REPO / "docs" / "multi_machine.md"
#: Budgets of the shorter runs (a few seconds each on clean links).
LOSS_TRIALS = 400
PAPER_TRIALS = 500


def setup_module():
    require_rclpy()


# ----------------------------------------------------------------------------------------
# The harness itself: plain UDP between the namespaces
# ----------------------------------------------------------------------------------------
_UDP_PROBE = r"""
import socket, struct, sys, time
mode, port, group = sys.argv[1], int(sys.argv[2]), sys.argv[3]
if mode == "recv":
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("", port))
    s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, struct.pack("4s4s", socket.inet_aton(group),
                 socket.inet_aton(sys.argv[4])))
    s.settimeout(0.2)
    print("ready", flush=True)
    got, end = set(), time.monotonic() + float(sys.argv[5])
    while time.monotonic() < end:
        try:
            got.add(s.recv(100).decode())
        except socket.timeout:
            pass
    print(" ".join(sorted(got)), flush=True)
else:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(sys.argv[4]))
    for i in range(20):
        for target in sys.argv[5:]:
            s.sendto(f"{'mc' if target == group else 'uc'}".encode(), (target, port))
        time.sleep(0.01)
"""


def _udp_exchange(network: VirtualNetwork, sender: str, receivers: list[str], port: int = 47001) -> dict[str, set]:
    """Send 20 unicast ('uc') and 20 multicast ('mc') datagrams from ``sender``; say what each receiver got."""
    group = "239.255.0.1"
    procs = {}
    for name in receivers:
        procs[name] = subprocess.Popen(
            network.in_host(name, [sys.executable, "-S", "-c", _UDP_PROBE, "recv", str(port), group,
                                   network.address(name), "1.5"]),
            stdout=subprocess.PIPE, text=True)
    for proc in procs.values():
        assert proc.stdout.readline().strip() == "ready"
    targets = [group] + [network.address(name) for name in receivers]
    subprocess.run(network.in_host(sender, [sys.executable, "-S", "-c", _UDP_PROBE, "send", str(port), group,
                                            network.address(sender), *targets]), check=True, timeout=30)
    out = {}
    for name, proc in procs.items():
        text, _ = proc.communicate(timeout=30)
        out[name] = set(text.split())
    return out


def _netns_names() -> set[str]:
    return {line.split()[0] for line in subprocess.run(["ip", "netns", "list"], capture_output=True,
                                                       text=True).stdout.splitlines() if line}


def _link_names() -> set[str]:
    out = subprocess.run(["ip", "-o", "link", "show"], capture_output=True, text=True).stdout
    return {line.split(":")[1].strip().split("@")[0] for line in out.splitlines() if ":" in line}


def test_hosts_talk_through_the_bridge_and_faults_act_on_their_links(network_factory):
    network = network_factory(hosts=("a", "b", "c"))
    namespaces = {h.netns for h in network.hosts.values()}
    assert namespaces <= _netns_names()
    assert {network.bridge, *(h.link for h in network.hosts.values())} <= _link_names()
    assert [h.address for h in network.hosts.values()] == ["10.231.0.1", "10.231.0.2", "10.231.0.3"]
    # Multicast on: unicast and multicast reach both other hosts.
    assert _udp_exchange(network, "a", ["b", "c"]) == {"b": {"uc", "mc"}, "c": {"uc", "mc"}}
    # Multicast off on the bridge: unicast only.
    network.set_multicast(False)
    assert _udp_exchange(network, "a", ["b", "c"]) == {"b": {"uc"}, "c": {"uc"}}
    network.set_multicast(True)
    # Loss 1.0 on b's link: b gets nothing, c everything; the rule counts b's drops.
    network.set_loss(1.0, ["b"])
    assert _udp_exchange(network, "a", ["b", "c"]) == {"b": set(), "c": {"uc", "mc"}}
    assert network.dropped("b")["loss"] >= 40
    network.set_loss(0.0, ["b"])
    # A cut host neither receives nor sends; healed, it does both again.
    network.cut("c")
    assert [network.cut_rules(name, "c") for name in network.hosts] == [1, 1, 1]
    assert _udp_exchange(network, "a", ["b", "c"]) == {"b": {"uc", "mc"}, "c": set()}
    assert _udp_exchange(network, "c", ["a"]) == {"a": set()}
    assert network.dropped("c")["cut"] >= 40 and network.dropped("a")["cut"] >= 40     # (emptied by the heal)
    network.heal("c")
    assert [network.cut_rules(name, "c") for name in network.hosts] == [0, 0, 0]
    assert _udp_exchange(network, "c", ["a"]) == {"a": {"uc", "mc"}}
    network.destroy()
    assert not namespaces & _netns_names()
    assert not {network.bridge, *(h.link for h in network.hosts.values())} & _link_names()


def test_leftovers_of_a_killed_run_are_removed_and_live_runs_kept(network_factory):
    skip_unless_multihost_possible()
    live = network_factory(hosts=("a",))
    # A run whose process is gone: a pid that does not exist (the kernel's limit is higher).
    dead_pid = next(p for p in range(4_000_000, 4_100_000) if not Path(f"/proc/{p}").exists())
    dead_ns, dead_bridge = f"liapq-{dead_pid}a-world", f"lqb{dead_pid}a"
    subprocess.run(["ip", "netns", "add", dead_ns], check=True)
    subprocess.run(["ip", "link", "add", dead_bridge, "type", "bridge"], check=True)
    try:
        removed = cleanup_leftovers()
        assert dead_ns in removed and dead_bridge in removed
        assert dead_ns not in _netns_names() and dead_bridge not in _link_names()
        assert live.hosts["a"].netns in _netns_names() and live.bridge in _link_names()
    finally:
        subprocess.run(["ip", "netns", "del", dead_ns], capture_output=True)
        subprocess.run(["ip", "link", "del", dead_bridge], capture_output=True)


def test_a_killed_run_leaves_nothing_after_the_next_cleanup(tmp_path):
    """The user script's network survives a SIGKILL of its process; ``cleanup`` removes it."""
    skip_unless_multihost_possible()
    script = ("import sys, time; sys.path.insert(0, sys.argv[1]);"
              "from liapq_ros.multihost import VirtualNetwork;"
              "n = VirtualNetwork(('x', 'y')).create(); print(n.tag, flush=True); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", script, str(REPO)], stdout=subprocess.PIPE, text=True)
    tag = proc.stdout.readline().strip()
    proc.kill()
    proc.wait()
    assert f"liapq-{tag}-x" in _netns_names()
    result = subprocess.run([sys.executable, "-m", "liapq_ros.multihost", "cleanup"], capture_output=True,
                            text=True, cwd=REPO, timeout=60)
    assert result.returncode == 0, result.stderr
    assert f"liapq-{tag}-x" in result.stdout
    assert not any(tag in name for name in _netns_names() | _link_names())


def _left_behind(before: set[str]) -> list[str]:
    """Return the namespaces and links made since ``before`` by no live process (another test run's stay)."""
    from liapq_ros.multihost import _LINK_RE, _NETNS_RE

    left = []
    for name in sorted((_netns_names() | _link_names()) - before):
        match = _NETNS_RE.match(name) or _LINK_RE.match(name)
        if match is None or not Path(f"/proc/{match.group(1)}").exists():
            left.append(name)
    return left


def test_the_user_script_runs_the_graph_on_hosts_and_removes_them(tmp_path, tmp_path_factory):
    skip_unless_multihost_possible()
    before = _netns_names() | _link_names()
    out = tmp_path / "out"
    result = subprocess.run([sys.executable, "-m", "liapq_ros.multihost", "run", "--max-trials", "50", "--loss", "0.05",
                             "--out", str(out), "--timeout", "120"], capture_output=True, text=True, cwd=REPO,
                            timeout=200)
    assert result.returncode == 0, result.stderr[-3000:]
    printed = __import__("json").loads(result.stdout.strip().splitlines()[-1])
    assert printed == read_summary(out) and printed["trials"] == 50
    assert "world: 10.231.0.1" in result.stderr and "packets dropped" in result.stderr
    local = in_process_run(tmp_path_factory.getbasetemp(), [DEFAULT_GAME, *ROBOT_FILES], ("max_trials=50",))
    assert_same_run(out, local)
    assert not _left_behind(before)       # nothing of it is left
    bad = subprocess.run([sys.executable, "-m", "liapq_ros.multihost", "run", "--loss", "2"], capture_output=True,
                         text=True, cwd=REPO, timeout=60)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "--loss" in bad.stderr, bad.stderr


# ----------------------------------------------------------------------------------------
# Discovery as users configure it
# ----------------------------------------------------------------------------------------
def _run_graph(network, commands, env, timeout: float, log_path: Path | None = None) -> tuple[HostGraph, dict]:
    graph = HostGraph(network, commands, env, log_path=log_path).start()
    try:
        codes = graph.wait(timeout)
    finally:
        graph.stop()
    assert codes == {"world": 0, "robot_0/learner": 0, "robot_1/learner": 0, "coordinator": 0}, graph.log.text()
    assert "Traceback" not in graph.log.text(tail=10**7)
    return graph, codes


def _traffic_went_over_the_links(network, summary) -> dict:
    """Every host received UDP on its link; the world at least two actions per step."""
    received = {name: network.udp_received(name) for name in HOSTS}
    assert received["world"] >= 2 * summary["iterations"], received
    assert all(count > 0 for count in received.values()), received
    return received


def test_subnet_discovery_runs_the_default_scenario_as_in_process(network_factory, tmp_path, tmp_path_factory):
    network = network_factory(multicast=True)
    network.count_udp()
    out = tmp_path / "out"
    graph, _ = _run_graph(network, default_commands(out), host_env("subnet", network), timeout=240)
    local = in_process_run(tmp_path_factory.getbasetemp(), [DEFAULT_GAME, *ROBOT_FILES])
    summary = assert_same_run(out, local)
    assert summary["halt_reason"] == "all_start_states_solved"
    assert_counters_agree(graph, summary)
    received = _traffic_went_over_the_links(network, summary)
    print(f"SUBNET discovery, default scenario: {summary['trials']} trials, {summary['iterations']} iterations "
          f"in {summary['wall_s']:.1f} s ({summary_rate(summary):.0f} steps/s) = liapq train; UDP packets "
          f"received per host: {received}")


def test_static_peers_without_multicast_run_the_paper_scenario_as_in_process(network_factory, tmp_path,
                                                                             tmp_path_factory):
    network = network_factory(multicast=False)
    network.count_udp()
    out = tmp_path / "out"
    commands = machine_commands([relative(PAPER_GAME)], 2, learner_params=[f"output_dir:={out}"],
                                coordinator_params=[f"output_dir:={out}", f"max_trials:={PAPER_TRIALS}"])
    env = host_env("static", network)
    assert env["ROS_STATIC_PEERS"] == "10.231.0.1;10.231.0.2;10.231.0.3;10.231.0.4;10.231.0.5"
    graph, _ = _run_graph(network, commands, env, timeout=240)
    local = in_process_run(tmp_path_factory.getbasetemp(), [PAPER_GAME], (f"max_trials={PAPER_TRIALS}",))
    summary = assert_same_run(out, local)
    assert summary["halt_reason"] == "max_trials" and summary["trials"] == PAPER_TRIALS
    assert_counters_agree(graph, summary)
    received = _traffic_went_over_the_links(network, summary)
    print(f"static peers, multicast off, paper scenario p = 0.99: {summary['trials']} trials, "
          f"{summary['iterations']} iterations in {summary['wall_s']:.1f} s ({summary_rate(summary):.0f} steps/s)"
          f" = liapq train; UDP packets received per host: {received}")


def test_multicast_discovery_needs_multicast_and_localhost_reaches_no_other_host(network_factory, tmp_path):
    """The nodes' default (LOCALHOST) sends nothing to other hosts; SUBNET needs multicast."""
    observe_s = 8.0
    for mode, multicast in (("localhost", True), ("subnet", False)):
        network = network_factory(hosts=HOSTS, multicast=multicast)
        network.count_udp()
        env = host_env(mode, network)
        graph = HostGraph(network, default_commands(tmp_path / mode), env, observer=False).start()
        try:
            time.sleep(observe_s)
            running = {name: proc.running() for name, proc in graph.procs.items()}
        finally:
            graph.stop()
        log = graph.log.text(tail=10**6)
        assert all(running.values()), (mode, running, log)    # waiting for their peers, not failed
        assert "ready" not in log and "grid" not in log, (mode, log)   # no hello, no game parameters
        received = {name: network.udp_received(name) for name in HOSTS}
        if mode == "localhost":
            assert received == {name: 0 for name in HOSTS}, received   # not a packet left its host
        print(f"{mode} discovery, multicast {'on' if multicast else 'off'}: no node found another in "
              f"{observe_s:.0f} s; UDP packets received per host: {received}")
        network.destroy()


def test_docs_give_each_machine_the_commands_the_tests_run():
    text = DOCS.read_text()
    out = Path("/tmp/liapq")
    for command in default_commands(out):
        assert command.shell() in text, command.shell()
    peers = [f"10.231.0.{i}" for i in range(1, 5)]
    for mode in ("subnet", "static"):
        line = export_line(discovery_environment(mode, 42, peers))
        assert line in text, line


# ----------------------------------------------------------------------------------------
# Faults: packet loss on every host's link
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("loss", [0.01, 0.05, 0.20])
def test_packet_loss_on_every_link_keeps_the_in_process_run(network_factory, tmp_path, tmp_path_factory, loss):
    network = network_factory(multicast=True)
    network.set_loss(loss, HOSTS)
    network.count_udp()
    out = tmp_path / "out"
    commands = default_commands(out, f"max_trials:={LOSS_TRIALS}")
    graph, _ = _run_graph(network, commands, host_env("subnet", network), timeout=300)
    local = in_process_run(tmp_path_factory.getbasetemp(), [DEFAULT_GAME, *ROBOT_FILES],
                           (f"max_trials={LOSS_TRIALS}",))
    summary = assert_same_run(out, local)
    counters = assert_counters_agree(graph, summary)
    dropped = {name: network.dropped(name)["loss"] for name in HOSTS}
    received = {name: network.udp_received(name) for name in HOSTS}
    for name in HOSTS:      # the rule dropped about the share asked for (binomial, generous bounds)
        expected = loss * received[name]
        assert 0.3 * expected <= dropped[name] <= 2.5 * expected + 10, (name, dropped, received)
    print(f"loss {loss:.0%} on every link: {summary['trials']} trials, {summary['iterations']} iterations in "
          f"{summary['wall_s']:.1f} s ({summary_rate(summary):.0f} steps/s) = liapq train; packets dropped "
          f"{dropped} of {received} received; world resent {counters['world']['resent']}, learners resent "
          f"{counters['robot_0']['resent']} + {counters['robot_1']['resent']}")


# ----------------------------------------------------------------------------------------
# Faults: partitions (a host cut off: nothing in, nothing out), then healed
# ----------------------------------------------------------------------------------------
DETECTION_BOUND_S = 4.0
#: The cuts, one after the other in one run of the default scenario (~3,000 trials): the
#: first after 100 trials, each next one as soon as the run went on after the last heal.
#: The coordinator is cut off for 5 s only: the world and the learners give it
#: ``coordinator_timeout`` (30 s) before they end (a cut that never heals: below).
CUTS = (("robot_0", 5.0), ("world", 5.0), ("coordinator", 5.0), ("robot_0", 30.0), ("world", 30.0))
#: The default epsilon of Definition 1: V^pi(s0) of the halted run is within it of V*(s0).
VALUE_BOUND = 0.1
_COORDINATOR_GONE = r"the coordinator is missing"
_COORDINATOR_BACK = r"the coordinator is back"


#: What each watcher logs when it notices the cut-off host, and when it sees it back.
_NOTICES = {
    "robot_0": {"world": r"learner of robot 0\b.* missing", "coordinator": r"robot_0 missing"},
    "world": {"world": r"learner of robot .* missing", "coordinator": r"world missing"},
    # The coordinator notices that every peer is gone; they notice that it is.
    "coordinator": {"coordinator": r"(world|robot_\d) missing", "world": _COORDINATOR_GONE,
                    "robot_0/learner": _COORDINATOR_GONE, "robot_1/learner": _COORDINATOR_GONE},
}
_BACK = {
    "robot_0": {"world": r"every learner is back", "coordinator": r"robot_0 is back"},
    "world": {"world": r"every learner is back", "coordinator": r"world is back"},
    "coordinator": {"coordinator": r"(world|robot_\d) is back", "world": _COORDINATOR_BACK,
                    "robot_0/learner": _COORDINATOR_BACK, "robot_1/learner": _COORDINATOR_BACK},
}


def _cut_and_heal(graph: HostGraph, network: VirtualNetwork, host: str, seconds: float) -> dict:
    """Cut ``host`` off for ``seconds``; check the others notice, pause, do not halt; heal it."""
    cut = time.time()                 # noticing is timed from before the rules are set (a bound)
    network.cut(host)
    in_place = time.time()
    done_at_cut = graph.trials_done()
    time.sleep(max(0.0, in_place + seconds - time.time()))
    healed = time.time()
    network.heal(host)
    # The times are the nodes' own log stamps: a line read late (a loaded machine) still counts when it was written.
    notices = {}
    for watcher, pattern in _NOTICES[host].items():
        notices[watcher] = graph.wait_for(lambda w=watcher, p=pattern: graph.log.first(w, p, after=cut),
                                          30, f"{watcher} to notice {host} cut off") - cut
    backs = {}
    for watcher, pattern in _BACK[host].items():
        backs[watcher] = graph.wait_for(lambda w=watcher, p=pattern: graph.log.first(w, p, after=healed),
                                        60, f"{watcher} to see {host} back") - healed
    graph.wait_for(lambda: graph.trials_done() > done_at_cut + 20, 60, f"the run to go on after {host} healed")
    halt = graph.log.first("coordinator", r"halt:", after=cut)
    assert halt is None or halt > healed, f"a halt while {host} was cut off"
    if host.startswith("robot_"):
        # The world (the observer hears it) stepped no more once it paused, and said so. The
        # observer's records are read now, not at the heal: under load its lines come late.
        paused_at = cut + notices["world"] + 0.5
        during = [(t, r) for t, r in graph.observed("/world/status") if paused_at <= t <= healed]
        steps = [int(r["values"]["steps_published"]) for t, r in during]
        assert steps and len(set(steps)) == 1, ("the world stepped while paused", steps)
        assert all(r["values"]["paused"] == "True" for t, r in during), during[-3:]
    return {"host": host, "cut_s": seconds, "at_trials": done_at_cut, "noticed_s": notices, "back_s": backs,
            "setting_s": in_place - cut,
            "healed": healed}


def test_hosts_cut_off_for_5_s_and_30_s_are_noticed_and_the_run_goes_on(network_factory, tmp_path,
                                                                        tmp_path_factory):
    """A learner's, the world's (5 s, 30 s) and the coordinator's host (5 s) cut off in turn."""
    network = network_factory(multicast=True)
    out = tmp_path / "out"
    graph = HostGraph(network, default_commands(out), host_env("subnet", network),
                      log_path=tmp_path / "graph.log").start()
    report = []
    try:
        graph.wait_trials(100, timeout=180)
        for host, seconds in CUTS:
            report.append(_cut_and_heal(graph, network, host, seconds))
        codes = graph.wait(timeout=240)
    finally:
        graph.stop()
    for entry in report:
        print(f"{entry['host']} cut off {entry['cut_s']:.0f} s after {entry['at_trials']} trials (rules set in "
              f"{entry['setting_s']:.2f} s): noticed by "
              + ", ".join(f"{w} in {s:.2f} s" for w, s in entry["noticed_s"].items()) + "; back for "
              + ", ".join(f"{w} {s:.2f} s after the heal" for w, s in entry["back_s"].items()))
    assert codes == {"world": 0, "robot_0/learner": 0, "robot_1/learner": 0, "coordinator": 0}, graph.log.text()
    halted = graph.log.first("coordinator", r"halt:")
    assert halted is not None and halted > report[-1]["healed"]
    for entry in report:
        # Timed from the moment every rule was in place (a loaded machine took up to 3.5 s to set
        # them; the printed times count from before the first one, an upper bound).
        for watcher, seconds in entry["noticed_s"].items():
            assert seconds - entry["setting_s"] < DETECTION_BOUND_S, (watcher, entry)
    summary = read_summary(out)
    assert summary["halt_reason"] == "all_start_states_solved"
    assert abs(summary["v_pi_start"] - summary["v_star_start"]) <= VALUE_BOUND, summary
    # No process restarted: the pauses change nothing, the run is the in-process one.
    local = in_process_run(tmp_path_factory.getbasetemp(), [DEFAULT_GAME, *ROBOT_FILES])
    assert_same_run(out, local)
    assert_counters_agree(graph, summary)
    print(f"halted ({summary['halt_reason']}) after {summary['trials']} trials, V^pi(s0) {summary['v_pi_start']:.5f},"
          f" V*(s0) {summary['v_star_start']:.5f}; the same run as liapq train")


def test_a_coordinator_cut_off_for_good_ends_the_world_and_the_learners(network_factory, tmp_path):
    """The coordinator's host never comes back: the others say so, save, and exit 3 after coordinator_timeout."""
    timeout_s = 5.0
    network = network_factory(multicast=True)
    out = tmp_path / "out"
    graph = HostGraph(network, default_commands(out, peer_params=(f"coordinator_timeout:={timeout_s:g}",)),
                      host_env("subnet", network), log_path=tmp_path / "graph.log").start()
    try:
        graph.wait_trials(100, timeout=180)
        cut = time.time()
        network.cut("coordinator")
        in_place = time.time()
        peers = {name: proc for name, proc in graph.procs.items() if name not in ("coordinator", "observer")}
        graph.wait_for(lambda: all(proc.poll() is not None for proc in peers.values()), 60,
                       "the world and the learners to give up on the coordinator", coordinator_may_exit=True)
        ended = time.time() - cut
        codes = {name: proc.poll() for name, proc in peers.items()}
        notices = {name: graph.log.first(name, _COORDINATOR_GONE, after=cut) for name in peers}
    finally:
        graph.stop()
    assert codes == {"world": 3, "robot_0/learner": 3, "robot_1/learner": 3}, graph.log.text()
    for name, when in notices.items():
        assert when is not None and when - in_place < DETECTION_BOUND_S, (name, notices, cut, in_place)
        assert graph.log.first(name, r"missing for .* \(coordinator_timeout\): exiting with status 3") is not None
    for j in (0, 1):        # what they learned is kept (the last checkpoint, or the one saved at the exit)
        assert (out / f"robot_{j}_tables.npz").is_file(), graph.log.text(f"robot_{j}/learner")
    assert ended < timeout_s + DETECTION_BOUND_S + 5.0, ended
    print("coordinator cut off for good: noticed in "
          + ", ".join(f"{name} {when - cut:.2f} s" for name, when in notices.items())
          + f"; the world and both learners saved and exited 3 within {ended:.1f} s "
            f"(coordinator_timeout {timeout_s:g} s)")
