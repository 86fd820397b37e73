# Pair-convergence benchmark with the feature-metric aligner (BA-Net-style; docs/featuremetric.md).
#   flownorm-vo experiment configs/experiments/pairs_featuremetric.yaml --out runs/pairs_fm
# Same pairs, noise levels and start poses as configs/experiments/pairs.yaml; the photometric
# rows (dso, flownorm_oracle) beside the feature-metric rows (fm_*). Features are extracted
# once per pair. Switch the extractor with --set features=descriptor_fields.
experiment: pairs
seed: 0
methods: [dso, flownorm_oracle, fm_dso, fm_flownorm_oracle, fm_flownorm_dis]
baseline: fm_dso             # the targets compare the feature-metric rows (the paper's BA-Net case)
compare: fm_flownorm_oracle
features: learned            # or: descriptor_fields (no training)
pairs:
  count: 200
  width: 640
  height: 480
  focal_ratio: 0.75
  rotation_deg: [0.0, 30.0]
  translation_m: [0.0, 0.5]
  min_overlap: 0.3
  points: 2000
noise:
  perturbations: 3
  levels:
    # rotation only
    - {rot_deg: 0.0, trans: 0.0}
    - {rot_deg: 2.5, trans: 0.0}
    - {rot_deg: 5.0, trans: 0.0}
    - {rot_deg: 7.5, trans: 0.0}
    - {rot_deg: 10.0, trans: 0.0}
    - {rot_deg: 15.0, trans: 0.0}
    - {rot_deg: 20.0, trans: 0.0}
    - {rot_deg: 30.0, trans: 0.0}
    # translation only (fraction of the median scene depth)
    - {rot_deg: 0.0, trans: 0.05}
    - {rot_deg: 0.0, trans: 0.1}
    - {rot_deg: 0.0, trans: 0.15}
    - {rot_deg: 0.0, trans: 0.2}
    - {rot_deg: 0.0, trans: 0.3}
    # both
    - {rot_deg: 2.5, trans: 0.025}
    - {rot_deg: 5.0, trans: 0.05}
    - {rot_deg: 10.0, trans: 0.1}
    - {rot_deg: 15.0, trans: 0.15}
    - {rot_deg: 20.0, trans: 0.2}
    - {rot_deg: 30.0, trans: 0.3}
success:
  max_rotation_deg: 0.5
  max_translation: 0.02
oracle:
  sigma: 0.5
  noise_px: 0.0
  bias_px: 0.0
dis:
  preset: medium
  working_width: 320
  working_height: 240
plot: true
