"""Evaluation plots: an estimate against ground truth after alignment, and its error over time.

``write_eval_plots(est, gt, out_dir)`` writes two PNGs (what ``flownorm-vo eval --plots``
produces):

* ``eval_trajectory.png`` — top and side views of the aligned estimate over the ground truth;
* ``eval_error.png`` — position error of every associated pose against time, with its RMSE.

``plot_run(run_dir, path)`` draws a run folder alone (trajectory, keyframes and points.ply),
e.g. for documentation. matplotlib (the ``eval`` / ``dev`` extra) is imported lazily with the
non-interactive Agg backend; without it these functions raise one clear FlownormError.

Convention: views are taken in the principal axes of the ground-truth positions (a dataset's
world frame need not have a vertical axis): "top" = the plane of the two largest axes, "side"
= the largest against the smallest. All positions are in ground-truth units after the fit.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flownorm_vo.errors import FlownormError, InputError
from flownorm_vo.trajectory import Trajectory, associate

TRAJECTORY_PNG = "eval_trajectory.png"
ERROR_PNG = "eval_error.png"
RUN_PNG = "run_overview.png"

_EST_COLOR = "#1f6fd1"
_GT_COLOR = "#555555"


def require_pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend; FlownormError naming the extra if missing."""
    try:
        import matplotlib

        matplotlib.use("Agg", force=True)
        import matplotlib.pyplot as plt
    except ImportError:
        raise FlownormError(
            "plots need matplotlib, which is not installed: pip install 'flownorm-vo[eval]' "
            "(or matplotlib)"
        ) from None
    return plt


@dataclass
class AlignedTrajectories:
    """An estimate mapped onto the ground truth by the fit of its associated positions.

    t: (n,) estimate timestamps of the associated poses (seconds, or dataset units).
    p_est: (n, 3) aligned estimated positions; p_gt: (n, 3) their ground-truth positions.
    errors: (n,) ‖p_est − p_gt‖. est_all: (m, 3) every finite estimated position aligned;
    gt_all: (k, 3) every valid ground-truth position. (R, t_align, s): est → GT similarity,
    p ↦ s·R·p + t_align. axes: (3, 3) rows = GT principal axes, largest first.
    """

    t: np.ndarray
    p_est: np.ndarray
    p_gt: np.ndarray
    errors: np.ndarray
    est_all: np.ndarray
    gt_all: np.ndarray
    R: np.ndarray
    t_align: np.ndarray
    s: float
    axes: np.ndarray
    align: str

    @property
    def rmse(self) -> float:
        """Root mean square of ``errors`` (the ATE)."""
        return float(np.sqrt(np.mean(self.errors**2)))


def align_trajectories(est: Trajectory, gt: Trajectory, align: str = "sim3",
                       max_diff: float = 0.01) -> AlignedTrajectories:
    """Associate ``est`` with ``gt`` by timestamp and fit est → GT (Umeyama).

    align: "sim3" (monocular: with scale), "se3" or "none". Raises ValueError when fewer
    than 3 finite poses associate within ``max_diff``.
    """
    from flownorm_vo.evaluation.metrics import umeyama

    ia, ib = associate(est.timestamps, gt.timestamps, max_diff)
    ok = est.valid_mask()[ia] & gt.valid_mask()[ib]
    ia, ib = ia[ok], ib[ok]
    if ia.size < 3:
        raise ValueError(f"only {ia.size} poses associate within {max_diff} "
                         "(timestamp units); need 3 to align")
    p_e = est.T_world_cam[ia, :3, 3]
    p_g = gt.T_world_cam[ib, :3, 3]
    if align == "none":
        R, t, s = np.eye(3), np.zeros(3), 1.0
    elif align in ("sim3", "se3"):
        R, t, s = umeyama(p_e, p_g, with_scale=(align == "sim3"))
    else:
        raise ValueError(f"align must be 'sim3', 'se3' or 'none', got {align!r}")
    est_all = est.T_world_cam[est.valid_mask(), :3, 3]
    aligned = s * est_all @ R.T + t
    p_est = s * p_e @ R.T + t
    gt_all = gt.T_world_cam[gt.valid_mask(), :3, 3]
    centred = gt_all - gt_all.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=True)
    return AlignedTrajectories(
        t=est.timestamps[ia].copy(), p_est=p_est, p_gt=p_g.copy(),
        errors=np.linalg.norm(p_est - p_g, axis=1), est_all=aligned, gt_all=gt_all.copy(),
        R=R, t_align=t, s=float(s), axes=vt, align=align,
    )


