"""
Reading what a user hands the executables: YAML files, scenarios and output paths.

Every failure here is an :class:`~t3mpc_ros.cli.errors.InputError` whose message is one line
saying what is wrong, with which value and what is allowed (docs/errors.md).

* :func:`load_yaml` reads a file as UTF-8 YAML and rejects duplicate keys (PyYAML lets the
  last one win silently); a syntax error is reported as ``FILE:LINE:COLUMN: problem``.
* :func:`load_scenario_mapping` reads a scenario file or shipped name into a mapping.
* :func:`check_output_dir` and :func:`check_run_name` are run before any work, so that an
  output that cannot be written fails at once rather than after the whole run.
"""

import os
from pathlib import Path
from typing import Any, Dict

from t3mpc_ros.cli.errors import InputError
from t3mpc_ros.paths import resolve_scenario
import yaml


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses a mapping with the same key twice."""

    def construct_mapping(self, node, deep=False):
        seen = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            try:
                duplicate = key in seen
            except TypeError:      # an unhashable key: let the base class report it
                break
            if duplicate:
                raise yaml.constructor.ConstructorError(
                    None, None, 'duplicate key {!r} (first at line {})'.format(
                        key, seen[key].line + 1), key_node.start_mark)
            seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)


def _yaml_message(path: Any, err: yaml.YAMLError) -> str:
    """Return ``FILE:LINE:COLUMN: problem`` for a YAML error, on one line."""
    mark = getattr(err, 'problem_mark', None)
    problem = getattr(err, 'problem', None) or str(err)
    context = getattr(err, 'context', None)
    text = ' '.join('{} ({})'.format(problem, context).split()) if context else \
        ' '.join(str(problem).split())
    if mark is None:
        return '{}: not valid YAML: {}'.format(path, text)
    return '{}:{}:{}: not valid YAML: {}'.format(path, mark.line + 1, mark.column + 1, text)


def load_yaml(path: Any) -> Any:
    """
    Read a YAML file (UTF-8, no duplicate keys) and return its content.

    :param path: the file.
    :raises InputError: if the file is missing, unreadable, not UTF-8 or not valid YAML.
    """
    try:
        with open(path, 'r', encoding='utf-8') as handle:
            return yaml.load(handle, Loader=_UniqueKeyLoader)   # noqa: S506 (a SafeLoader)
    except FileNotFoundError:
        raise InputError('{}: no such file'.format(path)) from None
    except IsADirectoryError:
        raise InputError('{}: is a directory, not a file'.format(path)) from None
    except OSError as err:
        raise InputError('{}: cannot read: {}'.format(path, err.strerror or err)) from None
    except UnicodeDecodeError as err:
        raise InputError('{}: not a UTF-8 text file (byte {} at offset {})'.format(
            path, hex(err.object[err.start]), err.start)) from None
    except yaml.YAMLError as err:
        raise InputError(_yaml_message(path, err)) from None


def check_output_dir(path: Any, what: str = '--out') -> Path:
    """
    Create the output directory if needed and make sure it can be written, before any work.

    :returns: the directory as a Path.
    :raises InputError: naming the option, the path and why it cannot be used.
    """
    directory = Path(path)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise InputError('{} {}: exists and is not a directory'.format(what, path)) from None
    except OSError as err:
        raise InputError('{} {}: cannot create the directory: {}'.format(
            what, path, err.strerror or err)) from None
    if not directory.is_dir():
        raise InputError('{} {}: is not a directory'.format(what, path))
    probe = directory / '.t3mpc_write_test_{}'.format(os.getpid())
    try:
        probe.write_bytes(b'')
        probe.unlink()
    except OSError as err:
        raise InputError('{} {}: cannot write there: {}'.format(
            what, path, err.strerror or err)) from None
    return directory


def check_run_name(name: Any, where: str) -> str:
    """
    Return a run name that is safe as one directory under the output directory.

    :raises InputError: unless it is a non-empty string without a path separator, not
        '.' or '..' and at most 100 characters.
    """
    text = str(name)
    bad = (not text or len(text) > 100 or text in ('.', '..') or '/' in text
           or '\\' in text or '\0' in text or (os.altsep and os.altsep in text))
    if bad:
        raise InputError('{}: name = {!r} is invalid: must be a plain file name (no / or \\, '
                         'not . or .., 1-100 characters), since results go to '
                         'OUT/NAME'.format(where, text))
    return text


def load_scenario_mapping(name_or_path: str) -> Dict[str, Any]:
    """Read a scenario YAML into a mapping; InputError on a missing file or bad YAML."""
    try:
        path = resolve_scenario(name_or_path)
    except FileNotFoundError as err:
        raise InputError(str(err)) from None
    data = load_yaml(path)
    if not isinstance(data, dict):
        raise InputError('{}: a scenario file must hold a mapping (key: value lines), got {}'
                         .format(name_or_path, type(data).__name__))
    data.setdefault('name', path.stem)
    return data
