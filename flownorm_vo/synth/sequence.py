"""Render a whole synthetic sequence in the TUM-MonoVO layout, with ground truth.

Writes ``images/00000.png`` (8-bit grey), ``times.txt`` (``id timestamp exposure_ms``),
``camera.txt`` (relative pinhole, DSO convention), ``groundtruth.txt`` (TUM, every frame,
camera-to-world), ``pcalib.txt`` / ``vignette.png`` when the response / vignette are on,
optional ``depth/00000.npy`` and ``flow/{i}_{j}.npy`` + ``flow/{i}_{j}_valid.npy``, and
``scene.json`` + ``info.json`` (preset, seed, K, what was generated).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from flownorm_vo.errors import ConfigError
from flownorm_vo.synth.config import SynthConfig
from flownorm_vo.synth.flow import flow_from_depth
from flownorm_vo.synth.motion import Motion, check_clearance, make_motion
from flownorm_vo.synth.scene import Scene, build_room_scene, render_view
from flownorm_vo.synth.scripted import ScriptedMotion, make_scripted_motion
from flownorm_vo.synth.sensor import (
    apply_camera,
    exposure_schedule,
    inverse_response_table,
    vignette_map,
)
from flownorm_vo.trajectory import Trajectory, write_tum

log = logging.getLogger(__name__)


@dataclass
class SequenceInfo:
    """What ``render_sequence`` produced.

    timestamps (N,) s; exposures_ms (N,); T_world_cam (N,4,4) camera-to-world; K (3,3).
    """

    out_dir: Path
    n_frames: int
    width: int
    height: int
    K: np.ndarray
    timestamps: np.ndarray
    exposures_ms: np.ndarray
    T_world_cam: np.ndarray
    flow_pairs: list[tuple[int, int]] = field(default_factory=list)
    min_clearance_m: float = float("nan")
    ms_per_frame: float = float("nan")


def camera_matrix(width: int, height: int, focal_ratio: float) -> np.ndarray:
    """(3,3) K with fx = fy = focal_ratio·width and the principal point at the image centre.

    Convention: DSO pixel centres, so cx = (width − 1)/2, cy = (height − 1)/2.
    """
    f = focal_ratio * width
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def camera_txt(K: np.ndarray, width: int, height: int) -> str:
    """camera.txt content: relative pinhole ``Pinhole fx/w fy/h (cx+.5)/w (cy+.5)/h 0``."""
    fx, fy, cx, cy = K[0, 0] / width, K[1, 1] / height, (K[0, 2] + 0.5) / width, (
        K[1, 2] + 0.5) / height
    return (f"Pinhole {fx:.9g} {fy:.9g} {cx:.9g} {cy:.9g} 0\n{width} {height}\nnone\n"
            f"{width} {height}\n")


@dataclass
class SequenceSetup:
    """Scene, motion and per-frame schedule of a sequence (everything but the pixels)."""

    scene: Scene
    motion: Motion | ScriptedMotion
    K: np.ndarray
    timestamps: np.ndarray
    T_world_cam: np.ndarray
    exposures_ms: np.ndarray
    min_clearance_m: float
    seed: int


def _random_motion(config: SynthConfig, scene: Scene, duration: float, dense: np.ndarray,
                   rng: np.random.Generator, max_tries: int) -> Motion:
    """The first random sinusoid trajectory that keeps clear of the surfaces at ``dense``."""
    tr = config.trajectory
    last_err: Exception | None = None
    for _ in range(max_tries):
        motion = make_motion(tr.kind, scene, duration, rng, tr.speed_mps,
                             tr.angular_speed_dps, tr.loop_laps)
        try:
            check_clearance(scene, motion.T_world_cam(dense), tr.clearance_m)
        except ValueError as exc:
            last_err = exc
            continue
        return motion
    raise RuntimeError(f"no valid trajectory in {max_tries} tries: {last_err}")


def setup_sequence(config: SynthConfig, frames: int | None = None, seed: int | None = None,
                   max_tries: int = 20) -> SequenceSetup:
    """Seeded scene + trajectory + exposure schedule for ``config`` (no rendering)."""
    seed = config.seed if seed is None else int(seed)
    n = config.frames if frames is None else int(frames)
    ss = np.random.SeedSequence(seed)
    scene_ss, traj_ss, exp_ss = ss.spawn(3)
    sc = config.scene
    scene = build_room_scene(
        np.random.default_rng(scene_ss), room_size=tuple(sc.room_size), n_boxes=sc.n_boxes,
        n_planes=sc.n_planes, camera_margin=sc.camera_margin,
        clearance_m=config.trajectory.clearance_m, photo_fraction=sc.photo_fraction,
        texel_range=(sc.texel_min_m, sc.texel_max_m))
    times_rel = np.arange(n, dtype=np.float64) / config.fps
    duration = max((n - 1) / config.fps, 1.0 / config.fps)
    tr = config.trajectory
    dense = np.linspace(0.0, duration, max(4 * n, 50))
    if tr.kind == "scripted":  # deterministic: a clearance failure is the script's fault
        motion: Motion | ScriptedMotion = make_scripted_motion(
            tr, duration, f"synth preset '{config.name}'")
        try:
            check_clearance(scene, motion.T_world_cam(dense), tr.clearance_m)
        except ValueError as exc:
            raise ConfigError(f"synth preset '{config.name}': the scripted trajectory: {exc} "
                              "(move trajectory.waypoints or change scene.room_size)") from exc
    else:
        motion = _random_motion(config, scene, duration, dense,
                                np.random.default_rng(traj_ss), max_tries)
    T = motion.T_world_cam(times_rel)
    dmin = check_clearance(scene, T, tr.clearance_m)
    exposures = exposure_schedule(times_rel, config.photometric, np.random.default_rng(exp_ss))
    K = camera_matrix(config.camera.width, config.camera.height, config.camera.focal_ratio)
    return SequenceSetup(scene, motion, K, config.start_time + times_rel, T, exposures, dmin,
                         seed)


class FrameCache:
    """:func:`render_frame` memoised per frame index, and the frames' relative poses: for
    scripts that render host/target pairs of one sequence."""

    def __init__(self, setup: SequenceSetup, config: SynthConfig) -> None:
        self.setup, self.config = setup, config
        self._frames: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(irradiance, depth) of frame k, rendered once."""
        if k not in self._frames:
            self._frames[k] = render_frame(self.setup, self.config, k)
        return self._frames[k]

    def T_b_a(self, a: int, b: int) -> np.ndarray:
        """Pose of frame a in frame b: ``T_world_cam[b]⁻¹ · T_world_cam[a]``."""
        T_wc = self.setup.T_world_cam
        return np.linalg.inv(T_wc[b]) @ T_wc[a]


