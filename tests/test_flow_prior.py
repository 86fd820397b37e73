"""Motion prior: cell inverse depths, the prior flow, and DIS seeded by it."""

from __future__ import annotations

import numpy as np
import pytest

from flownorm_vo.flow import prior_reference as prior_ref
from flownorm_vo.flow.base import FlowField
from flownorm_vo.flow.dis import DisFlowSource
from flownorm_vo.flow.prior import (
    MotionPrior,
    cell_idepth,
    prior_flow,
)
from flownorm_vo.flow.worker import FlowWorker
from flownorm_vo.synth.plane import pose, texture, warp_plane

W, H = 320, 240
K = np.array([[240.0, 0.0, 159.5], [0.0, 240.0, 119.5], [0.0, 0.0, 1.0]])
N_PLANE = np.array([0.0, 0.0, 1.0])  # fronto-parallel plane z = 2 in the host frame
D_PLANE = 2.0


def _plane_flow(T: np.ndarray) -> np.ndarray:
    """Exact host→target flow (H, W, 2) of the plane z = D_PLANE."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    X = np.stack([(xs - K[0, 2]) / K[0, 0] * D_PLANE, (ys - K[1, 2]) / K[1, 1] * D_PLANE,
                  np.full_like(xs, D_PLANE)], -1) @ T[:3, :3].T + T[:3, 3]
    u = K[0, 0] * X[..., 0] / X[..., 2] + K[0, 2]
    v = K[1, 1] * X[..., 1] / X[..., 2] + K[1, 2]
    return np.stack([u - xs, v - ys], -1)


def _points(rng: np.random.Generator, n: int = 400) -> tuple[np.ndarray, ...]:
    u = rng.uniform(0, W - 1, n)
    v = rng.uniform(0, H - 1, n)
    return u, v, np.full(n, 1.0 / D_PLANE)


def test_cell_idepth_matches_twin_and_fills_holes() -> None:
    rng = np.random.default_rng(0)
    u = rng.uniform(0, 100, 30)  # the right part of the image has no points at all
    v = rng.uniform(0, H - 1, 30)
    d = rng.uniform(0.2, 1.0, 30)
    d[3] = np.nan
    d[4] = -1.0  # ignored
    a = cell_idepth(u, v, d, (W, H), (20, 15))
    b = prior_ref.cell_idepth(u, v, d, (W, H), (20, 15))
    np.testing.assert_allclose(a, b, rtol=1e-12)
    assert np.all(np.isfinite(a)) and a.min() >= 0.2 and a.max() <= 1.0


def test_cell_idepth_without_points_raises() -> None:
    with pytest.raises(ValueError, match="positive inverse depth"):
        cell_idepth(np.array([1.0]), np.array([1.0]), np.array([-1.0]), (W, H), (4, 3))


def test_prior_flow_is_the_exact_flow_of_a_plane_and_matches_twin() -> None:
    T = pose((0.1, -0.05, 0.2), (2.0, -3.0, 1.0))
    u, v, d = _points(np.random.default_rng(1))
    cmap = cell_idepth(u, v, d, (W, H), (20, 15))
    for grid in ((W, H), (160, 120)):
        got = prior_flow(cmap, T, K, (W, H), grid)
        np.testing.assert_allclose(got, prior_ref.prior_flow(cmap, T, K, (W, H), grid), atol=1e-4)
    np.testing.assert_allclose(prior_flow(cmap, T, K, (W, H), (W, H)), _plane_flow(T),
                               atol=1e-3)
    # a half-size grid carries half-size vectors of the same motion
    half = prior_flow(cmap, T, K, (W, H), (160, 120))
    np.testing.assert_allclose(half[60, 80] * 2.0, _plane_flow(T)[120, 160] + 0.0, atol=0.6)


def test_motion_prior_lets_dis_find_a_large_displacement() -> None:
    """60 px of motion on a 320×240 grid: DIS alone fails, seeded by a 1.5° wrong
    prediction (7 px off) it is sub-pixel almost everywhere."""
    host = texture(W, H, seed=3)
    T = pose((0.0, 0.0, 0.0), (0.0, 14.0, 0.0))  # ~60 px of horizontal flow
    target = warp_plane(host, K, N_PLANE, D_PLANE, T)
    gt = _plane_flow(T)
    inner = (slice(30, H - 30), slice(60, W - 60))
    dis = DisFlowSource(preset="medium", working_size=None, sigma=2.0)
    plain = dis.predict(host, target).flow
    T_pred = pose((0.0, 0.0, 0.0), (0.5, 12.5, 0.3))
    u, v, d = _points(np.random.default_rng(2))
    prior = MotionPrior(u, v, d, T_pred, K, (W, H), cell_px=16)
    seeded = dis.predict(host, target, prior=prior).flow
    e_plain = np.linalg.norm(plain - gt, axis=2)[inner]
    e_seeded = np.linalg.norm(seeded - gt, axis=2)[inner]
    e_prior = np.linalg.norm(prior.on_grid(W, H) - gt, axis=2)[inner]
    assert np.median(e_prior) > 3.0  # the prediction alone is several px off
    assert np.median(e_plain) > 10.0  # DIS alone does not reach it
    assert np.median(e_seeded) < 0.3 and np.percentile(e_seeded, 90) < 1.0


class _PriorSource:
    """predict(host, target, prior): records the prior it got."""

    sigma = 1.0

    def __init__(self) -> None:
        self.priors: list[object] = []

    def predict(self, host: np.ndarray, target: np.ndarray, prior: object = None) -> FlowField:
        self.priors.append(prior)
        return FlowField(np.zeros((4, 4, 2), np.float32), 1.0, "fake")


class _PlainSource:
    sigma = 1.0

    def predict(self, host: np.ndarray, target: np.ndarray) -> FlowField:
        return FlowField(np.ones((4, 4, 2), np.float32), 1.0, "plain")


def test_worker_hands_the_prior_to_sources_that_take_one() -> None:
    img = np.zeros((8, 8), np.float32)
    src = _PriorSource()
    with FlowWorker(src, budget_ms=5000) as w:
        w.wait(w.submit(0, img, None))
        w.promote(0)
        marker = object()
        assert w.wait(w.submit(1, img, 0, prior=marker)) is not None
        w.wait(w.submit(2, img, 0))
    assert src.priors == [marker, None]
    with FlowWorker(_PlainSource(), budget_ms=5000) as w:  # no prior parameter: not passed
        w.wait(w.submit(0, img, None))
        w.promote(0)
        f = w.wait(w.submit(1, img, 0, prior=object()))
        assert f is not None and f.source == "plain"


def test_shift_search_recovers_a_large_rotation_without_prior() -> None:
    """No prior (an initialisation): phase correlation supplies the start DIS lacks; on
    small motion the search keeps DIS's own flow (it has the lower warp error)."""
    host = texture(W, H, seed=4)
    inner = (slice(30, H - 30), slice(60, W - 60))
    plain = DisFlowSource(preset="medium", working_size=None, sigma=2.0)
    search = DisFlowSource(preset="medium", working_size=None, sigma=2.0, shift_search=True)
    for yaw_deg, bound in ((14.0, 0.3), (1.0, 0.1)):
        T = pose((0.0, 0.0, 0.0), (0.0, yaw_deg, 0.0))
        target = warp_plane(host, K, N_PLANE, D_PLANE, T)
        gt = _plane_flow(T)
        e_search = np.linalg.norm(search.predict(host, target).flow - gt, axis=2)[inner]
        e_plain = np.linalg.norm(plain.predict(host, target).flow - gt, axis=2)[inner]
        assert np.median(e_search) < bound
        if yaw_deg > 10:
            assert np.median(e_plain) > 10.0
        else:
            assert np.median(e_search) <= np.median(e_plain) + 0.05


