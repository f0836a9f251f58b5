# The chaotic scenario with the keyed horizon (docs/patrol.md): every 3 s the hidden state
# x14 is re-seeded by a keyed amount and the route blends to the new orbit over 2 s, so no
# observer without the key predicts it more than 5 s ahead.  Needs a key: simulate and
# bringup draw a fresh one per run unless --key-file is given.
name: chaotic_keyed
description: paper mode, three-input plant, chaotic reference (62) with a 3 s keyed horizon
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
  time_scale: 0.1
  warmup: 5.0
  channels: [0, 1, 2]
  amplitude: [0.05, 0.2, 0.2]
  offset: [0.0, 0.0, 0.0]
  key_horizon: 3.0
  key_blend: 2.0
  key_kick: 10.0
  key_spread: 0.3
mpc:
  alpha: 2.0
  ny: 10
  nu: 10
  q_weights: [100.0, 100.0, 100.0]
  r_weights: [0.1, 0.1, 0.1]
rls:
  forgetting: 0.98
