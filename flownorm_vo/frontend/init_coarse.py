"""DSO's coarse initializer: first-frame points whose inverse depths are optimised jointly with
the pose and affine brightness of each following frame, under a regulariser that holds the
depths at 1 and the translation at 0 until there is enough motion to "snap".

Model per point i (host = first frame, target = the newest frame, level l):

    for each pattern pixel k (DSO's 8-pattern):  p_k = (u_i, v_i) + o_k
    q   = R·K_l⁻¹·p_k + t·ρ_i,     p' = π(q),        (R, t) = T_target_host
    r   = I_t(p') − (exp(a)·I_h(p_k) + b)            Huber-weighted (k = 9)
    ∂r/∂δ  = kernels.photometric.pose_jacobian(...)   δ = (v, ω), left increment
    ∂r/∂ρ  = (g_x f_x (t_x − x_n t_z) + g_y f_y (t_y − y_n t_z)) / q_z
    ∂r/∂a  = −exp(a)·I_h(p_k),   ∂r/∂b = −1

Regularisers (DSO ``CoarseInitializer``):
    * before snapping: α_W·Σ(ρ_i − 1)² + α_W·N·|t|²; once that exceeds α_K·N it is saturated
      (constant α_K·N, zero gradient) and the initializer "snaps";
    * after snapping: coupling Σ w_c·(ρ_i − ρ̄_i)² to the neighbour-smoothed inverse depth
      ρ̄_i = (1 − λ_r)·ρ_i + λ_r·median(neighbour ρ) (λ_r = 0.8).

Every point's ρ is a 1×1 block of the normal equations: :func:`schur_reduce` eliminates it,
the 8×8 pose+affine system is solved, :func:`back_substitute` recovers the ρ steps.
The numpy twins of the three kernels live in ``tests/test_initializer.py``.

Convention:
    poses are 4×4 float64 ``T_target_host`` (here ``T_newest_first``); ``cam = (fx, fy, cx,
    cy)`` of the level; parameter order (v, ω, a, b), translation first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from flownorm_vo.frontend.pattern import PATTERN
from flownorm_vo.geometry.lie import se3_exp
from flownorm_vo.kernels.image import bilinear3, sample_bilinear3
from flownorm_vo.kernels.photometric import (
    camera_pieces,
    huber_energy,
    huber_weight,
    pose_jacobian,
    solve_spd,
)

#: (8, 2) float64 pattern offsets (DSO ``staticPattern[8]``).
PATTERN_F = np.ascontiguousarray(PATTERN, dtype=np.float64)


# ---------------------------------------------------------------------------------------------
# kernels


@njit(cache=True, nogil=True)
def linearize_points(
    uv: np.ndarray,
    color: np.ndarray,
    idepth: np.ndarray,
    active: np.ndarray,
    pattern: np.ndarray,
    img3: np.ndarray,
    cam: np.ndarray,
    T: np.ndarray,
    affine: np.ndarray,
    huber: float,
    outlier_energy: float,
    e_prev: np.ndarray,
) -> tuple[float, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
           np.ndarray, np.ndarray]:
    """Residuals and Jacobian blocks of all points of one level at (T, affine, idepth).

    uv: (N, 2) float64 host pixels of the level; color: (N, P) float64 host intensities of the
    pattern pixels; idepth: (N,); active: (N,) bool (points to evaluate); pattern: (P, 2)
    float64 offsets; img3: target (H, W, 3) float32 ``[I, dx, dy]``; affine (2,) = (a, b).

    A point is *ok* if every pattern pixel projects into ``(2, W−3) × (2, H−3)`` in front of
    the camera and its energy is below ``outlier_energy``; a point that is active but not ok
    adds ``e_prev[i]`` (its last energy), as DSO does, so energies stay comparable.

    Returns ``(energy, n_residuals, H (8,8), g (8,), jb (N,8) = Σ w·J_x·J_ρ, bd (N,) = Σ w·r·J_ρ,
    hdd (N,) = Σ w·J_ρ², e_pt (N,), ok (N,) bool, maxstep (N,))`` where ``maxstep`` is
    1/max_k |∂p'/∂ρ| (idepth change per pixel of motion).
    """
    n = uv.shape[0]
    npat = pattern.shape[0]
    h = img3.shape[0]
    w = img3.shape[1]
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    RKi, t = camera_pieces(cam, T)
    ea = math.exp(affine[0])
    b0 = affine[1]
    H = np.zeros((8, 8))
    g = np.zeros(8)
    jb = np.zeros((n, 8))
    bd = np.zeros(n)
    hdd = np.zeros(n)
    e_pt = np.zeros(n)
    ok = np.zeros(n, dtype=np.bool_)
    maxstep = np.full(n, 1e10)
    Hp = np.zeros((8, 8))
    gp = np.zeros(8)
    J = np.empty(8)
    energy = 0.0
    n_res = 0
    for i in range(n):
        if not active[i]:
            continue
        rho = idepth[i]
        good = True
        e = 0.0
        Hp[:, :] = 0.0
        gp[:] = 0.0
        jbi = np.zeros(8)
        bdi = 0.0
        hddi = 0.0
        ms = 1e10
        for k in range(npat):
            u = uv[i, 0] + pattern[k, 0]
            v = uv[i, 1] + pattern[k, 1]
            qx = RKi[0, 0] * u + RKi[0, 1] * v + RKi[0, 2] + t[0] * rho
            qy = RKi[1, 0] * u + RKi[1, 1] * v + RKi[1, 2] + t[1] * rho
            qz = RKi[2, 0] * u + RKi[2, 1] * v + RKi[2, 2] + t[2] * rho
            if not qz > 1e-9:
                good = False
                break
            xn = qx / qz
            yn = qy / qz
            ku = fx * xn + cx
            kv = fy * yn + cy
            if not (ku > 2.0 and kv > 2.0 and ku < w - 3 and kv < h - 3):
                good = False
                break
            c0, gx, gy = bilinear3(img3, ku, kv)
            if not (math.isfinite(c0) and math.isfinite(gx) and math.isfinite(gy)):
                good = False
                break
            ref = ea * color[i, k]
            r = c0 - (ref + b0)
            hw = huber_weight(r, huber)
            e += huber_energy(r, hw)
            j0, j1, j2, j3, j4, j5 = pose_jacobian(gx, gy, xn, yn, rho / qz, fx, fy)
            J[0] = j0
            J[1] = j1
            J[2] = j2
            J[3] = j3
            J[4] = j4
            J[5] = j5
            J[6] = -ref
            J[7] = -1.0
            dxd = fx * (t[0] - xn * t[2]) / qz
            dyd = fy * (t[1] - yn * t[2]) / qz
            jd = gx * dxd + gy * dyd
            sd = math.sqrt(dxd * dxd + dyd * dyd)
            if sd > 0.0 and 1.0 / sd < ms:
                ms = 1.0 / sd
            for p in range(8):
                wj = hw * J[p]
                gp[p] += wj * r
                jbi[p] += wj * jd
                for q in range(p, 8):
                    Hp[p, q] += wj * J[q]
            bdi += hw * r * jd
            hddi += hw * jd * jd
        if not good or e > outlier_energy:
            energy += e_prev[i]
            e_pt[i] = e_prev[i]
            continue
        ok[i] = True
        energy += e
        n_res += npat
        e_pt[i] = e
        for p in range(8):
            g[p] += gp[p]
            jb[i, p] = jbi[p]
            for q in range(p, 8):
                H[p, q] += Hp[p, q]
        bd[i] = bdi
        hdd[i] = hddi
        maxstep[i] = ms
    for p in range(8):
        for q in range(p):
            H[p, q] = H[q, p]
    return energy, n_res, H, g, jb, bd, hdd, e_pt, ok, maxstep


@njit(cache=True, nogil=True)
def schur_reduce(
    jb: np.ndarray,
    bd: np.ndarray,
    hdd: np.ndarray,
    ok: np.ndarray,
    idepth: np.ndarray,
    target: np.ndarray,
    prior_weight: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Eliminate every point's inverse depth (a 1×1 block) from the normal equations.

    Each ok point gets the prior ``prior_weight·(ρ_i − target_i)²`` (α_W towards 1 before
    snapping, the coupling weight towards ρ̄_i after) and DSO's unit damping:
    ``h_i = 1 + hdd_i + prior_weight``, ``b_i = bd_i + prior_weight·(ρ_i − target_i)``.
    Returns ``(Hsc (8,8) = Σ jb jbᵀ/h_i, bsc (8,) = Σ jb·b_i/h_i, b_tot (N,), inv_h (N,))``.
    """
    n = jb.shape[0]
    Hsc = np.zeros((8, 8))
    bsc = np.zeros(8)
    b_tot = np.zeros(n)
    inv_h = np.zeros(n)
    for i in range(n):
        if not ok[i]:
            continue
        bi = bd[i] + prior_weight * (idepth[i] - target[i])
        ih = 1.0 / (1.0 + hdd[i] + prior_weight)
        b_tot[i] = bi
        inv_h[i] = ih
        for p in range(8):
            a = jb[i, p] * ih
            bsc[p] += a * bi
            for q in range(p, 8):
                Hsc[p, q] += a * jb[i, q]
    for p in range(8):
        for q in range(p):
            Hsc[p, q] = Hsc[q, p]
    return Hsc, bsc, b_tot, inv_h


