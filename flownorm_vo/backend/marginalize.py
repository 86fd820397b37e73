"""Marginalisation of keyframes leaving the window into a Gaussian prior, with FEJ.

When keyframe v leaves, every residual that touches it is linearised and folded into a
prior on the remaining keyframes' 8 parameters (pose 6 + affine 2):

* residuals of the points hosted in v (all their targets): those points go with v, so
  their inverse depths are eliminated (point Schur complement);
* residuals that other points have in v (``other_residuals``): each (point, v) pattern
  block is eliminated with its *own copy* of the point's inverse depth (the point stays
  live with its other residuals). This keeps the relative (host, v) information, is
  conservative (no information about the live idepth is claimed) and preserves the gauge.
  DSO drops these residuals instead (``other_residuals=False``);
* v's affine prior (DSO adds the frame prior before ``marginalizeFrame``).

The residual part is weighted by ``marg_weight`` (0.5; DSO margWeightFac = 0.25), then the
existing prior is added and v's 8 parameters are Schur-complemented out:
``H_M ← H_rr − H_rv H_vv⁻¹ H_vr``, ``b_M ← b_r − H_rv H_vv⁻¹ b_v``.

First-estimate Jacobians: a keyframe's linearisation point x0 (``T_cw0``, ``aff0``) is its
state when it first enters the prior; every later marginalisation linearises the frames
already in the prior at x0 (so all blocks of ``H_M`` share one linearisation point and
its gauge null space). At a current state x the prior is
``E_M = Δᵀ H_M Δ + 2 b_Mᵀ Δ`` with ``Δ = (log(T_cw T_cw0⁻¹), aff − aff0)`` — the state
expressed in the tangent space at x0 (left increment, as the BA's steps) — its gradient
(half) ``H_M Δ + b_M`` and Hessian ``H_M`` (the BA's step, a left increment at x, is
added to Δ to first order, as in DSO).

Points that leave the window's view (:func:`marginalize_points`, DSO
``marginalizePointsF``): their residuals at the current state (Jacobians of prior frames
at x0), inverse depths eliminated, weighted by ``marg_weight``, the gradient moved to x0
(``b − H·(x ⊟ x0)``) and added to the prior; frames new to the prior enter at their
current state.

Convention:
    the energy scale of the BA (``E ≈ E0 + 2bᵀx + xᵀHx``, ``H = JᵀWJ``, ``b = JᵀWr``);
    frame block f = rows 8f..8f+7 = (v, ω, A, B); poses ``T_cw`` world→camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flownorm_vo.backend.linearize import NF, linearize_window, relative_pieces
from flownorm_vo.backend.schur import accumulate_frames, schur_complement
from flownorm_vo.backend.window import WindowProblem, lin_poses
from flownorm_vo.geometry.lie import se3_adjoint, se3_exp, se3_log

#: gauge freedoms of monocular VO: SE(3) (6) + scale (1)
GAUGE_DIM = 7


# ------------------------------------------------------------------------- null spaces
def gauge_null_space(T_cw: np.ndarray) -> np.ndarray:
    """(8F, 7) frame-space directions of a global SE(3) motion and scale change.

    Moving the world by exp(g) (``T_cw ← T_cw·exp(g)``) is the left increment
    ``δ_f = Ad(T_cw,f)·g``; scaling it about the origin (``t_f ← (1+ε) t_f``, idepths
    ``/(1+ε)``) is ``δ_f = ε (t_f, 0)``. Affine rows are zero.
    """
    F = T_cw.shape[0]
    N = np.zeros((NF * F, GAUGE_DIM))
    for f in range(F):
        N[NF * f:NF * f + 6, :6] = se3_adjoint(np.ascontiguousarray(T_cw[f]))
        N[NF * f:NF * f + 3, 6] = T_cw[f, :3, 3]
    return N


def gauge_null_space_fd(T_cw: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Numpy twin of :func:`gauge_null_space` by central differences (DSO getNullspaces):
    apply the global motion / scale to every frame and read off each frame's left
    increment ``log(T_cw' T_cw⁻¹)``."""
    F = T_cw.shape[0]
    N = np.zeros((NF * F, GAUGE_DIM))
    for k in range(GAUGE_DIM):
        for sign in (1.0, -1.0):
            for f in range(F):
                T = T_cw[f].copy()
                if k < 6:
                    g = np.zeros(6)
                    g[k] = sign * eps
                    T = T @ se3_exp(g)
                else:
                    T[:3, 3] *= 1.0 + sign * eps
                d = se3_log(np.ascontiguousarray(T @ np.linalg.inv(T_cw[f])))
                N[NF * f:NF * f + 6, k] += sign * d / (2.0 * eps)
    return N


