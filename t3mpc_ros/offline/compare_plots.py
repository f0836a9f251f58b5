"""
The figures of ``compare``: the paper's Figs. 4-10 with every controller, and the table.

* ``SCENARIO/states.png`` (Figs. 4, 6, 8): every controller's x1, x2, x3 against the
  reference (draw 0, held-out seed 0);
* ``SCENARIO/controls.png`` (Figs. 5, 7, 10): u1, u2, the virtual input V (what the bounds
  of (61) apply to, with the bound lines) and the plant input u3 = V + alpha x1 - fhat;
* ``SCENARIO/initialisations.png``: mpc-t3 from every held-out seed's initial state (the
  paper's multiple initialisations);
* ``chaotic/phase2d.png``, ``phase3d.png`` (Fig. 9), for mpc-t3, with its other plots in
  ``chaotic/mpc-t3/`` (:func:`t3mpc_ros.plots.plot_run`);
* ``comparison.png``: the table's medians with their 95 % intervals, per scenario and
  state, on a linear axis from 0: a difference of 1e-16 is drawn as none.
"""

from pathlib import Path
from typing import Any, Dict, Mapping

import numpy as np
from t3mpc_ros.core import comparison as cmp
from t3mpc_ros.offline.compare_table import cells
from t3mpc_ros.plots import plot_run, plt, save

#: The paper's figures: number -> (scenario, kind).
FIGURES = {4: ('unconstrained', 'states'), 5: ('unconstrained', 'controls'),
           6: ('constrained_pulse', 'states'), 7: ('constrained_pulse', 'controls'),
           8: ('chaotic', 'states'), 9: ('chaotic', 'phase2d'), 10: ('chaotic', 'controls')}


def _colour(controller: str):
    return plt.get_cmap('tab20')(cmp.CONTROLLERS.index(controller) % 20)


def _finish(fig, axes, title: str, path: Path, legend: Dict[str, Any]) -> str:
    """Label, lay out and write one of the stacked figures; return the file."""
    axes[0].legend(loc='upper right', **legend)
    axes[-1].set_xlabel('t [s]')
    fig.suptitle(title)
    fig.subplots_adjust(left=0.1, right=0.98, top=0.94, bottom=0.07, hspace=0.15)
    return save(fig, path, tight=False)


def _plot_state_lines(out: Path, file: str, title: str, lines, height: float,
                      legend: Dict[str, Any]) -> str:
    """Write states x1..x3 of (label, arrays, colour or None) lines and the reference."""
    fig, axes = plt.subplots(3, 1, figsize=(9, height), sharex=True)
    first = lines[0][1]
    for i, ax in enumerate(axes):
        ax.plot(first['t'], first['r'][:, i], 'k--', lw=1.4, label='reference')
        for label, a, colour in lines:
            ax.plot(a['t'], a['z'][:, i], lw=0.9, color=colour, label=label)
        ax.set_ylabel('x{}'.format(i + 1))
        ax.grid(True, alpha=0.3)
    return _finish(fig, axes, title, out / file, legend)


def plot_states(out: Path, name: str, runs: Mapping[str, Dict[str, Any]]) -> str:
    """Write every controller's states against the reference; return the file."""
    lines = [(controller, a, _colour(controller)) for controller, a in runs.items()]
    return _plot_state_lines(out, 'states.png', '{}: states of every controller (draw 0, '
                             'seed 0)'.format(name), lines, 8, {'fontsize': 6, 'ncol': 4})


def plot_controls(out: Path, name: str, runs: Mapping[str, Dict[str, Any]],
                  bounds: Mapping[str, Any]) -> str:
    """Write u1, u2, V (with its bounds) and u3 of every controller; return the file."""
    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    labels = ('u1', 'u2', 'V (bounded)', 'u3 = V + alpha x1 - fhat')
    for controller, a in runs.items():
        series = (a['v'][:, 0], a['v'][:, 1], a['v'][:, 2], a['u'][:, 2])
        for ax, values in zip(axes, series):
            ax.plot(a['t'], values, lw=0.8, color=_colour(controller), label=controller)
    for i, ax in enumerate(axes[:3]):
        for value in (bounds['u_min'][i], bounds['u_max'][i]):
            if np.isfinite(value):
                ax.axhline(value, color='r', ls=':', lw=1.2)
    for ax, label in zip(axes, labels):
        ax.set_ylabel(label, fontsize=8)
        ax.grid(True, alpha=0.3)
    return _finish(fig, axes, '{}: control signals (red dotted: the bounds on v = (u1, u2, '
                   'V))'.format(name), out / 'controls.png', {'fontsize': 6, 'ncol': 4})


