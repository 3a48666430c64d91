"""
Real ``colcon build`` of this repository into a temporary workspace.

The build uses colcon from PyPI (``colcon-core``, ``colcon-ros``,
``colcon-python-setup-py``) running under the same interpreter as pytest, so
the installed console scripts get that interpreter (the venv holding the ROS
wheels) as their shebang.

Reusable helpers for later tests (e.g. running the default scenario from the
install tree):

* :func:`colcon_build` -- build the repo into ``tmp_path`` and return the
  package install prefix (``<ws>/install/liapq_ros``).
* :func:`installed_env` -- the environment needed to run an installed
  executable (what ``. install/setup.sh`` would add: ``PYTHONPATH`` and
  ``AMENT_PREFIX_PATH``), built on top of the full current environment so the
  ROS-wheels bootstrapper variables (``LD_LIBRARY_PATH`` and
  ``_ROS_WHEELS_BOOTSTRAP_COMPLETE``) stay consistent.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros

PACKAGE = 'liapq_ros'
REPO_ROOT = Path(__file__).resolve().parents[1]
EXECUTABLES = ('world', 'learner', 'coordinator', 'liapq')
BUILD_TIMEOUT_S = 300


def _colcon_command() -> list[str]:
    """
    Return the argv prefix that runs colcon under the current interpreter.

    Prefers the ``colcon`` script next to ``sys.executable`` (same venv), and
    falls back to importing ``colcon_core`` directly with this interpreter.
    """
    candidate = Path(sys.executable).parent / 'colcon'
    if candidate.is_file():
        return [str(candidate)]
    found = shutil.which('colcon')
    if found:
        return [found]
    return [sys.executable, '-c',
            'import sys; from colcon_core.command import main; '
            'sys.exit(main())']


def _require_colcon() -> None:
    """Fail with the install command when colcon is not installed."""
    try:
        import colcon_core  # noqa: F401
        import colcon_ros  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on environment
        pytest.fail(f'colcon not installed ({exc}); '
                    'pip install colcon-core colcon-ros colcon-python-setup-py '
                    '(bash scripts/liapq.sh setup does)')


def colcon_build(tmp_path: Path, source: Path = REPO_ROOT) -> Path:
    """
    Run a real ``colcon build`` of ``source`` with ``tmp_path`` as workspace.

    The source tree is used in place (``--base-paths``); colcon writes nothing
    into it (build, install and log bases all live under ``tmp_path``).
    ``COLCON_HOME`` is pointed into ``tmp_path`` so a developer's
    ``~/.colcon/defaults.yaml`` cannot change the build.

    Returns the package install prefix ``tmp_path/install/liapq_ros``.
    Raises ``AssertionError`` with colcon's output if the build fails.
    """
    _require_colcon()
    tmp_path = Path(tmp_path)
    ws_build = tmp_path / 'build'
    ws_install = tmp_path / 'install'
    ws_log = tmp_path / 'log'
    colcon_home = tmp_path / 'colcon_home'
    colcon_home.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env['COLCON_HOME'] = str(colcon_home)
    cmd = _colcon_command() + [
        '--log-base', str(ws_log),
        'build',
        '--base-paths', str(source),
        '--packages-select', PACKAGE,
        '--build-base', str(ws_build),
        '--install-base', str(ws_install),
        '--event-handlers', 'console_direct+',
    ]
    proc = subprocess.run(
        cmd, cwd=str(tmp_path), env=env, stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        timeout=BUILD_TIMEOUT_S, check=False)
    assert proc.returncode == 0, (
        f'colcon build failed (rc={proc.returncode}):\n{proc.stdout}')
    prefix = ws_install / PACKAGE
    assert prefix.is_dir(), f'no install prefix {prefix}:\n{proc.stdout}'
    return prefix


def installed_env(install_prefix: Path, base: dict | None = None) -> dict:
    """
    Return an environment for running executables from ``install_prefix``.

    Equivalent to sourcing ``install/setup.sh`` for this one package: prepends
    the package's ``site-packages`` to ``PYTHONPATH`` and the prefix to
    ``AMENT_PREFIX_PATH``. Everything else in ``base`` (default
    ``os.environ``) is passed through unchanged.
    """
    env = dict(os.environ if base is None else base)
    site = _site_packages(install_prefix)
    for var, value in (('PYTHONPATH', str(site)),
                       ('AMENT_PREFIX_PATH', str(install_prefix))):
        old = env.get(var)
        env[var] = value if not old else value + os.pathsep + old
    return env


def _site_packages(install_prefix: Path) -> Path:
    """Return ``<prefix>/lib/pythonX.Y/site-packages`` (posix layout)."""
    pyver = f'python{sys.version_info.major}.{sys.version_info.minor}'
    return Path(install_prefix) / 'lib' / pyver / 'site-packages'


@pytest.fixture(scope='module')
def install_prefix(tmp_path_factory) -> Path:
    """Build the package once for this module and return its prefix."""
    return colcon_build(tmp_path_factory.mktemp('colcon_ws'))


def test_executables_installed_under_lib(install_prefix):
    """Console scripts land in ``lib/liapq_ros`` (ros2 run convention)."""
    libexec = install_prefix / 'lib' / PACKAGE
    for exe in EXECUTABLES:
        path = libexec / exe
        assert path.is_file(), f'missing executable {path}'
        assert os.access(path, os.X_OK), f'{path} not executable'
        shebang = path.read_text().splitlines()[0]
        assert shebang.startswith('#!'), shebang
        interpreter = Path(shebang[2:].strip())
        assert interpreter.parent == Path(sys.executable).parent, (
            f'{exe} shebang {interpreter} is not this venv '
            f'({sys.executable})')
    assert not (install_prefix / 'bin').exists(), (
        'scripts went to bin/: setup.cfg [install] install_scripts ignored')


def test_ament_index_marker_and_manifest(install_prefix):
    """The ament resource index marker and package.xml are installed."""
    marker = (install_prefix / 'share' / 'ament_index' / 'resource_index'
              / 'packages' / PACKAGE)
    assert marker.is_file()
    manifest = install_prefix / 'share' / PACKAGE / 'package.xml'
    assert manifest.is_file()
    assert manifest.read_bytes() == (REPO_ROOT / 'package.xml').read_bytes()


def test_config_and_launch_installed(install_prefix):
    """Every ``config/*.yaml`` and ``launch/*.launch.py`` is installed."""
    share = install_prefix / 'share' / PACKAGE
    for sub, pattern in (('config', '*.yaml'), ('launch', '*.launch.py')):
        assert (share / sub).is_dir(), f'missing {share / sub}'
        expected = sorted(p.name for p in (REPO_ROOT / sub).glob(pattern))
        got = sorted(p.name for p in (share / sub).glob(pattern))
        assert got == expected, f'{sub}: installed {got}, repo has {expected}'


def test_python_package_importable_from_install(install_prefix):
    """
    With the colcon env, the installed copy (not the source) is imported.

    Its console_scripts metadata is visible to importlib.metadata.
    """
    code = (
        'import importlib.metadata as md, liapq_ros, sys\n'
        'eps = sorted(e.name for e in md.distribution("liapq_ros")'
        '.entry_points if e.group == "console_scripts")\n'
        'print(liapq_ros.__file__)\n'
        'print(",".join(eps))\n'
        'from ament_index_python.packages import '
        'get_package_share_directory as g\n'
        'print(g("liapq_ros"))\n'
    )
    proc = subprocess.run(
        [sys.executable, '-c', code], cwd=str(install_prefix),
        env=installed_env(install_prefix), stdin=subprocess.DEVNULL,
        capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    module_file, eps, share = proc.stdout.strip().splitlines()[-3:]
    assert Path(module_file).is_relative_to(install_prefix), module_file
    assert eps.split(',') == sorted(EXECUTABLES)
    assert Path(share) == install_prefix / 'share' / PACKAGE


def test_installed_executables_run_the_default_scenario_to_its_halt(install_prefix, tmp_path):
    """
    Run lib/liapq_ros/{world,learner,coordinator} with share/liapq_ros/config.

    As ``ros2 run liapq_ros <node> --ros-args --params-file ...`` would start them.
    """
    import json
    from rosgraph_util import ros_domain_id

    from liapq_ros.launcher import run_graph

    libexec = install_prefix / 'lib' / PACKAGE
    config = install_prefix / 'share' / PACKAGE / 'config'
    game = ['--params-file', str(config / 'default_game.yaml')]
    out = tmp_path / 'out'
    results = ['-p', f'output_dir:={out}']
    commands = [
        ('world', [str(libexec / 'world'), '--ros-args', *game]),
        ('robot_0/learner', [str(libexec / 'learner'), '--ros-args', '-r', '__ns:=/robot_0', *game,
                             '--params-file', str(config / 'robot_0.yaml'), *results]),
        ('robot_1/learner', [str(libexec / 'learner'), '--ros-args', '-r', '__ns:=/robot_1', *game,
                             '--params-file', str(config / 'robot_1.yaml'), *results]),
        ('coordinator', [str(libexec / 'coordinator'), '--ros-args', *game,
                         '--params-file', str(config / 'coordinator.yaml'), *results]),
    ]
    env = installed_env(install_prefix)
    env['ROS_DOMAIN_ID'] = str(ros_domain_id())
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONPATH'] = str(_site_packages(install_prefix))   # the install tree only, not the source
    log = tmp_path / 'graph.log'
    with open(log, 'w') as sink:
        code = run_graph(commands, env, wait_for='coordinator', timeout=400, cwd=str(tmp_path),
                         stdout=sink, stderr=sink)
    text = log.read_text()
    assert code == 0, text[-3000:]
    for name in ('world', 'robot_0/learner', 'robot_1/learner'):
        assert f"node '{name}' exited with code 0" in text, text[-3000:]
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['halted'] is True
    assert (out / 'robot_0_tables.npz').is_file() and (out / 'robot_1_tables.npz').is_file()


DOCS = REPO_ROOT / 'docs' / 'running_on_ros.md'


def documented_build_lines() -> list[str]:
    """Return the shell lines of the docs' bash blocks that build the package and source it."""
    import re

    lines = []
    for text in (DOCS.read_text(), (REPO_ROOT / 'README.md').read_text()):
        for block in re.findall(r'```bash\n(.*?)```', text, flags=re.S):
            lines += [line.strip() for line in block.splitlines() if 'colcon build' in line]
    return lines


def test_the_documented_build_commands_run_verbatim(tmp_path):
    """
    Run the docs' build line, as written in docs/running_on_ros.md, in bash.

    ``cd ~/ws && colcon build --packages-select liapq_ros && . install/setup.bash`` in a
    workspace whose ``src/liapq_ros`` is this repository (the docs' ``git clone``): an
    unknown argument or a missing ``install/setup.bash`` (colcon without its common
    extensions) fails it.
    """
    _require_colcon()
    lines = documented_build_lines()
    assert lines, f'no colcon build line in {DOCS}'
    assert len(set(lines)) == 1, f'the docs build in different ways: {lines}'
    build = lines[0]
    assert build == 'cd ~/ws && colcon build --packages-select liapq_ros && . install/setup.bash', build
    home = tmp_path / 'home'
    (home / 'ws' / 'src').mkdir(parents=True)
    (home / 'ws' / 'src' / PACKAGE).symlink_to(REPO_ROOT)
    script = '\n'.join([
        'set -e',
        build,                                          # verbatim
        'test -n "$AMENT_PREFIX_PATH"',
        'echo "PREFIX=$AMENT_PREFIX_PATH"',
        'python -c "import liapq_ros; print(\'MODULE=\' + liapq_ros.__file__)"',
        # not on PATH from the install (lib/liapq_ros is the ros2 run convention):
        'case "$(command -v liapq || true)" in "$HOME"/ws/install/*) echo "liapq on PATH"; exit 3;; esac',
        # what `ros2 run liapq_ros liapq --help` runs:
        '"$(echo "$AMENT_PREFIX_PATH" | cut -d: -f1)/lib/liapq_ros/liapq" --help > /dev/null',
        '"$(echo "$AMENT_PREFIX_PATH" | cut -d: -f1)/lib/liapq_ros/world" --help > /dev/null',
        'echo DONE',
    ])
    env = dict(os.environ)
    env['HOME'] = str(home)                             # ~/ws, and colcon's ~/.colcon
    env['PATH'] = str(Path(sys.executable).parent) + os.pathsep + env.get('PATH', '')
    for var in ('AMENT_PREFIX_PATH', 'COLCON_PREFIX_PATH', 'COLCON_HOME', 'PYTHONPATH'):
        env.pop(var, None)
    proc = subprocess.run(['bash', '-c', script], cwd=str(home), env=env, stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, timeout=BUILD_TIMEOUT_S)
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, output[-4000:]
    assert 'unrecognized arguments' not in output and 'DONE' in proc.stdout, output[-4000:]
    install = home / 'ws' / 'install'
    assert (install / 'setup.bash').is_file()
    assert f'PREFIX={install / PACKAGE}' in proc.stdout
    module = next(line for line in proc.stdout.splitlines() if line.startswith('MODULE='))[len('MODULE='):]
    assert Path(module).is_relative_to(install / PACKAGE), module
