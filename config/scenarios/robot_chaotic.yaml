# Robot mode on the chaotic patrol reference: the corrected (62), slowed (time_scale 0.03)
# and scaled for a unicycle with |v| <= 1 m/s; a small lateral drift F + d. The chaotic
# reference is not kinematically feasible, so the MPC tracks its feasible part (the
# infeasibility flag is raised); this is the scenario the radio-link test drives.
name: robot_chaotic
description: robot mode, unicycle plant, chaotic patrol reference (corrected (62)) scaled to a robot
duration: 25.0
settle_time: 2.0
model: robot
estimator: t3
plant:
  model: unicycle
  T: 0.02
  x0: [0.0, 0.0, 0.0]
  F:
    terms:
      - {kind: sin, coef: 0.1, i: 1}
  d:
    constant: 0.05
reference:
  kind: chaotic
  time_scale: 0.03
  amplitude: [0.05, 0.02, 0.05]
robot_mpc:
  v_max: 1.0
  omega_max: 2.0
rls:
  forgetting: 0.98
