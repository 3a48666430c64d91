"""
The graph over real network links: one Linux network namespace per host, on one bridge.

Every node runs on its own "host": a network namespace with its own veth link into a
Linux bridge, its own IPv4 address on one private subnet (10.231.0.0/24 by default), its
own hostname and its own ``/dev/shm`` (so Fast DDS cannot take the shared-memory shortcut
that two processes of one real machine would take), multicast enabled. The nodes talk to
each other only through the bridge, as they would between robots; packet loss and
partitions are made with ``iptables`` inside a host's namespace (``tc netem`` is not
needed). Needs root, iproute2 and, for faults, iptables. Stdlib only; nothing of ROS is
imported here.

    sudo python -m liapq_ros.multihost run                       # the default scenario, one host per node
    sudo python -m liapq_ros.multihost run --discovery static --loss 0.05 --max-trials 500 --out /tmp/mh
    sudo python -m liapq_ros.multihost cleanup                   # remove what a killed run left

What a user types on each real machine is :func:`machine_commands` (docs/multi_machine.md
shows it, and the tests run exactly it, one namespace per machine).
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

__all__ = ["DISCOVERY_MODES", "HOSTS", "SUBNET", "Host", "MachineCommand", "MultihostError", "VirtualNetwork",
           "cleanup_leftovers", "discovery_environment", "export_line", "graph_on_hosts", "machine_commands", "main",
           "missing_tools"]

#: The hosts of the two-robot graph: one per node.
HOSTS = ("world", "robot_0", "robot_1", "coordinator")
#: The private subnet of the virtual network (a /24): host i gets .(i + 1).
SUBNET = "10.231.0"
#: How the machines find each other (docs/multi_machine.md).
DISCOVERY_MODES = ("subnet", "static", "localhost")

#: Names of everything created carry this prefix and the creating process id, so that a
#: later run can remove what a killed one left (cleanup_leftovers) and two runs never clash.
NETNS_PREFIX = "liapq-"
LINK_PREFIX = "lq"
_NETNS_RE = re.compile(rf"^{NETNS_PREFIX}(\d+)([a-z])-")
_LINK_RE = re.compile(rf"^{LINK_PREFIX}[bv](\d+)([a-z])")

_counter_lock = threading.Lock()
_counter = 0


class MultihostError(RuntimeError):
    """The virtual network could not be set up (not root, a tool missing, a command failed)."""


def missing_tools(faults: bool = True) -> list[str]:
    """
    Say what keeps this process from building the network (an empty list: nothing).

    Returns human-readable reasons: not root, ``ip`` (iproute2) or ``iptables`` missing.
    """
    reasons = []
    if os.geteuid() != 0:
        reasons.append(f"not root (euid {os.geteuid()}): network namespaces need root")
    if shutil.which("ip") is None:
        reasons.append("the 'ip' command (iproute2) is not installed")
    if faults and shutil.which("iptables") is None:
        reasons.append("the 'iptables' command is not installed (Debian: apt-get install -y iptables)")
    if shutil.which("bridge") is None:
        reasons.append("the 'bridge' command (iproute2) is not installed")
    for tool in ("unshare", "mount", "hostname"):
        if shutil.which(tool) is None:
            reasons.append(f"the '{tool}' command (util-linux) is not installed")
    return reasons


def _run(argv: Sequence[str], check: bool = True) -> subprocess.CompletedProcess:
    result = subprocess.run(list(argv), capture_output=True, text=True)
    if check and result.returncode != 0:
        raise MultihostError(f"{shlex.join(argv)} failed ({result.returncode}): "
                             f"{(result.stderr or result.stdout).strip()}")
    return result


@dataclass(frozen=True)
class Host:
    """One machine of the virtual network."""

    name: str
    netns: str          # its network namespace
    address: str        # its IPv4 address on the subnet
    link: str           # the bridge side of its veth pair (in the root namespace)


class VirtualNetwork:
    """
    Network namespaces, one per host, each with a veth into one bridge; faults by iptables.

    Use as a context manager (or :meth:`create` / :meth:`destroy`): the namespaces and
    links go away on exit, also when the body raises or is interrupted. Names carry this
    process's id and a letter (``liapq-<pid><c>-<host>``, bridge ``lqb<pid><c>``, veths
    ``lqv<pid><c><i>``), so runs do not clash and leftovers of dead runs can be found.
    """

    def __init__(self, hosts: Iterable[str] = HOSTS, subnet: str = SUBNET, multicast: bool = True):
        global _counter
        names = list(hosts)
        if not 1 <= len(names) <= 9:
            raise ValueError("between 1 and 9 hosts")
        with _counter_lock:
            letter = "abcdefghijklmnopqrstuvwxyz"[_counter % 26]
            _counter += 1
        self.tag = f"{os.getpid()}{letter}"
        self.bridge = f"{LINK_PREFIX}b{self.tag}"
        self.hosts = {name: Host(name, f"{NETNS_PREFIX}{self.tag}-{name}", f"{subnet}.{i + 1}",
                                 f"{LINK_PREFIX}v{self.tag}{i}")
                      for i, name in enumerate(names)}
        self.subnet = subnet
        self.multicast = multicast
        self.created = False
        self._cuts_prepared = False

    # -- lifecycle ---------------------------------------------------------------------
    def create(self) -> "VirtualNetwork":
        """Build the bridge, the namespaces and their links; undone if a step fails."""
        reasons = missing_tools(faults=False)
        if reasons:
            raise MultihostError("; ".join(reasons))
        self.created = True
        try:
            _run(["ip", "link", "add", self.bridge, "type", "bridge"])
            _run(["ip", "link", "set", self.bridge, "up"])
            for host in self.hosts.values():
                _run(["ip", "netns", "add", host.netns])
                # IPv4 only (as Fast DDS's default transport): no IPv6 neighbour chatter on the links.
                _run(["ip", "netns", "exec", host.netns, "sh", "-c",
                      "echo 1 > /proc/sys/net/ipv6/conf/all/disable_ipv6; "
                      "echo 1 > /proc/sys/net/ipv6/conf/default/disable_ipv6"], check=False)
                _run(["ip", "link", "add", host.link, "type", "veth", "peer", "name", "eth0", "netns", host.netns])
                _run(["ip", "link", "set", host.link, "master", self.bridge, "up"])
                ns = ["ip", "-n", host.netns]
                _run([*ns, "addr", "add", f"{host.address}/24", "dev", "eth0"])
                _run([*ns, "link", "set", "eth0", "multicast", "on", "up"])
                _run([*ns, "link", "set", "lo", "up"])
            self.set_multicast(self.multicast)
        except BaseException:
            self.destroy()
            raise
        return self

    def destroy(self) -> None:
        """Remove every namespace and link of this network (what exists of them)."""
        if not self.created:
            return
        for host in self.hosts.values():
            _run(["ip", "link", "del", host.link], check=False)      # takes the peer with it
            _run(["ip", "netns", "del", host.netns], check=False)
        _run(["ip", "link", "del", self.bridge], check=False)
        self.created = False
        self._cuts_prepared = False

    def __enter__(self) -> "VirtualNetwork":
        return self.create()

    def __exit__(self, *_exc) -> None:
        self.destroy()

    # -- hosts -------------------------------------------------------------------------
    def address(self, host: str) -> str:
        return self.hosts[host].address

    def addresses(self) -> list[str]:
        return [h.address for h in self.hosts.values()]

    def in_host(self, host: str, argv: Sequence[str]) -> list[str]:
        """
        ``argv`` run on ``host``: in its namespace, with its own hostname and /dev/shm.

        ``ip netns exec`` gives the command a mount namespace of its own, so the private
        ``/dev/shm`` (a tmpfs) is seen by that command and its children only.
        """
        h = self.hosts[host]
        script = 'mount -t tmpfs -o size=256m,mode=1777 liapq-shm /dev/shm && hostname "$0" && exec "$@"'
        hostname = f"{host.replace('_', '-')}-{self.tag}"       # no '_' in a hostname
        return ["ip", "netns", "exec", h.netns, "unshare", "--uts", "sh", "-c", script, hostname, *argv]

    # -- the links ---------------------------------------------------------------------
    def set_multicast(self, enabled: bool) -> None:
        """
        Let the bridge forward multicast (IP multicast discovery) or not.

        Off: no bridge port floods multicast (``bridge link set ... mcast_flood off``) and
        the bridge's multicast snooping is off, so no group a host joins is forwarded
        either; unicast goes on as before.
        """
        _run(["ip", "link", "set", self.bridge, "type", "bridge", "mcast_snooping", "0"])
        flag = "on" if enabled else "off"
        for host in self.hosts.values():
            _run(["bridge", "link", "set", "dev", host.link, "mcast_flood", flag])
        self.multicast = enabled

    #: What iptables says when a chain or rule is not there (an answer, not a failure).
    _ABSENT = ("No chain/target/match by that name", "does a matching rule exist", "Chain already exists")

    def _iptables(self, host: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        """Run iptables in ``host``; a failure that is not an answer (above) is tried again (a loaded machine)."""
        argv = ["ip", "netns", "exec", self.hosts[host].netns, "iptables", "-w", *args]
        for _attempt in range(5):
            result = _run(argv, check=False)
            if result.returncode == 0 or any(text in result.stderr for text in self._ABSENT):
                break
            time.sleep(0.2)
        if check and result.returncode != 0:
            raise MultihostError(f"{shlex.join(argv)} failed ({result.returncode}): {result.stderr.strip()}")
        return result

    def _chain(self, host: str, chain: str, hooks: Sequence[tuple[str, str]], first: bool = False,
               create_only: bool = False) -> None:
        """
        Make ``chain`` exist in ``host``, jumped to from ``hooks`` (``first``: before the rest).

        An existing chain is emptied, unless ``create_only``.
        """
        if shutil.which("iptables") is None:
            raise MultihostError("the 'iptables' command is not installed (Debian: apt-get install -y iptables)")
        if self._iptables(host, "-n", "-L", chain, check=False).returncode != 0:
            self._iptables(host, "-N", chain)
            for builtin, iface_opt in hooks:
                where = ["-I", builtin, "1"] if first else ["-A", builtin]
                self._iptables(host, *where, iface_opt, "eth0", "-j", chain)
        elif not create_only:
            self._iptables(host, "-F", chain)

    def set_loss(self, probability: float, hosts: Iterable[str] | None = None) -> None:
        """
        Drop each packet arriving on a host's link with ``probability`` (0: no loss).

        One rule in the host's INPUT path (``iptables -m statistic --mode random``), so a
        packet between two hosts is dropped with that probability exactly once; traffic
        inside a host (loopback) is untouched.
        """
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"loss probability {probability} is not in [0, 1]")
        for host in (self.hosts if hosts is None else hosts):
            self._chain(host, "LIAPQ_LOSS", [("INPUT", "-i")])
            if probability > 0:
                self._iptables(host, "-A", "LIAPQ_LOSS", "-m", "statistic", "--mode", "random",
                               "--probability", f"{probability:.6f}", "-j", "DROP")

    def _in_every_host(self, scripts: dict[str, str]) -> None:
        """
        Run a shell script of iptables commands in each host at the same time; retry failed ones.

        A partition must begin and end on every link at once: one process per host, all
        started together, so the rules of all hosts change within one process start of each
        other (not one after the other, a second or more on a loaded machine). Every script
        must be safe to run twice.
        """
        if shutil.which("iptables") is None:
            raise MultihostError("the 'iptables' command is not installed (Debian: apt-get install -y iptables)")
        pending = dict(scripts)
        for _attempt in range(5):
            procs = {host: subprocess.Popen(["ip", "netns", "exec", self.hosts[host].netns, "sh", "-c", script],
                                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                     for host, script in pending.items()}
            failed = {}
            for host, proc in procs.items():
                _out, err = proc.communicate()
                if proc.returncode != 0:
                    failed[host] = err.strip()
            pending = {host: pending[host] for host in failed}
            if not pending:
                return
            time.sleep(0.2)
        raise MultihostError("iptables failed on " + "; ".join(f"{h}: {e}" for h, e in failed.items()))

    def _cut_chain(self, host: str) -> str:
        """Return the chain, in every host, that holds the partition of ``host`` (empty: not cut)."""
        return f"LIAPQ_CUT_{list(self.hosts).index(host)}"

    def _prepare_cuts(self) -> None:
        """Give every host an (empty) partition chain per host, jumped to from its INPUT, once."""
        if self._cuts_prepared:
            return
        lines = []
        for other in self.hosts:
            chain = self._cut_chain(other)
            lines.append(f"{{ iptables -w -n -L {chain} >/dev/null 2>&1 || iptables -w -N {chain}; }}")
            lines.append(f"{{ iptables -w -C INPUT -i eth0 -j {chain} 2>/dev/null || "
                         f"iptables -w -A INPUT -i eth0 -j {chain}; }}")
        self._in_every_host({host: " && ".join(lines) for host in self.hosts})
        self._cuts_prepared = True

    def cut(self, host: str) -> None:
        """
        Partition ``host``: nothing it sends arrives anywhere, nothing arrives at it.

        As with a pulled cable its own sends still succeed (an ``OUTPUT`` drop would fail
        them with EPERM): the rules drop what arrives on its link, and what comes from its
        address on every other host's link, all hosts' rules set at the same moment. Each
        host keeps them in a chain per cut host, which :meth:`heal` empties.
        """
        self._prepare_cuts()
        address = self.hosts[host].address
        chain = self._cut_chain(host)
        scripts = {}
        for name in self.hosts:
            rule = "-j DROP" if name == host else f"-s {address} -j DROP"
            scripts[name] = f"iptables -w -F {chain} && iptables -w -A {chain} {rule}"
        self._in_every_host(scripts)

    def heal(self, host: str) -> None:
        """End the partition of ``host`` on every link at once (other partitions stay); fails if a rule is left."""
        self._prepare_cuts()
        chain = self._cut_chain(host)
        self._in_every_host({name: f"iptables -w -F {chain}" for name in self.hosts})
        left = [name for name in self.hosts if self.cut_rules(name, host)]
        if left:
            raise MultihostError(f"the partition of {host} is still in place on {', '.join(left)}")

    def cut_rules(self, on: str, host: str) -> int:
        """Count the rules of the partition of ``host`` that host ``on`` holds (0 once healed)."""
        result = self._iptables(on, "-n", "-L", self._cut_chain(host), check=False)
        if result.returncode != 0:
            if "No chain" in result.stderr:
                return 0
            raise MultihostError(f"cannot list the partition rules on {on}: {result.stderr.strip()}")
        return sum(1 for line in result.stdout.splitlines()[2:] if line.split())

    def dropped(self, host: str) -> dict[str, int]:
        """Packets dropped so far on ``host`` by the loss rule and the partition rule."""
        counts = {"loss": 0, "cut": 0}
        chains = [("LIAPQ_LOSS", "loss")] + [(self._cut_chain(name), "cut") for name in self.hosts]
        for chain, key in chains:
            result = self._iptables(host, "-n", "-v", "-x", "-L", chain, check=False)
            for line in result.stdout.splitlines()[2:]:
                fields = line.split()
                if len(fields) >= 3 and fields[2] == "DROP":
                    counts[key] += int(fields[0])
        return counts

    def count_udp(self, hosts: Iterable[str] | None = None) -> None:
        """Count the UDP packets arriving on each host's link from now on (see :meth:`udp_received`)."""
        for host in (self.hosts if hosts is None else hosts):
            self._chain(host, "LIAPQ_COUNT", [("INPUT", "-i")], first=True)
            self._iptables(host, "-A", "LIAPQ_COUNT", "-p", "udp", "-j", "RETURN")

    def udp_received(self, host: str) -> int:
        """UDP packets that arrived on ``host``'s link since :meth:`count_udp` (before any drop)."""
        result = self._iptables(host, "-n", "-v", "-x", "-L", "LIAPQ_COUNT")
        return sum(int(line.split()[0]) for line in result.stdout.splitlines()[2:] if line.split())

    def received(self, host: str) -> int:
        """Packets that arrived on ``host``'s link (the kernel's counter of its eth0)."""
        path = "/sys/class/net/eth0/statistics/rx_packets"
        result = _run(["ip", "netns", "exec", self.hosts[host].netns, "cat", path])
        return int(result.stdout.strip())


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def cleanup_leftovers(all_runs: bool = False) -> list[str]:
    """
    Remove the namespaces and links of runs whose process is gone (``all_runs``: of all).

    Returns what was removed. Runs of live processes (another test run on this machine)
    are left alone unless ``all_runs``.
    """
    removed = []
    if shutil.which("ip") is None or os.geteuid() != 0:
        return removed
    own = str(os.getpid())
    names = [line.split()[0] for line in _run(["ip", "netns", "list"], check=False).stdout.splitlines() if line]
    for name in names:
        match = _NETNS_RE.match(name)
        if match and (all_runs or (match.group(1) != own and not _pid_alive(int(match.group(1))))):
            _run(["ip", "netns", "del", name], check=False)
            removed.append(name)
    links = _run(["ip", "-o", "link", "show"], check=False).stdout.splitlines()
    for line in links:
        parts = line.split(":")
        if len(parts) < 2:
            continue
        name = parts[1].strip().split("@")[0]
        match = _LINK_RE.match(name)
        if match and (all_runs or (match.group(1) != own and not _pid_alive(int(match.group(1))))):
            _run(["ip", "link", "del", name], check=False)
            removed.append(name)
    return removed


