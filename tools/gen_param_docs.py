#!/usr/bin/env python3
"""
Write docs/parameters.md from the nodes' ParamSpecs (the descriptors are the source of truth).

Usage: ``python3 tools/dev.py shell python tools/gen_param_docs.py`` (``--check`` exits 1 if
the file is out of date; test/test_docs.py runs that check).
"""

import importlib
from pathlib import Path
import sys

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
TARGET = ROOT / 'docs' / 'parameters.md'

# node name -> module whose SPECS list the node's parameters
NODES = [
    ('reference', 't3mpc_ros.nodes.reference'),
    ('estimator', 't3mpc_ros.nodes.estimator'),
    ('controller', 't3mpc_ros.nodes.controller'),
    ('plant', 't3mpc_ros.nodes.plant'),
    ('serial_bridge', 't3mpc_ros.nodes.serial_bridge'),
    ('recorder', 't3mpc_ros.nodes.recorder'),
]


def unranged(specs) -> list:
    """Return the names of integer and double parameters declared without a range."""
    return [spec.name for spec in specs
            if spec.type_name in ('integer', 'double') and spec.range is None]


def render() -> str:
    """
    Return the Markdown text of docs/parameters.md.

    :raises ValueError: if an integer or double parameter has no range (the header below
        says that every one has).
    """
    from t3mpc_ros.nodes.params import parameter_table_markdown
    parts = ['# Node parameters', '',
             "Generated from the nodes' parameter descriptors by `tools/gen_param_docs.py`; "
             'a test fails when this file and the descriptors disagree. Every parameter is '
             'declared with this description, and read-only when structural (set at '
             'start-up only). Every integer and double parameter has its closed range '
             '(`IntegerRange` / `FloatingPointRange` with step 0, i.e. continuous; both ends '
             'allowed); what an array or a string may hold is given by its choices, element '
             'range or constraint in the allowed column, or in its description. Set them in '
             'a params YAML keyed `<node name>: ros__parameters:` (or `/**/<node name>:`), '
             'write floats as `1.0`, not `1`.', '']
    for name, module in NODES:
        try:
            specs = importlib.import_module(module).SPECS
        except ModuleNotFoundError:
            continue
        missing = unranged(specs)
        if missing:
            raise ValueError('node {}: no range for {}'.format(name, ', '.join(missing)))
        parts += ['## `{}`'.format(name), '', parameter_table_markdown(specs), '']
    return '\n'.join(parts)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    text = render()
    if '--check' in argv:
        if not TARGET.exists() or TARGET.read_text() != text:
            print('docs/parameters.md is out of date: run tools/gen_param_docs.py',
                  file=sys.stderr)
            return 1
        return 0
    TARGET.write_text(text)
    print('wrote', TARGET)
    return 0


if __name__ == '__main__':
    sys.exit(main())
