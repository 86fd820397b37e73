# Training of the shrunken PWC-Net (flownorm-vo train-flow configs/train_flow.yaml).
# Keys and defaults: flownorm_vo/flow/train.py TrainConfig; override with --set key=value.
out_dir: runs/train_flow        # ignored folder (/runs/); last.pt, best.pt, history.jsonl
seed: 0
iterations: 30000               # a few 10k: 5-17 h of one CPU core at 0.6-2 s/it (160x224, batch 4)
iters_per_epoch: 250            # validation EPE after every epoch
batch_size: 4                   # more Adam steps per CPU-second than 8 early on
lr: 4.0e-4                      # paper 1e-4; from scratch on CPU we need faster progress
lr_milestones: [20000, 26000]
warmup: 200
weight_decay: 4.0e-4            # γ = 0.0004 (paper)
alphas: [0.08, 0.02, 0.01, 0.005]   # levels 5 (15x20), 4, 3, 2 (120x160)
val_pairs: 48
threads: 1                      # keep the shared machine usable
workers: 1                      # on a GPU machine: 8 or more (rendering is the bottleneck)
checkpoint_minutes: 4.0
device: auto                    # cuda when torch sees a GPU, else cpu
precision: fp32                 # bf16 only where the hardware has it (scripts/bench_train_flow.py)
crop: [160, 224]                # small random crops of the 240x320 pairs
layer_fraction: 0.5             # photo layer pairs (training_layers.py); rest rendered rooms
start_fraction: 0.6             # pairs with a start flow: the residual task of the VO prior
curriculum_iterations: 4000     # layer motion and start error grow from 30 % to full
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
layers:
  size: [320, 240]
  layers: [1, 4]
  layer_size: [40.0, 150.0]
  max_shift: 24.0
  max_rotation_deg: 12.0
  scale_log_range: 0.12
  perspective: 0.0003
  blur_max: 1.2
  layer_gain: 0.1
