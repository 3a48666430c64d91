"""
flake8 over the package, its tests and benchmarks (the test ``ros2 pkg create`` adds).

Configuration: the ``[flake8]`` section of setup.cfg (ament_flake8's rules, 120 columns).
"""

from pathlib import Path

from ament_flake8.main import main_with_errors
import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8(monkeypatch):
    monkeypatch.chdir(REPO)
    rc, errors = main_with_errors(argv=['--config', str(REPO / 'setup.cfg'), 'liapq_ros', 'test', 'benchmarks',
                                        'launch', 'setup.py'])
    assert rc == 0, \
        'Found %d code style errors / warnings:\n' % len(errors) + \
        '\n'.join(errors)