@njit(cache=True, nogil=True)
def back_substitute(
    jb: np.ndarray,
    b_tot: np.ndarray,
    inv_h: np.ndarray,
    ok: np.ndarray,
    inc: np.ndarray,
    lam: float,
    idepth: np.ndarray,
    maxstep: np.ndarray,
    max_pixel_step: float,
    idepth_min: float,
    idepth_max: float,
) -> np.ndarray:
    """New inverse depths (N,) after the pose+affine step ``inc`` (8,).

    ``Δρ_i = −(b_i + jb_i·inc)·inv_h_i/(1+λ)``, clamped to ±``max_pixel_step·maxstep_i``
    (so no point moves more than that many pixels) and ρ to [idepth_min, idepth_max].
    Points that are not ok keep their ρ.
    """
    n = jb.shape[0]
    out = idepth.copy()
    for i in range(n):
        if not ok[i]:
            continue
        acc = b_tot[i]
        for p in range(8):
            acc += jb[i, p] * inc[p]
        step = -acc * inv_h[i] / (1.0 + lam)
        lim = max_pixel_step * maxstep[i]
        if step > lim:
            step = lim
        elif step < -lim:
            step = -lim
        rho = idepth[i] + step
        if rho < idepth_min:
            rho = idepth_min
        elif rho > idepth_max:
            rho = idepth_max
        out[i] = rho
    return out


