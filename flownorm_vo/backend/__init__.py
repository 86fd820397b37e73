"""Windowed photometric bundle adjustment (DSO's back end): see docs/backend.md."""

from flownorm_vo.backend.optimizer import OptimizeResult, WindowBA, optimize_problem
from flownorm_vo.backend.window import BASettings, WindowProblem, build_window

__all__ = ["BASettings", "OptimizeResult", "WindowBA", "WindowProblem", "build_window",
           "optimize_problem"]
