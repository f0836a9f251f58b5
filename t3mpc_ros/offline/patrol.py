"""
The patrol-security study behind ``patrol_security``: the observer's horizons, the tables.

:func:`run` measures how far ahead :mod:`t3mpc_ros.core.patrol_observer` predicts keyed
patrols; :func:`format_table`, :func:`format_tracking` and :func:`plot` write its results.
The executable is :mod:`t3mpc_ros.cli.patrol_security`.
"""

import dataclasses
import hashlib
from pathlib import Path
import time
from typing import Any, Dict, List

from t3mpc_ros.cli.errors import InputError
from t3mpc_ros.cli.files import check_output_dir, load_scenario_mapping
from t3mpc_ros.core.patrol_observer import horizon_table, ObserverSettings
from t3mpc_ros.core.scenario import scenario_from_mapping
from t3mpc_ros.offline.workers import map_jobs

SCENARIOS = ('chaotic_keyed', 'robot_chaotic_keyed')
FULL = {'patrols': 20, 'phases': 4, 'sigmas': (0.0, 0.001, 0.01), 'max_horizon': 120.0}
QUICK = {'patrols': 4, 'phases': 2, 'sigmas': (0.0, 0.01), 'max_horizon': 30.0}


def _tracking_run(job) -> Dict[str, Any]:
    """One key's closed loop: (scenario, key) -> its metrics (a worker's job)."""
    from t3mpc_ros.core.scenario import ClosedLoop, metrics
    run, key = job
    return metrics(run, ClosedLoop(run, key=key, patrol_id='patrol').run())


def tracking_rows(name: str, scenario, keys: int, seed: int,
                  jobs: int = 1) -> List[Dict[str, Any]]:
    """
    Run the scenario's closed loop (simulate's) on ``keys`` keys in both forms.

    :param jobs: worker processes (spawned) for the 2 x ``keys`` runs, which are
        independent and deterministic: the rows are the same for any ``jobs``.
    :returns: one row per form: RMSE after settling per state (the median over the keys,
        the root mean square over them, and every key's), fallbacks summed, and the keys'
        count.
    """
    import numpy as np
    forms = []
    for form, ref in (('initial condition keyed', dataclasses.replace(
            scenario.reference, key_horizon=0.0)), ('keyed horizon', scenario.reference)):
        forms.append((form, dataclasses.replace(scenario, reference=ref)))
    work = [(run, hashlib.sha256('patrol_security tracking key {} {}'.format(
        seed, i).encode()).digest()) for _, run in forms for i in range(keys)]
    results = map_jobs(_tracking_run, work, jobs)
    rows = []
    for n, (form, _) in enumerate(forms):
        mine = results[n * keys:(n + 1) * keys]
        rmse = np.array([result['rmse_after_settle'] for result in mine])
        rows.append({'scenario': name, 'form': form, 'keys': keys,
                     'median_after_settle': np.median(rmse, axis=0).tolist(),
                     'rms_after_settle': np.sqrt(np.mean(rmse ** 2, axis=0)).tolist(),
                     'per_key_after_settle': rmse.tolist(),
                     'fallbacks': sum(int(result['fallbacks']) for result in mine)})
    return rows


def format_tracking(rows: List[Dict[str, Any]]) -> str:
    """Return the Markdown table of the tracking rows (with the keyed/plain ratio)."""
    lines = ['RMSE after settling, median over the keys (x1 / x2 / x3).', '',
             '| scenario | form | keys | RMSE x1 / x2 / x3 | ratio to the initial-condition '
             'form | fallbacks |', '|---|---|---|---|---|---|']
    for row in rows:
        base = next(r for r in rows if r['scenario'] == row['scenario']
                    and r['form'] == 'initial condition keyed')
        ratio = ' / '.join('{:.2f}'.format(a / b) if b > 0 else '-' for a, b in zip(
            row['median_after_settle'], base['median_after_settle']))
        lines.append('| {} | {} | {} | {} | {} | {} |'.format(
            row['scenario'], row['form'], row['keys'],
            ' / '.join('{:.4f}'.format(v) for v in row['median_after_settle']), ratio,
            row['fallbacks']))
    return '\n'.join(lines)


def _settings(args) -> Dict[str, Any]:
    """Return the run's settings (the --quick or full defaults, overridden by options)."""
    base = dict(QUICK if args.quick else FULL)
    for name in ('patrols', 'phases', 'sigmas', 'max_horizon'):
        if getattr(args, name) is not None:
            base[name] = getattr(args, name)
    if base['patrols'] < 1 or base['phases'] < 1 or args.tracking < 0 or args.jobs < 1:
        raise InputError('--patrols = {}, --phases = {}, --jobs = {} must be >= 1 and '
                         '--tracking = {} >= 0'.format(base['patrols'], base['phases'],
                                                       args.jobs, args.tracking))
    base['observer'] = ObserverSettings(window=args.window, distance=args.distance,
                                        max_horizon=float(base['max_horizon']))
    for sigma in base['sigmas']:
        ObserverSettings(sigma=sigma)           # the range check, naming the value
    return base


