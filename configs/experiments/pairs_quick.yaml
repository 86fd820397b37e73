# Pair-convergence benchmark, quick version (< 1 minute on 2 cores): 8 pairs, a few levels.
#   flownorm-vo experiment configs/experiments/pairs_quick.yaml --out runs/pairs_quick
# Same protocol as pairs.yaml (see docs/pair_benchmark.md); only the sizes differ.
experiment: pairs
seed: 0
methods: [dso, flownorm_oracle, flownorm_dis, flowinit_dis]
baseline: dso
compare: flownorm_oracle
pairs:
  count: 8
  width: 640
  height: 480
  rotation_deg: [0.0, 30.0]
  translation_m: [0.0, 0.5]
  min_overlap: 0.3
  points: 2000
noise:
  perturbations: 2
  levels:
    - {rot_deg: 0.0, trans: 0.0}
    - {rot_deg: 5.0, trans: 0.0}
    - {rot_deg: 15.0, trans: 0.0}
    - {rot_deg: 0.0, trans: 0.1}
    - {rot_deg: 0.0, trans: 0.3}
    - {rot_deg: 10.0, trans: 0.1}
    - {rot_deg: 30.0, trans: 0.3}
success:
  max_rotation_deg: 0.5
  max_translation: 0.02
plot: true
