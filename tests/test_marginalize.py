"""Marginalisation prior of the window BA: exactness against the dense full problem, the
gauge null space (FEJ keeps it, non-FEJ breaks it), the FEJ gradient, and the solve."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_backend import K, make_window

from flownorm_vo.backend import optimizer_reference as opt_ref
from flownorm_vo.backend.linearize import NF, PAIR_IN
from flownorm_vo.backend.marginalize import (
    MarginalPrior,
    PriorTerm,
    frame_blocks,
    gauge_null_space,
    gauge_null_space_fd,
    reduced_data_system,
    schur_out,
    single_target_poses,
    sub_problem,
)
from flownorm_vo.backend.optimizer import WindowBA, frame_system, solve_step
from flownorm_vo.backend.window import build_window, linearize
from flownorm_vo.config import MappingConfig
from flownorm_vo.geometry.lie import se3_exp

HUBER = 9.0
AFF_W = (1e4, 1e2)
AFF_OFFSET = np.array([0.01, 0.5])  # affine prior means away from the state: b ≠ 0 there


def _window(seed: int, F: int = 5, n_per: int = 25) -> list:
    """A perturbed plane-scene window (poses, idepths, affine off the truth: b ≠ 0)."""
    rng = np.random.default_rng(seed)
    kfs = make_window(rng, F, n_per)
    for f, kf in enumerate(kfs):
        if f:
            kf.T_world_cam = kf.T_world_cam @ se3_exp(rng.normal(0, 0.002, 6))
        kf.active.idepth = kf.active.idepth * rng.uniform(0.98, 1.02, len(kf.active))
        kf.affine = np.array([0.01 * (f % 3 - 1), 0.5 * (f % 2)])
    return kfs


def _ba(kfs: list, weight: float = 1.0, other: bool = True) -> WindowBA:
    cfg = MappingConfig(ba_affine_prior_a=AFF_W[0], ba_affine_prior_b=AFF_W[1],
                        ba_marg_weight=weight, ba_huber=HUBER)
    ba = WindowBA(cfg, K)
    ba.settings = dataclasses.replace(ba.settings, marg_other_residuals=other)
    for kf in kfs:  # as after a first BA: thresholds (no outliers here) and prior means
        ba.energy_th[kf.frame_index] = 1e9
        ba.aff_prior[kf.frame_index] = kf.affine + AFF_OFFSET
    return ba


def _full_problem(kfs: list, ba: WindowBA):
    th = np.full(len(kfs), 1e9)
    prior = np.stack([ba.aff_prior[kf.frame_index] for kf in kfs])
    prob, _ = build_window(kfs, K, th, prior)
    return prob


def _affine_prior(prob, slots: list[int], nvar: int) -> tuple[np.ndarray, np.ndarray]:
    H = np.zeros((nvar, nvar))
    g = np.zeros(nvar)
    da = prob.aff - prob.aff_prior
    for f in slots:
        for k in range(2):
            i = NF * f + 6 + k
            H[i, i] += AFF_W[k]
            g[i] += AFF_W[k] * da[f, k]
    return H, g


def _minimise(H: np.ndarray, g: np.ndarray, free: np.ndarray) -> np.ndarray:
    """argmin over ``free`` of ``xᵀHx + 2gᵀx`` (the others held at 0)."""
    x = np.zeros(H.shape[0])
    x[free] = np.linalg.solve(H[np.ix_(free, free)], -g[free])
    return x


def _reference_and_reduced(kfs: list, ba: WindowBA, victims: list[int], weight: float,
                           other: bool, marg_pts: np.ndarray | None = None
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Minimisers (over the remaining frames + points) of (i) the dense full quadratic in
    all variables, where the marginalised residuals carry ``weight`` and every other
    point's block in a victim its own idepth copy (or is dropped), then (with
    ``marg_pts``) the remaining residuals of those marginalised points ``weight`` too, and
    (ii) the remaining residuals + the prior ``ba.prior``; and (iii) the remaining
    residuals alone."""
    prob = _full_problem(kfs, ba)
    _, _, J, Wt, r = opt_ref.dense_system(prob, HUBER)
    pairs = np.argwhere(linearize(prob, HUBER).state == PAIR_IN)  # same order as the rows
    p_of = np.repeat(pairs[:, 0], 8)
    t_of = np.repeat(pairs[:, 1], 8)
    h_of = prob.host[p_of]
    F, N = prob.n_frames, prob.n_points
    nf = NF * F
    Wx = Wt.copy()
    Jx = J.copy()
    copies = []
    done = np.zeros(r.size, bool)
    for v in victims:
        own = (h_of == v) & ~done
        oth = (t_of == v) & (h_of != v) & ~done
        Wx[own] *= weight
        if other:
            Wx[oth] *= weight
            for p in np.unique(p_of[oth]):
                rows = oth & (p_of == p)
                c = np.zeros(r.size)
                c[rows] = Jx[rows, nf + p]
                Jx[rows, nf + p] = 0.0
                copies.append(c)
        else:
            Wx[oth] = 0.0
        done |= own | oth
    if marg_pts is not None:
        pts = np.isin(p_of, marg_pts) & ~done
        assert pts.any()
        Wx[pts] *= weight
        done |= pts
    else:
        marg_pts = np.zeros(0, int)
    Ja = np.hstack([Jx, np.array(copies).T]) if copies else Jx
    D = Ja.shape[1]
    H = Ja.T @ (Wx[:, None] * Ja)
    g = Ja.T @ (Wx * r)
    Ha, ga = _affine_prior(prob, list(range(F)), D)
    H += Ha
    g += ga
    rest_f = [f for f in range(F) if f not in victims]
    rest_p = np.flatnonzero(~np.isin(prob.host, victims) & ~np.isin(np.arange(N), marg_pts))
    fix_f = rest_f[0]
    live = np.diag(H) > 0
    fix_p = nf + rest_p[live[nf + rest_p]][0]  # scale gauge: hold one idepth
    fixed = np.zeros(D, bool)
    fixed[NF * fix_f:NF * fix_f + 6] = True
    fixed[fix_p] = True
    x_full = _minimise(H, g, np.flatnonzero(live & ~fixed))
    keep = np.concatenate([np.arange(NF * f, NF * f + NF) for f in rest_f], ) \
        .tolist() + (nf + rest_p).tolist()
    keep = np.array(keep)
    # (ii) remaining residuals (weight 1) + affine priors of remaining frames + the prior
    rem = ~done
    Hr = J[rem].T @ (Wt[rem, None] * J[rem])
    gr = J[rem].T @ (Wt[rem] * r[rem])
    Ha, ga = _affine_prior(prob, rest_f, nf + N)
    Hr += Ha
    gr += ga
    Hn, gn = Hr.copy(), gr.copy()
    ids = [kf.frame_index for kf in kfs]
    rows = np.concatenate([np.arange(NF * ids.index(i), NF * ids.index(i) + NF)
                           for i in ba.prior.frame_ids])
    Hr[np.ix_(rows, rows)] += ba.prior.H
    gr[rows] += ba.prior.b
    live_r = np.diag(Hr) > 0
    fixed_r = np.zeros(nf + N, bool)
    fixed_r[NF * fix_f:NF * fix_f + 6] = True
    fixed_r[fix_p] = True
    free_r = np.flatnonzero(live_r & ~fixed_r & np.isin(np.arange(nf + N), keep))
    x_red = _minimise(Hr, gr, free_r)
    x_none = _minimise(Hn, gn, free_r)
    assert (live[keep] == live_r[keep]).all()
    return x_full[keep], x_red[keep], x_none[keep]


