"""
The tables of ``compare``: cells over draws and seeds, the per-draw rows, table.md.

Everything here is computed from the per-seed runs of ``compare.json`` alone, so
``compare --render`` rebuilds the same rows and the same table.  Statistics:
:mod:`t3mpc_ros.core.comparison_stats`.
"""

import math
from typing import Any, Dict, List, Sequence, Tuple

import numpy as np
from t3mpc_ros.core import comparison as cmp
from t3mpc_ros.core import comparison_stats as cst
from t3mpc_ros.output import cell

#: Table 3 of the paper (RMSE of x1, x2, x3); the paper does not say on which scenario.
PUBLISHED = {'smc-t1': (1.3157, 1.0981, 1.5175), 'smc-it2': (1.2871, 0.2107, 0.1289),
             'mpc-t3': (0.0124, 0.0257, 0.0791)}
PUBLISHED_NAMES = {'smc-t1': 'Type-1 fuzzy based SMC [17]',
                   'smc-it2': 'Type-2 fuzzy based SMC [16]', 'mpc-t3': 'Proposed Method'}
#: The pairs the reading rests on: (A, B, what A against B measures).
PAIRS = (('mpc-t3', 'mpc-t3-p1', 'preview, MPC'),
         ('smc-t1-pv', 'smc-t1', 'preview, T1 SMC'),
         ('smc-it2-pv', 'smc-it2', 'preview, IT2 SMC'),
         ('mpc-t3', 'smc-t1-pv', 'controller, both with preview'),
         ('mpc-t3', 'smc-it2-pv', 'controller, both with preview'),
         ('mpc-t3-p1', 'smc-t1', 'controller, both one-step'),
         ('mpc-t3-p1', 'smc-it2', 'controller, both one-step'),
         ('mpc-t3', 'mpc-it2', 'type 3 against IT2'),
         ('mpc-t3', 'mpc-t1', 'type 3 against T1'),
         ('mpc-t3', 'mpc-none', 'the estimate'),
         ('mpc-oracle', 'mpc-t3', 'a perfect estimate'),
         ('smc-t1', 'asmc-t1', 'strong against cited T1 SMC'),
         ('smc-it2', 'asmc-it2', 'strong against cited IT2 SMC'),
         ('mpc-t3', 'asmc-t1', 'MPC against cited T1 SMC'),
         ('mpc-t3', 'asmc-it2', 'MPC against cited IT2 SMC'))
REFERENCE = 'mpc-t3'
Cells = Dict[Tuple[str, str], Dict[str, Any]]


def _values(row: Dict[str, Any], key: str, n: int) -> List[float]:
    values = row.get(key) or []
    out = [math.nan if v is None else float(v) for v in values][:n]
    return out + [math.nan] * (n - len(out))


def _effort(row: Dict[str, Any]) -> List[float]:
    """Return max |u| and mean |delta u| over the channels, and the share at a bound."""
    u = [v for v in _values(row, 'max_abs_u', 3) if math.isfinite(v)]
    du = [v for v in _values(row, 'mean_abs_du', 3) if math.isfinite(v)]
    share = row.get('share_at_bound')
    return [max(u) if u else math.nan, float(np.mean(du)) if du else math.nan,
            math.nan if share is None else float(share)]


