# Small and fast for tests: 30 frames at 160x120 with depth, flow and all photometric files.
frames: 30
seed: 0
camera:
  width: 160
  height: 120
scene:
  n_boxes: 3
  n_planes: 1
trajectory:
  kind: handheld
  speed_mps: 0.6
  angular_speed_dps: 30.0
photometric:
  response: gamma
  gamma: 2.0
  vignette: 0.3
  exposure_ms: 10.0
  exposure_stops: 0.5
  exposure_period_s: 1.0
output:
  write_depth: true
  depth_dtype: float32
  flow_pairs: [[0, 1], [0, 5], [10, 20]]
