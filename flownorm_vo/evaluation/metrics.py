"""Trajectory metrics: Umeyama alignment, ATE, RPE and the TUM-MonoVO alignment error.

ATE and RPE are defined like evo's APE/RPE (translation part, rotation angle) so numbers
can be compared with evo's; ``alignment_error`` is the TUM-MonoVO benchmark's e_align
(Engel, Usenko, Cremers 2016, arXiv:1607.02555; Matlab ``efficientEvalDrift.m``).
Definitions and pitfalls: docs/metrics.md.

Convention: every alignment maps the estimate onto the reference, ``p_ref ≈ s·R·p_est + t``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from flownorm_vo.geometry.lie import se3_inverse, so3_log
from flownorm_vo.trajectory import Trajectory, associate

Align = Literal["sim3", "se3", "none"]


def umeyama(
    src: np.ndarray, dst: np.ndarray, with_scale: bool
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity (or rigid) fit ``dst ≈ s·R·src + t`` (Umeyama 1991).

    src, dst: (N,3) float64 corresponding points, N ≥ 3, finite. Reflection-safe: R is a
    proper rotation (det +1) even when the best orthogonal fit would be a reflection.
    Returns (R (3,3), t (3,), s) with s = 1 when ``with_scale`` is False. Raises
    ValueError on mismatched shapes, fewer than 3 points, non-finite values or (with
    scale) zero spread of src.
    """
    x = np.asarray(src, dtype=np.float64)
    y = np.asarray(dst, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape != y.shape:
        raise ValueError(f"umeyama: need two (N,3) arrays, got {x.shape} and {y.shape}")
    if x.shape[0] < 3:
        raise ValueError(f"umeyama: need at least 3 point pairs, got {x.shape[0]}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("umeyama: non-finite points")
    mu_x = x.mean(axis=0)
    mu_y = y.mean(axis=0)
    xc = x - mu_x
    yc = y - mu_y
    var_x = float(np.mean(np.sum(xc * xc, axis=1)))
    cov = yc.T @ xc / x.shape[0]
    U, d, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2] = -1.0
    R = (U * S) @ Vt
    if with_scale:
        if not var_x > 0.0:
            raise ValueError("umeyama: source points have zero spread; scale is undefined")
        s = float(np.dot(d, S) / var_x)
    else:
        s = 1.0
    t = mu_y - s * R @ mu_x
    return R, t, s


def _sim3_matrix(R: np.ndarray, t: np.ndarray, s: float) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = s * R
    M[:3, 3] = t
    return M


def _apply_sim3(R: np.ndarray, t: np.ndarray, s: float, p: np.ndarray) -> np.ndarray:
    return s * p @ R.T + t


def _rotation_angle_deg(R: np.ndarray) -> float:
    return math.degrees(float(np.linalg.norm(so3_log(np.ascontiguousarray(R)))))


def _stats(errors: np.ndarray) -> dict[str, float]:
    if errors.size == 0:
        return {"rmse": math.nan, "mean": math.nan, "median": math.nan, "max": math.nan}
    return {
        "rmse": float(np.sqrt(np.mean(errors * errors))),
        "mean": float(np.mean(errors)),
        "median": float(np.median(errors)),
        "max": float(np.max(errors)),
    }


def _associated_finite(
    est: Trajectory, ref: Trajectory, max_diff: float
) -> tuple[np.ndarray, np.ndarray]:
    """Indices (into est, ref) of associated pairs where both poses are finite."""
    ia, ib = associate(est.timestamps, ref.timestamps, max_diff)
    ok = est.valid_mask()[ia] & ref.valid_mask()[ib]
    return ia[ok], ib[ok]


def _fit(
    align: Align, p_est: np.ndarray, p_ref: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    if align == "none":
        return np.eye(3), np.zeros(3), 1.0
    if align not in ("sim3", "se3"):
        raise ValueError(f"align must be 'sim3', 'se3' or 'none', got {align!r}")
    return umeyama(p_est, p_ref, with_scale=(align == "sim3"))


@dataclass
class AteResult:
    """Absolute trajectory error (translation) after alignment, in reference units.

    errors: (n,) ‖s·R·p_est + t − p_ref‖ per associated pose; (R, t, s) the alignment.
    """

    rmse: float
    mean: float
    median: float
    max: float
    n: int
    R: np.ndarray
    t: np.ndarray
    s: float
    errors: np.ndarray = field(repr=False)


def ate(
    est: Trajectory, ref: Trajectory, align: Align = "sim3", max_diff: float = 0.01
) -> AteResult:
    """Absolute trajectory error of ``est`` against ``ref`` (evo APE, translation part).

    Poses are associated by nearest timestamp (|Δt| ≤ max_diff, one-to-one) and rows
    where either pose is NaN are dropped; ``align`` fits est → ref positions by Umeyama
    with scale ("sim3", monocular), without ("se3"), or not at all ("none").
    Raises ValueError when fewer than 3 poses associate (for "none": fewer than 1).
    """
    ia, ib = _associated_finite(est, ref, max_diff)
    need = 1 if align == "none" else 3
    if ia.size < need:
        raise ValueError(
            f"ate: only {ia.size} poses associate within {max_diff} s; need {need}"
        )
    p_est = est.T_world_cam[ia, :3, 3]
    p_ref = ref.T_world_cam[ib, :3, 3]
    R, t, s = _fit(align, p_est, p_ref)
    errors = np.linalg.norm(_apply_sim3(R, t, s, p_est) - p_ref, axis=1)
    return AteResult(n=int(ia.size), R=R, t=t, s=s, errors=errors, **_stats(errors))


@dataclass
class RpeResult:
    """Relative pose error over frame pairs (i, i+delta) of the associated trajectories.

    trans_*: ‖trans(E_i)‖ in reference units; rot_*_deg: angle of rot(E_i) in degrees,
    with ``E_i = (Q_i⁻¹ Q_{i+Δ})⁻¹ (P_i⁻¹ P_{i+Δ})`` (Q reference, P aligned estimate).
    """

    trans_rmse: float
    trans_mean: float
    trans_median: float
    trans_max: float
    rot_rmse_deg: float
    rot_mean_deg: float
    rot_median_deg: float
    rot_max_deg: float
    n: int
    delta: int
    s: float
    trans_errors: np.ndarray = field(repr=False)
    rot_errors_deg: np.ndarray = field(repr=False)


def rpe(
    est: Trajectory,
    ref: Trajectory,
    delta: int = 1,
    max_diff: float = 0.01,
    align: Align = "sim3",
    all_pairs: bool = False,
) -> RpeResult:
    """Relative pose error, like evo's ``RPE(translation_part / rotation_angle_deg,
    delta=delta, delta_unit=Unit.frames)``.

    The trajectories are associated (as in ``ate``, NaN rows dropped) and ``est`` is aligned
    to ``ref`` first (only the scale of "sim3" changes relative poses). Pairs are the
    consecutive (0, Δ), (Δ, 2Δ), … of the associated sequence, or every (i, i+Δ) with
    ``all_pairs``. Raises ValueError when no pair exists.
    """
    if delta < 1:
        raise ValueError(f"rpe: delta must be ≥ 1 frame, got {delta}")
    ia, ib = _associated_finite(est, ref, max_diff)
    need = 3 if align != "none" else 0
    if ia.size < max(need, delta + 1):
        raise ValueError(
            f"rpe: only {ia.size} poses associate within {max_diff} s; "
            f"need {max(need, delta + 1)}"
        )
    P = est.T_world_cam[ia].copy()
    Q = ref.T_world_cam[ib]
    R, t, s = _fit(align, P[:, :3, 3], Q[:, :3, 3])
    P[:, :3, :3] = R @ P[:, :3, :3]
    P[:, :3, 3] = _apply_sim3(R, t, s, P[:, :3, 3])
    n = ia.size
    if all_pairs:
        i = np.arange(0, n - delta)
    else:
        i = np.arange(0, n - delta, delta)
    j = i + delta
    trans = np.empty(i.size)
    rot = np.empty(i.size)
    for k in range(i.size):
        Q_rel = se3_inverse(Q[i[k]]) @ Q[j[k]]
        P_rel = se3_inverse(P[i[k]]) @ P[j[k]]
        E = se3_inverse(Q_rel) @ P_rel
        trans[k] = np.linalg.norm(E[:3, 3])
        rot[k] = _rotation_angle_deg(E[:3, :3])
    ts, rs = _stats(trans), _stats(rot)
    return RpeResult(
        trans_rmse=ts["rmse"], trans_mean=ts["mean"], trans_median=ts["median"],
        trans_max=ts["max"], rot_rmse_deg=rs["rmse"], rot_mean_deg=rs["mean"],
        rot_median_deg=rs["median"], rot_max_deg=rs["max"], n=int(i.size), delta=int(delta),
        s=s, trans_errors=trans, rot_errors_deg=rot,
    )


def trajectory_length(traj: Trajectory) -> float:
    """Path length: sum of ‖p_{k+1} − p_k‖ over consecutive rows that are both valid.

    NaN rows break the path (the jump across a ground-truth gap is not counted).
    """
    if len(traj) < 2:
        return 0.0
    valid = traj.valid_mask()
    both = valid[1:] & valid[:-1]
    p = traj.T_world_cam[:, :3, 3]
    steps = np.linalg.norm(p[1:][both] - p[:-1][both], axis=1)
    return float(np.sum(steps))


@dataclass
class AlignmentResult:
    """TUM-MonoVO drift metrics; every number is inf when the evaluation failed.

    e_align: RMS over all estimated positions of ‖S_E p − S_A p‖ (GT units).
    e_s: scale drift s_A / s_E (1 = none). e_r_deg: angle of R_E R_Aᵀ in degrees.
    e_t: ‖translation(S_E S_A⁻¹)‖. e_rmse: RMSE of one Sim(3) fit over both segments.
    S_start / S_end: (4,4) Sim(3) est → GT fits of the start (A) and end (E) segments;
    T_drift = S_E · S_A⁻¹. reason: why it failed ("" when ok).
    """

    e_align: float
    e_s: float
    e_r_deg: float
    e_t: float
    e_rmse: float
    n_est: int
    n_start: int
    n_end: int
    S_start: np.ndarray = field(repr=False)
    S_end: np.ndarray = field(repr=False)
    T_drift: np.ndarray = field(repr=False)
    reason: str = ""

    @property
    def ok(self) -> bool:
        return math.isfinite(self.e_align)


def _failed(reason: str, n_est: int, n_start: int = 0, n_end: int = 0) -> AlignmentResult:
    nan4 = np.full((4, 4), np.nan)
    inf = math.inf
    return AlignmentResult(
        e_align=inf, e_s=inf, e_r_deg=inf, e_t=inf, e_rmse=inf, n_est=n_est,
        n_start=n_start, n_end=n_end, S_start=nan4, S_end=nan4.copy(), T_drift=nan4.copy(),
        reason=reason,
    )


def alignment_error(
    est: Trajectory, gt_sync: Trajectory, max_diff: float = 0.001, min_points: int = 3
) -> AlignmentResult:
    """TUM-MonoVO alignment error e_align (and e_s, e_r, e_t, e_rmse) of ``est``.

    gt_sync: one row per image with NaN rows between the start and end segments, like
    ``groundtruthSync.txt`` (``make_segment_gt`` builds one from a full GT).
    Protocol (efficientEvalDrift.m): sort est by time; every estimated stamp must match a
    GT row — NaN rows included — within ``max_diff`` (1 ms); the start segment A is est
    poses matched to GT rows 1..floor(N/2) (1-based, N = all GT rows), the end segment E
    those matched to rows ceil(N/2)..N, each keeping only rows whose GT is finite; Sim(3)
    fits of positions est → GT per segment. Failure (all outputs inf): empty estimate, NaN
    in it, an unassociable stamp, or fewer than ``min_points`` in a segment.
    """
    n_est = len(est)
    if n_est == 0:
        return _failed("empty estimate", 0)
    order = np.argsort(est.timestamps, kind="stable")
    t_est = est.timestamps[order]
    p_est = est.T_world_cam[order, :3, 3]
    if not (np.all(np.isfinite(t_est)) and np.all(np.isfinite(p_est))):
        return _failed("estimate contains NaN", n_est)
    t_gt = gt_sync.timestamps
    n_gt = t_gt.size
    if n_gt == 0:
        return _failed("empty ground truth", n_est)
    if np.any(np.diff(t_gt) <= 0.0):
        raise ValueError("alignment_error: ground-truth timestamps must increase strictly")
    # Matlab: advance the GT pointer while t_est − t_gt > max_diff, then require
    # |t_est − t_gt| ≤ max_diff; i.e. the first GT row with t_gt ≥ t_est − max_diff.
    gi = np.searchsorted(t_gt, t_est - max_diff, side="left")
    if np.any(gi >= n_gt):
        return _failed("cannot associate an estimated timestamp with the ground truth", n_est)
    if np.any(np.abs(t_est - t_gt[gi]) > max_diff):
        return _failed("cannot associate an estimated timestamp with the ground truth", n_est)
    p_gt = gt_sync.T_world_cam[gi, :3, 3]
    gt_ok = np.all(np.isfinite(p_gt), axis=1)
    # Rows 1..floor(N/2) and ceil(N/2)..N (1-based) → 0-based gi ≤ floor(N/2)−1, ≥ ceil(N/2)−1.
    in_a = (gi <= n_gt // 2 - 1) & gt_ok
    in_e = (gi >= (n_gt + 1) // 2 - 1) & gt_ok
    n_a, n_e = int(in_a.sum()), int(in_e.sum())
    if n_a < min_points or n_e < min_points:
        return _failed(
            f"too few poses in a segment (start {n_a}, end {n_e}; need {min_points})",
            n_est, n_a, n_e,
        )
    try:
        R_a, t_a, s_a = umeyama(p_est[in_a], p_gt[in_a], with_scale=True)
        R_e, t_e, s_e = umeyama(p_est[in_e], p_gt[in_e], with_scale=True)
        both = in_a | in_e
        R_j, t_j, s_j = umeyama(p_est[both], p_gt[both], with_scale=True)
    except ValueError as exc:
        return _failed(f"degenerate segment fit: {exc}", n_est, n_a, n_e)
    diff = _apply_sim3(R_e, t_e, s_e, p_est) - _apply_sim3(R_a, t_a, s_a, p_est)
    e_align = float(np.sqrt(np.mean(np.sum(diff * diff, axis=1))))
    joint = _apply_sim3(R_j, t_j, s_j, p_est[both]) - p_gt[both]
    e_rmse = float(np.sqrt(np.mean(np.sum(joint * joint, axis=1))))
    S_a = _sim3_matrix(R_a, t_a, s_a)
    S_e = _sim3_matrix(R_e, t_e, s_e)
    S_a_inv = _sim3_matrix(R_a.T, -(R_a.T @ t_a) / s_a, 1.0 / s_a)
    T_drift = S_e @ S_a_inv
    values = (e_align, s_a / s_e, _rotation_angle_deg(R_e @ R_a.T), e_rmse)
    if not all(math.isfinite(v) for v in values):
        return _failed("non-finite fit", n_est, n_a, n_e)
    return AlignmentResult(
        e_align=e_align, e_s=float(s_a / s_e), e_r_deg=values[2],
        e_t=float(np.linalg.norm(T_drift[:3, 3])), e_rmse=e_rmse, n_est=n_est,
        n_start=n_a, n_end=n_e, S_start=S_a, S_end=S_e, T_drift=T_drift,
    )


def make_segment_gt(traj: Trajectory, fraction: float = 0.15) -> Trajectory:
    """A groundtruthSync-like copy of a full GT: only the first and last ``fraction`` valid.

    Rows between (and any already-invalid rows) become NaN poses; timestamps are kept, so
    every frame still associates. Each segment gets round(fraction·N) rows (at least 1)
    and stays inside its half of the file, as the e_align split requires.
    Why: ICL-NUIM and rendered sequences have GT everywhere; scoring them with the same
    start/end protocol as TUM-MonoVO makes the numbers comparable (docs/metrics.md).
    """
    if not 0.0 < fraction <= 0.5:
        raise ValueError(f"make_segment_gt: fraction must be in (0, 0.5], got {fraction}")
    n = len(traj)
    k = min(max(round(fraction * n), 1), n // 2)
    T = traj.T_world_cam.copy()
    keep = np.zeros(n, dtype=bool)
    keep[:k] = True
    keep[n - k:] = True
    T[~keep] = np.nan
    T[~keep, 3] = (0.0, 0.0, 0.0, 1.0)
    return Trajectory(traj.timestamps.copy(), T)


SCALE_DRIFT_PATH_FRACTION = 0.2  # issue #13: start/end segments of 20 % of the path length


def make_length_segment_gt(traj: Trajectory, fraction: float = SCALE_DRIFT_PATH_FRACTION
                           ) -> Trajectory:
    """A groundtruthSync-like copy of a full GT whose segments cover a share of the *path*.

    The start segment holds the rows whose travelled distance is ≤ ``fraction`` of the GT
    path length, the end segment those with ≥ 1 − ``fraction``; rows between become NaN.
    Why not a share of frames (``make_segment_gt``): a sequence that starts or ends slowly
    would get segments that barely move, so their Sim(3) scales (and e_s) would rest on
    millimetres of motion; a share of the path gives both fits the same baseline. Each
    segment keeps at least 3 rows and stays inside its half of the file, as the e_align
    split requires.
    """
    if not 0.0 < fraction <= 0.5:
        raise ValueError(f"make_length_segment_gt: fraction must be in (0, 0.5], got {fraction}")
    n = len(traj)
    p = traj.T_world_cam[:, :3, 3]
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    total = cum[-1] if n else 0.0
    # alignment_error's halves overlap in the middle row when N is even (rows ≤ floor(N/2)
    # and ≥ ceil(N/2), 1-based): keep A before E's first row and E after A's last one
    a_end, e_start = (n + 1) // 2 - 1, n // 2
    k_a = min(max(int(np.searchsorted(cum, fraction * total, side="right")), 3), a_end)
    k_e = max(min(int(np.searchsorted(cum, (1.0 - fraction) * total, side="left")), n - 3),
              e_start)
    keep = np.zeros(n, dtype=bool)
    keep[:k_a] = True
    keep[k_e:] = True
    T = traj.T_world_cam.copy()
    T[~keep] = np.nan
    T[~keep, 3] = (0.0, 0.0, 0.0, 1.0)
    return Trajectory(traj.timestamps.copy(), T)


def score_trajectory(est: Trajectory, gt: Trajectory, evaluation: Any) -> dict[str, Any]:
    """Metrics of an estimated Trajectory against a per-frame GT, as ``run_sequence`` scores.

    gt: one row per (selected) frame, NaN rows where unknown. A GT valid everywhere
    (rendered, ICL-NUIM) is cut to start/end segments (``make_segment_gt``) first.
    ``scale_drift``: e_s (s_start / s_end, 1 = none) of the same alignment with segments of
    20 % of the GT path length each (``make_length_segment_gt``; the dataset's own
    segments when its GT has gaps).
    evaluation: the VO config's ``evaluation`` section (align, max_time_diff,
    segment_fraction).
    """
    valid = gt.valid_mask()
    res: dict[str, Any] = {"frames_estimated": len(est)}
    if valid.sum() >= 3 and len(est) >= 3:
        gtv = gt.subset(np.flatnonzero(valid))
        try:
            a = ate(est, gtv, align=evaluation.align, max_diff=evaluation.max_time_diff)
            length = trajectory_length(gtv)
            res.update(ate_rmse=a.rmse, ate_matched=a.n, gt_length=length,
                       ate_percent=100.0 * a.rmse / length if length > 0 else math.nan)
        except ValueError as exc:
            res["ate_error"] = str(exc)
    sync = gt if not valid.all() else make_segment_gt(gt, evaluation.segment_fraction)
    al = alignment_error(est, sync)
    res.update(e_align=al.e_align, e_scale=al.e_s, e_rot_deg=al.e_r_deg, e_rmse=al.e_rmse)
    if not al.ok:
        res["e_align_reason"] = al.reason
    # scale drift with segments of 20 % of the path length (issue #13's definition)
    sd = alignment_error(est, make_length_segment_gt(gt) if valid.all() else gt)
    res["scale_drift"] = sd.e_s
    return res
