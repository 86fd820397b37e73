# flownorm-vo defaults (mirrors flownorm_vo/config.py; a preset need only name what it changes)
method: flownorm
system:
  mode: deterministic
  playback_speed: 0.0
  warm_up_frames: 12
  degrade_order: [viewer, immature_tracing, ba_iterations, shift_search, flow]
  degrade_budget_ms: 0.0
  degrade_recover: 15
  degrade_ba_iterations: 2
  mapping_nice: 10
dataset:
  start: 0
  end: null
  skip: 1
  max_frames: null
  photometric: auto
  prefetch: 4
flow:
  source: dis
  dis_preset: medium
  dis_width: 320
  dis_height: 240
  sigma: null
  weights: null
  oracle_sigma: 0.5
  motion_prior: true
  shift_search: true
  prior_cell_px: 16
  budget_ms: 30.0
tracker:
  huber_threshold: 9.0
  cutoff_threshold: 20.0
  cutoff_saturation_fraction: 0.6
  max_cutoff_repeat: 50.0
  max_iterations:
  - 10
  - 20
  - 50
  - 50
  - 50
  lambda_init: 0.01
  lambda_accept: 0.5
  lambda_reject: 4.0
  lambda_extrapolation_limit: 0.001
  increment_break: 0.001
  abort_factor: 1.5
  retrack_threshold: 1.5
  scale_translation: 1.0
  scale_rotation: 0.5
  scale_affine_a: 10.0
  scale_affine_b: 1000.0
  optimize_affine_a: true
  optimize_affine_b: true
  max_affine_a: 1.2
  max_affine_b: 200.0
  flownorm_levels: 2
  point_margin: 2
  alignment: photometric
  features: learned
  feature_huber_threshold: 0.5
  feature_cutoff_threshold: 2.0
tracking:
  rotation_tries: 26
  lost_rmse: 15.0
  lost_rmse_factor: 3.0
  lost_rmse_features: 0.5
  flownorm_flowinit: true
initializer:
  method: flow
  n_levels: null
  huber: 9.0
  max_frames: 20
  max_wait_frames: 4
  max_rmse: 12.0
  optimize_affine: true
  seed: 0
  densities:
  - 0.03
  - 0.05
  - 0.15
  - 0.5
  - 1.0
  min_gradient: 3.0
  iterations:
  - 5
  - 5
  - 10
  - 30
  - 50
  alpha_w: 22500.0
  alpha_k: 6.25
  coupling_weight: 1.0
  reg_weight: 0.8
  n_neighbours: 10
  max_pixel_step: 0.25
  frames_after_snap: 5
  min_good_fraction: 0.3
  flow_points: 2000
  ransac_threshold_px: 1.0
  ransac_prob: 0.999
  min_inliers: 100
  min_inlier_fraction: 0.5
  min_parallax_deg: 1.0
  refine_levels:
  - 2
  - 1
  - 0
  refine_iterations: 8
  flow_prior_weight: 1.0
  n_candidates: 1
  max_refine_change: 0.1
  ambiguity_margin: 0.1
  ambiguity_rot_deg: 1.0
  ambiguity_tdir_deg: 10.0
keyframes:
  weight_translation: 44.800000000000004
  weight_rotation: 0.0
  weight_rotation_translation: 22.400000000000002
  weight_affine: 2.0
  global_weight: 1.0
  residual_factor: 2.0
  max_interval: 0
mapping:
  max_keyframes: 7
  min_keyframes: 5
  min_points_remaining: 0.05
  max_log_affine_in_window: 0.7
  immature_density: 1500
  trace_max_pix_search: 0.027
  trace_first_max_pix_search: 0.0
  point_density: 2000
  activation_gn_iterations: 0
  activation_min_idepth_h: 0.0
  bundle_adjustment: true
  ba_iterations: 6
  ba_init_iterations: 20
  ba_huber: 9.0
  ba_affine_prior_a: 100000000.0
  ba_affine_prior_b: 100000.0
  ba_exposure_prior_a: 1000000000000.0
  ba_exposure_prior_b: 100000000.0
  ba_min_good: 1
  ba_max_idepth_ratio: 100.0
  ba_drop_stale: true
  reference_inliers: true
  ba_lambda: 0.01
  ba_marginalize: true
  ba_marg_weight: 0.5
  ba_marginalize_points: true
  ba_marg_min_res: 3
  ba_marg_min_idepth_h: 50.0
  ba_fej: true
  ba_marg_at_state: false
evaluation:
  align: sim3
  max_time_diff: 0.01
  segment_fraction: 0.15
output:
  out_dir: runs/latest
  save_points: true
seed: 0