def plot_trajectory_views(a: AlignedTrajectories, path: str | Path, title: str = "") -> Path:
    """Top and side views of the aligned estimate over the ground truth → PNG at ``path``."""
    plt = require_pyplot()
    origin = a.gt_all.mean(axis=0)
    g = (a.gt_all - origin) @ a.axes.T
    e = (a.est_all - origin) @ a.axes.T
    e0 = (a.p_est[:1] - origin) @ a.axes.T  # first associated pair: where both start
    g0 = (a.p_gt[:1] - origin) @ a.axes.T
    fig, axs = plt.subplots(1, 2, figsize=(11, 5), dpi=110)
    for ax, (i, j), name in ((axs[0], (0, 1), "top"), (axs[1], (0, 2), "side")):
        ax.plot(g[:, i], g[:, j], "-", color=_GT_COLOR, lw=1.6, label="ground truth")
        ax.plot(e[:, i], e[:, j], "-", color=_EST_COLOR, lw=1.2, label="estimate (aligned)")
        ax.plot(e0[:, i], e0[:, j], "o", color=_EST_COLOR, ms=5)
        ax.plot(g0[:, i], g0[:, j], "o", color=_GT_COLOR, ms=5, label="first matched pose")
        ax.set_xlabel(f"principal axis {i + 1}")
        ax.set_ylabel(f"principal axis {j + 1}")
        ax.set_title(f"{name} view")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    axs[0].legend(loc="best", fontsize=8)
    scale = f", scale {a.s:.3g}" if a.align == "sim3" else ""
    fig.suptitle(f"{title + ': ' if title else ''}{a.align.upper()} alignment{scale}, "
                 f"ATE RMSE {a.rmse:.4g} over {len(a.errors)} poses")
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_position_error(a: AlignedTrajectories, path: str | Path, title: str = "") -> Path:
    """Position error of each associated pose against time (since the first) → PNG."""
    plt = require_pyplot()
    t = a.t - a.t[0]
    fig, ax = plt.subplots(figsize=(9, 3.6), dpi=110)
    ax.plot(t, a.errors, "-", color=_EST_COLOR, lw=1.2, label="‖p_est − p_gt‖")
    ax.axhline(a.rmse, color="#d1401f", ls="--", lw=1.0, label=f"RMSE {a.rmse:.4g}")
    ax.set_xlabel("time since first pose")
    ax.set_ylabel("position error (GT units)")
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"{title + ': ' if title else ''}position error after "
                 f"{a.align.upper()} alignment")
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out)
    plt.close(fig)
    return out


def write_eval_plots(est: Trajectory, gt: Trajectory, out_dir: str | Path,
                     align: str = "sim3", max_diff: float = 0.01,
                     title: str = "") -> list[Path]:
    """Both evaluation PNGs into ``out_dir`` (created); returns their paths."""
    require_pyplot()  # fail before any work when matplotlib is missing
    a = align_trajectories(est, gt, align=align, max_diff=max_diff)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [plot_trajectory_views(a, out / TRAJECTORY_PNG, title),
            plot_position_error(a, out / ERROR_PNG, title)]


