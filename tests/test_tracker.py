"""Coarse tracker ladder on a synthetic textured plane (seeded, 640×480, 4 levels)."""

from __future__ import annotations

import numpy as np
import pytest

from flownorm_vo.errors import ConfigError
from flownorm_vo.frontend.pyramid import Pyramid
from flownorm_vo.frontend.tracker import CoarseTracker, TrackerConfig
from flownorm_vo.geometry.lie import se3_inverse, se3_log
from flownorm_vo.kernels import photometric as ph
from flownorm_vo.synth.plane import (
    K640,
    OracleFlow,
    plane_idepth,
    pose,
    select_points,
    texture,
    warp_plane,
)

PLANE_N = np.array([0.0, -0.2, 1.0]) / np.linalg.norm([0.0, -0.2, 1.0])
PLANE_D = 2.0
ZERO_AFF = (0.0, 0.0)


@pytest.fixture(scope="module")
def scene():
    host = texture(640, 480, seed=0)
    P = Pyramid(host, K640)
    u, v = select_points(P.grad_sq[0])
    idepth = plane_idepth(K640, PLANE_N, PLANE_D, u, v)
    return host, P, u, v, idepth


def make_tracker(scene, config=None, impl="numba") -> CoarseTracker:
    _, P, u, v, idepth = scene
    tr = CoarseTracker(config, impl=impl)
    tr.set_reference(P, u, v, idepth)
    return tr


