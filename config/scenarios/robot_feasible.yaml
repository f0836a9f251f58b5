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
  # Solved to 1e-6, not the robot MPC's default 1e-4: this scenario's errors after settling
  # (1e-4 .. 1e-3) are the size of that tolerance, and x2 moved between 0.001 and 0.009
  # with where OSQP stopped (issue 23). Measured offline: median 0.69 ms, p99 4.1 ms per
  # sample against 0.56 / 1.9 ms at 1e-4.
  eps_abs: 1.0e-6
  eps_rel: 1.0e-6
rls:
  forgetting: 0.98