# ----------------------------------------------------------------------------------------
# What runs on each machine
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MachineCommand:
    """The node a machine runs: its executable and ROS arguments (no environment)."""

    host: str               # the machine ("world", "robot_<j>", "coordinator")
    node: str               # the node's name in the launcher's log prefix
    executable: str         # the console script: world, learner, coordinator
    ros_args: tuple[str, ...] = field(default_factory=tuple)

    @property
    def argv(self) -> list[str]:
        return [self.executable, "--ros-args", *self.ros_args]

    def shell(self) -> str:
        return shlex.join(self.argv)


def machine_commands(game_files: Sequence[str], num_robots: int = 2, *, robot_files: Sequence[str] | None = None,
                     coordinator_files: Sequence[str] = (), coordinator_params: Sequence[str] = (),
                     learner_params: Sequence[str] = (), world_params: Sequence[str] = ()) -> list[MachineCommand]:
    """
    Give what each machine runs: the same game file(s) everywhere, its own file(s) after them.

    ``robot_files[j]`` is robot j's own file (default none), ``coordinator_files`` the
    coordinator's; ``coordinator_params``, ``learner_params`` and ``world_params`` are
    ``NAME:=VALUE`` given with ``-p`` (for example ``output_dir:=/tmp/liapq``). A ``-p`` value counts for the
    node only where none of its files sets the name in the node's own section.
    """
    common: list[str] = []
    for path in game_files:
        common += ["--params-file", str(path)]
    world = list(common)
    for assignment in world_params:
        world += ["-p", assignment]
    commands = [MachineCommand("world", "world", "world", tuple(world))]
    for j in range(num_robots):
        own = ["--params-file", str(robot_files[j])] if robot_files else []
        for assignment in learner_params:
            own += ["-p", assignment]
        commands.append(MachineCommand(f"robot_{j}", f"robot_{j}/learner", "learner",
                                       ("-r", f"__ns:=/robot_{j}", *common, *own)))
    coordinator = list(common)
    for path in coordinator_files:
        coordinator += ["--params-file", str(path)]
    for assignment in coordinator_params:
        coordinator += ["-p", assignment]
    commands.append(MachineCommand("coordinator", "coordinator", "coordinator", tuple(coordinator)))
    return commands


