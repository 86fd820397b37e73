"""Image pairs with ground-truth relative pose, depth and flow (flow-network training, pair
convergence benchmark).

Two modes: ``random`` (camera A anywhere in the room, B = A moved by a rotation of a chosen
magnitude about a random axis and a translation of a chosen length in a random direction) and
``trajectory`` (frames i and i+k of a 30 fps hand-held trajectory).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from flownorm_vo.synth.flow import flow_from_depth
from flownorm_vo.synth.motion import euler_to_rot, make_motion
from flownorm_vo.synth.scene import Scene, build_room_scene, render_view
from flownorm_vo.synth.sequence import camera_matrix

Range = float | tuple[float, float]


@dataclass(frozen=True)
class PairOptions:
    """How ``make_pair`` samples a pair; a scalar range means that exact value.

    rotation_deg / translation_m: magnitude of B relative to A (random mode);
    skip: frame gap k at ``fps`` along a hand-held trajectory (trajectory mode);
    min_overlap: minimum fraction of A pixels with valid flow (resampled up to max_tries).
    """

    width: int = 320
    height: int = 240
    focal_ratio: float = 0.75
    mode: str = "random"
    rotation_deg: Range = (0.0, 30.0)
    translation_m: Range = (0.0, 0.5)
    skip: tuple[int, int] | int = (1, 13)
    fps: float = 30.0
    speed_mps: float = 0.7
    angular_speed_dps: float = 35.0
    min_overlap: float = 0.3
    max_tries: int = 30
    flow_tol: float = 0.02
    lod_bias: float = 0.0
    scene_kwargs: dict = field(default_factory=dict)


@dataclass
class Pair:
    """Two rendered views with ground truth.

    image_a/image_b: (H,W) float32 irradiance (0..255 scale); depth_a/depth_b: (H,W) float32 z (m);
    K (3,3); T_b_a (4,4) maps A-camera coordinates to B-camera coordinates;
    flow_ab (H,W,2) float32 (u, v) from A to B; valid_ab (H,W) bool (in view and not occluded);
    overlap = valid_ab.mean(); T_world_a, T_world_b camera-to-world; skip = k (trajectory mode).
    """

    image_a: np.ndarray
    image_b: np.ndarray
    depth_a: np.ndarray
    depth_b: np.ndarray
    K: np.ndarray
    T_b_a: np.ndarray
    flow_ab: np.ndarray
    valid_ab: np.ndarray
    overlap: float
    T_world_a: np.ndarray
    T_world_b: np.ndarray
    rotation_deg: float
    translation_m: float
    skip: int = 0


def _draw(rng: np.random.Generator, r: Range) -> float:
    if isinstance(r, (tuple, list)):
        return float(rng.uniform(r[0], r[1]))
    return float(r)


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def _random_view(rng: np.random.Generator, scene: Scene) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = rng.uniform(scene.camera_min, scene.camera_max)
    T[:3, :3] = euler_to_rot(rng.uniform(-np.pi, np.pi), np.deg2rad(rng.uniform(-20, 20)),
                             np.deg2rad(rng.uniform(-8, 8)))[0]
    return T


def _inside(scene: Scene, T: np.ndarray, clearance: float = 0.3) -> bool:
    p = T[:3, 3]
    if np.any(p < scene.room_min) or np.any(p > scene.room_max):
        return False
    return bool(scene.distance_to_surfaces(p[None])[0] >= clearance)


def make_pair(rng: np.random.Generator | int, options: PairOptions | None = None,
              scene: Scene | None = None, **overrides) -> Pair:
    """Render one pair (see ``PairOptions``; keyword overrides replace option fields).

    A fresh random room is built unless ``scene`` is given. The pair with the largest overlap
    seen is returned if none reaches ``min_overlap`` within ``max_tries``.
    Convention: T_b_a maps A-camera coordinates to B-camera coordinates.
    """
    opt = options or PairOptions()
    if overrides:
        opt = dataclasses.replace(opt, **overrides)
    if opt.mode not in ("random", "trajectory"):
        raise ValueError(f"unknown pair mode {opt.mode!r}")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    if scene is None:
        scene = build_room_scene(rng, **opt.scene_kwargs)
    K = camera_matrix(opt.width, opt.height, opt.focal_ratio)
    best: Pair | None = None
    for _ in range(opt.max_tries):
        skip, rot, trans = 0, 0.0, 0.0
        if opt.mode == "random":
            T_wa = _random_view(rng, scene)
            rot = _draw(rng, opt.rotation_deg)
            trans = _draw(rng, opt.translation_m)
            T_ab = np.eye(4)
            T_ab[:3, :3] = _axis_angle(rng.standard_normal(3), np.deg2rad(rot))
            d = rng.standard_normal(3)
            T_ab[:3, 3] = trans * d / np.linalg.norm(d)
            T_wb = T_wa @ T_ab
            if not _inside(scene, T_wb):
                continue
        else:
            s = opt.skip
            skip = int(rng.integers(s[0], s[1] + 1)) if isinstance(s, (tuple, list)) else int(s)
            duration = 10.0
            motion = make_motion("handheld", scene, duration, rng, opt.speed_mps,
                                 opt.angular_speed_dps)
            t0 = rng.uniform(0.0, duration - skip / opt.fps)
            T_wa, T_wb = motion.T_world_cam(np.array([t0, t0 + skip / opt.fps]))
            if not (_inside(scene, T_wa) and _inside(scene, T_wb)):
                continue
        T_b_a = np.linalg.inv(T_wb) @ T_wa
        if opt.mode == "trajectory":
            R = T_b_a[:3, :3]
            rot = float(np.rad2deg(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
            trans = float(np.linalg.norm(T_b_a[:3, 3]))
        img_a, dep_a = render_view(scene, T_wa, K, opt.width, opt.height, opt.lod_bias)
        img_b, dep_b = render_view(scene, T_wb, K, opt.width, opt.height, opt.lod_bias)
        flow, valid = flow_from_depth(dep_a, K, T_b_a, dep_b, opt.flow_tol)
        pair = Pair(img_a, img_b, dep_a, dep_b, K, T_b_a, flow, valid, float(valid.mean()),
                    T_wa, T_wb, rot, trans, skip)
        if best is None or pair.overlap > best.overlap:
            best = pair
        if pair.overlap >= opt.min_overlap:
            return pair
    if best is None:
        raise RuntimeError("make_pair: no camera pose inside the room found")
    return best
