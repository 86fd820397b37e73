# One elliptic lap looking outward at the walls; the last frame equals the first (loop closure).
frames: 450
seed: 2
trajectory:
  kind: loop
  loop_laps: 1
photometric:
  response: gamma
  gamma: 1.8
  vignette: 0.2
