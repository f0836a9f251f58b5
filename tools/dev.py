#!/usr/bin/env python3
"""
Set up (on first use) and run t3mpc_ros from a fresh clone with nothing but python3.

Usage::

    python3 tools/dev.py run [ARGS...]    # the main job (see README)
    python3 tools/dev.py test [PYTEST_ARGS...]  # the suite, or only the test files named
    python3 tools/dev.py shell CMD...     # run CMD inside the environment

The first call creates ``.venv`` in the repository and installs the pinned requirements
(requirements-test.txt, which includes requirements.txt); later calls reuse it and
reinstall only when a requirements file changed.  No activation and no sudo are needed.
Before ``test`` and ``shell`` it checks the Debian packages the firmware tests need (the AVR
tool chain and simavr, ``FIRMWARE_PACKAGES``): when one is missing it installs them with
apt-get if it runs as root, and otherwise prints the one apt-get line to run (the firmware
tests then fail saying the same).  Every command runs with DDS kept on loopback
(config/fastdds_loopback.xml) and, unless the caller set one, a ROS_DOMAIN_ID of its own.
"""

import hashlib
import os
from pathlib import Path
import shutil
import subprocess
import sys
import venv

import ros_domain   # noqa: I100 (tools/, next to this file)

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from t3mpc_ros.graph.processes import child_env  # noqa: E402, I100 (stdlib only)

ROOT = Path(__file__).resolve().parent.parent
VENV = ROOT / '.venv'
_DOMAIN_LOCKS = []          # open lock descriptors: the domain stays ours while they are open
STAMP = VENV / '.t3mpc_requirements.sha256'
REQUIREMENTS = [ROOT / 'requirements.txt', ROOT / 'requirements-test.txt']


def _python() -> Path:
    return VENV / 'bin' / 'python'


def _requirements_hash() -> str:
    digest = hashlib.sha256()
    for path in REQUIREMENTS:
        digest.update(path.read_bytes())
    return digest.hexdigest()


def ensure_venv() -> None:
    """Create .venv and install the pinned requirements unless already done."""
    wanted = _requirements_hash()
    if _python().exists() and STAMP.exists() and STAMP.read_text().strip() == wanted:
        return
    if not _python().exists():
        print('[dev] creating', VENV, flush=True)
        venv.EnvBuilder(with_pip=True, clear=False).create(VENV)
    print('[dev] installing pinned requirements (first use only)', flush=True)
    cmd = [str(_python()), '-m', 'pip', 'install', '--disable-pip-version-check', '-qq',
           '-r', str(ROOT / 'requirements-test.txt')]
    result = subprocess.run(cmd)
    if result.returncode != 0:
        sys.exit('[dev] pip install failed (exit {}); see the messages above'.format(
            result.returncode))
    STAMP.write_text(wanted + '\n')


#: The Debian packages of the firmware tests (test_firmware_avr: avr-gcc, simavr, libsimavr).
FIRMWARE_PACKAGES = ('gcc-avr', 'avr-libc', 'binutils-avr', 'simavr', 'libsimavr-dev')
FIRMWARE_FILES = ('/usr/bin/avr-gcc', '/usr/bin/avr-size', '/usr/bin/simavr',
                  '/usr/include/simavr/sim_avr.h', '/usr/lib/avr/include/avr/io.h')
FIRMWARE_APT = 'apt-get update && apt-get install -y ' + ' '.join(FIRMWARE_PACKAGES)


def ensure_firmware_packages() -> bool:
    """
    Install the firmware tests' Debian packages when missing (as root), else say how.

    :returns: True when all are there afterwards.
    """
    if all(os.path.exists(path) for path in FIRMWARE_FILES):
        return True
    apt = shutil.which('apt-get')
    if apt is None or os.geteuid() != 0:
        print('[dev] the firmware tests need the AVR tool chain and simavr; run as root:\n'
              '[dev]   ' + FIRMWARE_APT, file=sys.stderr, flush=True)
        return False
    print("[dev] installing the firmware tests' packages: " + ' '.join(FIRMWARE_PACKAGES),
          flush=True)
    env = dict(os.environ, DEBIAN_FRONTEND='noninteractive')
    for cmd in ([apt, 'update', '-qq'], [apt, 'install', '-y', '-qq'] + list(FIRMWARE_PACKAGES)):
        if subprocess.run(cmd, env=env).returncode != 0:
            print('[dev] apt-get failed; the firmware tests will fail until this works:\n'
                  '[dev]   ' + FIRMWARE_APT, file=sys.stderr, flush=True)
            return False
    return all(os.path.exists(path) for path in FIRMWARE_FILES)