@njit(cache=True, nogil=True)
def solve_reduced(
    H: np.ndarray,
    g: np.ndarray,
    Hsc: np.ndarray,
    bsc: np.ndarray,
    lam: float,
    optimize_affine: bool,
) -> np.ndarray:
    """Pose+affine step ``inc`` (8,) of the damped reduced system.

    ``(H·(1+λ on the diagonal) − Hsc/(1+λ)) inc = −(g − bsc/(1+λ))``; with
    ``optimize_affine=False`` the affine entries are held at zero. Non-finite → zero step.
    """
    A = np.empty((8, 8))
    rhs = np.empty(8)
    for p in range(8):
        rhs[p] = -(g[p] - bsc[p] / (1.0 + lam))
        for q in range(8):
            A[p, q] = H[p, q] - Hsc[p, q] / (1.0 + lam)
        A[p, p] = H[p, p] * (1.0 + lam) - Hsc[p, p] / (1.0 + lam)
    m = 8 if optimize_affine else 6
    inc = np.zeros(8)
    sub = np.ascontiguousarray(A[:m, :m])
    # solve_spd, not np.linalg.solve: the same result, and numba's linalg wrapper (LAPACK
    # glue and its error formatting) costs ~13 s of a cold compile; a singular system gives
    # non-finite entries and so the zero step below (np.linalg.solve raised instead)
    x = solve_spd(sub + 1e-12 * np.eye(m), np.ascontiguousarray(rhs[:m]))
    ok = True
    for p in range(m):
        if not math.isfinite(x[p]):
            ok = False
    if ok:
        for p in range(m):
            inc[p] = x[p]
    return inc


@njit(cache=True, nogil=True)
def smooth_idepth(
    idepth: np.ndarray, ok: np.ndarray, neighbours: np.ndarray, reg_weight: float
) -> np.ndarray:
    """DSO's ``optReg``: ρ̄_i = (1 − reg_weight)·ρ_i + reg_weight·median(ρ of ok neighbours).

    neighbours: (N, M) int64 indices of each point's nearest neighbours in the same level.
    Points with no ok neighbour (or not ok themselves) keep ρ̄_i = ρ_i.
    """
    n = idepth.shape[0]
    m = neighbours.shape[1]
    out = idepth.copy()
    buf = np.empty(m)
    for i in range(n):
        if not ok[i]:
            continue
        c = 0
        for j in range(m):
            k = neighbours[i, j]
            if k >= 0 and ok[k]:
                buf[c] = idepth[k]
                c += 1
        if c == 0:
            continue
        med = np.median(buf[:c])
        out[i] = (1.0 - reg_weight) * idepth[i] + reg_weight * med
    return out


