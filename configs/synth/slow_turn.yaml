# Scripted: cruise at 0.6 m/s, slow to 0.1 m/s while turning at 30 deg/s, speed up again
# (the motion under which issue #13 saw the scale collapse), around a closed loop.
frames: 300
seed: 11
trajectory:
  kind: scripted
  waypoints: [[-2.2, 0.1, -1.3], [2.2, -0.1, -1.3], [2.2, 0.1, 1.3], [-2.2, -0.1, 1.3]]
  closed: true
  start_yaw_deg: 60.0
  ramp_s: 0.6
  segments:
    - {duration: 1.5, speed_mps: 0.3, yaw_rate_dps: 0.0}
    - {duration: 2.5, speed_mps: 0.6, yaw_rate_dps: 8.0, pitch_rate_dps: 2.0}
    - {duration: 3.0, speed_mps: 0.1, yaw_rate_dps: 30.0, pitch_rate_dps: -2.0}
    - {duration: 3.0, speed_mps: 0.6, yaw_rate_dps: -10.0}
photometric:
  response: gamma
  gamma: 1.8
  vignette: 0.3
  exposure_ms: 10.0
  exposure_stops: 0.5
  exposure_period_s: 5.0
  noise_std: 0.8
  shot_noise: 0.02
