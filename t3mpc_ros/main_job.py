"""
The main job of the README's first command: the paper's three scenarios, offline.

Runs the shipped scenarios ``unconstrained``, ``constrained_pulse`` and ``chaotic`` (chaotic
reference, T3-FLS + constrained MPC, simulated plant), prints the RMSE table and writes the
results and plots under ``out/main``.  Extra arguments are passed to ``simulate``.
"""

import sys
from typing import List, Optional

from t3mpc_ros import simulate

SCENARIOS = ['unconstrained', 'constrained_pulse', 'chaotic']


def main(argv: Optional[List[str]] = None) -> int:
    """Run the main job; returns the exit status of simulate."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not any(not a.startswith('-') for a in argv):
        argv = SCENARIOS + argv
    if '--out' not in argv:
        argv += ['--out', 'out/main']
    return simulate.main(argv)


if __name__ == '__main__':
    sys.exit(main())
