"""Pair-convergence benchmark: the paper's BA-Net experiment (docs/pair_benchmark.md).

Rendered image pairs with ground-truth depth and relative pose, from small to large view
changes; the start pose of the two-frame tracker is the ground truth perturbed by a rotation
and a translation of increasing size; every method aligns the same pairs from the same start
poses and a trial counts as a success when the result lies within the success threshold of
the ground truth. Methods are pluggable by name (:func:`.methods.register_method`,
:func:`.methods.register_flow_source`); ``flownorm_<source>`` and ``flowinit_<source>``
exist for every registered flow source.

Modules: :mod:`.spec` (the YAML spec), :mod:`.pair` (rendering and preparing a pair, start
poses, pose errors), :mod:`.methods` (the registry), :mod:`.result` (counts, targets, the
folder read back), :mod:`.runner` (running, writing the folder; ``flownorm-vo experiment
SPEC`` with ``experiment: pairs``). Tables and plots: :mod:`flownorm_vo.experiments.report`.
"""
