"""ROS linters (ament_flake8, ament_pep257) over the package's Python sources."""

from pathlib import Path

from ament_flake8.main import main_with_errors
from ament_pep257.main import main as pep257_main

ROOT = Path(__file__).resolve().parent.parent
# Everything that is ours; .venv, build/install trees and outputs are not.
SOURCES = [str(ROOT / name) for name in ('t3mpc_ros', 'test', 'tools', 'setup.py')]


def test_flake8():
    rc, errors = main_with_errors(argv=SOURCES)
    assert rc == 0, 'Found {} code style errors / warnings:\n{}'.format(
        len(errors), '\n'.join(errors))


def test_pep257():
    rc = pep257_main(argv=SOURCES)
    assert rc == 0, 'Found code style errors / warnings (see the output above)'
