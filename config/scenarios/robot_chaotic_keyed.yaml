# robot_chaotic with the keyed horizon (docs/patrol.md): every 3 s the hidden state x14 is
# re-seeded by a keyed amount and the route blends to the new orbit over 3 s (the orbit runs
# 3.3 x slower than in chaotic_keyed, so a re-seed needs longer to show), so no observer
# without the key predicts it more than 6 s ahead.  Needs a key: simulate and bringup draw
# a fresh one per run unless --key-file is given.
name: robot_chaotic_keyed
description: robot mode, unicycle plant, chaotic patrol reference with a 3 s keyed horizon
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
  key_horizon: 3.0
  key_blend: 3.0
  key_kick: 20.0
  key_spread: 0.3
robot_mpc:
  v_max: 1.0
  omega_max: 2.0
rls:
  forgetting: 0.98
