"""Normal equations of the window: frame-frame blocks and the point Schur complement.

The full Gauss–Newton system over frames (8 parameters each, see :mod:`.linearize`) and
points (one inverse depth each) is

    [H_FF  H_Fd] [x_F]     [b_F]
    [H_dF  H_dd] [x_d] = − [b_d],     H_dd diagonal (each point's idepth a 1×1 block)

Eliminating the points gives the reduced frame system
``(H_FF − H_Fd H_dd⁻¹ H_dF) x_F = −(b_F − H_Fd H_dd⁻¹ b_d)`` and the back-substitution
``x_d = −H_dd⁻¹ (b_d + H_dF x_F)``. Point p's column of ``H_Fd`` is non-zero only in its
host and its IN targets: target block ``H_fd[p, t]`` and host block ``Σ_t M_thᵀ H_fd[p, t]``.

Convention: frame slot f owns rows ``8f .. 8f+7`` = (v, ω, A, B) of the 8F system.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from flownorm_vo.backend.linearize import NF, PAIR_IN


@njit(cache=True, nogil=True, error_model="numpy")
def accumulate_frames(
    H_rel: np.ndarray, b_rel: np.ndarray, M: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Absolute ``H_FF`` (8F, 8F) and ``b_F`` (8F,) from the per-pair relative blocks.

    H_rel (F, F, 8, 8), b_rel (F, F, 8) indexed [host, target]; M (F, F, 8, 8) host maps.
    """
    F = H_rel.shape[0]
    H = np.zeros((NF * F, NF * F))
    b = np.zeros(NF * F)
    for h in range(F):
        for t in range(F):
            if h == t:
                continue
            Hr = H_rel[h, t]
            Mh = M[h, t]
            HM = Hr @ Mh  # (8, 8): target-host block
            MtHM = Mh.T @ HM
            br = b_rel[h, t]
            oh = NF * h
            ot = NF * t
            for i in range(NF):
                b[ot + i] += br[i]
                acc = 0.0
                for k in range(NF):
                    acc += Mh[k, i] * br[k]
                b[oh + i] += acc
                for j in range(NF):
                    H[ot + i, ot + j] += Hr[i, j]
                    H[oh + i, oh + j] += MtHM[i, j]
                    H[ot + i, oh + j] += HM[i, j]
                    H[oh + j, ot + i] += HM[i, j]
    return H, b


@njit(cache=True, nogil=True, error_model="numpy")
def point_columns(
    p: int, host: np.ndarray, state: np.ndarray, H_fd: np.ndarray, M: np.ndarray,
    col: np.ndarray,
) -> bool:
    """Fill ``col`` (F, 8) with point p's column of ``H_Fd``; False if it has no IN pair."""
    F = col.shape[0]
    h = host[p]
    col[:, :] = 0.0
    any_in = False
    for t in range(F):
        if state[p, t] != PAIR_IN:
            continue
        any_in = True
        for i in range(NF):
            g = H_fd[p, t, i]
            col[t, i] += g
        for i in range(NF):
            acc = 0.0
            for k in range(NF):
                acc += M[h, t, k, i] * H_fd[p, t, k]
            col[h, i] += acc
    return any_in


@njit(cache=True, nogil=True, error_model="numpy")
def schur_complement(
    host: np.ndarray,
    state: np.ndarray,
    H_fd: np.ndarray,
    H_dd: np.ndarray,
    b_d: np.ndarray,
    M: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """``(H_Fd H_dd⁻¹ H_dF (8F, 8F), H_Fd H_dd⁻¹ b_d (8F,))`` — to subtract from H_FF, b_F.

    H_dd (N,) must already hold any damping/prior; points with ``H_dd ≤ 0`` or no IN pair
    are skipped (they are not updated by :func:`back_substitute` either). Only the blocks
    (f, g ≥ f) are summed; the others are their mirror (S is exactly symmetric).
    """
    n = host.shape[0]
    F = state.shape[1]
    S = np.zeros((NF * F, NF * F))
    s = np.zeros(NF * F)
    col = np.zeros((F, NF))
    used = np.zeros(F, np.bool_)
    for p in range(n):
        if not (H_dd[p] > 0.0):
            continue
        if not point_columns(p, host, state, H_fd, M, col):
            continue
        inv = 1.0 / H_dd[p]
        for f in range(F):
            used[f] = state[p, f] == PAIR_IN
        used[host[p]] = True
        for f in range(F):
            if not used[f]:
                continue
            of = NF * f
            for i in range(NF):
                ci = col[f, i] * inv
                s[of + i] += ci * b_d[p]
                for g in range(f, F):
                    if not used[g]:
                        continue
                    og = NF * g
                    for j in range(NF):
                        S[of + i, og + j] += ci * col[g, j]
    for f in range(F):
        for g in range(f + 1, F):
            for i in range(NF):
                for j in range(NF):
                    S[NF * g + j, NF * f + i] = S[NF * f + i, NF * g + j]
    return S, s


@njit(cache=True, nogil=True, error_model="numpy")
def back_substitute(
    x_F: np.ndarray,
    host: np.ndarray,
    state: np.ndarray,
    H_fd: np.ndarray,
    H_dd: np.ndarray,
    b_d: np.ndarray,
    M: np.ndarray,
) -> np.ndarray:
    """Point increments ``x_d = −(b_d + H_dF x_F)/H_dd`` (N,); 0 where skipped by the Schur."""
    n = host.shape[0]
    F = state.shape[1]
    x_d = np.zeros(n)
    col = np.zeros((F, NF))
    for p in range(n):
        if not (H_dd[p] > 0.0):
            continue
        if not point_columns(p, host, state, H_fd, M, col):
            continue
        acc = b_d[p]
        for f in range(F):
            for i in range(NF):
                acc += col[f, i] * x_F[NF * f + i]
        x_d[p] = -acc / H_dd[p]
    return x_d
