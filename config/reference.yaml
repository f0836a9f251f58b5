# Reference node: the corrected (hyperchaotic) chaotic reference (62), scaled; see docs/parameters.md.
# Generated from config/scenarios/chaotic.yaml (bringup writes such files for any
# scenario); "/**/reference" matches the node in any namespace.
/**/reference:
  ros__parameters:
    T: 0.02
    amplitude: [0.05, 0.2, 0.2]
    channels: [0, 1, 2]
    constant_value: [0.0, 0.0, 0.0]
    duty: 0.5
    feasible_x0: [0.0, 0.0, 0.0]
    form: hyperchaotic
    key_blend: 2.0
    key_horizon: 0.0
    key_kick: 20.0
    key_spread: 0.3
    kind: chaotic
    levels_high: [1.0, 1.0, 1.0]
    levels_low: [0.0, 0.0, 0.0]
    offset: [0.0, 0.0, 0.0]
    period: 8.0
    preview_length: 10
    sine_amplitude: [1.0, 1.0, 1.0]
    sine_frequency_hz: [0.1, 0.2, 0.1]
    sine_offset: [0.0, 0.0, 0.0]
    sine_phase: [0.0, 0.0, 1.5707963267948966]
    speed: 0.3
    speed_amplitude: 0.0
    speed_frequency_hz: 0.05
    steer_amplitude: 0.4
    steer_frequency_hz: 0.1
    time_scale: 0.1
    warmup: 5.0
    x0: [1.0, 1.0, 1.0, 1.0]
