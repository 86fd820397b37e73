"""One run of the grid → one store row: the code every worker (pool or Dask) executes.

:func:`execute_task` never raises: a run that fails is recorded with ``status: failed``
and the error message, so the rest of the grid goes on. The row holds the metrics of
the TUM-MonoVO protocol (``e_align`` first), the loss counters the max-skip columns of
Table I need, timings, and the path of the run's own output folder.
"""

from __future__ import annotations

import logging
import math
import time
import traceback
from pathlib import Path
from typing import Any

from flownorm_vo.experiments.grid import RunTask
from flownorm_vo.experiments.store import ResultStore

log = logging.getLogger(__name__)

METRIC_KEYS = ("e_align", "e_scale", "e_rot_deg", "e_rmse", "ate_rmse", "ate_percent",
               "scale_drift")
# keyframe scores (our keyframes.txt, DSO's result.txt) lifted into the row with this prefix
KEYFRAME_KEYS = ("e_align", "ate_rmse", "ate_percent", "scale_drift")


def _base_row(task: RunTask) -> dict[str, Any]:
    return {
        "run_id": task.run_id, "run_hash": task.run_hash, "spec_hash": task.spec_hash,
        "dataset": task.dataset, "dataset_path": task.dataset_path, "method": task.method,
        "flow_source": task.flow_source, "skip": task.skip, "repetition": task.repetition,
        "seed": task.seed, "out_dir": task.out_dir,
    }


def row_from_summary(task: RunTask, summary: dict[str, Any], wall_s: float) -> dict[str, Any]:
    """Store row of a finished run from its ``summary.json`` dict.

    ``lost`` (the max-skip-without-loss bookkeeping): the run lost tracking at least once
    (``losses`` > 0), did not finish, or has no finite e_align (DSO stops at LOST and then
    has no end segment, reference.md §1.3 item 7).
    """
    metrics = {k: v for k, v in (summary.get("metrics") or {}).items()}
    for k in METRIC_KEYS:
        metrics.setdefault(k, math.inf)
    e_align = float(metrics["e_align"])
    losses = int(summary.get("losses", 0) or 0)
    status = str(summary.get("status", "finished"))
    row = _base_row(task)
    kf_metrics = dict(summary.get("keyframe_metrics") or {})
    row.update({
        "status": "finished" if status == "finished" else "failed",
        "error": summary.get("error") or ("" if status == "finished" else status),
        **{k: metrics[k] for k in METRIC_KEYS},
        **{f"kf_{k}": kf_metrics.get(k, math.inf) for k in KEYFRAME_KEYS},
        "metrics": metrics,
        "keyframe_metrics": kf_metrics,
        "losses": losses,
        "resets": summary.get("resets", []),
        "lost": bool(losses > 0 or status != "finished" or not math.isfinite(e_align)),
        "frames": summary.get("frames"),
        "frames_tracked": summary.get("frames_tracked"),
        "keyframes": summary.get("keyframes"),
        "fps": summary.get("fps"),
        "wall_time_s": wall_s,
        "timing_ms_per_frame": summary.get("timing_ms_per_frame", {}),
        # the tracking RMSE's largest rise against its map's start (output/health.py)
        "rmse_rise": (summary.get("tracking_rmse") or {}).get("max_ratio", math.nan),
    })
    return row


def failed_row(task: RunTask, message: str, wall_s: float = math.nan) -> dict[str, Any]:
    """Row of a run that raised (or whose worker died): failed, lost, every metric inf."""
    row = _base_row(task)
    row.update({"status": "failed", "error": message, **{k: math.inf for k in METRIC_KEYS},
                **{f"kf_{k}": math.inf for k in KEYFRAME_KEYS},
                "metrics": {}, "keyframe_metrics": {}, "losses": 0, "resets": [], "lost": True,
                "frames": None,
                "frames_tracked": None, "keyframes": None, "fps": None,
                "wall_time_s": wall_s, "rmse_rise": math.nan})
    return row


def _run_ours(task: RunTask) -> dict[str, Any]:
    from flownorm_vo.config import Config, from_dict
    from flownorm_vo.run import run_sequence

    cfg = from_dict(Config, task.vo_config, source=f"run {task.run_id}")
    summary = run_sequence(task.dataset_path, cfg, task.out_dir, progress=False)
    kf = score_keyframes(Path(task.out_dir) / "keyframes.txt", task.dataset_path, cfg)
    if kf is not None:
        summary["keyframe_metrics"] = kf
    return summary


def score_keyframes(path: Path, dataset_path: str | Path, cfg: Any) -> dict[str, Any] | None:
    """Metrics of a keyframes.txt against the run's ground truth (None: no GT or no file).

    Why here: issue #13 compares our keyframes.txt with DSO's result.txt (keyframes
    only), like with like; run_sequence scores trajectory.txt only.
    """
    from flownorm_vo.datasets import DatasetOptions, open_dataset
    from flownorm_vo.evaluation.metrics import score_trajectory
    from flownorm_vo.trajectory import read_tum

    if not path.is_file() or path.stat().st_size == 0:
        return None
    d = cfg.dataset
    ds = open_dataset(Path(dataset_path), DatasetOptions(
        start=d.start, end=d.end, skip=d.skip, max_frames=d.max_frames,
        photometric="none", prefetch=0))
    try:
        gt = ds.ground_truth
    finally:
        if hasattr(ds, "close"):
            ds.close()
    if gt is None:
        return None
    return score_trajectory(read_tum(path, allow_unsorted=True), gt, cfg.evaluation)


def execute_task(task: RunTask) -> dict[str, Any]:
    """Run one task, write its row into the store, return the row (never raises)."""
    t0 = time.perf_counter()
    if task.threads is not None:
        import cv2

        cv2.setNumThreads(int(task.threads))
    try:
        if task.method == "dso-cpp":
            from flownorm_vo.experiments.dso_cpp import run_dso_cpp

            summary = run_dso_cpp(task)
        else:
            summary = _run_ours(task)
        row = row_from_summary(task, summary, time.perf_counter() - t0)
    except Exception as exc:  # recorded, never propagated: the grid goes on
        from flownorm_vo.errors import FlownormError

        msg = str(exc) if isinstance(exc, FlownormError) else f"{type(exc).__name__}: {exc}"
        log.debug("run %s failed:\n%s", task.run_id, traceback.format_exc())
        row = failed_row(task, msg, time.perf_counter() - t0)
    ResultStore(Path(task.store_dir).parent).put(row)
    return row


