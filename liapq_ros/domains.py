"""
ROS domains a graph can have to itself: held under a file lock, and not in use on this machine.

DDS participants of one ``ROS_DOMAIN_ID`` find each other; two graphs on one domain mix
their messages (two ``liapq launch`` runs at once would change each other's results). A
process that wants a domain of its own takes one with :func:`reserve_domain`:

* an exclusive ``flock`` on ``<tmp>/liapq_ros_domains/<domain>.lock``, held until the
  process releases it or exits (also by SIGKILL: the kernel drops the lock), so no two
  ``liapq launch`` runs or test runs on this machine take the same domain;
* and only a domain that no process on this machine uses yet, seen from its UDP ports:
  every DDS participant (Fast DDS, Cyclone DDS: the RTPS well-known ports) of domain d
  binds ports in ``7400 + 250 d ... 7400 + 250 d + 249`` (a graph started by hand, a
  ``ros2 topic echo``). Ports in the kernel's ephemeral range (32768-60999 by default,
  domains above 100) say nothing: any program's socket may have one, so only the lock
  counts there.

Stdlib only, no ROS import.
"""

from __future__ import annotations

import random
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Iterable

#: The domains ``liapq launch`` picks from when none is asked for. 0 is everybody's default;
#: above 100 the RTPS ports of a domain (7400 + 250 d) meet Linux's ephemeral port range
#: (32768-60999), where any program's socket could be taken for a participant.
LAUNCH_DOMAINS = range(1, 101)
#: Every valid ROS_DOMAIN_ID (Fast DDS: 0-232 on Linux).
MAX_DOMAIN_ID = 232

RTPS_PORT_BASE = 7400
RTPS_DOMAIN_GAIN = 250


#: The lock directory's name: the one the test suite used before ``liapq launch`` locked
#: domains too, so that test runs of older checkouts on this machine see these locks.
LOCK_DIRECTORY_NAME = "liapq_ros_test_domains"


def lock_directory() -> Path:
    """Return where the domain locks live: one directory for the whole machine (all users)."""
    directory = Path(tempfile.gettempdir()) / LOCK_DIRECTORY_NAME
    directory.mkdir(exist_ok=True)
    try:
        directory.chmod(0o1777)     # other users' runs lock here too (sticky, like /tmp)
    except OSError:
        pass
    return directory


def udp_ports_in_use() -> set[int]:
    """Local ports of every UDP socket of this network namespace (``/proc/net/udp*``)."""
    ports: set[int] = set()
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            with open(table) as handle:
                next(handle, None)
                for line in handle:
                    fields = line.split()
                    if len(fields) > 1 and ":" in fields[1]:
                        ports.add(int(fields[1].rsplit(":", 1)[1], 16))
        except (OSError, ValueError):
            continue
    return ports


def domain_ports(domain: int) -> range:
    """Return the UDP ports the RTPS participants of ``domain`` bind (discovery and user traffic)."""
    first = RTPS_PORT_BASE + RTPS_DOMAIN_GAIN * domain
    return range(first, first + RTPS_DOMAIN_GAIN)


def ephemeral_port_range() -> tuple[int, int]:
    """Return the kernel's range of ports for sockets bound without one (Linux's default if unknown)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as handle:
            low, high = (int(x) for x in handle.read().split())
        return low, high
    except (OSError, ValueError):
        return 32768, 60999


def domain_in_use(domain: int, ports: set[int] | None = None) -> bool:
    """
    Tell whether some process on this machine has a DDS participant on ``domain``.

    Only the domain's ports outside the ephemeral range are looked at (inside it, a bound
    port may be any program's), so for domains above 100 this is always False.
    """
    ports = udp_ports_in_use() if ports is None else ports
    low, high = ephemeral_port_range()
    return any(port in ports for port in domain_ports(domain) if not low <= port <= high)


@dataclass
class DomainReservation:
    """A domain held by this process: the lock is released by :meth:`release` or at exit."""

    domain: int
    handle: IO[str] | None = field(default=None, repr=False)

    def release(self) -> None:
        if self.handle is not None:
            self.handle.close()     # closing the file drops the flock
            self.handle = None

    def __enter__(self) -> "DomainReservation":
        return self

    def __exit__(self, *_exc) -> None:
        self.release()


class NoFreeDomain(RuntimeError):
    """Every candidate domain is held by another run or in use on this machine."""


def reserve_domain(candidates: Iterable[int], skip: Iterable[int] = (), check_ports: bool = True,
                   shuffle: bool = True) -> DomainReservation:
    """
    Take one domain of ``candidates`` that nobody on this machine holds or uses.

    ``skip``: domains not to take (the caller's own). The candidates are tried in random
    order (so two runs starting together rarely race for the same lock), and each under
    a non-blocking exclusive ``flock``. Raises :class:`NoFreeDomain`.
    """
    import fcntl

    order = [d for d in candidates if d not in set(skip)]
    if shuffle:
        random.SystemRandom().shuffle(order)
    directory = lock_directory()
    busy = udp_ports_in_use() if check_ports else set()
    for domain in order:
        if check_ports and domain_in_use(domain, busy):
            continue
        path = directory / f"{domain}.lock"
        try:
            handle = open(path, "a")
        except OSError:
            continue
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        try:
            path.chmod(0o666)
        except OSError:
            pass
        # Ports again under the lock: a participant may have started since the first look.
        if check_ports and domain_in_use(domain):
            handle.close()
            continue
        return DomainReservation(domain, handle)
    raise NoFreeDomain(f"no free ROS domain among {len(order)} candidates "
                       f"({min(order, default='-')}-{max(order, default='-')}): other runs on this machine "
                       "hold or use them all")
