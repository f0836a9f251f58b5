# Robot mode with unknown dynamics: a lateral drift F(z) + d(t) enters z3' (the robot's y)
# as in eq. (1). The T3-FLS estimate (value + gradient, as the ROS estimator publishes it)
# is fed to the LTV MPC; compare with `--estimator none`.
name: robot_perturbed
description: robot mode, unicycle plant, feasible reference, lateral drift F + d
duration: 25.0
settle_time: 2.0
model: robot
estimator: t3
plant:
  model: unicycle
  T: 0.02
  x0: [0.0, 0.1, 0.0]
  F:
    terms:
      - {kind: sin, coef: 0.3, i: 1}
  d:
    constant: 0.2
    sinusoids: [[0.1, 0.0795774715459477, 0.0]]
reference:
  kind: feasible
  speed: 0.5
  steer_amplitude: 0.4
  steer_frequency_hz: 0.1
  feasible_x0: [0.0, 0.0, 0.0]
robot_mpc:
  horizon: 25
  v_max: 1.0
  omega_max: 2.0
  a_max: 1.0
  alpha_max: 5.0
  theta_max_deg: 60.0
rls:
  forgetting: 0.98
