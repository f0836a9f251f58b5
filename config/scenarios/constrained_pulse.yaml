# Paper scenario B (Figs. 6-7): input constraints -2 <= u <= 2 (61), pulse reference.
name: constrained_pulse
description: paper mode, three-input plant, |u| <= 2, pulse (square-wave) reference
duration: 25.0
settle_time: 2.0
model: paper
estimator: t3
plant:
  model: paper
  T: 0.02
  x0: [0.5, -0.5, 1.5]
  F:
    terms:
      - {kind: sin, coef: 0.5, i: 1}
      - {kind: prod, coef: 0.3, i: 2, j: 3}
      - {kind: square, coef: 0.2, i: 2}
  d:
    constant: 0.2
    sinusoids: [[0.3, 0.2, 0.0]]
reference:
  kind: pulse
  levels_low: [0.0, 0.0, 0.0]
  levels_high: [1.0, 1.0, 1.0]
  period: 8.0
  duty: 0.5
mpc:
  alpha: 2.0
  ny: 10
  nu: 10
  q_weights: [100.0, 100.0, 100.0]
  r_weights: [0.1, 0.1, 0.1]
  u_min: [-2.0, -2.0, -2.0]
  u_max: [2.0, 2.0, 2.0]
rls:
  forgetting: 0.98   # shorter memory than the 0.995 default: two memberships per input cannot fit F globally, so the estimate tracks it locally
