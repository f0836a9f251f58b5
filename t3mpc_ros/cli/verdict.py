"""
The verdict on a run that did run, shared by ``simulate`` and ``bringup``.

:func:`run_outcome` (diverged or not, the fallback share against ``max_fallback_share``, the
exit code), :func:`failure_line` (its one-line notice) and :func:`overall_exit`.
"""

from typing import Any, Dict, Iterable, Optional

from t3mpc_ros.cli.errors import EXIT_DIVERGED, EXIT_FALLBACKS, EXIT_OK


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