# ---------------------------------------------------------------------------------------------
# point sets


def select_grid(grad_sq: np.ndarray, want: int, margin: int, min_grad: float) -> np.ndarray:
    """(N, 2) float64 integer pixels: the strongest-gradient pixel of each cell of a grid
    sized so that about ``want`` cells fit, kept if |∇I| > ``min_grad``.

    A simple stand-in for DSO's ``makePixelStatus`` on the coarser levels.
    """
    h, w = grad_sq.shape
    inner_h, inner_w = h - 2 * margin, w - 2 * margin
    if inner_h < 1 or inner_w < 1 or want < 1:
        return np.zeros((0, 2))
    cell = max(1, math.floor(math.sqrt(inner_h * inner_w / float(want))))
    nh, nw = inner_h // cell, inner_w // cell
    if nh < 1 or nw < 1:
        return np.zeros((0, 2))
    g = grad_sq[margin : margin + nh * cell, margin : margin + nw * cell]
    blocks = g.reshape(nh, cell, nw, cell).transpose(0, 2, 1, 3).reshape(nh, nw, cell * cell)
    arg = np.argmax(blocks, axis=2)
    best = np.take_along_axis(blocks, arg[..., None], axis=2)[..., 0]
    by, bx = np.nonzero(best > min_grad * min_grad)
    a = arg[by, bx]
    ys = margin + by * cell + a // cell
    xs = margin + bx * cell + a % cell
    return np.stack([xs, ys], axis=1).astype(np.float64)


