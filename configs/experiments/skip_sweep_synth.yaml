# Frame-skip sweep on rendered sequences (flownorm.md §6, the paper's Table I protocol).
#   flownorm-vo experiment configs/experiments/skip_sweep_synth.yaml --out runs/skip_synth
#   flownorm-vo report runs/skip_synth
# This is the sweep behind docs/results.md: 4 sequences x 3 methods x 8 skips x 1 repetition
# at 320x240 (96 runs, ~30 minutes on 2 shared cores). The paper's protocol:
#   --set 'skips=[1,2,3,4,5,6,7,8,9,10,11,12,13]' --set repetitions=2
# Rendered sequences are written once into OUT/datasets/ and reused.
experiment: skip_sweep
name: skip_sweep_synth
datasets:
  - {preset: handheld_room, seed: 0, width: 320, height: 240}
  - {preset: handheld_room, seed: 1, width: 320, height: 240, name: handheld_room-s1}
  - {preset: handheld_room, seed: 2, width: 320, height: 240, name: handheld_room-s2}
  - {preset: handheld_room, seed: 3, width: 320, height: 240, name: handheld_room-s3}
methods: [dso, flowinit, flownorm]
flow_sources: [dis]
skips: [1, 2, 3, 4, 6, 8, 10, 13]
repetitions: 1
seed: 0
config:
  dataset: {prefetch: 2}
  # Rendered GT is valid everywhere; e_align uses the first/last 30 % as the TUM-MonoVO
  # start/end segments (default 15 %): at large skips a failed first initialisation
  # otherwise leaves fewer than 3 poses in a 300-frame sequence's start segment.
  evaluation: {segment_fraction: 0.3}
