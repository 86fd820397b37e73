"""2-D Gauss-Newton convergence of intensity vs learned features on held-out rendered pairs.

For host pixels with a valid ground-truth correspondence, GN starts at the true target plus
an offset of 1, 2, 4, 8, 16 level-0 px (random direction) and iterates with a shared 2-D
translation (:func:`flownorm_vo.features.train.gn_convergence`) on DSO's 8-pixel pattern
(intensity and features) and on one feature vector per point, the residual the feature
aligner uses (features only: one intensity pixel has a rank-1 Hessian):

* single level: 10 iterations on level min(floor(log2 d), 3), converged when within one pixel
  of that level;
* coarse-to-fine: 5 iterations on each of levels 3..0, converged when within 1 level-0 px.

Pairs: ``pair_seed(seed, split=2, i)`` (the test split; training uses split 0, validation
split 1), rendered by ``flownorm_vo.training_data.fixed_set`` without augmentation;
``--photometric`` applies the training's camera effects (exposure, response, vignette,
noise) to each held-out pair, independently drawn per image.

    python scripts/eval_features.py --pairs 32 --seed 0 [--photometric] [--size 640x480]
        [--grad-quantile 0.5] [--descriptor-fields] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from flownorm_vo.features import make_feature_extractor
from flownorm_vo.features.network import DEFAULT_WEIGHTS, N_LEVELS, LearnedFeatures
from flownorm_vo.features.train import VAL_OFFSETS, evaluate_pairs, intensity_levels
from flownorm_vo.training_data import (
    SPLIT_TEST,
    DataConfig,
    augment_photometric,
    fixed_set,
    pair_seed,
)


def inference_ms(extractor: LearnedFeatures, size: tuple[int, int], repeats: int) -> float:
    """Median wall time (ms) of ``extract`` on a (H, W) frame, 1 torch thread."""
    rng = np.random.default_rng(0)
    img = np.clip(rng.normal(128.0, 50.0, size), 0, 255).astype(np.float32)
    extractor.extract(img, N_LEVELS)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        extractor.extract(img, N_LEVELS)
        times.append(time.perf_counter() - t)
    return 1000.0 * float(np.median(times))


def render_pairs(seed: int, n: int, width: int, height: int, data: DataConfig
                 ) -> list[dict[str, np.ndarray]]:
    """Test-split pairs at another size than the renderer's 320x240: the mode draw of
    ``training_data.make_sample`` (same DataConfig ranges), no augmentation."""
    from flownorm_vo.synth import make_pair

    out = []
    for i in range(n):
        rng = pair_seed(seed, SPLIT_TEST, i)
        size = {"width": width, "height": height, "min_overlap": data.min_overlap}
        if rng.uniform() < data.trajectory_fraction:
            pair = make_pair(rng, mode="trajectory", skip=tuple(data.skip), **size)
        else:
            pair = make_pair(rng, mode="random", rotation_deg=tuple(data.rotation_deg),
                             translation_m=tuple(data.translation_m), **size)
        out.append({"images": np.stack((pair.image_a, pair.image_b)).astype(np.float32),
                    "flow": np.ascontiguousarray(pair.flow_ab.transpose(2, 0, 1)),
                    "valid": pair.valid_ab.astype(np.float32)})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=32, help="held-out pairs (test split)")
    ap.add_argument("--seed", type=int, default=0, help="pair_seed(seed, 2, i) and point seed")
    ap.add_argument("--points", type=int, default=500, help="host points per pair")
    ap.add_argument("--weights", default=str(DEFAULT_WEIGHTS), help="features.pt")
    ap.add_argument("--photometric", action="store_true",
                    help="apply the training's photometric augmentation to each pair")
    ap.add_argument("--timing", type=int, default=10,
                    help="repeats of the 640x480 inference timing (0: skip)")
    ap.add_argument("--size", default="320x240",
                    help="WxH of the held-out renders (320x240: the training renderer's)")
    ap.add_argument("--grad-quantile", type=float, default=0.0,
                    help="only host pixels above this quantile of |grad I| (0: all valid)")
    ap.add_argument("--descriptor-fields", action="store_true",
                    help="also evaluate the handcrafted descriptor fields (1 vector)")
    ap.add_argument("--json", default="", help="also write the numbers here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    feats = LearnedFeatures(args.weights, threads=1)
    data = DataConfig()
    width, height = (int(x) for x in args.size.lower().split("x"))
    if (width, height) == (320, 240):
        samples = fixed_set(args.seed, SPLIT_TEST, args.pairs, data)
    else:
        samples = render_pairs(args.seed, args.pairs, width, height, data)
    if args.photometric:
        rng = np.random.default_rng([args.seed, 7])
        for s in samples:
            a, b = augment_photometric(s["images"][0], s["images"][1], rng, data)
            s["images"] = np.stack((a, b))
    learned_fn = lambda im: feats.extract(im, N_LEVELS)  # noqa: E731  (shared maps)
    extractors = {"intensity (8-px pattern)": lambda im: intensity_levels(im, N_LEVELS),
                  "learned (8-px pattern)": learned_fn, "learned (1 vector)": learned_fn}
    one = ((0, 0),)
    patterns = {"learned (1 vector)": one}
    if args.descriptor_fields:
        df = make_feature_extractor("descriptor_fields")
        extractors["descriptor fields (1 vector)"] = lambda im: df.extract(im, N_LEVELS)
        patterns["descriptor fields (1 vector)"] = one
    res = evaluate_pairs(extractors, samples, args.points, VAL_OFFSETS, args.seed,
                         patterns=patterns, grad_quantile=args.grad_quantile)
    first = next(iter(res.values()))
    h, w = samples[0]["images"].shape[1:]
    sel = f", |grad I| above its {args.grad_quantile:.2f} quantile" if args.grad_quantile else ""
    print(f"# {args.pairs} held-out pairs ({w}x{h}, test split, seed {args.seed}"
          f"{', photometric augmentation' if args.photometric else ''}{sel}), "
          f"{int(first['points'][0])} host points; learned C = {feats.channels}")
    print("# share converged from GT + offset (level-0 px). single: 10 GN iterations on "
          "the level shown, within 1 px of that level; c2f: 5 iterations on each of levels "
          "3..0, within 1 level-0 px")
    header = "".join(f"{d:>7.0f}" for d in VAL_OFFSETS)
    for kind in ("single", "c2f"):
        levels = "".join(f"{int(x):>7d}" for x in first["level"])
        print(f"\n{kind:<30}{header}" + (f"\n{'level':<30}{levels}" if kind == "single"
                                          else ""))
        for name, r in res.items():
            print(f"{name:<30}" + "".join(f"{x:7.3f}" for x in r[kind]))
    out = {"args": vars(args), "offsets": list(VAL_OFFSETS), "results": res}
    if args.timing:
        ms = inference_ms(feats, (480, 640), args.timing)
        out["inference_ms_640x480"] = ms
        print(f"# inference 640x480, 1 thread: {ms:.1f} ms (median of {args.timing})")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
