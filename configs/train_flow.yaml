# Training of the shrunken PWC-Net (flownorm-vo train-flow configs/train_flow.yaml).
# Keys and defaults: flownorm_vo/flow/train.py TrainConfig; override with --set key=value.
out_dir: runs/train_flow        # ignored folder (/runs/); last.pt, best.pt, history.jsonl
seed: 0
iterations: 100000
iters_per_epoch: 250            # validation EPE after every epoch
batch_size: 4                   # more Adam steps per CPU-second than 8 early on
lr: 4.0e-4                      # paper 1e-4; from scratch on CPU we need faster progress
lr_milestones: [40000, 70000]
warmup: 200
weight_decay: 4.0e-4            # γ = 0.0004 (paper)
alphas: [0.08, 0.02, 0.01, 0.005]   # levels 5 (15x20), 4, 3, 2 (120x160)
val_pairs: 48
threads: 1                      # keep the shared machine usable
workers: 1
checkpoint_minutes: 4.0
data:
  trajectory_fraction: 0.6      # hand-held 30 fps pairs, skips 1..13
  skip: [1, 13]
  rotation_deg: [0.0, 20.0]     # the rest: random view changes
  translation_m: [0.0, 0.4]
  min_overlap: 0.3
  augment: true
  exposure_log_range: 0.5
  gamma_range: [0.6, 1.6]
  vignette_max: 0.5
  noise_max: 4.0
  flip: true
