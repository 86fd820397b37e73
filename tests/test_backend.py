"""Window BA: kernels vs numpy twins, Jacobians vs central differences, Hessian and Schur
solve vs the dense system, optimizer convergence, outliers and the gauge."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flownorm_vo.backend import linearize_reference as lin_ref
from flownorm_vo.backend import optimizer_reference as opt_ref
from flownorm_vo.backend.linearize import NF, PAIR_IN, linearize_window, relative_pieces
from flownorm_vo.backend.optimizer import (
    WindowBA,
    frame_system,
    optimize_problem,
    scale_null_vector,
    solve_step,
    step_is_small,
)
from flownorm_vo.backend.schur import point_columns, schur_complement
from flownorm_vo.backend.window import (
    BASettings,
    WindowProblem,
    build_window,
    host_patterns,
    linearize,
    outlier_points,
)
from flownorm_vo.config import MappingConfig
from flownorm_vo.frontend.pyramid import Pyramid
from flownorm_vo.geometry.lie import se3_exp
from flownorm_vo.synth.plane import plane_keyframes

W, H = 160, 120
K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])


def make_window(rng: np.random.Generator, F: int = 3, n_per: int = 25) -> list:
    """Keyframes (SimpleNamespace like state.Keyframe) on the plane scene, ground truth."""
    return plane_keyframes(rng, K, W, H, F, n_per)


def problem(seed: int = 0, F: int = 3, n_per: int = 25) -> tuple[WindowProblem, list]:
    kfs = make_window(np.random.default_rng(seed), F, n_per)
    prob, _ = build_window(kfs, K, energy_th=np.full(F, 1e9))
    # a little brightness change so the affine Jacobians are exercised
    prob.aff[:] = np.array([[0.0, 0.0], [0.05, 3.0], [-0.04, -2.0], [0.02, 1.0]][:F])
    return prob, kfs


@pytest.mark.parametrize("fej", [False, True])
def test_linearize_kernel_matches_numpy_twin(fej: bool) -> None:
    prob, _ = problem(1)
    prob.idepth *= np.random.default_rng(2).uniform(0.95, 1.05, prob.n_points)
    T_lin = prob.T_cw.copy()
    if fej:  # Jacobians at other (first-estimate) poses than the residuals
        rng = np.random.default_rng(3)
        for f in range(prob.n_frames):
            T_lin[f] = se3_exp(np.r_[rng.normal(0, 0.02, 3), rng.normal(0, 0.01, 3)]) @ T_lin[f]
    out = linearize_window(prob.u, prob.v, prob.idepth, prob.host, prob.color, prob.weight,
                           prob.img3, prob.image_indices(), prob.T_cw, prob.aff, prob.energy_th,
                           prob.cam, 9.0, True, T_lin)
    twin = lin_ref.linearize_window(prob, 9.0, T_lin=T_lin if fej else None)
    if fej:  # the Jacobians moved, the residuals (energies, states) did not
        plain = linearize_window(prob.u, prob.v, prob.idepth, prob.host, prob.color,
                                 prob.weight, prob.img3, prob.image_indices(), prob.T_cw,
                                 prob.aff, prob.energy_th, prob.cam, 9.0, True, prob.T_cw)
        assert (plain[0] == out[0]).all()
        np.testing.assert_array_equal(plain[1], out[1])
        assert np.abs(plain[2] - out[2]).max() > 1e-3 * np.abs(plain[2]).max()
        assert np.abs(plain[6] - out[6]).max() > 1e-3 * np.abs(plain[6]).max()
    assert (out[0] == twin[0]).all()
    assert (out[0] == PAIR_IN).sum() > 0.8 * prob.n_points * 2
    for a, b in zip(out[1:], twin[1:], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-6 * (np.abs(b).max() + 1))


@pytest.mark.parametrize("with_jacobians", [True, False])
def test_parallel_kernel_equals_serial_one_bit_for_bit(with_jacobians: bool,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """``linearize_window_parallel`` (point blocks in numba's threads) and the serial kernel
    sum the same blocks in the same order: the same bits, so ``mapping.ba_parallel`` and
    the machine's load never change a result; ``linearize`` takes the serial kernel while
    another thread holds the parallel one or no core is spare."""
    import flownorm_vo.backend.window as window_mod
    from flownorm_vo.backend.linearize import linearize_window_parallel

    prob, _ = problem(5, F=4, n_per=50)
    prob.idepth *= np.random.default_rng(6).uniform(0.95, 1.05, prob.n_points)
    args = (prob.u, prob.v, prob.idepth, prob.host, prob.color, prob.weight, prob.img3,
            prob.image_indices(), prob.T_cw, prob.aff, prob.energy_th, prob.cam, 9.0,
            with_jacobians, prob.T_cw)
    ser = linearize_window(*args)
    par = linearize_window_parallel(*args)
    for a, b in zip(ser, par, strict=True):
        np.testing.assert_array_equal(a, b)
    assert (ser[0] == PAIR_IN).sum() > 100  # the window has real residuals
    calls: list[str] = []
    monkeypatch.setattr(window_mod, "linearize_window_parallel",
                        lambda *a: calls.append("parallel") or linearize_window_parallel(*a))
    monkeypatch.setattr(window_mod, "spare_core", lambda: True)
    lin_p = linearize(prob, 9.0, with_jacobians, parallel=True)
    np.testing.assert_array_equal(lin_p.H_rel, ser[2])
    assert calls == ["parallel"]
    with window_mod._PARALLEL:  # another thread is in the parallel kernel
        lin_s = linearize(prob, 9.0, with_jacobians, parallel=True)
    monkeypatch.setattr(window_mod, "spare_core", lambda: False)  # a busy machine
    lin_b = linearize(prob, 9.0, with_jacobians, parallel=True)
    assert calls == ["parallel"]  # both took the serial kernel
    np.testing.assert_array_equal(lin_s.H_rel, ser[2])
    np.testing.assert_array_equal(lin_b.energy, ser[1])


def test_outlier_threshold_marks_pairs() -> None:
    prob, _ = problem(1)
    prob.aff[:] = 0.0  # the images are rendered without a brightness change
    prob.color[:5] += 80.0  # five points with a wrong host intensity
    prob.energy_th[:] = 512.0
    lin = linearize(prob, 9.0)
    twin_state, _ = lin_ref.pair_states(
        prob, lin_ref.pattern_residuals(prob, prob.T_cw, prob.aff, prob.idepth, 9.0))
    assert (lin.state == twin_state).all()
    drop = outlier_points(lin, prob.idepth, 1)
    assert drop[:5].all() and drop[5:].mean() < 0.1


def test_points_far_closer_than_the_window_are_dropped_whatever_their_residuals() -> None:
    """An inverse depth the BA drove towards the epipole (p6-farwall, skip 4: 1e3 at
    activation, ×10¹⁴ per BA, until the marginalisation's eigen-decomposition overflowed)
    is dropped at 100× the window's median even while its residuals are inliers."""
    prob, _ = problem(2)
    prob.energy_th[:] = 1e9  # every pair an inlier
    lin = linearize(prob, 9.0)
    idepth = prob.idepth.copy()
    med = float(np.median(idepth))
    idepth[0], idepth[1] = 1e4 * med, 50.0 * med
    assert not outlier_points(lin, idepth, 1).any()  # the residual test alone keeps them
    drop = outlier_points(lin, idepth, 1, max_idepth_ratio=100.0)
    assert drop[0] and not drop[1:].any()


def _in_rows(prob: WindowProblem, T_cw, aff, idepth, mask) -> np.ndarray:
    P = lin_ref.pattern_residuals(prob, T_cw, aff, idepth, 9.0)
    return P["r"][mask]


def test_jacobians_match_central_differences() -> None:
    prob, _ = problem(3)
    # planar images I = a·x + b·y + c: bilinear sampling and the pyramid's central-difference
    # gradients are both exact there, so the check is tight
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    for f, (a, b, c) in enumerate([(0.7, -0.4, 60.0), (0.9, 0.5, 40.0), (-0.6, 0.8, 150.0)]):
        prob.img3[f] = np.stack([a * x + b * y + c, np.full_like(x, a), np.full_like(x, b)], -1)
    _, _, J, _Wt, r0 = opt_ref.dense_system(prob, 9.0)
    lin = linearize(prob, 9.0)
    mask = np.repeat((lin.state == PAIR_IN)[..., None], 8, axis=2)
    r_check = _in_rows(prob, prob.T_cw, prob.aff, prob.idepth, mask)
    np.testing.assert_allclose(r_check, r0)
    eps = 1e-5
    F = prob.n_frames
    errs = []
    for f in range(F):
        for i in range(NF):
            def state(sign: float, f: int = f, i: int = i):
                T, aff = prob.T_cw.copy(), prob.aff.copy()
                if i < 6:
                    xi = np.zeros(6)
                    xi[i] = sign * eps
                    T[f] = se3_exp(xi) @ T[f]
                else:
                    aff[f, i - 6] += sign * eps
                return T, aff
            rp = _in_rows(prob, *state(1.0), prob.idepth, mask)
            rm = _in_rows(prob, *state(-1.0), prob.idepth, mask)
            fd = (rp - rm) / (2 * eps)
            an = J[:, NF * f + i]
            errs.append(np.abs(fd - an).max() / (np.abs(an).max() + 1e-9))
    for p in range(0, prob.n_points, 7):
        d = prob.idepth.copy()
        d[p] += eps
        rp = _in_rows(prob, prob.T_cw, prob.aff, d, mask)
        d[p] -= 2 * eps
        rm = _in_rows(prob, prob.T_cw, prob.aff, d, mask)
        fd = (rp - rm) / (2 * eps)
        an = J[:, NF * F + p]
        if np.abs(an).max() > 0:
            errs.append(np.abs(fd - an).max() / np.abs(an).max())
    assert len(errs) > 3 * NF
    assert max(errs) < 2e-4, max(errs)  # float32 image rounding


def test_accumulated_hessian_equals_dense() -> None:
    prob, _ = problem(4)
    lin = linearize(prob, 9.0)
    Hd, bd, *_ = opt_ref.dense_system(prob, 9.0)
    F = prob.n_frames
    nf = NF * F
    H, b, M = frame_system(prob, lin, (0.0, 0.0))
    scale = np.abs(Hd).max()
    np.testing.assert_allclose(H, Hd[:nf, :nf], atol=1e-9 * scale)
    np.testing.assert_allclose(b, bd[:nf], atol=1e-9 * np.abs(bd).max())
    np.testing.assert_allclose(lin.H_dd, np.diag(Hd)[nf:], rtol=1e-9, atol=1e-12 * scale)
    np.testing.assert_allclose(lin.b_d, bd[nf:], rtol=1e-9, atol=1e-9 * np.abs(bd).max())
    col = np.zeros((F, NF))
    for p in range(prob.n_points):
        point_columns(p, prob.host, lin.state, lin.H_fd, M, col)
        np.testing.assert_allclose(col.ravel(), Hd[:nf, nf + p], atol=1e-9 * scale)
    # the point block of the dense system is diagonal (one idepth per point)
    Hpp = Hd[nf:, nf:]
    assert np.abs(Hpp - np.diag(np.diag(Hpp))).max() == 0.0
    # the Schur complement equals the dense one
    S, s = schur_complement(prob.host, lin.state, lin.H_fd, lin.H_dd, lin.b_d, M)
    Hfp = Hd[:nf, nf:]
    np.testing.assert_allclose(S, Hfp @ np.diag(1 / np.diag(Hpp)) @ Hfp.T, atol=1e-9 * scale)
    np.testing.assert_allclose(s, Hfp @ (bd[nf:] / np.diag(Hpp)), atol=1e-9 * np.abs(bd).max())


@pytest.mark.parametrize("lam", [0.0, 0.1])
def test_schur_solve_equals_dense_solve(lam: float) -> None:
    prob, _ = problem(5, F=4)
    prob.idepth *= np.random.default_rng(6).uniform(0.9, 1.1, prob.n_points)
    lin = linearize(prob, 9.0)
    Hd, bd, *_ = opt_ref.dense_system(prob, 9.0)
    prior = (1e4, 1e2)
    n = scale_null_vector(prob.T_cw, prob.anchor)
    w = 1e3 * np.abs(np.diag(Hd)).max()
    x_F, x_d = solve_step(prob, lin, lam, prior, True, scale_weight=w)
    y_F, y_d = opt_ref.dense_step(prob, Hd, bd, lam, prior, n, w)
    np.testing.assert_allclose(x_F, y_F, rtol=1e-6, atol=1e-9 * np.abs(y_F).max())
    np.testing.assert_allclose(x_d, y_d, rtol=1e-6, atol=1e-9 * np.abs(y_d).max())
    a = prob.anchor
    assert np.all(x_F[NF * a:NF * a + NF] == 0.0)  # gauge: the anchor does not move
    assert abs(n @ x_F) < 1e-6 * np.linalg.norm(x_F)  # and the scale does not change


def test_relative_pieces_host_map_is_minus_adjoint() -> None:
    prob, _ = problem(7)
    T_rel, M = relative_pieces(prob.T_cw, prob.aff)
    h, t = 0, 2
    xi = np.random.default_rng(0).normal(0, 1e-6, 6)
    # moving the host by exp(xi) on T_cw moves T_th by exp(M[:6,:6] xi) on the left
    T_new = prob.T_cw[t] @ np.linalg.inv(se3_exp(xi) @ prob.T_cw[h])
    T_lin = se3_exp(M[h, t, :6, :6] @ xi) @ T_rel[h, t]
    np.testing.assert_allclose(T_new, T_lin, atol=1e-11)


def _rot_err(T_a: np.ndarray, T_b: np.ndarray) -> float:
    R = T_a[:3, :3].T @ T_b[:3, :3]
    return float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def test_optimizer_recovers_perturbed_window() -> None:
    rng = np.random.default_rng(8)
    prob, _kfs = problem(8, F=4, n_per=60)
    prob.aff[:] = 0.0
    prob.aff_prior[:] = 0.0
    T_true = prob.T_cw.copy()
    d_true = prob.idepth.copy()
    for f in range(1, 4):
        xi = np.concatenate([rng.normal(0, 0.004, 3), rng.normal(0, 0.004, 3)])
        prob.T_cw[f] = se3_exp(xi) @ prob.T_cw[f]
    prob.idepth *= rng.uniform(0.93, 1.07, prob.n_points)
    rot0 = max(_rot_err(prob.T_cw[f], T_true[f]) for f in range(4))
    derr0 = np.median(np.abs(prob.idepth / d_true - 1))
    settings = BASettings(iterations=20, affine_prior_a=1e6, affine_prior_b=1e4)
    res, _lin = optimize_problem(prob, settings)
    assert res.energy_end < 0.05 * res.energy_start
    assert res.rmse_end < 0.5
    rot1 = max(_rot_err(prob.T_cw[f], T_true[f]) for f in range(4))
    # scale is a gauge: compare inverse depths after the best common factor
    ratio = prob.idepth / d_true
    derr1 = np.median(np.abs(ratio / np.median(ratio) - 1))
    assert rot1 < 0.2 * rot0, (rot0, rot1)
    assert derr1 < 0.2 * derr0, (derr0, derr1)
    np.testing.assert_array_equal(prob.T_cw[0], T_true[0])  # anchor fixed


def test_step_test_is_dso_s_thresholds_on_the_scaled_state() -> None:
    x = np.zeros(2 * NF)
    rho = np.full(10, 0.5)
    assert not step_is_small(x, rho, 0.0)  # off
    assert step_is_small(x, rho, 1.2)
    for i, limit in ((6, 6e-3), (7, 6e-2), (3, 6e-5)):  # a, b, a rotation component
        for f, ok in ((0.9, True), (1.1, False)):
            y = x.copy()
            y[i] = y[NF + i] = f * limit
            assert step_is_small(y, rho, 1.2) is ok, (i, f)
    y = x.copy()
    y[0] = y[NF] = 1e-4  # translation × mean inverse depth: 5e-5 > 3e-5, 1e-4 · 0.2 below
    assert not step_is_small(y, rho, 1.2) and step_is_small(y, np.full(10, 0.2), 1.2)
    assert step_is_small(y, rho, 2.4)  # the factor scales every threshold


def test_step_stop_ends_the_ba_early_at_the_same_optimum() -> None:
    def run(stop: float) -> tuple[int, np.ndarray]:
        rng = np.random.default_rng(8)
        prob, _ = problem(8, F=4, n_per=60)
        prob.aff[:] = 0.0
        prob.aff_prior[:] = 0.0
        for f in range(1, 4):
            xi = np.concatenate([rng.normal(0, 0.004, 3), rng.normal(0, 0.004, 3)])
            prob.T_cw[f] = se3_exp(xi) @ prob.T_cw[f]
        prob.idepth *= rng.uniform(0.93, 1.07, prob.n_points)
        settings = BASettings(iterations=30, affine_prior_a=1e6, affine_prior_b=1e4,
                              step_stop=stop)
        res, _ = optimize_problem(prob, settings)
        return res.iterations, prob.T_cw

    n_full, T_full = run(0.0)
    n_stop, T_stop = run(1.2)
    assert n_stop <= n_full
    dt = max(float(np.linalg.norm(T_stop[f][:3, 3] - T_full[f][:3, 3])) for f in range(4))
    assert dt < 1e-4, dt
    assert run(1e4)[0] == 1  # thresholds × 10⁴: the first accepted step already passes


def test_window_ba_writes_back_and_drops_outliers() -> None:
    kfs = make_window(np.random.default_rng(9), F=3, n_per=40)
    for kf in kfs[1:]:  # noisy inverse depths, three impossible points in keyframe 1
        kf.active.idepth = kf.active.idepth * 1.03
    kfs[1].active.idepth[:3] = 8.0  # far too close: photometrically inconsistent
    cfg = MappingConfig(ba_affine_prior_a=1e6, ba_affine_prior_b=1e4)
    ba = WindowBA(cfg, K)
    n_before = sum(len(kf.active) for kf in kfs)
    res = ba.optimize(kfs)
    assert res is not None and res.accepted >= 1
    assert res.rmse_end < res.rmse_start
    assert res.removed >= 3
    assert sum(len(kf.active) for kf in kfs) == n_before - res.removed
    assert not np.any(kfs[1].active.idepth > 4.0)  # the impossible points are gone
    assert set(ba.energy_th) == {kf.frame_index for kf in kfs}


def test_window_ba_pins_brightness_to_the_exposure_prior() -> None:
    """Known exposures (``Keyframe.affine_prior``): the BA pulls every keyframe's (A, B) to
    (log t/t₀, 0) with DSO's stiff weights, whatever the tracker handed it; without them
    the tracked values stay the prior means (weak weights)."""
    true_aff = np.array([[0.0, 0.0], [0.2, 0.0], [-0.15, 0.0]])
    drifted = np.array([[0.0, 0.0], [0.35, -12.0], [-0.4, 20.0]])  # tracker drift along A/B
    out = {}
    for with_prior in (True, False):
        kfs = make_window(np.random.default_rng(11), F=3, n_per=40)
        for f, kf in enumerate(kfs):
            img = np.exp(true_aff[f, 0]) * kf.pyramid.images[0]  # exposure t_f/t_0
            kf.pyramid = Pyramid(np.ascontiguousarray(img, np.float32), K)
            kf.affine = drifted[f].copy()
            kf.affine_prior = true_aff[f].copy() if with_prior else None
        ba = WindowBA(MappingConfig(), K)
        assert ba.affine_weights(kfs) == ((1e12, 1e8) if with_prior else (1e8, 1e5))
        ba.optimize(kfs)
        out[with_prior] = np.stack([kf.affine for kf in kfs])
    np.testing.assert_allclose(out[True], true_aff, atol=1e-3)
    # tracked values as prior means: the drift is not undone
    assert np.abs(out[False] - true_aff)[:, 1].max() > 5.0


def test_host_patterns_flag_border_points() -> None:
    kfs = make_window(np.random.default_rng(10), F=1, n_per=3)
    _c, w, valid = host_patterns(kfs[0].pyramid, np.array([1.0, 50.0]), np.array([50.0, 50.0]))
    assert not valid[0] and valid[1]
    assert np.all((w[1] > 0) & (w[1] <= 1))


@pytest.mark.slow
def test_vo_with_ba_beats_vo_without_on_rendered_sequence(tmp_path: Path) -> None:
    """End to end: the hand-held room (seed 1, 120 frames); BA must cut the ATE by ≥ 30 %."""
    from flownorm_vo.config import load_config
    from flownorm_vo.run import run_sequence
    from flownorm_vo.synth import load_preset, render_sequence

    seq = tmp_path / "seq"
    render_sequence(load_preset("handheld_room"), seq, frames=120, seed=1)
    ate = {}
    for ba in (False, True):
        cfg = load_config(None, ["method=dso", f"mapping.bundle_adjustment={str(ba).lower()}"])
        summary = run_sequence(seq, cfg, tmp_path / f"out_{ba}", progress=False)
        ate[ba] = summary["metrics"]["ate_percent"]
    assert ate[True] < 0.7 * ate[False], ate


def test_window_ba_reports_the_scale_change_it_makes() -> None:
    """``OptimizeResult.depth_ratio`` is the median depth after / before of the surviving
    points: ~1 when the window's depths were right, and it follows a BA that rescales
    them; ``scale_drift_summary`` multiplies the per-keyframe ratios."""
    from flownorm_vo.backend.mapper import scale_drift_summary

    kfs = make_window(np.random.default_rng(12), F=3, n_per=40)
    res = WindowBA(MappingConfig(), K).optimize(kfs)
    assert res is not None and abs(res.depth_ratio - 1.0) < 0.01
    kfs = make_window(np.random.default_rng(12), F=3, n_per=40)
    for kf in kfs:  # the idepths of the window's points are at 80 %
        kf.active.idepth = kf.active.idepth * 0.8
    res = WindowBA(MappingConfig(ba_iterations=20), K).optimize(kfs)
    assert res is not None and res.depth_ratio < 0.9  # depths shrank back towards truth
    s = scale_drift_summary([(10, 1.0), (20, 0.5), (30, 1.5)])
    assert s["per_keyframe"][-1] == [30, 1.5, 0.75]
    assert (s["cumulative_min"], s["cumulative_max"], s["largest_step"]) == (0.5, 1.0, 2.0)


def test_img3_stack_copies_each_keyframe_image_once() -> None:
    """The window's images live in one buffer: a pyramid's image is copied in when first
    asked for and kept while one of the last two requests names it; problems index it."""
    from types import SimpleNamespace

    from flownorm_vo.backend.window import Img3Stack

    rng = np.random.default_rng(3)
    pyrs = [SimpleNamespace(img3=[rng.random((6, 8, 3), dtype=np.float32)]) for _ in range(7)]
    cache = Img3Stack()

    def check(buf: np.ndarray, index: np.ndarray, asked: list) -> None:
        assert len(set(index.tolist())) == len(asked)
        for k, p in zip(index, asked, strict=True):
            assert np.array_equal(buf[k], p.img3[0])

    buf, idx = cache.get(pyrs[:3])
    check(buf, idx, pyrs[:3])
    buf[idx[0]] += 1.0  # marks the copy: a later request of pyrs[0] must not copy again
    buf2, idx2 = cache.get([pyrs[2], pyrs[0]])  # a subset in another order: no copies
    assert buf2 is buf and idx2.tolist() == [idx[2], idx[0]]
    assert np.array_equal(buf[idx[0]], pyrs[0].img3[0] + 1.0)
    buf3, idx3 = cache.get([pyrs[0], pyrs[2], pyrs[3]])  # pyrs[1] in neither of the last
    assert idx3.tolist() == [idx[0], idx[2], idx[1]]  # two requests: its entry is reused
    check(buf3, idx3[2:], pyrs[3:4])
    buf4, idx4 = cache.get(pyrs[2:7])  # more than the buffer holds: it grows, keeping all
    check(buf4, idx4, pyrs[2:7])
    assert idx4[:2].tolist() == [idx[2], idx[1]] and buf4.shape[0] >= 6
    assert np.array_equal(buf4[idx[0]], pyrs[0].img3[0] + 1.0)  # pyrs[0]: last request
    big = [SimpleNamespace(img3=[np.ones((4, 5, 3), np.float32)])]
    buf5, idx5 = cache.get(big)  # another image size starts afresh
    check(buf5, idx5, big)


def _occluded_window(seed: int = 4, n_occluded: int = 5) -> list:
    """A 4-keyframe plane window where the first ``n_occluded`` points of keyframe 0 are
    covered by a bright block in the two newest keyframes (visible in keyframe 1)."""
    from flownorm_vo.geometry.transforms import reproject

    kfs = make_window(np.random.default_rng(seed), F=4, n_per=40)
    a = kfs[0].active
    Kinv = np.linalg.inv(K)
    for kf in kfs[2:]:
        u, v, _ = reproject(Kinv, K, a.u[:n_occluded], a.v[:n_occluded], a.idepth[:n_occluded],
                            np.linalg.inv(kf.T_world_cam) @ kfs[0].T_world_cam)
        img = kf.pyramid.images[0].copy()
        for x, y in zip(np.round(u).astype(int), np.round(v).astype(int), strict=True):
            img[max(y - 4, 0):y + 5, max(x - 4, 0):x + 5] = 255.0
        kf.pyramid = Pyramid(img, K)
    return kfs


def test_points_outliers_in_the_two_newest_keyframes_are_stale_and_not_tracked() -> None:
    """DSO's isOOB and makeCoarseDepthL0: a point whose residuals into the two newest
    keyframes are outliers leaves; only points IN in the newest go into the tracking
    reference. Here five points are occluded in keyframes 2 and 3 but seen in 1."""
    kfs = _occluded_window()
    ba = WindowBA(MappingConfig(ba_affine_prior_a=1e6, ba_affine_prior_b=1e4), K)
    res = ba.optimize(kfs)
    assert res is not None
    assert [m.size for m in res.stale] == [len(kf.active) for kf in kfs]
    assert res.stale[0][:5].all()  # seen (IN) in keyframe 1, so the BA alone keeps them
    assert len(kfs[0].active) == 40  # none dropped by the BA: the mask rows are the same points
    assert not res.in_newest[0][:5].any()
    others = np.concatenate([res.stale[0][5:], *res.stale[1:]])
    assert others.mean() < 0.05
    # points of the two newest keyframes' hosts are never stale (no two pairs to judge)
    assert not res.stale[2].any() and not res.stale[3].any()
    assert np.concatenate([res.in_newest[0][5:], *res.in_newest[1:3]]).mean() > 0.7
    assert res.in_newest[3].all()  # the newest keyframe's own points


def test_mapper_tracks_against_newest_inliers_and_removes_stale_points() -> None:
    from flownorm_vo.backend.mapper import Mapper

    for flags in [(True, True), (False, False)]:
        cfg = MappingConfig(ba_affine_prior_a=1e6, ba_affine_prior_b=1e4,
                            reference_inliers=flags[0], ba_drop_stale=flags[1])
        m = Mapper(cfg, K, W, H, seed=0)
        m.window = _occluded_window()
        a = m.window[0].active
        occluded = {(float(x), float(y)) for x, y in zip(a.u[:5], a.v[:5], strict=True)}
        m.optimize()
        a = m.window[0].active
        kept = {(float(x), float(y)) for x, y in zip(a.u, a.v, strict=True)}
        occluded_left = not (occluded & kept)
        assert occluded_left == flags[1]
        n_all = len(m.project_active_into(m.window[-1])[0])
        n_ref = len(m.reference_points(m.window[-1])[0])
        assert (n_ref < n_all) == flags[0]