@pytest.mark.parametrize(("weight", "other"), [(0.25, True), (1.0, False)])
def test_prior_plus_remaining_has_the_full_minimum(weight: float, other: bool) -> None:
    kfs = _window(11)
    ba = _ba(kfs, weight, other)
    window = list(kfs)
    for stage, v in enumerate([1, 3]):  # two keyframes leave: the prior is re-expressed
        assert ba.marginalize_frame(window, kfs[v])
        window.remove(kfs[v])
        assert set(ba.prior.frame_ids) <= {kf.frame_index for kf in window}
        x_full, x_red, x_none = _reference_and_reduced(kfs, ba, [1, 3][:stage + 1], weight,
                                                       other)
        scale = np.abs(x_full).max()
        assert scale > 1e-4  # a real step (the linearisation point is off the optimum)
        np.testing.assert_allclose(x_red, x_full, atol=1e-7 * scale, rtol=1e-6)
        # without the prior the minimum is elsewhere: the prior carries the information
        assert np.abs(x_none - x_full).max() > 1e-3 * scale


def test_gauge_null_space_matches_finite_differences() -> None:
    kfs = _window(12)
    T_cw = np.stack([np.linalg.inv(kf.T_world_cam) for kf in kfs])
    N = gauge_null_space(T_cw)
    np.testing.assert_allclose(N, gauge_null_space_fd(T_cw), atol=1e-7)
    assert np.linalg.matrix_rank(N) == 7
    # the data Hessian of the window is flat along it (idepths follow the scale)
    prob = _full_problem(kfs, _ba(kfs))
    H, *_ = opt_ref.dense_system(prob, HUBER)
    nf = NF * prob.n_frames
    Nfull = np.zeros((H.shape[0], 7))
    Nfull[:nf] = N
    Nfull[nf:, 6] = -prob.idepth
    assert np.abs(H @ Nfull).max() < 1e-8 * np.abs(H).max() * np.abs(Nfull).max()


