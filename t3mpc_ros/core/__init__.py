"""
ROS-free engine of t3mpc_ros.

Everything under this package depends on numpy, scipy and osqp only (never rclpy), so that
it can be used from a notebook or a plain script.
"""
