"""Monocular initializers: kernels against numpy twins and finite differences, the flow-seeded
initializer on rendered pairs (ground-truth and DIS flow), pure rotation reported, the coarse
initializer on a short slow sequence, and retry after failure."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from flownorm_vo.errors import ConfigError
from flownorm_vo.flow.base import FlowField
from flownorm_vo.frontend.init_coarse import (
    PATTERN_F,
    back_substitute,
    host_colors,
    linearize_points,
    schur_reduce,
    smooth_idepth,
)
from flownorm_vo.frontend.init_flow import cheirality_pose, triangulate
from flownorm_vo.frontend.initializer import (
    REASON_PARALLAX,
    Initializer,
    InitializerConfig,
)
from flownorm_vo.frontend.pyramid import Pyramid
from flownorm_vo.geometry.lie import se3_exp
from flownorm_vo.synth.motion import euler_to_rot
from flownorm_vo.synth.scene import Scene, render_view
from flownorm_vo.synth.sequence import camera_matrix
from flownorm_vo.synth.textures import texture_library

W, H = 320, 240


def rot_err_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    return float(np.rad2deg(np.arccos(np.clip((np.trace(R_a.T @ R_b) - 1) / 2, -1, 1))))


def dir_err_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = a @ b / np.linalg.norm(a) / np.linalg.norm(b)
    return float(np.rad2deg(np.arccos(np.clip(c, -1, 1))))


# ---------------------------------------------------------------------------------------------
# numpy twins


def linearize_ref(uv, color, idepth, active, img3, cam, T, affine, huber, outlier_energy, e_prev):
    """Numpy twin of ``linearize_points`` (vectorised over points and pattern pixels)."""
    fx, fy, cx, cy = cam
    npat = color.shape[1]
    R, t = T[:3, :3], T[:3, 3]
    u = uv[:, 0:1] + PATTERN_F[None, :, 0]
    v = uv[:, 1:2] + PATTERN_F[None, :, 1]
    ray = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)
    q = ray @ R.T + t * idepth[:, None, None]
    qz = q[..., 2]
    xn, yn = q[..., 0] / qz, q[..., 1] / qz
    ku, kv = fx * xn + cx, fy * yn + cy
    inside = (qz > 1e-9) & (ku > 2) & (kv > 2) & (ku < img3.shape[1] - 3) & (kv < img3.shape[0] - 3)
    kus, kvs = np.where(inside, ku, 3.0), np.where(inside, kv, 3.0)
    x0, y0 = np.floor(kus).astype(int), np.floor(kvs).astype(int)
    ax, ay = kus - x0, kvs - y0
    s = ((1 - ax) * (1 - ay))[..., None] * img3[y0, x0] + (ax * (1 - ay))[..., None] * img3[
        y0, x0 + 1] + ((1 - ax) * ay)[..., None] * img3[y0 + 1, x0] + (ax * ay)[..., None] * img3[
        y0 + 1, x0 + 1]
    c0, gx, gy = s[..., 0], s[..., 1], s[..., 2]
    ref = math.exp(affine[0]) * color
    r = c0 - ref - affine[1]
    hw = np.where(np.abs(r) <= huber, 1.0, huber / np.maximum(np.abs(r), 1e-300))
    e = (hw * r * r * (2 - hw)).sum(1)
    idn = idepth[:, None] / qz
    J = np.stack([
        idn * gx * fx, idn * gy * fy, -idn * (xn * gx * fx + yn * gy * fy),
        -(xn * yn * gx * fx + (1 + yn**2) * gy * fy), (1 + xn**2) * gx * fx + xn * yn * gy * fy,
        xn * gy * fy - yn * gx * fx, -ref, -np.ones_like(ref)], -1)
    jd = (gx * fx * (t[0] - xn * t[2]) + gy * fy * (t[1] - yn * t[2])) / qz
    ok = active & inside.all(1) & (e <= outlier_energy)
    m = ok[:, None]
    Hm = np.einsum("npi,np,npj->ij", J * m[..., None], hw, J)
    g = np.einsum("npi,np->i", J * m[..., None], hw * r)
    jb = np.where(m, np.einsum("npi,np->ni", J, hw * jd), 0.0)
    bd = np.where(ok, (hw * r * jd).sum(1), 0.0)
    hdd = np.where(ok, (hw * jd * jd).sum(1), 0.0)
    energy = np.where(ok, e, np.where(active, e_prev, 0.0)).sum()
    return energy, int(ok.sum()) * npat, Hm, g, jb, bd, hdd, ok


def schur_ref(jb, bd, hdd, ok, idepth, target, w):
    """Numpy twin of ``schur_reduce``."""
    bi = np.where(ok, bd + w * (idepth - target), 0.0)
    ih = np.where(ok, 1.0 / (1.0 + hdd + w), 0.0)
    return np.einsum("ni,n,nj->ij", jb, ih, jb), jb.T @ (bi * ih), bi, ih


# ---------------------------------------------------------------------------------------------
# fixtures


def _textured_image(seed: int, h: int = 60, w: int = 80) -> np.ndarray:
    rng = np.random.default_rng(seed)
    from scipy import ndimage

    img = ndimage.gaussian_filter(rng.uniform(0, 255, (h, w)), 1.5)
    return np.ascontiguousarray((img - img.min()) / np.ptp(img) * 200 + 20, dtype=np.float32)


def _random_problem(seed: int = 0):
    rng = np.random.default_rng(seed)
    host = Pyramid(_textured_image(seed), np.eye(3), n_levels=1)
    target = Pyramid(_textured_image(seed + 1), np.eye(3), n_levels=1)
    cam = np.array([70.0, 70.0, 39.5, 29.5])
    n = 60
    uv = np.column_stack([rng.integers(10, 70, n), rng.integers(10, 50, n)]).astype(np.float64)
    color = host_colors(host.img3[0], uv)
    idepth = rng.uniform(0.5, 1.5, n)
    T = se3_exp(np.array([0.03, -0.02, 0.01, 0.01, -0.02, 0.015]))
    return uv, color, idepth, target.img3[0], cam, T


def test_linearize_matches_numpy_twin() -> None:
    uv, color, idepth, img3, cam, T = _random_problem(0)
    n = uv.shape[0]
    active = np.ones(n, dtype=bool)
    active[::7] = False
    e_prev = np.full(n, 5.0)
    aff = np.array([0.05, -3.0])
    th = 12000.0  # rejects some points by energy, keeps most
    got = linearize_points(uv, color, idepth, active, PATTERN_F, img3, cam, T, aff, 9.0, th,
                           e_prev)
    ref = linearize_ref(uv, color, idepth, active, img3, cam, T, aff, 9.0, th, e_prev)
    energy, n_res, Hm, g, jb, bd, hdd, _, ok, _ = got
    assert 20 < ok.sum() < active.sum()
    np.testing.assert_array_equal(ok, ref[7])
    assert n_res == ref[1]
    np.testing.assert_allclose(energy, ref[0], rtol=1e-9)
    for a, b in zip((Hm, g, jb, bd, hdd), ref[2:7]):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-8 * np.abs(b).max())


def test_jacobians_match_central_differences() -> None:
    """Gauss–Newton blocks equal Jᵀr built from finite-difference Jacobians of the residuals.

    The target is a smooth sinusoid, so the stored central-difference gradients (which the
    analytic Jacobian uses, as DSO) agree with the derivative of the bilinear intensity.
    """
    uv, color, idepth, _, cam, T = _random_problem(3)
    yy, xx = np.mgrid[0:60, 0:80].astype(np.float64)
    smooth = 120 + 60 * np.sin(0.09 * xx + 0.3) * np.cos(0.07 * yy - 0.2) + 0.3 * xx
    img3 = Pyramid(smooth.astype(np.float32), np.eye(3), n_levels=1).img3[0]
    uv, color, idepth = uv[:1], color[:1], idepth[:1]
    aff = np.array([0.02, 1.0])
    big = 1e9  # no Huber down-weighting: weights are 1
    e_prev = np.zeros(1)
    active = np.ones(1, dtype=bool)

    def residuals(Tx, affx, rho):
        # r of each pattern pixel via the energy of single-pixel "patterns"
        out = []
        for k in range(PATTERN_F.shape[0]):
            pat = np.ascontiguousarray(PATTERN_F[k : k + 1])
            uvk = uv
            res = linearize_points(uvk, np.ascontiguousarray(color[:, k : k + 1]), rho, active,
                                   pat, img3, cam, Tx, affx, big, 1e30, e_prev)
            out.append(res[3][7] * -1.0)  # g_b = Σ J_b·r with J_b = −1  →  r = −g_b
        return np.array(out)

    res = linearize_points(uv, color, idepth, active, PATTERN_F, img3, cam, T, aff, big, 1e30,
                           e_prev)
    g, jb, bd = res[3], res[4][0], res[5][0]
    r0 = residuals(T, aff, idepth)
    eps = 1e-6
    J = np.zeros((8, 8))
    for p in range(6):
        d = np.zeros(6)
        d[p] = eps
        J[:, p] = (residuals(se3_exp(d) @ T, aff, idepth)
                   - residuals(se3_exp(-d) @ T, aff, idepth)) / (2 * eps)
    for p in range(2):
        d = np.zeros(2)
        d[p] = eps
        J[:, 6 + p] = (residuals(T, aff + d, idepth) - residuals(T, aff - d, idepth)) / (2 * eps)
    jd = (residuals(T, aff, idepth + eps) - residuals(T, aff, idepth - eps)) / (2 * eps)
    # tolerance: central differences vs the interpolated-gradient Jacobian (≈1 % here)
    np.testing.assert_allclose(g, J.T @ r0, rtol=2e-2, atol=2e-2 * np.abs(J.T @ r0).max())
    np.testing.assert_allclose(jb, J.T @ jd, rtol=2e-2, atol=2e-2 * np.abs(J.T @ jd).max())
    np.testing.assert_allclose(bd, jd @ r0, rtol=2e-2, atol=2e-2 * abs(jd @ r0))


def test_schur_back_substitution_solves_the_full_system() -> None:
    """Eliminating each ρ, solving 8×8 and back-substituting = solving the (8+N) system."""
    rng = np.random.default_rng(1)
    n = 25
    Jx = rng.standard_normal((n, 4, 8))
    Jd = rng.standard_normal((n, 4))
    r = rng.standard_normal((n, 4))
    H = np.einsum("nki,nkj->ij", Jx, Jx) + 5 * np.eye(8)
    g = np.einsum("nki,nk->i", Jx, r)
    jb = np.einsum("nki,nk->ni", Jx, Jd)
    bd = np.einsum("nk,nk->n", r, Jd)
    hdd = np.einsum("nk,nk->n", Jd, Jd)
    ok = np.ones(n, dtype=bool)
    ok[3] = False
    rho = rng.uniform(0.5, 2, n)
    target = np.ones(n)
    w = 2.0
    Hsc, bsc, b_tot, inv_h = schur_reduce(jb, bd, hdd, ok, rho, target, w)
    ref = schur_ref(jb * ok[:, None], bd, hdd, ok, rho, target, w)
    for a, b in zip((Hsc, bsc, b_tot, inv_h), ref):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
    inc = np.linalg.solve(H - Hsc, -(g - bsc))
    new = back_substitute(jb, b_tot, inv_h, ok, inc, 0.0, rho, np.full(n, 1e10), 1.0, -1e9, 1e9)
    # full system over (x, ρ_ok): [[H, jbᵀ], [jb, diag(1 + hdd + w)]]
    idx = np.flatnonzero(ok)
    m = idx.size
    A = np.zeros((8 + m, 8 + m))
    A[:8, :8] = H
    A[:8, 8:] = jb[idx].T
    A[8:, :8] = jb[idx]
    A[8:, 8:] = np.diag(1.0 + hdd[idx] + w)
    b = np.concatenate([g, bd[idx] + w * (rho[idx] - 1.0)])
    full = np.linalg.solve(A, -b)
    np.testing.assert_allclose(inc, full[:8], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(new[idx] - rho[idx], full[8:], rtol=1e-8, atol=1e-10)
    assert new[3] == rho[3]


def test_smooth_idepth_matches_twin() -> None:
    rng = np.random.default_rng(2)
    rho = rng.uniform(0.5, 2.0, 30)
    ok = rng.random(30) > 0.2
    nb = rng.integers(0, 30, (30, 5)).astype(np.int64)
    got = smooth_idepth(rho, ok, nb, 0.8)
    ref = rho.copy()
    for i in range(30):
        vals = [rho[k] for k in nb[i] if ok[k]]
        if ok[i] and vals:
            ref[i] = 0.2 * rho[i] + 0.8 * np.median(vals)
    np.testing.assert_allclose(got, ref)


def test_triangulate_recovers_depth() -> None:
    rng = np.random.default_rng(4)
    K = camera_matrix(W, H, 0.75)
    X = rng.uniform([-1, -1, 2], [1, 1, 5], (50, 3))
    R = euler_to_rot(np.array([0.05]), np.array([-0.02]), np.array([0.01]))[0]
    t = np.array([0.3, -0.05, 0.1])
    X2 = X @ R.T + t
    p1 = (X / X[:, 2:]) @ K.T
    p2 = (X2 / X2[:, 2:]) @ K.T
    z1, z2 = triangulate(p1[:, :2], p2[:, :2], K, R, t)
    np.testing.assert_allclose(z1, X[:, 2], rtol=1e-9)
    np.testing.assert_allclose(z2, X2[:, 2], rtol=1e-9)



@pytest.mark.parametrize("seed", range(8))
def test_cheirality_pose_picks_what_recover_pose_picks(seed: int) -> None:
    """Same (R, t) as cv2.recoverPose, bit for bit, on noisy matches of a random motion
    with an outlier mask; the true motion from the true essential matrix."""
    rng = np.random.default_rng(seed)
    K = np.array([[480.0, 0, 320], [0, 480.0, 240], [0, 0, 1]])
    R = euler_to_rot(*rng.uniform(-0.1, 0.1, (3, 1)))[0]
    t = rng.normal(size=3)
    t /= np.linalg.norm(t)
    X = np.column_stack([rng.uniform(-2, 2, 800), rng.uniform(-1.5, 1.5, 800),
                         rng.uniform(2, 8, 800)])
    x2 = X @ R.T + t
    p1 = X[:, :2] / X[:, 2:] * 480.0 + [320, 240] + rng.normal(0, 0.3, (800, 2))
    p2 = x2[:, :2] / x2[:, 2:] * 480.0 + [320, 240] + rng.normal(0, 0.3, (800, 2))
    E, mask = cv2.findEssentialMat(p1, p2, K, method=cv2.RANSAC, threshold=1.0)
    E = E[:3]
    mask[rng.random(800) < 0.2] = 0
    _, R_cv, t_cv, _ = cv2.recoverPose(E, p1, p2, K, mask=mask.copy())
    R_ours, t_ours = cheirality_pose(E, p1, p2, K, mask)
    assert np.array_equal(R_ours, R_cv) and np.array_equal(t_ours, t_cv.reshape(3))
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    R_true, t_true = cheirality_pose(tx @ R, p1, p2, K, np.ones(800, np.uint8))
    assert np.allclose(R_true, R, atol=1e-9) and np.allclose(t_true, t, atol=1e-9)

def test_config_validation() -> None:
    with pytest.raises(ConfigError):
        InitializerConfig(method="orb").validate()
    with pytest.raises(ConfigError):
        InitializerConfig(min_parallax_deg=0.0).validate()


# ---------------------------------------------------------------------------------------------
# rendered scenes: a textured floor-to-wall "box corner" with two boxes, so depth varies


def make_corner_scene() -> Scene:
    """A wall, a floor and two boxes in front of the camera (depths 2–5 m)."""
    lib = texture_library()
    ids = lib.photo_ids if lib.photo_ids.size else lib.procedural_ids
    sc = Scene(lib)
    sc.add_quad([-3, -2, 5], [6, 0, 0], [0, 4, 0], int(ids[0]), 0.004, label="wall")
    sc.add_quad([-3, 1, 1], [6, 0, 0], [0, 0, 4], int(ids[1 % ids.size]), 0.004, label="floor")
    sc.add_box([-0.8, 0.5, 3.2], [0.8, 1.0, 0.8], 0.4, [int(ids[2 % ids.size])] * 2, 0.003,
               [190, 160, 130], [20], "box0")
    sc.add_box([0.9, 0.3, 3.8], [0.7, 1.4, 0.7], -0.3, [int(ids[3 % ids.size])] * 2, 0.003,
               [200, 170, 140], [25], "box1")
    return sc


@pytest.fixture(scope="module")
def corner_scene() -> Scene:
    return make_corner_scene()


def _pose(tx: float, ty: float, tz: float, yaw: float, pitch: float, roll: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = euler_to_rot(np.array([yaw]), np.array([pitch]), np.array([roll]))[0]
    T[:3, 3] = [tx, ty, tz]
    return T


def _render(scene: Scene, T_world_cam: np.ndarray):
    K = camera_matrix(W, H, 0.75)
    return render_view(scene, T_world_cam, K, W, H)


def _gt_flow(depth_a, T_b_a) -> FlowField:
    from flownorm_vo.flow.oracle import flow_from_depth

    K = camera_matrix(W, H, 0.75)
    flow, valid = flow_from_depth(depth_a, K, T_b_a)
    return FlowField(flow, 0.05, "oracle", valid)


def _check_flow_result(res, T_b_a, depth_a, tag: str) -> dict:
    assert res is not None and res.success, f"{tag}: {res}"
    T = res.T_second_first
    rot = rot_err_deg(T[:3, :3], T_b_a[:3, :3])
    tdir = dir_err_deg(T[:3, 3], T_b_a[:3, 3])
    u = res.points[:, 0].astype(int)
    v = res.points[:, 1].astype(int)
    gt = 1.0 / depth_a[v, u]
    fin = np.isfinite(gt)
    assert fin.mean() > 0.95  # points sit on rendered surfaces
    corr = float(np.corrcoef(gt[fin], res.points[fin, 2])[0, 1])
    assert abs(np.mean(res.points[:, 2]) - 1.0) < 1e-9
    print(f"{tag}: rot {rot:.3f} deg, t-dir {tdir:.2f} deg, idepth corr {corr:.4f}, "
          f"rmse {res.rmse:.2f}, {len(res.points)} pts, parallax {res.parallax_deg:.2f} deg")
    return dict(rot=rot, tdir=tdir, corr=corr)


@pytest.mark.parametrize("flow_kind", ["oracle", "dis"])
def test_flow_initializer_recovers_pose_and_depth(corner_scene: Scene, flow_kind: str) -> None:
    T_wa = _pose(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    T_wb = _pose(0.25, -0.05, 0.1, np.deg2rad(-3.0), np.deg2rad(1.5), np.deg2rad(1.0))
    img_a, dep_a = _render(corner_scene, T_wa)
    img_b, _ = _render(corner_scene, T_wb)
    T_b_a = np.linalg.inv(T_wb) @ T_wa
    K = camera_matrix(W, H, 0.75)
    ini = Initializer(InitializerConfig(method="flow"), K, W, H)
    ini.set_first(img_a)
    flow = _gt_flow(dep_a, T_b_a) if flow_kind == "oracle" else None  # None: DIS inside
    res = ini.add_frame(img_b, flow=flow)
    m = _check_flow_result(res, T_b_a, dep_a, flow_kind)
    assert m["rot"] < 0.5
    assert m["tdir"] < 5.0
    assert m["corr"] > 0.95


def test_flow_initializer_reports_pure_rotation(corner_scene: Scene) -> None:
    """Rotation only: never a success; None while waiting, then a parallax failure + retry."""
    K = camera_matrix(W, H, 0.75)
    cfg = InitializerConfig(method="flow", max_frames=3)
    ini = Initializer(cfg, K, W, H)
    T_wa = _pose(0, 0, 0, 0, 0, 0)
    img_a, dep_a = _render(corner_scene, T_wa)
    ini.set_first(img_a)
    results = []
    for k in range(1, 4):
        T_wb = _pose(0, 0, 0, np.deg2rad(-2.0 * k), np.deg2rad(0.7 * k), 0.0)
        img_b, _ = _render(corner_scene, T_wb)
        results.append(ini.add_frame(img_b, flow=_gt_flow(dep_a, np.linalg.inv(T_wb) @ T_wa)))
    assert results[0] is None and results[1] is None
    assert results[2] is not None and not results[2].success
    assert results[2].reason == REASON_PARALLAX
    assert results[2].parallax_deg < 0.1 or math.isnan(results[2].parallax_deg)
    assert len(ini.failures) == 1 and ini.first_index == 3  # re-seeded on the failing frame


def test_coarse_initializer_small_motion_sequence(corner_scene: Scene) -> None:
    """DSO's coarse initializer on 8 frames of slow sideways motion (1 cm, 0.1° per frame)."""
    K = camera_matrix(W, H, 0.75)
    cfg = InitializerConfig(method="coarse", frames_after_snap=3)
    ini = Initializer(cfg, K, W, H)
    T_w0 = _pose(0, 0, 0, 0, 0, 0)
    img0, dep0 = _render(corner_scene, T_w0)
    ini.set_first(img0)
    res = None
    for k in range(1, 13):
        T_wk = _pose(0.012 * k, -0.003 * k, 0.004 * k, np.deg2rad(-0.12 * k), 0.0, 0.0)
        img, _ = _render(corner_scene, T_wk)
        res = ini.add_frame(img)
        if res is not None:
            break
    assert res is not None and res.success, res
    T_k0 = np.linalg.inv(T_wk) @ T_w0
    m = _check_flow_result(res, T_k0, dep0, f"coarse after {k} frames")
    assert 4 <= k <= 12
    assert m["rot"] < 0.5
    assert m["tdir"] < 15.0
    assert m["corr"] > 0.5
