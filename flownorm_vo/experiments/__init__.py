"""Experiments: the paper's evaluation as YAML specs (docs/experiments.md).

Public API:
    run_experiment(spec_path, out_dir, overrides=(), scheduler=None, workers=None) -> Path
    make_report(results_path, out_dir=None) -> list[Path]
    load_spec(path, overrides=()) -> LoadedSpec;  spec_kind(path) -> "skip_sweep" | "pairs"
"""

from flownorm_vo.experiments.report import make_report
from flownorm_vo.experiments.spec import ExperimentSpec, LoadedSpec, load_spec, spec_kind
from flownorm_vo.experiments.sweep import run_experiment

__all__ = [
    "ExperimentSpec",
    "LoadedSpec",
    "load_spec",
    "make_report",
    "run_experiment",
    "spec_kind",
]
