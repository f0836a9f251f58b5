"""
Where the package's configuration files are, in a source checkout or an install tree.

A source checkout keeps them in ``config/`` beside the ``t3mpc_ros`` package; a colcon or
pip install puts them in ``<prefix>/share/t3mpc_ros/config``, found through
AMENT_PREFIX_PATH (as ``ros2 run`` does) or the interpreter's prefix.
"""

import os
from pathlib import Path
import sys
from typing import List

PACKAGE = 't3mpc_ros'


def config_dirs() -> List[Path]:
    """Candidate config directories, most specific first (existing ones only)."""
    candidates = [Path(__file__).resolve().parent.parent / 'config']
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            candidates.append(Path(prefix) / 'share' / PACKAGE / 'config')
    candidates.append(Path(sys.prefix) / 'share' / PACKAGE / 'config')
    seen, out = set(), []
    for path in candidates:
        if path.is_dir() and path not in seen:
            seen.add(path)
            out.append(path)
    return out


def config_dir() -> Path:
    """Return the first existing config directory (FileNotFoundError if none)."""
    dirs = config_dirs()
    if not dirs:
        raise FileNotFoundError('t3mpc_ros config directory not found (looked beside the '
                                'package, in AMENT_PREFIX_PATH and in {})'.format(sys.prefix))
    return dirs[0]


def scenario_names() -> List[str]:
    """Names of the shipped scenarios (config/scenarios/*.yaml)."""
    names = set()
    for directory in config_dirs():
        names.update(p.stem for p in (directory / 'scenarios').glob('*.yaml'))
    return sorted(names)


def resolve_scenario(name_or_path: str) -> Path:
    """
    Return the YAML file for a scenario given as a path or as a shipped scenario name.

    :raises FileNotFoundError: with the list of shipped names.
    """
    path = Path(name_or_path)
    if path.suffix in ('.yaml', '.yml') or os.sep in name_or_path:
        if path.is_file():
            return path
        raise FileNotFoundError('scenario file {} does not exist'.format(path))
    for directory in config_dirs():
        candidate = directory / 'scenarios' / (name_or_path + '.yaml')
        if candidate.is_file():
            return candidate
    raise FileNotFoundError('no scenario named {!r}; shipped scenarios: {}'.format(
        name_or_path, ', '.join(scenario_names()) or '(none found)'))
