# Pair-convergence benchmark (the paper's BA-Net experiment; docs/pair_benchmark.md).
#   flownorm-vo experiment configs/experiments/pairs.yaml --out runs/pairs
# 200 rendered pairs × 19 noise levels × 3 start poses = 11400 trials per method
# (about 10 minutes on 2 CPU cores). Override any key with --set, e.g. --set pairs.count=50.
experiment: pairs
seed: 0
methods: [dso, flownorm_oracle, flownorm_dis, flowinit_dis, flownorm_network, flowinit_network]
baseline: dso            # the plain Huber tracker the targets compare against
compare: flownorm_oracle # the method the targets are about
pairs:
  count: 200
  width: 640             # 4 pyramid levels; FlowNorm acts on 160×120 and 80×60
  height: 480
  focal_ratio: 0.75      # fx = fy = 480 px
  rotation_deg: [0.0, 30.0]   # the pair's own view change (uniform)
  translation_m: [0.0, 0.5]
  min_overlap: 0.3
  points: 2000           # DSO pixel selector, ground-truth inverse depths
noise:
  perturbations: 3       # random start poses per pair and level (same directions at every level)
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
  max_rotation_deg: 0.5  # converged runs end within ~0.03° and ~0.1 % of depth
  max_translation: 0.02  # fraction of the median scene depth
oracle:
  sigma: 0.5
  noise_px: 0.0
  bias_px: 0.0
dis:
  preset: medium
  working_width: 320
  working_height: 240
plot: true
