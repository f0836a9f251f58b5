"""
The two MPCs: the paper's (three inputs) and robot mode (two-input chained kinematics).

The public surface; the modules beside it hold the parts: ``paper`` and ``paper_settings``,
``robot`` (the method's documentation), ``robot_qp``, ``robot_settings``, ``chained`` (the
chained-form maps), ``standstill`` (the manoeuvre), ``qp`` (OSQP's fast wrapper) and
``solver_limits``.
"""

from t3mpc_ros.core.mpc.chained import (chained_step, chained_to_command, command_to_chained,
                                        kinematic_residual, reference_inputs)
from t3mpc_ros.core.mpc.paper import PaperMPC
from t3mpc_ros.core.mpc.paper_settings import (discrete_model, MPCCounters, MPCStep,
                                               PaperMPCSettings)
from t3mpc_ros.core.mpc.robot import RobotMPC
from t3mpc_ros.core.mpc.robot_settings import RobotMPCCounters, RobotMPCSettings, RobotStep
from t3mpc_ros.core.mpc.standstill import (goal_heading_deg, goal_reachable, MANOEUVRE_SHARE,
                                           manoeuvre_time_bound, StandstillManoeuvre)

__all__ = [
    'chained_step', 'chained_to_command', 'command_to_chained', 'discrete_model',
    'goal_heading_deg', 'goal_reachable', 'kinematic_residual', 'manoeuvre_time_bound',
    'MANOEUVRE_SHARE', 'MPCCounters', 'MPCStep', 'PaperMPC', 'PaperMPCSettings',
    'reference_inputs', 'RobotMPC', 'RobotMPCCounters', 'RobotMPCSettings', 'RobotStep',
    'StandstillManoeuvre',
]
