"""
Running the graph without launch: parameter files, processes, /proc CPU, monitors, the run.

``bringup`` (:mod:`t3mpc_ros.cli.bringup`) is a thin executable over these modules.
"""
