"""Metrics: Umeyama, ATE/RPE against evo, and the TUM-MonoVO alignment error."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flownorm_vo.evaluation.metrics import (
    alignment_error,
    ate,
    make_length_segment_gt,
    make_segment_gt,
    rpe,
    score_trajectory,
    trajectory_length,
    umeyama,
)
from flownorm_vo.geometry.lie import se3_exp, sim3_exp, sim3_inverse
from flownorm_vo.trajectory import Trajectory


def smooth_trajectory(rng: np.random.Generator, n: int, dt: float = 0.05) -> Trajectory:
    """A loop with wobbling orientation (start and end near each other, like TUM-MonoVO)."""
    s = np.linspace(0.0, 2 * np.pi, n)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = 3 * np.cos(s)
    T[:, 1, 3] = 2 * np.sin(s)
    T[:, 2, 3] = 0.5 * np.sin(3 * s) + 0.01 * rng.normal(size=n)
    rotvec = np.stack([0.3 * np.sin(2 * s), 0.2 * np.cos(s), s], axis=1)
    T[:, :3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    return Trajectory(1000.0 + dt * np.arange(n), T)


def perturbed(rng: np.random.Generator, traj: Trajectory, sigma: float) -> Trajectory:
    n = len(traj)
    T = traj.T_world_cam.copy()
    for k in range(n):
        xi = np.concatenate([sigma * rng.normal(size=3), sigma * rng.normal(size=3)])
        T[k] = T[k] @ se3_exp(xi)
    return Trajectory(traj.timestamps.copy(), T)


def random_sim3(rng: np.random.Generator, scale: float | None = None) -> np.ndarray:
    zeta = np.concatenate([rng.normal(size=3) * 5, rng.normal(size=3), [0.0]])
    zeta[6] = math.log(scale) if scale is not None else rng.uniform(-1.0, 1.0)
    return sim3_exp(zeta)


def apply_sim3_to_poses(S: np.ndarray, traj: Trajectory) -> Trajectory:
    """S·T for every pose, keeping rotations orthonormal (scale applied to positions)."""
    s = np.cbrt(np.linalg.det(S[:3, :3]))
    T = traj.T_world_cam.copy()
    T[:, :3, :3] = (S[:3, :3] / s) @ T[:, :3, :3]
    T[:, :3, 3] = T[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
    return Trajectory(traj.timestamps.copy(), T)


# ---------------------------------------------------------------- Umeyama


def test_umeyama_recovers_known_similarity_and_is_reflection_safe() -> None:
    rng = np.random.default_rng(0)
    src = rng.normal(size=(30, 3))
    R_true = Rotation.random(random_state=1).as_matrix()
    t_true, s_true = rng.normal(size=3), 2.7
    dst = s_true * src @ R_true.T + t_true
    R, t, s = umeyama(src, dst, with_scale=True)
    np.testing.assert_allclose(R, R_true, rtol=0, atol=1e-12)
    np.testing.assert_allclose(t, t_true, rtol=0, atol=1e-12)
    assert s == pytest.approx(s_true, rel=1e-12)
    R, t, s = umeyama(src, dst, with_scale=False)
    assert s == 1.0 and np.linalg.det(R) == pytest.approx(1.0)
    # A mirrored target: the best orthogonal map is a reflection; we must return a rotation.
    mirrored = src * np.array([1.0, 1.0, -1.0])
    R, _, _ = umeyama(src, mirrored, with_scale=True)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(ValueError):
        umeyama(src[:2], dst[:2], with_scale=True)
    with pytest.raises(ValueError):
        umeyama(np.full((5, 3), np.nan), dst[:5], with_scale=True)


def test_umeyama_matches_evo() -> None:
    geometry = pytest.importorskip("evo.core.geometry")
    rng = np.random.default_rng(2)
    src, dst = rng.normal(size=(40, 3)), rng.normal(size=(40, 3)) + 3
    for with_scale in (True, False):
        R, t, s = umeyama(src, dst, with_scale)
        R_e, t_e, s_e = geometry.umeyama_alignment(src.T, dst.T, with_scale)
        np.testing.assert_allclose(R, R_e, rtol=0, atol=1e-12)
        np.testing.assert_allclose(t, t_e, rtol=0, atol=1e-12)
        assert s == pytest.approx(s_e, rel=1e-12)


# ---------------------------------------------------------------- ATE / RPE vs evo


def evo_pair(ref: Trajectory, est: Trajectory):
    traj_mod = pytest.importorskip("evo.core.trajectory")
    sync = pytest.importorskip("evo.core.sync")

    def to_evo(tr: Trajectory):
        return traj_mod.PoseTrajectory3D(
            poses_se3=list(tr.T_world_cam.copy()), timestamps=tr.timestamps.copy()
        )

    return sync.associate_trajectories(to_evo(ref), to_evo(est), max_diff=0.01)


def make_est_ref(seed: int) -> tuple[Trajectory, Trajectory]:
    """ref; est = noisy, Sim(3)-transformed, jittered stamps, with extra unmatched frames."""
    rng = np.random.default_rng(seed)
    ref = smooth_trajectory(rng, 120)
    est = apply_sim3_to_poses(random_sim3(rng), perturbed(rng, ref, 0.02))
    est.timestamps += rng.uniform(-0.004, 0.004, size=len(est))
    keep = np.ones(len(est), dtype=bool)
    keep[rng.choice(len(est), 10, replace=False)] = False  # dropped frames
    est = est.subset(keep)
    est.timestamps[5] += 0.02  # one stamp that matches nothing within 10 ms
    return est, ref


@pytest.mark.parametrize(("align", "evo_align", "evo_scale"),
                         [("sim3", True, True), ("se3", True, False), ("none", False, False)])
def test_ate_matches_evo(align: str, evo_align: bool, evo_scale: bool) -> None:
    main_ape = pytest.importorskip("evo.main_ape")
    metrics = pytest.importorskip("evo.core.metrics")
    est, ref = make_est_ref(3)
    ref_e, est_e = evo_pair(ref, est)
    res_e = main_ape.ape(copy.deepcopy(ref_e), copy.deepcopy(est_e),
                         metrics.PoseRelation.translation_part,
                         align=evo_align, correct_scale=evo_scale)
    res = ate(est, ref, align=align, max_diff=0.01)
    assert res.n == len(res_e.np_arrays["error_array"]) == len(est) - 1
    np.testing.assert_allclose(res.errors, res_e.np_arrays["error_array"], rtol=0, atol=1e-6)
    for key in ("rmse", "mean", "median", "max"):
        assert getattr(res, key) == pytest.approx(res_e.stats[key], abs=1e-6)
    if align == "sim3":
        assert res.rmse < 0.1  # the Sim(3) is undone; only the 2 cm noise is left


@pytest.mark.parametrize(("delta", "align", "all_pairs"),
                         [(1, "sim3", False), (4, "sim3", False), (3, "none", True),
                          (2, "se3", False)])
def test_rpe_matches_evo(delta: int, align: str, all_pairs: bool) -> None:
    main_rpe = pytest.importorskip("evo.main_rpe")
    metrics = pytest.importorskip("evo.core.metrics")
    units = pytest.importorskip("evo.core.units")
    est, ref = make_est_ref(4)
    ref_e, est_e = evo_pair(ref, est)
    res = rpe(est, ref, delta=delta, max_diff=0.01, align=align, all_pairs=all_pairs)
    for relation, mine in ((metrics.PoseRelation.translation_part, res.trans_errors),
                           (metrics.PoseRelation.rotation_angle_deg, res.rot_errors_deg)):
        res_e = main_rpe.rpe(copy.deepcopy(ref_e), copy.deepcopy(est_e), relation,
                             delta=delta, delta_unit=units.Unit.frames, all_pairs=all_pairs,
                             align=align != "none", correct_scale=align == "sim3")
        np.testing.assert_allclose(mine, res_e.np_arrays["error_array"], rtol=0, atol=1e-6)
    assert res.trans_rmse == pytest.approx(np.sqrt(np.mean(res.trans_errors**2)))
    assert res.n == res.trans_errors.size > 0


def test_rpe_is_zero_on_transformed_copy_and_sees_a_rotation_error() -> None:
    rng = np.random.default_rng(5)
    ref = smooth_trajectory(rng, 50)
    est = apply_sim3_to_poses(random_sim3(rng, scale=0.3), ref)
    res = rpe(est, ref, delta=1, align="sim3")
    assert res.trans_rmse < 1e-9 and res.rot_rmse_deg < 1e-6
    # Rotate one pose by 2° about its own z: two pairs see exactly 2°.
    est.T_world_cam[10, :3, :3] = est.T_world_cam[10, :3, :3] @ Rotation.from_euler(
        "z", 2.0, degrees=True).as_matrix()
    res = rpe(est, ref, delta=1, align="sim3")
    np.testing.assert_allclose(np.sort(res.rot_errors_deg)[-2:], [2.0, 2.0], atol=1e-6)


def test_trajectory_length_matches_evo_and_breaks_at_nan() -> None:
    traj_mod = pytest.importorskip("evo.core.trajectory")
    rng = np.random.default_rng(6)
    traj = smooth_trajectory(rng, 80)
    evo_len = traj_mod.PosePath3D(poses_se3=list(traj.T_world_cam.copy())).path_length
    assert trajectory_length(traj) == pytest.approx(evo_len, rel=1e-12)
    gap = make_segment_gt(traj, 0.25)
    p = traj.positions
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert trajectory_length(gap) == pytest.approx(steps[:19].sum() + steps[-19:].sum())


# ---------------------------------------------------------------- TUM-MonoVO e_align


def loop_gt(seed: int, n: int = 200) -> tuple[Trajectory, Trajectory]:
    """(full GT, groundtruthSync-like GT with the first/last 15 % valid)."""
    full = smooth_trajectory(np.random.default_rng(seed), n)
    return full, make_segment_gt(full, 0.15)


def test_make_segment_gt_layout() -> None:
    full, sync = loop_gt(7, 100)
    valid = sync.valid_mask()
    assert valid[:15].all() and valid[-15:].all() and not valid[15:85].any()
    np.testing.assert_array_equal(sync.timestamps, full.timestamps)
    np.testing.assert_array_equal(sync.T_world_cam[valid], full.T_world_cam[valid])
    with pytest.raises(ValueError):
        make_segment_gt(full, 0.6)


def test_alignment_error_zero_on_ground_truth_and_under_sim3() -> None:
    rng = np.random.default_rng(8)
    full, sync = loop_gt(8)
    for est in (full, apply_sim3_to_poses(random_sim3(rng, scale=0.05), full)):
        res = alignment_error(est, sync)
        assert res.ok and res.reason == ""
        assert res.e_align < 1e-9 and res.e_rmse < 1e-9
        assert res.e_s == pytest.approx(1.0, abs=1e-9)
        assert res.e_r_deg < 1e-6 and res.e_t < 1e-9
        assert res.n_est == 200 and res.n_start == res.n_end == 30


def test_alignment_error_recovers_injected_drift() -> None:
    rng = np.random.default_rng(9)
    full, sync = loop_gt(9)
    n = len(full)
    G = random_sim3(rng, scale=3.0)  # arbitrary frame/scale of the estimate
    angle_deg, scale_d, t_d = 7.0, 1.25, np.array([0.3, -0.2, 0.1])
    D = np.eye(4)
    D[:3, :3] = scale_d * Rotation.from_rotvec(
        np.radians(angle_deg) * np.array([0.0, 0.6, 0.8])).as_matrix()
    D[:3, 3] = t_d
    # est = G·gt on the first half; est = G·D⁻¹·gt on the second half (drift appears there).
    p_gt = full.positions
    first = np.arange(n) < n // 2
    M = np.where(first[:, None, None], G, G @ sim3_inverse(D))
    p_est = np.einsum("nij,nj->ni", M[:, :3, :3], p_gt) + M[:, :3, 3]
    est = Trajectory(full.timestamps.copy(), np.tile(np.eye(4), (n, 1, 1)))
    est.T_world_cam[:, :3, 3] = p_est
    res = alignment_error(est, sync)
    # Fits est→gt: S_A = G⁻¹, S_E = D·G⁻¹, so T_drift = S_E·S_A⁻¹ = D.
    np.testing.assert_allclose(res.T_drift, D, rtol=0, atol=1e-9)
    assert res.e_s == pytest.approx(1.0 / scale_d, rel=1e-9)
    assert res.e_r_deg == pytest.approx(angle_deg, abs=1e-7)
    assert res.e_t == pytest.approx(np.linalg.norm(t_d), rel=1e-9)
    S_A, S_E = sim3_inverse(G), D @ sim3_inverse(G)
    d = (p_est @ S_E[:3, :3].T + S_E[:3, 3]) - (p_est @ S_A[:3, :3].T + S_A[:3, 3])
    assert res.e_align == pytest.approx(np.sqrt(np.mean(np.sum(d**2, axis=1))), rel=1e-9)
    assert res.e_align > 0.1
    both = sync.valid_mask()
    R, t, s = umeyama(p_est[both], p_gt[both], with_scale=True)
    joint = np.sqrt(np.mean(np.sum((s * p_est[both] @ R.T + t - p_gt[both]) ** 2, axis=1)))
    assert res.e_rmse == pytest.approx(joint, rel=1e-9) and res.e_rmse > 0.01


def test_alignment_error_keyframe_subset_and_association_through_nan_rows() -> None:
    full, sync = loop_gt(10)
    # Keyframes only, stamps within 1 ms, many of them on NaN GT rows (between segments).
    idx = np.arange(0, len(full), 3)
    est = full.subset(idx)
    est.timestamps += np.random.default_rng(10).uniform(-9e-4, 9e-4, size=idx.size)
    res = alignment_error(est, sync)
    assert res.ok and res.e_align < 1e-9 and res.n_est == idx.size
    assert res.n_start == 10 and res.n_end == 10
    # The pitfall: dropping GT NaN rows before association makes middle frames unassociable.
    res_bad = alignment_error(est, sync.subset(sync.valid_mask()))
    assert not res_bad.ok and "associate" in res_bad.reason


def test_alignment_error_segment_split_follows_floor_ceil() -> None:
    for n, n_start, n_end in ((10, 5, 6), (11, 5, 6)):
        full = smooth_trajectory(np.random.default_rng(n), n)
        res = alignment_error(full, full)  # fully valid GT: the split alone decides
        assert (res.n_start, res.n_end) == (n_start, n_end)


def test_alignment_error_failures_are_inf() -> None:
    full, sync = loop_gt(11)
    n = len(full)

    def all_inf(res) -> bool:
        vals = (res.e_align, res.e_s, res.e_r_deg, res.e_t, res.e_rmse)
        return not res.ok and all(math.isinf(v) for v in vals)

    assert all_inf(alignment_error(full.subset(np.zeros(0, dtype=int)), sync))
    nan_est = full.subset(np.arange(n))
    nan_est.T_world_cam[40, 0, 3] = np.nan
    assert all_inf(alignment_error(nan_est, sync))
    shifted = full.subset(np.arange(n))
    shifted.timestamps[50] += 0.002  # 2 ms off: cannot associate
    assert all_inf(alignment_error(shifted, sync))
    lost = full.subset(np.arange(n // 2 + 10))  # "lost tracking": no end segment
    res = alignment_error(lost, sync)
    assert all_inf(res) and res.n_end == 0
    two_in_end = full.subset(np.r_[np.arange(n // 2), [n - 2, n - 1]])
    assert all_inf(alignment_error(two_in_end, sync))
    late = full.subset(np.arange(n))
    late.timestamps = late.timestamps + 1000.0
    assert all_inf(alignment_error(late, sync))


def test_scale_drift_uses_segments_of_a_fifth_of_the_path_and_sees_a_collapse() -> None:
    # a slow start: the first 40 % of the frames cover 5 % of the path
    n = 200
    speed = np.where(np.arange(n) < 80, 0.05, 1.0)
    x = np.concatenate([[0.0], np.cumsum(speed[1:])])
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = x
    T[:, 2, 3] = 0.3 * np.sin(x / 10.0)
    T[:, 1, 3] = 0.2 * np.cos(x / 7.0)
    gt = Trajectory(np.arange(n) / 30.0, T)
    sync = make_length_segment_gt(gt, 0.2)
    valid = sync.valid_mask()
    length = x[-1]
    assert np.all(x[: n // 2][valid[: n // 2]] <= 0.2 * length + 1e-12)
    assert np.all(x[n // 2:][valid[n // 2:]] >= 0.8 * length - 1e-12)
    assert valid[:80].all()  # the slow start is all inside the first 20 % of the path
    assert not valid[99] and not valid[100]  # halves of alignment_error kept apart
    # an estimate whose scale shrinks by 3.5 over the middle of the path
    shrink = np.interp(x, [0.3 * length, 0.6 * length], [1.0, 1 / 3.5])
    est_T = T.copy()
    est_T[:, :3, 3] = np.concatenate([[np.zeros(3)], np.cumsum(
        np.diff(T[:, :3, 3], axis=0) * shrink[1:, None], axis=0)])
    ev = type("Ev", (), {"align": "sim3", "max_time_diff": 0.01, "segment_fraction": 0.15})
    good = score_trajectory(gt, gt, ev)
    assert good["scale_drift"] == pytest.approx(1.0, abs=1e-9)
    bad = score_trajectory(Trajectory(gt.timestamps.copy(), est_T), gt, ev)
    assert bad["scale_drift"] == pytest.approx(1 / 3.5, rel=1e-6)  # s_start / s_end
    with pytest.raises(ValueError):
        make_length_segment_gt(gt, 0.7)