def _null_residual(ba: WindowBA) -> float:
    N = gauge_null_space_fd(ba.prior.T_cw0)
    N /= np.linalg.norm(N, axis=0)
    return float(np.linalg.norm(ba.prior.H @ N) / np.linalg.norm(ba.prior.H))


def _move(kfs: list, seed: int) -> None:
    """What BA iterations do between marginalisations: frames and points move."""
    rng = np.random.default_rng(seed)
    for kf in kfs:
        kf.T_world_cam = kf.T_world_cam @ se3_exp(np.r_[rng.normal(0, 0.01, 3),
                                                         rng.normal(0, 0.01, 3)])
        kf.affine = kf.affine + rng.normal(0, [0.01, 0.5])


@pytest.mark.parametrize(("fej", "at_state"), [(True, False), (True, True), (False, False)])
def test_prior_keeps_the_gauge_null_space_with_fej(fej: bool, at_state: bool) -> None:
    kfs = _window(13)
    ba = _ba(kfs, 0.25)
    ba.settings = dataclasses.replace(ba.settings, marg_at_state=at_state)
    window = list(kfs)
    ba.marginalize_frame(window, kfs[1])
    window.remove(kfs[1])
    first = _null_residual(ba)
    _move(window, 14)
    ba.marginalize_frame(window, kfs[3], fej=fej)
    window.remove(kfs[3])
    assert ba.prior.n_frames == 3
    res = _null_residual(ba)
    assert first < 1e-9
    if fej:  # H_M·N(x0) ≈ 0: all blocks linearised at x0
        assert res < 1e-9, res
        # exactly 7 flat directions (scaled to unit diagonal): brightness is held by the
        # victims' affine priors, everything else carries information
        d = np.sqrt(np.diag(ba.prior.H))
        ev = np.linalg.eigvalsh(ba.prior.H / np.outer(d, d))
        assert ev[6] < 1e-9 * ev[-1] < ev[7] * 1e-3, ev[:9]
    else:  # re-linearised at the moved state: the prior sees the gauge (inconsistent)
        assert res > 1e-5, res


def _prior_gradient_at_truth(at_state: bool) -> float:
    """Max |gradient| at the true state of the prior after keyframe 2 of a ground-truth
    window leaves, relative to ‖H_M‖·‖Δ‖; the frames' x0 is off the truth and the old
    prior's own gradient at the truth is zero (b = −H·Δ), so only the new block can pull."""
    rng = np.random.default_rng(21)
    kfs = make_window(rng, 5, 25)  # ground truth: residuals zero up to interpolation
    ba = _ba(kfs, 0.5)
    ba.settings = dataclasses.replace(ba.settings, marg_at_state=at_state)
    for kf in kfs:
        ba.aff_prior[kf.frame_index] = kf.affine.copy()
    ids = [kf.frame_index for kf in kfs]
    T_true = np.stack([np.linalg.inv(kf.T_world_cam) for kf in kfs])
    aff = np.stack([kf.affine for kf in kfs]).astype(np.float64)
    T0 = np.stack([se3_exp(np.r_[rng.normal(0, 0.02, 3), rng.normal(0, 0.01, 3)]) @ T
                   for T in T_true[1:]])
    H_old = 1e-3 * np.eye(NF * 4)
    ba.prior = MarginalPrior(ids[1:], T0, aff[1:].copy(), H_old, np.zeros(NF * 4))
    ba.prior.b = -H_old @ PriorTerm.for_window(ba.prior, ids).delta(T_true, aff)[NF:]
    assert ba.marginalize_frame(list(kfs), kfs[2])
    rest = [kf for kf in kfs if kf is not kfs[2]]
    new = PriorTerm.for_window(ba.prior, [kf.frame_index for kf in rest])
    T_rest = np.stack([np.linalg.inv(kf.T_world_cam) for kf in rest])
    aff_rest = np.stack([kf.affine for kf in rest]).astype(np.float64)
    g = new.gradient(T_rest, aff_rest)
    return float(np.abs(g).max() / (np.abs(new.H).max()
                                    * np.abs(new.delta(T_rest, aff_rest)).max()))


