"""
Packaging: one version everywhere, and a colcon build whose install tree `ros2 run` can use.

The colcon build uses colcon from PyPI (colcon-core, colcon-ros, colcon-python-setup-py),
which builds ament_python packages without a ROS installation.  The test then checks the
install tree the way ``ros2 run t3mpc_ros EXE`` looks things up: the ament index marker
share/ament_index/resource_index/packages/t3mpc_ros under a prefix in AMENT_PREFIX_PATH,
and the executable at <prefix>/lib/t3mpc_ros/EXE.  The build is conftest's session-scoped
``colcon_install`` fixture, shared with test_nodes.
"""

import ast
import importlib.util
import os
from pathlib import Path
import re
import subprocess
import sys
import xml.etree.ElementTree as ET

from ros_helpers import child_env, ros2_run_lookup

ROOT = Path(__file__).resolve().parent.parent


def _setup_py():
    return ast.parse((ROOT / 'setup.py').read_text())


def _setup_constant(name):
    for node in _setup_py().body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], 'id', None) == name:
            return ast.literal_eval(node.value)
    raise AssertionError('setup.py has no constant {}'.format(name))


def test_one_version_string():
    xml_version = ET.parse(ROOT / 'package.xml').getroot().findtext('version')
    init = (ROOT / 't3mpc_ros' / '__init__.py').read_text()
    init_version = re.search(r"__version__ = '([^']+)'", init).group(1)
    assert xml_version == _setup_constant('version') == init_version


def test_package_xml_declares_runtime_dependencies():
    root = ET.parse(ROOT / 'package.xml').getroot()
    assert root.get('format') == '3'
    deps = {e.text for e in root.iter('exec_depend')}
    for key in ('rclpy', 'std_msgs', 'geometry_msgs', 'nav_msgs', 'diagnostic_msgs',
                'std_srvs', 'python3-numpy', 'python3-scipy', 'python3-serial',
                'python3-matplotlib', 'python3-yaml', 'python3-osqp-pip',
                'python3-rosbags-pip'):
        assert key in deps, key
    assert root.find('export/build_type').text == 'ament_python'


def test_colcon_install_tree(colcon_install):
    prefix = colcon_install
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' /
            't3mpc_ros').is_file()
    assert (prefix / 'share' / 't3mpc_ros' / 'package.xml').is_file()
    shipped = sorted(p.name for p in (ROOT / 'config').glob('*.yaml'))
    installed = sorted(p.name for p in (prefix / 'share' / 't3mpc_ros' / 'config')
                       .glob('*.yaml'))
    assert installed == shipped
    scenarios = sorted(p.name for p in (ROOT / 'config' / 'scenarios').glob('*.yaml'))
    assert scenarios and sorted(
        p.name for p in (prefix / 'share' / 't3mpc_ros' / 'config' / 'scenarios')
        .glob('*.yaml')) == scenarios
    # Every node, the entry scripts and the tools (issue 4: all under lib/t3mpc_ros).
    assert {'reference', 'estimator', 'controller', 'plant', 'bringup', 'simulate',
            'serial_bridge', 'robot_emulator', 'recorder', 'report', 'compare'} <= \
        set(_setup_constant('executables'))
    for name in _setup_constant('executables'):
        exe = prefix / 'lib' / 't3mpc_ros' / name
        assert exe.is_file() and os.access(exe, os.X_OK), name


def test_ros2_run_lookup_starts_simulate(colcon_install, tmp_path):
    prefix = colcon_install
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix))
    env.pop('PYTHONPATH', None)
    site = next((prefix / 'lib').glob('python3*/site-packages'))
    env['PYTHONPATH'] = str(site)
    exe = ros2_run_lookup(env['AMENT_PREFIX_PATH'].split(os.pathsep), 't3mpc_ros', 'simulate')
    result = subprocess.run([sys.executable, str(exe), '--list'], env=env,
                            capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert 'chaotic' in result.stdout.split()


def test_the_dev_shell_launchers_run_a_worker_pool(tmp_path):
    """
    ``dev.py shell compare --jobs 2``: the workers import the launcher as their main module.

    multiprocessing's spawn runs a child's main module again under another name; a launcher
    without the ``__main__`` guard (setuptools' console scripts have one) ran compare in
    every worker, and the pool broke (BrokenProcessPool).
    """
    spec = importlib.util.spec_from_file_location('dev_tool', ROOT / 'tools' / 'dev.py')
    dev = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(dev)
    launcher = dev.executables_dir() / 'compare'
    out = tmp_path / 'compare'
    run = subprocess.run([str(launcher), '--quick', '--jobs', '2', '--scenarios',
                          'unconstrained', '--out', str(out)], env=child_env(), cwd=tmp_path,
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    assert (out / 'compare.json').exists() and 'BrokenProcessPool' not in run.stderr
