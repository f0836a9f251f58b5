# Paper scenario A (Figs. 4-5): no constraints, figure-eight-like sine reference.
# Paper-mode MPC on the paper's implied three-input plant (ERRATA.md section 2), with an
# unknown F and perturbation d identified online by the T3-FLS (Table 2 memberships).
name: unconstrained
description: paper mode, three-input plant, no constraints, sine (figure-eight) reference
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
  kind: sine
  sine_amplitude: [1.0, 1.0, 1.0]
  sine_frequency_hz: [0.1, 0.2, 0.1]
  sine_phase: [0.0, 0.0, 1.5707963267948966]
  sine_offset: [0.0, 0.0, 0.0]
mpc:
  alpha: 2.0
  ny: 10
  nu: 10
  q_weights: [100.0, 100.0, 100.0]
  r_weights: [0.1, 0.1, 0.1]
rls:
  forgetting: 0.98   # shorter memory than the 0.995 default: two memberships per input cannot fit F globally, so the estimate tracks it locally