def cells(runs: Sequence[Dict[str, Any]]) -> Cells:
    """
    Group the runs into cells: (controller, scenario) -> arrays over (draw, seed).

    :returns: per cell 'draws', 'seeds', 'after' and 'whole' (RMSE after settling and over
        the run, shape (D, S, 3)), 'effort' (max |u|, mean |delta u|, share at a bound, shape
        (D, S, 3)), 'preview', 'violation', 'compute_us', 'completed'.  A missing run is NaN.
    """
    grouped: Dict[Tuple[str, str], List[Dict[str, Any]]] = {}
    for row in runs:
        grouped.setdefault((row['controller'], row['scenario']), []).append(row)
    out: Cells = {}
    for key, group in grouped.items():
        draws = sorted({int(r.get('draw', 0)) for r in group})
        seeds = sorted({r['seed'] for r in group})
        arrays = {name: np.full((len(draws), len(seeds), 3), math.nan)
                  for name in ('after', 'whole', 'effort')}
        for r in group:
            at = (draws.index(int(r.get('draw', 0))), seeds.index(r['seed']))
            arrays['after'][at] = _values(r, 'rmse_after_settle', 3)
            arrays['whole'][at] = _values(r, 'rmse', 3)
            arrays['effort'][at] = _effort(r)
        out[key] = dict(arrays, draws=draws, seeds=seeds,
                        preview=next((r['preview'] for r in group if r.get('preview')), None),
                        violation=max(r.get('max_bound_violation') or 0.0 for r in group),
                        compute_us=float(np.nanmedian([r.get('compute_median_us', math.nan)
                                                       for r in group])),
                        completed=all(r.get('completed') for r in group))
        out[key]['point'] = cst.point(out[key]['after']).tolist()
        out[key]['ci95'] = cst.bootstrap_interval(out[key]['after']).tolist()
        out[key]['sum'] = float(cst.point(out[key]['after'].sum(axis=2, keepdims=True))[0])
    return out


def tests_against(table: Cells, a: str, b: str, scenario: str):
    """Return the paired tests of a against b on a scenario (None if either is missing)."""
    ca, cb = table.get((a, scenario)), table.get((b, scenario))
    if ca is None or cb is None or ca['after'].shape != cb['after'].shape:
        return None
    with_sum = [np.concatenate([c['after'], c['after'].sum(axis=2, keepdims=True)], axis=2)
                for c in (ca, cb)]
    return cst.paired_tests(*with_sum)


def draw_rows(table: Cells) -> List[Dict[str, Any]]:
    """Return one row per controller, scenario and draw (the ``rows`` of compare.json)."""
    rows = []
    for (controller, scenario), c in sorted(table.items()):
        tests = tests_against(table, controller, REFERENCE, scenario)
        for d, draw in enumerate(c['draws']):
            after, whole, eff = c['after'][d], c['whole'][d], c['effort'][d]
            seed_ci = cst.bootstrap_interval(after[None])
            rows.append({
                'controller': controller, 'scenario': scenario, 'draw': draw,
                'seeds': c['seeds'], 'preview': c['preview'],
                'rmse_after_settle': np.mean(after, axis=0).tolist(),
                'rmse': np.mean(whole, axis=0).tolist(),
                'max_abs_u': float(np.max(eff[:, 0])),
                'mean_abs_du': float(np.mean(eff[:, 1])),
                'share_at_bound': float(np.mean(eff[:, 2])),
                'rmse_after_settle_ci95_seeds': seed_ci.tolist(),
                'cell_median': c['point'], 'cell_ci95_low': c['ci95'][0],
                'cell_ci95_high': c['ci95'][1],
                'paired_vs_{}'.format(REFERENCE): None if tests is None else tests[d]})
    return rows


# ------------------------------------------------------------------------------ markdown
def num(value: float) -> str:
    """Four decimals as in Table 3, or two significant digits below 1e-3."""
    # An infinite RMSE (a run that overflowed) is no figure either: n/a, as NaN is.
    return cell(float(value) if math.isfinite(value) else None, 4, exponent_below=1e-3)


def _mark(table: Cells, controller: str, scenario: str, j: int) -> str:
    """'-' / '+' when lower / higher than mpc-t3 significantly in every draw."""
    if controller == REFERENCE:
        return ''
    tests = tests_against(table, controller, REFERENCE, scenario)
    if tests is None:
        return ''
    return {'lower': ' (-)', 'higher': ' (+)', '': ''}[cst.survives(cst.verdict(tests, j))]