def test_warp_error_is_zero_for_the_true_flow_and_inf_when_it_leaves_the_image() -> None:
    from flownorm_vo.flow.dis import warp_error

    host = texture(W, H, seed=5)
    T = pose((0.0, 0.0, 0.0), (0.0, 3.0, 0.0))
    target = warp_plane(host, K, N_PLANE, D_PLANE, T)
    gt = _plane_flow(T).astype(np.float32)
    assert warp_error(host, target, gt) < 1.0 < warp_error(host, target, np.zeros_like(gt))
    assert warp_error(host, target, gt + np.float32(1e4)) == np.inf


def test_a_wrong_prior_falls_back_to_dis_from_zero() -> None:
    """Small true motion, prediction 20° off: the seeded flows are poor (high warp error),
    DIS from zero is right and is returned; without the fallback it is not."""
    host = texture(W, H, seed=6)
    T = pose((0.0, 0.0, 0.0), (0.0, 2.0, 0.0))
    target = warp_plane(host, K, N_PLANE, D_PLANE, T)
    gt = _plane_flow(T)
    inner = (slice(30, H - 30), slice(60, W - 60))
    u, v, d = _points(np.random.default_rng(7))
    prior = MotionPrior(u, v, d, pose((0.3, 0.0, 0.0), (15.0, -12.0, 5.0)), K, (W, H))
    on = DisFlowSource(preset="medium", working_size=None, sigma=2.0, shift_search=True)
    off = DisFlowSource(preset="medium", working_size=None, sigma=2.0, shift_search=True,
                        zero_fallback=False)
    e_on = np.linalg.norm(on.predict(host, target, prior=prior).flow - gt, axis=2)[inner]
    e_off = np.linalg.norm(off.predict(host, target, prior=prior).flow - gt, axis=2)[inner]
    assert np.median(e_on) < 0.2
    assert np.median(e_off) > 1.0
