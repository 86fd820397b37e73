# Frame-skip sweep on ICL-NUIM (8 sequences: living room lr kt0-3, office kt0-3; flownorm.md §6).
# data_root is the folder holding the sequence folders in the TUM RGB-D layout (rgb/, depth/,
# associations.txt, *.gt.freiburg), e.g. living_room_traj0_frei_png:
#   flownorm-vo experiment configs/experiments/skip_sweep_icl.yaml --out runs/skip_icl \
#       --set data_root=/data/icl-nuim
# ICL-NUIM has ground truth for every frame; e_align uses start/end segments of
# evaluation.segment_fraction of the frames (docs/metrics.md), as for rendered sequences.
experiment: skip_sweep
name: skip_sweep_icl
data_root: ${ICL_NUIM_ROOT}
datasets:
  - {path: "*_frei_png"}   # living_room_traj0_frei_png ... and the office trajN_frei_png folders
methods: [dso, flowinit, flownorm]
flow_sources: [dis]
skips: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13]
repetitions: 2
seed: 0
config: {}
