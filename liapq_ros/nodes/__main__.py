"""``python -m liapq_ros.nodes world|learner|coordinator --ros-args ...``: one node executable."""

import sys

from . import EXECUTABLES, run_executable


def main() -> int:
    """Run the node executable named by the first argument."""
    if len(sys.argv) < 2 or sys.argv[1] not in EXECUTABLES:
        print(f"usage: python -m liapq_ros.nodes {{{'|'.join(EXECUTABLES)}}} --ros-args ...", file=sys.stderr)
        return 2
    name = sys.argv.pop(1)
    sys.argv[0] = name          # error lines name the executable, as the console scripts do
    return run_executable(name)


if __name__ == "__main__":
    sys.exit(main())
