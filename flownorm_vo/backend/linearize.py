"""Numba kernels of the window BA: 8-pattern photometric residuals and their Jacobians.

Model (DSO ``PointFrameResidual``, our parameterisation). A point p hosted in keyframe h
with level-0 host pixel (u, v) and inverse depth ρ is observed in every other window
keyframe t through the 8 pattern pixels (u_k, v_k) = (u, v) + PATTERN[k]:

    T_th   = T_cw[t] · T_cw[h]⁻¹                  (T_cw = T_cam_world = T_world_cam⁻¹)
    q_k    = R_th K⁻¹ (u_k, v_k, 1)ᵀ + t_th ρ,   p'_k = (f_x q_x/q_z + c_x, f_y q_y/q_z + c_y)
    r_k    = I_t(p'_k) − exp(A_t − A_h)·(c_k − B_h) − B_t    c_k: host intensity of pixel k
    w_k    = ½ (w_host,k + w_target,k),  w = sqrt(c / (c + |∇I|²))   (DSO's gradient weight)
    W_k    = w_k² · hw_k,  hw_k = min(1, huber/|r_k|);  E_k = w_k² hw_k r_k² (2 − hw_k)

Frame parameters are 8 per keyframe: a left increment δ = (v, ω) on ``T_cw``
(``T_cw ← exp(δ)·T_cw``) and increments of the absolute affine (A, B). A (point, target)
pair is linearised in *relative* parameters x_rel = (δ_rel (6), a, b):

    ∂r/∂δ_t = J_pose(p'),  ∂r/∂A_t = −exp(α)(c_k − B_h),  ∂r/∂B_t = −1
    ∂r/∂x_h = J_rel · M_th,  M_th = blockdiag(−Ad(T_th), −1, −exp(α))   α = A_t − A_h

(``T_th ← T_th·exp(−δ_h) = exp(−Ad(T_th) δ_h)·T_th``), so per pair only the 8×8 block
``Σ J_relᵀ W J_rel`` is accumulated and mapped to host/target blocks once per pair.

First-estimate Jacobians (``T_lin``): the geometric part of the pose and inverse-depth
Jacobians (normalised coordinates, ρ/q_z, t_th) may be evaluated at other poses than the
residual (DSO evaluates them at each frame's linearisation point); the image gradient and
r stay at the current projection. With the host map built from the same poses, every
pair's Jacobian then annihilates the gauge directions at those poses exactly.

Pair states (``PAIR_*``): a pair whose pattern leaves the image or lands behind the camera
is OOB; a pair whose energy ``Σ_k E_k`` exceeds ``max(th_h, th_t)`` (DSO frameEnergyTH) or
whose ``Σ W_k |∇I_k|²`` is below 2 is an OUTLIER: it is left out of the normal equations
and counted at the threshold energy. OOB pairs are counted at the threshold too, so a
step cannot lower the energy by pushing points out of view.

Convention:
    level-0 intrinsics ``cam = (fx, fy, cx, cy)``; images ``img3[img_index[f]]`` = (H, W, 3)
    float32 [I, dx, dy] of keyframe slot f; poses ``T_cw`` (F, 4, 4) float64 world→camera;
    ``aff`` (F, 2) float64 absolute (A, B) with I_frame ≈ exp(A)·I_first + B.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from flownorm_vo.frontend.pattern import GRADIENT_WEIGHT_C, PATTERN
from flownorm_vo.geometry.lie import se3_adjoint, se3_inverse
from flownorm_vo.kernels.image import bilinear3
from flownorm_vo.kernels.photometric import huber_energy, huber_weight, pose_jacobian

PAIR_NONE = 0  # t == h (no residual)
PAIR_OOB = 1
PAIR_OUTLIER = 2
PAIR_IN = 3

NPAT = 8
NF = 8  # frame parameters: (v, ω, A, B)
CHUNKS = 8  # point blocks of linearize_window_parallel (fixed: results independent of threads)


@njit(cache=True, nogil=True, error_model="numpy")
def relative_poses(T_cw: np.ndarray) -> np.ndarray:
    """Per ordered pair (h, t) of window frames: ``T_th = T_cw[t]·T_cw[h]⁻¹`` (F, F, 4, 4)."""
    F = T_cw.shape[0]
    T_rel = np.zeros((F, F, 4, 4))
    for h in range(F):
        T_hc = se3_inverse(T_cw[h])
        for t in range(F):
            T_rel[h, t] = T_cw[t] @ T_hc
    return T_rel


@njit(cache=True, nogil=True, error_model="numpy")
def relative_pieces(T_cw: np.ndarray, aff: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per ordered pair (h, t): ``T_th`` (:func:`relative_poses`) and host maps ``M_th``
    (F, F, 8, 8).

    ``M_th`` maps the relative 8-vector Jacobian to the host's absolute parameters
    (see the module docstring); the diagonal pairs hold identity / zeros.
    """
    F = T_cw.shape[0]
    T_rel = relative_poses(T_cw)
    M = np.zeros((F, F, NF, NF))
    for h in range(F):
        for t in range(F):
            T = T_rel[h, t]
            if t == h:
                continue
            Ad = se3_adjoint(T)
            for i in range(6):
                for j in range(6):
                    M[h, t, i, j] = -Ad[i, j]
            M[h, t, 6, 6] = -1.0
            M[h, t, 7, 7] = -math.exp(aff[t, 0] - aff[h, 0])
    return T_rel, M