def host_colors(img3: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, P) float64 bilinear host intensities of the pattern pixels around ``uv`` (N, 2)."""
    xs = (uv[:, 0:1] + PATTERN_F[None, :, 0]).ravel()
    ys = (uv[:, 1:2] + PATTERN_F[None, :, 1]).ravel()
    s = sample_bilinear3(img3, np.ascontiguousarray(xs), np.ascontiguousarray(ys))
    return np.ascontiguousarray(s[:, 0].reshape(uv.shape[0], PATTERN_F.shape[0]))


@dataclass
class LevelPoints:
    """Structure of arrays of the first-frame points of one pyramid level.

    uv (N, 2) level pixels; color (N, 8) host pattern intensities; idepth, idepth_reg (ρ̄),
    last_hessian (N,); ok (N,) bool; e_prev (N,) last energy; neighbours (N, M) int64 in this
    level; parent (N,) int64 index into the next coarser level (−1: none).
    """

    uv: np.ndarray
    color: np.ndarray
    idepth: np.ndarray
    idepth_reg: np.ndarray
    last_hessian: np.ndarray
    ok: np.ndarray
    e_prev: np.ndarray
    neighbours: np.ndarray
    parent: np.ndarray

    @property
    def n(self) -> int:
        """Number of points."""
        return int(self.uv.shape[0])


def make_level_points(
    img3: np.ndarray, uv: np.ndarray, n_neighbours: int, outlier_energy: float
) -> LevelPoints:
    """Points at ``uv`` (N, 2) of a level with colors, ρ = 1 and their kNN neighbours."""
    color = host_colors(img3, uv)
    keep = np.all(np.isfinite(color), axis=1)
    uv = np.ascontiguousarray(uv[keep])
    color = np.ascontiguousarray(color[keep])
    n = uv.shape[0]
    m = min(n_neighbours, max(n - 1, 0))
    if m > 0:
        from scipy.spatial import cKDTree  # here: keeps it out of every run's start-up (10 MB)

        _, idx = cKDTree(uv).query(uv, k=m + 1)
        nb = np.ascontiguousarray(idx[:, 1:], dtype=np.int64)
    else:
        nb = np.full((n, 1), -1, dtype=np.int64)
    return LevelPoints(
        uv=uv, color=color, idepth=np.ones(n), idepth_reg=np.ones(n), last_hessian=np.zeros(n),
        ok=np.ones(n, dtype=bool), e_prev=np.full(n, outlier_energy), neighbours=nb,
        parent=np.full(n, -1, dtype=np.int64),
    )


def link_parents(fine: LevelPoints, coarse: LevelPoints) -> None:
    """Set ``fine.parent`` to the nearest coarse point of each fine point (DSO's kNN parent)."""
    if coarse.n == 0 or fine.n == 0:
        return
    from scipy.spatial import cKDTree

    pos = (fine.uv + 0.5) * 0.5 - 0.5
    _, idx = cKDTree(coarse.uv).query(pos, k=1)
    fine.parent = np.ascontiguousarray(idx, dtype=np.int64)


# ---------------------------------------------------------------------------------------------
# optimiser (orchestration in Python, numerics in the kernels above)


@dataclass
class LevelOutcome:
    """Result of optimising one level: photometric energy, residual count, alpha energy."""

    energy: float
    n_res: int
    alpha_energy: float
    iterations: int


class CoarseOptimizer:
    """Joint pose + affine + per-point ρ optimisation of one level against a target image.

    Shared by the coarse initializer (with the α regulariser) and the flow-seeded
    initializer's photometric refinement (with a coupling prior to the triangulated ρ).
    """

    def __init__(
        self,
        huber: float = 9.0,
        outlier_energy: float = 8 * 12.0**2 * 20.0,
        max_pixel_step: float = 0.25,
        optimize_affine: bool = True,
        lambda_init: float = 0.1,
        eps: float = 1e-4,
    ) -> None:
        self.huber = huber
        self.outlier_energy = outlier_energy
        self.max_pixel_step = max_pixel_step
        self.optimize_affine = optimize_affine
        self.lambda_init = lambda_init
        self.eps = eps

    def _eval(self, pts: LevelPoints, idepth: np.ndarray, img3: np.ndarray, cam: np.ndarray,
              T: np.ndarray, affine: np.ndarray, active: np.ndarray):
        return linearize_points(
            pts.uv, pts.color, idepth, active, PATTERN_F, img3, cam, T, affine, self.huber,
            self.outlier_energy, pts.e_prev,
        )

    def optimize(
        self,
        pts: LevelPoints,
        img3: np.ndarray,
        cam: np.ndarray,
        T: np.ndarray,
        affine: np.ndarray,
        iterations: int,
        alpha_w: float,
        alpha_k: float,
        coupling_w: float,
        snapped: bool,
        reg_weight: float,
        smooth: bool,
    ) -> tuple[np.ndarray, np.ndarray, bool, LevelOutcome]:
        """LM over (pose, affine, ρ) on one level; updates ``pts`` in place.

        Before ``snapped``: α prior (weight ``alpha_w``, ρ → 1 and t → 0) until the α energy
        exceeds ``alpha_k·N``, which sets snapped. After: coupling ``coupling_w`` to ρ̄
        (``pts.idepth_reg``), refreshed by neighbour smoothing when ``smooth``. ``alpha_w = 0``
        skips the α stage (flow refinement). Returns ``(T, affine, snapped, outcome)``.
        """
        active = pts.ok.copy()
        if not active.any():
            return T, affine, snapped, LevelOutcome(np.inf, 0, 0.0, 0)

        def evaluate(T_, aff_, rho_):
            res = self._eval(pts, rho_, img3, cam, T_, aff_, active)
            energy, n_res, H, g, jb, bd, hdd, e_pt, ok, maxstep = res
            npts = max(int(ok.sum()), 1)
            tsq = float(T_[:3, 3] @ T_[:3, 3])
            if snapped or alpha_w <= 0.0:
                a_opt, a_energy = 0.0, 0.0
                target = pts.idepth_reg
                w_prior = coupling_w
                reg_e = coupling_w * float(np.sum((rho_[ok] - target[ok]) ** 2))
            else:
                a_energy = alpha_w * (float(np.sum((rho_[ok] - 1.0) ** 2)) + npts * tsq)
                if a_energy > alpha_k * npts:
                    a_opt, a_energy = 0.0, alpha_k * npts
                    target = pts.idepth_reg
                    w_prior = coupling_w
                else:
                    a_opt = alpha_w
                    target = np.ones_like(rho_)
                    w_prior = alpha_w
                reg_e = 0.0
            if a_opt > 0.0:
                H = H.copy()
                g = g.copy()
                H[:3, :3] += a_opt * npts * np.eye(3)
                g[:3] += a_opt * npts * T_[:3, 3]
            Hsc, bsc, b_tot, inv_h = schur_reduce(jb, bd, hdd, ok, rho_, target, w_prior)
            total = energy + a_energy + reg_e
            return dict(energy=energy, n_res=n_res, H=H, g=g, jb=jb, hdd=hdd, e_pt=e_pt, ok=ok,
                        maxstep=maxstep, Hsc=Hsc, bsc=bsc, b_tot=b_tot, inv_h=inv_h,
                        a_energy=a_energy, total=total, npts=npts)

        rho = pts.idepth.copy()
        cur = evaluate(T, affine, rho)
        lam = self.lambda_init
        fails = 0
        it = 0
        for it in range(1, iterations + 1):  # noqa: B007
            inc = solve_reduced(cur["H"], cur["g"], cur["Hsc"], cur["bsc"], lam,
                                self.optimize_affine)
            rho_new = back_substitute(
                cur["jb"], cur["b_tot"], cur["inv_h"], cur["ok"], inc, lam, rho, cur["maxstep"],
                self.max_pixel_step, 1e-3, 50.0,
            )
            T_new = se3_exp(np.ascontiguousarray(inc[:6])) @ T
            aff_new = affine + inc[6:]
            new = evaluate(T_new, aff_new, rho_new)
            if new["total"] < cur["total"]:
                if (not snapped and alpha_w > 0.0
                        and new["a_energy"] >= alpha_k * new["npts"] - 1e-9):
                    snapped = True
                T, affine, rho, cur = T_new, aff_new, rho_new, new
                pts.e_prev = np.where(cur["ok"], cur["e_pt"], pts.e_prev)
                if smooth:
                    pts.idepth_reg = self.regularised(pts, rho, cur["ok"], snapped, reg_weight)
                    cur = evaluate(T, affine, rho)
                lam = max(lam * 0.5, 1e-4)
                fails = 0
            else:
                fails += 1
                lam = min(lam * 4.0, 1e4)
            if not (np.linalg.norm(inc) > self.eps) or fails >= 2:
                break
        pts.idepth = rho
        pts.ok = cur["ok"] & pts.ok
        pts.last_hessian = np.where(cur["ok"], cur["hdd"], 0.0)
        return T, affine, snapped, LevelOutcome(cur["energy"], cur["n_res"], cur["a_energy"], it)

    @staticmethod
    def regularised(pts: LevelPoints, rho: np.ndarray, ok: np.ndarray, snapped: bool,
                    reg_weight: float) -> np.ndarray:
        """ρ̄ of DSO's ``optReg``: all ones before snapping, neighbour-smoothed after."""
        if not snapped:
            return np.ones_like(rho)
        return smooth_idepth(np.ascontiguousarray(rho), np.ascontiguousarray(ok),
                             pts.neighbours, reg_weight)


def propagate_up(fine: LevelPoints, coarse: LevelPoints, snapped: bool, reg_weight: float) -> None:
    """Coarse ρ ← Hessian-weighted mean of its ok children's ρ̄ (DSO ``propagateUp``)."""
    m = fine.ok & (fine.parent >= 0) & (fine.last_hessian > 0)
    num = np.zeros(coarse.n)
    den = np.zeros(coarse.n)
    np.add.at(num, fine.parent[m], fine.idepth_reg[m] * fine.last_hessian[m])
    np.add.at(den, fine.parent[m], fine.last_hessian[m])
    has = den > 0
    coarse.idepth = np.where(has, num / np.where(has, den, 1.0), coarse.idepth)
    coarse.ok = coarse.ok | has
    coarse.idepth_reg = CoarseOptimizer.regularised(coarse, coarse.idepth, coarse.ok, snapped,
                                                    reg_weight)


def propagate_down(coarse: LevelPoints, fine: LevelPoints, snapped: bool,
                   reg_weight: float) -> None:
    """Fine ρ ← blend with its parent's ρ̄ (DSO ``propagateDown``); bad fine points take it."""
    if fine.n == 0 or coarse.n == 0:
        return
    par = fine.parent
    has = (par >= 0)
    pi = np.where(has, par, 0)
    pgood = has & coarse.ok[pi] & (coarse.last_hessian[pi] >= 0.1)
    p_ir = coarse.idepth_reg[pi]
    p_h = coarse.last_hessian[pi]
    take = pgood & ~fine.ok
    blend = pgood & fine.ok
    new = fine.idepth.copy()
    new[take] = p_ir[take]
    wf = 2.0 * fine.last_hessian[blend]
    new[blend] = (fine.idepth_reg[blend] * wf + p_ir[blend] * p_h[blend]) / (wf + p_h[blend])
    fine.idepth = new
    fine.last_hessian = np.where(take, 0.0, fine.last_hessian)
    fine.ok = fine.ok | take
    fine.idepth_reg = CoarseOptimizer.regularised(fine, fine.idepth, fine.ok, snapped, reg_weight)
