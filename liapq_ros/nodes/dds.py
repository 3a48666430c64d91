"""
The DDS environment of a node process: discovery range, Fast DDS profile, security.

Set before ``rclpy.init`` by :func:`liapq_ros.nodes.runtime.run_node`; each respects what
the user set in the environment (docs/reliability.md, "Isolation, multiple machines,
security").
"""

from __future__ import annotations

import os


def default_discovery_range() -> None:
    """Keep discovery on this machine unless the user chose otherwise (docs/reliability.md: several machines)."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


#: How fast a reliable writer repairs a lost message (Fast DDS 2.14's defaults: a
#: heartbeat every 3 s, 5 ms before a NACK is answered, 5 ms before a heartbeat is). A
#: reliable reader learns of a loss only from the writer's heartbeat and delivers nothing
#: after the gap until it is repaired, and the lock step waits for every repair: with 5%
#: loss on every link of a graph spread over hosts the defaults made 1.2 steps/s instead
#: of ~350 (issue 14). A heartbeat every 2 ms, answered at once, repairs within a few ms
#: (benchmarks/bench_multihost.py, docs/multi_machine.md). A writer heartbeats only while
#: a reader has not acknowledged everything.
HEARTBEAT_PERIOD_NS = 2_000_000
#: The same on one machine (the loopback, where a message is lost only when a socket's
#: buffer overflows): a 2 ms heartbeat made the graph's lock step 10-15% slower there (the
#: writers' event threads rearm it at every write; docs/benchmarks.md), 100 ms costs nothing
#: measurable and still repairs a loss ten times sooner than the protocol's own resend (1 s).
LOCALHOST_HEARTBEAT_PERIOD_NS = 100_000_000


def _duration(ns: int) -> str:
    return f"<sec>{ns // 10**9}</sec><nanosec>{ns % 10**9}</nanosec>"


#: Initial peers on the loopback: the discovery ports of this many participant ids are
#: announced to (Fast DDS's default is 4; a graph and its observers have more processes).
LOCALHOST_PEER_IDS = 32


def fastdds_profile(heartbeat_period_ns: int | None = HEARTBEAT_PERIOD_NS, localhost_udp: bool = False) -> str:
    """
    Return the Fast DDS XML profile of the nodes (``heartbeat_period_ns`` None: Fast DDS's repair timing).

    Participant discovery: announce every 0.5 s (default 3 s) and drop a silent participant
    after 5 s (default 20 s). A node that misses the first announcements of a peer (it
    happens on a loaded machine) then finds it within 0.5 s, not 3 s; the endpoints of a
    killed process leave the matched counts after 5 s. Every data writer and reader
    repairs losses fast: a heartbeat every ``heartbeat_period_ns``, answered without delay
    (the nodes: :data:`HEARTBEAT_PERIOD_NS` across machines, :data:`LOCALHOST_HEARTBEAT_PERIOD_NS`
    on one).

    The only transport is UDPv4: not Fast DDS's shared memory, which it would otherwise use
    between the processes of one machine (:func:`default_fastdds_profile` says why).
    ``localhost_udp``: what ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` does (UDP on
    127.0.0.1 only, no multicast, the loopback as initial peer) without the shared-memory
    transport rmw_fastrtps adds to it.
    """
    limits, peers = "", ""
    if localhost_udp:
        limits = f"""
      <maxInitialPeersRange>{LOCALHOST_PEER_IDS}</maxInitialPeersRange>
      <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>"""
        peers = """
        <metatrafficUnicastLocatorList><locator/></metatrafficUnicastLocatorList>
        <initialPeersList><locator><udpv4><address>127.0.0.1</address></udpv4></locator></initialPeersList>"""
    transports = f"""
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>liapq_ros_udp</transport_id>
      <type>UDPv4</type>{limits}
    </transport_descriptor>
  </transport_descriptors>"""
    only_udp = """
      <userTransports><transport_id>liapq_ros_udp</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>"""
    repair = ""
    if heartbeat_period_ns is not None:
        repair = f"""
  <data_writer profile_name="liapq_ros_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod>{_duration(heartbeat_period_ns)}</heartbeatPeriod>
      <nackResponseDelay>{_duration(0)}</nackResponseDelay>
    </times>
  </data_writer>
  <data_reader profile_name="liapq_ros_reader" is_default_profile="true">
    <times>
      <heartbeatResponseDelay>{_duration(0)}</heartbeatResponseDelay>
    </times>
  </data_reader>"""
    return f"""<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">{transports}
  <participant profile_name="liapq_ros_discovery" is_default_profile="true">
    <rtps>{only_udp}
      <builtin>
        <discovery_config>
          <leaseDuration><sec>5</sec></leaseDuration>
          <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
        </discovery_config>{peers}
      </builtin>
    </rtps>
  </participant>{repair}
</profiles>
"""


#: What :func:`default_fastdds_profile` gives the nodes: beyond this machine, and on it.
FASTDDS_PROFILE = fastdds_profile()
FASTDDS_LOCALHOST_PROFILE = fastdds_profile(LOCALHOST_HEARTBEAT_PERIOD_NS, localhost_udp=True)


def default_fastdds_profile() -> None:
    """
    Use :data:`FASTDDS_PROFILE` unless the user gave Fast DDS a profile or another RMW.

    Both profiles leave out Fast DDS's shared-memory transport: a process SIGKILLed while it
    used a peer's shared-memory port could leave that peer, or the process restarted in its
    place, deaf for good (Fast DDS 2.14, eProsima/Fast-DDS#5053; docs/reliability.md,
    "Crashes and shared memory"). With ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (the
    nodes' default) and no ``ROS_STATIC_PEERS``, rmw_fastrtps would add that transport
    whatever the profile says, so the nodes take :data:`FASTDDS_LOCALHOST_PROFILE` and the
    range becomes ``SYSTEM_DEFAULT`` (rmw then leaves the transports to the profile); the
    profile does what LOCALHOST does, over UDP: 127.0.0.1 only, no multicast, the loopback
    as initial peer. (LOCALHOST with static peers keeps rmw's transports.)

    Fast DDS 2.x reads profiles only from a file named by FASTRTPS_DEFAULT_PROFILES_FILE,
    so the profile is written once to the temporary directory (named by its content).
    """
    import hashlib
    import tempfile

    if os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE") or os.environ.get("FASTDDS_DEFAULT_PROFILES_FILE"):
        return
    if os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") not in ("", "rmw_fastrtps_cpp"):
        return
    localhost = (os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "").strip().upper() == "LOCALHOST"
                 and not os.environ.get("ROS_STATIC_PEERS", "").strip())
    profile = FASTDDS_LOCALHOST_PROFILE if localhost else FASTDDS_PROFILE
    digest = hashlib.sha256(profile.encode()).hexdigest()[:12]
    path = os.path.join(tempfile.gettempdir(), f"liapq_ros_fastdds_{digest}.xml")
    if not os.path.isfile(path):
        try:
            fd, tmp = tempfile.mkstemp(prefix=".liapq_ros_fastdds_", suffix=".xml", dir=tempfile.gettempdir())
            with os.fdopen(fd, "w") as handle:
                handle.write(profile)
            os.chmod(tmp, 0o644)        # other users' nodes read the same file
            os.replace(tmp, path)
        except OSError:
            return      # no profile: Fast DDS defaults
    os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = path
    if localhost:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"


def security_requested() -> str | None:
    """Return the DDS security the environment asks for (``ROS_SECURITY_*``), or None."""
    if os.environ.get("ROS_SECURITY_ENABLE", "").strip().lower() != "true":
        return None
    return os.environ.get("ROS_SECURITY_STRATEGY", "Permissive").strip() or "Permissive"


def ros_start_error(exc: Exception) -> str:
    """One line for an error of rcl while starting (init, node creation)."""
    text = " ".join(str(exc).split())
    strategy = security_requested()
    if strategy is not None:
        return (f"ROS_SECURITY_ENABLE=true (ROS_SECURITY_STRATEGY={strategy}) asks for DDS security, which "
                f"could not be set up (this ROS build from PyPI wheels has no SROS2 / Fast DDS security "
                f"libraries); refusing to run unprotected. rcl said: {text}")
    return f"ROS could not start: {text}"