@njit(cache=True, nogil=True, error_model="numpy")
def _camera_map(T: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                RK: np.ndarray, t: np.ndarray) -> None:
    """``RK = R·K⁻¹`` (3, 3) and ``t`` (3,) of the relative pose ``T``, written in place."""
    for i in range(3):
        RK[i, 0] = T[i, 0] / fx
        RK[i, 1] = T[i, 1] / fy
        RK[i, 2] = T[i, 2] - T[i, 0] * cx / fx - T[i, 1] * cy / fy
        t[i] = T[i, 3]


@njit(cache=True, nogil=True, error_model="numpy")
def _project_pattern(u: float, v: float, rho: float, RK: np.ndarray, t: np.ndarray,
                     cam: np.ndarray, wid: int, hgt: int, pk: np.ndarray) -> bool:
    """Project the 8 pattern pixels around host pixel (u, v) at inverse depth ρ; fills
    ``pk[k] = (u', v', x_n, y_n, 1/q_z)``. False when one is behind the camera or within
    3 px of the border (the pair is then OOB)."""
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    for k in range(NPAT):
        uk = u + PATTERN[k, 0]
        vk = v + PATTERN[k, 1]
        qx = RK[0, 0] * uk + RK[0, 1] * vk + RK[0, 2] + t[0] * rho
        qy = RK[1, 0] * uk + RK[1, 1] * vk + RK[1, 2] + t[1] * rho
        qz = RK[2, 0] * uk + RK[2, 1] * vk + RK[2, 2] + t[2] * rho
        if not (qz > 0.0):
            return False
        iz = 1.0 / qz
        xn = qx * iz
        yn = qy * iz
        ku = fx * xn + cx
        kv = fy * yn + cy
        if not (ku > 2.0 and kv > 2.0 and ku < wid - 3 and kv < hgt - 3):
            return False
        pk[k, 0] = ku
        pk[k, 1] = kv
        pk[k, 2] = xn
        pk[k, 3] = yn
        pk[k, 4] = iz
    return True


@njit(cache=True, nogil=True, error_model="numpy")
def _sample_pattern(img3: np.ndarray, pk: np.ndarray, sk: np.ndarray) -> bool:
    """``sk[k] = (I, ∂I/∂u, ∂I/∂v)`` of ``img3`` at the 8 projections ``pk[k, :2]``; False
    when a sample is not finite. The 8 samples are independent loads (no branch between
    them), so the CPU has their cache misses in flight together."""
    for k in range(NPAT):
        c0, gx, gy = bilinear3(img3, pk[k, 0], pk[k, 1])
        sk[k, 0] = c0
        sk[k, 1] = gx
        sk[k, 2] = gy
    for k in range(NPAT):
        if not (math.isfinite(sk[k, 0]) and math.isfinite(sk[k, 1])
                and math.isfinite(sk[k, 2])):
            return False
    return True


