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


#: Fast DDS participant discovery: announce every 0.5 s (default 3 s) and drop a silent
#: participant after 5 s (default 20 s). A node that misses the first announcements of a
#: peer (it happens on a loaded machine) then finds it within 0.5 s, not 3 s; the
#: endpoints of a killed process leave the matched counts after 5 s.
FASTDDS_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="liapq_ros_discovery" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseDuration><sec>5</sec></leaseDuration>
          <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
"""


def default_fastdds_profile() -> None:
    """
    Use :data:`FASTDDS_PROFILE` unless the user gave Fast DDS a profile or another RMW.

    Fast DDS 2.x reads profiles only from a file named by FASTRTPS_DEFAULT_PROFILES_FILE,
    so the profile is written once to the temporary directory (named by its content).
    """
    import hashlib
    import tempfile

    if os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE") or os.environ.get("FASTDDS_DEFAULT_PROFILES_FILE"):
        return
    if os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") not in ("", "rmw_fastrtps_cpp"):
        return
    digest = hashlib.sha256(FASTDDS_PROFILE.encode()).hexdigest()[:12]
    path = os.path.join(tempfile.gettempdir(), f"liapq_ros_fastdds_{digest}.xml")
    if not os.path.isfile(path):
        try:
            fd, tmp = tempfile.mkstemp(prefix=".liapq_ros_fastdds_", suffix=".xml", dir=tempfile.gettempdir())
            with os.fdopen(fd, "w") as handle:
                handle.write(FASTDDS_PROFILE)
            os.chmod(tmp, 0o644)        # other users' nodes read the same file
            os.replace(tmp, path)
        except OSError:
            return      # no profile: Fast DDS defaults
    os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = path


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