def plot_initialisations(out: Path, name: str, seeds: Mapping[Any, Dict[str, Any]]) -> str:
    """Write mpc-t3's states from every held-out seed's initial state; return the file."""
    lines = [('seed {}'.format(seed), a, None) for seed, a in sorted(seeds.items())]
    return _plot_state_lines(out, 'initialisations.png', '{}: mpc-t3 from each held-out '
                             'initial state (draw 0)'.format(name), lines, 7,
                             {'fontsize': 7, 'ncol': 3})


def write_figures(out: Path, runs, traces: Mapping[str, Dict[str, Any]],
                  scenarios: Mapping[str, Dict[str, Any]]) -> Dict[str, str]:
    """Write Figs. 4-10 with every controller and the bar plot; return name -> file."""
    figures: Dict[str, str] = {}
    for name, kept in traces.items():
        folder = Path(out) / name
        folder.mkdir(parents=True, exist_ok=True)
        mpc = scenarios[name].get('mpc') or {}
        bounds = {key: [float(v) for v in mpc.get(key, [default] * 3)]
                  for key, default in (('u_min', -np.inf), ('u_max', np.inf))}
        files = {'states': plot_states(folder, name, kept['all']),
                 'controls': plot_controls(folder, name, kept['all'], bounds),
                 'initialisations': plot_initialisations(folder, name, kept['seeds'])}
        a = kept['all'].get('mpc-t3')
        if a is not None and name == FIGURES[9][0]:
            run_files = plot_run(folder / 'mpc-t3', a['t'], a['z'], a['r'], a['u'],
                                 'mpc-t3, ' + name, ['u1', 'u2', 'u3'], a['fhat'], a['truth'])
            files.update(phase2d=run_files['phase2d'], phase3d=run_files['phase3d'])
        for key, file in files.items():
            figures['{}/{}'.format(name, key)] = file
    for number, (name, kind) in FIGURES.items():
        if '{}/{}'.format(name, kind) in figures:
            figures['fig{}'.format(number)] = figures['{}/{}'.format(name, kind)]
            if number == 9:
                figures['fig9_3d'] = figures['{}/phase3d'.format(name)]
    figures.update(write_bar_plot(out, runs))
    return figures


def write_bar_plot(out: Path, runs) -> Dict[str, str]:
    """Write out/comparison.png: medians and 95 % intervals, linear from 0; {'comparison': f}."""
    table = cells(runs)
    scenarios = [s for s in cmp.ALL_SCENARIOS if any(k[1] == s for k in table)]
    if not scenarios:
        return {}
    Path(out).mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(len(scenarios), 1, figsize=(11, 2.0 * len(scenarios)),
                             squeeze=False)
    width = 0.8 / len(cmp.CONTROLLERS)
    for ax, name in zip(axes[:, 0], scenarios):
        for j, controller in enumerate(cmp.CONTROLLERS):
            c = table.get((controller, name))
            if c is None:
                continue
            mid, (low, high) = np.array(c['point']), np.array(c['ci95'])
            # Linear axis from 0: a bar's length is the RMSE itself, so values that differ
            # by round-off look equal (a log axis spread 1e-16 over decades).
            ax.bar(np.arange(3) + (j - len(cmp.CONTROLLERS) / 2 + 0.5) * width, mid, width,
                   yerr=np.vstack([np.maximum(mid - low, 0), np.maximum(high - mid, 0)]),
                   color=_colour(controller), label=controller, capsize=1.5)
        ax.set_ylim(bottom=0.0)
        ax.set_xticks(range(3))
        ax.set_xticklabels(['x1', 'x2', 'x3'])
        ax.set_ylabel('RMSE', fontsize=8)
        ax.set_title(name, fontsize=8)
        ax.grid(True, axis='y', alpha=0.3)
    axes[0, 0].legend(fontsize=6, ncol=6, loc='upper left')
    fig.suptitle('RMSE after settling: median over draws, 95 % interval over draws and seeds')
    fig.subplots_adjust(left=0.07, right=0.98, top=0.96, bottom=0.02, hspace=0.45)
    return {'comparison': save(fig, Path(out) / 'comparison.png', tight=False)}


__all__ = ('FIGURES', 'write_bar_plot', 'write_figures')