@njit(cache=True, nogil=True, error_model="numpy")
def _linearize_points(
    p0: int, p1: int, pu: np.ndarray, pv: np.ndarray, idepth: np.ndarray, host: np.ndarray,
    color: np.ndarray, weight: np.ndarray, img3: np.ndarray, img_index: np.ndarray,
    T_rel: np.ndarray,
    T_rl: np.ndarray, aff: np.ndarray, energy_th: np.ndarray, cam: np.ndarray, huber: float,
    with_jacobians: bool, state: np.ndarray, energy: np.ndarray, H_rel: np.ndarray,
    b_rel: np.ndarray, H_dd: np.ndarray, b_d: np.ndarray, H_fd: np.ndarray,
) -> None:
    """Points ``p0 … p1−1`` of :func:`linearize_window`: their pair states, energies and
    per-point blocks, and their sums into ``H_rel`` / ``b_rel`` (added to what is there).

    The loop runs target by target (one image in cache at a time, the points of a host in
    row order), and per pair in three phases: project the pattern, sample the target,
    then residuals and Jacobians. Sampling dominates (cache misses in the target image);
    the phases and the order change no sum: every block receives its terms in the same
    order (points ascending, targets ascending per point).
    """
    F = T_rel.shape[0]
    hgt = img3.shape[1]
    wid = img3.shape[2]
    fx, fy = cam[0], cam[1]
    RKi = np.empty((3, 3))
    tt = np.empty(3)
    RKl = np.empty((3, 3))
    tl = np.empty(3)
    pk = np.empty((NPAT, 5))
    sk = np.empty((NPAT, 3))
    rk = np.empty(NPAT)
    Wk = np.empty(NPAT)
    Jk = np.empty((NPAT, NF))
    jd = np.empty(NPAT)
    J = np.empty(NF)
    for t in range(F):
        for p in range(p0, p1):
            h = host[p]
            if t == h:
                continue
            rho = idepth[p]
            _camera_map(T_rel[h, t], fx, fy, cam[2], cam[3], RKi, tt)
            th = max(energy_th[h], energy_th[t])
            if not (rho > 0.0 and _project_pattern(pu[p], pv[p], rho, RKi, tt, cam, wid, hgt,
                                                   pk)
                    and _sample_pattern(img3[img_index[t]], pk, sk)):
                state[p, t] = PAIR_OOB
                energy[p, t] = th
                continue
            _camera_map(T_rl[h, t], fx, fy, cam[2], cam[3], RKl, tl)
            ea = math.exp(aff[t, 0] - aff[h, 0])
            bh = aff[h, 1]
            bt = aff[t, 1]
            e_pair = 0.0
            wgrad = 0.0
            for k in range(NPAT):
                c0, gx, gy = sk[k, 0], sk[k, 1], sk[k, 2]
                r = c0 - ea * (color[p, k] - bh) - bt
                g2 = gx * gx + gy * gy
                w = 0.5 * (weight[p, k] + math.sqrt(GRADIENT_WEIGHT_C / (GRADIENT_WEIGHT_C + g2)))
                hw = huber_weight(r, huber)
                e_pair += w * w * huber_energy(r, hw)
                rk[k] = r
                Wk[k] = w * w * hw
                wgrad += Wk[k] * g2
                if with_jacobians:
                    # geometry at the linearisation point (the current one if behind)
                    uk = pu[p] + PATTERN[k, 0]
                    vk = pv[p] + PATTERN[k, 1]
                    lz = RKl[2, 0] * uk + RKl[2, 1] * vk + RKl[2, 2] + tl[2] * rho
                    if lz > 0.0:
                        lx = RKl[0, 0] * uk + RKl[0, 1] * vk + RKl[0, 2] + tl[0] * rho
                        ly = RKl[1, 0] * uk + RKl[1, 1] * vk + RKl[1, 2] + tl[1] * rho
                        liz = 1.0 / lz
                        lxn = lx * liz
                        lyn = ly * liz
                        l0, l1, l2 = tl[0], tl[1], tl[2]
                    else:
                        liz, lxn, lyn = pk[k, 4], pk[k, 2], pk[k, 3]
                        l0, l1, l2 = tt[0], tt[1], tt[2]
                    j0, j1, j2, j3, j4, j5 = pose_jacobian(gx, gy, lxn, lyn, rho * liz, fx, fy)
                    Jk[k, 0] = j0
                    Jk[k, 1] = j1
                    Jk[k, 2] = j2
                    Jk[k, 3] = j3
                    Jk[k, 4] = j4
                    Jk[k, 5] = j5
                    Jk[k, 6] = -ea * (color[p, k] - bh)
                    Jk[k, 7] = -1.0
                    jd[k] = (gx * fx * (l0 - lxn * l2) + gy * fy * (l1 - lyn * l2)) * liz
            if e_pair > th or wgrad < 2.0:
                state[p, t] = PAIR_OUTLIER
                energy[p, t] = th
                continue
            state[p, t] = PAIR_IN
            energy[p, t] = e_pair
            if not with_jacobians:
                continue
            for k in range(NPAT):
                W = Wk[k]
                r = rk[k]
                for i in range(NF):
                    J[i] = Jk[k, i]
                for i in range(NF):
                    wj = W * J[i]
                    b_rel[h, t, i] += wj * r
                    H_fd[p, t, i] += wj * jd[k]
                    for j in range(i, NF):
                        H_rel[h, t, i, j] += wj * J[j]
                H_dd[p] += W * jd[k] * jd[k]
                b_d[p] += W * jd[k] * r


