"""
The package's shape, measured with ast: sizes, private names, import cycles, executables.

* no module under t3mpc_ros/ over 600 lines and no function over 80 (the offenders named);
* no module imports a private name (``_x``) of another module;
* no import cycle among the package's modules, imports inside functions included;
* every executable of setup.py answers a bad flag with one line on stderr and exit 2, and
  ``--help`` with exit 0 (benchmark's subcommands too); the nodes the same inside
  ``--ros-args`` (what rcl reads), and the fleet process bringup starts.
"""

import ast
from pathlib import Path
import subprocess
import sys

import pytest
from ros_helpers import child_env

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / 't3mpc_ros'
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80


def _modules():
    """Return {dotted module name: path} of every module of the package."""
    out = {}
    for path in sorted(PACKAGE.rglob('*.py')):
        parts = list(path.relative_to(ROOT).with_suffix('').parts)
        if parts[-1] == '__init__':
            parts.pop()
        out['.'.join(parts)] = path
    return out


MODULES = _modules()
TREES = {name: ast.parse(path.read_text(encoding='utf-8')) for name, path in MODULES.items()}


def _imports(name, tree):
    """Yield (imported module, [names]) of every import in a module, at any depth."""
    package = name if MODULES[name].name == '__init__.py' else name.rpartition('.')[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, []
        elif isinstance(node, ast.ImportFrom):
            module = node.module or ''
            if node.level:
                base = package.split('.')[:len(package.split('.')) - node.level + 1]
                module = '.'.join(base + ([module] if module else []))
            yield module, [alias.name for alias in node.names]


def test_no_module_over_600_lines_and_no_function_over_80():
    offenders = []
    for name, path in MODULES.items():
        lines = len(path.read_text(encoding='utf-8').splitlines())
        if lines > MAX_MODULE_LINES:
            offenders.append('{}: module of {} lines'.format(name, lines))
        for node in ast.walk(TREES[name]):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    offenders.append('{}:{} {}() of {} lines'.format(
                        name, node.lineno, node.name, length))
    assert not offenders, 'over {} lines per module or {} per function:\n{}'.format(
        MAX_MODULE_LINES, MAX_FUNCTION_LINES, '\n'.join(offenders))


def test_no_private_name_is_imported_from_another_module():
    offenders = []
    for name, tree in TREES.items():
        for module, names in _imports(name, tree):
            if not module.startswith('t3mpc_ros'):
                continue
            leaf = module.rpartition('.')[2]
            for item in [leaf] + names:
                if item.startswith('_') and not item.startswith('__'):
                    offenders.append('{} imports {} from {}'.format(name, item, module))
    assert not offenders, '\n'.join(offenders)


def _edges():
    """
    Return module -> the package's modules it imports.

    A submodule named in a from-import (``from t3mpc_ros.cli import simulate``) counts as that
    submodule, not as its package.
    """
    graph = {}
    for name, tree in TREES.items():
        targets = set()
        for module, names in _imports(name, tree):
            if module in MODULES:
                subs = [module + '.' + n for n in names if module + '.' + n in MODULES]
                if subs:
                    targets.update(subs)
                if len(subs) < len(names) or not names:
                    targets.add(module)
        targets.discard(name)
        graph[name] = sorted(targets)
    return graph


def test_the_import_graph_has_no_cycle():
    graph = _edges()
    state, stack, cycles = {}, [], []

    def visit(node):
        state[node] = 'open'
        stack.append(node)
        for nxt in graph.get(node, ()):
            if state.get(nxt) == 'open':
                cycles.append(' -> '.join(stack[stack.index(nxt):] + [nxt]))
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 'done'

    for node in sorted(graph):
        if node not in state:
            visit(node)
    assert not cycles, 'import cycles:\n' + '\n'.join(cycles)


def test_the_import_graph_is_read_right():
    # The measure above must see a real edge, a function-level import and a package import.
    graph = _edges()
    assert 't3mpc_ros.core.mpc.robot_qp' in graph['t3mpc_ros.core.mpc.robot']
    assert 't3mpc_ros.core.mpc.qp' in graph['t3mpc_ros.core.mpc.robot']      # in __init__()
    assert 't3mpc_ros.cli.simulate' in graph['t3mpc_ros.cli.reproduce']


def _executables():
    namespace = {}
    text = (ROOT / 'setup.py').read_text(encoding='utf-8')
    tree = ast.parse(text)
    for node in tree.body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], 'id', '') == 'executables':
            namespace = ast.literal_eval(node.value)
    assert len(namespace) >= 13
    return namespace


EXECUTABLES = _executables()
COMMANDS = [[name] for name in sorted(EXECUTABLES)] + [
    ['benchmark', 'realtime'], ['benchmark', 'compute'], ['benchmark', 'graph']]


def _run(command, *args):
    module = EXECUTABLES[command[0]].split(':')[0]
    return subprocess.run([sys.executable, '-m', module, *command[1:], *args],
                          env=child_env(), capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize('command', COMMANDS, ids=' '.join)
def test_every_executable_refuses_a_bad_flag_in_one_line_with_exit_2(command):
    proc = _run(command, '--no-such-flag')
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert len(lines) == 1 and '--no-such-flag' in lines[0], proc.stderr
    assert 'Traceback' not in proc.stderr


@pytest.mark.parametrize('command', COMMANDS, ids=' '.join)
def test_every_executable_answers_help_with_exit_0(command):
    proc = _run(command, '--help')
    assert proc.returncode == 0, (proc.returncode, proc.stderr)
    assert 'usage' in proc.stdout.lower(), proc.stdout


# Nodes: also what rcl reads (inside --ros-args), and the fleet process bringup starts.
NODE_COMMANDS = sorted(name for name, target in EXECUTABLES.items()
                       if target.startswith('t3mpc_ros.nodes.'))


@pytest.mark.parametrize('command', NODE_COMMANDS)
def test_a_node_refuses_a_bad_ros_argument_in_one_line_with_exit_2(command):
    # rcl would end in an UnknownROSArgsError traceback inside rclpy.init.
    proc = _run([command], '--ros-args', '--no-such-flag')
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert len(lines) == 1 and '--no-such-flag' in lines[0], proc.stderr
    assert 'Traceback' not in proc.stderr


@pytest.mark.parametrize('command', NODE_COMMANDS)
def test_a_node_answers_help_inside_ros_args_too(command):
    proc = _run([command], '--ros-args', '--help')
    assert proc.returncode == 0, (proc.returncode, proc.stderr)
    assert proc.stdout.startswith('usage: ros2 run t3mpc_ros {} '.format(command)), proc.stdout
    assert 'Traceback' not in proc.stderr


def test_the_fleet_process_answers_help_and_refuses_a_bad_flag():
    fleet = [sys.executable, '-m', 't3mpc_ros.nodes.fleet']
    proc = subprocess.run(fleet + ['--help'], env=child_env(), capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0 and proc.stdout.startswith('usage: fleet KIND'), proc
    proc = subprocess.run(fleet + ['--no-such-flag'], env=child_env(), capture_output=True,
                          text=True, timeout=120)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and '--no-such-flag' in lines[0], proc


@pytest.mark.parametrize('flag', ['--help', '--no-such-flag'])
def test_the_recorder_given_help_or_a_bad_flag_records_nothing(flag, tmp_path):
    # `recorder --help` used to start recording into ./bags/.
    module = EXECUTABLES['recorder'].split(':')[0]
    proc = subprocess.run([sys.executable, '-m', module, flag], env=child_env(), cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == (0 if flag == '--help' else 2), proc.stderr
    assert list(tmp_path.iterdir()) == [], list(tmp_path.iterdir())
