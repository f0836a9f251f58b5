"""
Start-up checks of a node's command line, run before ``rclpy.init``.

rcl reads ``--params-file`` only inside ``rclpy.init``: a missing file, a file that is not a
parameter file (e.g. a scenario file) or a YAML error there ends in an RCLError traceback,
and a misspelt parameter name (``mpc.nyy: 10``) is silently ignored (rclpy never declares
it), so the node runs with the default.  :func:`check_startup` looks at the arguments first
and refuses, in one FATAL line on the node's own logger, with exit code 2:

* a ``--params-file`` that is missing, unreadable, not UTF-8, not valid YAML (file, line
  and column), has a duplicate key, or is not a ROS 2 parameter file (a mapping of node
  names to ``ros__parameters`` mappings, possibly nested under namespaces);
* a parameter name, in an entry of that file that names this node (``controller:``,
  ``/**/controller:``, ``/robot1/controller:``) or in a ``-p name:=value`` override, that the
  node does not declare; the message names the closest declared name.  Entries keyed only
  by wildcards (``/**:``) may hold other nodes' parameters too, so their names are not
  checked.

Values are still checked by the parameter declarations (:mod:`t3mpc_ros.nodes.params`).

And once the node is being built: :func:`destroy_on_failure`, so that a node whose
constructor refuses its start-up leaves nothing on the graph.
"""

import difflib
import functools
import inspect
import re
import sys
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple

from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.logging import get_logger
from rclpy.utilities import remove_ros_args

from t3mpc_ros.cli.errors import EXIT_BAD_INPUT, EXIT_OK, InputError
from t3mpc_ros.cli.files import load_yaml

#: Parameters every rclpy node may be given besides its own (rclpy declares them itself).
BUILTIN_PARAMETERS = ('use_sim_time', 'start_type_description_service')
BUILTIN_PREFIXES = ('qos_overrides.',)
_NODE_KEY = 'ros__parameters'


def node_name_of(factory: Callable[..., Any], default: str = 't3mpc_ros') -> str:
    """Return the default ``node_name`` of a node class (its logger name), or default."""
    try:
        parameter = inspect.signature(factory).parameters.get('node_name')
    except (TypeError, ValueError):
        return default
    if parameter is None or not isinstance(parameter.default, str):
        return default
    return parameter.default


def _split_args(argv: Sequence[str]) -> Tuple[List[str], List[str]]:
    """Return (the arguments inside ``--ros-args ... [--]`` sections, those outside)."""
    ros, user, inside = [], [], False
    for arg in argv:
        if arg == '--ros-args':
            inside = True
        elif arg == '--' and inside:
            inside = False
        else:
            (ros if inside else user).append(arg)
    return ros, user


def parse_ros_args(argv: Sequence[str], node: str) -> Tuple[List[str], Dict[str, str], str, str]:
    """
    Return (parameter files, -p overrides, node name, namespace) from the ROS arguments.

    Remappings of ``__node`` and ``__ns`` (global or for this node) change the name and
    namespace the parameter file entries are matched against.
    """
    args = _split_args(argv)[0]
    files: List[str] = []
    overrides: Dict[str, str] = {}
    name, namespace = node, '/'
    it = iter(range(len(args)))
    for i in it:
        flag = args[i]
        value = args[i + 1] if i + 1 < len(args) else None
        if flag in ('--params-file', '-p', '--param', '-r', '--remap') and value is None:
            raise InputError('{} needs a value after it'.format(flag))
        if flag == '--params-file':
            files.append(value)
        elif flag in ('-p', '--param'):
            key, sep, text = value.partition(':=')
            if not sep:
                raise InputError('{} {!r}: expected NAME:=VALUE'.format(flag, value))
            target, _, key = key.rpartition(':')
            if target in ('', node):
                overrides[key] = text
        elif flag in ('-r', '--remap'):
            source, _, target = value.partition(':=')
            who, _, what = source.rpartition(':')
            if who in ('', node):
                if what == '__node':
                    name = target
                elif what == '__ns':
                    namespace = '/' + target.strip('/')
        else:
            continue
        next(it, None)
    return files, overrides, name, namespace


