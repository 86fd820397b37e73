"""Tests of the synthetic renderer: geometry, ground truth, outputs, determinism, photometrics."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from flownorm_vo.errors import ConfigError
from flownorm_vo.geometry.camera import read_camera_txt
from flownorm_vo.synth import (
    Scene,
    available_presets,
    build_room_scene,
    camera_matrix,
    config_from_dict,
    flow_from_depth,
    load_preset,
    make_pair,
    raycast_reference,
    render_sequence,
    render_view,
    warp_by_flow,
)
from flownorm_vo.synth.motion import angular_speed, check_clearance, linear_speed
from flownorm_vo.synth.sensor import (
    apply_camera,
    inverse_response,
    inverse_response_table,
    vignette_map,
)
from flownorm_vo.synth.sequence import render_frame, setup_sequence
from flownorm_vo.synth.textures import PHOTO_NAMES, texture_library
from flownorm_vo.trajectory import read_tum


def _look(T_pos, yaw=0.0) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = T_pos
    return T


@pytest.fixture(scope="module")
def lib():
    return texture_library()


@pytest.fixture(scope="module")
def tiny_seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    cfg = load_preset("tiny")
    info = render_sequence(cfg, out)
    return cfg, info, out


# ------------------------------------------------------------------------------ textures


def test_texture_library_has_photos_and_gradient_at_every_level(lib):
    photos = [n for n in lib.names if n in PHOTO_NAMES]
    assert {"camera", "astronaut", "brick", "grass", "gravel", "text"} <= set(photos)
    assert len(lib.procedural_ids) >= 6
    for k, name in enumerate(lib.names):
        assert lib.texels.dtype == np.float32
        for l in range(6):  # 512 … 16 texels
            lev = lib.level(k, l)
            g = np.abs(np.diff(lev, axis=1)).mean() + np.abs(np.diff(lev, axis=0)).mean()
            assert g > 2e-3, f"{name} level {l} is flat ({g:.4f})"


# ------------------------------------------------------------------------------ ray caster


def test_kernel_matches_numpy_reference(lib):
    rng = np.random.default_rng(3)
    scene = build_room_scene(rng, library=lib)
    K = camera_matrix(96, 72, 0.75)
    levels = [[lib.level(k, l) for l in range(lib.n_levels)] for k in range(len(lib.names))]
    for i in range(3):
        T = _look(rng.uniform(scene.camera_min, scene.camera_max), rng.uniform(-np.pi, np.pi))
        img, depth, qid = render_view(scene, T, K, 96, 72, return_ids=True)
        o, u, v, n = scene.to_camera(T)
        img_r, depth_r, qid_r = raycast_reference.render(o, u, v, n, scene.texel_m, scene.texture,
                                                 scene.gain, scene.bias, K, 96, 72, levels)
        same = qid == qid_r
        assert same.mean() > 0.998, i
        np.testing.assert_allclose(depth[same], depth_r[same], rtol=1e-5)
        np.testing.assert_allclose(img[same], img_r[same], atol=1e-3)
        assert (qid >= 0).all()  # closed room: every ray hits a surface
        img2, depth2 = render_view(scene, T, K, 96, 72, threads=2)  # row bands in threads
        assert np.array_equal(img, img2) and np.array_equal(depth, depth2)


def test_depth_of_known_planes_is_analytic(lib):
    scene = Scene(lib)
    # fronto-parallel wall at z = 3 and a slanted plane n·X = c in front of its left half
    scene.add_quad([-20, -20, 3.0], [40, 0, 0], [0, 40, 0], "fbm_fine", label="wall")
    n = np.array([0.4, 0.0, -1.0])
    n /= np.linalg.norm(n)
    e1 = np.array([0.0, 1.0, 0.0])
    e2 = np.cross(n, e1)
    p0 = np.array([-1.0, 0.0, 1.5])  # plane through p0
    scene.add_quad(p0 - e1 - 0.75 * e2, 2 * e1, 1.5 * e2, "camera", label="slant")
    K = camera_matrix(64, 48, 0.75)
    _, depth, qid = render_view(scene, np.eye(4), K, 64, 48, return_ids=True)
    ys, xs = np.mgrid[0:48, 0:64]
    d = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones(xs.shape)], -1)
    z_slant = (n @ p0) / (d @ n)
    assert (qid == 1).sum() > 200 and (qid == 0).sum() > 200
    np.testing.assert_allclose(depth[qid == 0], 3.0, rtol=1e-6)
    np.testing.assert_allclose(depth[qid == 1], z_slant[qid == 1], rtol=1e-6)
    # the nearer surface wins wherever both are hit
    assert np.all(z_slant[qid == 1] < 3.0)


def test_mip_mapping_suppresses_aliasing(lib):
    scene = Scene(lib)
    scene.add_quad([-50, -50, 40.0], [100, 0, 0], [0, 100, 0], "checker_fine", texel_m=0.004,
                   gain=200, bias=20)
    K = camera_matrix(64, 48, 0.75)
    img_mip, _ = render_view(scene, np.eye(4), K, 64, 48)
    img_point, _ = render_view(scene, np.eye(4), K, 64, 48, lod_bias=-40.0)  # level 0 only
    # each pixel covers ~260 texels: the filtered image is nearly flat, point sampling aliases
    assert img_mip.std() < 0.2 * img_point.std()
    assert img_point.std() > 10.0


# ------------------------------------------------------------------------------ flow


def test_flow_agrees_with_world_reprojection():
    pair = make_pair(5, width=80, height=60, rotation_deg=10.0, translation_m=0.2)
    K = pair.K
    rng = np.random.default_rng(0)
    ys, xs = np.nonzero(pair.valid_ab)
    pick = rng.choice(len(xs), 50, replace=False)
    for x, y in zip(xs[pick], ys[pick]):
        z = float(pair.depth_a[y, x])
        X_a = np.array([(x - K[0, 2]) / K[0, 0] * z, (y - K[1, 2]) / K[1, 1] * z, z, 1.0])
        X_w = pair.T_world_a @ X_a
        X_b = np.linalg.solve(pair.T_world_b, X_w)
        u = K[0, 0] * X_b[0] / X_b[2] + K[0, 2]
        v = K[1, 1] * X_b[1] / X_b[2] + K[1, 2]
        np.testing.assert_allclose(pair.flow_ab[y, x], [u - x, v - y], atol=1e-3)


@pytest.mark.parametrize("rot,trans", [(3.0, 0.05), (15.0, 0.3)])
def test_warping_b_by_flow_reproduces_a(rot, trans):
    # lod_bias=1 renders slightly smoother views so bilinear warping itself adds little error
    pair = make_pair(11, width=160, height=120, rotation_deg=rot, translation_m=trans,
                     lod_bias=1.0)
    v = pair.valid_ab
    assert v.mean() > 0.3
    err_flow = np.abs(warp_by_flow(pair.image_b, pair.flow_ab) - pair.image_a)[v]
    err_half = np.abs(warp_by_flow(pair.image_b, pair.flow_ab + 0.5) - pair.image_a)[v]
    err_none = np.abs(pair.image_b - pair.image_a)[v]
    assert np.median(err_flow) < 2.0  # grey levels (0..255 irradiance scale)
    assert err_flow.mean() < 3.5
    assert err_half.mean() > 2.5 * err_flow.mean()  # half a pixel off is clearly worse
    assert err_none.mean() > 5 * err_flow.mean()


def test_occlusion_mask_catches_box_in_front_of_wall(lib):
    scene = Scene(lib)
    scene.add_quad([-10, -10, 5.0], [20, 0, 0], [0, 20, 0], "fbm_fine", label="wall")
    scene.add_box([0.0, 0.0, 2.5], [0.6, 0.6, 0.6], 0.0, ["gravel"], 0.005, [180], [20], "box")
    K = camera_matrix(96, 72, 0.75)
    T_a, T_b = np.eye(4), _look([0.6, 0.0, 0.0])
    _, dep_a, id_a = render_view(scene, T_a, K, 96, 72, return_ids=True)
    _, dep_b, id_b = render_view(scene, T_b, K, 96, 72, return_ids=True)
    T_b_a = np.linalg.inv(T_b) @ T_a
    _, valid = flow_from_depth(dep_a, K, T_b_a, dep_b)
    flow_geo, inb = flow_from_depth(dep_a, K, T_b_a, None)  # geometry only: lands in B's view
    ys, xs = np.mgrid[0:72, 0:96]
    xg = np.clip(np.rint(xs + flow_geo[..., 0]), 0, 95).astype(int)
    yg = np.clip(np.rint(ys + flow_geo[..., 1]), 0, 71).astype(int)
    # wall pixels of A that land on the box in B are hidden in B
    hidden = inb & (id_a == 0) & (id_b[yg, xg] > 0)
    assert hidden.sum() > 100
    assert not valid[hidden].any()
    # visible wall and box pixels stay valid (apart from thin edge bands)
    visible = inb & ~hidden
    assert valid[visible].mean() > 0.9
    assert valid[inb & (id_a > 0)].mean() > 0.8


def test_pair_modes_cover_large_and_frame_skip_changes():
    big = make_pair(2, width=96, height=72, rotation_deg=30.0, translation_m=0.3)
    assert abs(big.rotation_deg - 30.0) < 1e-9
    R = big.T_b_a[:3, :3]
    assert np.rad2deg(np.arccos((np.trace(R) - 1) / 2)) == pytest.approx(30.0, abs=1e-6)
    assert 0.3 <= big.overlap < 0.95
    for k in (1, 13):
        p = make_pair(4, width=96, height=72, mode="trajectory", skip=k)
        assert p.skip == k
        assert p.translation_m < 0.1 * k + 0.05  # ≤ ~1 m/s at 30 fps (plus slack)
        assert p.overlap > 0.3


# ------------------------------------------------------------------------------ sequences


def test_render_sequence_writes_tum_monovo_layout(tiny_seq):
    cfg, info, out = tiny_seq
    n, w, h = cfg.frames, cfg.camera.width, cfg.camera.height
    imgs = sorted((out / "images").glob("*.png"))
    assert [p.name for p in imgs[:2]] == ["00000.png", "00001.png"] and len(imgs) == n
    im = cv2.imread(str(imgs[3]), cv2.IMREAD_UNCHANGED)
    assert im.dtype == np.uint8 and im.shape == (h, w) and im.std() > 5
    rows = [line.split() for line in (out / "times.txt").read_text().splitlines()]
    assert len(rows) == n and all(len(r) == 3 for r in rows)
    ids = [int(r[0]) for r in rows]
    t = np.array([float(r[1]) for r in rows])
    assert ids == list(range(n))
    np.testing.assert_allclose(np.diff(t), 1 / 30, atol=2e-6)
    lines = (out / "camera.txt").read_text().splitlines()
    tok = lines[0].split()
    assert tok[0] == "Pinhole" and float(tok[5]) == 0.0 and lines[1:] == [f"{w} {h}", "none",
                                                                        f"{w} {h}"]
    fx, fy, cx, cy = (float(v) for v in tok[1:5])
    K_file = np.array([[fx * w, 0, cx * w - 0.5], [0, fy * h, cy * h - 0.5], [0, 0, 1]])
    np.testing.assert_allclose(K_file, info.K, atol=1e-6)
    gt = read_tum(out / "groundtruth.txt")
    assert len(gt) == n
    np.testing.assert_allclose(gt.timestamps, t, atol=1e-6)
    np.testing.assert_allclose(gt.T_world_cam, info.T_world_cam, atol=1e-9)
    pcal = np.array((out / "pcalib.txt").read_text().split(), float)
    assert pcal.shape == (256,) and np.all(np.diff(pcal) > 0)
    vig = cv2.imread(str(out / "vignette.png"), cv2.IMREAD_UNCHANGED)
    assert vig.dtype == np.uint16 and vig.shape == (h, w) and vig.max() == 65535
    d = np.load(out / "depth" / "00004.npy")
    assert d.shape == (h, w) and np.all(np.isfinite(d)) and d.min() > 0.2
    f = np.load(out / "flow" / "0_5.npy")
    m = np.load(out / "flow" / "0_5_valid.npy")
    assert f.shape == (h, w, 2) and f.dtype == np.float32 and m.dtype == bool and m.mean() > 0.5
    assert (out / "scene.json").is_file() and (out / "info.json").is_file()


def test_camera_txt_parses_with_project_reader(tiny_seq):
    _, info, out = tiny_seq
    calib = read_camera_txt(out / "camera.txt")
    np.testing.assert_allclose(calib.model.K, info.K, atol=1e-6)


def test_same_seed_same_sequence_other_seed_differs(tmp_path):
    cfg = load_preset("tiny")
    a = render_sequence(cfg, tmp_path / "a", frames=4)
    b = render_sequence(cfg, tmp_path / "b", frames=4)
    c = render_sequence(cfg, tmp_path / "c", frames=4, seed=99)
    ia = cv2.imread(str(tmp_path / "a/images/00003.png"), 0)
    ib = cv2.imread(str(tmp_path / "b/images/00003.png"), 0)
    ic = cv2.imread(str(tmp_path / "c/images/00003.png"), 0)
    assert np.array_equal(ia, ib) and np.array_equal(a.T_world_cam, b.T_world_cam)
    assert (tmp_path / "a/groundtruth.txt").read_text() == (tmp_path / "b/groundtruth.txt"
                                                           ).read_text()
    assert not np.array_equal(ia, ic) and not np.allclose(a.T_world_cam, c.T_world_cam)


@pytest.mark.parametrize("preset", ["handheld_room", "fast_rotation", "loop", "photometric_hard"])
def test_trajectories_stay_inside_and_clear_of_surfaces(preset):
    cfg = load_preset(preset)
    for seed in (0, 1, 2):
        s = setup_sequence(cfg, seed=seed)
        T = s.T_world_cam
        pos = T[:, :3, 3]
        assert np.all(pos > s.scene.room_min) and np.all(pos < s.scene.room_max)
        dense = s.motion.T_world_cam(np.linspace(0, s.motion.duration, 2000))
        assert check_clearance(s.scene, dense, 0.3) >= 0.3
        v = linear_speed(T, 1 / cfg.fps).mean()
        w = angular_speed(T, 1 / cfg.fps).mean()
        if cfg.trajectory.kind != "loop":
            assert 0.3 * cfg.trajectory.speed_mps < v <= 1.05 * cfg.trajectory.speed_mps
            assert w == pytest.approx(cfg.trajectory.angular_speed_dps, rel=0.1)
        else:
            np.testing.assert_allclose(T[-1], T[0], atol=1e-9)  # loop returns to its start
            assert 0.3 < v < 1.5 and 10 < w < 60
        # looking at surfaces: every ray of a coarse render hits something at ≥ 0.2 m
        _, depth = render_view(s.scene, T[len(T) // 2], camera_matrix(40, 30, 0.75), 40, 30)
        assert np.all(np.isfinite(depth)) and depth.min() > 0.2


def test_exposure_and_response_applied_as_configured(tiny_seq):
    cfg, info, out = tiny_seq
    ph = cfg.photometric
    rows = [line.split() for line in (out / "times.txt").read_text().splitlines()]
    exp = np.array([float(r[2]) for r in rows])
    np.testing.assert_allclose(exp, info.exposures_ms, atol=1e-6)
    assert exp.max() / exp.min() > 1.3  # exposure changes over time (±0.5 stop preset)
    setup = setup_sequence(cfg)
    vig = cv2.imread(str(out / "vignette.png"), cv2.IMREAD_UNCHANGED) / 65535.0
    pcal = np.array((out / "pcalib.txt").read_text().split(), float)
    np.testing.assert_allclose(pcal, inverse_response_table(ph), atol=1e-5)
    for k in (0, 17):
        B, _ = render_frame(setup, cfg, k)
        img = cv2.imread(str(out / "images" / f"{k:05d}.png"), 0)
        V = vignette_map(cfg.camera.width, cfg.camera.height, ph.vignette)
        np.testing.assert_allclose(vig, V, atol=1e-4)
        assert np.array_equal(img, apply_camera(B, info.exposures_ms[k], V, ph))
        # photometric correction G⁻¹(I)/V/t recovers the scene irradiance up to quantisation
        B_rec = pcal[img] / vig / (exp[k] / ph.exposure_ms)
        ok = (img > 20) & (img < 250)
        rel = np.abs(B_rec[ok] - B[ok]) / B[ok]
        assert np.median(rel) < 0.01 and ok.mean() > 0.5
    # gamma 2.0 is not linear: mid grey maps to a quarter of the energy
    assert inverse_response(127.5, ph) == pytest.approx(255 * 0.25)


# ------------------------------------------------------------------------------ config


def test_all_presets_load_and_unknown_keys_are_rejected(tmp_path):
    names = available_presets()
    assert {"handheld_room", "fast_rotation", "loop", "photometric_hard", "tiny"} <= set(names)
    for n in names:
        assert load_preset(n).name == n
    assert load_preset("handheld_room").frames == 300
    bad = tmp_path / "bad.yaml"
    bad.write_text("frames: 10\nphotometric:\n  gama: 2.0\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*photometric\.gama"):
        load_preset(bad)
    bad.write_text("frames: ten\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*'frames'"):
        load_preset(bad)
    with pytest.raises(ConfigError, match="kind"):
        config_from_dict({"trajectory": {"kind": "teleport"}})
    with pytest.raises(ConfigError, match="unknown synth preset"):
        load_preset("no_such_preset")
    cfg = config_from_dict({"camera": {"width": 32}})
    assert cfg.camera.width == 32 and cfg.camera.height == 480
    assert dataclasses.asdict(cfg)["camera"]["width"] == 32


def test_motion_blur_averages_sub_frames():
    base = load_preset("tiny")
    sharp_cfg = config_from_dict({"trajectory": {"speed_mps": 1.0, "angular_speed_dps": 90.0}},
                                 base=base)
    blur_cfg = config_from_dict({"photometric": {"blur_samples": 5, "exposure_ms": 30.0}},
                                base=sharp_cfg)
    s = setup_sequence(sharp_cfg, frames=5)
    sharp, d_sharp = render_frame(s, sharp_cfg, 2)
    ref, _ = render_view(s.scene, s.T_world_cam[2], s.K, 160, 120)
    assert np.array_equal(sharp, ref)
    blurred, d_blur = render_frame(s, blur_cfg, 2)
    assert np.array_equal(d_sharp, d_blur)  # depth stays at the frame's own pose

    def grad(im):
        return np.abs(np.diff(im, axis=1)).mean()

    assert grad(blurred) < 0.9 * grad(sharp)
    assert np.abs(blurred - sharp).mean() > 1.0


def test_frame_cache_renders_each_frame_once_and_gives_relative_poses(monkeypatch):
    import flownorm_vo.synth.sequence as seq_mod
    from flownorm_vo.synth.sequence import FrameCache

    cfg = load_preset("tiny")
    setup = setup_sequence(cfg, frames=6)
    calls = []
    real = seq_mod.render_frame
    monkeypatch.setattr(seq_mod, "render_frame",
                        lambda s, c, k: calls.append(k) or real(s, c, k))
    frames = FrameCache(setup, cfg)
    img, _depth = frames(3)
    again, _ = frames(3)
    assert calls == [3] and again is img
    np.testing.assert_array_equal(img, real(setup, cfg, 3)[0])
    T = setup.T_world_cam
    np.testing.assert_allclose(frames.T_b_a(1, 4), np.linalg.inv(T[4]) @ T[1])
    np.testing.assert_allclose(frames.T_b_a(2, 2), np.eye(4), atol=1e-12)


def test_scale_intrinsics_keeps_pixel_centres_as_the_pyramid_does():
    from flownorm_vo.frontend.pyramid import Pyramid
    from flownorm_vo.geometry.camera import scale_intrinsics

    K = np.array([[480.0, 0.0, 319.5], [0.0, 470.0, 239.5], [0.0, 0.0, 1.0]])
    half = scale_intrinsics(K, (640, 480), (320, 240))
    np.testing.assert_allclose(half, Pyramid(np.zeros((480, 640), np.float32), K).K[1])
    np.testing.assert_allclose(scale_intrinsics(half, (320, 240), (640, 480)), K)
