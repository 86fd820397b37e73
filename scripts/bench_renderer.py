"""Benchmark the synthetic renderer: median ms/frame at 640×480 (render only and full frame).

Usage: python scripts/bench_renderer.py [--preset handheld_room] [--frames 60] [--threads 1]

"render" = ray cast + shading of one view; "frame" = render + camera model + PNG write, as
``render_sequence`` does it (without motion blur unless the preset has it).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from flownorm_vo.synth import load_preset
from flownorm_vo.synth.scene import render_view
from flownorm_vo.synth.sensor import apply_camera, vignette_map
from flownorm_vo.synth.sequence import render_frame, setup_sequence


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="handheld_room")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    cfg = load_preset(args.preset)
    cfg.threads = args.threads
    t = time.perf_counter()
    setup = setup_sequence(cfg, frames=args.frames)
    t_setup = time.perf_counter() - t
    cam, ph = cfg.camera, cfg.photometric
    t = time.perf_counter()
    render_view(setup.scene, setup.T_world_cam[0], setup.K, cam.width, cam.height)
    t_warm = time.perf_counter() - t
    vig = vignette_map(cam.width, cam.height, ph.vignette) if ph.vignette > 0 else None
    rng = np.random.default_rng(0)
    render_ms, frame_ms = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(len(setup.timestamps)):
            t = time.perf_counter()
            render_view(setup.scene, setup.T_world_cam[k], setup.K, cam.width, cam.height,
                        cfg.scene.lod_bias, cfg.threads)
            render_ms.append((time.perf_counter() - t) * 1e3)
            t = time.perf_counter()
            img, _ = render_frame(setup, cfg, k)
            grey = apply_camera(img, float(setup.exposures_ms[k]), vig, ph, rng)
            cv2.imwrite(str(Path(tmp) / f"{k:05d}.png"), grey,
                        [cv2.IMWRITE_PNG_COMPRESSION, cfg.output.png_compression])
            frame_ms.append((time.perf_counter() - t) * 1e3)
    print(f"preset {cfg.name}: {cam.width}x{cam.height}, {len(setup.scene)} quads, "
          f"{len(render_ms)} frames, threads={cfg.threads}, blur_samples={ph.blur_samples}")
    print(f"setup (scene+trajectory+textures) {t_setup * 1e3:.0f} ms; first render (JIT/cache) "
          f"{t_warm * 1e3:.0f} ms")
    print(f"render median {np.median(render_ms):.1f} ms/frame  "
          f"(p90 {np.percentile(render_ms, 90):.1f})")
    print(f"frame  median {np.median(frame_ms):.1f} ms/frame  "
          f"(p90 {np.percentile(frame_ms, 90):.1f}) -> {1e3 / np.median(frame_ms):.1f} frames/s")


if __name__ == "__main__":
    main()