def _preview_text(preview) -> str:
    if not preview:
        return 'n/a'
    return '{}{}'.format(preview['samples'], ' + ff' if preview['feedforward'] else '')


def _scenario_lines(table: Cells, name: str) -> List[str]:
    lines = ['## {}'.format(name), '',
             '| controller | preview | x1 | x2 | x3 | sum | whole run x1 / x2 / x3 | '
             'max abs u | mean abs du | at bound | viol. | step [us] |',
             '|---|---|---|---|---|---|---|---|---|---|---|---|']
    for controller in cmp.CONTROLLERS:
        c = table.get((controller, name))
        if c is None:
            continue
        flag = '' if c['completed'] else ' (stopped early)'
        states = ['{} [{}, {}]{}'.format(num(c['point'][j]), num(c['ci95'][0][j]),
                                         num(c['ci95'][1][j]), _mark(table, controller, name, j))
                  for j in range(3)]
        whole = ' / '.join(num(v) for v in cst.point(c['whole']))
        eff = cst.point(c['effort'])
        lines.append('| {}{} | {} | {} | {} | {} | {}{} | {} | {:.3g} | {:.3g} | {:.0%} | '
                     '{:.1e} | {:.0f} |'.format(
                         controller, flag, _preview_text(c['preview']), *states, num(c['sum']),
                         _mark(table, controller, name, 3), whole, eff[0], eff[1], eff[2],
                         c['violation'], c['compute_us']))
    return lines + ['']


def _pair_cell(tests, j: int) -> str:
    count = cst.verdict(tests, j)
    verdict = cst.survives(count)
    text = '{}/{} lower, {}/{} higher'.format(
        count['lower'], count['draws'], count['higher'], count['draws'])
    return '**{}**'.format(verdict) if verdict else text


def pair_lines(table: Cells, scenarios: Sequence[str]) -> List[str]:
    """Return the pairs section: ratios of medians and the significance per draw."""
    lines = ['## Pairs: what preview buys and what the controller buys', '',
             'A against B on the same draws and seeds: the ratio of the median sums '
             '(A / B, < 1: A lower) and, per state and for the sum, in how many draws A is '
             'significantly lower or higher (paired t test over the seeds, p < {}); '
             '**lower** / **higher**: in every draw.'.format(cst.ALPHA), '',
             '| scenario | A | B | what | sum A / B | x1 | x2 | x3 | sum |',
             '|---|---|---|---|---|---|---|---|---|']
    for name in scenarios:
        for a, b, what in PAIRS:
            tests = tests_against(table, a, b, name)
            if tests is None:
                continue
            ratio = table[(a, name)]['sum'] / table[(b, name)]['sum'] \
                if table[(b, name)]['sum'] > 0 else math.nan
            lines.append('| {} | {} | {} | {} | {:.3g} | {} |'.format(
                name, a, b, what, ratio, ' | '.join(_pair_cell(tests, j) for j in range(4))))
    return lines + ['']


def survivor_lines(table: Cells, scenarios: Sequence[str]) -> List[str]:
    """Return the section listing every pair difference significant the same way in all draws."""
    names = ('x1', 'x2', 'x3', 'sum')
    lines = ['## What survives every draw', '',
             'Every pair of the section above whose difference is significant with the same '
             'sign in every draw, with the medians of A and B.', '']
    for name in scenarios:
        for a, b, what in PAIRS:
            tests = tests_against(table, a, b, name)
            if tests is None:
                continue
            for j, state in enumerate(names):
                verdict = cst.survives(cst.verdict(tests, j))
                if not verdict:
                    continue
                va, vb = ((table[(c, name)]['point'] + [table[(c, name)]['sum']])[j]
                          for c in (a, b))
                lines.append('- {}: {} {} than {} on {} ({} against {}; {})'.format(
                    name, a, verdict, b, state, num(va), num(vb), what))
    if len(lines) == 4:
        lines.append('- nothing (with one seed per draw no difference can be tested)')
    return lines + ['']


