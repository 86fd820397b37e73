# Default demo: ~10 s of moderate hand-held motion in a textured room, mild photometrics.
frames: 300
seed: 0
trajectory:
  kind: handheld
  speed_mps: 0.6
  angular_speed_dps: 30.0
photometric:
  response: gamma
  gamma: 1.8
  vignette: 0.3
  exposure_ms: 10.0
  exposure_stops: 0.5
  exposure_period_s: 5.0
  noise_std: 0.8
  shot_noise: 0.02
output:
  flow_skip: 1
  flow_stride: 50
