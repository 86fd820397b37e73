"""Points that leave the window: marginalisation into the prior (exactness against the
dense problem, the gauge null space, new frames entering the prior, inlier rules) and
first-estimate Jacobians of the live residuals (prior + live Hessian keeps the gauge)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from test_backend import K
from test_marginalize import (
    AFF_W,
    HUBER,
    _ba,
    _full_problem,
    _move,
    _null_residual,
    _reference_and_reduced,
    _window,
)

from flownorm_vo.backend.linearize import NF
from flownorm_vo.backend.marginalize import PriorTerm, gauge_null_space, reduced_data_system
from flownorm_vo.backend.optimizer import fej_poses, solve_step
from flownorm_vo.backend.window import lin_poses, linearize


def _offsets(kfs: list) -> dict[int, int]:
    """frame_index → index of its first point in the problem of ``kfs`` (all points kept)."""
    out, start = {}, 0
    for kf in kfs:
        out[kf.frame_index] = start
        start += len(kf.active)
    return out


def _leaving(kf, n: int) -> dict[int, np.ndarray]:
    m = np.zeros(len(kf.active), bool)
    m[:n] = True
    return {kf.frame_index: m}


def _dense_minimisers(kfs: list, ba, victims: list[int], marg_pts: np.ndarray,
                      weight: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Minimisers over the remaining frames + points of (i) the dense quadratic in all
    variables — the victim frames' residuals weighted (other points' blocks in a victim
    with their own idepth copy, as ``ba_marg_other_residuals``), then the remaining
    residuals of the marginalised points ``marg_pts`` weighted — and (ii) the remaining
    residuals + ``ba.prior``, and (iii) the remaining residuals alone."""
    return _reference_and_reduced(kfs, ba, victims, weight, True, marg_pts)


@pytest.mark.parametrize("with_frame", [False, True])
def test_points_prior_plus_remaining_has_the_dense_minimum(with_frame: bool) -> None:
    kfs = _window(31)
    ba = _ba(kfs, 0.25)
    window = list(kfs)
    victims = []
    if with_frame:  # a keyframe left first: the points' residuals join an existing prior
        assert ba.marginalize_frame(window, kfs[1])
        window.remove(kfs[1])
        victims = [1]
    host = kfs[2]
    out = ba.marginalize_points(window, _leaving(host, 12))
    marg = np.flatnonzero(out[host.frame_index])
    assert marg.size >= 8  # most of them are inliers on this clean scene
    pts = _offsets(kfs)[host.frame_index] + marg
    x_full, x_red, x_none = _dense_minimisers(kfs, ba, victims, pts, 0.25)
    scale = np.abs(x_full).max()
    assert scale > 1e-4
    np.testing.assert_allclose(x_red, x_full, atol=1e-7 * scale, rtol=1e-6)
    assert np.abs(x_none - x_full).max() > 1e-3 * scale  # the prior carries the points


def test_solver_step_after_point_marginalisation_is_the_dense_minimum() -> None:
    """One λ = 0 step of the BA's own solver (null-space gauge, prior from the points)
    lands where the dense problem has its minimum, up to a gauge motion."""
    kfs = _window(32)
    ba = _ba(kfs, 0.25)
    host = kfs[3]
    out = ba.marginalize_points(list(kfs), _leaving(host, 10))
    marg = np.flatnonzero(out[host.frame_index])
    pts = _offsets(kfs)[host.frame_index] + marg
    x_full, _, _ = _dense_minimisers(kfs, ba, [], pts, 0.25)
    # the window the BA keeps: every keyframe, the marginalised points removed
    host.active.u = np.delete(host.active.u, marg)
    host.active.v = np.delete(host.active.v, marg)
    host.active.idepth = np.delete(host.active.idepth, marg)
    prob = _full_problem(kfs, ba)
    ids = [kf.frame_index for kf in kfs]
    term = PriorTerm.for_window(ba.prior, ids)
    prob.T_fej = fej_poses(ba.prior, ids)
    lin = linearize(prob, HUBER)
    x_F, x_d = solve_step(prob, lin, 0.0, AFF_W, marg_prior=term, gauge="nullspace")
    x = np.concatenate([x_F, x_d])
    d = x - x_full
    # the difference is a gauge motion: frames N(T)c, idepths −ρ·c_scale
    Nf = gauge_null_space(prob.T_cw)
    c = np.linalg.lstsq(Nf[:, :7], d[:NF * prob.n_frames], rcond=None)[0]
    resid_F = d[:NF * prob.n_frames] - Nf @ c
    resid_d = d[NF * prob.n_frames:] + prob.idepth * c[6]
    assert np.abs(x_full).max() > 1e-4
    assert np.abs(resid_F).max() < 1e-6 * np.abs(x_full[:NF * prob.n_frames]).max()
    assert np.abs(resid_d).max() < 1e-6 * np.abs(x_full).max()