def _published_lines(table: Cells, scenarios: Sequence[str]) -> List[str]:
    lines = ['## Beside the published Table 3', '',
             'The paper prints one RMSE per method and does not say for which scenario, '
             'reference, F, d or initial state (ERRATA section 5); its table appears in the '
             'constrained-case section.', '',
             '| method | paper x1 | paper x2 | paper x3 | scenario | measured x1 | x2 | x3 |',
             '|---|---|---|---|---|---|---|---|']
    for controller in ('smc-t1', 'smc-it2', 'mpc-t3'):
        for name in [s for s in scenarios if s in cmp.SCENARIOS[:3]]:
            c = table.get((controller, name))
            if c is not None:
                lines.append('| {} (`{}`) | {} | {} | {} | {} | {} | {} | {} |'.format(
                    PUBLISHED_NAMES[controller], controller, *PUBLISHED[controller], name,
                    *(num(v) for v in c['point'])))
    return lines + ['']


def _ablation_lines(table: Cells, scenarios: Sequence[str]) -> List[str]:
    lines = ['## Ablation: RMSE relative to mpc-t3, every state', '',
             'Median RMSE after settling of each controller divided by that of mpc-t3 on the '
             'same scenario, x1 / x2 / x3 (> 1: worse than mpc-t3).', '',
             '| controller | ' + ' | '.join(scenarios) + ' |',
             '|---|' + '---|' * len(scenarios)]
    for controller in cmp.CONTROLLERS:
        cells_text = []
        for name in scenarios:
            c, base = table.get((controller, name)), table.get((REFERENCE, name))
            if c is None or base is None:
                cells_text.append('')
                continue
            cells_text.append(' / '.join('{:.2f}'.format(v / b) if b > 0 else 'n/a'
                                         for v, b in zip(c['point'], base['point'])))
        lines.append('| {} | {} |'.format(controller, ' | '.join(cells_text)))
    return lines + ['']


def format_table(runs: Sequence[Dict[str, Any]], settings: Dict[str, Any]) -> str:
    """Return table.md: per scenario the cells, then the pairs, the paper, the ablation."""
    table = cells(runs)
    scenarios = [s for s in cmp.ALL_SCENARIOS if any(k[1] == s for k in table)]
    lines = ['# Table 3, measured', '',
             'RMSE of z - r per chained state after the settling time: the median over {} '
             'tuning draw(s) of the mean over {} held-out seed(s) ({}), with its 95 % '
             'bootstrap interval over draws and seeds together [low, high]; every controller '
             'tuned in each draw with the same budget of {} candidate(s) on {} training '
             'seed(s) (docs/compare.md). (-) / (+): lower / higher than mpc-t3 significantly '
             '(paired t test over seeds, p < {}) in every draw. `preview`: reference samples '
             "the controller sees ahead (+ ff: and the reference's inputs). `sum` is x1 + "
             'x2 + x3, what the tuning minimises (on the training seeds); `max abs u` the '
             'largest |command|, `mean abs du` the mean |change per sample| over the '
             'channels, `at bound` the share of samples with a bounded quantity at its bound, '
             '`viol.` the largest bound violation, `step` the median compute time per step '
             '(us, this run, shared machine); effort columns are medians over draws of the '
             'mean over seeds.'.format(
                 settings['draws'], settings['seeds'],
                 ', '.join(str(s) for s in settings['eval_seeds']), settings['budget'],
                 settings['train_seeds'], cst.ALPHA), '']
    for name in scenarios:
        lines += _scenario_lines(table, name)
    lines += pair_lines(table, scenarios)
    lines += survivor_lines(table, scenarios)
    lines += _published_lines(table, scenarios)
    lines += _ablation_lines(table, scenarios)
    return '\n'.join(lines)


__all__ = ('PAIRS', 'PUBLISHED', 'cells', 'draw_rows', 'format_table', 'num', 'pair_lines',
           'survivor_lines', 'tests_against')
