"""The core under measurement: the current one, or an older revision's loaded beside it."""

import importlib
import importlib.util
from pathlib import Path
import subprocess
import sys
import types
from typing import Any, Dict

ROOT = Path(__file__).resolve().parents[2]


_CORE_MODULES = ('settings', 'fuzzy', 'plants', 'references', 'qp', 'mpc_paper',
                 'robot_mpc', 'scenario')


# ----------------------------------------------------------------- an older core, in-process
def core_at(rev: str):
    """
    Return the package ``t3mpc_ros.core`` of git revision rev, loaded under another name.

    Its modules import each other as ``t3mpc_ros.core.X``; the source is rewritten to the
    new package name, so the old and the current core live side by side in one process.
    """
    name = 'bench_core_' + ''.join(c if c.isalnum() else '_' for c in rev)
    if name in sys.modules:
        return sys.modules[name]
    listing = subprocess.run(['git', '-C', str(ROOT), 'ls-tree', '-r', '--name-only', rev,
                              't3mpc_ros/core/'], capture_output=True, text=True)
    if listing.returncode != 0:
        raise RuntimeError('--against {}: git ls-tree failed: {}'.format(
            rev, listing.stderr.strip()))
    # Dotted names below the core ('fuzzy', 'mpc.robot'; a package by its own name, 'mpc'),
    # so that a revision with sub-packages (core/mpc/) loads as one with flat modules does.
    sources, packages = {}, set()
    for path in listing.stdout.split():
        if path.endswith('.py'):
            text = subprocess.run(['git', '-C', str(ROOT), 'show', '{}:{}'.format(rev, path)],
                                  capture_output=True, text=True, check=True).stdout
            short = path[len('t3mpc_ros/core/'):-3].replace('/', '.')
            if short.endswith('__init__'):
                short = short[:-len('.__init__')] if '.' in short else ''
                packages.add(short)
            if short:
                sources[short] = text.replace('t3mpc_ros.core.', name + '.')

    class Loader:
        def create_module(self, spec):
            return None

        def exec_module(self, module):
            short = module.__name__[len(name) + 1:]
            exec(compile(sources[short], '<{}:{}>'.format(rev, short), 'exec'),
                 module.__dict__)

    class Finder:
        def find_spec(self, fullname, path=None, target=None):
            short = fullname[len(name) + 1:]
            if fullname.startswith(name + '.') and short in sources:
                return importlib.util.spec_from_loader(fullname, Loader(),
                                                       is_package=short in packages)
            return None

    package = types.ModuleType(name)
    package.__path__ = []
    sys.modules[name] = package
    sys.meta_path.insert(0, Finder())
    for short in _CORE_MODULES:
        if short in sources:
            setattr(package, short, importlib.import_module(name + '.' + short))
    return package


def current_core():
    from t3mpc_ros.core import fuzzy, scenario
    return types.SimpleNamespace(fuzzy=fuzzy, scenario=scenario)


# ------------------------------------------------------------------------- closed loops
def scenario_mapping(name: str, duration: float) -> Dict[str, Any]:
    from t3mpc_ros.cli.files import load_scenario_mapping
    data = load_scenario_mapping(name)
    data['duration'] = duration
    return data


def scenario_on(core, name: str, duration: float, section: str, changes: Dict[str, Any]):
    data = scenario_mapping(name, duration)
    if changes:
        data[section] = dict(data.get(section) or {}, **changes)
    return core.scenario.scenario_from_mapping(data, name)