@pytest.mark.parametrize("fej", [True, False])
def test_point_marginalisation_keeps_the_prior_null_space(fej: bool) -> None:
    kfs = _window(33)
    ba = _ba(kfs, 0.25)
    ba.settings.fej = fej
    window = list(kfs)
    ba.marginalize_frame(window, kfs[1])
    window.remove(kfs[1])
    before = _null_residual(ba)
    _move(window, 34)  # BA iterations moved the frames off x0
    out = ba.marginalize_points(window, _leaving(kfs[2], 15))
    assert out[kfs[2].frame_index].sum() >= 5
    res = _null_residual(ba)
    assert before < 1e-9
    if fej:
        assert res < 1e-9, res
    else:  # the points linearised at the moved state: the prior sees the gauge
        assert res > 1e-5, res


def test_points_bring_new_frames_into_the_prior_at_their_state() -> None:
    kfs = _window(35)
    ba = _ba(kfs, 0.25)
    assert ba.prior.n_frames == 0
    host = kfs[0]
    out = ba.marginalize_points(list(kfs), _leaving(host, 10))
    assert out[host.frame_index].sum() >= 5
    assert set(ba.prior.frame_ids) == {kf.frame_index for kf in kfs}  # host + targets
    for k, fid in enumerate(ba.prior.frame_ids):
        kf = next(kf for kf in kfs if kf.frame_index == fid)
        np.testing.assert_allclose(ba.prior.T_cw0[k], np.linalg.inv(kf.T_world_cam),
                                   atol=1e-12)
        np.testing.assert_array_equal(ba.prior.aff0[k], kf.affine)
    assert _null_residual(ba) < 1e-9
    # exactly the 7 gauge directions + the 2 brightness ones are flat (no affine prior)
    d = np.sqrt(np.diag(ba.prior.H))
    ev = np.linalg.eigvalsh(ba.prior.H / np.outer(d, d))
    assert ev[8] < 1e-9 * ev[-1] < ev[9] * 1e-3, ev[:11]


def test_outlier_and_weak_points_are_dropped_not_marginalised() -> None:
    kfs = _window(36)
    ba = _ba(kfs, 0.25)
    host = kfs[1]
    host.active.idepth[0] = 50.0  # projects out of every target: no IN residual
    ba.settings.marg_min_res = 4  # 4 targets in this 5-KF window: all must be IN
    out = ba.marginalize_points(list(kfs), _leaving(host, 8))
    m = out[host.frame_index]
    assert not m[0] and m[1:8].sum() >= 4 and not m[8:].any()
    H_pts = ba.prior.H.copy()
    ba2 = _ba(kfs, 0.25)
    ba2.settings.marg_min_idepth_h = 1e300  # nothing reaches it: everything dropped
    out2 = ba2.marginalize_points(list(kfs), _leaving(host, 8))
    assert not out2[host.frame_index].any() and ba2.prior.n_frames == 0
    assert np.abs(H_pts).max() > 0
    off = _ba(kfs, 0.25)
    off.settings.marginalize_points = False
    assert off.marginalize_points(list(kfs), _leaving(host, 8)) is None


def _combined_null_residual(window: list, ba, fej: bool) -> tuple[float, float]:
    """‖(H_M + H_live) N‖ / ‖H‖ at the current state for N at the linearisation poses and
    N at the current poses (H_live: live residuals, points eliminated)."""
    prob = _full_problem(window, ba)
    ids = [kf.frame_index for kf in window]
    term = PriorTerm.for_window(ba.prior, ids)
    prob.T_fej = fej_poses(ba.prior, ids)
    T_lin = lin_poses(prob, prob.T_cw)  # x0 on the prior's frames, the state elsewhere
    if not fej:
        prob.T_fej = None
    H_live, _ = reduced_data_system(prob, HUBER)
    H = H_live + term.H
    out = []
    for T in (T_lin, prob.T_cw):
        N = gauge_null_space(T)
        N /= np.linalg.norm(N, axis=0)
        out.append(float(np.linalg.norm(H @ N) / np.linalg.norm(H)))
    return out[0], out[1]


def test_fej_keeps_the_gauge_of_prior_plus_live_residuals() -> None:
    kfs = _window(37)
    ba = _ba(kfs, 0.25)
    window = list(kfs)
    ba.marginalize_frame(window, kfs[1])
    window.remove(kfs[1])
    ba.marginalize_points(window, _leaving(kfs[2], 10))
    assert ba.prior.n_frames >= 3
    at_x0 = _combined_null_residual(window, ba, fej=True)
    assert max(at_x0) < 1e-9  # at x0 both views agree
    _move(window, 38)
    fej_lin, _ = _combined_null_residual(window, ba, fej=True)
    plain_lin, plain_cur = _combined_null_residual(window, ba, fej=False)
    assert fej_lin < 1e-9, fej_lin
    # without FEJ the live blocks see the gauge at x, the prior at x0: neither is flat
    assert min(plain_lin, plain_cur) > 1e-5, (plain_lin, plain_cur)