# ------------------------------------------------------------------------- Gaussian algebra
def schur_out(H: np.ndarray, b: np.ndarray, drop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Marginalise the variables ``drop`` (index array) out of ``(H, b)``.

    Returns ``(H_rr − H_rd H_dd⁻¹ H_dr, b_r − H_rd H_dd⁻¹ b_d)`` over the kept variables
    (in order). ``H_dd`` is inverted by a pseudo-inverse of its symmetric eigenvalues
    (directions without information carry none over).
    """
    n = H.shape[0]
    keep = np.setdiff1d(np.arange(n), drop)
    if drop.size == 0:
        return H[np.ix_(keep, keep)].copy(), b[keep].copy()
    H_dd = H[np.ix_(drop, drop)]
    H_rd = H[np.ix_(keep, drop)]
    # scale to unit diagonal for the eigen-decomposition (affine rows carry ~1e8 priors)
    d = np.sqrt(np.maximum(np.abs(np.diag(H_dd)), 1e-300))
    Hs = H_dd / np.outer(d, d)
    w, V = np.linalg.eigh(0.5 * (Hs + Hs.T))
    tol = 1e-12 * max(float(w.max()), 1e-300)
    inv_w = np.where(w > tol, 1.0 / np.where(w > tol, w, 1.0), 0.0)
    Hs_inv = (V * inv_w) @ V.T
    H_dd_inv = Hs_inv / np.outer(d, d)
    K = H_rd @ H_dd_inv
    H_new = H[np.ix_(keep, keep)] - K @ H_rd.T
    b_new = b[keep] - K @ b[drop]
    return 0.5 * (H_new + H_new.T), b_new


def frame_blocks(slots: np.ndarray) -> np.ndarray:
    """Row indices (8·len(slots),) of the frame blocks ``slots``."""
    slots = np.asarray(slots, np.int64)
    return (NF * slots[:, None] + np.arange(NF)[None, :]).ravel()


def tangent_delta(T_cw: np.ndarray, aff: np.ndarray, T_cw0: np.ndarray,
                  aff0: np.ndarray) -> np.ndarray:
    """(8P,) state in the tangent space at x0: ``(log(T_cw T_cw0⁻¹), aff − aff0)`` per frame.

    Convention: ``T_cw == exp(Δ_pose)·T_cw0`` (left increment, like the BA's steps).
    """
    P = T_cw.shape[0]
    d = np.zeros(NF * P)
    for f in range(P):
        d[NF * f:NF * f + 6] = se3_log(np.ascontiguousarray(T_cw[f] @ np.linalg.inv(T_cw0[f])))
        d[NF * f + 6:NF * f + 8] = aff[f] - aff0[f]
    return d


@dataclass
class MarginalPrior:
    """Gaussian prior ``(H, b)`` on P keyframes, linearised at their states x0.

    Attributes:
        frame_ids: (P,) ``frame_index`` of each 8-block, in block order.
        T_cw0: (P, 4, 4) float64 and aff0: (P, 2) linearisation points (state_zero).
        H: (8P, 8P) float64 symmetric PSD; b: (8P,) gradient (half) at x0.
    """

    frame_ids: list[int]
    T_cw0: np.ndarray
    aff0: np.ndarray
    H: np.ndarray
    b: np.ndarray

    @classmethod
    def empty(cls) -> MarginalPrior:
        return cls([], np.zeros((0, 4, 4)), np.zeros((0, 2)), np.zeros((0, 0)), np.zeros(0))

    @property
    def n_frames(self) -> int:
        return len(self.frame_ids)

    def index(self, frame_id: int) -> int | None:
        return self.frame_ids.index(frame_id) if frame_id in self.frame_ids else None

    def keep(self, frame_ids: set[int] | list[int]) -> MarginalPrior:
        """This prior with every frame not in ``frame_ids`` marginalised out (exact for a
        Gaussian); used when frames vanish without marginalisation (a reset)."""
        live = set(frame_ids)
        gone = [i for i, fid in enumerate(self.frame_ids) if fid not in live]
        if not gone:
            return self
        kept = [i for i in range(self.n_frames) if i not in gone]
        H, b = schur_out(self.H, self.b, frame_blocks(np.array(gone)))
        return MarginalPrior([self.frame_ids[i] for i in kept], self.T_cw0[kept].copy(),
                             self.aff0[kept].copy(), H, b)

    def energy(self, delta: np.ndarray) -> float:
        """``Δᵀ H Δ + 2 bᵀ Δ`` (the BA's energy scale; constant dropped)."""
        return float(delta @ (self.H @ delta) + 2.0 * self.b @ delta)


@dataclass
class PriorTerm:
    """A :class:`MarginalPrior` laid out on the slots of one window problem (F frames).

    ``H`` (8F, 8F) and ``b`` (8F,) are the prior embedded on the window's frame blocks
    (zero for frames not in the prior); ``slots`` (P,) the window slot of each prior
    frame, with its x0 in ``T_cw0`` (P, 4, 4) / ``aff0`` (P, 2).
    """

    slots: np.ndarray
    T_cw0: np.ndarray
    aff0: np.ndarray
    H: np.ndarray
    b: np.ndarray

    @classmethod
    def for_window(cls, prior: MarginalPrior, window_ids: list[int]) -> PriorTerm:
        """Embed ``prior`` (all its frames must be in ``window_ids``) on the window slots."""
        F = len(window_ids)
        slots = np.array([window_ids.index(fid) for fid in prior.frame_ids], np.int64)
        rows = frame_blocks(slots)
        H = np.zeros((NF * F, NF * F))
        b = np.zeros(NF * F)
        H[np.ix_(rows, rows)] = prior.H
        b[rows] = prior.b
        return cls(slots, prior.T_cw0, prior.aff0, H, b)

    def delta(self, T_cw: np.ndarray, aff: np.ndarray) -> np.ndarray:
        """(8F,) Δ = x ⊟ x0 on the prior's slots, zero elsewhere."""
        d = np.zeros(self.b.shape[0])
        if self.slots.size:
            d[frame_blocks(self.slots)] = tangent_delta(T_cw[self.slots], aff[self.slots],
                                                        self.T_cw0, self.aff0)
        return d

    def gradient(self, T_cw: np.ndarray, aff: np.ndarray) -> np.ndarray:
        """(8F,) ``H_M Δ + b_M`` at the state (T_cw, aff): add to the BA's frame gradient."""
        return self.H @ self.delta(T_cw, aff) + self.b

    def energy(self, T_cw: np.ndarray, aff: np.ndarray) -> float:
        """Prior energy ``Δᵀ H_M Δ + 2 b_Mᵀ Δ`` at the state."""
        d = self.delta(T_cw, aff)
        return float(d @ (self.H @ d) + 2.0 * self.b @ d)


# ------------------------------------------------------------------------- residual blocks
def sub_problem(prob: WindowProblem, frames: list[int] | None,
                points: np.ndarray) -> WindowProblem:
    """The problem restricted to frame slots ``frames`` (new slot order; None: all frames,
    sharing the images and copying the states) and ``points`` (index array, whose hosts
    must be among ``frames``)."""
    if frames is None:
        return WindowProblem(
            prob.cam, prob.img3, prob.T_cw.copy(), prob.aff.copy(), prob.aff_prior.copy(),
            prob.energy_th.copy(), np.ascontiguousarray(prob.u[points]),
            np.ascontiguousarray(prob.v[points]), np.ascontiguousarray(prob.idepth[points]),
            np.ascontiguousarray(prob.host[points]), np.ascontiguousarray(prob.color[points]),
            np.ascontiguousarray(prob.weight[points]), prob.anchor,
            None if prob.T_fej is None else prob.T_fej.copy(), prob.image_index)
    remap = np.full(prob.n_frames, -1, np.int64)
    remap[np.asarray(frames)] = np.arange(len(frames))
    host = remap[prob.host[points]]
    return WindowProblem(
        prob.cam, prob.img3, prob.T_cw[frames].copy(),
        prob.aff[frames].copy(), prob.aff_prior[frames].copy(), prob.energy_th[frames].copy(),
        np.ascontiguousarray(prob.u[points]), np.ascontiguousarray(prob.v[points]),
        np.ascontiguousarray(prob.idepth[points]), np.ascontiguousarray(host),
        np.ascontiguousarray(prob.color[points]), np.ascontiguousarray(prob.weight[points]), 0,
        None if prob.T_fej is None else prob.T_fej[frames].copy(),
        prob.image_indices()[np.asarray(frames, np.int64)])


def reduced_data_system(prob: WindowProblem, huber: float) -> tuple[np.ndarray, np.ndarray]:
    """Undamped frame system of all IN residuals of ``prob`` with its points eliminated:
    ``(H_FF − H_Fd H_dd⁻¹ H_dF (8F, 8F), b_F − H_Fd H_dd⁻¹ b_d (8F,))`` (no priors);
    residuals at the state, Jacobians at :func:`.window.lin_poses` (``prob.T_fej``)."""
    T_lin = lin_poses(prob, prob.T_cw)
    out = linearize_window(prob.u, prob.v, prob.idepth, prob.host, prob.color, prob.weight,
                           prob.img3, prob.image_indices(), prob.T_cw, prob.aff,
                           prob.energy_th, prob.cam, huber, True, T_lin)
    state, _, H_rel, b_rel, H_dd, b_d, H_fd = out
    _, M = relative_pieces(T_lin, prob.aff)
    H, b = accumulate_frames(H_rel, b_rel, M)
    S, s = schur_complement(prob.host, state, H_fd, H_dd, b_d, M)
    return H - S, b - s


#: rotation by π about the camera x axis: a target posed like this relative to a host sees
#: every host ray behind it (q_z = −1), so all its pairs are OOB and carry no residual
_BEHIND = np.diag([1.0, -1.0, -1.0, 1.0])


def single_target_poses(T_cw: np.ndarray, host: int, target: int) -> np.ndarray:
    """(F, 4, 4) poses where only ``target`` is visible from ``host``: every other frame is
    placed at the host's centre looking backwards, so the kernel marks its pairs OOB.
    Lets :func:`marginalization_system` linearise one (host, target) block of the window
    without copying images (twin: the 2-frame :func:`sub_problem`)."""
    T = np.empty_like(T_cw)
    T[:] = _BEHIND @ T_cw[host]
    T[host] = T_cw[host]
    T[target] = T_cw[target]
    return T


def marginalization_system(prob: WindowProblem, victim: int, huber: float,
                           other_residuals: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(8F, 8F), (8F,): every residual touching slot ``victim`` linearised at the problem's
    state (geometric Jacobians at ``prob.T_fej`` where set), with the point inverse depths
    eliminated (see the module docstring).

    Points hosted in ``victim`` enter with all their targets; with ``other_residuals``
    every other point's pattern block in ``victim`` enters with its own idepth copy.
    """
    F = prob.n_frames
    H = np.zeros((NF * F, NF * F))
    b = np.zeros(NF * F)
    own = np.flatnonzero(prob.host == victim)
    if own.size:
        Hs, bs = reduced_data_system(sub_problem(prob, None, own), huber)
        H += Hs
        b += bs
    if other_residuals:
        for h in range(F):
            pts = np.flatnonzero(prob.host == h)
            if h == victim or pts.size == 0:
                continue
            sub = sub_problem(prob, None, pts)
            sub.T_cw = single_target_poses(prob.T_cw, h, victim)
            if prob.T_fej is not None:  # Jacobians at the first estimates, same trick
                sub.T_fej = single_target_poses(lin_poses(prob, prob.T_cw), h, victim)
            Hs, bs = reduced_data_system(sub, huber)
            rows = frame_blocks(np.array([h, victim]))
            H[np.ix_(rows, rows)] += Hs[np.ix_(rows, rows)]
            b[rows] += bs[rows]
    return 0.5 * (H + H.T), b


def marginalize_into_prior(
    prior: MarginalPrior,
    prob: WindowProblem,
    frame_ids: list[int],
    victim: int,
    huber: float,
    marg_weight: float,
    affine_prior: tuple[float, float],
    other_residuals: bool = True,
    at_state: bool = False,
) -> MarginalPrior:
    """The prior after marginalising slot ``victim`` of ``prob`` (frames ``frame_ids``).

    ``at_state=False``: ``prob`` must be at the linearisation point — frames already in
    ``prior`` at their x0 (FEJ), the others at their current state.
    ``at_state=True`` (DSO, and :func:`marginalize_points`): ``prob`` is at the current
    state with ``prob.T_fej`` the x0 poses of the prior frames; the residuals are taken
    there, the Jacobians at x0, and the gradient is moved to x0 (``b − H·(x ⊟ x0)``).
    Either way frames entering the prior get their current state as x0.
    The data blocks are weighted by ``marg_weight``; the victim's affine prior
    ``w_A (A−A°)² + w_B (B−B°)²`` is added at weight 1, then the old prior, then the victim
    is eliminated. Frames that end with a zero block stay out of the prior.
    """
    F = prob.n_frames
    H, b = marginalization_system(prob, victim, huber, other_residuals)
    H *= marg_weight
    b *= marg_weight
    ov = NF * victim
    da = prob.aff[victim] - prob.aff_prior[victim]
    H[ov + 6, ov + 6] += affine_prior[0]
    H[ov + 7, ov + 7] += affine_prior[1]
    b[ov + 6] += affine_prior[0] * da[0]
    b[ov + 7] += affine_prior[1] * da[1]
    in_prior = np.zeros(F, bool)
    if prior.n_frames:
        term = PriorTerm.for_window(prior, frame_ids)
        if at_state:
            b = b - H @ term.delta(prob.T_cw, prob.aff)
        H += term.H
        b += term.b
        in_prior[term.slots] = True
    H_r, b_r = schur_out(H, b, frame_blocks(np.array([victim])))
    rest = [f for f in range(F) if f != victim]
    blocks = H_r.reshape(len(rest), NF, len(rest), NF)
    has_info = np.abs(blocks).sum((1, 2, 3)) > 0
    sel = [i for i, f in enumerate(rest) if has_info[i] or in_prior[f]]
    rows = frame_blocks(np.array(sel, np.int64))
    ids, T0, a0 = [], [], []
    for i in sel:
        f = rest[i]
        fid = frame_ids[f]
        k = prior.index(fid)
        ids.append(fid)
        T0.append(prior.T_cw0[k] if k is not None else prob.T_cw[f])
        a0.append(prior.aff0[k] if k is not None else prob.aff[f])
    if not sel:
        return MarginalPrior.empty()
    return MarginalPrior(ids, np.array(T0, np.float64), np.array(a0, np.float64),
                         H_r[np.ix_(rows, rows)].copy(), b_r[rows].copy())


# ------------------------------------------------------------------------- points that leave
def marginalize_points(
    prior: MarginalPrior,
    prob: WindowProblem,
    frame_ids: list[int],
    points: np.ndarray,
    huber: float,
    marg_weight: float,
    fej: bool = True,
) -> MarginalPrior:
    """The prior after marginalising the points ``points`` (index array) of ``prob``.

    ``prob`` is at the current state. The points' IN residuals (all their targets) are
    linearised there — the residual at the current state, the geometric Jacobians of
    frames already in the prior at their x0 (``fej``; DSO ``fixLinearizationF``) — their
    inverse depths are Schur-complemented out and the result, weighted by ``marg_weight``,
    is moved to the prior's parameterisation: with Δc = x ⊟ x0 of the prior frames the
    quadratic ``dxᵀH dx + 2bᵀdx`` in the step dx ≈ Δ − Δc becomes ``ΔᵀHΔ + 2(b − HΔc)ᵀΔ``.
    Host and target frames new to the prior enter with their current state as x0 (Δc = 0).
    The frames keep their slot order of ``prob`` (``frame_ids``).
    """
    F = prob.n_frames
    sub = sub_problem(prob, None, np.asarray(points, np.int64))
    sub.T_fej = None
    term = PriorTerm.for_window(prior, frame_ids) if prior.n_frames else None
    if fej and term is not None:
        sub.T_fej = np.full((F, 4, 4), np.nan)
        sub.T_fej[term.slots] = term.T_cw0
    H, b = reduced_data_system(sub, huber)
    H = 0.5 * (H + H.T) * marg_weight
    b = b * marg_weight
    in_prior = np.zeros(F, bool)
    if term is not None:
        b = b - H @ term.delta(prob.T_cw, prob.aff)
        H += term.H
        b += term.b
        in_prior[term.slots] = True
    blocks = H.reshape(F, NF, F, NF)
    has_info = np.abs(blocks).sum((1, 2, 3)) > 0
    sel = [f for f in range(F) if has_info[f] or in_prior[f]]
    if not sel:
        return MarginalPrior.empty()
    rows = frame_blocks(np.array(sel, np.int64))
    ids, T0, a0 = [], [], []
    for f in sel:
        fid = frame_ids[f]
        k = prior.index(fid)
        ids.append(fid)
        T0.append(prior.T_cw0[k] if k is not None else prob.T_cw[f])
        a0.append(prior.aff0[k] if k is not None else prob.aff[f])
    return MarginalPrior(ids, np.array(T0, np.float64), np.array(a0, np.float64),
                         H[np.ix_(rows, rows)].copy(), b[rows].copy())
