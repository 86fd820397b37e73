# Frame-skip sweep on the TUM-MonoVO benchmark (50 sequences; flownorm.md §6, reference.md §1).
# data_root is the folder holding sequence_01 ... sequence_50 (each with images.zip or images/,
# times.txt, camera.txt, pcalib.txt, vignette.png, groundtruthSync.txt). Point it at yours:
#   flownorm-vo experiment configs/experiments/skip_sweep_tum.yaml --out runs/skip_tum \
#       --set data_root=/data/tum-mono --workers 2
#   (a subset: --set max_sequences=5; one sequence: --set 'datasets=[{path: sequence_11}]')
# The paper's protocol: skips 1..13, 2 repetitions each (1300 runs for 50 sequences).
experiment: skip_sweep
name: skip_sweep_tum
data_root: ${TUM_MONO_ROOT}
datasets:
  - {path: "sequence_*"}
methods: [dso, flowinit, flownorm]
flow_sources: [dis]
skips: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13]
repetitions: 2
seed: 0
config: {}
# Add the original DSO as a baseline (method dso-cpp) with:
#   --set 'methods=[dso,dso-cpp,flowinit,flownorm]' --set dso_cpp.binary=/opt/dso/build/bin/dso_dataset
dso_cpp:
  binary: null
  preset: 0
  mode: null