def test_keyframe_marginalised_at_the_optimum_keeps_it_the_optimum() -> None:
    """At the true state with stale first estimates: evaluated at the state (DSO), the new
    prior's gradient there stays at the interpolation noise of the zero residuals (~1e-3),
    so it does not pull the window off the optimum; evaluated at x0 outright, with the
    inverse depths that fit the state, it pulls ~40× harder (measured 0.001 / 0.042)."""
    at_state = _prior_gradient_at_truth(True)
    at_x0 = _prior_gradient_at_truth(False)
    assert at_state < 3e-3, at_state
    assert at_x0 > 10 * at_state, (at_state, at_x0)


def test_fej_prior_gradient_and_fixed_hessian() -> None:
    kfs = _window(15)
    ba = _ba(kfs, 0.25)
    window = list(kfs)
    ba.marginalize_frame(window, kfs[2])
    window.remove(kfs[2])
    H0, b0, T0 = ba.prior.H.copy(), ba.prior.b.copy(), ba.prior.T_cw0.copy()
    ids = [kf.frame_index for kf in window]
    term = PriorTerm.for_window(ba.prior, ids)
    T_cw = np.stack([np.linalg.inv(kf.T_world_cam) for kf in window])
    aff = np.stack([kf.affine for kf in window])
    # at x0 (the state when it entered) the gradient is b_M
    np.testing.assert_allclose(term.gradient(T_cw, aff), term.b, rtol=0,
                               atol=1e-12 * np.abs(term.H).max())
    # move one prior frame: the gradient follows H_M (x − x0) + b_M, H_M unchanged
    k = 1
    slot = ids.index(ba.prior.frame_ids[k])
    xi = np.array([0.01, -0.02, 0.005, 0.003, -0.004, 0.002])
    T_cw[slot] = se3_exp(xi) @ T_cw[slot]
    aff[slot] += [0.02, -1.0]
    delta = term.delta(T_cw, aff)
    d_k = delta[NF * slot:NF * slot + NF]
    np.testing.assert_allclose(se3_exp(d_k[:6]) @ ba.prior.T_cw0[k], T_cw[slot], atol=1e-12)
    np.testing.assert_allclose(d_k[:6], xi, atol=1e-12)  # x0 was the state: Δ = ξ
    np.testing.assert_allclose(d_k[6:], [0.02, -1.0], atol=1e-12)
    rows = np.arange(NF * slot, NF * slot + NF)
    expect = term.b.copy()
    expect[:] += term.H[:, rows] @ d_k
    np.testing.assert_allclose(term.gradient(T_cw, aff), expect, rtol=1e-12, atol=1e-9)
    assert np.abs(expect - term.b).max() > 1e-3 * np.abs(term.H).max() * 1e-2
    # a BA with the prior moves the frames, not the prior's linearisation point or H_M
    for kf in window:  # the removed keyframe's points are gone; shake the rest
        kf.active.idepth = kf.active.idepth * 1.01
    res = ba.optimize(window)
    assert res is not None and res.energy_end < res.energy_start
    np.testing.assert_array_equal(ba.prior.H, H0)
    np.testing.assert_array_equal(ba.prior.b, b0)
    np.testing.assert_array_equal(ba.prior.T_cw0, T0)
    moved = [np.abs(np.linalg.inv(kf.T_world_cam) - ba.prior.T_cw0[ba.prior.index(
        kf.frame_index)]).max() for kf in window if ba.prior.index(kf.frame_index) is not None]
    assert max(moved) > 1e-6


def test_nullspace_gauge_solve_solves_the_full_system_with_prior() -> None:
    kfs = _window(16)
    ba = _ba(kfs, 0.25)
    window = list(kfs)
    ba.marginalize_frame(window, kfs[1])
    window.remove(kfs[1])
    prob = _full_problem(window, ba)
    term = PriorTerm.for_window(ba.prior, [kf.frame_index for kf in window])
    lin = linearize(prob, HUBER)
    x_F, x_d = solve_step(prob, lin, 0.0, AFF_W, marg_prior=term, gauge="nullspace")
    Hd, bd, *_ = opt_ref.dense_system(prob, HUBER)
    nf = NF * prob.n_frames
    Hf, bf, _ = frame_system(prob, lin, AFF_W)  # data + affine priors on the frame block
    A = Hd.copy()
    g = bd.copy()
    A[:nf, :nf] = Hf + term.H
    g[:nf] = bf + term.gradient(prob.T_cw, prob.aff)
    x = np.concatenate([x_F, x_d])
    live = np.diag(A) > 0
    resid = (A @ x + g)[live]
    assert np.abs(resid).max() < 1e-6 * np.abs(g).max()
    N = gauge_null_space(prob.T_cw)
    assert np.abs(N.T @ x_F).max() < 1e-9 * np.abs(N).max() * np.abs(x_F).max()
    assert np.abs(x_F).max() > 0


