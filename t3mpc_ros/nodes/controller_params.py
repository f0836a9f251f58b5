"""
The controller node's parameters: its own and the two MPCs' settings, with descriptors.

``SPECS`` is the one table the node declares, ``--help`` lists and docs/parameters.md is
generated from.
"""

from t3mpc_ros.core.delay import AUTO, MAX_DELAY
from t3mpc_ros.core.mpc import PaperMPCSettings, RobotMPCSettings
from t3mpc_ros.core.plants import PLANT_MODELS
from t3mpc_ros.nodes.params import ParamSpec
from t3mpc_ros.nodes.scenario_params import settings_specs

SPECS = [
    ParamSpec('model', 'paper', 'controller: paper (feedback linearization (22) + delta-u QP, '
              'three inputs) or robot (LTV MPC on the two-input chained kinematics)',
              choices=('paper', 'robot'), read_only=True),
    ParamSpec('plant_model', 'paper', 'what is driven: paper (three inputs), chained (two '
              'inputs; paper mode then applies (22)) or unicycle (robot mode, cmd_vel)',
              choices=PLANT_MODELS, read_only=True),
    ParamSpec('input_timeout', 0.1, 'real time: an input older than this trips the watchdog '
              '(zero command)', range=(0.001, 10.0), unit='s'),
    ParamSpec('cmd_vel_stamped', True, 'publish cmd_vel as TwistStamped (Jazzy ros2_control '
              'default) rather than Twist', read_only=True),
    ParamSpec('solver_time_share', 0.5, 'real time: OSQP may take at most this share of the '
              'period T per QP (its time_limit; 0 = no bound); a QP stopped by it takes the '
              'bounded fallback, counted', range=(0.0, 1.0)),
    ParamSpec('watchdog_stop', 'ramp', 'robot mode: a watchdog stop ramps (v, omega) down at '
              'the acceleration limits (ramp) or commands zero at once (zero, a hard stop); '
              'paper mode always commands zero', choices=('ramp', 'zero')),
    ParamSpec('estimate_wait', 0.01, 'real time: a state whose estimate has not come this long '
              'after it is answered with the newest estimate (checked every T by the deadline '
              'timer; counted as late_estimates)', range=(0.0, 1.0), unit='s'),
    ParamSpec('delay_samples', 0, 'the input delay compensated (robot mode, or paper mode on '
              'the three-input plant), in samples (the '
              'command for the state of sample k acts from sample k + delay_samples: the MPC '
              'plans from the state predicted over the commands in flight); 0 = none, -1 = '
              "auto (the serial bridge's measurement of this namespace, delay_auto on "
              '/diagnostics; 0 until one comes)', range=(AUTO, MAX_DELAY), read_only=True),
    ParamSpec('state_gaps', 'plan', 'real time, robot mode: a sample without a state (the '
              "radio's SEAL ticks) is driven with the plan's next move, published on "
              'cmd_vel_next for the serial bridge (plan), or the robot holds the last command '
              '(hold; the bridge then needs fill_state_gaps false)', choices=('plan', 'hold'),
              read_only=True),
] + settings_specs(PaperMPCSettings, 'mpc', read_only=('T', 'ny', 'nu', 'discretization')) + \
    settings_specs(RobotMPCSettings, 'robot_mpc', read_only=('T', 'horizon'))
