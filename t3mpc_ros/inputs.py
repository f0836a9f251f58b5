"""
Reading what a user hands the executables: YAML files, arguments, output paths.

Every failure here is an :class:`InputError` whose message is one line saying what is wrong,
with which value and what is allowed, so that ``simulate``, ``bringup``, ``report`` and the
nodes' start-up print one line and exit with :data:`EXIT_BAD_INPUT` (docs/errors.md).

* :func:`load_yaml` reads a file as UTF-8 YAML and rejects duplicate keys (PyYAML lets the
  last one win silently); a syntax error is reported as ``FILE:LINE:COLUMN: problem``.
* :class:`OneLineParser` is an ``argparse.ArgumentParser`` whose usage errors are one line.
* :func:`check_output_dir` and :func:`check_run_name` are run before any work, so that an
  output that cannot be written fails at once rather than after the whole run.

The verdict on a run that did run is here too, shared by ``simulate`` and ``bringup``:
:func:`run_outcome` (diverged or not, the fallback share against ``max_fallback_share``,
the exit code), :func:`failure_line` (its one-line notice) and :func:`overall_exit`.
"""

import argparse
import os
from pathlib import Path
import sys
from typing import Any, Dict, Iterable, NoReturn, Optional

import yaml

#: Exit codes shared by the executables (docs/errors.md).
EXIT_OK = 0
EXIT_FAILED = 1          # a node died (bringup), or an internal error
EXIT_BAD_INPUT = 2       # bad argument, file, key or value: nothing was run
EXIT_DIVERGED = 3        # a run stopped because it diverged (simulate, bringup)
EXIT_FALLBACKS = 4       # a run completed but too many QP steps fell back (simulate, bringup)


class InputError(Exception):
    """Bad command-line input or input file; the message says what and where (one line)."""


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


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line and exit code 2."""

    def error(self, message: str) -> NoReturn:
        """Print ``prog: message (see prog --help)`` and exit with EXIT_BAD_INPUT."""
        text = ' '.join(message.split())
        print('{}: {} (see {} --help)'.format(self.prog, text, self.prog), file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)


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


def one_line(err: BaseException, prefix: Optional[str] = None) -> str:
    """Return an error message on one line (newlines and runs of spaces collapsed)."""
    text = ' '.join(str(err).split()) or type(err).__name__
    return '{}: {}'.format(prefix, text) if prefix else text


def run_outcome(max_fallback_share: float, stop_reason: str, divergence: str,
                fallbacks: Optional[int], steps: Optional[int]) -> Dict[str, Any]:
    """
    Return the verdict on a run, as ``simulate`` and ``bringup`` write it in result.json.

    ``completed`` (no early stop), ``stop_reason`` ('' or why the run stopped early:
    'diverged', or the plant's reason such as 'theta_limit'), ``diverged``, ``divergence``
    (the sample, state and value, from :func:`t3mpc_ros.core.scenario.divergence`),
    ``fallback_share`` (fallbacks / steps), ``fallback_steps`` (those steps),
    ``max_fallback_share``, ``excessive_fallbacks``
    (the share exceeds it) and ``exit_code``: EXIT_DIVERGED for a run that stopped early,
    else EXIT_FALLBACKS for excessive fallbacks, else EXIT_OK.

    :param max_fallback_share: the scenario's bound on the share of fallback steps.
    :param stop_reason: '' for a run that ran its whole duration.
    :param divergence: why it diverged ('' if it did not).
    :param fallbacks: QP steps that fell back (status ``fallback_*``; None: not known,
        then the share and ``excessive_fallbacks`` are None and cannot fail the run).
    :param steps: the steps those fallbacks were counted over.
    """
    share = None if fallbacks is None or steps is None else fallbacks / max(steps, 1)
    excessive = None if share is None else share > max_fallback_share
    code = EXIT_DIVERGED if stop_reason else EXIT_FALLBACKS if excessive else EXIT_OK
    return {'completed': not stop_reason, 'stop_reason': stop_reason,
            'diverged': stop_reason == 'diverged', 'divergence': divergence,
            'fallback_share': share, 'fallback_steps': steps,
            'max_fallback_share': max_fallback_share, 'excessive_fallbacks': excessive,
            'exit_code': code}


def failure_line(result: Dict[str, Any]) -> Optional[str]:
    """
    Return the one-line notice of a run that ended with a non-zero code, or None.

    :param result: a result holding :func:`run_outcome`'s keys, ``scenario``, ``steps``
        (the samples run) and ``fallbacks``.
    """
    if result['exit_code'] == EXIT_DIVERGED:
        why = result['divergence'] or 'the plant stopped: {}'.format(result['stop_reason'])
        return '{} stopped after {} steps: {} (exit {})'.format(
            result['scenario'], result['steps'], why, EXIT_DIVERGED)
    if result['exit_code'] == EXIT_FALLBACKS:
        return ('{}: {} of {} steps ({:.1%}) were QP fallbacks, more than max_fallback_share '
                '= {:g} (exit {})'.format(
                    result['scenario'], result['fallbacks'], result['fallback_steps'],
                    result['fallback_share'], result['max_fallback_share'], EXIT_FALLBACKS))
    return None


def overall_exit(codes: Iterable[int]) -> int:
    """Return the exit code of several runs: 3 if any diverged, else the largest."""
    codes = set(codes) or {EXIT_OK}
    return EXIT_DIVERGED if EXIT_DIVERGED in codes else max(codes)
