# Training of the learned feature pyramid (python -m flownorm_vo.features.train
# configs/train_features.yaml [key=value ...]); keys and defaults:
# flownorm_vo/features/train.py FeatureTrainConfig. Recipe: docs/featuremetric.md.
out_dir: /work/flow_runs/train_features   # outside the repo; last.pt, best.pt, history.jsonl
seed: 0
iterations: 4500
time_limit_minutes: 32          # wall-clock budget of the shipped run (shared 2-core CPU)
iters_per_epoch: 250            # validation convergence test after every epoch
batch_size: 2                   # more Adam steps per CPU-second
lr: 1.0e-3
lr_milestones: [3000, 4000]
warmup: 100
weight_decay: 0.0
points: 512                     # host points per pair and level
offsets: [2.0, 2.5, 3.0, 4.0]   # max GN start offset, level px (level 3: 32 level-0 px)
level_weights: [1.0, 1.0, 1.0, 1.0]
hessian_eps: 1.0e-3
contrastive: 1.0
margin: 1.0
negative_min_px: 3.0
val_pairs: 8
val_points: 400
threads: 1
workers: 1
checkpoint_minutes: 3.0
network:
  channels: 8
  encoder: [8, 16, 32, 48]
data:
  trajectory_fraction: 0.6
  skip: [1, 13]
  rotation_deg: [0.0, 20.0]
  translation_m: [0.0, 0.4]
  min_overlap: 0.3
  augment: true
  exposure_log_range: 0.5
  gamma_range: [0.6, 1.6]
  vignette_max: 0.5
  noise_max: 4.0
  flip: true
