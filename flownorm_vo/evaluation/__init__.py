"""evaluation: trajectory metrics (ATE, RPE, TUM-MonoVO alignment error)."""

from flownorm_vo.evaluation.metrics import (
    AlignmentResult,
    AteResult,
    RpeResult,
    alignment_error,
    ate,
    make_segment_gt,
    rpe,
    trajectory_length,
    umeyama,
)

__all__ = [
    "AlignmentResult",
    "AteResult",
    "RpeResult",
    "alignment_error",
    "ate",
    "make_segment_gt",
    "rpe",
    "trajectory_length",
    "umeyama",
]
