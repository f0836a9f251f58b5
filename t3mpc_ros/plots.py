"""
Plots of a closed-loop run, as in the paper's Figs. 4-10 (matplotlib, no display needed).

Used by ``simulate`` (from a :class:`~t3mpc_ros.core.scenario.Trace`) and by ``report``
(from a recorded bag); both pass plain arrays.
"""

from pathlib import Path
from typing import Dict, List, Optional

import matplotlib
matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402,I100 (backend must be chosen first)
import numpy as np  # noqa: E402,I100


#: How a reference (or the true F + d) is drawn: dashed, dark, above the line compared with it.
REFERENCE = {'color': 'k', 'linestyle': (0, (4, 3)), 'lw': 1.0, 'zorder': 3,
             'label': 'reference'}


def plot_run(out_dir: Path, t: np.ndarray, z: np.ndarray, r: np.ndarray, u: np.ndarray,
             title: str, u_labels: Optional[List[str]] = None,
             fhat: Optional[np.ndarray] = None,
             truth: Optional[np.ndarray] = None) -> Dict[str, str]:
    """
    Write states-vs-references, controls, 2-D and 3-D phase portraits (and the estimate).

    :param out_dir: directory to write PNG files into (created if needed).
    :param t: time [s], shape (n,).
    :param z: chained states, shape (n, 3).
    :param r: references, shape (n, 3).
    :param u: commands, shape (n, m).
    :param title: figure title prefix.
    :param u_labels: names of the command channels.
    :param fhat: estimate of F + d, shape (n,), optional.
    :param truth: true F + d, shape (n,), optional.
    :returns: mapping of plot kind to file path.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {}
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for i, ax in enumerate(axes):
        # The reference dashed on top of a wider state line: a state that tracks it
        # (lockstep: to the plot's resolution) would otherwise hide it.
        ax.plot(t, z[:, i], lw=2.2, alpha=0.75, label='x{}'.format(i + 1))
        ax.plot(t, r[:, i], **REFERENCE)
        ax.set_ylabel('x{}'.format(i + 1))
        ax.grid(True, alpha=0.3)
        ax.legend(loc='upper right', fontsize=8)
    axes[-1].set_xlabel('t [s]')
    fig.suptitle('{}: states and references'.format(title))
    files['states'] = save(fig, out_dir / 'states.png')

    labels = u_labels or ['u{}'.format(i + 1) for i in range(u.shape[1])]
    fig, axes = plt.subplots(u.shape[1], 1, figsize=(8, 2.2 * u.shape[1]), sharex=True)
    for i, ax in enumerate(np.atleast_1d(axes)):
        ax.plot(t, u[:, i], lw=1.0)
        ax.set_ylabel(labels[i])
        ax.grid(True, alpha=0.3)
    np.atleast_1d(axes)[-1].set_xlabel('t [s]')
    fig.suptitle('{}: control signals'.format(title))
    files['controls'] = save(fig, out_dir / 'controls.png')

    fig, axes = plt.subplots(1, 3, figsize=(12, 4))
    for ax, (i, j) in zip(axes, ((0, 1), (0, 2), (1, 2))):
        ax.plot(z[:, i], z[:, j], lw=1.8, alpha=0.75, label='state')
        ax.plot(r[:, i], r[:, j], **REFERENCE)
        ax.set_xlabel('x{}'.format(i + 1))
        ax.set_ylabel('x{}'.format(j + 1))
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle('{}: phase portraits'.format(title))
    files['phase2d'] = save(fig, out_dir / 'phase2d.png')

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection='3d')
    ax.plot(z[:, 0], z[:, 1], z[:, 2], lw=1.8, alpha=0.75, label='state')
    ax.plot(r[:, 0], r[:, 1], r[:, 2], **REFERENCE)
    ax.set_xlabel('x1')
    ax.set_ylabel('x2')
    ax.set_zlabel('x3')
    ax.legend(fontsize=8)
    fig.suptitle('{}: 3-D phase portrait'.format(title))
    files['phase3d'] = save(fig, out_dir / 'phase3d.png')

    if fhat is not None and truth is not None:
        fig, ax = plt.subplots(figsize=(8, 3))
        ax.plot(t, fhat, lw=1.8, alpha=0.75, label='estimate')
        ax.plot(t, truth, **dict(REFERENCE, label='F + d (true)'))
        ax.set_xlabel('t [s]')
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        fig.suptitle('{}: T3-FLS estimate of F + d'.format(title))
        files['estimate'] = save(fig, out_dir / 'estimate.png')
    return files


def save(fig, path: Path, tight: bool = True) -> str:
    """
    Lay a figure out, write it as a PNG (90 dpi) and close it; return the path.

    :param tight: lay out with tight_layout (it draws the figure once more; figures with
        many axes set their margins themselves and pass False).
    """
    if tight:
        fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return str(path)