def _entries(doc: Any, path: str, where: str) -> Iterator[Tuple[str, Dict[str, Any]]]:
    """Yield (node key, ros__parameters mapping) of a parameter file, nested namespaces too."""
    for key, value in doc.items():
        name = '{}/{}'.format(path, str(key).strip('/')) if path else str(key)
        if not isinstance(value, dict):
            raise InputError('{}: not a ROS 2 parameter file: {!r} holds {!r}, not a mapping '
                             'with {}'.format(where, name, value, _NODE_KEY))
        if _NODE_KEY in value:
            params = value[_NODE_KEY]
            if params is None:
                params = {}
            if not isinstance(params, dict):
                raise InputError('{}: {!r}: {} must be a mapping of parameter names, got '
                                 '{!r}'.format(where, name, _NODE_KEY, params))
            yield name, params
        else:
            yield from _entries(value, name, where)


def parameter_entries(path: str) -> List[Tuple[str, Dict[str, Any]]]:
    """
    Read a ROS 2 parameter file; return its (node key, parameters) entries.

    :raises InputError: if it cannot be read, is not valid YAML or not a parameter file.
    """
    doc = load_yaml(path)
    shape = ('expected a mapping of node names to {{{}: {{...}}}}, e.g. "/**/controller:" '
             'then "  {}:"'.format(_NODE_KEY, _NODE_KEY))
    if not isinstance(doc, dict) or not doc:
        raise InputError('{}: not a ROS 2 parameter file: {}'.format(path, shape))
    if not any(isinstance(v, dict) and _contains_node_key(v) for v in doc.values()):
        raise InputError('{}: not a ROS 2 parameter file (no {} under top-level keys {}): '
                         '{}'.format(path, _NODE_KEY, ', '.join(str(k) for k in doc), shape))
    return list(_entries(doc, '', path))


def _contains_node_key(value: Dict[Any, Any]) -> bool:
    if _NODE_KEY in value:
        return True
    return any(isinstance(v, dict) and _contains_node_key(v) for v in value.values())


def _pattern(key: str) -> 're.Pattern':
    """Regex of a node key with rcl's wildcards (``*`` one token, ``**`` any tokens)."""
    parts = []
    for token in key.strip('/').split('/'):
        if token == '**':
            parts.append('(/[^/]+)*')
        elif token == '*':
            parts.append('/[^/]+')
        else:
            parts.append('/' + re.escape(token))
    return re.compile(''.join(parts) + '$')


def flatten(params: Dict[str, Any], prefix: str = '') -> Iterator[str]:
    """Yield the dotted parameter names of a (nested) ros__parameters mapping."""
    for key, value in params.items():
        name = '{}{}'.format(prefix, key)
        if isinstance(value, dict):
            yield from flatten(value, name + '.')
        else:
            yield name


def unknown_name_reason(name: str, declared: Iterable[str], node: str, where: str
                        ) -> Optional[str]:
    """Return why ``name`` is not a parameter of the node (naming the closest), or None."""
    declared = sorted(set(declared))
    if name in declared or name in BUILTIN_PARAMETERS or name.startswith(BUILTIN_PREFIXES):
        return None
    close = difflib.get_close_matches(name, declared, n=1, cutoff=0.0)
    return "{}: node '{}' has no parameter '{}'{}; see docs/parameters.md".format(
        where, node, name, " (closest declared name: '{}')".format(close[0]) if close else '')


def startup_problem(node: str, declared: Iterable[str], argv: Sequence[str]) -> Optional[str]:
    """Return the first problem with the node's start-up arguments (one line), or None."""
    declared = list(declared)
    try:
        files, overrides, name, namespace = parse_ros_args(argv, node)
        fqn = '{}/{}'.format(namespace.rstrip('/'), name)
        for path in files:
            for key, params in parameter_entries(path):
                named = not all(t in ('*', '**') for t in key.strip('/').split('/'))
                if not (named and _pattern(key).match(fqn)):
                    continue
                for param in flatten(params):
                    reason = unknown_name_reason(param, declared, fqn,
                                                 '{} (entry {!r})'.format(path, key))
                    if reason:
                        return reason
        for param in overrides:
            reason = unknown_name_reason(param, declared, fqn, '-p {}:=...'.format(param))
            if reason:
                return reason
    except InputError as err:
        return ' '.join(str(err).split())
    return None