def target(scene, T: np.ndarray) -> Pyramid:
    return Pyramid(warp_plane(scene[0], K640, PLANE_N, PLANE_D, T), K640)


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error, rotation error in degrees) of T_est·T_true⁻¹."""
    xi = se3_log(np.ascontiguousarray(T_est @ se3_inverse(T_true)))
    return float(np.linalg.norm(xi[:3])), float(np.rad2deg(np.linalg.norm(xi[3:])))


def test_reference_point_sets_follow_makecoarsedepth(scene) -> None:
    tr = make_tracker(scene)
    counts = [len(p) for p in tr.points]
    n_in = len(scene[2])
    assert tr.host is not None and len(counts) == 4
    assert counts[0] > 3 * n_in  # diagonal dilation adds up to 4 neighbours per point
    assert counts[3] <= 80 * 60
    # weighted mean inverse depth of a plane stays on the plane (level-l pixel centres)
    for lvl in (0, 3):
        p = tr.points[lvl]
        s = 2.0**lvl
        u0, v0 = (p[:, 0] + 0.5) * s - 0.5, (p[:, 1] + 0.5) * s - 0.5
        true = plane_idepth(K640, PLANE_N, PLANE_D, u0, v0)
        assert np.median(np.abs(p[:, 2] / true - 1)) < 0.01
    # invalid depths are dropped
    _, P, u, v, idepth = scene
    bad = idepth.copy()
    bad[::2] = np.nan
    tr2 = CoarseTracker()
    tr2.set_reference(P, u, v, bad)
    assert len(tr2.points[0]) < 0.7 * counts[0]


def test_identity_on_the_same_image_gives_zero_residual(scene) -> None:
    tr = make_tracker(scene)
    res = tr.track(scene[1], [(np.eye(4), ZERO_AFF)])
    assert res.success
    assert np.all(res.rmse < 1e-6)
    np.testing.assert_allclose(res.T_target_host, np.eye(4), atol=1e-9)
    assert res.inlier_fraction > 0.99
    assert res.flow_t == pytest.approx(0.0, abs=1e-12)


def test_ground_truth_pose_gives_near_zero_residual(scene) -> None:
    T = pose((0.05, -0.02, 0.03), (1.0, -2.0, 0.5))
    Q = target(scene, T)
    tr = make_tracker(scene)
    at_truth = tr.track(Q, [(T, ZERO_AFF)])
    at_identity = tr.track(Q, [(np.eye(4), ZERO_AFF)], )
    buf = np.empty((len(tr.points[0]), ph.NBUF))
    st = ph.warp_residuals(tr.points[0], Q.img3[0], Q.cam(0), np.eye(4), np.zeros(2),
                           1e9, 9.0, False, buf)
    rmse_identity_pose = np.sqrt(st[ph.S_ENERGY] / st[ph.S_COUNT])
    assert at_truth.success and at_identity.success
    # only the resampling of the rendered target remains (texture std ≈ 50)
    assert at_truth.rmse[0] < 1.5 < 0.1 * rmse_identity_pose
    et, er = pose_error(at_truth.T_target_host, T)
    assert et < 2e-4 and er < 0.01


def test_small_motion_recovered_from_identity(scene) -> None:
    T = pose((0.04, 0.015, -0.03), (0.8, -1.5, 0.4))
    Q = target(scene, T)
    tr = make_tracker(scene)
    res = tr.track(Q, [(np.eye(4), ZERO_AFF)])
    assert res.success and res.trial_index == 0
    et, er = pose_error(res.T_target_host, T)
    assert er < 0.1 and et < 0.002
    assert abs(res.affine[0]) < 0.03 and abs(res.affine[1]) < 3.0  # nothing to explain
    assert res.flow_rt > 0 and res.flow_t > 0
    assert res.iterations[3] > 0 and all(k >= 1 for k in res.iterations)


def test_affine_brightness_recovered(scene) -> None:
    T = pose((0.02, 0.0, 0.0), (0.0, 0.5, 0.0))
    host = scene[0]
    tgt = np.exp(0.2) * warp_plane(host, K640, PLANE_N, PLANE_D, T) - 15.0
    Q = Pyramid(tgt.astype(np.float32), K640)
    res = make_tracker(scene).track(Q, [(np.eye(4), ZERO_AFF)])
    assert res.success
    assert abs(res.affine[0] - 0.2) < 0.02 and abs(res.affine[1] + 15.0) < 3.0
    et, er = pose_error(res.T_target_host, T)
    assert er < 0.1 and et < 0.002


def test_trial_queue_keeps_the_best_try(scene) -> None:
    T = pose((0.04, 0.0, 0.0), (0.0, 1.0, 0.0))
    Q = target(scene, T)
    tr = make_tracker(scene)
    tries = [
        (pose((0.0, 0.0, 0.0), (0.0, 12.0, 0.0)), ZERO_AFF),  # far off: fails
        (np.eye(4), ZERO_AFF),
        (pose((0.02, 0.0, 0.0), (0.0, 0.5, 0.0)), ZERO_AFF),
        (T, ZERO_AFF),
    ]
    singles = [tr.track(Q, [t]) for t in tries]
    assert not singles[0].success
    rmse0 = [s.rmse[0] if s.success else np.inf for s in singles]
    res = tr.track(Q, tries)
    assert res.success and res.trials_run == 4
    # the winner has the lowest level-0 RMSE among tries that were allowed to finish
    assert res.trial_index in (1, 2, 3)
    assert res.rmse[0] == pytest.approx(min(rmse0[1:]), rel=1e-3, abs=1e-6)
    assert res.achieved_rmse[0] == pytest.approx(res.rmse[0])
    # with a reference RMSE the queue stops at the first good enough try
    early = tr.track(Q, tries, reference_rmse=100.0)
    assert early.trials_run == 2 and early.trial_index == 1
    # a queue of only failing tries reports failure with NaN indicators
    bad = tr.track(Q, tries[:1])
    assert not bad.success and np.isnan(bad.flow_rt) and bad.trial_index == -1


def test_numpy_backend_gives_the_same_track(scene) -> None:
    T = pose((0.03, 0.01, 0.0), (0.5, -1.0, 0.0))
    Q = target(scene, T)
    a = make_tracker(scene).track(Q, [(np.eye(4), ZERO_AFF)])
    b = make_tracker(scene, impl="numpy").track(Q, [(np.eye(4), ZERO_AFF)])
    assert a.iterations == b.iterations
    np.testing.assert_allclose(a.T_target_host, b.T_target_host, atol=1e-8)
    np.testing.assert_allclose(a.rmse, b.rmse, rtol=1e-6)


def test_flownorm_converges_where_plain_fails(scene) -> None:
    # 40 px at level 0 (5 px at 80×60) from identity: the plain tracker drifts into an
    # affine-brightness explosion; FlowNorm with a flow that is biased by ~2.5 px and has
    # σ = 1 px brings it to the photometric optimum (not to the biased flow).
    T = pose((0.2, 0.06, 0.0), (0.0, 0.0, 0.0))
    Q = target(scene, T)
    flow = OracleFlow(K640, PLANE_N, PLANE_D, T, sigma=1.0, bias=(2.0, -1.5))
    tr = make_tracker(scene)
    plain = tr.track(Q, [(np.eye(4), ZERO_AFF)])
    with_flow = tr.track(Q, [(np.eye(4), ZERO_AFF)], flow=flow)
    assert with_flow.flownorm_used and not plain.flownorm_used
    et_plain, _ = pose_error(plain.T_target_host, T)
    assert not plain.success or et_plain > 0.05
    assert with_flow.success
    et, er = pose_error(with_flow.T_target_host, T)
    assert et < 0.002 and er < 0.1
    # the paper's literal printed cases do not widen the basin (test-only switch)
    tr.flow_mode = ph.FLOW_LITERAL
    literal = tr.track(Q, [(np.eye(4), ZERO_AFF)], flow=flow)
    et_lit, _ = pose_error(literal.T_target_host, T)
    assert not literal.success or et_lit > 0.05
    # FlowNorm on zero levels is the plain tracker
    off = make_tracker(scene, TrackerConfig(flownorm_levels=0)).track(
        Q, [(np.eye(4), ZERO_AFF)], flow=flow)
    assert off.success == plain.success and not off.flownorm_used


def test_flownorm_fallback_runs_the_plain_ladder_and_keeps_the_better_fit(scene) -> None:
    # when FlowNorm's ladder ends above retrack_threshold × the reference RMSE, the plain
    # ladder runs too and the lower level-0 RMSE wins (p1-slowturn at skip 4: FlowNorm
    # picked a 9.2 fit where the plain ladder had 5.2, docs/precision.md)
    T = pose((0.01, 0.0, 0.0), (0.0, 0.3, 0.0))
    Q = target(scene, T)
    tries = [(np.eye(4), ZERO_AFF)]
    plain = make_tracker(scene).track(Q, tries)
    flow = OracleFlow(K640, PLANE_N, PLANE_D, T, sigma=1.0, bias=(1.0, 0.0))
    tiny = 0.01 * plain.rmse[0]  # a reference no fit reaches: the fallback always runs
    fn = make_tracker(scene, TrackerConfig(flownorm_fallback=False)).track(
        Q, tries, flow=flow, reference_rmse=tiny)
    both = make_tracker(scene).track(Q, tries, flow=flow, reference_rmse=tiny)
    assert fn.flownorm_used and fn.trials_run == 1
    assert both.trials_run == 2
    assert both.rmse[0] == pytest.approx(min(fn.rmse[0], plain.rmse[0]), rel=1e-9)
    assert both.flownorm_used == (fn.rmse[0] <= plain.rmse[0])
    # where only FlowNorm converges (40 px, as above) its fit is kept
    T2 = pose((0.2, 0.06, 0.0), (0.0, 0.0, 0.0))
    Q2 = target(scene, T2)
    flow2 = OracleFlow(K640, PLANE_N, PLANE_D, T2, sigma=1.0, bias=(2.0, -1.5))
    wide = make_tracker(scene).track(Q2, tries, flow=flow2, reference_rmse=0.01)
    assert wide.success and wide.flownorm_used and wide.trials_run == 2
    et, er = pose_error(wide.T_target_host, T2)
    assert et < 0.002 and er < 0.1
    # a good enough FlowNorm fit: no second ladder
    ok = make_tracker(scene).track(Q, tries, flow=flow, reference_rmse=10 * plain.rmse[0])
    assert ok.flownorm_used and ok.trials_run == 1


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="huber_threshold"):
        TrackerConfig(huber_threshold=-1.0)
    with pytest.raises(ConfigError, match="flownorm_levels"):
        TrackerConfig(flownorm_levels=-1)
    with pytest.raises(ConfigError, match="cutoff_threshold"):
        TrackerConfig(cutoff_threshold=float("nan"))
    assert TrackerConfig().max_iterations == (10, 20, 50, 50, 50)


def test_flownorm_with_a_flowfield_at_network_resolution(scene) -> None:
    from flownorm_vo.flow.base import FlowField

    T = pose((0.2, 0.06, 0.0), (0.0, 0.0, 0.0))
    oracle = OracleFlow(K640, PLANE_N, PLANE_D, T)
    yy, xx = np.mgrid[0:120, 0:160].astype(np.float64)
    fu, fv = oracle.positions_at_level(xx.ravel(), yy.ravel(), 2, (640, 480))
    vec = np.stack([fu - xx.ravel(), fv - yy.ravel()], axis=1).reshape(120, 160, 2)
    field = FlowField(flow=vec.astype(np.float32), sigma=0.5, source="oracle")
    res = make_tracker(scene).track(target(scene, T), [(np.eye(4), ZERO_AFF)], flow=field)
    assert res.success and res.flownorm_used
    et, er = pose_error(res.T_target_host, T)
    assert et < 0.002 and er < 0.1


def test_invalid_flow_leaves_residuals_alone(scene) -> None:
    """Filled-in vectors the source marks invalid must not steer FlowNorm (regression: a
    start at the true pose ran away in brightness when occluded flow was filled)."""
    from flownorm_vo.flow.base import FlowField
    from flownorm_vo.flow.oracle import flow_from_homography

    T = pose((0.05, 0.0, 0.0), (0.0, 2.0, 0.0))
    tgt = target(scene, T)
    Kinv = np.linalg.inv(K640)
    H = K640 @ (T[:3, :3] + np.outer(T[:3, 3], PLANE_N) / PLANE_D) @ Kinv
    flow, valid = flow_from_homography(H, 640, 480)
    rng = np.random.default_rng(3)
    valid = valid.copy()
    valid[:, :320] = False  # half the field "occluded" ...
    flow = flow.copy()
    flow[~valid] = rng.normal(0.0, 40.0, size=(int((~valid).sum()), 2))  # ... and filled badly
    field = FlowField(flow=flow.astype(np.float32), sigma=0.5, source="test", valid=valid)
    tr = make_tracker(scene)
    plain = tr.track(tgt, [(T, ZERO_AFF)])
    fn = tr.track(tgt, [(T, ZERO_AFF)], flow=field)
    assert plain.success and fn.success
    np.testing.assert_allclose(fn.affine, plain.affine, atol=0.02)
    assert pose_error(fn.T_target_host, T)[1] < 0.05
    # the same garbage marked valid does pull the solution around: the mask matters
    bad = FlowField(flow=flow.astype(np.float32), sigma=0.5, source="test")
    us, vs = bad.positions_at_level(tr.points[3][:, 0], tr.points[3][:, 1], 3, (640, 480))
    assert np.isfinite(us).all() and np.isfinite(vs).all()
    us2, _ = field.positions_at_level(tr.points[3][:, 0], tr.points[3][:, 1], 3, (640, 480))
    assert np.isnan(us2).mean() > 0.3