def environment(own_domain: bool = True) -> dict:
    """
    Environment for every command: package importable, DDS on loopback only.

    :param own_domain: lock a ROS_DOMAIN_ID for this run unless the caller set one (the
        test suite takes its own in test/conftest.py, whatever the caller set).
    """
    env = child_env()
    env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(ROOT / 'config' / 'fastdds_loopback.xml')
    env.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    # Not LOCALHOST: rmw_fastrtps then adds a 0.0.0.0 locator that binds every interface.
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SYSTEM_DEFAULT'
    # A domain of its own per invocation, so that parallel runs never see each other: the
    # lock is held until this process exits (see tools/ros_domain.py).
    if own_domain and 'ROS_DOMAIN_ID' not in env:
        try:
            domain, lock = ros_domain.acquire()
        except RuntimeError as err:
            sys.exit('[dev] {}'.format(err))
        _DOMAIN_LOCKS.append(lock)
        env['ROS_DOMAIN_ID'] = str(domain)
    env.setdefault('MPLBACKEND', 'Agg')
    env.setdefault('PYTHONDONTWRITEBYTECODE', '1')
    env['VIRTUAL_ENV'] = str(VENV)
    env['PATH'] = os.pathsep.join([str(executables_dir()), str(VENV / 'bin'),
                                   env.get('PATH', '')])
    return env


def executables_dir() -> Path:
    """
    Write one launcher per executable of setup.py into build/bin; return that directory.

    The shared .venv has no editable install of this tree, so ``bringup``, ``simulate``, ...
    would not be on PATH; these launchers run this tree's modules with the venv's python,
    so the README's commands run as written inside ``dev.py shell``.
    """
    import ast
    tree = ast.parse((ROOT / 'setup.py').read_text(encoding='utf-8'))
    table = next(ast.literal_eval(node.value) for node in tree.body
                 if isinstance(node, ast.Assign)
                 and getattr(node.targets[0], 'id', '') == 'executables')
    directory = ROOT / 'build' / 'bin'
    directory.mkdir(parents=True, exist_ok=True)
    for name, target in table.items():
        module, function = target.split(':')
        # The __main__ guard, as setuptools' console scripts have: a multiprocessing
        # child (spawn: compare --jobs 2) imports the launcher as its main module.
        text = ('#!{}\nimport sys\nfrom {} import {}\n\n'.format(_python(), module, function)
                + "if __name__ == '__main__':\n    sys.exit({}())\n".format(function))
        path = directory / name
        if not path.exists() or path.read_text(encoding='utf-8') != text:
            path.write_text(text, encoding='utf-8')
            path.chmod(0o755)
    return directory


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in ('run', 'test', 'shell'):
        print(__doc__, file=sys.stderr)
        return 2
    command, rest = argv[0], argv[1:]
    ensure_venv()
    if command in ('test', 'shell'):
        ensure_firmware_packages()
    py = str(_python())
    if command == 'run':
        cmd = [py, '-m', 't3mpc_ros.cli.reproduce'] + rest
    elif command == 'test':
        # The whole suite, or only the test files or directories named (pytest's own
        # options pass through either way).
        named = [a for a in rest if not a.startswith('-') and
                 (ROOT / a.split('::')[0]).exists()]
        cmd = [py, '-m', 'pytest'] + ([] if named else [str(ROOT / 'test')]) + rest
    else:
        if not rest:
            print('[dev] shell needs a command', file=sys.stderr)
            return 2
        cmd = rest
    proc = subprocess.Popen(cmd, cwd=str(ROOT), env=environment(own_domain=command != 'test'))
    while True:
        try:
            return proc.wait()
        except KeyboardInterrupt:
            # Ctrl-C reached the child too (one process group): wait for it to stop and
            # exit with its code, without a traceback of our own.
            continue


if __name__ == '__main__':
    sys.exit(main())
