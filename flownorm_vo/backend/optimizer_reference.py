"""Numpy twins of the window optimiser's system and step (tests only; slow, dense).

* :func:`dense_system` — the full Jacobian in *absolute* parameters (host blocks built with
  the adjoint directly, not through the per-pair map) and ``JᵀWJ``, ``JᵀWr``;
* :func:`dense_step` — the damped, gauge-fixed step solved on the full (frames + points)
  system without any Schur complement (what :mod:`.schur` and :mod:`.optimizer` solve).
"""

from __future__ import annotations

import numpy as np

from flownorm_vo.backend.linearize import NF, PAIR_IN
from flownorm_vo.backend.linearize_reference import _pose_jac, pair_states, pattern_residuals
from flownorm_vo.backend.window import WindowProblem
from flownorm_vo.geometry.lie import se3_adjoint


def dense_system(
    prob: WindowProblem, huber: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Full ``(H (D, D), b (D,), J (R, D), W (R,), r (R,))`` with D = 8F + N over IN pairs.

    Columns: frame slot f at 8f..8f+7 = (v, ω, A, B), then one idepth per point. Host
    columns use ``∂r/∂δ_h = −J_pose·Ad(T_th)``, ``∂r/∂A_h = exp(α)(c − B_h)``,
    ``∂r/∂B_h = exp(α)`` directly.
    """
    P = pattern_residuals(prob, prob.T_cw, prob.aff, prob.idepth, huber)
    state, _ = pair_states(prob, P)
    n, F = state.shape
    fx, fy = prob.cam[:2]
    D = NF * F + n
    rows, Ws, rs = [], [], []
    for p, t in zip(*np.nonzero(state == PAIR_IN), strict=True):
        h = prob.host[p]
        T_th = prob.T_cw[t] @ np.linalg.inv(prob.T_cw[h])
        Ad = se3_adjoint(np.ascontiguousarray(T_th))
        ea = np.exp(prob.aff[t, 0] - prob.aff[h, 0])
        for k in range(8):
            idn = prob.idepth[p] * P["iz"][p, t, k]
            Jp = _pose_jac(P["gx"][p, t, k], P["gy"][p, t, k], P["xn"][p, t, k],
                           P["yn"][p, t, k], idn, fx, fy)
            row = np.zeros(D)
            row[NF * t:NF * t + 6] = Jp
            row[NF * h:NF * h + 6] += -Jp @ Ad
            ch = prob.color[p, k] - prob.aff[h, 1]
            row[NF * t + 6] = -ea * ch
            row[NF * t + 7] = -1.0
            row[NF * h + 6] = ea * ch
            row[NF * h + 7] = ea
            tt = T_th[:3, 3]
            iz = P["iz"][p, t, k]
            row[NF * F + p] = (P["gx"][p, t, k] * fx * (tt[0] - P["xn"][p, t, k] * tt[2])
                               + P["gy"][p, t, k] * fy * (tt[1] - P["yn"][p, t, k] * tt[2])) * iz
            rows.append(row)
            Ws.append(P["W"][p, t, k])
            rs.append(P["r"][p, t, k])
    J = np.array(rows).reshape(-1, D)
    W = np.array(Ws)
    r = np.array(rs)
    H = J.T @ (W[:, None] * J)
    b = J.T @ (W * r)
    return H, b, J, W, r


def dense_step(
    prob: WindowProblem, H: np.ndarray, b: np.ndarray, lam: float,
    affine_prior: tuple[float, float], scale_null: np.ndarray, scale_weight: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The optimizer's step solved on the full system (no Schur): ``(x_F, x_d)``.

    Same modifications as ``optimizer.solve_step``: affine priors, ``diag·(1+λ)`` damping,
    the scale-gauge prior ``w·n nᵀ`` on the frame block, the anchor's 8 parameters fixed.
    """
    F = prob.n_frames
    nf = NF * F
    A = H.copy()
    g = b.copy()
    da = prob.aff - prob.aff_prior
    for f in range(F):
        A[NF * f + 6, NF * f + 6] += affine_prior[0]
        A[NF * f + 7, NF * f + 7] += affine_prior[1]
        g[NF * f + 6] += affine_prior[0] * da[f, 0]
        g[NF * f + 7] += affine_prior[1] * da[f, 1]
    A[np.diag_indices_from(A)] *= 1.0 + lam
    A[:nf, :nf] += scale_weight * np.outer(scale_null, scale_null)
    fixed = np.arange(NF * prob.anchor, NF * prob.anchor + NF)
    A[fixed, :] = 0.0
    A[:, fixed] = 0.0
    A[fixed, fixed] = 1.0
    g[fixed] = 0.0
    x = np.linalg.solve(A, -g)
    return x[:nf], x[nf:]
