"""
PEP 257 docstrings over the package, its tests and benchmarks (the test ``ros2 pkg create`` adds).

ament_pep257's own convention, on every Python file (nothing excluded).
"""

from pathlib import Path

from ament_pep257.main import main
import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257(monkeypatch):
    monkeypatch.chdir(REPO)
    rc = main(argv=['liapq_ros', 'test', 'benchmarks', 'launch', 'setup.py'])
    assert rc == 0, 'Found code style errors / warnings'
