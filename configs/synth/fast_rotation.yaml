# Fast rotation (~120 deg/s mean) with little translation: stresses the tracker's convergence.
frames: 240
seed: 1
trajectory:
  kind: fast_rotation
  speed_mps: 0.15
  angular_speed_dps: 120.0
photometric:
  response: gamma
  gamma: 1.8
  vignette: 0.2