@njit(cache=True, nogil=True, error_model="numpy")
def linearize_window(
    pu: np.ndarray,
    pv: np.ndarray,
    idepth: np.ndarray,
    host: np.ndarray,
    color: np.ndarray,
    weight: np.ndarray,
    img3: np.ndarray,
    img_index: np.ndarray,
    T_cw: np.ndarray,
    aff: np.ndarray,
    energy_th: np.ndarray,
    cam: np.ndarray,
    huber: float,
    with_jacobians: bool,
    T_lin: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Residuals of all (point, target) pairs of the window, optionally linearised.

    pu, pv, idepth: (N,) float64 host pixels and inverse depths; host: (N,) int64 slot;
    color, weight: (N, 8) float64 host pattern intensities and gradient weights; img3:
    (C, H, W, 3) float32 images, keyframe slot f's at ``img3[img_index[f]]``; T_cw (F, 4, 4);
    aff (F, 2); energy_th (F,) per-frame thresholds.

    ``T_lin`` (F, 4, 4): the poses at which the *geometric* Jacobians are evaluated
    (first-estimate Jacobians, DSO's ``PRE_RTll_0``/``PRE_tTll_0``): the pose and inverse
    depth columns use the projection through ``T_lin[t]·T_lin[h]⁻¹`` (with the current ρ),
    the image gradient and the residual the current projection. ``T_lin = T_cw``: plain
    Gauss–Newton. The host map that turns these columns into absolute host blocks must
    then be built from ``T_lin`` too (``relative_pieces(T_lin, aff)``).

    Returns ``(state (N, F) int8, energy (N, F), H_rel (F, F, 8, 8), b_rel (F, F, 8),
    H_dd (N,), b_d (N,), H_fd (N, F, 8))``: per-pair state and counted energy; per ordered
    pair (h, t) ``Σ J_relᵀ W J_rel`` and ``Σ J_relᵀ W r``; per point ``Σ W j_ρ²``,
    ``Σ W j_ρ r``; per pair ``Σ J_relᵀ W j_ρ`` — only for IN pairs and only when
    ``with_jacobians`` (else zeros).

    The sums run over :data:`CHUNKS` blocks of points added in a fixed order, as in
    :func:`linearize_window_parallel`: both kernels give the same bits, so whether the
    BA uses threads (``mapping.ba_parallel``, the machine's load) never changes a result.
    """
    n = pu.shape[0]
    state, energy, H_dd, b_d, H_fd, H_part, b_part, T_rel, T_rl = _window_buffers(n, T_cw, T_lin)
    for c in range(CHUNKS):
        _linearize_points(c * n // CHUNKS, (c + 1) * n // CHUNKS, pu, pv, idepth, host, color,
                          weight, img3, img_index, T_rel, T_rl, aff, energy_th, cam, huber,
                          with_jacobians, state, energy, H_part[c], b_part[c], H_dd, b_d, H_fd)
    H_rel, b_rel = _sum_chunks(H_part, b_part, with_jacobians)
    return state, energy, H_rel, b_rel, H_dd, b_d, H_fd


@njit(cache=True, nogil=True, parallel=True, error_model="numpy")
def linearize_window_parallel(
    pu: np.ndarray,
    pv: np.ndarray,
    idepth: np.ndarray,
    host: np.ndarray,
    color: np.ndarray,
    weight: np.ndarray,
    img3: np.ndarray,
    img_index: np.ndarray,
    T_cw: np.ndarray,
    aff: np.ndarray,
    energy_th: np.ndarray,
    cam: np.ndarray,
    huber: float,
    with_jacobians: bool,
    T_lin: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`linearize_window` over :data:`CHUNKS` blocks of points in numba's threads.

    Each block sums into its own ``H_rel`` / ``b_rel``; the blocks are added in a fixed
    order, so the result does not depend on the number of threads and equals the serial
    kernel's bit for bit. Not re-entrant across Python threads (numba's workqueue layer):
    :func:`.window.linearize` takes it only when no other thread is in it.
    """
    n = pu.shape[0]
    state, energy, H_dd, b_d, H_fd, H_part, b_part, T_rel, T_rl = _window_buffers(n, T_cw, T_lin)
    for c in prange(CHUNKS):
        _linearize_points(c * n // CHUNKS, (c + 1) * n // CHUNKS, pu, pv, idepth, host, color,
                          weight, img3, img_index, T_rel, T_rl, aff, energy_th, cam, huber,
                          with_jacobians, state, energy, H_part[c], b_part[c], H_dd, b_d, H_fd)
    H_rel, b_rel = _sum_chunks(H_part, b_part, with_jacobians)
    return state, energy, H_rel, b_rel, H_dd, b_d, H_fd


@njit(cache=True, nogil=True)
def _window_buffers(n: int, T_cw: np.ndarray, T_lin: np.ndarray) -> tuple[
        np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
        np.ndarray, np.ndarray]:
    """What both window kernels start from: the zeroed per-pair and per-point outputs
    (:func:`_point_outputs`), the blocks' ``H`` / ``b`` sums, and the relative poses at the
    state and at the Jacobians' poses."""
    F = T_cw.shape[0]
    state, energy, H_dd, b_d, H_fd = _point_outputs(n, F)
    H_part = np.zeros((CHUNKS, F, F, NF, NF))
    b_part = np.zeros((CHUNKS, F, F, NF))
    return (state, energy, H_dd, b_d, H_fd, H_part, b_part, relative_poses(T_cw),
            relative_poses(T_lin))


@njit(cache=True, nogil=True)
def _sum_chunks(H_part: np.ndarray, b_part: np.ndarray, with_jacobians: bool
                ) -> tuple[np.ndarray, np.ndarray]:
    """The blocks' pair sums added in block order (the lower triangles filled after)."""
    H_rel = np.zeros(H_part.shape[1:])
    b_rel = np.zeros(b_part.shape[1:])
    for c in range(H_part.shape[0]):
        H_rel += H_part[c]
        b_rel += b_part[c]
    if with_jacobians:
        _symmetrize(H_rel)
    return H_rel, b_rel


@njit(cache=True, nogil=True)
def _point_outputs(n: int, F: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Zeroed per-pair and per-point outputs of the kernels: state, energy, H_dd, b_d, H_fd."""
    return (np.zeros((n, F), np.int8), np.zeros((n, F)), np.zeros(n), np.zeros(n),
            np.zeros((n, F, NF)))


@njit(cache=True, nogil=True)
def _symmetrize(H_rel: np.ndarray) -> None:
    """Fill the lower triangle of every 8×8 pair block from its upper one."""
    F = H_rel.shape[0]
    for h in range(F):
        for t in range(F):
            for i in range(NF):
                for j in range(i):
                    H_rel[h, t, i, j] = H_rel[h, t, j, i]