def test_ba_uses_first_estimates_of_prior_frames(monkeypatch: pytest.MonkeyPatch) -> None:
    from flownorm_vo.backend import optimizer

    kfs = _window(39)
    ba = _ba(kfs, 0.25)
    window = list(kfs)
    ba.marginalize_frame(window, kfs[1])
    window.remove(kfs[1])
    _move(window, 40)
    seen = []
    orig = optimizer.solve_step

    def spy(prob, lin, *a, **k):
        seen.append(lin.T_lin.copy())
        return orig(prob, lin, *a, **k)

    monkeypatch.setattr(optimizer, "solve_step", spy)
    res = ba.optimize(window)
    assert res is not None and res.energy_end < res.energy_start
    ids = [kf.frame_index for kf in window]
    for k, fid in enumerate(ba.prior.frame_ids):
        np.testing.assert_array_equal(seen[-1][ids.index(fid)], ba.prior.T_cw0[k])
    ba.settings.fej = False
    seen.clear()
    T_now = np.stack([np.linalg.inv(kf.T_world_cam) for kf in window])
    ba.optimize(window)
    assert np.abs(seen[0] - T_now).max() < 1e-9  # plain: Jacobians at the state


def test_mapper_prune_marginalises_inliers_and_drops_the_rest() -> None:
    from flownorm_vo.backend.mapper import Mapper
    from flownorm_vo.config import MappingConfig
    from flownorm_vo.state import ActivePoints

    kfs = _window(41, F=4)
    ba = _ba(kfs, 0.25)
    mapper = Mapper(MappingConfig(), K, 160, 120, 0)
    mapper.window = list(kfs)
    mapper.ba = ba
    newest = SimpleNamespace(frame_index=99, T_world_cam=kfs[0].T_world_cam.copy(),
                             active=ActivePoints.empty())
    # look sideways: part of the points leave the newest view
    newest.T_world_cam[:3, 3] += [0.6, 0.0, 0.0]
    mapper.window.append(newest)
    n_before = [len(kf.active) for kf in kfs]
    kfs[2].active.idepth[0] = 50.0  # an outlier among the leaving points (if it leaves)
    removed = mapper.prune_out_of_view(newest)
    n_after = [len(kf.active) for kf in kfs]
    assert removed == sum(n_before) - sum(n_after) > 0
    n_map = sum(len(p) for p in mapper.map_points)
    assert 0 < n_map <= removed
    assert ba.prior.n_frames >= 2 and _null_residual(ba) < 1e-9
    # BA off: everything that leaves goes to the map, no prior
    kfs2 = _window(41, F=4)
    mapper2 = Mapper(MappingConfig(bundle_adjustment=False), K, 160, 120, 0)
    mapper2.window = [*kfs2, newest]
    mapper2.ba = _ba(kfs2, 0.25)
    r2 = mapper2.prune_out_of_view(newest)
    assert r2 > 0 and sum(len(p) for p in mapper2.map_points) == r2
    assert mapper2.ba.prior.n_frames == 0


def test_point_prior_at_a_moved_state_has_the_points_gradient_there() -> None:
    """Marginalised off x0: the new prior's gradient at the current state is the old one
    plus the points' weighted (FEJ) gradient there, its Hessian the sum (b − HΔc shift)."""
    from flownorm_vo.backend.marginalize import sub_problem

    kfs = _window(42)
    ba = _ba(kfs, 0.25)
    window = list(kfs)
    ba.marginalize_frame(window, kfs[1])
    window.remove(kfs[1])
    _move(window, 43)
    ids = [kf.frame_index for kf in window]
    old = PriorTerm.for_window(ba.prior, ids)
    T_fej = fej_poses(ba.prior, ids)
    host = kfs[3]
    out = ba.marginalize_points(window, _leaving(host, 10))
    marg = np.flatnonzero(out[host.frame_index])
    assert marg.size >= 5
    new = PriorTerm.for_window(ba.prior, ids)
    prob = _full_problem(window, ba)
    sub = sub_problem(prob, None, _offsets(window)[host.frame_index] + marg)
    sub.T_fej = T_fej
    H_p, b_p = reduced_data_system(sub, HUBER)
    expect_g = old.gradient(prob.T_cw, prob.aff) + 0.25 * b_p
    got_g = new.gradient(prob.T_cw, prob.aff)
    np.testing.assert_allclose(got_g, expect_g, rtol=1e-9, atol=1e-9 * np.abs(expect_g).max())
    np.testing.assert_allclose(new.H, old.H + 0.25 * 0.5 * (H_p + H_p.T), rtol=1e-9,
                               atol=1e-9 * np.abs(new.H).max())
    # and the shift matters: the unshifted gradient would be off by H_p·Δc
    assert np.abs(0.25 * H_p @ old.delta(prob.T_cw, prob.aff)).max() > 1e-3 * np.abs(b_p).max()
