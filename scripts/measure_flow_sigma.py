#!/usr/bin/env python
"""Measure σ (RMS end-point error, flownorm.md §3) of the DIS flow source on rendered pairs.

Pairs come from the project's renderer (random room scenes, ``flownorm_vo.synth``): a host
view at a random pose in the camera box and a target view after a random relative motion
(rotation up to --max-rot-deg, translation up to --max-trans-m). Ground-truth flow is
projected from the host depth with a depth-consistency occlusion check against the target
depth. Seeds start at --seed (default 1000: held out, training data should use seeds below
it). If the renderer is unavailable, pairs are homography warps of scikit-image photos.

Prints, for every (preset, working size): σ, EPE, Fl-all, ms/pair, and EPE/σ split by the
ground-truth displacement (in working-grid pixels); writes the same as JSON (--out).

    python scripts/measure_flow_sigma.py --pairs 60 --out out/flow_sigma.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from flownorm_vo.flow import DisFlowSource, flow_from_depth, flow_from_homography, resize_flow
from flownorm_vo.flow.metrics import endpoint_errors
from flownorm_vo.geometry.lie import se3_exp

WIDTH, HEIGHT = 640, 480
K = np.array([[480.0, 0.0, 319.5], [0.0, 480.0, 239.5], [0.0, 0.0, 1.0]])
BINS = (0.0, 2.0, 5.0, 10.0, 20.0, np.inf)  # |F_gt| in working-grid pixels


@dataclass
class Sample:
    """One test pair at level 0: host, target irradiance; ground-truth flow and validity."""

    host: np.ndarray
    target: np.ndarray
    flow: np.ndarray
    valid: np.ndarray


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _relative_motion(rng: np.random.Generator, max_rot_deg: float, max_trans_m: float):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    tdir = rng.normal(size=3)
    tdir /= np.linalg.norm(tdir)
    xi = np.r_[tdir * rng.uniform(0, max_trans_m),
               axis * np.radians(rng.uniform(0, max_rot_deg))]
    return se3_exp(xi)  # T_target_host


def rendered_pairs(n: int, seed: int, max_rot_deg: float, max_trans_m: float):
    """n rendered pairs, one room scene per 5 pairs."""
    from flownorm_vo.synth.scene import build_room_scene, render_view

    rng = np.random.default_rng(seed)
    scene = None
    for i in range(n):
        if i % 5 == 0:
            scene = build_room_scene(rng)
        T_world_host = np.eye(4)
        T_world_host[:3, :3] = _rot_y(rng.uniform(-np.pi, np.pi)) @ _rot_x(rng.uniform(-0.3, 0.3))
        T_world_host[:3, 3] = rng.uniform(scene.camera_min, scene.camera_max)
        T_target_host = _relative_motion(rng, max_rot_deg, max_trans_m)
        T_world_target = T_world_host @ np.linalg.inv(T_target_host)
        img_h, dep_h = render_view(scene, T_world_host, K, WIDTH, HEIGHT)
        img_t, dep_t = render_view(scene, T_world_target, K, WIDTH, HEIGHT)
        flow, valid = flow_from_depth(dep_h, K, T_target_host, dep_t)
        yield Sample(img_h, img_t, flow, valid)


def homography_pairs(n: int, seed: int, max_rot_deg: float, max_trans_m: float):
    """Fallback: photos warped by the homography of a plane 2..6 m away."""
    from skimage import data as skdata

    photos = [skdata.camera(), skdata.brick(), skdata.grass(), skdata.moon()]
    rng = np.random.default_rng(seed)
    n_plane = np.array([0.0, 0.0, 1.0])
    for i in range(n):
        img = cv2.resize(photos[i % len(photos)].astype(np.float32), (WIDTH, HEIGHT))
        T = _relative_motion(rng, max_rot_deg, max_trans_m)
        Hm = K @ (T[:3, :3] + np.outer(T[:3, 3], n_plane) / rng.uniform(2, 6)) @ np.linalg.inv(K)
        img_t = cv2.warpPerspective(img, Hm, (WIDTH, HEIGHT), flags=cv2.INTER_LINEAR)
        flow, valid = flow_from_homography(Hm, WIDTH, HEIGHT)
        yield Sample(img, img_t, flow, valid)


def _gt_on_grid(s: Sample, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth area-averaged onto a (h, w) grid; valid where every covered pixel is."""
    gt = resize_flow(np.where(s.valid[..., None], s.flow, 0.0), w, h)
    valid = cv2.resize(s.valid.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) >= 1.0
    return gt, valid


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=60)
    ap.add_argument("--seed", type=int, default=1000, help="first seed (held out from training)")
    ap.add_argument("--max-rot-deg", type=float, default=8.0)
    ap.add_argument("--max-trans-m", type=float, default=0.3)
    ap.add_argument("--presets", default="ultrafast,fast,medium")
    ap.add_argument("--sizes", default="320x240,160x120")
    ap.add_argument("--source", choices=["render", "homography"], default="render")
    ap.add_argument("--noise", type=float, default=2.0,
                    help="std of Gaussian sensor noise added to both images (grey levels)")
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    args = ap.parse_args(argv)

    gen = rendered_pairs if args.source == "render" else homography_pairs
    samples = list(gen(args.pairs, args.seed, args.max_rot_deg, args.max_trans_m))
    noise_rng = np.random.default_rng(args.seed + 1)
    for s in samples:
        for img in (s.host, s.target):
            img += noise_rng.normal(0.0, args.noise, img.shape).astype(img.dtype)
    sizes = [tuple(int(x) for x in s.split("x")) for s in args.sizes.split(",")]
    presets = args.presets.split(",")
    results = []
    print(f"{len(samples)} {args.source} pairs, seeds from {args.seed}, "
          f"rot ≤ {args.max_rot_deg}°, trans ≤ {args.max_trans_m} m, noise {args.noise}, "
          f"level-0 {WIDTH}x{HEIGHT}")
    bin_names = [f"{BINS[i]:g}-{BINS[i + 1]:g}" for i in range(len(BINS) - 1)]
    print(f"{'preset':>9} {'size':>8} {'sigma':>6} {'EPE':>6} {'Fl-all%':>7} {'ms':>6}  "
          + "  ".join(f"EPE[{b}]" for b in bin_names))
    for w, h in sizes:
        gts = [_gt_on_grid(s, w, h) for s in samples]
        for preset in presets:
            src = DisFlowSource(preset=preset, working_size=(w, h), sigma=1.0)
            src.predict(samples[0].host, samples[0].target)  # warm-up
            errs, norms, times = [], [], []
            for s, (gt, valid) in zip(samples, gts):
                t0 = time.perf_counter()
                field = src.predict(s.host, s.target)
                times.append(time.perf_counter() - t0)
                e, g = endpoint_errors(field.flow, gt, valid)
                errs.append(e)
                norms.append(g)
            err, gnorm = np.concatenate(errs), np.concatenate(norms)
            outlier = (err > 3.0) & (err > 0.05 * gnorm)
            by_bin = {}
            for i, name in enumerate(bin_names):
                m = (gnorm >= BINS[i]) & (gnorm < BINS[i + 1])
                by_bin[name] = {
                    "share": float(m.mean()),
                    "epe": float(err[m].mean()) if m.any() else None,
                    "sigma": float(np.sqrt(np.mean(err[m] ** 2))) if m.any() else None,
                }
            r = {
                "preset": preset, "width": w, "height": h,
                "sigma": float(np.sqrt(np.mean(err**2))), "epe": float(err.mean()),
                "fl_all": float(outlier.mean()), "ms_per_pair": 1e3 * float(np.median(times)),
                "valid_pixels": int(err.size), "by_displacement": by_bin,
            }
            results.append(r)
            cells = "  ".join(
                f"{by_bin[b]['epe']:>{len(b) + 5}.2f}" if by_bin[b]["epe"] is not None
                else " " * (len(b) + 5) for b in bin_names
            )
            print(f"{preset:>9} {w:>4}x{h:<3} {r['sigma']:6.2f} {r['epe']:6.2f} "
                  f"{100 * r['fl_all']:7.2f} {r['ms_per_pair']:6.1f}  {cells}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        meta = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
        args.out.write_text(json.dumps({"args": meta, "results": results}, indent=2))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
