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
