"""
The executables, one module each, and what they share.

Every executable is ``build_parser()`` plus ``main(argv) -> int``; beside them the parser
class (:mod:`~t3mpc_ros.cli.parser`), the exit codes and input errors
(:mod:`~t3mpc_ros.cli.errors`), reading user files (:mod:`~t3mpc_ros.cli.files`) and the
verdict on a run (:mod:`~t3mpc_ros.cli.verdict`).
"""