def render_frame(setup: SequenceSetup, config: SynthConfig, k: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Scene irradiance (H,W) float32 of frame k (averaged over the shutter when motion blur is
    on) and its depth (H,W) float32 at the frame's own pose."""
    cam, ph = config.camera, config.photometric
    t_rel = setup.timestamps[k] - config.start_time
    lod = config.scene.lod_bias
    img, depth = render_view(setup.scene, setup.T_world_cam[k], setup.K, cam.width, cam.height,
                             lod, config.threads)
    nb = ph.blur_samples
    if nb > 1:
        shutter = ph.shutter_fraction * setup.exposures_ms[k] * 1e-3
        offs = (np.arange(nb) / (nb - 1) - 0.5) * shutter
        acc = np.zeros_like(img, dtype=np.float64)
        for j, T in enumerate(setup.motion.T_world_cam(t_rel + offs)):
            if nb % 2 == 1 and j == nb // 2:  # the middle sub-frame is the frame's own pose
                acc += img
                continue
            acc += render_view(setup.scene, T, setup.K, cam.width, cam.height, lod,
                               config.threads)[0]
        img = (acc / nb).astype(np.float32)
    return img, depth


def _flow_pair_list(config: SynthConfig, n: int) -> list[tuple[int, int]]:
    out = config.output
    pairs = [(int(i), int(j)) for i, j in out.flow_pairs if 0 <= i < n and 0 <= j < n]
    if out.flow_skip > 0 and out.flow_stride > 0:
        pairs += [(i, i + out.flow_skip) for i in range(0, n - out.flow_skip, out.flow_stride)]
    return sorted(set(pairs))


def render_sequence(config: SynthConfig, out_dir: str | Path, frames: int | None = None,
                    seed: int | None = None,
                    progress: Callable[[int, int], None] | None = None) -> SequenceInfo:
    """Render ``config`` (optionally overriding frame count and seed) into ``out_dir``.

    ``progress(k, n)`` is called after each frame. Returns a SequenceInfo.
    Convention: groundtruth.txt holds T_world_cam (camera-to-world) for every frame.
    """
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    setup = setup_sequence(config, frames, seed)
    n = len(setup.timestamps)
    cam, ph, oc = config.camera, config.photometric, config.output
    vig = vignette_map(cam.width, cam.height, ph.vignette) if ph.vignette > 0 else None
    pairs = _flow_pair_list(config, n)
    need_depth = {i for p in pairs for i in p}
    depths: dict[int, np.ndarray] = {}
    if oc.write_depth:
        (out / "depth").mkdir(exist_ok=True)
    noise_ss = np.random.SeedSequence([setup.seed, 7])
    noise_rngs = [np.random.default_rng(s) for s in noise_ss.spawn(n)]
    png_flags = [cv2.IMWRITE_PNG_COMPRESSION, int(oc.png_compression)]
    t0 = time.perf_counter()
    for k in range(n):
        img, depth = render_frame(setup, config, k)
        grey = apply_camera(img, float(setup.exposures_ms[k]), vig, ph, noise_rngs[k])
        if not cv2.imwrite(str(out / "images" / f"{k:05d}.png"), grey, png_flags):
            raise OSError(f"could not write {out / 'images' / f'{k:05d}.png'}")
        if oc.write_depth:
            np.save(out / "depth" / f"{k:05d}.npy", depth.astype(oc.depth_dtype))
        if k in need_depth:
            depths[k] = depth
        if progress is not None:
            progress(k + 1, n)
    ms = (time.perf_counter() - t0) * 1e3 / max(n, 1)

    if pairs:
        (out / "flow").mkdir(exist_ok=True)
    for i, j in pairs:
        T_b_a = np.linalg.inv(setup.T_world_cam[j]) @ setup.T_world_cam[i]
        flow, valid = flow_from_depth(depths[i], setup.K, T_b_a, depths[j], oc.flow_tol)
        np.save(out / "flow" / f"{i}_{j}.npy", flow)
        np.save(out / "flow" / f"{i}_{j}_valid.npy", valid)

    with open(out / "times.txt", "w") as f:
        for k in range(n):
            f.write(f"{k:05d} {setup.timestamps[k]:.6f} {setup.exposures_ms[k]:.6f}\n")
    (out / "camera.txt").write_text(camera_txt(setup.K, cam.width, cam.height))
    write_tum(out / "groundtruth.txt", Trajectory(setup.timestamps, setup.T_world_cam))
    files = ["images/", "times.txt", "camera.txt", "groundtruth.txt", "scene.json", "info.json"]
    if ph.response != "linear":
        table = inverse_response_table(ph)
        (out / "pcalib.txt").write_text(" ".join(f"{v:.6f}" for v in table) + "\n")
        files.append("pcalib.txt")
    if vig is not None:
        cv2.imwrite(str(out / "vignette.png"), np.rint(vig / vig.max() * 65535).astype(np.uint16))
        files.append("vignette.png")
    if oc.write_depth:
        files.append("depth/")
    if pairs:
        files.append("flow/")
    (out / "scene.json").write_text(json.dumps(setup.scene.to_json(), indent=1))
    info = {
        "preset": config.name, "seed": setup.seed, "frames": n, "fps": config.fps,
        "width": cam.width, "height": cam.height, "K": setup.K.tolist(),
        "config": config.to_dict(), "files": files, "flow_pairs": [list(p) for p in pairs],
        "min_clearance_m": setup.min_clearance_m, "ms_per_frame": ms,
        "trajectory_kind": config.trajectory.kind,
        "conventions": {"pose": "T_world_cam (camera-to-world)", "pixel": "DSO (0,0) = sample",
                        "image_model": "I = G(t/t_ref * V * B), 8-bit",
                        "depth": "z in camera frame, metres"},
    }
    (out / "info.json").write_text(json.dumps(info, indent=1))
    log.info("rendered %d frames to %s (%.1f ms/frame)", n, out, ms)
    return SequenceInfo(out, n, cam.width, cam.height, setup.K, setup.timestamps,
                        setup.exposures_ms, setup.T_world_cam, pairs, setup.min_clearance_m, ms)
