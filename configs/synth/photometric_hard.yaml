# Strong response curve, vignette, exposure swings of ±1.5 stops, noise and motion blur.
frames: 300
seed: 3
trajectory:
  kind: handheld
  speed_mps: 0.8
  angular_speed_dps: 45.0
photometric:
  response: filmic
  filmic_a: 3.0
  vignette: 0.5
  exposure_ms: 8.0
  exposure_stops: 1.5
  exposure_period_s: 3.0
  noise_std: 2.0
  shot_noise: 0.1
  blur_samples: 3
  shutter_fraction: 1.0
