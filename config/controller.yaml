# Controller node: paper-mode MPC with Table 2 values (T = 0.02, alpha = 2, p = n = q = 3).
# Generated from config/scenarios/chaotic.yaml (bringup writes such files for any
# scenario); "/**/controller" matches the node in any namespace.
/**/controller:
  ros__parameters:
    delay_samples: 0
    model: paper
    mpc.T: 0.02
    mpc.alpha: 2.0
    mpc.discretization: exact
    mpc.du_max: [.inf, .inf, .inf]
    mpc.du_min: [-.inf, -.inf, -.inf]
    mpc.eps_abs: 1.0e-05
    mpc.eps_rel: 1.0e-05
    mpc.max_iter: 4000
    mpc.nu: 10
    mpc.ny: 10
    mpc.polish: false
    mpc.q_weights: [100.0, 100.0, 100.0]
    mpc.r2_weights: [0.0, 0.0, 0.0]
    mpc.r_weights: [0.1, 0.1, 0.1]
    mpc.u_max: [.inf, .inf, .inf]
    mpc.u_min: [-.inf, -.inf, -.inf]
    mpc.x2_min: 0.05
    mpc.y_max: [.inf, .inf, .inf]
    mpc.y_min: [-.inf, -.inf, -.inf]
    mpc.y_slack_l1: 1000.0
    mpc.y_slack_l2: 1000.0
    mpc.y_soft: true
    plant_model: paper
