"""Timing of feature extraction and feature-metric alignment on pair-benchmark pairs, and the
single-pixel vs 8-pixel-pattern comparison of docs/featuremetric.md.

    python -m flownorm_vo.features.timing [--features descriptor_fields] [--pairs 8]

The pattern variant replaces every point of every level by DSO's 8-pixel pattern (same inverse
depth, host features read at the offset pixels), so each pattern pixel is one residual vector.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import numpy as np

from flownorm_vo.config import load_config
from flownorm_vo.experiments.pairs import pair
from flownorm_vo.experiments.pairs import spec as pspec
from flownorm_vo.features import make_feature_extractor
from flownorm_vo.features.pyramid import FeaturePyramid
from flownorm_vo.frontend.feature_tracker import FeatureTracker
from flownorm_vo.frontend.tracker import TrackerConfig
from flownorm_vo.kernels import featuremetric as kfm

PATTERN8 = ((0, -2), (-1, -1), (1, -1), (-2, 0), (0, 0), (2, 0), (-1, 1), (0, 2))  # DSO's
LEVELS = ((5.0, 0.0), (15.0, 0.0), (0.0, 0.15), (10.0, 0.1))  # (rot_deg, trans × depth)


def expand_to_pattern(tracker: FeatureTracker, host: FeaturePyramid) -> None:
    """Replace each reference point by the 8 pattern pixels around it (in place)."""
    for lvl, pts in enumerate(tracker.points):
        reps, feats = [], []
        for dx, dy in PATTERN8:
            q = pts.copy()
            q[:, 0] += dx
            q[:, 1] += dy
            reps.append(q)
            feats.append(host.features[lvl][q[:, 1].astype(int), q[:, 0].astype(int)])
        tracker.points[lvl] = np.ascontiguousarray(np.concatenate(reps))
        tracker.host_features[lvl] = np.ascontiguousarray(np.concatenate(feats), np.float64)


def main(argv: Sequence[str] | None = None) -> int:
    """Print extraction time per frame, alignment time per trial and successes."""
    ap = argparse.ArgumentParser(prog="python -m flownorm_vo.features.timing")
    ap.add_argument("--features", default="descriptor_fields")
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--spec", default="configs/experiments/pairs_featuremetric.yaml")
    args = ap.parse_args(argv)
    spec = load_config(args.spec, [f"pairs.count={args.pairs}", f"features={args.features}"],
                       cls=pspec.PairBenchmarkSpec)
    extractor = make_feature_extractor(args.features)
    extract_s: list[float] = []
    align_s: dict[str, list[float]] = {"single": [], "pattern": []}
    warp_ns: dict[str, list[float]] = {"single": [], "pattern": []}
    success = {"single": 0, "pattern": 0}
    n_points = {"single": 0, "pattern": 0}
    trials = 0
    for i in range(args.pairs):
        ctx = pair.prepare_pair(spec, i)
        FeaturePyramid(ctx.host, extractor)  # warm-up (compilation, caches)
        t0 = time.perf_counter()
        fh = FeaturePyramid(ctx.host, extractor)
        ft = FeaturePyramid(ctx.target, extractor)
        extract_s.append((time.perf_counter() - t0) / 2)
        trackers = {}
        for kind in ("single", "pattern"):
            tr = FeatureTracker(TrackerConfig(**spec.tracker))
            tr.set_reference(fh, ctx.u, ctx.v, ctx.idepth)
            if kind == "pattern":
                expand_to_pattern(tr, fh)
            trackers[kind] = tr
            n_points[kind] = len(tr.points[0])
            buf = np.empty((len(tr.points[1]), kfm.NBUF))
            t0 = time.perf_counter()
            for _ in range(20):
                kfm.warp_residuals(tr.points[1], tr.host_features[1], ft.fimg[1], ft.cam(1),
                                   ctx.pair.T_b_a, 2.0, 0.5, buf)
            warp_ns[kind].append((time.perf_counter() - t0) / 20 / len(tr.points[1]) * 1e9)
        rng = np.random.default_rng(i)
        for rot, trans in LEVELS:
            for _ in range(3):
                T0 = pair.perturb_pose(ctx.pair.T_b_a, rng.standard_normal(3),
                                     rng.standard_normal(3), rot, trans * ctx.depth_scale)
                trials += 1
                for kind, tr in trackers.items():
                    t0 = time.perf_counter()
                    res = tr.track(ft, [(T0, (0.0, 0.0))])
                    align_s[kind].append(time.perf_counter() - t0)
                    e_rot, e_tr = pair.pose_errors(res.T_target_host, ctx.pair.T_b_a)
                    success[kind] += bool(res.success and e_rot <= spec.success.max_rotation_deg
                                          and e_tr / ctx.depth_scale
                                          <= spec.success.max_translation)
    print(f"{args.features}: C={extractor.channels}, extraction per frame "
          f"{1e3 * np.median(extract_s):.1f} ms (median of {args.pairs} pairs)")
    for kind in ("single", "pattern"):
        print(f"  {kind:8s} points L0 {n_points[kind]:6d}  align/trial median "
              f"{1e3 * np.median(align_s[kind]):6.1f} ms mean {1e3 * np.mean(align_s[kind]):6.1f}"
              f" ms  warp {np.median(warp_ns[kind]):.0f} ns/residual vector  "
              f"success {success[kind]}/{trials}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
