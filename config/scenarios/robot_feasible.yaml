# Robot mode (issue 3): a real two-input robot (unicycle / differential drive) on a
# kinematically feasible snake-like path, with physical limits on v, omega, their rates and
# |theta|. No unknown dynamics: this is the tracking-accuracy baseline.
name: robot_feasible
description: robot mode, unicycle plant, feasible reference, F = d = 0
duration: 25.0
settle_time: 2.0
model: robot
estimator: t3
plant:
  model: unicycle
  T: 0.02
  x0: [0.0, 0.1, 0.0]
reference:
  kind: feasible
  speed: 0.3
  steer_amplitude: 0.4
  steer_frequency_hz: 0.1
  feasible_x0: [0.0, 0.0, 0.0]
robot_mpc:
  horizon: 25
  v_max: 0.5
  omega_max: 2.0
  a_max: 1.0
  alpha_max: 5.0
  theta_max_deg: 60.0
rls:
  forgetting: 0.98