def test_schur_out_of_a_gaussian_is_its_marginal() -> None:
    rng = np.random.default_rng(0)
    L = rng.normal(size=(10, 10))
    H = L @ L.T + 0.1 * np.eye(10)
    b = rng.normal(size=10)
    drop = np.array([2, 3, 7])
    Hm, bm = schur_out(H, b, drop)
    keep = np.setdiff1d(np.arange(10), drop)
    # marginal covariance = the block of the full covariance; same minimiser
    np.testing.assert_allclose(np.linalg.inv(Hm), np.linalg.inv(H)[np.ix_(keep, keep)],
                               rtol=1e-9)
    np.testing.assert_allclose(np.linalg.solve(Hm, -bm), np.linalg.solve(H, -b)[keep],
                               rtol=1e-9)


def test_reset_drops_the_prior_and_switches_gauge_back() -> None:
    kfs = _window(17, F=4)
    ba = _ba(kfs, 0.25)
    ba.marginalize_frame(list(kfs), kfs[1])
    assert ba.prior.n_frames == 3
    fresh = _window(18, F=3)  # a new window (tracking lost): different frame ids
    for kf in fresh:
        kf.frame_index += 1000
    ba.optimize(fresh)
    assert ba.prior.n_frames == 0
    # marginalisation switched off: nothing is folded
    off = WindowBA(MappingConfig(ba_marginalize=False), K)
    off.energy_th = dict(ba.energy_th)
    assert not off.marginalize_frame(fresh, fresh[0])


def test_single_target_poses_equal_the_two_frame_problem() -> None:
    kfs = _window(19)
    prob = _full_problem(kfs, _ba(kfs))
    h, v = 2, 0
    pts = np.flatnonzero(prob.host == h)
    sub = sub_problem(prob, None, pts)
    sub.T_cw = single_target_poses(prob.T_cw, h, v)
    H, b = reduced_data_system(sub, HUBER)
    H2, b2 = reduced_data_system(sub_problem(prob, [h, v], pts), HUBER)  # copies 2 images
    rows = frame_blocks(np.array([h, v]))
    np.testing.assert_allclose(H[np.ix_(rows, rows)], H2, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(b[rows], b2, rtol=1e-12, atol=1e-9)
    assert np.abs(H2).max() > 0
    others = np.setdiff1d(np.arange(H.shape[0]), rows)
    assert np.abs(H[others]).max() == 0 and np.abs(b[others]).max() == 0


def test_marginalisation_after_a_ba_reuses_its_problem(monkeypatch: pytest.MonkeyPatch) -> None:
    from flownorm_vo.backend import optimizer

    kfs = _window(20)
    kfs[2].active.idepth[:2] = 8.0  # outliers the BA drops: the cache must follow
    cfg = MappingConfig(ba_affine_prior_a=AFF_W[0], ba_affine_prior_b=AFF_W[1])
    ba = WindowBA(cfg, K)
    assert ba.optimize(kfs).removed >= 2
    twin = WindowBA(cfg, K)
    twin.energy_th, twin.aff_prior = dict(ba.energy_th), dict(ba.aff_prior)
    assert ba._last_problem is not None
    with monkeypatch.context() as m:  # from the cached problem: nothing is rebuilt
        m.setattr(optimizer, "build_window", lambda *a, **k: pytest.fail("rebuilt"))
        ba.marginalize_frame(kfs, kfs[2])
    assert ba._last_problem is None
    twin.marginalize_frame(kfs, kfs[2])  # rebuilt from the keyframes
    assert ba.prior.frame_ids == twin.prior.frame_ids
    np.testing.assert_allclose(ba.prior.H, twin.prior.H, rtol=1e-9,
                               atol=1e-9 * np.abs(twin.prior.H).max())
    np.testing.assert_allclose(ba.prior.b, twin.prior.b, rtol=1e-9,
                               atol=1e-9 * np.abs(twin.prior.b).max())
