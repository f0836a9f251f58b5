"""
Offline studies on the ROS-free core (their executables are in :mod:`t3mpc_ros.cli`).

``simulate``'s runs (:mod:`~t3mpc_ros.offline.simulate`), ``compare``'s tuned comparison
(:mod:`~t3mpc_ros.offline.compare`) and ``patrol_security``'s observer horizons
(:mod:`~t3mpc_ros.offline.patrol`); their worker pool is
:mod:`~t3mpc_ros.offline.workers`.
"""