def discovery_environment(mode: str, domain_id: int, peers: Sequence[str] = ()) -> dict[str, str]:
    """
    Give the environment every machine sets for a discovery ``mode`` (DISCOVERY_MODES).

    ``subnet``: multicast discovery on the subnet. ``static``: no multicast; every
    machine lists the others' addresses in ``ROS_STATIC_PEERS`` (and keeps automatic
    discovery to itself). ``localhost``: the nodes' default, which does not reach other
    machines.
    """
    env = {"ROS_DOMAIN_ID": str(domain_id)}
    if mode == "subnet":
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
    elif mode == "static":
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        env["ROS_STATIC_PEERS"] = ";".join(peers)
    elif mode == "localhost":
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    else:
        raise ValueError(f"discovery mode {mode!r} is not one of {', '.join(DISCOVERY_MODES)}")
    return env


def export_line(env: dict[str, str]) -> str:
    """Return the shell line that sets ``env`` (as docs/multi_machine.md shows it)."""
    return "export " + " ".join(f"{key}={shlex.quote(value)}" for key, value in env.items())


def resolve_executable(name: str) -> list[str]:
    """Return the console script ``name`` of this interpreter's environment, else ``python -m``."""
    candidate = Path(sys.executable).parent / name
    if candidate.is_file() and os.access(candidate, os.X_OK):
        return [str(candidate)]
    return [sys.executable, "-m", "liapq_ros.nodes", name]


