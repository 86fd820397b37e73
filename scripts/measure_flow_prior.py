"""DIS at large frame skips: alone, seeded by the motion prior, with the shift search.

Renders a hand-held sequence (the demo preset unless told otherwise), takes keyframe→frame
pairs at skip k (target j, hosts j−k and j−2k), predicts the target pose with the constant
motion model from the ground-truth poses (as the tracker does from its estimates), builds
the prior from ground-truth depth at 2000 random pixels, and prints the end-point error
against the rendered flow on DIS's 320×240 grid.

    python scripts/measure_flow_prior.py --skip 8
    python scripts/measure_flow_prior.py --skip 13 --width 640 --height 480
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from flownorm_vo.flow.dis import DisFlowSource
from flownorm_vo.flow.prior import MotionPrior
from flownorm_vo.geometry.camera import scale_intrinsics
from flownorm_vo.geometry.lie import so3_log
from flownorm_vo.synth.config import load_preset
from flownorm_vo.synth.flow import flow_from_depth
from flownorm_vo.synth.sequence import FrameCache, setup_sequence

GRID = (320, 240)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip", type=int, default=8)
    ap.add_argument("--preset", default="handheld_room")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    cfg = load_preset(args.preset)
    cfg.camera.width, cfg.camera.height = args.width, args.height
    setup = setup_sequence(cfg, frames=args.frames, seed=args.seed)
    K, k = setup.K, args.skip
    Kg = scale_intrinsics(K, (args.width, args.height), GRID)
    plain = DisFlowSource(working_size=GRID)
    search = DisFlowSource(working_size=GRID, shift_search=True)
    rng = np.random.default_rng(0)
    frame = FrameCache(setup, cfg)
    rel = frame.T_b_a

    rows = []
    print(f"skip {k}: EPE median / RMS in 320x240 px")
    for j in range(3 * k, args.frames, 3 * k):
        for m in (1, 2):
            h = j - k * m
            T_pred = rel(j - 2 * k, j - k) @ rel(h, j - k)
            T_gt = rel(h, j)
            rot_err = np.degrees(np.linalg.norm(so3_log(np.ascontiguousarray(
                T_pred[:3, :3] @ T_gt[:3, :3].T))))
            img_h, dep_h = frame(h)
            img_t, dep_t = frame(j)
            d_small = cv2.resize(dep_h, GRID, interpolation=cv2.INTER_NEAREST)
            gt, valid = flow_from_depth(d_small, Kg, T_gt,
                                        cv2.resize(dep_t, GRID, interpolation=cv2.INTER_NEAREST))
            u = rng.uniform(0, args.width - 1, 2000)
            v = rng.uniform(0, args.height - 1, 2000)
            z = dep_h[np.rint(v).astype(int), np.rint(u).astype(int)]
            prior = MotionPrior(u, v, 1.0 / z, T_pred, K, (args.width, args.height))
            flows = {
                "dis": plain.predict(img_h, img_t).flow,
                "prior": prior.on_grid(*GRID),
                "dis+prior": plain.predict(img_h, img_t, prior=prior).flow,
                "+shift": search.predict(img_h, img_t, prior=prior).flow,
                "shift,no prior": search.predict(img_h, img_t).flow,
            }
            err = {n: np.linalg.norm(f - gt, axis=2)[valid] for n, f in flows.items()}
            rows.append({n: (float(np.median(e)), float(np.sqrt(np.mean(e**2))))
                         for n, e in err.items()})
            mag = float(np.median(np.linalg.norm(gt, axis=2)[valid]))
            print(f"host {h:3d} target {j:3d} |flow| {mag:6.1f} pred err {rot_err:5.2f}° "
                  + "  ".join(f"{n} {a:.2f}/{b:.2f}" for n, (a, b) in rows[-1].items()))
    print(f"\n{len(rows)} pairs; median over pairs of (median EPE / RMS EPE); share < 1 px")
    for n in rows[0]:
        med = np.median([r[n][0] for r in rows])
        rms = np.median([r[n][1] for r in rows])
        good = np.mean([r[n][0] < 1.0 for r in rows])
        print(f"  {n:15s} {med:7.2f} / {rms:7.2f}   {100 * good:5.1f} %")


if __name__ == "__main__":
    main()
