"""
The main job of the README's first command.

1. Offline (no ROS): the paper's three scenarios (``unconstrained``, ``constrained_pulse``,
   ``chaotic``: paper-mode MPC + T3-FLS on the three-input plant) and the two robot-mode
   scenarios (``robot_feasible``, ``robot_perturbed``: LTV MPC on a unicycle), with their
   RMSE table and plots under ``out/main/simulate``.
2. The ROS 2 graph: ``bringup --record`` of the chaotic scenario in lockstep (reference,
   estimator, controller, plant and recorder as separate processes), printing its RMSE
   table (equal to the offline one), writing ``out/main/bringup/result.json``, the bag under
   ``out/main/bags`` and its report (``report.md``, plots) beside the bag.

Arguments: ``--offline-only`` skips step 2; ``--duration S`` shortens both.
"""

import argparse
import sys
from typing import List, Optional

from t3mpc_ros import bringup
from t3mpc_ros.cli import simulate

SCENARIOS = ['unconstrained', 'constrained_pulse', 'chaotic', 'robot_feasible',
             'robot_perturbed']


def main(argv: Optional[List[str]] = None) -> int:
    """Run the main job; returns the first non-zero exit status, or 0."""
    parser = argparse.ArgumentParser(prog='main_job', description=__doc__.split('\n\n')[0])
    parser.add_argument('--duration', type=float, help='override every duration [s]')
    parser.add_argument('--offline-only', action='store_true', help='skip the ROS run')
    parser.add_argument('--out', default='out/main', help='output directory')
    args = parser.parse_args(argv)
    extra = [] if args.duration is None else ['--duration', str(args.duration)]
    print('== 1. offline closed loop (simulate), five scenarios', flush=True)
    code = simulate.main(SCENARIOS + ['--out', args.out + '/simulate'] + extra)
    if code != 0 or args.offline_only:
        return code
    print('\n== 2. the ROS 2 graph in lockstep (bringup --record), chaotic scenario',
          flush=True)
    return bringup.main(['--scenario', 'chaotic', '--out', args.out + '/bringup',
                         '--record', args.out + '/bags'] + extra)


if __name__ == '__main__':
    sys.exit(main())
