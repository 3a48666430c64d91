"""
PEP 257 docstrings over the package and its tests (the test ``ros2 pkg create`` adds).

ament_pep257's own convention; the files not linted yet are those of the ``exclude``
list in setup.cfg's ``[flake8]`` section.
"""

import configparser
from pathlib import Path

from ament_pep257.main import main
import pytest

REPO = Path(__file__).resolve().parents[1]


def _excluded() -> list[str]:
    config = configparser.ConfigParser()
    config.read(REPO / 'setup.cfg')
    return [str(REPO / entry.strip()) for entry in config['flake8']['exclude'].replace(',', '\n').splitlines()
            if entry.strip()]


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257(monkeypatch):
    monkeypatch.chdir(REPO)
    rc = main(argv=['liapq_ros', 'test', 'benchmarks', 'launch', 'setup.py', '--exclude', *_excluded()])
    assert rc == 0, 'Found code style errors / warnings'
