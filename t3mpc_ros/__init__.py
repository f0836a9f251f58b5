"""t3mpc_ros: constrained MPC with an online type-3 fuzzy model, as ROS 2 Jazzy nodes."""

__version__ = '0.1.0'
