"""The documentation agrees with the code: parameter tables, README commands."""

from pathlib import Path
import re
import subprocess
import sys

ROOT = Path(__file__).resolve().parent.parent


def test_parameter_tables_match_descriptors():
    result = subprocess.run([sys.executable, str(ROOT / 'tools' / 'gen_param_docs.py'),
                             '--check'], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / 'README.md').read_text()
    commands = re.findall(r'^\s*(python3 tools/dev\.py \w+)\s*$', readme, re.M)
    assert 'python3 tools/dev.py run' in commands and 'python3 tools/dev.py test' in commands
    assert 'python3 tools/dev.py test' in (ROOT / '.ci' / 'run').read_text()


def _front_page_commands():
    """Return the README's indented command lines that run through tools/dev.py."""
    readme = (ROOT / 'README.md').read_text()
    return re.findall(r'^    (python3 tools/dev\.py .+)$', readme, re.M)


def test_the_readme_front_page_commands_run_as_written(tmp_path):
    commands = _front_page_commands()
    assert len(commands) >= 5, commands
    for command in commands:
        argv = command.split()
        if argv[2] == 'test':
            continue        # the suite itself: this test is part of it
        if argv[2] == 'run':
            # The main job, shortened through its documented flags.
            argv += ['--duration', '3', '--out', str(tmp_path / 'main')]
        argv[0] = sys.executable
        proc = subprocess.run(argv, cwd=str(ROOT), capture_output=True, text=True,
                              timeout=900)
        realtime = '--realtime' in argv or 'radio' in argv
        # Lockstep and offline runs must succeed; a real-time run on a loaded machine may
        # end with the verdict exits of docs/errors.md (3 diverged, 4 fallbacks), which are
        # a run that ran, never a command that does not.
        allowed = (0, 3, 4) if realtime else (0,)
        assert proc.returncode in allowed, (command, proc.returncode, proc.stderr[-2000:])
        assert 'Traceback' not in proc.stderr, (command, proc.stderr[-2000:])