def graph_on_hosts(network: VirtualNetwork, commands: Sequence[MachineCommand]) -> list[tuple[str, list[str]]]:
    """Return the launcher's (name, argv) pairs: each machine's command inside its host."""
    out = []
    for command in commands:
        argv = resolve_executable(command.executable) + ["--ros-args", *command.ros_args]
        out.append((command.node, network.in_host(command.host, argv)))
    return out


# ----------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------
def _cmd_run(args) -> int:
    import json

    from .core.scenario import default_parameter_files
    from .launcher import run_graph

    reasons = missing_tools(faults=args.loss > 0)
    if reasons:
        print(f"liapq multihost: error: {'; '.join(reasons)}", file=sys.stderr)
        return 2
    # SIGTERM outside the graph's run (which handles it itself) still removes the network.
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    cleanup_leftovers()
    defaults = [str(p) for p in default_parameter_files()]
    game = [str(Path(f).resolve()) for f in args.params_file] or [defaults[0]]
    robot_files = defaults[1:3] if not args.params_file else None
    # coordinator.yaml's own max_trials would win over a -p: with a budget, go without it.
    coordinator_files = [defaults[3]] if not args.params_file and not args.max_trials else []
    out = Path(args.out or tempfile.mkdtemp(prefix="liapq-multihost-")).resolve()
    out.mkdir(parents=True, exist_ok=True)
    params = [f"output_dir:={out}"] + ([f"max_trials:={args.max_trials}"] if args.max_trials else [])
    commands = machine_commands(game, 2, robot_files=robot_files, coordinator_files=coordinator_files,
                                coordinator_params=params, learner_params=[f"output_dir:={out}"])
    with VirtualNetwork(multicast=args.discovery == "subnet") as network:
        env = {k: v for k, v in os.environ.items() if k not in ("ROS_STATIC_PEERS", "ROS_LOCALHOST_ONLY")}
        env.update(discovery_environment(args.discovery, args.domain, network.addresses()))
        if args.loss > 0:
            network.set_loss(args.loss)
        for host in network.hosts.values():
            print(f"[multihost] {host.name}: {host.address} (netns {host.netns})", file=sys.stderr)
        code = run_graph(graph_on_hosts(network, commands), env, wait_for="coordinator",
                         timeout=args.timeout or None)
        if args.loss > 0:
            for name in network.hosts:
                print(f"[multihost] {name}: {network.dropped(name)['loss']} packets dropped", file=sys.stderr)
    summary = out / "summary.json"
    if code == 0 and summary.is_file():
        print(json.dumps(json.loads(summary.read_text())))
        print(f"results in {out}", file=sys.stderr)
    return code