def run(args) -> Dict[str, Any]:
    """Measure every scenario in both forms; return the JSON result."""
    cfg = _settings(args)
    references = []
    for name in args.scenarios:
        scenario = scenario_from_mapping(load_scenario_mapping(name), name)
        ref = scenario.reference
        if ref.kind != 'chaotic' or ref.key_horizon <= 0.0:
            raise InputError('{}: reference.kind = {!r}, key_horizon = {!r}: a chaotic '
                             'reference with key_horizon > 0 is needed'.format(
                                 name, ref.kind, ref.key_horizon))
        references.append((scenario.name, ref, scenario))
    check_output_dir(args.out)
    key = hashlib.sha256('patrol_security test key {}'.format(args.seed).encode()).digest()
    rows, start = [], time.monotonic()
    tracking = []
    for name, ref, scenario in references:
        if args.tracking > 0:
            tracking.extend(tracking_rows(name, scenario, args.tracking, args.seed,
                                          args.jobs))
        for form, settings in (('initial condition keyed', dataclasses.replace(
                ref, key_horizon=0.0)), ('keyed horizon', ref)):
            for row in horizon_table(settings, cfg['observer'], key, cfg['patrols'],
                                     cfg['sigmas'], cfg['phases'], seed=args.seed):
                row.update({'scenario': name, 'form': form, 'key_horizon': ref.key_horizon,
                            'key_blend': ref.key_blend})
                rows.append(row)
    observer = dataclasses.asdict(cfg['observer'])
    observer.pop('sigma')
    return {'rows': rows, 'tracking': tracking, 'observer': observer, 'patrols': cfg['patrols'],
            'phases': cfg['phases'], 'seed': args.seed, 'quick': bool(args.quick),
            'wall_s': time.monotonic() - start}


def format_table(result: Dict[str, Any]) -> str:
    """Return the Markdown table of the horizons."""
    obs = result['observer']
    lines = ['Horizon (s) within d = {:g} m after W = {:g} s of observations, {} patrols x {} '
             'window ends (capped at {:g} s).'.format(obs['distance'], obs['window'],
                                                      result['patrols'], result['phases'],
                                                      obs['max_horizon']), '',
             '| scenario | form | sigma [m] | median | p10 | p90 | min | max | capped | '
             'bound H + blend | above it |', '|---|---|---|---|---|---|---|---|---|---|---|']
    for r in result['rows']:
        bound = '-' if r['bound'] is None else '{:.2f}'.format(r['bound'])
        exceed = '-' if r['exceed'] is None else str(r['exceed'])
        lines.append('| {} | {} | {:g} | {:.2f} | {:.2f} | {:.2f} | {:.2f} | {:.2f} | {} | {} '
                     '| {} |'.format(r['scenario'], r['form'], r['sigma'], r['median'],
                                     r['p10'], r['p90'], r['min'], r['max'], r['censored'],
                                     bound, exceed))
    return '\n'.join(lines)


def plot(result: Dict[str, Any], path: Path) -> str:
    """Plot median and p10-p90 of the horizon against sigma, per scenario and form."""
    from t3mpc_ros.plots import plt
    names = sorted({r['scenario'] for r in result['rows']})
    fig, axes = plt.subplots(1, len(names), figsize=(5.5 * len(names), 4.0), squeeze=False)
    for ax, name in zip(axes[0], names):
        for form, marker in (('initial condition keyed', 'o'), ('keyed horizon', 's')):
            rows = [r for r in result['rows'] if r['scenario'] == name and r['form'] == form]
            x = list(range(len(rows)))
            med = [r['median'] for r in rows]
            err = [[m - r['p10'] for m, r in zip(med, rows)],
                   [r['p90'] - m for m, r in zip(med, rows)]]
            ax.errorbar(x, med, yerr=err, marker=marker, capsize=4, label=form)
            ax.set_xticks(x, ['{:g}'.format(r['sigma']) for r in rows])
            if rows and rows[0]['bound'] is not None and form == 'keyed horizon':
                ax.axhline(rows[0]['bound'], color='k', ls='--', lw=1,
                           label='H + blend = {:g} s'.format(rows[0]['bound']))
        ax.set_yscale('log')
        ax.set_xlabel('noise sigma [m]')
        ax.set_ylabel('prediction horizon [s] (median, p10-p90)')
        ax.set_title(name)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)
