"""
Statistics of the comparison: cells over tuning draws and seeds, intervals, paired tests.

A cell is one controller on one scenario: an array R of shape (draws, seeds, k) (k values
per run, e.g. the RMSE of x1, x2, x3 after settling).  The seeds are the same held-out seeds
in every draw and for every controller, so runs pair up by (draw, seed).

* point value: the median over draws of the mean over seeds (:func:`point`);
* 95 % interval over draws and seeds together (:func:`bootstrap_interval`): B resamples,
  each drawing D draws and S seeds with replacement (the same seed indices in every drawn
  draw, since seeds pair across draws), of the point value; the 2.5 and 97.5 percentiles.
  A fixed generator makes the interval a function of the data alone (``--render`` gives
  the same table).  With one draw and one seed the interval is the point;
* paired test per draw (:func:`paired_tests`): for each draw, a two-sided paired t test
  over the seeds of controller A against controller B (scipy's ``ttest_rel``), per value;
  a difference is significant in that draw when p < :data:`ALPHA`; differences within
  :data:`ROUND_OFF` (relative) of the values are round-off and are not tested.  A
  difference *survives every draw* when it is significant with the same sign in all of them
  (:func:`verdict`).
"""

from typing import Dict, List, Optional, Sequence

import numpy as np
from scipy import stats

ALPHA = 0.05
#: Differences within this share of the values are round-off (the solvers' and the float
#: arithmetic's), not effects: not tested.
ROUND_OFF = 1.0e-9
BOOTSTRAP = 2000
BOOTSTRAP_SEED = 22


def point(values: np.ndarray) -> np.ndarray:
    """
    Return the median over draws of the mean over seeds.

    :param values: shape (draws, seeds, k).
    :returns: shape (k,).
    """
    values = np.asarray(values, float)
    return np.median(np.mean(values, axis=1), axis=0)


def bootstrap_interval(values: np.ndarray, reps: int = BOOTSTRAP,
                       seed: int = BOOTSTRAP_SEED) -> np.ndarray:
    """
    Return the 95 % bootstrap interval of :func:`point` over draws and seeds.

    :param values: shape (draws, seeds, k).
    :param reps: number of resamples.
    :param seed: seed of the resampling generator.
    :returns: shape (2, k): the 2.5 and 97.5 percentiles.
    """
    values = np.asarray(values, float)
    draws, seeds = values.shape[:2]
    if draws * seeds <= 1:
        p = point(values)
        return np.vstack([p, p])
    rng = np.random.default_rng(seed)
    idx_d = rng.integers(0, draws, (reps, draws))
    idx_s = rng.integers(0, seeds, (reps, seeds))
    sample = values[idx_d[:, :, None], idx_s[:, None, :]]          # (reps, D, S, k)
    resampled = np.median(np.mean(sample, axis=2), axis=1)         # (reps, k)
    return np.percentile(resampled, [2.5, 97.5], axis=0)


def paired_tests(a: np.ndarray, b: np.ndarray) -> List[List[Optional[Dict[str, float]]]]:
    """
    Return, per draw and value, the paired t test over seeds of a against b.

    :param a: shape (draws, seeds, k), controller A.
    :param b: same shape, controller B (the same draws and seeds).
    :returns: [draw][value] -> {'diff': mean of a - b, 'p': two-sided p value} or None when
        it cannot be tested (fewer than 2 seeds, every difference equal, or every
        difference within :data:`ROUND_OFF` of the values).
    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape != b.shape:
        raise ValueError('paired_tests: shapes differ, {} and {}'.format(a.shape, b.shape))
    out = []
    for d in range(a.shape[0]):
        row = []
        for j in range(a.shape[2]):
            diff = a[d, :, j] - b[d, :, j]
            scale = ROUND_OFF * float(np.mean(np.abs(a[d, :, j]) + np.abs(b[d, :, j])))
            if len(diff) < 2 or not np.all(np.isfinite(diff)) or np.ptp(diff) == 0.0 or \
                    np.max(np.abs(diff)) <= scale:
                row.append(None)
                continue
            p = float(stats.ttest_rel(a[d, :, j], b[d, :, j]).pvalue)
            row.append({'diff': float(np.mean(diff)), 'p': p})
        out.append(row)
    return out


def verdict(tests: Sequence[Sequence[Optional[Dict[str, float]]]], j: int) -> Dict[str, int]:
    """
    Count the draws where A is significantly lower or higher than B in value j.

    :returns: {'lower': n, 'higher': n, 'draws': D}; a difference survives every draw when
        'lower' or 'higher' equals 'draws'.
    """
    lower = higher = 0
    for row in tests:
        t = row[j]
        if t is not None and t['p'] < ALPHA:
            lower += t['diff'] < 0.0
            higher += t['diff'] > 0.0
    return {'lower': int(lower), 'higher': int(higher), 'draws': len(tests)}


def survives(count: Dict[str, int]) -> str:
    """Return 'lower' or 'higher' when significant the same way in every draw, else ''."""
    if count['draws'] and count['lower'] == count['draws']:
        return 'lower'
    if count['draws'] and count['higher'] == count['draws']:
        return 'higher'
    return ''


__all__ = ('ALPHA', 'bootstrap_interval', 'paired_tests', 'point', 'survives', 'verdict')
