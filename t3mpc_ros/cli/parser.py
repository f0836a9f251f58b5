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

    def parse_known_args(self, args=None, namespace=None):
        """Parse as argparse does, but name an unknown flag before any other complaint."""
        argv = list(sys.argv[1:] if args is None else args)
        for arg in argv:
            if arg == '--':
                break
            name = arg.split('=', 1)[0]
            if len(name) > 1 and name[0] == '-' and not name[1].isdigit() and \
                    not self._known(name):
                self.error('unrecognized arguments: {}'.format(arg))
        return super().parse_known_args(argv, namespace)

    def _known(self, name: str) -> bool:
        # argparse accepts an unambiguous prefix of a long option (allow_abbrev).
        options = self._option_string_actions
        return name in options or (self.allow_abbrev and name.startswith('--') and any(
            option.startswith(name) for option in options))