def ros_args_problem(argv: Sequence[str]) -> Optional[str]:
    """Return what rcl refuses in the ``--ros-args`` sections (one line), or None."""
    try:
        remove_ros_args(list(argv))
    except rclpy_implementation.UnknownROSArgsError as err:
        return 'unknown ROS argument(s) {}'.format(err)
    except rclpy_implementation.RCLInvalidROSArgsError as err:
        # rcl's text ends in the C source position ('..., at .../arguments.c:356').
        text = str(err).split(', at ')[0].replace('Failed to parse ROS arguments: ', '')
        return 'bad ROS arguments: {}'.format(text)
    return None


def node_usage(node: str, specs: Sequence[Any]) -> str:
    """Return a node's ``--help``: how to start it and its parameters with their defaults."""
    lines = ['usage: ros2 run t3mpc_ros {} [--ros-args [-r __ns:=NS] [-p NAME:=VALUE ...] '
             '[--params-file FILE]]'.format(node), '',
             'parameters (docs/parameters.md has the ranges and the full descriptions):']
    for spec in specs:
        text = ' '.join(str(spec.description).split())[:72]
        lines.append('  {} = {!r}: {}'.format(spec.name, spec.default, text))
    return '\n'.join(lines)


def check_startup(node: str, specs: Iterable[Any], args: Optional[List[str]] = None
                  ) -> Optional[int]:
    """
    Check a node's start-up arguments before ``rclpy.init``; the first line of its ``main``.

    Usage: ``return check_startup('controller', SPECS, args) or run_node(ControllerNode,
    args)``.

    :param node: the node's default name (its logger).
    :param specs: its ParamSpecs (their names are the declared parameters).
    :param args: the command line (None: ``sys.argv``).
    :returns: None when the arguments are fine; EXIT_BAD_INPUT after logging one FATAL line.
    """
    argv = list(sys.argv if args is None else args)
    specs = list(specs)
    # rclpy ignores what is outside --ros-args, so `controller --help` or a misspelt flag
    # would start the node silently: answer --help (also inside --ros-args, where rcl
    # would end in a traceback) with the usage, refuse anything else.
    if '--help' in argv[1:] or '-h' in argv[1:]:
        print(node_usage(node, specs))
        raise SystemExit(EXIT_OK)
    extra = _split_args(argv[1:])[1]
    if extra:
        return _refuse(node, 'unknown argument {!r}'.format(extra[0]))
    problem = startup_problem(node, (s.name for s in specs), argv)
    if problem is not None:
        get_logger(node).fatal('cannot start: {}'.format(problem))
        return EXIT_BAD_INPUT
    # What rcl itself refuses (an unknown flag inside --ros-args), before rclpy.init turns
    # it into a traceback.
    bad = ros_args_problem(argv)
    return None if bad is None else _refuse(node, bad)


def _refuse(node: str, problem: str) -> int:
    print('{}: {} (a node takes ROS arguments only: --ros-args -p NAME:=VALUE, --params-file '
          'FILE; see {} --help)'.format(node, problem, node), file=sys.stderr)
    return EXIT_BAD_INPUT


def destroy_on_failure(init: Callable[..., None]) -> Callable[..., None]:
    """
    Wrap a node's ``__init__`` so that a node that fails to start is destroyed at once.

    A constructor that raises after ``Node.__init__`` leaves a node whose subscriptions and
    timers refer back to it: only the garbage collector frees it, and until then its topics
    stay on the graph of the process (an in-process user, or a test, saw a half-built
    serial_bridge's /state publisher).  If ``Node.__init__`` itself failed, its own error is
    the one raised.
    """
    @functools.wraps(init)
    def wrapper(self, *args, **kwargs):
        try:
            init(self, *args, **kwargs)
        except BaseException:
            if hasattr(self, 'handle'):     # False when rcl refused the node
                try:
                    self.destroy_node()
                except AttributeError:
                    # Node.__init__ itself raised after creating the handle (e.g. a
                    # use_sim_time of the wrong type), so destroy_node stopped half-way:
                    # the rcl node goes too, and the first error is the one to tell.
                    self.handle.destroy_when_not_in_use()
            raise
    return wrapper
