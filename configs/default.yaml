# flownorm-vo defaults (mirrors flownorm_vo/config.py; a preset need only name what it changes)
dataset:
  start: 0
  end: null
  skip: 1
  max_frames: null
  photometric: auto
  prefetch: 4
evaluation:
  align: sim3
  max_time_diff: 0.01
  segment_fraction: 0.15
output:
  out_dir: runs/latest
  save_points: true
seed: 0