def _exit_on_sigterm(signum, _frame):
    raise SystemExit(128 + signum)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m liapq_ros.multihost",
                                     description="Run the graph with one network namespace per node (root).")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="build the network, run the graph to its halt, tear it down")
    run.add_argument("--discovery", choices=DISCOVERY_MODES, default="subnet")
    run.add_argument("--loss", type=float, default=0.0, help="packet loss on every host's link, 0-1")
    run.add_argument("--params-file", action="append", default=[], metavar="FILE",
                     help="game file(s) for every node (default: the package's default scenario)")
    run.add_argument("--max-trials", type=int, default=0, metavar="N", help="trial budget (0: to the halt)")
    run.add_argument("--domain", type=int, default=42, help="ROS_DOMAIN_ID (default 42)")
    run.add_argument("--out", metavar="DIR", help="result directory (default: a new temporary one)")
    run.add_argument("--timeout", type=float, default=0.0, help="give up after this many seconds (0: never)")
    sub.add_parser("cleanup", help="remove namespaces and links left by runs that were killed")
    args = parser.parse_args(argv)
    if args.command == "cleanup":
        for name in cleanup_leftovers():
            print(f"removed {name}")
        return 0
    if not 0.0 <= args.loss <= 1.0:
        parser.exit(2, f"{parser.prog}: error: --loss must be in [0, 1], got {args.loss}\n")
    if args.max_trials < 0:
        parser.exit(2, f"{parser.prog}: error: --max-trials must be >= 0, got {args.max_trials}\n")
    if not 0 <= args.domain <= 232:
        parser.exit(2, f"{parser.prog}: error: --domain must be in 0-232, got {args.domain}\n")
    return _cmd_run(args)


if __name__ == "__main__":
    sys.exit(main())
