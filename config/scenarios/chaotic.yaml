# Paper scenario C (Figs. 8-10): chaotic reference from eq. (62), corrected (hyperchaotic)
# form (ERRATA.md section 1), scaled in amplitude and time to a robot's workspace.
name: chaotic
description: paper mode, three-input plant, hyperchaotic reference (62) scaled
duration: 25.0
settle_time: 2.0
model: paper
estimator: t3
plant:
  model: paper
  T: 0.02
  x0: [0.5, -0.5, 0.5]
  F:
    terms:
      - {kind: sin, coef: 0.5, i: 1}
      - {kind: prod, coef: 0.3, i: 2, j: 3}
      - {kind: square, coef: 0.2, i: 2}
  d:
    constant: 0.2
    sinusoids: [[0.3, 0.2, 0.0]]
reference:
  kind: chaotic
  form: hyperchaotic
  x0: [1.0, 1.0, 1.0, 1.0]
  time_scale: 0.1
  warmup: 5.0
  channels: [0, 1, 2]
  amplitude: [0.05, 0.2, 0.2]
  offset: [0.0, 0.0, 0.0]
mpc:
  alpha: 2.0
  ny: 10
  nu: 10
  q_weights: [100.0, 100.0, 100.0]
  r_weights: [0.1, 0.1, 0.1]
rls:
  forgetting: 0.98   # shorter memory than the 0.995 default: two memberships per input cannot fit F globally, so the estimate tracks it locally
