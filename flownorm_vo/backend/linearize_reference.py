"""Numpy twins of :mod:`flownorm_vo.backend.linearize` (tests and benchmarks only; slow).

:func:`linearize_window` has the same outputs as ``linearize.linearize_window``, vectorised
over (point, target, pattern pixel); :func:`pattern_residuals` and :func:`pair_states` are
its steps (also used by :mod:`.optimizer_reference`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flownorm_vo.backend.linearize import NF, PAIR_IN, PAIR_NONE, PAIR_OOB, PAIR_OUTLIER
from flownorm_vo.backend.window import WindowProblem
from flownorm_vo.frontend.pattern import GRADIENT_WEIGHT_C, PATTERN
from flownorm_vo.kernels.image_reference import sample_bilinear3


def pattern_residuals(
    prob: WindowProblem, T_cw: np.ndarray, aff: np.ndarray, idepth: np.ndarray, huber: float
) -> dict[str, np.ndarray]:
    """Per (point, target, pattern pixel) residual pieces as (N, F, 8) arrays (dict)."""
    n, F = prob.n_points, T_cw.shape[0]
    fx, fy, cx, cy = prob.cam
    hgt, wid = prob.img3.shape[1:3]
    out = {k: np.zeros((n, F, 8)) for k in
           ("r", "W", "E", "gx", "gy", "xn", "yn", "iz", "ok", "ea", "wgrad")}
    out["ok"] = np.zeros((n, F, 8), bool)
    uk = prob.u[:, None] + PATTERN[None, :, 0]
    vk = prob.v[:, None] + PATTERN[None, :, 1]
    rays = np.stack([(uk - cx) / fx, (vk - cy) / fy, np.ones_like(uk)], -1)  # (N, 8, 3)
    for t in range(F):
        T_th = T_cw[t][None] @ np.linalg.inv(T_cw[prob.host])  # (N, 4, 4)
        q = np.einsum("nij,nkj->nki", T_th[:, :3, :3], rays) + T_th[:, None, :3, 3] * \
            idepth[:, None, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            iz = 1.0 / q[..., 2]
            xn, yn = q[..., 0] * iz, q[..., 1] * iz
        ku, kv = fx * xn + cx, fy * yn + cy
        ok = (q[..., 2] > 0) & (idepth[:, None] > 0) & (ku > 2) & (kv > 2) & \
            (ku < wid - 3) & (kv < hgt - 3)
        s = np.full((*ku.shape, 3), np.nan)
        s[ok] = sample_bilinear3(prob.img3[prob.image_indices()[t]], ku[ok], kv[ok])
        ok &= np.isfinite(s).all(-1)
        ea = np.exp(aff[t, 0] - aff[prob.host, 0])[:, None]
        r = s[..., 0] - ea * (prob.color - aff[prob.host, 1][:, None]) - aff[t, 1]
        g2 = s[..., 1] ** 2 + s[..., 2] ** 2
        w = 0.5 * (prob.weight + np.sqrt(GRADIENT_WEIGHT_C / (GRADIENT_WEIGHT_C + g2)))
        with np.errstate(divide="ignore", invalid="ignore"):
            hw = np.where(np.abs(r) <= huber, 1.0, huber / np.abs(r))
        for key, val in (("r", r), ("W", w * w * hw), ("E", w * w * hw * r * r * (2 - hw)),
                         ("gx", s[..., 1]), ("gy", s[..., 2]), ("xn", xn), ("yn", yn),
                         ("iz", iz), ("ok", ok), ("ea", np.broadcast_to(ea, r.shape)),
                         ("wgrad", w * w * hw * g2)):
            out[key][:, t] = val
    return out


def _pose_jac(gx: Any, gy: Any, xn: Any, yn: Any, idn: Any, fx: float, fy: float) -> np.ndarray:
    dxf, dyf = gx * fx, gy * fy
    return np.stack([idn * dxf, idn * dyf, -idn * (xn * dxf + yn * dyf),
                     -(xn * yn * dxf + (1 + yn * yn) * dyf), (1 + xn * xn) * dxf + xn * yn * dyf,
                     xn * dyf - yn * dxf], -1)


def pair_states(
    prob: WindowProblem, pieces: dict[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """(state (N, F) int8, energy (N, F)) from the pattern pieces (rules of the kernel)."""
    n, F = pieces["r"].shape[:2]
    th = np.maximum(prob.energy_th[prob.host][:, None], prob.energy_th[None, :])
    all_ok = pieces["ok"].all(-1)
    e = np.where(pieces["ok"], pieces["E"], 0.0).sum(-1)
    wg = np.where(pieces["ok"], pieces["wgrad"], 0.0).sum(-1)
    state = np.full((n, F), PAIR_IN, np.int8)
    state[(e > th) | (wg < 2.0)] = PAIR_OUTLIER
    state[~all_ok] = PAIR_OOB
    state[np.arange(n), prob.host] = PAIR_NONE
    energy = np.where(state == PAIR_IN, e, th)
    energy[state == PAIR_NONE] = 0.0
    return state, energy


def linearize_window(
    prob: WindowProblem, huber: float, T_cw: np.ndarray | None = None,
    aff: np.ndarray | None = None, idepth: np.ndarray | None = None,
    T_lin: np.ndarray | None = None,
) -> tuple[np.ndarray, ...]:
    """Numpy twin of ``linearize_window`` (with Jacobians): the same 7 outputs.

    ``T_lin``: poses of the geometric Jacobians (None: ``T_cw``); projected separately
    here (the pattern pieces at ``T_lin``) and combined with the image gradients at
    ``T_cw``.
    """
    T_cw = prob.T_cw if T_cw is None else T_cw
    aff = prob.aff if aff is None else aff
    idepth = prob.idepth if idepth is None else idepth
    T_lin = T_cw if T_lin is None else T_lin
    P = pattern_residuals(prob, T_cw, aff, idepth, huber)
    state, energy = pair_states(prob, P)
    n, F = state.shape
    fx, fy, cx, cy = prob.cam
    # normalised coordinates, ρ/q_z and t_th at the linearisation poses
    uk = prob.u[:, None] + PATTERN[None, :, 0]
    vk = prob.v[:, None] + PATTERN[None, :, 1]
    rays = np.stack([(uk - cx) / fx, (vk - cy) / fy, np.ones_like(uk)], -1)  # (N, 8, 3)
    T_th = np.einsum("tij,njk->ntik", T_lin, np.linalg.inv(T_lin[prob.host]))  # (N, F, 4, 4)
    q = np.einsum("ntij,nkj->ntki", T_th[..., :3, :3], rays) + \
        T_th[:, :, None, :3, 3] * idepth[:, None, None, None]
    t = np.broadcast_to(T_th[:, :, None, :3, 3], q.shape)
    behind = ~(q[..., 2] > 0)  # fall back to the current projection (as the kernel)
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = np.where(behind, P["iz"], 1.0 / q[..., 2])
        xn = np.where(behind, P["xn"], q[..., 0] * iz)
        yn = np.where(behind, P["yn"], q[..., 1] * iz)
    if behind.any():
        T_cur = np.einsum("tij,njk->ntik", T_cw, np.linalg.inv(T_cw[prob.host]))
        t = np.where(behind[..., None], np.broadcast_to(T_cur[:, :, None, :3, 3], q.shape), t)
    J = np.zeros((n, F, 8, NF))
    J[..., :6] = _pose_jac(P["gx"], P["gy"], xn, yn, idepth[:, None, None] * iz, fx, fy)
    aff_h = aff[prob.host]
    J[..., 6] = -P["ea"] * (prob.color[:, None, :] - aff_h[:, 1][:, None, None])
    J[..., 7] = -1.0
    jd = (P["gx"] * fx * (t[..., 0] - xn * t[..., 2])
          + P["gy"] * fy * (t[..., 1] - yn * t[..., 2])) * iz
    m = (state == PAIR_IN)[..., None] * np.ones(8)
    W = np.where(m > 0, P["W"], 0.0)
    r = np.where(m > 0, P["r"], 0.0)
    jd = np.where(m > 0, jd, 0.0)
    J = np.where(m[..., None] > 0, J, 0.0)
    H_rel = np.zeros((F, F, NF, NF))
    b_rel = np.zeros((F, F, NF))
    for p in range(n):
        h = prob.host[p]
        H_rel[h] += np.einsum("tki,tk,tkj->tij", J[p], W[p], J[p])
        b_rel[h] += np.einsum("tki,tk,tk->ti", J[p], W[p], r[p])
    H_dd = (W * jd * jd).sum((1, 2))
    b_d = (W * jd * r).sum((1, 2))
    H_fd = np.einsum("ntki,ntk,ntk->nti", J, W, jd)
    return state, energy, H_rel, b_rel, H_dd, b_d, H_fd


