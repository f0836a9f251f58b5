# Simulated plant: the paper three-input model with an unknown F and d (the "chaotic" scenario).
# Generated from config/scenarios/chaotic.yaml (bringup writes such files for any
# scenario), except that this file runs in real time with no end (lockstep false,
# duration 0) and starts its clock at the controller's first command (wait_command) for
# `ros2 run`; "/**/plant" matches the node in any namespace.
/**/plant:
  ros__parameters:
    F.terms: sin 0.5 1 1; prod 0.3 2 3; square 0.2 2 1
    T: 0.02
    d.constant: 0.2
    d.noise_std: 0.0
    d.seed: 0
    d.sinusoids: 0.3 0.2 0.0
    duration: 0.0
    input_delay: 0
    input_delay_jitter: 0
    input_delay_seed: 0
    lockstep: false
    model: paper
    substeps: 4
    theta_limit_deg: 80.0
    wait_command: true
    x0: [0.5, -0.5, 0.5]