def plot_run(run_dir: str | Path, path: str | Path | None = None,
             gt: Trajectory | None = None, max_points: int = 20000) -> Path:
    """Overview of a run folder: trajectory, keyframes and points.ply, top (x–z) and side
    (z–height) views in the VO's world frame (the first camera: x right, y down, z forward).

    ``gt``: optional ground truth, Sim(3)-aligned *onto the estimate* and drawn in grey.
    Writes ``run_overview.png`` in the run folder unless ``path`` is given.
    """
    from flownorm_vo.output.files import read_ply
    from flownorm_vo.trajectory import read_tum

    plt = require_pyplot()
    run = Path(run_dir)
    traj_path = run / "trajectory.txt"
    if not traj_path.is_file():
        raise InputError(traj_path, "trajectory file not found")
    est = read_tum(traj_path)
    p = est.T_world_cam[est.valid_mask(), :3, 3]
    kf = read_tum(run / "keyframes.txt") if (run / "keyframes.txt").is_file() else None
    pts, cols = (read_ply(run / "points.ply") if (run / "points.ply").is_file()
                 else (np.zeros((0, 3), np.float32), None))
    if len(pts) > max_points:
        keep = np.random.default_rng(0).choice(len(pts), max_points, replace=False)
        pts = pts[keep]
        cols = None if cols is None else cols[keep]
    g = None
    if gt is not None:
        inv = align_trajectories(gt, est)  # GT → estimate frame
        g = inv.est_all
    fig, axs = plt.subplots(1, 2, figsize=(11, 5), dpi=110)
    for ax, (i, j, si, sj), name in ((axs[0], (0, 2, 1, 1), "top (x–z)"),
                                     (axs[1], (2, 1, 1, -1), "side (z–height)")):
        if len(pts):
            c = None if cols is None else cols.astype(np.float64) / 255.0
            ax.scatter(si * pts[:, i], sj * pts[:, j], s=0.6, c=c, alpha=0.6,
                       linewidths=0, label=f"points ({len(pts)})")
        if g is not None:
            ax.plot(si * g[:, i], sj * g[:, j], "-", color=_GT_COLOR, lw=1.5,
                    label="ground truth (aligned)")
        ax.plot(si * p[:, i], sj * p[:, j], "-", color="k", lw=1.4, label="trajectory")
        if kf is not None and len(kf):
            k = kf.T_world_cam[kf.valid_mask(), :3, 3]
            ax.plot(si * k[:, i], sj * k[:, j], "s", color="#d1401f", ms=3, label="keyframes")
        _robust_limits(ax, np.stack([si * pts[:, i], sj * pts[:, j]], axis=1),
                       np.stack([si * p[:, i], sj * p[:, j]], axis=1))
        ax.set_xlabel(["x", "y", "z"][i])
        ax.set_ylabel(["x", "height (−y)", "z"][j] if sj < 0 else ["x", "y", "z"][j])
        ax.set_title(name)
        ax.set_aspect("equal", adjustable="box")
        ax.grid(True, alpha=0.3)
    axs[0].legend(loc="best", fontsize=8, markerscale=4)
    fig.suptitle(f"{run.name}: {len(p)} poses, {len(pts)} points")
    fig.tight_layout()
    out = Path(path) if path is not None else run / RUN_PNG
    fig.savefig(out)
    plt.close(fig)
    return out


def _robust_limits(ax: Any, points_2d: np.ndarray, path_2d: np.ndarray) -> None:
    """Axis limits covering the path and the 1st..99th percentile of the points (a few
    far-off points would otherwise shrink the map to a dot)."""
    parts = [path_2d[np.all(np.isfinite(path_2d), axis=1)]]
    pts = points_2d[np.all(np.isfinite(points_2d), axis=1)]
    if len(pts) >= 10:
        parts.append(np.percentile(pts, [1.0, 99.0], axis=0))
    box = np.concatenate([q for q in parts if len(q)]) if any(len(q) for q in parts) else None
    if box is None:
        return
    lo, hi = box.min(axis=0), box.max(axis=0)
    pad = 0.05 * max(float(np.max(hi - lo)), 1e-6)
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
