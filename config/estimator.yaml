# Estimator node: T3-FLS with Table 2 memberships (centres -1/+1, spreads 2, alpha levels 0.5 and 2), RLS consequents.
# Generated from config/scenarios/chaotic.yaml (bringup writes such files for any
# scenario); "/**/estimator" matches the node in any namespace.
/**/estimator:
  ros__parameters:
    T: 0.02
    delay_samples: 0
    estimator: t3
    fuzzy.alpha_lower: 0.5
    fuzzy.alpha_upper: 2.0
    fuzzy.centers: [-1.0, 1.0]
    fuzzy.clip_margin: 0.05
    fuzzy.input_scale: [1.0, 1.0, 1.0]
    fuzzy.n_inputs: 3
    fuzzy.spread_left: 2.0
    fuzzy.spread_right: 2.0
    plant_model: paper
    rls.forgetting: 0.98
    rls.inputs: [x1, x2, x3]
    rls.output_cap: 50.0
    rls.p0: 100.0
    rls.p_max: 10000.0
    rls.theta_cap: 1000.0
    target_model: paper
