"""The argument parser every executable uses: usage errors on one line, exit code 2."""

import argparse
import sys
from typing import NoReturn

from t3mpc_ros.cli.errors import EXIT_BAD_INPUT


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line and exit code 2."""

    def error(self, message: str) -> NoReturn:
        """Print ``prog: message (see prog --help)`` and exit with EXIT_BAD_INPUT."""
        text = ' '.join(message.split())
        print('{}: {} (see {} --help)'.format(self.prog, text, self.prog), file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)
