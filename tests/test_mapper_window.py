"""Which keyframes leave the window (DSO ``flagFramesForMarginalization``): the
points-remaining and brightness rules, and the distance score that spares the first one."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from flownorm_vo.backend.mapper import Mapper
from flownorm_vo.config import MappingConfig
from flownorm_vo.state import ActivePoints

K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])


def _kf(index: int, x: float, live: int, out: int, a: float = 0.0) -> SimpleNamespace:
    T = np.eye(4)
    T[0, 3] = x
    n = np.arange(live, dtype=np.float64)
    return SimpleNamespace(frame_index=index, T_world_cam=T, affine=np.array([a, 0.0]),
                           active=ActivePoints(n + 10, n + 10, np.ones(live)),
                           immature=[], points_out=out)


def _mapper(window: list, **cfg: object) -> Mapper:
    m = Mapper(MappingConfig(**cfg), K, 160, 120, seed=0)
    m.window = list(window)
    m.first_keyframe = window[0].frame_index
    return m


def test_keyframes_without_live_points_leave_before_the_window_is_full() -> None:
    # 6 keyframes (max 7): #10 has lost all its points, #20 keeps 3 % — both below 5 %
    win = [_kf(0, 0.0, 200, 50), _kf(10, 0.1, 0, 400), _kf(20, 0.2, 10, 300),
           _kf(30, 0.3, 300, 10), _kf(40, 0.4, 300, 0), _kf(50, 0.5, 300, 0)]
    m = _mapper(win)
    gone = m.add_keyframe(_kf(60, 0.6, 0, 0))
    # both flagged, but the rule leaves min_keyframes (5): only the first one goes
    assert [k.frame_index for k in gone] == [10]
    assert [k.frame_index for k in m.window] == [0, 20, 30, 40, 50, 60]
    gone = _mapper(win[:1] + win[2:] + [_kf(55, 0.55, 300, 0)]).add_keyframe(_kf(60, 0.6, 0, 0))
    assert [k.frame_index for k in gone] == [20]  # with 6 others, #20 goes too


def test_keyframes_far_off_in_brightness_leave() -> None:
    win = [_kf(0, 0.0, 200, 0), _kf(10, 0.1, 300, 0, a=-0.9), _kf(20, 0.2, 300, 0),
           _kf(30, 0.3, 300, 0), _kf(40, 0.4, 300, 0), _kf(50, 0.5, 300, 0, a=0.1)]
    gone = _mapper(win).add_keyframe(_kf(60, 0.6, 0, 0))
    assert [k.frame_index for k in gone] == [10]  # |−0.9 − 0.1| > 0.7


def test_distance_score_never_picks_the_first_keyframe() -> None:
    # the first keyframe is the farthest from the newest and has a close neighbour: by the
    # score alone it would go; DSO never marginalises frameID 0 that way
    win = [_kf(0, -3.0, 300, 0), _kf(10, -2.98, 300, 0)] + [
        _kf(10 * i, 0.5 * (i - 2), 300, 0) for i in range(2, 7)]
    m = _mapper(win)
    assert m._choose_marginalized().frame_index == 10
    m.first_keyframe = -1  # not the map's first: then the score picks it
    assert m._choose_marginalized().frame_index == 0
    gone = _mapper(win).add_keyframe(_kf(70, 0.4, 0, 0))
    assert len(gone) == 1 and gone[0].frame_index != 0


def test_dso_order_keeps_flagged_keyframes_through_the_next_ba() -> None:
    # a full window (7): #10 has no live point, and one more goes by distance. With
    # marginalize_after_ba both stay in for the new keyframe's BA (8 keyframes in it)
    # and leave when refine ends (the distance score then also counts #10's position, as
    # DSO's does, so its pick may differ from the default order's)
    win = [_kf(0, 0.0, 200, 50), _kf(10, 0.1, 0, 400)] + [
        _kf(10 * i, 0.1 * i, 300, 0) for i in range(2, 7)] + [_kf(65, 0.65, 300, 0)]
    m0 = _mapper(win)
    before = [k.frame_index for k in m0.add_keyframe(_kf(70, 0.7, 0, 0))]
    assert len(before) == 2 and before[0] == 10
    m = _mapper(win, marginalize_after_ba=True, bundle_adjustment=False)
    new = _kf(70, 0.7, 0, 0)
    assert m.add_keyframe(new) == []
    assert len(m.window) == 9  # the new one and the two flagged are in for the BA
    seen = []
    m.prune_out_of_view = m.activate = lambda newest: 0  # window bookkeeping only
    m.optimize = lambda iterations=None: seen.append(len(m.window))
    gone = m.refine(new)
    assert seen == [9]
    ids = [k.frame_index for k in gone]
    assert len(ids) == 2 and ids[0] == 10 and 0 not in ids and 70 not in ids
    assert len(m.window) == len(m0.window) == 7 and m.flagged == []


def test_activation_refines_candidates_and_holds_back_weak_ones() -> None:
    """DSO's optimizeImmaturePoint: Gauss–Newton on the window pulls a candidate's inverse
    depth to the truth; one whose depth the window hardly constrains (a keyframe pair
    with no baseline) stays immature (retry), not activated."""
    from test_backend import H as H_PLANE
    from test_backend import K as K_PLANE
    from test_backend import W as W_PLANE
    from test_backend import make_window

    from flownorm_vo.synth.plane import world_plane_idepth

    kfs = make_window(np.random.default_rng(21), F=3, n_per=40)
    host = kfs[0]
    u, v = host.active.u, host.active.v
    truth = world_plane_idepth(host.T_world_cam, K_PLANE, u, v)
    start = truth * np.random.default_rng(3).uniform(0.9, 1.1, u.size)
    for kf in kfs:
        kf.immature = SimpleNamespace(u=u.astype(np.float32), v=v.astype(np.float32))
        kf.active = ActivePoints.empty()
        kf.points_out = 0
    cfg = MappingConfig(activation_gn_iterations=3, activation_min_idepth_h=100.0)
    m = Mapper(cfg, K_PLANE, W_PLANE, H_PLANE, seed=0)
    m.window = kfs
    out = m._refine_candidates({host.frame_index: (np.arange(u.size), start)})
    ok, d, retry = out[host.frame_index]
    err0 = np.median(np.abs(start / truth - 1))
    err1 = np.median(np.abs(d[ok] / truth[ok] - 1))
    assert ok.mean() > 0.8 and err1 < 0.2 * err0, (ok.mean(), err0, err1)
    # no baseline: every keyframe at the host's pose → no inverse-depth information
    for kf in kfs[1:]:
        kf.T_world_cam = host.T_world_cam.copy()
        kf.pyramid = host.pyramid
    ok, _d, retry = m._refine_candidates({host.frame_index: (np.arange(u.size), start)})[0]
    assert not ok.any() and retry.mean() > 0.8
