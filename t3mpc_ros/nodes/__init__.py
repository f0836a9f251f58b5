"""
The rclpy layer of t3mpc_ros: thin nodes around the ROS-free core.

:mod:`t3mpc_ros.nodes.params` declares parameters from one schema per parameter and stages
run-time changes until a control-step boundary; :mod:`t3mpc_ros.nodes.common` holds what every
node shares (the canonical main, QoS profiles, message conversions, diagnostics, input
watchdog).  Unlike :mod:`t3mpc_ros.core`, these modules import rclpy.
"""
